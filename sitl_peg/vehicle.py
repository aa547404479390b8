"""One simulated vehicle process, like one PX4 SITL instance: ``sitl-peg vehicle --model M --instance I``.

A single-threaded loop: a fixed 250 Hz physics step in simulated time (RK4 physics, the PX4-like cascade
at the same rate, the commander), MAVLink input whenever a socket is readable, telemetry scheduled in sim
time. The loop is paced to wall clock x speed factor with ``select`` sleeps. If the machine cannot keep
up it never skips physics steps: it runs slower than asked, counts an overrun and re-bases the pacing.

Ports follow PX4 multi-instance SITL: sysid I+1, compid 1; API link bound to 14580+I sending to 14540+I
(MAVSDK ``udpin://:14540+I``); GCS link bound to 18570+I sending to 14550. Overrides exist so tests and
parallel runs avoid collisions (port 0 = any free port for the local side; ``--gcs-port 0`` = no GCS link).
``--truth-port P`` streams the exact simulated state to 127.0.0.1:P at 50 Hz of sim time.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import select
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sitl_peg.airframe import Airframe, AirframeError, load_airframe
from sitl_peg.autopilot.commander import BatteryModel, Commander, add_commander_params
from sitl_peg.autopilot.control import ControlCascade
from sitl_peg.autopilot.params import ParamTable
from sitl_peg.link.autopilot_link import AutopilotLink
from sitl_peg.link.endpoint import MavlinkEndpoint, RateLimitedLog, RejectCounters
from sitl_peg.link.geo import DEFAULT_HOME, GeoPoint
from sitl_peg.physics import QuadrotorPhysics

log = logging.getLogger("sitl_peg.vehicle")

PHYSICS_RATE_HZ = 250.0
MAX_LAG_WALL_S = 0.1
PACING_QUANTUM_WALL_S = 0.008  # behind schedule by more than this: count an overrun and re-base instead of bursting
MAX_SPEED_FACTOR = 1000.0


@dataclass
class VehicleConfig:
    """Everything one vehicle process needs; ports of 0 on the local side mean 'any free port'."""

    airframe: Airframe
    instance: int = 0
    speed_factor: float = 1.0
    home: GeoPoint = DEFAULT_HOME
    bind_host: str = "127.0.0.1"
    api_port: int | None = None  # where MAVSDK listens; default 14540 + instance
    local_port: int | None = None  # default 14580 + instance
    gcs_port: int | None = None  # default 14550; 0 disables the GCS link
    gcs_local_port: int | None = None  # default 18570 + instance
    truth_port: int | None = None
    start_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw_rad: float = 0.0
    params: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0 <= self.instance <= 253:
            raise ValueError(f"instance must be in 0..253 (sysid = instance + 1), got {self.instance}")
        if not (math.isfinite(self.speed_factor) and 0 < self.speed_factor <= MAX_SPEED_FACTOR):
            raise ValueError(f"speed_factor must be in (0, {MAX_SPEED_FACTOR:g}], got {self.speed_factor}")
        for name in ("api_port", "local_port", "gcs_port", "gcs_local_port", "truth_port"):
            v = getattr(self, name)
            if v is not None and not 0 <= v <= 65535:
                raise ValueError(f"{name} must be in 0..65535, got {v}")
        if self.api_port == 0 or self.truth_port == 0:
            raise ValueError("api_port and truth_port name the peer's port and cannot be 0")
        if len(self.start_ned_m) != 3 or not all(math.isfinite(v) for v in self.start_ned_m):
            raise ValueError(f"start_ned_m must be three finite numbers, got {self.start_ned_m!r}")

    @property
    def system_id(self) -> int:
        return self.instance + 1


@dataclass
class LoopStats:
    steps: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    overruns: int = 0
    cpu_time_s: float = 0.0

    @property
    def real_time_factor(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else float("nan")


class Vehicle:
    """Physics + cascade + commander + link, stepped by :meth:`step` or run paced by :meth:`run`."""

    def __init__(self, cfg: VehicleConfig) -> None:
        self.cfg = cfg
        af = cfg.airframe
        self.dt_s = 1.0 / PHYSICS_RATE_HZ
        self.params = ParamTable.for_airframe(af)
        add_commander_params(self.params)
        self.params.set("MAV_SYS_ID", cfg.system_id)
        self.params.set("SIM_SPEED_FACTOR", min(cfg.speed_factor, 100.0))
        for name, value in cfg.params.items():
            if name not in self.params:
                raise ValueError(f"--param {name}: unknown parameter")
            if name == "MAV_SYS_ID" and value != cfg.system_id:
                raise ValueError(f"--param MAV_SYS_ID={value:g}: the system id is --instance + 1 = {cfg.system_id}")
            try:
                self.params.set(name, value)
            except ValueError as exc:
                raise ValueError(f"--param {name}={value}: {exc}") from exc
        start = np.array(cfg.start_ned_m, dtype=float)
        self.physics = QuadrotorPhysics(af, initial_position_ned_m=start, ground_z_ned_m=float(start[2]))
        if cfg.start_yaw_rad:
            self.physics.reset(start, cfg.start_yaw_rad)
        self.cascade = ControlCascade(af, self.params)
        battery = BatteryModel(
            cells=af.battery_cells,
            capacity_mah=af.battery_capacity_mah,
            cell_full_v=af.battery_cell_full_v,
            cell_empty_v=af.battery_cell_empty_v,
            idle_current_a=af.battery_idle_current_a,
            hover_current_a=af.battery_hover_current_a,
            hover_thrust_sum=4.0 * af.hover_thrust_normalised,
        )
        self.commander = Commander(self.params, battery, start)
        self.commander.last_yaw_rad = cfg.start_yaw_rad
        self.motors = np.zeros(4)
        self._cascade_active = False
        self.t_s = 0.0
        self.counters = RejectCounters()
        rate_log = RateLimitedLog(logging.getLogger("sitl_peg.link"))
        i = cfg.instance
        host = cfg.bind_host
        api = MavlinkEndpoint(
            "api", host, 14580 + i if cfg.local_port is None else cfg.local_port,
            ("127.0.0.1", 14540 + i if cfg.api_port is None else cfg.api_port),
            cfg.system_id, 1, self.counters, rate_log,
        )  # fmt: skip
        gcs = None
        gcs_port = 14550 if cfg.gcs_port is None else cfg.gcs_port
        if gcs_port != 0:
            gcs = MavlinkEndpoint(
                "gcs", host, 18570 + i if cfg.gcs_local_port is None else cfg.gcs_local_port,
                ("127.0.0.1", gcs_port), cfg.system_id, 1, self.counters, rate_log,
            )  # fmt: skip
        truth = None
        if cfg.truth_port is not None:
            truth = MavlinkEndpoint("truth", "127.0.0.1", 0, ("127.0.0.1", cfg.truth_port), cfg.system_id, 1, self.counters, rate_log)
        self.link = AutopilotLink(
            system_id=cfg.system_id,
            component_id=1,
            commander=self.commander,
            params=self.params,
            home=cfg.home,
            state_fn=lambda: self.physics.state,
            accel_fn=lambda: self.physics.acceleration_ned_mps2,
            motors_fn=lambda: self.motors,
            api=api,
            gcs=gcs,
            truth=truth,
            counters=self.counters,
            rate_log=rate_log,
        )
        if cfg.speed_factor < 1.0:
            self.link.wall_keepalive_s = 1.0
        self.stats = LoopStats()
        self._stop = False

    @property
    def api_local_port(self) -> int:
        return self.link.links[0].endpoint.local_port

    def step(self, wall_s: float = 0.0) -> None:
        """One physics period: commander -> cascade -> physics -> battery, then the link's scheduled output."""
        dt = self.dt_s
        phys = self.physics
        st = phys.state
        c = self.commander
        sp = c.update(self.t_s, st.position_ned_m, st.velocity_ned_mps, st.attitude_q_wxyz, phys.landed, dt)
        if sp is None:
            self.motors = np.zeros(4)
            self._cascade_active = False
        else:
            if not self._cascade_active:
                self.cascade.reset()
                self._cascade_active = True
            self.motors = self.cascade.update(st, sp, dt, landed=not c.in_air)
        phys.step(self.motors, dt)
        c.battery.update(self.motors if sp is not None else None, c.armed, dt)
        self.t_s += dt
        self.stats.steps += 1
        self.link.service(self.t_s, wall_s)

    def stop(self) -> None:
        self._stop = True

    def run(self, max_sim_time_s: float | None = None) -> LoopStats:
        """Paced loop until :meth:`stop` (or a signal) or ``max_sim_time_s``."""
        k = self.cfg.speed_factor
        dt_wall = self.dt_s / k
        fds = self.link.fds()
        eps = {fd: self.link.endpoint_for_fd(fd) for fd in fds}
        mono = time.monotonic
        wall0 = mono()  # pacing origin (moves forward on overruns)
        start_wall = wall0
        cpu0 = time.process_time()
        steps_done = 0
        next_report = wall0 + 10.0
        last_total = 0
        # Sleep until a batch of steps is due (at most PACING_QUANTUM_WALL_S of wall time), then run every
        # step that is due. Input wakes the loop at once, so batching costs no latency; it only halves the
        # wake-ups (each one a context switch) at K = 1.
        batch = max(1, int(PACING_QUANTUM_WALL_S / dt_wall))
        while not self._stop:
            if max_sim_time_s is not None and self.t_s >= max_sim_time_s - 1e-9:
                break
            now = mono()
            wait = wall0 + (steps_done + batch - 1) * dt_wall - now
            if wait > 0:
                ready, _, _ = select.select(fds, [], [], min(wait, 0.5))
                if ready:
                    for fd in ready:
                        self.link.handle_input(eps[fd], self.t_s, mono())  # type: ignore[arg-type]
                    continue
                now = mono()
            else:
                lag = now - (wall0 + steps_done * dt_wall)
                if lag > MAX_LAG_WALL_S:
                    self.stats.overruns += 1
                    wall0 += lag  # run slower than asked rather than skip or burst physics steps
                ready, _, _ = select.select(fds, [], [], 0)  # behind schedule: still read input every batch
                for fd in ready:
                    self.link.handle_input(eps[fd], self.t_s, now)  # type: ignore[arg-type]
            for _ in range(batch):
                if wall0 + steps_done * dt_wall > now:
                    break
                self.step(now)
                steps_done += 1
                if max_sim_time_s is not None and self.t_s >= max_sim_time_s - 1e-9:
                    break
            if now >= next_report:
                next_report = now + 10.0
                total = self.counters.total()
                if total != last_total:
                    last_total = total
                    log.warning("rejected input so far: %s", json.dumps(self.counters.as_dict()))
        self.stats.sim_time_s = self.t_s
        self.stats.wall_time_s = mono() - start_wall
        self.stats.cpu_time_s = time.process_time() - cpu0
        return self.stats

    def close(self) -> None:
        self.link.close()


def _parse_start(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"--start-ned needs x,y,z in metres, got {text!r}")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--start-ned needs three numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"--start-ned values must be finite, got {text!r}")
    return vals  # type: ignore[return-value]


def _parse_param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"--param needs NAME=VALUE, got {text!r}")
    try:
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--param {name}: value {value!r} is not a number") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl-peg vehicle", description="One simulated PX4-like quadrotor (MAVLink 2 over UDP).")
    p.add_argument("--model", required=True, help="airframe TOML, e.g. vehicle_models/x500.toml")
    p.add_argument("--instance", type=int, default=0, help="instance I: sysid I+1, ports 14540+I/14580+I/18570+I")
    p.add_argument("--speed-factor", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--home-lat", type=float, default=DEFAULT_HOME.latitude_deg, help="home latitude, degrees")
    p.add_argument("--home-lon", type=float, default=DEFAULT_HOME.longitude_deg, help="home longitude, degrees")
    p.add_argument("--home-alt", type=float, default=DEFAULT_HOME.altitude_amsl_m, help="home altitude AMSL, metres")
    p.add_argument("--bind", default="127.0.0.1", help="address the API and GCS sockets bind to")
    p.add_argument("--api-port", type=int, help="UDP port MAVSDK listens on (default 14540+I)")
    p.add_argument("--local-port", type=int, help="UDP port of the API link here (default 14580+I; 0 any)")
    p.add_argument("--gcs-port", type=int, help="UDP port of the ground station (default 14550; 0 no GCS link)")
    p.add_argument("--gcs-local-port", type=int, help="UDP port of the GCS link here (default 18570+I; 0 any)")
    p.add_argument("--truth-port", type=int, help="stream the simulator truth to 127.0.0.1:PORT at 50 Hz")
    p.add_argument("--start-ned", type=_parse_start, default=(0.0, 0.0, 0.0), help="start position x,y,z (NED m from home)")
    p.add_argument("--start-yaw-deg", type=float, default=0.0, help="start heading, degrees")
    p.add_argument("--param", type=_parse_param, action="append", default=[], metavar="NAME=VALUE", help="set a parameter at boot")
    p.add_argument("--max-sim-time", type=float, help="exit after this many simulated seconds")
    p.add_argument(
        "--setpoint-log", type=Path,
        help="on exit, write one JSON line per accepted SET_POSITION_TARGET_LOCAL_NED: CLOCK_MONOTONIC receive time "
        "and yaw (the latency benchmark encodes a sequence number in the yaw)",
    )  # fmt: skip
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def config_from_args(args: argparse.Namespace) -> VehicleConfig:
    airframe = load_airframe(Path(args.model))
    home = GeoPoint(args.home_lat, args.home_lon, args.home_alt)
    return VehicleConfig(
        airframe=airframe,
        instance=args.instance,
        speed_factor=args.speed_factor,
        home=home,
        bind_host=args.bind,
        api_port=args.api_port,
        local_port=args.local_port,
        gcs_port=args.gcs_port,
        gcs_local_port=args.gcs_local_port,
        truth_port=args.truth_port,
        start_ned_m=args.start_ned,
        start_yaw_rad=math.radians(args.start_yaw_deg),
        params=dict(args.param),
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``sitl-peg vehicle``: run until SIGINT/SIGTERM (or --max-sim-time); exit 0, or 2 on bad arguments."""
    parser = build_parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(level=args.log_level, stream=sys.stderr, format=f"vehicle{args.instance} %(levelname)s %(name)s: %(message)s")
    try:
        cfg = config_from_args(args)
        vehicle = Vehicle(cfg)
    except (AirframeError, ValueError, OSError) as exc:
        print(f"sitl-peg vehicle: {exc}", file=sys.stderr)
        return 2
    if args.max_sim_time is not None and not (math.isfinite(args.max_sim_time) and args.max_sim_time > 0):
        print(f"sitl-peg vehicle: --max-sim-time must be > 0, got {args.max_sim_time}", file=sys.stderr)
        return 2

    def _on_signal(signum: int, _frame: Any) -> None:
        vehicle.stop()

    received: list[tuple[float, float]] = []
    if args.setpoint_log is not None:

        def _record(msg: Any, wall_s: float) -> None:
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                received.append((wall_s, float(msg.yaw)))

        vehicle.link.setpoint_observer = _record

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    # one line on stdout tells a parent process which ports were bound (useful with port 0)
    print(json.dumps({"event": "ready", "sysid": cfg.system_id, "api_local_port": vehicle.api_local_port}), flush=True)
    try:
        stats = vehicle.run(args.max_sim_time)
    finally:
        vehicle.close()
        if args.setpoint_log is not None:
            with args.setpoint_log.open("w") as fh:
                for wall_s, yaw in received:
                    fh.write(json.dumps({"recv_monotonic_s": wall_s, "yaw_rad": yaw}) + "\n")
    summary = {
        "event": "exit",
        "sim_time_s": round(stats.sim_time_s, 3),
        "wall_time_s": round(stats.wall_time_s, 3),
        "real_time_factor": round(stats.real_time_factor, 3),
        "overruns": stats.overruns,
        "cpu_time_s": round(stats.cpu_time_s, 3),
        "rejects": vehicle.counters.as_dict(),
    }
    print(json.dumps(summary), file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
