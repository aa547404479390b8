"""``sitl-peg bench campaign``: how fast campaigns run on this machine.

Rows: the thesis 1-vs-1 campaign's 30 report seeds on the process pool with every core (the campaign's wall time,
aim <= 5 min on two cores); then a subset of its seeds on 1 and 2 pool workers (matches per minute) and on a Dask
LocalCluster of 2 worker processes (the Dask overhead against the pool, aim <= 10 %). Wall times include the
executor's start-up (the pool spawns its workers on first use; the cluster's start is also given apart). On a machine
shared with other jobs wall times move with their load: the CPU-bound columns (the matches' CPU seconds spread over
the workers) do not. Results only, no MCAP logs.
``--quick``: the short quick_one_vs_one mission instead of the thesis match, 6 seeds.
"""

from __future__ import annotations

import dataclasses
import io
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from sitl_peg.bench import BenchResult
from sitl_peg.campaign.executors import DaskExecutor, MatchExecutor, ProcessPoolExecutor, default_workers
from sitl_peg.campaign.results import ResultStore
from sitl_peg.campaign.runner import run_campaign
from sitl_peg.campaign.spec import CAMPAIGNS_DIR, Campaign, load_campaign, parse_campaign
from sitl_peg.mission import MISSIONS_DIR


def _campaign(quick: bool) -> Campaign:
    if quick:
        return parse_campaign(
            {
                "campaign": {"name": "bench_quick", "record": "results"},
                "seeds": {"report": {"first": 1, "count": 6}},
                "missions": [{"file": str(MISSIONS_DIR / "quick_one_vs_one.toml")}],
                "variants": [{"name": "levelk0"}],
            },
            source="<bench quick>",
        )
    return dataclasses.replace(load_campaign(CAMPAIGNS_DIR / "thesis_one_vs_one.toml"), record="results", source_text="")


def _measure(label: str, campaign: Campaign, make: Any, out: Path) -> dict[str, Any]:
    t0 = time.monotonic()
    ex: MatchExecutor = make()
    startup = time.monotonic() - t0
    try:
        run = run_campaign(campaign, out, executor=ex, progress=False, stream=io.StringIO())
    finally:
        ex.close()
    wall = time.monotonic() - t0
    matches, _ = ResultStore(out).tables()
    per_match = float(matches["wall_duration_s"].mean()) if len(matches) else float("nan")
    return {
        "run": label,
        "executor": ex.name,
        "workers": ex.workers,
        "matches": run.ran,
        "errors": run.errors,
        "wall_s": wall,
        "startup_s": startup,
        "matches_per_min": 60.0 * run.ran / wall if wall > 0 else float("nan"),
        "match_wall_s_mean": per_match,
        "sim_s_total": float(matches["sim_duration_s"].sum()) if "sim_duration_s" in matches else float("nan"),
        "cpu_s_total": float(matches["cpu_s"].sum()) if "cpu_s" in matches else float("nan"),
        "cpu_bound_wall_s": float(matches["cpu_s"].sum()) / ex.workers if "cpu_s" in matches else float("nan"),
        "matches_per_min_cpu_bound": 60.0 * run.ran * ex.workers / float(matches["cpu_s"].sum()) if "cpu_s" in matches else float("nan"),
        "load_avg_1min": os.getloadavg()[0],
    }


def run(quick: bool) -> BenchResult:
    full = _campaign(quick)
    cores = default_workers()
    subset_n = 6 if quick else 8
    subset = dataclasses.replace(full, report_seeds=full.report_seeds[:subset_n])
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="sitl_peg_bench_campaign_") as tmp:
        root = Path(tmp)
        rows.append(_measure(f"{full.name}: {len(full.report_seeds)} starts", full,
                             lambda: ProcessPoolExecutor(cores), root / "full"))  # fmt: skip
        for w in (1, 2):
            rows.append(_measure(f"{subset_n} starts", subset, lambda w=w: ProcessPoolExecutor(w), root / f"pool{w}"))
        rows.append(_measure(f"{subset_n} starts", subset, lambda: DaskExecutor("local:2"), root / "dask2"))
    full_row, p1, p2, d2 = rows
    overhead = 100.0 * (d2["wall_s"] - p2["wall_s"]) / p2["wall_s"]
    overhead_run = 100.0 * ((d2["wall_s"] - d2["startup_s"]) - (p2["wall_s"] - p2["startup_s"])) / (p2["wall_s"] - p2["startup_s"])
    summary = {
        "cores": cores,
        f"{full.name}_wall_s": full_row["wall_s"],
        "aim_thesis_campaign_wall_le_300s": (full_row["wall_s"] <= 300.0) if not quick else "n/a (quick)",
        f"{full.name}_cpu_bound_wall_s": full_row["cpu_bound_wall_s"],
        "matches_per_min_1_worker": p1["matches_per_min"],
        "matches_per_min_2_workers": p2["matches_per_min"],
        "speedup_2_vs_1": p2["matches_per_min"] / p1["matches_per_min"] if p1["matches_per_min"] else float("nan"),
        "matches_per_min_cpu_bound_1_worker": p1["matches_per_min_cpu_bound"],
        "matches_per_min_cpu_bound_2_workers": p2["matches_per_min_cpu_bound"],
        "dask_overhead_pct": overhead,
        "dask_overhead_pct_after_startup": overhead_run,
        "aim_dask_overhead_le_10pct": overhead <= 10.0,
    }
    return BenchResult(
        area="campaign",
        title=f"Campaign throughput: {full.name} on the process pool, 1 vs 2 workers, Dask LocalCluster vs pool",
        rows=rows,
        summary=summary,
        notes=[
            "wall_s includes the executor start-up (startup_s: spawning the pool / starting the LocalCluster)",
            "matches are deterministic per seed (fixed 20 ms compute latency), so every row flies the same matches",
            "the machine may be shared with other jobs (load_avg_1min): compare rows of one table, not across runs",
            "cpu_bound_wall_s = the matches' CPU seconds / workers: the wall time on otherwise idle cores "
            "(matches_per_min_cpu_bound likewise); the pool spawns its workers on first use, so its start-up is in wall_s",
        ],
    )
