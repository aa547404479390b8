"""``sitl-peg campaign``: run a campaign, check it, or build its report.

    sitl-peg campaign FILE [--out DIR] [--resume] [--seeds report|held_back|all] [--workers N | --serial]
                           [--dask tcp://scheduler:8786 | --dask local[:N]] [--limit N] [--retry-errors] [--no-progress]
                           [--report]
    sitl-peg campaign check FILE          validate, list the matches, run nothing
    sitl-peg campaign report DIR [DIR ...] [--out OUT] [--title TEXT]

The results go to ``--out`` (default ``campaign_results/<campaign name>``; held-back seeds to
``campaign_results/<name>_held_back``). Exit status: 0 done, 1 some matches failed (recorded), 2 bad file or usage,
130 interrupted (``--resume`` goes on).
"""

from __future__ import annotations

import argparse
import math
import shlex
import signal
import sys
from pathlib import Path

from sitl_peg.campaign.spec import SEED_SETS, CampaignError, load_campaign

DEFAULT_RESULTS_DIR = Path("campaign_results")


def _run_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl-peg campaign", description="Run a Monte Carlo campaign of matches.")
    p.add_argument("file", type=Path, help="campaign file (missions/campaigns/*.toml)")
    p.add_argument("--out", type=Path, default=None, help="results folder (default campaign_results/<name>)")
    p.add_argument("--resume", action="store_true", help="go on in an interrupted campaign's folder, skipping finished matches")
    p.add_argument("--seeds", choices=SEED_SETS, default="report", help="which seed set to run (default: report)")
    p.add_argument("--workers", type=int, default=None, help="local process pool size (default: all cores)")
    p.add_argument("--serial", action="store_true", help="run the matches one by one in this process")
    p.add_argument("--dask", default=None, metavar="ADDRESS", help="tcp://scheduler:8786 (join a cluster) or local[:N] (start a LocalCluster)")
    p.add_argument("--limit", type=int, default=None, help="run at most N matches in this invocation")
    p.add_argument("--retry-errors", action="store_true", help="with --resume: run the failed matches again")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--report", action="store_true", help="build the report (DIR/report/) when the campaign is done")
    return p


def run_main(argv: list[str]) -> int:
    args = _run_parser().parse_args(argv)
    try:
        campaign = load_campaign(args.file)
    except CampaignError as exc:
        print(f"sitl-peg campaign: {exc}", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print("sitl-peg campaign: --workers must be >= 1", file=sys.stderr)
        return 2
    from sitl_peg.campaign.runner import run_campaign

    def _terminate(signum: int, frame: object) -> None:
        raise KeyboardInterrupt  # SIGTERM stops the campaign like Ctrl-C: finished matches stay, --resume goes on

    signal.signal(signal.SIGTERM, _terminate)
    suffix = "" if args.seeds == "report" else f"_{args.seeds}"
    out = args.out or DEFAULT_RESULTS_DIR / f"{campaign.name}{suffix}"
    try:
        run = run_campaign(
            campaign, out, resume=args.resume, seeds=args.seeds, workers=args.workers, dask=args.dask,
            serial=args.serial, limit=args.limit, retry_errors=args.retry_errors, progress=not args.no_progress,
            command_line=["sitl-peg", "campaign", *argv],
        )  # fmt: skip
    except (CampaignError, ValueError) as exc:
        print(f"sitl-peg campaign: {exc}", file=sys.stderr)
        return 2
    s = run.summary
    print(f"{run.ran} matches run in {run.wall_s:.1f} s ({run.skipped} already done, {run.errors} failed); "
          f"results: {out}/matches.parquet, games.parquet, summary.json")  # fmt: skip
    for g in s.get("groups", []):
        print(f"  {g['mission']:<20} {g['variant']:<24} matches {g['matches']:>3}  pursuer match wins "
              f"{_pct(g['pursuer_match_win_rate'])}  game captures {_pct(g['capture_rate'])}  "
              f"time-point share {_pct(g['time_point_share_pursuer_mean'])}")  # fmt: skip
    if args.report and not run.interrupted:
        from sitl_peg.campaign.report import build_report

        paths = build_report([out], out / "report", command_line=["sitl-peg", "campaign", *argv])
        print(f"report: {paths['html']}\n        {paths['markdown']}")
    else:
        print(f"report: sitl-peg campaign report {shlex.quote(str(out))}")
    if run.interrupted:
        return 130
    return 1 if run.errors else 0


def _pct(x: float) -> str:
    return "   -" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:3.0f}%"


def check_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="sitl-peg campaign check", description="Validate a campaign file; run nothing.")
    p.add_argument("file", type=Path)
    args = p.parse_args(argv)
    try:
        c = load_campaign(args.file)
    except CampaignError as exc:
        print(f"sitl-peg campaign: {exc}", file=sys.stderr)
        return 2
    print(f"{c.source}: campaign {c.name!r} is valid")
    print(f"  fleet {c.fleet}, speed factor {'max' if math.isinf(c.speed_factor) else c.speed_factor}, "
          f"compute latency {c.compute_latency_s if c.compute_latency_s is not None else 'per mission'} s, "
          f"guidance time budget {c.guidance_time_budget_s if c.guidance_time_budget_s is not None else 'per mission'} s")  # fmt: skip
    print(f"  report seeds ({len(c.report_seeds)}): {list(c.report_seeds)}")
    print(f"  held-back seeds ({len(c.held_back_seeds)}): {list(c.held_back_seeds)}")
    for (m, v), mission in c.resolved.items():
        kinds = ", ".join(f"{x.name}={x.guidance.kind}" for x in mission.vehicles)
        print(f"  {m} x {v}: {kinds}")
    print(f"  {len(c.keys('report'))} report matches, {len(c.keys('held_back'))} held back; record {c.record}")
    return 0


def report_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="sitl-peg campaign report", description="Build the HTML + Markdown report of campaign results.")
    p.add_argument("dirs", type=Path, nargs="+", help="campaign results folders")
    p.add_argument("--out", type=Path, default=None, help="report folder (default: DIR/report for one folder)")
    p.add_argument("--title", default=None)
    args = p.parse_args(argv)
    from sitl_peg.campaign.report import build_report

    missing = [d for d in args.dirs if not (d / "matches").is_dir()]
    if missing:
        print(f"sitl-peg campaign report: no campaign results in {', '.join(map(str, missing))}", file=sys.stderr)
        return 2
    out = args.out or (args.dirs[0] / "report" if len(args.dirs) == 1 else DEFAULT_RESULTS_DIR / "report")
    paths = build_report(args.dirs, out, title=args.title, command_line=["sitl-peg", "campaign", "report", *argv])
    print(f"report: {paths['html']}\n        {paths['markdown']}")
    return 0


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    if argv[0] == "report":
        return report_main(argv[1:])
    if argv[0] == "check":
        return check_main(argv[1:])
    if argv[0] == "run":
        argv = argv[1:]
    return run_main(argv)
