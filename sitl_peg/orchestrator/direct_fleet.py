"""The in-process fleet: every vehicle's physics, PX4-like cascade and commander stepped here, with no MAVLink,
no sockets and no other process.

What guidance sees is what the SITL fleet's MAVSDK telemetry gives: the position/velocity and attitude sampled
every ``1 / telemetry_hz`` of sim time and rounded to float32 (the width of LOCAL_POSITION_NED and
ATTITUDE_QUATERNION), held until the next sample. Setpoints go through the same message fields MAVSDK would
send (:mod:`sitl_peg.link.offboard_wire`) and the vehicle's own decoder, and reach the commander at the tick
they are sent, as a setpoint sent before a lockstep grant does in the SITL fleet. Commands (parameters, geofence,
arm, takeoff, offboard, land) call the commander directly, the way the vehicle's MAVLink link would. The
referee judges from the exact state.

Sim time only moves in :meth:`DirectFleet.advance_to` (and, during set-up and teardown, while a step waits for
the vehicles), so a run depends only on the mission, the seed and the guidance: the same at any speed factor.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator, Mapping, Sequence
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from sitl_peg.airframe import Airframe
from sitl_peg.autopilot.commander import CommandResult, FencePolygon, FlightMode, Geofence
from sitl_peg.autopilot.setpoints import AttitudeSetpoint as AttitudeTarget
from sitl_peg.autopilot.setpoints import TrajectorySetpoint
from sitl_peg.game.volume import EngagementVolume
from sitl_peg.link import offboard_wire as wire
from sitl_peg.link.geo import GeoPoint
from sitl_peg.link.setpoint_decode import SetpointRejected, decode_attitude_target, decode_position_target_local_ned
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
)
from sitl_peg.orchestrator.sinks import NullSink, RunSink, StatusChanged, TelemetrySampled, TruthSampled
from sitl_peg.rotations import quat_to_euler_zyx
from sitl_peg.sim_vehicle import PHYSICS_RATE_HZ, PHYSICS_STEP_US, SimVehicle

_F32 = np.float32


@dataclass(frozen=True)
class DirectVehicleSpec:
    """One vehicle of the in-process fleet: where it boots (on the ground, NED m) and on which airframe."""

    name: str
    airframe: Airframe
    start_ned_m: tuple[float, float, float]
    system_id: int = 1


def _sample(vehicle: SimVehicle) -> ObservedState:
    st = vehicle.physics.state
    return ObservedState(
        vehicle.t_s,
        st.position_ned_m.astype(_F32).astype(np.float64),
        st.velocity_ned_mps.astype(_F32).astype(np.float64),
        st.attitude_q_wxyz.astype(_F32).astype(np.float64),
    )


def _faulty_sample(vehicle: SimVehicle) -> ObservedState | None:
    """:func:`_sample` through the vehicle's GNSS faults (None: no fix)."""
    st = vehicle.physics.state
    got = vehicle.faults.gnss(vehicle.t_s, st.position_ned_m.tolist(), st.velocity_ned_mps.tolist())
    if got is None:
        return None
    return ObservedState(
        vehicle.t_s,
        np.array(got[0]).astype(_F32).astype(np.float64),
        np.array(got[1]).astype(_F32).astype(np.float64),
        st.attitude_q_wxyz.astype(_F32).astype(np.float64),
    )


def _truth(vehicle: SimVehicle) -> TruthState:
    st = vehicle.physics.state
    return TruthState(
        vehicle.t_s, st.position_ned_m.copy(), st.velocity_ned_mps.copy(), st.attitude_q_wxyz.copy(),
        st.body_rates_radps.copy(),
    )  # fmt: skip


class _DirectControl:
    """Set-up commands for one in-process vehicle (what the MAVLink link would do with MAVSDK's commands)."""

    def __init__(self, fleet: DirectFleet, name: str) -> None:
        self.fleet = fleet
        self.name = name
        self.vehicle = fleet.vehicles[name]

    def _check(self, step: str, outcome: Any) -> None:
        if outcome.result != CommandResult.ACCEPTED:
            raise FleetCommandError(f"vehicle {self.name!r}: {step} refused: {outcome.reason}")

    async def set_param(self, name: str, value: float) -> None:
        try:
            self.vehicle.params.set(name, value)
        except (KeyError, ValueError) as exc:
            raise FleetCommandError(f"vehicle {self.name!r}: parameter {name}={value}: {exc}") from None

    async def upload_geofence(self, volume: EngagementVolume, home: GeoPoint) -> None:
        lo, hi = volume.lower, volume.upper
        corners = ((lo[0], lo[1]), (lo[0], hi[1]), (hi[0], hi[1]), (hi[0], lo[1]))
        fence = Geofence(polygons=(FencePolygon(tuple((float(n), float(e)) for n, e in corners), True),))
        self.vehicle.commander.set_geofence(fence)
        await self.set_param("GF_MAX_VER_DIST", float(-lo[2]))

    async def arm(self) -> None:
        self._check("arm", self.vehicle.commander.arm(self.vehicle.t_s))

    async def takeoff(self, altitude_m: float) -> None:
        await self.set_param("MIS_TAKEOFF_ALT", float(altitude_m))
        self._check("takeoff", self.vehicle.commander.takeoff(self.vehicle.t_s, None))

    def took_off(self, altitude_m: float) -> bool:
        """By telemetry, as the SITL fleet sees it through MAVSDK."""
        ground_z = float(self.vehicle.commander.home_position_ned_m[2])
        obs = self.fleet.observe(self.name)
        return self.vehicle.commander.in_air and ground_z - float(obs.position_ned_m[2]) > altitude_m - 0.5

    async def start_offboard(self, position_ned_m: Any, yaw_rad: float) -> None:
        self.fleet.send(self.name, PositionSetpoint(tuple(float(x) for x in position_ned_m), yaw_rad))  # type: ignore[arg-type]
        self._check("offboard start", self.vehicle.commander.set_mode(FlightMode.OFFBOARD, self.vehicle.t_s))

    async def land(self) -> None:
        self._check("land", self.vehicle.commander.land(self.vehicle.t_s))

    async def disarm(self) -> None:
        self._check("disarm", self.vehicle.commander.disarm(self.vehicle.t_s))

    def landed(self) -> bool:
        c = self.vehicle.commander
        return not c.in_air and not c.armed

    def answering(self) -> bool:
        return True


class DirectFleet:
    """See the module docstring. Build it with :meth:`session` (brings the fleet up and down)."""

    kind = "direct"
    clock_mode = ClockMode.LOCKSTEP
    judge = JudgeSource.TRUTH

    def __init__(
        self,
        specs: Sequence[DirectVehicleSpec],
        *,
        telemetry_hz: float,
        setpoint_hz: float,
        speed_factor: float,
        sink: RunSink | None = None,
    ) -> None:
        if not specs:
            raise ValueError("a fleet needs at least one vehicle")
        self.names = tuple(s.name for s in specs)
        self.vehicles = {
            s.name: SimVehicle(s.airframe, system_id=s.system_id, start_ned_m=s.start_ned_m) for s in specs
        }
        self.tick_s = _tick_s(setpoint_hz)
        self._telemetry_steps = max(1, round(PHYSICS_RATE_HZ / telemetry_hz))
        self._steps = 0
        self._observed = {n: _sample(v) for n, v in self.vehicles.items()}
        self.controls = {n: _DirectControl(self, n) for n in self.names}
        self._holds: dict[str, PositionSetpoint | None] = dict.fromkeys(self.names)
        self.pacer = Pacer(speed_factor)
        self.setpoints_rejected = 0
        self.setpoints_sent = dict.fromkeys(self.names, 0)
        self.sink: RunSink = sink if sink is not None else NullSink()
        self.physics_cpu_s = 0.0  # CPU time spent stepping physics + autopilot (and sampling telemetry)
        self._last_status: dict[str, tuple[str, bool, bool]] = {}
        self.killed: set[str] = set()  # fault injection: vehicles whose "process" was killed (no longer stepped)

    # ------------------------------------------------------------------ fault injection
    def set_faults(self, name: str, specs: Sequence[Any], entropy: Sequence[int]) -> None:
        """The faults ``name`` applies itself (wind, motor degradation, GNSS), seeded as the vehicle process is."""
        from sitl_peg.faults import LINK_KINDS, VehicleFaults

        own = [f for f in specs if f.kind not in LINK_KINDS]
        self.vehicles[name].faults = VehicleFaults(own, entropy)

    def kill(self, name: str) -> bool:
        """The vehicle stops (no more steps, no telemetry) and is reported dead, as a killed process would be."""
        self.killed.add(name)
        return True

    async def inject_failure(self, name: str, unit: str, failure_type: str, instance: int) -> None:
        """MAV_CMD_INJECT_FAILURE's effect in process: a motor OFF (0 thrust), SLOW/WRONG (half) or OK again."""
        from sitl_peg.faults import VehicleFaults

        v = self.vehicles[name]
        if v.faults is None:
            v.faults = VehicleFaults((), [0])
        level = {"OK": 1.0, "OFF": 0.0, "SLOW": 0.5, "WRONG": 0.5}[failure_type]
        if unit == "SYSTEM_MOTOR":
            for i in range(4):
                if instance in (0, i + 1):
                    v.faults.injected_efficiency[i] = level

    # ------------------------------------------------------------------ Fleet
    def now_s(self) -> float:
        return self._steps / PHYSICS_RATE_HZ

    def observe(self, name: str) -> ObservedState:
        return self._observed[name]

    def truth(self, name: str) -> TruthState:
        return _truth(self.vehicles[name])

    def health(self, name: str) -> VehicleHealth:
        c = self.vehicles[name].commander
        age = self.now_s() - self._observed[name].t_s
        if name in self.killed:
            return VehicleHealth(False, False, c.mode.name, c.armed, c.in_air, age, "process killed")
        return VehicleHealth(True, True, c.mode.name, c.armed, c.in_air, age)

    def send(self, name: str, command: OffboardCommand) -> None:
        v = self.vehicles[name]
        st = v.physics.state
        try:
            match command:
                case PositionVelocityAccelerationSetpoint():
                    msg: Any = wire.position_velocity_acceleration(
                        command.position_ned_m, command.velocity_ned_mps, command.acceleration_ned_mps2, command.yaw_rad
                    )
                case PositionSetpoint():
                    msg = wire.position(command.position_ned_m, command.yaw_rad)
                case AccelerationSetpoint():
                    msg = wire.acceleration(command.acceleration_ned_mps2)
                case AttitudeSetpoint():
                    msg = wire.attitude(command.roll_rad, command.pitch_rad, command.yaw_rad, command.thrust_normalised)
                case _:
                    raise TypeError(f"not an offboard command: {command!r}")
            sp: TrajectorySetpoint | AttitudeTarget
            if isinstance(msg, wire.AttitudeTarget):
                sp = decode_attitude_target(msg)
            else:
                sp = decode_position_target_local_ned(msg, st.position_ned_m, quat_to_euler_zyx(st.attitude_q_wxyz)[2])
        except SetpointRejected:
            self.setpoints_rejected += 1  # the vehicle would count and ignore it too
            return
        v.commander.offboard_setpoint(sp, v.t_s)
        self.setpoints_sent[name] += 1

    async def advance_to(self, t_s: float) -> None:
        await self.pacer.wait_for(t_s, self.sink.idle)
        self._step_to(int(math.floor(t_s * PHYSICS_RATE_HZ + 1e-6)))

    def _step_to(self, target_steps: int) -> None:
        self._run_until(target_steps)
        sink = self.sink
        for name, v in self.vehicles.items():
            sink.on_truth(TruthSampled(name, _truth(v)))
            c = v.commander
            status = (c.mode.name, c.armed, c.in_air)
            if self._last_status.get(name) != status:
                self._last_status[name] = status
                sink.on_status(StatusChanged(v.t_s, name, self.health(name)))

    async def restart_offboard(self, name: str, position_ned_m: Any, yaw_rad: float) -> None:
        await self.controls[name].start_offboard(position_ned_m, yaw_rad)

    def stats(self) -> dict[str, dict[str, Any]]:
        return {n: {"setpoints_sent": self.setpoints_sent[n]} for n in self.names}

    # ------------------------------------------------------------------ stepping
    def _run_until(self, target_steps: int) -> None:
        """Step to ``target_steps``; the telemetry sampled on the way goes to the sink afterwards, so
        :attr:`physics_cpu_s` holds the stepping and sampling alone."""
        sampled: list[TelemetrySampled] = []
        c0 = time.thread_time()
        try:
            self._steps_until(target_steps, sampled)
        finally:
            self.physics_cpu_s += time.thread_time() - c0
            for e in sampled:
                self.sink.on_telemetry(e)

    def _steps_until(self, target_steps: int, sampled: list[TelemetrySampled]) -> None:
        every = self._telemetry_steps
        vehicles = [(n, v) for n, v in self.vehicles.items() if n not in self.killed]
        while self._steps < target_steps:
            for _, v in vehicles:
                v.step()
            self._steps += 1
            if self._steps % every == 0:
                for name, v in vehicles:
                    obs = _sample(v) if v.faults is None or (not v.faults.has_gnss and not v.faults.injected_gnss_off) else _faulty_sample(v)
                    if obs is None:
                        continue  # no fix: the telemetry keeps its last sample and ages
                    self._observed[name] = obs
                    sampled.append(TelemetrySampled(name, obs))

    # ------------------------------------------------------------------ set-up / teardown support
    def set_hold(self, name: str, setpoint: PositionSetpoint | None) -> None:
        self._holds[name] = setpoint

    def free_run(self, on: bool) -> None:
        """Nothing to start: in-process, set-up and teardown waits step sim time themselves (:meth:`wait_sim`)."""

    async def wait_sim(self, what: str, predicate: Any, timeout_s: float) -> None:
        """Step sim time tick by tick (streaming the holds) until ``predicate()``; FleetCommandError after
        ``timeout_s`` sim seconds. Synchronous between its awaits, so set-up is the same at any speed factor."""
        deadline = self.now_s() + timeout_s
        tick_steps = round(self.tick_s * PHYSICS_RATE_HZ)
        while not predicate():
            if self.now_s() > deadline:
                raise FleetCommandError(f"{what}: not done after {timeout_s:.0f} s of sim time")
            for name, hold in self._holds.items():
                if hold is not None:
                    self.send(name, hold)
            self._step_to(self._steps + tick_steps)
        await asyncio.sleep(0)

    @classmethod
    @asynccontextmanager
    async def session(
        cls,
        specs: Sequence[DirectVehicleSpec],
        *,
        volume: EngagementVolume,
        home: GeoPoint,
        starts_ned_m: Mapping[str, Any],
        telemetry_hz: float,
        setpoint_hz: float,
        speed_factor: float,
        takeoff_timeout_s: float,
        land_timeout_s: float,
        log: Any,
        sink: RunSink | None = None,
        vehicle_faults: Mapping[str, tuple[Sequence[Any], Sequence[int]]] | None = None,
    ) -> AsyncIterator[DirectFleet]:
        """The fleet brought up (airborne, in OFFBOARD holding each vehicle's position) for the block, then landed.
        ``vehicle_faults``: per vehicle, the faults it applies itself and their seed entropy."""
        from sitl_peg.orchestrator.session import bring_down, bring_up

        fleet = cls(specs, telemetry_hz=telemetry_hz, setpoint_hz=setpoint_hz, speed_factor=speed_factor, sink=sink)
        for name, (faults, entropy) in (vehicle_faults or {}).items():
            if faults:
                fleet.set_faults(name, faults, entropy)
        await bring_up(fleet, volume, home, starts_ned_m, takeoff_timeout_s, log)
        fleet.pacer.start(fleet.now_s())
        try:
            yield fleet
        finally:
            await bring_down(fleet, land_timeout_s, set(fleet.killed), log)


def _tick_s(setpoint_hz: float) -> float:
    """The tick: the setpoint period rounded to whole physics steps (20 ms at 50 Hz)."""
    steps = max(1, round(PHYSICS_RATE_HZ / setpoint_hz))
    return steps * PHYSICS_STEP_US * 1e-6
