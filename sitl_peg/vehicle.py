"""One simulated vehicle process, like one PX4 SITL instance: ``sitl-peg vehicle --model M --instance I``.

A single-threaded loop around a fixed 250 Hz physics step in simulated time (RK4 physics, the PX4-like
cascade at the same rate, the commander). Sim time is an integer count of 4000 us steps, so it never drifts.
Two clocks drive it:

* **Paced** (default): sim time runs at ``speed_factor`` x wall time. The loop sleeps until the next work is
  due: the step at which a telemetry stream (or the truth stream) is due, a wall-clock duty (keepalive
  heartbeat, fence retry), or at most ``MAX_SLEEP_WALL_S``. On each wake it reads the MAVLink datagrams that
  arrived, each with its kernel arrival time, and runs every physics step due by then (exactly, one 250 Hz
  RK4 step after the other), acting on each datagram at the step the schedule asked for when it arrived. So
  input acts at the sim time of its arrival, and replies (acks, parameters, PING) leave at the next wake.
  If the machine cannot keep up it never skips physics steps: it runs slower than asked, counts an overrun
  and re-bases the pacing.
* **Lockstep** (``--lockstep-port P``): sim time advances only through GRANTs on the clock channel
  (:mod:`sitl_peg.link.clock`, :mod:`sitl_peg.link.lockstep`). On a grant the vehicle reads every MAVLink
  datagram already waiting, runs the granted steps as fast as it can (MAVLink input is serviced between
  batches of ``LOCKSTEP_BATCH_STEPS``, streams are sent at the steps they are due, as when paced) and answers
  REACHED with its exact state. While no grant comes it keeps serving MAVLink at once and sends a HEARTBEAT
  once per wall second, so MAVSDK stays connected while sim time waits. The vehicle never paces itself here.
  A lockstep vehicle process runs under Linux's SCHED_BATCH policy (where there is one): its results never
  depend on when it runs, and a batch task woken by a grant does not preempt the orchestrator that is still
  sending the other vehicles theirs (measured: the thesis 1-vs-1 and 3-vs-1 at max 5-10 % sooner).

Every timeout inside the vehicle (COM_OF_LOSS_T, auto-disarm, ...) and every MAVLink timestamp is sim time.

Ports follow PX4 multi-instance SITL: sysid I+1, compid 1; API link bound to 14580+I sending to 14540+I
(MAVSDK ``udpin://:14540+I``); GCS link bound to 18570+I sending to 14550. Overrides exist so tests and
parallel runs avoid collisions (port 0 = any free port for the local side; ``--gcs-port 0`` = no GCS link).
``--truth-port P`` streams the exact simulated state to 127.0.0.1:P at 50 Hz of sim time.

Each link has one partner (:mod:`sitl_peg.link.endpoint`: a stranger's datagrams are counted and dropped),
optionally MAVLink 2 signing (``--signing-key``), bounded input per poll and at most ``INPUT_SHARE`` of wall time
for link input, so the physics, the streams and the heartbeat keep their schedule under a flood. Faults the
vehicle applies itself (``--fault``: link loss/latency/outage, wind, motor degradation, GNSS) and
MAV_CMD_INJECT_FAILURE (with ``SYS_FAILURE_EN``) are described in :mod:`sitl_peg.faults`.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import select
import signal
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from sitl_peg.airframe import Airframe, AirframeError, load_airframe
from sitl_peg.autopilot.commander import CommandResult, Outcome
from sitl_peg.autopilot.params import ParamSpec, ParamType
from sitl_peg.autopilot.px4_params import apply_param_entries, parse_qgc_params
from sitl_peg.faults import VEHICLE_KINDS, FaultError, FaultSpec, VehicleFaults, parse_cli_fault
from sitl_peg.link.autopilot_link import AutopilotLink
from sitl_peg.link.clock import SETPOINT_WAIT_WALL_S, ClockFlags, Grant
from sitl_peg.link.endpoint import MavlinkEndpoint, RateLimitedLog, RejectCounters
from sitl_peg.link.geo import DEFAULT_HOME, GeoPoint
from sitl_peg.link.impair import LinkImpairment
from sitl_peg.link.lockstep import LockstepClockEndpoint
from sitl_peg.link.signing import load_key
from sitl_peg.sim_vehicle import PHYSICS_STEP_US, SimVehicle

log = logging.getLogger("sitl_peg.vehicle")

MAX_LAG_WALL_S = 0.1  # behind schedule by more than this: count an overrun and re-base instead of bursting
MAX_SLEEP_WALL_S = 0.02  # longest sleep of the paced loop: bounds the delay of replies and event-driven output
PACED_BATCH_STEPS = 32  # steps run back to back before input is polled again when behind schedule
LOCKSTEP_BATCH_STEPS = 25  # steps run back to back inside a grant before input is polled again
HELLO_PERIOD_WALL_S = 1.0
LOCKSTEP_KEEPALIVE_WALL_S = 1.0
MAX_DRAIN_ROUNDS = 16  # a grant reads at most this many rounds of MAVLink datagrams (each round bounded per socket)
MAX_SPEED_FACTOR = 1000.0
MAX_INBOX = 4096  # datagrams read but not yet acted on (paced loop)
INPUT_SHARE = 0.3  # link input (reading, parsing, acting on MAVLink) may use at most this share of wall time
INPUT_BURST_WALL_S = 0.02
_LOOPBACK_PREFIXES = ("127.", "localhost", "::1")
#: PX4's switch for MAV_CMD_INJECT_FAILURE (disabled by default, as on PX4)
SYS_FAILURE_EN = ParamSpec("SYS_FAILURE_EN", ParamType.INT32, 0, 0, 1, "Enable failure injection (MAV_CMD_INJECT_FAILURE)")
FAILURE_UNIT_SENSOR_GPS = 4
FAILURE_UNIT_SYSTEM_MOTOR = 101
FAILURE_TYPE_OK, FAILURE_TYPE_OFF, FAILURE_TYPE_WRONG, FAILURE_TYPE_SLOW = 0, 1, 4, 5
DEGRADED_MOTOR_EFFICIENCY = 0.5  # thrust share a motor keeps after INJECT_FAILURE type SLOW or WRONG


class InputShare:
    """A budget of wall time for link input: ``share`` of every wall second, at most ``burst_s`` saved up. Under a
    flood the loop stops reading input when it is spent (the kernel holds or drops the rest), so the physics, the
    streams and the heartbeat always get the remaining time."""

    def __init__(self, share: float = INPUT_SHARE, burst_s: float = INPUT_BURST_WALL_S) -> None:
        self.share, self.burst_s = share, burst_s
        self.tokens_s = burst_s
        self._t = time.monotonic()
        self.denied = 0  # polls skipped because the budget was spent

    def allow(self, now: float) -> bool:
        self.tokens_s = min(self.burst_s, self.tokens_s + (now - self._t) * self.share)
        self._t = now
        if self.tokens_s > 0.0:
            return True
        self.denied += 1
        return False

    def spend(self, seconds: float) -> None:
        self.tokens_s -= seconds

    def wait_s(self) -> float:
        """Wall time until input may be read again (0 when it may now)."""
        now = time.monotonic()
        self.tokens_s = min(self.burst_s, self.tokens_s + (now - self._t) * self.share)
        self._t = now
        return 0.0 if self.tokens_s > 0.0 else -self.tokens_s / self.share + 1e-4


class _Input(NamedTuple):
    """A datagram read from a MAVLink socket, waiting for the physics step it acts at."""

    due_steps: int  # the step count the schedule asked for when it arrived
    endpoint: MavlinkEndpoint
    data: bytes
    addr: tuple[str, int]
    wall_s: float  # monotonic time it arrived (kernel receive time; the time it was read without one)


@dataclass
class VehicleConfig:
    """Everything one vehicle process needs; ports of 0 on the local side mean 'any free port'."""

    airframe: Airframe
    instance: int = 0
    speed_factor: float = 1.0
    home: GeoPoint = DEFAULT_HOME
    bind_host: str = "127.0.0.1"
    partner_host: str = "127.0.0.1"  # where the API and GCS partners are (MAVSDK, the ground station)
    learn_peer: bool = False  # API link: the first sender of a valid frame becomes the partner, once (udpout clients)
    signing_key: bytes | None = None  # MAVLink 2 signing on the API and GCS links: unsigned input is dropped
    api_port: int | None = None  # where MAVSDK listens; default 14540 + instance
    local_port: int | None = None  # default 14580 + instance
    gcs_port: int | None = None  # default 14550; 0 disables the GCS link
    gcs_local_port: int | None = None  # default 18570 + instance
    gcs_host: str = "127.0.0.1"  # where the GCS link sends (QGroundControl's host)
    params_file: Path | None = None  # a QGroundControl .params file applied at boot, before ``params``
    truth_port: int | None = None
    lockstep_port: int | None = None  # the orchestrator's clock port on 127.0.0.1; None = paced by speed_factor
    start_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw_rad: float = 0.0
    params: dict[str, float] = field(default_factory=dict)
    faults: tuple[FaultSpec, ...] = ()  # applied by the vehicle itself (sitl_peg.faults.VEHICLE_KINDS)
    fault_seed: int = 0  # with the instance, seeds every random draw of the faults

    def __post_init__(self) -> None:
        if not 0 <= self.instance <= 253:
            raise ValueError(f"instance must be in 0..253 (sysid = instance + 1), got {self.instance}")
        if not (math.isfinite(self.speed_factor) and 0 < self.speed_factor <= MAX_SPEED_FACTOR):
            raise ValueError(f"speed_factor must be in (0, {MAX_SPEED_FACTOR:g}], got {self.speed_factor}")
        for name in ("api_port", "local_port", "gcs_port", "gcs_local_port", "truth_port", "lockstep_port"):
            v = getattr(self, name)
            if v is not None and not 0 <= v <= 65535:
                raise ValueError(f"{name} must be in 0..65535, got {v}")
        if self.api_port == 0 or self.truth_port == 0 or self.lockstep_port == 0:
            raise ValueError("api_port, truth_port and lockstep_port name the peer's port and cannot be 0")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {len(self.signing_key)}")
        if len(self.start_ned_m) != 3 or not all(math.isfinite(v) for v in self.start_ned_m):
            raise ValueError(f"start_ned_m must be three finite numbers, got {self.start_ned_m!r}")

    @property
    def system_id(self) -> int:
        return self.instance + 1


@dataclass
class ComponentCpu:
    """CPU time (thread time, s) per part of the vehicle, measured when the vehicle is built with
    ``profile_components``; the rest of the process's CPU time is the loop itself (select, wake-ups, pacing)."""

    physics_s: float = 0.0  # QuadrotorPhysics.step
    cascade_s: float = 0.0  # ControlCascade.update_floats
    commander_s: float = 0.0  # Commander.update + battery
    link_input_s: float = 0.0  # receive, parse and act on MAVLink (and clock) input
    streams_s: float = 0.0  # per-step link service: telemetry encode + send, wall duties, REACHED

    def as_dict(self) -> dict[str, float]:
        return {k: round(v, 6) for k, v in self.__dict__.items()}


@dataclass
class LoopStats:
    steps: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    overruns: int = 0
    cpu_time_s: float = 0.0
    wakes: int = 0  # returns from select (paced and lockstep)
    grants: int = 0  # lockstep grants served
    components: ComponentCpu | None = None

    @property
    def real_time_factor(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else float("nan")


class Vehicle:
    """Physics + cascade + commander + link, stepped by :meth:`step` or run by :meth:`run` (paced or lockstep)."""

    def __init__(self, cfg: VehicleConfig, profile_components: bool = False) -> None:
        self.cfg = cfg
        af = cfg.airframe
        self.dt_s = PHYSICS_STEP_US / 1e6
        start = tuple(float(x) for x in cfg.start_ned_m)
        self.sim = SimVehicle(af, system_id=cfg.system_id, start_ned_m=start, start_yaw_rad=cfg.start_yaw_rad)  # type: ignore[arg-type]
        """Physics, cascade, commander and battery, stepped by :meth:`_advance` (the in-process fleet's vehicle)."""
        self.params = self.sim.params
        if SYS_FAILURE_EN.name not in self.params:
            self.params.add(SYS_FAILURE_EN)
        self.params.set("SIM_SPEED_FACTOR", min(cfg.speed_factor, 100.0))
        if cfg.params_file is not None:
            self._load_params_file(cfg.params_file)
        for name, value in cfg.params.items():
            if name not in self.params:
                raise ValueError(f"--param {name}: unknown parameter")
            if name == "MAV_SYS_ID" and value != cfg.system_id:
                raise ValueError(f"--param MAV_SYS_ID={value:g}: the system id is --instance + 1 = {cfg.system_id}")
            try:
                self.params.set(name, value)
            except ValueError as exc:
                raise ValueError(f"--param {name}={value}: {exc}") from exc
        self.physics = self.sim.physics
        self.cascade = self.sim.cascade
        self.commander = self.sim.commander
        self.counters = RejectCounters()
        rate_log = RateLimitedLog(logging.getLogger("sitl_peg.link"))
        i = cfg.instance
        host = cfg.bind_host
        self.rate_log = rate_log
        partner = cfg.partner_host
        api_remote = None if cfg.learn_peer else (partner, 14540 + i if cfg.api_port is None else cfg.api_port)
        api = MavlinkEndpoint(
            "api", host, 14580 + i if cfg.local_port is None else cfg.local_port, api_remote,
            cfg.system_id, 1, self.counters, rate_log, learn_peer=cfg.learn_peer, signing_key=cfg.signing_key, link_id=0,
        )  # fmt: skip
        gcs = None
        gcs_port = 14550 if cfg.gcs_port is None else cfg.gcs_port
        if gcs_port != 0:
            gcs = MavlinkEndpoint(
                "gcs", host, 18570 + i if cfg.gcs_local_port is None else cfg.gcs_local_port,
                (cfg.gcs_host, gcs_port), cfg.system_id, 1, self.counters, rate_log, signing_key=cfg.signing_key, link_id=1,
            )  # fmt: skip
        truth = None
        if cfg.truth_port is not None:
            truth = MavlinkEndpoint(
                "truth", "127.0.0.1", 0, ("127.0.0.1", cfg.truth_port), cfg.system_id, 1, self.counters, rate_log
            )
        self.link = AutopilotLink(
            system_id=cfg.system_id,
            component_id=1,
            commander=self.commander,
            params=self.params,
            home=cfg.home,
            kinematics_fn=self.physics.kinematics,
            accel_fn=lambda: self.physics.acceleration_ned_mps2,
            motors_fn=lambda: self.motors,
            api=api,
            gcs=gcs,
            truth=truth,
            counters=self.counters,
            rate_log=rate_log,
            cascade=self.cascade,
        )
        self.link.failure_injector = self._inject_failure
        self.faults: VehicleFaults | None = None
        if cfg.faults:
            self._fault_state()  # built now: the link and telemetry faults are wired into the link here
        self.clock: LockstepClockEndpoint | None = None
        self._rx_stamped = False
        if cfg.lockstep_port is not None:
            self.clock = LockstepClockEndpoint(cfg.lockstep_port, cfg.system_id, self.counters, rate_log)
            self.link.wall_keepalive_s = LOCKSTEP_KEEPALIVE_WALL_S
        else:
            # paced input is stamped with its kernel arrival time (turned on early: the kernel enables it lazily)
            self._rx_stamped = all(lk.endpoint.enable_receive_timestamps() for lk in self.link.links)
            if cfg.speed_factor < 1.0:
                self.link.wall_keepalive_s = 1.0
        self.stats = LoopStats()
        self.input_share = InputShare()
        self._stop = False
        if profile_components:
            self.stats.components = ComponentCpu()
            self._time_components(self.stats.components)
            self._run_steps = self._run_steps_timed  # type: ignore[method-assign]
            self._handle_ready = self._handle_ready_timed  # type: ignore[method-assign]
            self._dispatch_input = self._dispatch_input_timed  # type: ignore[method-assign]
        self._next_report_wall_s = 0.0
        self._reported_total = 0

    def _load_params_file(self, path: Path) -> None:
        """Apply a QGC .params file: known names are set, unknown ones (a real PX4 has ~1000) are skipped."""
        res = apply_param_entries(self.params, parse_qgc_params(path), skip=("MAV_SYS_ID",))
        log.info("%s: %d parameters set, %d unknown here skipped", path, len(res.applied), len(res.unknown))
        for problem in res.rejected:
            log.warning("%s: %s", path, problem)
        for note in res.clamped:
            log.warning("%s: %s", path, note)

    # ----------------------------------------------------------------------------------- faults
    def _fault_state(self) -> VehicleFaults:
        """The vehicle's fault state (built on first use), wired into the physics step, the link and telemetry."""
        if self.faults is None:
            self.faults = f = VehicleFaults(self.cfg.faults, [self.cfg.fault_seed, self.cfg.instance])
            if f.has_link:
                imp = LinkImpairment(f, lambda: self.t_s)
                self.link.impairment = imp
                for lk in self.link.links:
                    lk.endpoint.impairment = imp
            if f.has_gnss:
                self.link.gnss_filter = f.gnss
            if f.has_physics:
                self.sim.faults = f  # applied every physics step
        return self.faults

    def _inject_failure(self, unit: int, failure_type: int, instance: int) -> Outcome:
        """MAV_CMD_INJECT_FAILURE, as PX4 takes it: only with SYS_FAILURE_EN = 1; motors (instance 1..4, 0 = all:
        OFF stops it, SLOW/WRONG leave DEGRADED_MOTOR_EFFICIENCY of its thrust, OK restores it) and GPS (OFF: no
        position fix in the telemetry, OK restores it)."""
        if int(self.params.get("SYS_FAILURE_EN")) != 1:
            return Outcome(CommandResult.DENIED, "failure injection disabled (SYS_FAILURE_EN = 0)")
        f = self._fault_state()
        if unit == FAILURE_UNIT_SYSTEM_MOTOR:
            if not 0 <= instance <= 4:
                return Outcome(CommandResult.DENIED, f"motor instance {instance} is not 0..4")
            levels = {FAILURE_TYPE_OK: 1.0, FAILURE_TYPE_OFF: 0.0, FAILURE_TYPE_SLOW: DEGRADED_MOTOR_EFFICIENCY,
                      FAILURE_TYPE_WRONG: DEGRADED_MOTOR_EFFICIENCY}  # fmt: skip
            if failure_type not in levels:
                return Outcome(CommandResult.UNSUPPORTED, f"motor failure type {failure_type} not simulated")
            for i in range(4):
                if instance in (0, i + 1):
                    f.injected_efficiency[i] = levels[failure_type]
            self.sim.faults = f
            log.warning("failure injected: motor %s type %d at %.3f s", instance or "all", failure_type, self.t_s)
            return Outcome(CommandResult.ACCEPTED)
        if unit == FAILURE_UNIT_SENSOR_GPS and failure_type in (FAILURE_TYPE_OK, FAILURE_TYPE_OFF):
            f.injected_gnss_off = failure_type == FAILURE_TYPE_OFF
            self.link.gnss_filter = f.gnss
            log.warning("failure injected: GPS type %d at %.3f s", failure_type, self.t_s)
            return Outcome(CommandResult.ACCEPTED)
        return Outcome(CommandResult.UNSUPPORTED, f"failure unit {unit} type {failure_type} not simulated")

    @property
    def api_local_port(self) -> int:
        return self.link.links[0].endpoint.local_port

    @property
    def t_us(self) -> int:
        """Sim time since boot in microseconds (exact)."""
        return self.steps * PHYSICS_STEP_US

    @property
    def t_s(self) -> float:
        """Sim time since boot in seconds."""
        return self.steps * self.dt_s

    # ----------------------------------------------------------------------------------- stepping
    @property
    def steps(self) -> int:
        """Physics steps run since boot: sim time is ``steps`` x 4000 us."""
        return self.sim.steps

    @property
    def motors(self) -> Sequence[float]:
        """The last step's four motor commands in [0, 1] (PX4 order)."""
        return self.sim.motors

    def _advance(self) -> None:
        """One physics period without the link: commander -> cascade -> physics -> battery (plain floats)."""
        self.sim.step()

    def step(self, wall_s: float = 0.0) -> None:
        """One physics period, then the link's scheduled output at the new sim time and its wall-clock duties."""
        self._advance()
        self.stats.steps += 1
        self.link.service(self.steps * self.dt_s, wall_s)
        self.link.poll_wall(wall_s)

    def _run_steps(self, n: int, wall_s: float) -> None:
        """``n`` physics periods back to back, each followed by the link's output due at its sim time; what they
        queued leaves after the last (one datagram per link: the steps take microseconds of wall time, and every
        frame carries its own sim time)."""
        link = self.link
        dt = self.dt_s
        for _ in range(n):
            self._advance()
            link.service(self.steps * dt, wall_s, flush=False)
        link.flush()
        self.stats.steps += n

    def _run_steps_timed(self, n: int, wall_s: float) -> None:
        """:meth:`_run_steps` with the link's per-step output timed into ``stats.components`` (the vehicle's own
        parts are timed by the wrappers :meth:`_time_components` put on them)."""
        comp = self.stats.components
        assert comp is not None
        clock = time.thread_time
        dt = self.dt_s
        link = self.link
        for _ in range(n):
            self._advance()
            t0 = clock()
            link.service(self.steps * dt, wall_s, flush=False)
            comp.streams_s += clock() - t0
        t0 = clock()
        link.flush()
        comp.streams_s += clock() - t0
        self.stats.steps += n

    def _time_components(self, comp: ComponentCpu) -> None:
        """Wrap the physics step, the cascade and the commander (with the battery) of this vehicle so that each
        call adds its thread CPU time to ``comp``: the profiled vehicle steps the same :meth:`SimVehicle.step`."""
        clock = time.thread_time

        def timed(fn: Any, field: str) -> Any:
            def call(*args: Any, **kwargs: Any) -> Any:
                t0 = clock()
                try:
                    return fn(*args, **kwargs)
                finally:
                    setattr(comp, field, getattr(comp, field) + clock() - t0)

            return call

        sim = self.sim
        sim.physics.step = timed(sim.physics.step, "physics_s")  # type: ignore[method-assign]
        sim.cascade.update_floats = timed(sim.cascade.update_floats, "cascade_s")  # type: ignore[method-assign]
        sim.commander.update = timed(sim.commander.update, "commander_s")  # type: ignore[method-assign]
        sim.commander.battery.update = timed(sim.commander.battery.update, "commander_s")  # type: ignore[method-assign]

    def _dispatch_input_timed(self, inbox: deque[_Input], steps: int) -> None:
        comp = self.stats.components
        assert comp is not None
        t0 = time.thread_time()
        Vehicle._dispatch_input(self, inbox, steps)
        comp.link_input_s += time.thread_time() - t0

    def _handle_ready_timed(
        self, ready: list[Any], eps: dict[int, MavlinkEndpoint], wall_s: float, budgeted: bool = True
    ) -> None:
        comp = self.stats.components
        assert comp is not None
        t0 = time.thread_time()
        Vehicle._handle_ready(self, ready, eps, wall_s, budgeted)
        comp.link_input_s += time.thread_time() - t0

    def stop(self) -> None:
        self._stop = True

    def _max_steps(self, max_sim_time_s: float | None) -> int | None:
        if max_sim_time_s is None:
            return None
        return max(0, math.ceil(max_sim_time_s * 1e6 / PHYSICS_STEP_US - 1e-6))

    def run(self, max_sim_time_s: float | None = None) -> LoopStats:
        """Run until :meth:`stop` (or a signal) or ``max_sim_time_s``: paced, or lockstep with a clock port."""
        mono = time.monotonic
        start_wall = mono()
        cpu0 = time.process_time()
        max_steps = self._max_steps(max_sim_time_s)
        try:
            if self.clock is not None:
                self._run_lockstep(max_steps)
            else:
                self._run_paced(max_steps)
        finally:
            self.stats.sim_time_s = self.t_s
            self.stats.wall_time_s = mono() - start_wall
            self.stats.cpu_time_s = time.process_time() - cpu0
        return self.stats

    def _handle_ready(self, ready: list[Any], eps: dict[int, MavlinkEndpoint], wall_s: float, budgeted: bool = True) -> None:
        """Act on the input waiting on the ready sockets; ``budgeted``: only while the input share allows (the read
        before a lockstep grant is not: a setpoint sent before the grant must act from its first step, in every run)."""
        share = self.input_share
        t0 = time.monotonic()
        if budgeted and not share.allow(t0):
            return
        t_s = self.t_s
        for fd in ready:
            ep = eps.get(fd)
            if ep is not None:
                self.link.handle_input(ep, t_s, wall_s)
        share.spend(time.monotonic() - t0)

    def _poll_input(self, fds: list[int], eps: dict[int, MavlinkEndpoint], wall_s: float) -> None:
        """Handle MAVLink input that is waiting now, without sleeping."""
        ready, _, _ = select.select(fds, [], [], 0)
        if ready:
            self._handle_ready(ready, eps, wall_s)

    def _report_rejects(self, wall_s: float) -> None:
        if wall_s >= self._next_report_wall_s:
            self._next_report_wall_s = wall_s + 10.0
            total = self.counters.total()
            if total != self._reported_total:
                self._reported_total = total
                log.warning("rejected input so far: %s", json.dumps(self.counters.as_dict()))

    # -------------------------------------------------------------------------------------- paced
    def _run_paced(self, max_steps: int | None) -> None:
        """Sim time = speed_factor x wall time; wake only when work is due (see the module docstring).

        Input does not wake the loop: on every wake the datagrams that arrived are read with their kernel arrival
        times, stamped with the step count the schedule asked for at that instant, and acted on exactly there
        while the due steps run."""
        dt_wall = self.dt_s / self.cfg.speed_factor
        link = self.link
        fds = link.fds()
        eps = {fd: ep for fd in fds if (ep := link.endpoint_for_fd(fd)) is not None}
        stamped = self._rx_stamped
        mono = time.monotonic
        stats = self.stats
        inbox: deque[_Input] = deque()
        # the step that takes the step count from n to n + 1 is due at wall0 + (n - steps0) * dt_wall
        wall0 = mono()
        steps0 = self.steps
        self._next_report_wall_s = wall0 + 10.0
        self._reported_total = 0
        inv_step = 1e6 / PHYSICS_STEP_US

        def scheduled(now: float) -> int:
            """Step count the schedule asks for at wall time ``now``."""
            n = steps0 + math.floor((now - wall0) / dt_wall) + 1
            return n if max_steps is None or n < max_steps else max_steps

        while not self._stop:
            if max_steps is not None and self.steps >= max_steps:
                break
            now = mono()
            due = scheduled(now)
            if due > self.steps:
                if now - (wall0 + (self.steps - steps0) * dt_wall) > MAX_LAG_WALL_S:
                    stats.overruns += 1  # cannot keep up: run slower than asked rather than skip or burst
                    wall0, steps0 = now, self.steps
                    due = scheduled(now)
                    for i, item in enumerate(inbox):  # input stamped on the old schedule acts now
                        if item.due_steps > self.steps:
                            inbox[i] = item._replace(due_steps=self.steps)
                self._read_input(eps, inbox, scheduled, now, stamped)
                end = min(due, self.steps + PACED_BATCH_STEPS)
                self._steps_with_input(end, inbox)
                if end < due:  # still behind: the next batch reads input again first
                    link.poll_wall(now)
                    continue
            else:
                self._read_input(eps, inbox, scheduled, now, stamped)
            self._dispatch_input(inbox, self.steps)
            link.poll_wall(now)
            self._report_rejects(now)
            # on schedule: sleep until the step at which output is due, a wall duty, the sleep cap, or input
            next_due_s = link.next_due_s()
            # step count at which a stream is due (every stream stopped: only the sleep cap wakes the loop)
            n_due = math.ceil((next_due_s - 1e-9) * inv_step) if next_due_s < math.inf else self.steps + (1 << 40)
            if n_due <= self.steps:
                n_due = self.steps + 1
            if max_steps is not None and n_due > max_steps:
                n_due = max_steps
            wake = wall0 + (n_due - 1 - steps0) * dt_wall
            wake = min(wake, link.next_wall_due_s(), now + MAX_SLEEP_WALL_S)
            timeout = wake - mono()
            if timeout > 0.0:
                if stamped or self.input_share.wait_s() > 0.0:
                    time.sleep(timeout)
                else:  # no kernel arrival times: wake on input to note when it came
                    select.select(fds, [], [], timeout)
            stats.wakes += 1

    def _read_input(
        self, eps: dict[int, MavlinkEndpoint], inbox: deque[_Input], scheduled: Any, now: float, stamped: bool
    ) -> None:
        """Read the datagrams waiting on the MAVLink sockets into ``inbox``, each stamped with the step count
        ``scheduled`` gives for its arrival (kernel time mapped to the monotonic clock; never later than now)."""
        if len(inbox) >= MAX_INBOX or not self.input_share.allow(now):
            return  # a flood: leave the rest to the kernel (it drops what overflows its buffer)
        t0 = time.monotonic()
        due_now = scheduled(now)
        to_mono = now - time.time() if stamped else 0.0
        for ep in eps.values():
            for data, addr, arrival in ep.read_datagrams():
                due, wall = due_now, now
                if arrival is not None:
                    wall = min(now, arrival + to_mono)
                    due = scheduled(wall)
                inbox.append(_Input(due, ep, data, addr, wall))
        self.input_share.spend(time.monotonic() - t0)

    def _steps_with_input(self, end_steps: int, inbox: deque[_Input]) -> None:
        """Run physics up to ``end_steps``, acting on each input at the step count it is stamped with."""
        while True:
            if inbox:
                self._dispatch_input(inbox, self.steps)
            n = end_steps - self.steps
            if n <= 0:
                return
            if inbox:
                n = min(n, max(1, inbox[0].due_steps - self.steps))
            self._run_steps(n, time.monotonic())

    def _dispatch_input(self, inbox: deque[_Input], steps: int) -> None:
        """Act on the input stamped at or before ``steps`` (the sim time it acts at is the current one)."""
        if not inbox or inbox[0].due_steps > steps:
            return
        link = self.link
        t_s = self.t_s
        t0 = time.monotonic()
        while inbox and inbox[0].due_steps <= steps:
            item = inbox.popleft()
            link.handle_received(item.endpoint, item.data, item.addr, t_s, item.wall_s)
        self.input_share.spend(time.monotonic() - t0)

    # ----------------------------------------------------------------------------------- lockstep
    def _run_lockstep(self, max_steps: int | None) -> None:
        """Sim time advances only through grants (see the module docstring and :mod:`sitl_peg.link.clock`)."""
        clock = self.clock
        assert clock is not None
        link = self.link
        fds = link.fds()
        eps = {fd: ep for fd in fds if (ep := link.endpoint_for_fd(fd)) is not None}
        cfd = clock.fileno()
        all_fds = [*fds, cfd]
        mono = time.monotonic
        self._next_report_wall_s = mono() + 10.0
        self._reported_total = 0
        next_hello = 0.0
        while not self._stop:
            if max_steps is not None and self.steps >= max_steps:
                break
            now = mono()
            if not clock.granted and now >= next_hello:
                clock.send_hello(self.t_us)
                next_hello = now + HELLO_PERIOD_WALL_S
            link.poll_wall(now)
            wake = min(link.next_wall_due_s(), now + 0.5)
            if not clock.granted:
                wake = min(wake, next_hello)
            timeout = wake - now
            wait_fds = all_fds
            if self.input_share.wait_s() > 0.0:  # input budget spent (a flood): only the clock wakes the loop
                wait_fds = [cfd]
                timeout = min(timeout, self.input_share.wait_s())
            ready, _, _ = select.select(wait_fds, [], [], max(0.0, timeout))
            self.stats.wakes += 1
            now = mono()
            if ready:
                self._handle_ready([fd for fd in ready if fd != cfd], eps, now)
                if cfd in ready:
                    for grant in clock.receive():
                        self._serve_grant(grant, max_steps, fds, eps)
                        if self._stop:
                            break
            self._report_rejects(now)

    def _drain_input(self, fds: list[int], eps: dict[int, MavlinkEndpoint]) -> None:
        """Read every MAVLink datagram already waiting (bounded rounds, so a flood cannot hold a grant)."""
        for _ in range(MAX_DRAIN_ROUNDS):
            ready, _, _ = select.select(fds, [], [], 0)
            if not ready:
                return
            self._handle_ready(ready, eps, time.monotonic(), budgeted=False)

    def _await_setpoint(self, key: int, fds: list[int], eps: dict[int, MavlinkEndpoint]) -> None:
        """Read MAVLink input until the setpoint the grant names is in (MAVSDK sends it from its own thread), at
        most SETPOINT_WAIT_WALL_S of wall time (then counted in ``setpoint_waits_timed_out``)."""
        give_up = time.monotonic() + SETPOINT_WAIT_WALL_S
        while self.link.last_setpoint_key != key:
            left = give_up - time.monotonic()
            if left <= 0 or self._stop:
                self.counters.setpoint_waits_timed_out += 1
                self.rate_log.warn("setpoint_wait", f"lockstep: the setpoint a grant named (key {key:#010x}) did not "
                                   f"arrive within {SETPOINT_WAIT_WALL_S:g} s at t = {self.steps * PHYSICS_STEP_US * 1e-6:.3f} s "
                                   f"(last received {self.link.last_setpoint_key:#010x}); stepped without it")  # fmt: skip
                return
            ready, _, _ = select.select(fds, [], [], left)
            if ready:
                self._handle_ready(ready, eps, time.monotonic(), budgeted=False)

    def _serve_grant(self, grant: Grant, max_steps: int | None, fds: list[int], eps: dict[int, MavlinkEndpoint]) -> None:
        """Run up to the granted time (never past it) and answer REACHED; a grant at or before now only re-answers."""
        clock = self.clock
        assert clock is not None
        until_steps, rest_us = divmod(grant.until_us, PHYSICS_STEP_US)
        if rest_us:
            self.counters.clock_invalid += 1  # off the step grid: run to the last whole step before it
        if max_steps is not None and until_steps > max_steps:
            until_steps = max_steps
        self.stats.grants += 1
        if until_steps > self.steps:
            self._drain_input(fds, eps)  # setpoints sent before the grant act from its first step
            if grant.setpoint_key and self.link.last_setpoint_key != grant.setpoint_key:
                self._await_setpoint(grant.setpoint_key, fds, eps)
            mono = time.monotonic
            link = self.link
            while self.steps < until_steps:
                if self._stop:
                    return
                wall = mono()
                self._run_steps(min(LOCKSTEP_BATCH_STEPS, until_steps - self.steps), wall)
                if self.steps < until_steps:
                    self._poll_input(fds, eps, wall)
                    link.poll_wall(wall)
        self._send_reached(grant.seq)

    def _send_reached(self, seq: int) -> None:
        assert self.clock is not None
        phys = self.physics
        c = self.commander
        flags = ClockFlags(0)
        if c.armed:
            flags |= ClockFlags.ARMED
        if c.in_air:
            flags |= ClockFlags.IN_AIR
        if phys.landed:
            flags |= ClockFlags.LANDED
        p, v, q, w = phys.kinematics()
        self.clock.send_reached(seq, self.t_us, self.steps, flags, p, v, q, w, phys.acceleration_ned_mps2.tolist())

    def close(self) -> None:
        self.link.close()
        if self.clock is not None:
            self.clock.close()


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


def parse_param(text: str) -> tuple[str, float]:
    """``--param NAME=VALUE`` (argparse type): the upper-case name and the value as a number."""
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
    p.add_argument("--bind", default="127.0.0.1", help="address the API and GCS sockets bind to (loopback by default)")
    p.add_argument(
        "--partner-host", default="127.0.0.1",
        help="host of the API and GCS partners (MAVSDK, the ground station); only they are listened to",
    )  # fmt: skip
    p.add_argument(
        "--learn-peer", action="store_true",
        help="API link: the first sender of a valid frame becomes the partner, once (for udpout:// clients that send "
        "first); without it the partner is --partner-host:--api-port and nobody else is listened to",
    )  # fmt: skip
    p.add_argument(
        "--signing-key", type=Path, metavar="FILE",
        help="MAVLink 2 signing: sign everything sent, drop (and count) unsigned or badly signed input; FILE holds 64 "
        "hex digits (the key) or a passphrase (its SHA-256 is the key)",
    )  # fmt: skip
    p.add_argument("--api-port", type=int, help="UDP port MAVSDK listens on (default 14540+I)")
    p.add_argument("--local-port", type=int, help="UDP port of the API link here (default 14580+I; 0 any)")
    p.add_argument("--gcs-port", type=int, help="UDP port of the ground station (default 14550; 0 no GCS link)")
    p.add_argument("--gcs-local-port", type=int, help="UDP port of the GCS link here (default 18570+I; 0 any)")
    p.add_argument("--gcs-host", default="127.0.0.1", help="host of the ground station the GCS link sends to")
    p.add_argument("--params", type=Path, metavar="FILE", help="load a QGroundControl .params file at boot (before --param)")
    p.add_argument("--truth-port", type=int, help="stream the simulator truth to 127.0.0.1:PORT at 50 Hz")
    p.add_argument(
        "--lockstep-port", type=int,
        help="lockstep: sim time advances only through GRANTs from the orchestrator's clock socket 127.0.0.1:PORT "
        "(HELLO is sent there; --speed-factor is then not used)",
    )  # fmt: skip
    p.add_argument("--start-ned", type=_parse_start, default=(0.0, 0.0, 0.0), help="start position x,y,z (NED m from home)")
    p.add_argument("--start-yaw-deg", type=float, default=0.0, help="start heading, degrees")
    p.add_argument("--param", type=parse_param, action="append", default=[], metavar="NAME=VALUE", help="set a parameter at boot")
    p.add_argument("--max-sim-time", type=float, help="exit after this many simulated seconds")
    p.add_argument(
        "--fault", action="append", default=[], metavar="KIND:KEY=VALUE,...",
        help="inject a fault (repeatable), as a mission's [[faults]] entry: e.g. link_loss:loss=0.2,direction=both, "
        "link_latency:latency_s=0.1,jitter_s=0.05,at_s=10, link_outage:at_s=5,duration_s=2, wind:wind_ned_mps=3/0/0,"
        "gust_mps=1, motor_degradation:motor=1,efficiency=0.6, gnss_noise:sigma_m=0.5, gnss_dropout:at_s=8,duration_s=3 "
        "(times in sim seconds since boot; vectors a/b/c)",
    )  # fmt: skip
    p.add_argument("--fault-seed", type=int, default=0, help="seed of every random draw of --fault (with the instance)")
    p.add_argument(
        "--setpoint-log", type=Path,
        help="on exit, write one JSON line per accepted SET_POSITION_TARGET_LOCAL_NED: CLOCK_MONOTONIC arrival time "
        "(kernel receive time when paced), the time the loop acted on it, and yaw (the latency benchmark encodes a "
        "sequence number in the yaw)",
    )  # fmt: skip
    p.add_argument(
        "--profile-components", action="store_true",
        help="account CPU time per component (physics, cascade, commander, link input, streams; about 2 us per step) "
        "and report it in the exit summary",
    )  # fmt: skip
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def config_from_args(args: argparse.Namespace) -> VehicleConfig:
    airframe = load_airframe(Path(args.model))
    home = GeoPoint(args.home_lat, args.home_lon, args.home_alt)
    key = load_key(args.signing_key) if args.signing_key is not None else None
    faults = []
    for text in args.fault:
        spec = parse_cli_fault(text)
        if spec.kind not in VEHICLE_KINDS:
            raise FaultError(f"--fault {text}", f"{spec.kind.value} is not applied by the vehicle (it is the orchestrator's)")
        faults.append(spec)
    return VehicleConfig(
        faults=tuple(faults),
        fault_seed=args.fault_seed,
        airframe=airframe,
        instance=args.instance,
        speed_factor=args.speed_factor,
        home=home,
        bind_host=args.bind,
        partner_host=args.partner_host,
        learn_peer=args.learn_peer,
        signing_key=key,
        api_port=args.api_port,
        local_port=args.local_port,
        gcs_port=args.gcs_port,
        gcs_local_port=args.gcs_local_port,
        gcs_host=args.gcs_host,
        params_file=args.params,
        truth_port=args.truth_port,
        lockstep_port=args.lockstep_port,
        start_ned_m=args.start_ned,
        start_yaw_rad=math.radians(args.start_yaw_deg),
        params=dict(args.param),
    )


def _batch_scheduling() -> None:
    """This process under SCHED_BATCH (Linux): scheduled as CPU-bound, it does not preempt a running task when it
    wakes. Kept as it is where the policy does not exist or is refused."""
    policy = getattr(os, "SCHED_BATCH", None)
    if policy is None:
        return
    try:
        os.sched_setscheduler(0, policy, os.sched_param(0))
    except OSError as exc:
        log.info("SCHED_BATCH not applied (%s): scheduled as usual", exc)


def main(argv: Sequence[str] | None = None) -> int:
    """``sitl-peg vehicle``: run until SIGINT/SIGTERM (or --max-sim-time); exit 0, or 2 on bad arguments."""
    parser = build_parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(
        level=args.log_level, stream=sys.stderr, format=f"vehicle{args.instance} %(levelname)s %(name)s: %(message)s"
    )
    try:
        cfg = config_from_args(args)
        vehicle = Vehicle(cfg, profile_components=args.profile_components)
    except (AirframeError, ValueError, OSError) as exc:
        print(f"sitl-peg vehicle: {exc}", file=sys.stderr)
        return 2
    if not cfg.bind_host.startswith(_LOOPBACK_PREFIXES):
        print(f"sitl-peg vehicle: warning: the MAVLink links bind to {cfg.bind_host}, not loopback: other machines can "
              f"reach them{'' if cfg.signing_key else ' (no --signing-key: anyone on the network may send to them)'}",
              file=sys.stderr, flush=True)  # fmt: skip
    if args.max_sim_time is not None and not (math.isfinite(args.max_sim_time) and args.max_sim_time > 0):
        print(f"sitl-peg vehicle: --max-sim-time must be > 0, got {args.max_sim_time}", file=sys.stderr)
        return 2

    def _on_signal(signum: int, _frame: Any) -> None:
        vehicle.stop()

    received: list[tuple[float, float, float]] = []
    if args.setpoint_log is not None:

        def _record(msg: Any, wall_s: float) -> None:
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                received.append((wall_s, time.monotonic(), float(msg.yaw)))

        vehicle.link.setpoint_observer = _record

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    if cfg.lockstep_port is not None:
        _batch_scheduling()
    # one line on stdout tells a parent process which ports were bound (useful with port 0)
    ready: dict[str, Any] = {"event": "ready", "sysid": cfg.system_id, "api_local_port": vehicle.api_local_port}
    if vehicle.clock is not None:
        ready["clock_local_port"] = vehicle.clock.local_port
    print(json.dumps(ready), flush=True)
    try:
        stats = vehicle.run(args.max_sim_time)
    finally:
        vehicle.close()
        if args.setpoint_log is not None:
            with args.setpoint_log.open("w") as fh:
                for wall_s, acted_s, yaw in received:
                    fh.write(json.dumps({"recv_monotonic_s": wall_s, "acted_monotonic_s": acted_s, "yaw_rad": yaw}) + "\n")
    summary = {
        "event": "exit",
        "sim_time_s": round(stats.sim_time_s, 3),
        "wall_time_s": round(stats.wall_time_s, 3),
        "real_time_factor": round(stats.real_time_factor, 3),
        "overruns": stats.overruns,
        "cpu_time_s": round(stats.cpu_time_s, 3),
        "steps": vehicle.steps,
        "wakes": stats.wakes,
        "clock": "lockstep" if vehicle.clock is not None else "paced",
        "grants": stats.grants,
        "input_polls_deferred": vehicle.input_share.denied,
        "warning_lines": vehicle.rate_log.lines,
        **({"components_cpu_s": stats.components.as_dict()} if stats.components is not None else {}),
        **({"faults": vehicle.faults.stats()} if vehicle.faults is not None else {}),
        "rejects": vehicle.counters.as_dict(),
    }
    print(json.dumps(summary), file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
