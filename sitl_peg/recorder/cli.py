"""``sitl-peg log check FILE [--recover OUT] [--json]``, ``sitl-peg log summary FILE [--json]``,
``sitl-peg log extract FILE DIR`` (the mission, airframes, result and run info stored in the log) and
``sitl-peg log export FILE --format csv|parquet|ulog [--out DIR_OR_FILE] [--vehicle NAME] [--topics GLOB]``.

Exit codes: 0 log intact and the command done; 1 log damaged (check; with ``--recover`` the salvage was
written; summary, extract and export: what could be read was used, and stderr says what is wrong); 2 usage
error, not a readable MCAP file, not a sitl-peg log, or nothing readable in it.
"""

from __future__ import annotations

import argparse
import json
import sys

from sitl_peg.recorder.check import check_log, recover_log, report_dict
from sitl_peg.recorder.reader import LogDamaged, LogReadError, extract_run_files
from sitl_peg.recorder.summary import format_summary, summarize_log


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="sitl-peg log", description="Inspect a sitl-peg flight log (MCAP)."
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    p_check = sub.add_parser(
        "check", help="integrity report; --recover salvages a damaged file"
    )
    p_check.add_argument("file")
    p_check.add_argument(
        "--recover",
        metavar="OUT",
        help="write what the file still holds to OUT (a closed MCAP)",
    )
    p_check.add_argument("--json", action="store_true")
    p_sum = sub.add_parser(
        "summary", help="match result and statistics from the log alone"
    )
    p_sum.add_argument("file")
    p_sum.add_argument("--json", action="store_true")
    p_ext = sub.add_parser(
        "extract",
        help="write the mission, airframes, result and run info stored in the log to DIR",
    )
    p_ext.add_argument("file")
    p_ext.add_argument("dir")
    p_exp = sub.add_parser(
        "export",
        help="tables for pandas (csv, parquet: one per topic, with an index) or one ULog per vehicle (ulog)",
    )
    p_exp.add_argument("file")
    p_exp.add_argument(
        "--format",
        required=True,
        choices=["csv", "parquet", "ulog"],
        help="csv/parquet: a folder with one table per topic and index.csv; ulog: one .ulg per vehicle",
    )
    p_exp.add_argument(
        "--out",
        metavar="DIR_OR_FILE",
        help="folder (default: <log>_<format>/ for tables, the log's folder for ULog); a .ulg file for one vehicle",
    )
    p_exp.add_argument("--vehicle", metavar="NAME", help="only this vehicle (and, for tables, the shared topics)")
    p_exp.add_argument(
        "--topics",
        metavar="GLOB",
        help="comma-separated globs: MCAP topics for tables ('/evader/*'), uORB topics for ULog ('vehicle_*')",
    )
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    try:
        if args.cmd == "check":
            report = check_log(args.file)
            print(
                json.dumps(report_dict(report), indent=2)
                if args.json
                else report.to_text()
            )
            if args.recover:
                n = recover_log(args.file, args.recover)
                print(
                    f"recovered {n} messages into {args.recover}",
                    file=sys.stderr if args.json else sys.stdout,
                )
            return 0 if report.intact else 1
        if args.cmd == "export":
            return _export(args)
        if args.cmd == "extract":
            try:
                written = extract_run_files(args.file, args.dir)
            except LogDamaged as e:
                for p in e.written:
                    print(p)
                print(f"sitl-peg log extract: {e}", file=sys.stderr)
                return 1
            for p in written:
                print(p)
            return 0
        summary = summarize_log(args.file)
        print(
            json.dumps(summary, indent=2, default=float)
            if args.json
            else format_summary(summary)
        )
        if not summary.get("intact", True):
            print(f"sitl-peg log summary: {args.file}: damaged log (sitl-peg log check says where): the figures cover "
                  "what could be read", file=sys.stderr)  # fmt: skip
            return 1
        return 0
    except (LogReadError, ValueError, OSError) as e:
        print(f"sitl-peg log {args.cmd}: {e}", file=sys.stderr)
        return 2


def _export(args: argparse.Namespace) -> int:
    # imported here: pandas is loaded only for this command
    from sitl_peg.recorder.export import export_log

    res = export_log(args.file, args.format, args.out, vehicle=args.vehicle, topics=args.topics)
    if res.ulogs:
        for u in res.ulogs:
            samples = sum(n for t, n in u.counts.items() if t != "logging")
            print(
                f"{u.path}: {u.vehicle}, {len(u.counts) - 1} uORB topics, {samples} samples, "
                f"{u.counts.get('logging', 0)} logging messages"
            )
    else:
        index = res.files[-1]
        rows = sum(t.rows for t in res.tables)
        print(f"{index.parent}: {len(res.tables)} tables, {rows} rows ({args.format}; list in {index.name})")
    if res.damage:
        print(f"sitl-peg log export: {args.file}: {res.damage}", file=sys.stderr)
        return 1
    return 0
