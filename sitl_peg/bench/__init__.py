"""``sitl-peg bench <area>``: one benchmark module per area, sharing the table/JSON output here.

Each area module exposes ``run(quick: bool) -> BenchResult``. Numbers are measured in one run so the
ratios in a table are comparable (the machines are noisy; compare within a table, not across runs).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import platform
import sys
from dataclasses import dataclass, field
from typing import Any

AREAS = {
    "vehicle": "sitl_peg.bench.vehicle",
    "guidance": "sitl_peg.bench.guidance",
    "match": "sitl_peg.bench.match",
    "log": "sitl_peg.bench.log",
    "campaign": "sitl_peg.bench.campaign",
    "faults": "sitl_peg.bench.faults",
}


@dataclass
class BenchResult:
    """A benchmark's output: one table (rows of dicts with the same keys) plus a summary dict."""

    area: str
    title: str
    rows: list[dict[str, Any]]
    summary: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "area": self.area,
            "title": self.title,
            "machine": {"python": platform.python_version(), "platform": platform.platform()},
            "rows": self.rows,
            "summary": self.summary,
            "notes": self.notes,
        }


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "-"
        if abs(value) >= 100:
            return f"{value:.0f}"
        if abs(value) >= 1:
            return f"{value:.2f}"
        return f"{value:.3g}"
    return str(value)


def format_table(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "(no rows)"
    keys: list[str] = []
    for r in rows:
        keys.extend(k for k in r if k not in keys)
    cells = [[_fmt(r.get(k, "")) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    line = " | ".join(k.ljust(w) for k, w in zip(keys, widths))
    sep = "-+-".join("-" * w for w in widths)
    body = "\n".join(" | ".join(c.rjust(w) for c, w in zip(row, widths)) for row in cells)
    return f"{line}\n{sep}\n{body}"


def print_result(result: BenchResult, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result.to_json(), indent=2, default=float))
        return
    print(f"# {result.title}")
    print(format_table(result.rows))
    for k, v in result.summary.items():
        print(f"{k}: {_fmt(v)}")
    for n in result.notes:
        print(f"note: {n}")


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sitl-peg bench", description="Run one area's benchmark.")
    parser.add_argument("area", choices=sorted(AREAS))
    parser.add_argument("--json", action="store_true", help="print a machine-readable summary")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    args = parser.parse_args(argv)
    module = importlib.import_module(AREAS[args.area])
    result: BenchResult = module.run(quick=args.quick)
    print_result(result, args.json)
    sys.stdout.flush()
    return 0
