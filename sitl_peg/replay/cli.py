"""``sitl-peg replay FILE.mcap [--save OUT.rrd] [--no-open] [--screenshot PNG [--at S]]``: convert a flight log
to a Rerun recording with the built-in layout and open it in the viewer (``--save`` alone converts without
opening a window; ``--screenshot`` renders the layout at sim time S with a headless viewer, which needs a Vulkan
driver such as mesa-vulkan-drivers)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from sitl_peg.recorder.reader import LogReadError


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sitl-peg replay", description=__doc__)
    parser.add_argument("file", help="flight log (.mcap) written by sitl-peg run")
    parser.add_argument(
        "--save",
        metavar="OUT.rrd",
        help="write the recording here and do not open a viewer",
    )
    parser.add_argument(
        "--no-open",
        action="store_true",
        help="convert (next to FILE unless --save) but do not open",
    )
    parser.add_argument(
        "--screenshot",
        metavar="PNG",
        help="save a headless screenshot of the layout (implies --no-open)",
    )
    parser.add_argument(
        "--at",
        type=float,
        metavar="S",
        help="sim time of the screenshot (default: mid-flight)",
    )
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    from sitl_peg.replay.convert import convert_log

    src = Path(args.file)
    if src.suffix == ".rrd":
        print(
            f"sitl-peg replay: {src} is already a Rerun recording; open it with: rerun {src}",
            file=sys.stderr,
        )
        return 2
    out = Path(args.save) if args.save else src.with_suffix(".rrd")
    try:
        stats = convert_log(src, out)
    except (LogReadError, OSError, ValueError) as e:
        print(f"sitl-peg replay: {e}", file=sys.stderr)
        return 2
    if stats.messages == 0:
        print(f"sitl-peg replay: {src}: nothing readable in this log (no messages)", file=sys.stderr)
        return 2
    damaged = (
        ""
        if stats.intact_source
        else " (source log damaged: converted what it still holds)"
    )
    print(
        f"wrote {stats.rrd_path}: {stats.sim_duration_s:.1f} s of flight, {len(stats.vehicles)} vehicles, "
        f"{stats.messages} messages in {stats.seconds:.2f} s{damaged}"
    )
    if args.screenshot:
        from sitl_peg.replay.screenshot import screenshot, vulkan_available

        if not vulkan_available():
            print(
                "sitl-peg replay: --screenshot needs a Vulkan driver (e.g. apt-get install mesa-vulkan-drivers libvulkan1)",
                file=sys.stderr,
            )
            return 1
        at = args.at if args.at is not None else stats.t0_s + 0.5 * stats.sim_duration_s
        reports = screenshot(stats.rrd_path, args.screenshot, at_s=at)
        print(f"screenshot at {at:.1f} s: {args.screenshot}")
        for r in reports:
            print(f"view report: {r}", file=sys.stderr)
        return 0 if not reports else 1
    if not stats.intact_source:
        print(f"sitl-peg replay: {src}: damaged log (sitl-peg log check says where)", file=sys.stderr)
    if args.save or args.no_open:
        print(f"open it with: rerun {stats.rrd_path}")
        return 0 if stats.intact_source else 1
    from sitl_peg.replay.screenshot import rerun_executable

    try:
        subprocess.Popen(
            [rerun_executable(), str(stats.rrd_path)], start_new_session=True
        )
    except OSError as e:
        print(
            f"sitl-peg replay: could not start the viewer ({e}); open it with: rerun {stats.rrd_path}",
            file=sys.stderr,
        )
        return 1
    return 0
