"""``sitl-peg fleet N --model M``: N standalone vehicle processes, like PX4's ``sitl_multiple_run.sh``.

Vehicle i (0..N-1) is PX4 multi-instance SITL instance i: sysid i+1, its API link bound to 14580+i sending to
14540+i (MAVSDK: ``udpin://0.0.0.0:14540+i``), its GCS link bound to 18570+i sending to the ground station
(``--gcs``, default 127.0.0.1:14550: one QGroundControl sees every vehicle). The vehicles start spread
``--spacing-m`` apart along east (the shared local frame is around the one home). The launcher prints each
vehicle's MAVSDK URL, keeps the fleet running until Ctrl-C (or SIGTERM) and then stops every vehicle; if a
vehicle exits on its own the launcher says so, stops the others and exits 1.

The port bases can be moved (``--api-port-base`` etc.) to run a fleet beside another one.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sitl_peg.vehicle import parse_param

DEFAULT_GCS = ("127.0.0.1", 14550)
READY_TIMEOUT_WALL_S = 30.0


def parse_gcs(text: str) -> tuple[str, int] | None:
    """``HOST:PORT`` (or ``none``) of ``--gcs``; ValueError naming the problem."""
    if text.strip().lower() == "none":
        return None
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"--gcs: {text!r} is not HOST:PORT or none (e.g. 127.0.0.1:14550)")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"--gcs: port {port!r} is not a number") from None
    if not 0 < p < 65536:
        raise ValueError(f"--gcs: port {p} outside 1..65535")
    return host, p


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl-peg fleet", description="N standalone PX4-like vehicles (PX4 multi-instance SITL ports).")
    p.add_argument("count", type=int, help="number of vehicles N (instances 0..N-1)")
    p.add_argument("--model", required=True, type=Path, help="airframe TOML for every vehicle, e.g. vehicle_models/x500.toml")
    p.add_argument("--speed-factor", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--gcs", default="127.0.0.1:14550", help="HOST:PORT every GCS link sends to, or none (default 127.0.0.1:14550)")
    p.add_argument("--spacing-m", type=float, default=2.0, help="east spacing of the start positions, metres")
    p.add_argument("--api-port-base", type=int, default=14540, help="MAVSDK port of instance 0 (instance i: base+i)")
    p.add_argument("--local-port-base", type=int, default=14580, help="API link port of instance 0 (i: base+i)")
    p.add_argument("--gcs-local-port-base", type=int, default=18570, help="GCS link port of instance 0 (i: base+i)")
    p.add_argument("--param", type=parse_param, action="append", default=[], metavar="NAME=VALUE", help="a parameter for every vehicle")
    p.add_argument("--params", type=Path, metavar="FILE", help="a QGroundControl .params file for every vehicle")
    p.add_argument("--log-dir", type=Path, help="where each vehicle's output goes (default: a temporary directory)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    from sitl_peg.airframe import AirframeError, load_airframe
    from sitl_peg.link.geo import DEFAULT_HOME
    from sitl_peg.orchestrator.processes import VehicleLaunch, VehicleProcesses

    try:
        if not 1 <= args.count <= 254:
            raise ValueError(f"count must be in 1..254 (sysids 1..254), got {args.count}")
        if not (math.isfinite(args.speed_factor) and 0 < args.speed_factor <= 1000):
            raise ValueError(f"--speed-factor must be in (0, 1000], got {args.speed_factor}")
        gcs = parse_gcs(args.gcs)
        load_airframe(args.model)  # refuse a broken airframe before anything starts
        for base in (args.api_port_base, args.local_port_base, args.gcs_local_port_base):
            if not (0 < base and base + args.count - 1 < 65536):
                raise ValueError(f"port base {base} leaves no room for {args.count} vehicles")
        if args.params is not None and not args.params.is_file():
            raise ValueError(f"--params: {args.params} is not a file")
    except (ValueError, AirframeError, OSError) as exc:
        print(f"sitl-peg fleet: {exc}", file=sys.stderr)
        return 2
    extra: tuple[str, ...] = ("--params", str(args.params)) if args.params is not None else ()
    launches = [
        VehicleLaunch(
            name=f"vehicle{i}", airframe_path=args.model.resolve(), instance=i, home_lat_deg=DEFAULT_HOME.latitude_deg,
            home_lon_deg=DEFAULT_HOME.longitude_deg, home_alt_m_amsl=DEFAULT_HOME.altitude_amsl_m,
            speed_factor=args.speed_factor, start_ned_m=(0.0, i * args.spacing_m, 0.0), params=tuple(args.param),
            api_port=args.api_port_base + i, local_port=args.local_port_base + i,
            gcs_port=gcs[1] if gcs else None, gcs_host=gcs[0] if gcs else "127.0.0.1",
            gcs_local_port=args.gcs_local_port_base + i, truth_port=None, extra_args=extra,
        )
        for i in range(args.count)
    ]  # fmt: skip
    log_dir = args.log_dir or Path(tempfile.mkdtemp(prefix="sitl-peg-fleet-"))
    stop = {"requested": False}

    def _on_signal(_signum: int, _frame: Any) -> None:
        stop["requested"] = True

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    procs = VehicleProcesses(output_dir=log_dir)
    code = 0
    try:
        procs.start(launches, output_stem="fleet")
        if not _wait_ready(procs, stop):
            code = 1
        else:
            where = f"GCS link to {gcs[0]}:{gcs[1]}" if gcs else "no GCS link"
            print(f"sitl-peg fleet: {args.count} vehicle(s) running ({where}); output in {log_dir}; Ctrl-C stops them", flush=True)
            for launch in launches:
                p = procs.processes[launch.name]
                print(f"  instance {launch.instance}: sysid {launch.instance + 1}  pid {p.pid}  MAVSDK "
                      f"udpin://0.0.0.0:{launch.api_port}", flush=True)  # fmt: skip
            while not stop["requested"]:
                dead = procs.dead()
                if dead:
                    print(f"sitl-peg fleet: {procs.processes[dead[0]].failure_message()}", file=sys.stderr, flush=True)
                    code = 1
                    break
                time.sleep(0.2)
    finally:
        procs.stop()
    print("sitl-peg fleet: stopped", flush=True)
    return code


def _wait_ready(procs: Any, stop: dict[str, bool]) -> bool:
    """Wait until every vehicle printed its ready line (False: one died, or Ctrl-C)."""
    deadline = time.monotonic() + READY_TIMEOUT_WALL_S
    while time.monotonic() < deadline and not stop["requested"]:
        if procs.dead():
            name = procs.dead()[0]
            print(f"sitl-peg fleet: {procs.processes[name].failure_message()}", file=sys.stderr, flush=True)
            return False
        if all('"event": "ready"' in p.output_tail(4000) for p in procs.processes.values()):
            return True
        time.sleep(0.05)
    if not stop["requested"]:
        print("sitl-peg fleet: vehicles did not report ready in time", file=sys.stderr, flush=True)
    return False


if __name__ == "__main__":
    raise SystemExit(main())
