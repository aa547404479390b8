"""``sitl-peg run MISSION.toml``: fly a scored pursuit-evasion match (vehicle processes through MAVSDK, or in
process with ``--fleet direct``)."""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from pathlib import Path

from sitl_peg.mission import SETPOINT_MODES


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sitl-peg run",
        description="Start one vehicle process per mission vehicle (or connect to running autopilots), fly the "
        "match through MAVSDK offboard control, score it, log it to MCAP.",
    )
    p.add_argument("mission", type=Path, help="mission TOML file, e.g. missions/one_vs_one.toml")
    p.add_argument(
        "--speed-factor", default="1", metavar="K|max",
        help="sim seconds per wall second (default 1); 'max' runs as fast as the slowest part allows (lockstep)",
    )  # fmt: skip
    p.add_argument(
        "--fleet", default="sitl", choices=("sitl", "direct"),
        help="sitl: one vehicle process per vehicle, flown through MAVSDK (default); direct: the same physics and "
        "autopilot stepped in this process, no MAVLink",
    )  # fmt: skip
    p.add_argument(
        "--clock", default=None, choices=("lockstep", "wall"),
        help="lockstep: the orchestrator grants sim time, results do not depend on machine load (default); "
        "wall: sim time follows wall time x speed factor (default with --connect)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=None, help="override the mission's seed (start positions)")
    p.add_argument("--log-dir", type=Path, default=Path("logs"), help="where the MCAP log and result JSON go")
    p.add_argument(
        "--connect", nargs="+", metavar="URL", default=None,
        help="fly against running autopilots instead of starting vehicles: one MAVSDK URL per vehicle in mission "
        "order, e.g. udpin://0.0.0.0:14540 udpin://0.0.0.0:14541",
    )  # fmt: skip
    p.add_argument("--view", action="store_true", help="stream live to a Rerun viewer")
    p.add_argument("--save-rrd", action="store_true", help="also convert the log to a Rerun .rrd at the end")
    p.add_argument("--quiet", action="store_true", help="no live scoreboard (the final table is still printed)")
    p.add_argument(
        "--setpoint-mode", default=None,
        choices=SETPOINT_MODES,
        help="override the mission's [rates] setpoint_mode (offboard setpoint type)",
    )  # fmt: skip
    p.add_argument("--worker", default="process", choices=("process", "thread", "inline"), help="where guidance solves run")
    p.add_argument(
        "--budget-clock", default=None, choices=("cpu", "wall"),
        help="the clock guidance time budgets run on: cpu (the deciding thread's CPU time, so a busy machine cannot "
        "cut a decision short; the default in lockstep) or wall (the default on the wall clock)",
    )  # fmt: skip
    p.add_argument(
        "--gcs", default="127.0.0.1:14550", metavar="HOST:PORT|none",
        help="where every started vehicle's GCS link sends (default 127.0.0.1:14550, like PX4 multi-instance SITL: "
        "one QGroundControl sees the whole match); none: no GCS link",
    )  # fmt: skip
    p.add_argument(
        "--signing-key", type=Path, metavar="FILE", default=None,
        help="MAVLink 2 signing on every vehicle link with this key (64 hex digits, or a passphrase whose SHA-256 is "
        "the key): the vehicles drop unsigned input, a relay per vehicle signs for MAVSDK (overrides the mission's "
        "[security]; with --connect the autopilots need the same key)",
    )  # fmt: skip
    return p


#: the fastest a vehicle process paces itself on the wall clock (lockstep and the direct fleet have no limit)
MAX_WALL_SPEED_FACTOR = 1000.0
_URL = re.compile(r"(udpin|udpout|udp|tcpin|tcpout|tcp)://[^:/\s]*:(\d{1,5})|serial://\S+")


def check_options(args: argparse.Namespace, speed_factor: float) -> None:
    """The options that can be checked before anything starts (ValueError naming the option)."""
    wall = args.clock == "wall" or (args.clock is None and args.connect)
    if wall and MAX_WALL_SPEED_FACTOR < speed_factor < math.inf:
        raise ValueError(f"--speed-factor: {args.speed_factor} is above {MAX_WALL_SPEED_FACTOR:g}, the fastest a vehicle "
                         "paces itself on the wall clock (lockstep runs have no limit: --clock lockstep)")  # fmt: skip
    for url in args.connect or ():
        m = _URL.fullmatch(url)
        if m is None or (m.group(2) is not None and not 0 < int(m.group(2)) < 65536):
            raise ValueError(f"--connect: {url!r} is not a MAVSDK connection URL (e.g. udpin://0.0.0.0:14540, "
                             "tcpout://host:5760, serial:///dev/ttyACM0:57600)")  # fmt: skip
    from sitl_peg.fleet_launcher import parse_gcs

    args.gcs_address = parse_gcs(args.gcs)
    if args.signing_key is not None:
        from sitl_peg.link.signing import load_key

        load_key(args.signing_key)  # SigningKeyError (a ValueError) names the file and the reason
    log_dir = Path(args.log_dir).absolute()
    existing = next(p for p in (log_dir, *log_dir.parents) if p.exists())
    if not existing.is_dir():
        raise ValueError(f"--log-dir: cannot create {str(args.log_dir)!r}: {str(existing)!r} is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        what = "is not writable" if existing == log_dir else f"cannot be created in {str(existing)!r} (not writable)"
        raise ValueError(f"--log-dir: {str(args.log_dir)!r} {what}")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from sitl_peg.orchestrator.api import MissionLoadError, run_match
    from sitl_peg.orchestrator.fleet import parse_speed_factor

    try:
        speed_factor = parse_speed_factor(args.speed_factor)
        check_options(args, speed_factor)
    except ValueError as exc:
        print(f"sitl-peg run: {exc}", file=sys.stderr)
        return 2
    try:
        result = run_match(
            args.mission,
            speed_factor=speed_factor,
            fleet=args.fleet,
            clock=args.clock,
            seed=args.seed,
            log_dir=args.log_dir,
            connect=args.connect,
            view=args.view,
            save_rrd=args.save_rrd,
            quiet=args.quiet,
            setpoint_mode=args.setpoint_mode,
            worker_mode=args.worker,
            budget_clock=args.budget_clock,
            gcs=args.gcs_address,
            signing_key_file=args.signing_key,
            command_line=["sitl-peg", "run", *(argv if argv is not None else sys.argv[1:])],
        )
    except MissionLoadError as exc:
        print(f"sitl-peg run: {exc}", file=sys.stderr)
        return 2
    if result.end_reason.startswith(("interrupted", "cancelled")):  # cancelled: Ctrl-C before the handlers were set
        return 130
    return 1 if result.aborted else 0


if __name__ == "__main__":
    raise SystemExit(main())
