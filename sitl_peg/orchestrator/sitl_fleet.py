"""The SITL fleet: vehicle processes (or external autopilots) driven through one MAVSDK client each.

Clocks:

- ``lockstep`` (default when the orchestrator starts the vehicles): the orchestrator owns sim time and grants it
  to every vehicle process over the clock channel (:mod:`sitl_peg.link.clock`), one tick at a time; a tick ends
  when every vehicle has reached it and MAVSDK has delivered the telemetry the vehicles sent at that time. The
  referee judges from the exact state each vehicle returns with its ``REACHED``. MAVSDK keeps working while sim
  time waits (the vehicles keep answering and send wall-clock heartbeats).
- ``wall``: every vehicle runs sim time = wall time x speed factor by itself; the orchestrator follows with its
  own :class:`SimClock`. Used for ``--connect`` (external autopilots: the referee then judges from telemetry)
  and for rehearsals at 1x. A watchdog thread puts every vehicle in HOLD when the event loop stalls (MAVSDK
  re-sends the last setpoint by itself, so the vehicle alone would never notice).

Set-up (processes, MAVSDK connection, health, telemetry rates, then :func:`~sitl_peg.orchestrator.session.bring_up`)
and teardown (landing, closing MAVSDK, stopping the processes) are :meth:`SitlFleet.session`.
"""

from __future__ import annotations

import asyncio
import math
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable, Mapping, Sequence
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import psutil

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.link import clock as wire
from sitl_peg.link.geo import GeoPoint
from sitl_peg.link.relay import MavlinkRelay
from sitl_peg.orchestrator.fleet import (
    AccelerationSetpoint,
    AttitudeSetpoint,
    ClockMode,
    FleetCommandError,
    JudgeSource,
    ObservedState,
    OffboardCommand,
    Pacer,
    PositionSetpoint,
    PositionVelocityAccelerationSetpoint,
    TruthState,
    VehicleHealth,
    do_nothing,
)
from sitl_peg.orchestrator.mavsdk_vehicle import DaemonThreadExecutor, MavsdkVehicle, route_mavsdk_log
from sitl_peg.orchestrator.processes import FleetError, VehicleLaunch, VehicleProcesses, free_udp_ports
from sitl_peg.orchestrator.sinks import NullSink, RunSink, StatusChanged, TelemetrySampled, TextLogged, TruthSampled
from sitl_peg.orchestrator.truth import TruthReceiver, TruthSample
from sitl_peg.sim_vehicle import PHYSICS_RATE_HZ, PHYSICS_STEP_US

#: a common multiple of every stream period the vehicle sends (1 Hz, 0.5 Hz, 5 Hz, 10 Hz, 50 Hz)
STREAM_PHASE_S = 2.0
#: lockstep: the sim time at which set-up starts once every vehicle is healthy (a multiple of STREAM_PHASE_S). Until
#: then sim time runs at the set-up pace while MAVSDK connects, which takes wall time that varies from run to run
#: (health is seen at 2-4 s of sim time on an idle machine, 2 s of wall time to connect would reach 20 s);
#: starting set-up at one fixed sim time makes every run from there on the same. A run whose vehicles got healthy
#: later starts at the next multiple of STREAM_PHASE_S instead, and says so.
SETUP_START_S = 20.0
#: set-up and teardown never run sim time faster than this (MAVSDK commands take wall time: a 10 s sim timeout,
#: e.g. PX4's auto-disarm after arming, must not pass between two of them)
SETUP_SPEED_CAP = 10.0


class SimClock:
    """Wall-clock mode: sim seconds = (wall monotonic - start) x speed factor."""

    def __init__(self, speed_factor: float, start_wall_s: float | None = None) -> None:
        if not (speed_factor > 0 and math.isfinite(speed_factor)):
            raise ValueError(f"speed_factor must be a positive finite number, got {speed_factor!r}")
        self.speed_factor = float(speed_factor)
        self.start_wall_s = time.monotonic() if start_wall_s is None else float(start_wall_s)

    def now(self) -> float:
        return (time.monotonic() - self.start_wall_s) * self.speed_factor

    def wall_period(self, sim_period_s: float) -> float:
        return sim_period_s / self.speed_factor


class LoopWatchdog:
    """A thread that notices when the event loop stops running (a blocking call, a hang) and calls
    ``on_stall(age_wall_s)`` once per stall."""

    def __init__(self, on_stall: Callable[[float], None], stall_wall_s: float, beat_wall_s: float = 0.05) -> None:
        if not (stall_wall_s > beat_wall_s > 0):
            raise ValueError(f"need stall_wall_s > beat_wall_s > 0, got {stall_wall_s}, {beat_wall_s}")
        self.on_stall = on_stall
        self.stall_wall_s = stall_wall_s
        self.beat_wall_s = beat_wall_s
        self.stalls = 0
        self._beat = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._task: asyncio.Task[None] | None = None

    async def _heartbeat(self) -> None:
        while True:
            self._beat = time.monotonic()
            await asyncio.sleep(self.beat_wall_s)

    def _watch(self) -> None:
        fired = False
        while not self._stop.wait(self.beat_wall_s):
            age = time.monotonic() - self._beat
            if age > self.stall_wall_s and not fired:
                fired = True
                self.stalls += 1
                try:
                    self.on_stall(age)
                except Exception:  # noqa: BLE001 - the watchdog must survive whatever it calls
                    pass
            elif age <= self.stall_wall_s:
                fired = False

    def start(self) -> None:
        self._beat = time.monotonic()
        self._task = asyncio.create_task(self._heartbeat(), name="watchdog-heartbeat")
        self._thread = threading.Thread(target=self._watch, name="loop-watchdog", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._task is not None:
            self._task.cancel()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


class RepeatLimiter:
    """Lets a repeated line through at most ``burst`` times per ``window_wall_s`` (lines are alike when their first
    ``key_chars`` characters are); the next line let through says how many were held back. A dead link makes MAVSDK
    repeat the same warning thousands of times, which must not flood the log."""

    def __init__(self, burst: int = 3, window_wall_s: float = 10.0, key_chars: int = 48) -> None:
        self.burst, self.window_wall_s, self.key_chars = burst, window_wall_s, key_chars
        self._seen: dict[str, tuple[float, int, int]] = {}  # key -> (window start, admitted, suppressed)
        self._reported: dict[str, int] = {}  # key -> lines held back whose count was already said on a later line
        self._lock = threading.Lock()

    def admit(self, text: str) -> str | None:
        key = text[: self.key_chars]
        now = time.monotonic()
        with self._lock:
            start, admitted, suppressed = self._seen.get(key, (now, 0, 0))
            if now - start > self.window_wall_s:
                start, admitted = now, 0
            if admitted >= self.burst:
                self._seen[key] = (start, admitted, suppressed + 1)
                return None
            self._seen[key] = (start, admitted + 1, 0)
            if suppressed:
                self._reported[key] = self._reported.get(key, 0) + suppressed
        return text + (f" (+{suppressed} similar suppressed)" if suppressed else "")

    def summary(self) -> str:
        """One line for the end of the run: every kind of line held back, with how often it came ("" if none)."""
        with self._lock:
            totals = dict(self._reported)
            for key, (_, _, suppressed) in self._seen.items():
                if suppressed:
                    totals[key] = totals.get(key, 0) + suppressed
        if not totals:
            return ""
        parts = [f"{n} x {key!r}" for key, n in sorted(totals.items(), key=lambda kv: -kv[1])[:5]]
        more = f" and {len(totals) - 5} more kinds" if len(totals) > 5 else ""
        return f"{sum(totals.values())} repeated MAVSDK lines were held back: " + ", ".join(parts) + more


# ----------------------------------------------------------------------------------------------- lockstep clock
class _ClockProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: LockstepClock) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.owner._on_datagram(data, addr)


class LockstepClock:
    """The orchestrator's end of the clock channel: one UDP socket for every vehicle, grants and their answers.

    Each vehicle says HELLO from its clock port (its sysid names it); :meth:`advance_to` sends every vehicle a
    GRANT and waits for each REACHED, re-sending a grant whose answer is overdue; a vehicle that does not answer
    within ``lost_after_wall_s`` is declared lost (its truth stays at the last answer) and no longer waited for."""

    def __init__(self, sysids: Mapping[str, int], resend_wall_s: float = 0.25, lost_after_wall_s: float = 15.0,
                 dead: Callable[[str], str] = lambda name: "") -> None:  # fmt: skip
        self.sysids = dict(sysids)
        self.dead = dead  # why a vehicle can no longer answer ("" while it can), e.g. its process exited
        self._by_sysid = {v: k for k, v in self.sysids.items()}
        self.resend_wall_s = resend_wall_s
        self.lost_after_wall_s = lost_after_wall_s
        self.port = 0
        self._transport: asyncio.DatagramTransport | None = None
        self._peers: dict[str, tuple[str, int]] = {}
        self._hello = {n: asyncio.Event() for n in self.sysids}
        self.reached: dict[str, wire.Reached] = {}
        self._waiters: dict[str, asyncio.Future[None]] = {}
        self._target_us: dict[str, int] = {}
        self._seq = 0
        self._setpoint_keys: dict[str, int] = {}  # per vehicle, the setpoint the current grant waits for
        self.lost: dict[str, str] = {}
        self.rejected = 0
        self.granted_us = 0

    async def open(self) -> int:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(lambda: _ClockProtocol(self), local_addr=("127.0.0.1", 0))
        self._transport = transport  # type: ignore[assignment]
        self.port = int(transport.get_extra_info("sockname")[1])
        return self.port

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        for f in self._waiters.values():
            if not f.done():
                f.cancel()

    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            msg = wire.decode(data)
        except wire.ClockDecodeError:
            self.rejected += 1
            return
        name = self._by_sysid.get(getattr(msg, "sysid", -1))
        if name is None or addr[0] != "127.0.0.1":
            self.rejected += 1
            return
        if isinstance(msg, wire.Hello):
            if name not in self._peers:
                self._peers[name] = addr
                self._hello[name].set()
            return
        if addr != self._peers.get(name) or not isinstance(msg, wire.Reached):
            self.rejected += 1
            return
        self.reached[name] = msg
        fut = self._waiters.get(name)
        if fut is not None and not fut.done() and msg.t_us >= self._target_us.get(name, 0):
            fut.set_result(None)

    async def wait_hello(self, name: str, timeout_wall_s: float) -> None:
        try:
            await asyncio.wait_for(self._hello[name].wait(), timeout_wall_s)
        except TimeoutError:
            raise FleetCommandError(f"vehicle {name!r}: no lockstep HELLO within {timeout_wall_s:.0f} s") from None

    async def advance_to(
        self, t_us: int, setpoint_keys: Mapping[str, int] | None = None, while_waiting: Callable[[], None] = do_nothing
    ) -> None:
        """Grant ``t_us`` to every live vehicle and wait for all of them to get there; ``setpoint_keys``: per
        vehicle, the setpoint its grant waits for (see :mod:`sitl_peg.link.clock`). ``while_waiting()`` runs
        once the grants are out, while the vehicles step (a sink's deferred work)."""
        self._setpoint_keys = dict(setpoint_keys or {})
        if t_us <= self.granted_us and all(self.reached.get(n) and self.reached[n].t_us >= t_us for n in self._live()):
            return
        self.granted_us = max(self.granted_us, t_us)
        self._seq += 1
        loop = asyncio.get_running_loop()
        names = self._live()
        for n in names:
            self._target_us[n] = t_us
            r = self.reached.get(n)
            if r is not None and r.t_us >= t_us:
                continue
            self._waiters[n] = loop.create_future()
            self._grant(n)
        pending = {n: f for n, f in self._waiters.items() if n in names and not f.done()}
        if pending:
            while_waiting()
        started = time.monotonic()
        while pending:
            await asyncio.wait(pending.values(), timeout=self.resend_wall_s)
            pending = {n: f for n, f in pending.items() if not f.done()}
            if not pending:
                break
            for n in list(pending):
                why = self.dead(n)
                if why:
                    self.lost[n] = why
                    del pending[n]
            if pending and time.monotonic() - started > self.lost_after_wall_s:
                for n in pending:
                    self.lost[n] = f"no answer to a lockstep grant for {self.lost_after_wall_s:.0f} s"
                break
            for n in pending:
                self._grant(n)
        self._waiters.clear()

    def _grant(self, name: str) -> None:
        if self._transport is not None and name in self._peers:
            grant = wire.Grant(self._seq, self._target_us[name], self.sysids[name], self._setpoint_keys.get(name, 0))
            self._transport.sendto(wire.encode_grant(grant), self._peers[name])

    def _live(self) -> list[str]:
        return [n for n in self.sysids if n not in self.lost]


# ----------------------------------------------------------------------------------------------- set-up controls
class _MavsdkControl:
    def __init__(self, fleet: SitlFleet, vehicle: MavsdkVehicle) -> None:
        self.fleet = fleet
        self.v = vehicle
        self.name = vehicle.name

    async def set_param(self, name: str, value: float) -> None:
        if self.v.params_set.get(name) == value:
            return  # already set and confirmed (idempotent set-up steps)
        if isinstance(value, int):
            await self.v.set_param_int(name, value)
        else:
            await self.v.set_param_float(name, float(value))

    async def upload_geofence(self, volume: EngagementVolume, home: GeoPoint) -> None:
        await self.v.upload_geofence(volume, home)

    async def arm(self) -> None:
        await self.v.arm()

    async def takeoff(self, altitude_m: float) -> None:
        await self.v.takeoff(altitude_m, wait=False)

    def took_off(self, altitude_m: float) -> bool:
        return self.v.reached_altitude(altitude_m)

    async def start_offboard(self, position_ned_m: Any, yaw_rad: float) -> None:
        await self.v.start_offboard(position_ned_m, yaw_rad, timeout_s=self.fleet.setup_wall_s(10.0))

    async def land(self) -> None:
        await self.v.land(wait=False)

    async def disarm(self) -> None:
        await self.v.disarm()

    def landed(self) -> bool:
        return not self.v.in_air and not self.v.armed

    def answering(self) -> bool:
        return self.fleet.health(self.name).alive and self.v.connected


# ----------------------------------------------------------------------------------------------- the fleet
@dataclass(frozen=True)
class SitlOptions:
    """How the SITL fleet is started (wall seconds where a network or a process is waited for)."""

    clock: ClockMode = ClockMode.LOCKSTEP
    speed_factor: float = 1.0
    connect: Sequence[str] | None = None  # external autopilots' MAVSDK URLs, one per vehicle in mission order
    output_dir: Path | None = None  # where each vehicle process's output goes
    output_stem: str = "vehicle"
    connect_timeout_s: float = 30.0
    health_timeout_s: float = 60.0
    telemetry_hz: float = 50.0
    telemetry_timeout_s: float = 1.5  # sim seconds without position telemetry = vehicle lost
    #: lockstep: how long a tick waits for MAVSDK's telemetry of that time (a loaded machine delays MAVSDK's callback
    #: thread; waiting keeps the guidance's view, and so the match, the same as on a quiet machine)
    telemetry_catch_up_wall_s: float = 3.0
    loop_stall_timeout_s: float | None = None  # wall clock mode; None = max(1.0, 1 sim-second / speed factor)
    gcs: tuple[str, int] | None = None  # every vehicle's GCS link sends here (None: no GCS link)
    #: MAVLink 2 signing of every vehicle link: the vehicles sign and check, a relay per vehicle signs for MAVSDK
    signing_key: bytes | None = None
    #: extra ``sitl-peg vehicle`` arguments per vehicle name (the faults each vehicle applies itself)
    vehicle_args: Mapping[str, Sequence[str]] = field(default_factory=dict)
    #: lockstep: vehicles whose telemetry a tick does not wait for (an injected downlink fault loses or delays it)
    no_catch_up: frozenset[str] = frozenset()
    #: vehicles whose grants do not wait for the setpoint just sent (a link fault on their uplink loses some by design)
    no_setpoint_sync: frozenset[str] = frozenset()


class SitlFleet:
    """See the module docstring; use :meth:`session`."""

    kind = "sitl"

    def __init__(self, names: Sequence[str], options: SitlOptions, setpoint_hz: float, sink: RunSink | None = None) -> None:
        self.names = tuple(names)
        self.options = options
        self.clock_mode = options.clock
        self.judge = JudgeSource.TELEMETRY if options.connect else JudgeSource.TRUTH
        if options.connect and options.clock is ClockMode.LOCKSTEP:
            raise ValueError("--connect needs --clock wall: external autopilots keep their own time")
        self.sink: RunSink = sink if sink is not None else NullSink()
        steps = max(1, round(PHYSICS_RATE_HZ / setpoint_hz))
        self.tick_s = steps * PHYSICS_STEP_US * 1e-6
        self.vehicles: dict[str, MavsdkVehicle] = {}
        self.controls: dict[str, _MavsdkControl] = {}
        self.processes: VehicleProcesses | None = None
        self.truth_rx: dict[str, TruthReceiver] = {}
        self.clock: LockstepClock | None = None
        self.wall_clock = SimClock(options.speed_factor) if options.clock is ClockMode.WALL else None
        self.pacer = Pacer(options.speed_factor)
        self.setup_pacer = Pacer(min(options.speed_factor, SETUP_SPEED_CAP))
        self._executor = DaemonThreadExecutor()
        self._holds: dict[str, PositionSetpoint | None] = dict.fromkeys(self.names)
        self._free_task: asyncio.Task[None] | None = None
        self._watchdog: LoopWatchdog | None = None
        self._now_us = 0
        self._stepped_setup = False  # lockstep, after health: set-up steps sim time only inside wait_sim
        self._rates_set = False  # every vehicle streams its telemetry at the asked rate: ticks wait for it
        self.telemetry_stale_ticks = 0
        self._last_status: dict[str, tuple[str, bool, bool, bool]] = {}
        self.relays: dict[str, MavlinkRelay] = {}  # signing relays in front of MAVSDK, per vehicle
        self._key_dir: str | None = None

    # ------------------------------------------------------------------ Fleet
    def now_s(self) -> float:
        if self.wall_clock is not None:
            return self.wall_clock.now()
        return self._now_us * 1e-6

    def observe(self, name: str) -> ObservedState:
        v = self.vehicles[name]
        t = v.vehicle_time_s if self.clock is not None else self.now_s()
        return ObservedState(t, v.position_ned_m, v.velocity_ned_mps, v.attitude_q_wxyz)

    def truth(self, name: str) -> TruthState | None:
        if self.clock is not None:
            r = self.clock.reached.get(name)
            return None if r is None else _truth_from_reached(r)
        rx = self.truth_rx.get(name)
        if rx is None or rx.latest is None:
            return None
        s = rx.latest
        return TruthState(self.now_s(), s.position_ned_m, s.velocity_ned_mps, s.attitude_q_wxyz, s.body_rates_radps)

    def _process_gone(self, name: str) -> str:
        """Why the vehicle process cannot answer a grant: exited, or stopped (SIGSTOP); "" while it can."""
        procs = self.processes.processes if self.processes is not None else {}
        if name not in procs:
            return ""
        if not procs[name].alive():
            return "process exited"
        try:
            if psutil.Process(procs[name].pid).status() == psutil.STATUS_STOPPED:
                return "process stopped"
        except psutil.Error:
            return "process exited"
        return ""

    def health(self, name: str) -> VehicleHealth:
        v = self.vehicles[name]
        alive, problem = True, ""
        if self.processes is not None and name in self.processes.processes and not self.processes.processes[name].alive():
            alive, problem = False, "process exited"
        elif self.clock is not None and name in self.clock.lost:
            alive, problem = False, self.clock.lost[name]
        floor = 0.0
        if self.clock is not None:
            age = self.now_s() - v.vehicle_time_s if math.isfinite(v.vehicle_time_s) else math.inf
        else:
            age = v.telemetry_age_wall_s() * self.options.speed_factor
            floor = 0.75 * self.options.speed_factor  # 0.75 s of wall time
        return VehicleHealth(alive, v.connected, v.flight_mode, v.armed, v.in_air, age,
                             problem if not alive else ("" if v.connected else "MAVSDK connection lost"),
                             floor)  # fmt: skip

    def send(self, name: str, command: OffboardCommand) -> None:
        v = self.vehicles[name]
        match command:
            case PositionVelocityAccelerationSetpoint():
                v.send_position_velocity_acceleration(
                    command.position_ned_m, command.velocity_ned_mps, command.acceleration_ned_mps2, command.yaw_rad
                )
            case PositionSetpoint():
                v.send_position(command.position_ned_m, command.yaw_rad)
            case AccelerationSetpoint():
                v.send_acceleration(command.acceleration_ned_mps2)
            case AttitudeSetpoint():
                v.send_attitude(command.roll_rad, command.pitch_rad, command.yaw_rad, command.thrust_normalised)

    async def advance_to(self, t_s: float, pacer: Pacer | None = None) -> None:
        if self.wall_clock is not None:
            delay = self.wall_clock.wall_period(t_s - self.wall_clock.now())
            if delay > 0:
                self.sink.idle()
                await asyncio.sleep(max(0.0, self.wall_clock.wall_period(t_s - self.wall_clock.now())))
            self._drain_telemetry()
            return
        assert self.clock is not None
        await (pacer or self.pacer).wait_for(t_s, self.sink.idle)
        t_us = int(round(t_s * 1e6 / PHYSICS_STEP_US)) * PHYSICS_STEP_US
        keys = {n: v.take_setpoint_key() for n, v in self.vehicles.items()}
        await self.clock.advance_to(
            t_us, {n: k for n, k in keys.items() if n not in self.options.no_setpoint_sync}, self.sink.idle
        )
        self._now_us = max(self._now_us, t_us)
        await self._catch_up_telemetry(t_us)
        for name in self.names:
            r = self.clock.reached.get(name)
            if r is not None and r.t_us == t_us:
                self.sink.on_truth(TruthSampled(name, _truth_from_reached(r)))
        self._drain_telemetry()

    async def _catch_up_telemetry(self, t_us: int) -> None:
        """Wait until MAVSDK has delivered each vehicle's telemetry of ``t_us`` (its attitude timestamp is the
        vehicle's sim time), bounded; counted when it did not come."""
        assert self.clock is not None
        if not self._rates_set:
            return  # the default rates: nothing is due at every tick yet
        due_s = t_us * 1e-6 - 1.0 / self.options.telemetry_hz + 1e-6
        deadline = time.monotonic() + self.options.telemetry_catch_up_wall_s
        for n in self.names:
            if n in self.clock.lost or n in self.options.no_catch_up:
                continue
            if not await self.vehicles[n].wait_vehicle_time(due_s, max(0.0, deadline - time.monotonic())):
                self.telemetry_stale_ticks += 1
                return

    def _drain_telemetry(self) -> None:
        for name, v in self.vehicles.items():
            samples = v.take_position_samples()
            if not samples:
                continue
            q = v.attitude_q_wxyz
            for wall_s, n, e, d, vn, ve, vd in samples:
                if not (math.isfinite(n) and math.isfinite(e) and math.isfinite(d)):
                    continue
                t = self._sample_time(wall_s)
                self.sink.on_telemetry(TelemetrySampled(name, ObservedState(t, np.array((n, e, d)), np.array((vn, ve, vd)), q)))

    def _sample_time(self, wall_s: float) -> float:
        if self.wall_clock is not None:
            return min((wall_s - self.wall_clock.start_wall_s) * self.wall_clock.speed_factor, self.now_s())
        return self.now_s()

    async def restart_offboard(self, name: str, position_ned_m: Any, yaw_rad: float) -> None:
        if self.wall_clock is not None:
            await asyncio.sleep(self.setup_wall_s(0.2) - 10.0)  # a mode change still in flight (the watchdog's HOLD) lands first
        self.set_hold(name, PositionSetpoint(tuple(float(x) for x in position_ned_m), yaw_rad))  # type: ignore[arg-type]
        self.free_run(True)
        try:
            await self.vehicles[name].start_offboard(position_ned_m, yaw_rad, timeout_s=self.setup_wall_s(10.0))
        finally:
            self.free_run(False)
            self.set_hold(name, None)

    # ------------------------------------------------------------------ set-up support
    def setup_wall_s(self, sim_s: float) -> float:
        """A sim-time timeout of set-up/teardown as a wall timeout (with margin for MAVSDK round trips)."""
        pace = self.options.speed_factor if self.wall_clock is not None else self.setup_pacer.speed_factor
        return sim_s / pace + 10.0

    def set_hold(self, name: str, setpoint: PositionSetpoint | None) -> None:
        self._holds[name] = setpoint

    def free_run(self, on: bool) -> None:
        """Wall clock: stream the holds while set-up waits. Lockstep: run sim time while MAVSDK connects and the
        vehicles get healthy (they sit on the ground); from then on set-up and teardown step sim time only inside
        :meth:`wait_sim`, so every command goes out at a sim time that does not depend on how long MAVSDK took."""
        if self.clock is not None and self._stepped_setup:
            return
        if on and self._free_task is None:
            self._free_task = asyncio.get_running_loop().create_task(self._free_running(), name="sitl-free-run")
        elif not on and self._free_task is not None:
            self._free_task.cancel()
            self._free_task = None

    async def wait_sim(self, what: str, predicate: Callable[[], bool], timeout_s: float) -> None:
        """Until ``predicate()`` (telemetry): lockstep steps sim time tick by tick (streaming the holds) and gives up
        after ``timeout_s`` of sim time; wall clock polls, giving up after that sim time in wall time plus a margin.
        Fails at once when the vehicle process is gone."""
        deadline = self.now_s() + timeout_s
        wall_deadline = time.monotonic() + self.setup_wall_s(timeout_s)
        while not predicate():
            if self.now_s() > deadline or time.monotonic() > wall_deadline:
                raise FleetCommandError(f"{what}: not done after {timeout_s:.0f} s of sim time")
            if self.clock is not None and self._stepped_setup:
                for name, hold in self._holds.items():
                    if hold is not None:
                        self.vehicles[name].send_position(hold.position_ned_m, hold.yaw_rad)
                await self.advance_to(self.now_s() + self.tick_s, self.setup_pacer)
                self._status_changes()
            else:
                await asyncio.sleep(0.02)

    async def _free_running(self) -> None:
        pacer = self.setup_pacer
        pacer.start(self.now_s())
        t = self.now_s()
        while True:
            for name, hold in self._holds.items():
                if hold is not None and name in self.vehicles:
                    self.vehicles[name].send_position(hold.position_ned_m, hold.yaw_rad)
            t = max(t, self.now_s()) + self.tick_s
            await self.advance_to(t, pacer)
            self._status_changes()

    def _on_status(self, vehicle: MavsdkVehicle, key: str, value: Any) -> None:
        if key == "status_text":
            self.sink.on_text(TextLogged(self.now_s(), f"{vehicle.name}: {value}", "info", vehicle.name))
            return
        self._status_changes()

    def _status_changes(self) -> None:
        for name, v in self.vehicles.items():
            new = (v.flight_mode, v.armed, v.in_air, v.connected)
            if self._last_status.get(name) != new:
                self._last_status[name] = new
                self.sink.on_status(StatusChanged(self.now_s(), name, self.health(name)))

    def _on_truth(self, name: str, s: TruthSample) -> None:
        t = self.now_s()
        self.sink.on_truth(TruthSampled(name, TruthState(t, s.position_ned_m, s.velocity_ned_mps, s.attitude_q_wxyz, s.body_rates_radps)))

    def _on_loop_stall(self, age_wall_s: float, loop: asyncio.AbstractEventLoop) -> None:
        for v in list(self.vehicles.values()):
            v.hold_blocking()
        text = f"event loop stalled for {age_wall_s:.2f} s wall: every vehicle commanded to HOLD"
        try:
            loop.call_soon_threadsafe(lambda: self.sink.on_text(TextLogged(self.now_s(), text, "error", "watchdog")))
        except RuntimeError:
            pass

    # ------------------------------------------------------------------ session
    @classmethod
    @asynccontextmanager
    async def session(
        cls,
        mission: Any,
        starts_ned_m: Mapping[str, Any],
        options: SitlOptions,
        sink: RunSink,
        land_timeout_s: float,
    ) -> AsyncIterator[SitlFleet]:
        """The fleet up (airborne, in OFFBOARD, holding) for the block; landed and stopped after it, on every exit."""
        from sitl_peg.orchestrator.session import bring_down, bring_up

        names = [v.name for v in mission.vehicles]
        fleet = cls(names, options, mission.rates.setpoint_hz, sink)
        home = GeoPoint(mission.home.lat_deg, mission.home.lon_deg, mission.home.alt_m_amsl)
        loop = asyncio.get_running_loop()

        def log(text: str, level: str = "info") -> None:
            sink.on_text(TextLogged(fleet.now_s(), text, level, "orchestrator"))

        limiter = RepeatLimiter()

        def mavsdk_log(level: str, text: str) -> None:  # MAVSDK thread -> loop
            line = limiter.admit(text)
            if line is None:
                return
            try:
                loop.call_soon_threadsafe(lambda: sink.on_text(TextLogged(fleet.now_s(), line, level, "mavsdk")))
            except RuntimeError:
                pass

        route_mavsdk_log(mavsdk_log)
        try:
            await fleet._start(mission, starts_ned_m, home, log)
            await bring_up(fleet, mission.volume, home, starts_ned_m, mission.limits.takeoff_timeout_s, log)
            fleet.free_run(False)
            if fleet.wall_clock is not None:
                stall = options.loop_stall_timeout_s or max(1.0, 1.0 / options.speed_factor)
                fleet._watchdog = LoopWatchdog(lambda age: fleet._on_loop_stall(age, loop), stall)
                fleet._watchdog.start()
            fleet.pacer.start(fleet.now_s())
            yield fleet
        finally:
            fleet.free_run(False)
            if fleet._watchdog is not None:  # a stall while landing must not turn LAND into HOLD
                fleet._watchdog.stop()
            try:
                lost = {n for n in fleet.names if not fleet.health(n).alive} if fleet.vehicles else set()
                if fleet.vehicles:
                    await bring_down(fleet, land_timeout_s, lost, log)
            finally:
                fleet.free_run(False)
                fleet._close(log)
                route_mavsdk_log(None)
                held = limiter.summary()
                if held:
                    log(held, "warning")

    async def _start(self, mission: Any, starts_ned_m: Mapping[str, Any], home: GeoPoint, log: Callable[..., None]) -> None:
        o = self.options
        names = list(self.names)
        if o.connect is None:
            extra: dict[str, tuple[str, ...]] = {}
            truth_ports: dict[str, int | None] = dict.fromkeys(names)
            if self.clock_mode is ClockMode.LOCKSTEP:
                self.clock = LockstepClock({n: i + 1 for i, n in enumerate(names)}, dead=self._process_gone)
                port = await self.clock.open()
                extra = {n: ("--lockstep-port", str(port)) for n in names}
            else:
                for name, p in zip(names, free_udp_ports(len(names)), strict=True):
                    rx = TruthReceiver(name, p, home, on_sample=self._on_truth)
                    await rx.start()
                    self.truth_rx[name] = rx
                    truth_ports[name] = p
            api_ports: dict[str, int] = dict.fromkeys(names, 0)
            if o.signing_key is not None:
                key_args = self._signing_args(o.signing_key)
                for name, port in zip(names, free_udp_ports(len(names)), strict=True):
                    relay = self.relays[name] = await MavlinkRelay(port, key=o.signing_key).start()
                    api_ports[name] = relay.vehicle_side_port
                    extra[name] = (*extra.get(name, ()), *key_args)
            launches = [
                VehicleLaunch(
                    name=v.name, airframe_path=Path(v.airframe_path), instance=i, home_lat_deg=home.latitude_deg,
                    home_lon_deg=home.longitude_deg, home_alt_m_amsl=home.altitude_amsl_m,
                    speed_factor=o.speed_factor if math.isfinite(o.speed_factor) else 1.0,
                    start_ned_m=(float(starts_ned_m[v.name][0]), float(starts_ned_m[v.name][1]), 0.0),
                    truth_port=truth_ports[v.name], api_port=api_ports[v.name],
                    extra_args=(*extra.get(v.name, ()), *o.vehicle_args.get(v.name, ())),
                    gcs_port=o.gcs[1] if o.gcs else None, gcs_host=o.gcs[0] if o.gcs else "127.0.0.1",
                )
                for i, v in enumerate(mission.vehicles)
            ]  # fmt: skip
            self.processes = VehicleProcesses(output_dir=o.output_dir, python=sys.executable)
            self.processes.start(launches, output_stem=o.output_stem)
            urls = [self.processes.processes[n].launch.mavsdk_url for n in names]
            for name, relay in self.relays.items():  # the vehicle's own port is its fixed partner on the relay
                relay.vehicle_addr = ("127.0.0.1", self.processes.processes[name].launch.local_port)
                urls[names.index(name)] = relay.mavsdk_url
            log("started vehicle processes: " + ", ".join(f"{n} pid {self.processes.processes[n].pid}" for n in names))
            if self.clock is not None:
                for n in names:
                    await self._wait_alive(n, self.clock.wait_hello(n, o.connect_timeout_s))
        else:
            urls = list(o.connect)
            log("connecting to external autopilots: " + ", ".join(f"{n} {u}" for n, u in zip(names, urls, strict=True)))
            if o.signing_key is not None:  # the relay takes the autopilot's traffic on its URL; MAVSDK talks to the relay
                for i, (name, url) in enumerate(zip(names, urls, strict=True)):
                    host, port = _udpin_host_port(url)
                    relay = MavlinkRelay(free_udp_ports(1)[0], key=o.signing_key)
                    self.relays[name] = await relay.start_on(host, port)
                    urls[i] = relay.mavsdk_url
                    if not host.startswith("127."):
                        log(f"{name}: the signing relay listens on {host}:{port}, not loopback: other machines can "
                            "reach it (only correctly signed frames pass)", "warning")  # fmt: skip
        for name, url in zip(names, urls, strict=True):
            v = self.vehicles[name] = MavsdkVehicle(
                name, url, executor=self._executor, on_status_change=self._on_status, lockstep=self.clock is not None
            )
            v.gone = lambda n=name: self.health(n).problem if not self.health(n).alive else ""  # type: ignore[misc]
        self.controls = {n: _MavsdkControl(self, v) for n, v in self.vehicles.items()}
        self.free_run(True)  # lockstep: sim time runs (capped) while MAVSDK connects and the vehicles get healthy

        async def connect(v: MavsdkVehicle) -> None:
            await self._wait_alive(v.name, v.connect(timeout_s=o.connect_timeout_s))
            log(f"{v.name}: connected on {v.url}")

        from sitl_peg.orchestrator.session import each

        await each("connect", self, lambda c: connect(self.vehicles[c.name]), log)
        await each("health", self, lambda c: self.vehicles[c.name].wait_healthy(o.health_timeout_s), log)
        self.free_run(False)
        if self.clock is not None:
            # on to one fixed sim time, a multiple of the slowest stream period: from here every stream (1 Hz
            # heartbeats, 0.5 Hz home, ...) and every sensor-noise draw is the same in every run, however long MAVSDK
            # took to connect
            start_s = SETUP_START_S
            if self.now_s() > SETUP_START_S:
                start_s = math.ceil(self.now_s() / STREAM_PHASE_S - 1e-9) * STREAM_PHASE_S
                log(f"the vehicles got healthy only at {self.now_s():.2f} s of sim time: set-up starts at {start_s:.0f} s "
                    f"instead of {SETUP_START_S:.0f} s, so this run differs from runs that started on time", "warning")  # fmt: skip
            unpaced = Pacer(math.inf)  # the vehicles sit on the ground and no command is in flight
            while self.now_s() < start_s - 1e-9:  # tick by tick: the log keeps its truth stream
                await self.advance_to(min(start_s, self.now_s() + self.tick_s), unpaced)
            self._stepped_setup = True

        async def rate(c: Any) -> None:
            for problem in await self.vehicles[c.name].set_telemetry_rate(o.telemetry_hz):
                log(f"{c.name}: telemetry rate: {problem}", "warning")

        await each("telemetry rate", self, rate, log)
        self._rates_set = True
        for v in self.vehicles.values():
            v.take_position_samples()  # the log's telemetry starts with the setpoint stream

    async def _wait_alive(self, name: str, awaitable: Any) -> None:
        """Await a set-up step, failing at once (with the process's last output) if the vehicle process dies."""
        task = asyncio.ensure_future(awaitable)
        try:
            while not task.done():
                await asyncio.wait({task}, timeout=0.25)
                procs = self.processes.processes if self.processes is not None else {}
                if name in procs and not procs[name].alive():
                    task.cancel()
                    raise FleetError(procs[name].failure_message())
            task.result()
        finally:
            if not task.done():
                task.cancel()

    def _signing_args(self, key: bytes) -> tuple[str, ...]:
        """``--signing-key FILE`` for the vehicle processes: the key in a file only this user can read, removed
        when the fleet closes."""
        import os
        import tempfile

        self._key_dir = tempfile.mkdtemp(prefix="sitl-peg-key-")
        path = Path(self._key_dir) / "signing.key"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(key.hex())
        return ("--signing-key", str(path))

    # ------------------------------------------------------------------ fault injection
    def kill(self, name: str) -> bool:
        """SIGKILL the vehicle's process (fault injection); False when the orchestrator does not own it."""
        if self.processes is None or name not in self.processes.processes:
            return False
        self.processes.kill(name)
        return True

    async def inject_failure(self, name: str, unit: str, failure_type: str, instance: int) -> None:
        await self.vehicles[name].inject_failure(unit, failure_type, instance)

    def _close(self, log: Callable[..., None]) -> None:
        for v in self.vehicles.values():
            v.close()
        for relay in self.relays.values():
            relay.close()
        if self._key_dir is not None:
            import shutil

            shutil.rmtree(self._key_dir, ignore_errors=True)
        for rx in self.truth_rx.values():
            rx.close()
        if self.clock is not None:
            self.clock.close()
        if self.processes is not None:
            codes = self.processes.stop()
            log(f"vehicle processes stopped: {codes}")
        self._executor.shutdown(wait=False, cancel_futures=True)

    def stats(self) -> dict[str, dict[str, Any]]:
        return {
            n: {"setpoints_sent": v.setpoints_sent, "telemetry_stale_ticks": self.telemetry_stale_ticks,
                "command_retries": v.retries,
                **({"relay": self.relays[n].stats.as_dict()} if n in self.relays else {})}
            for n, v in self.vehicles.items()
        }  # fmt: skip


def _udpin_host_port(url: str) -> tuple[str, int]:
    """(host, port) of a ``udpin://host:port`` URL (the only kind a signing relay can stand in for)."""
    scheme, _, rest = url.partition("://")
    host, _, port = rest.rpartition(":")
    if scheme != "udpin" or not port.isdigit():
        raise FleetCommandError(f"signing with --connect needs udpin://HOST:PORT URLs, got {url!r}")
    return (host or "0.0.0.0"), int(port)


def _truth_from_reached(r: wire.Reached) -> TruthState:
    return TruthState(
        r.t_s, np.array(r.position_ned_m), np.array(r.velocity_ned_mps), np.array(r.attitude_q_wxyz),
        np.array(r.body_rates_frd_radps),
    )  # fmt: skip
