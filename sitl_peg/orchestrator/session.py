"""Bringing a fleet up before a match and down after it, the same sequence for every fleet.

Up: the match's parameter policy and the geofence on every autopilot -> arm -> take off to each start
altitude -> stream a position hold -> OFFBOARD. Down: land every vehicle that still answers and wait for
PX4's auto-disarm (bounded); a vehicle that stopped answering is never waited for.

Each fleet provides one :class:`VehicleControl` per vehicle (MAVSDK calls for the SITL fleet, commander calls for
the in-process fleet) and runs sim time by itself while these steps wait (``free_run``), with the position holds
set by :meth:`ManagedFleet.set_hold` streamed at the setpoint rate.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Mapping
from typing import Protocol

import numpy as np

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.link.geo import GeoPoint
from sitl_peg.orchestrator.fleet import Fleet, FleetCommandError, PositionSetpoint

FloatArray = np.ndarray

#: PX4 parameters every autopilot gets before a match, with why:
MATCH_PARAMS: dict[str, float] = {
    # without RC the offboard-loss action must be explicit (the RC-dependent default falls through to RTL): Hold
    "COM_OBL_RC_ACT": 5,
    # offboard loss after 1 s of sim time without a setpoint (PX4's default)
    "COM_OF_LOSS_T": 1.0,
    # the geofence is the vehicle's own safety net; breaches are scored by the referee, so the vehicle only warns
    "GF_ACTION": 1,
}


class VehicleControl(Protocol):
    """The commands set-up and teardown send to one autopilot. Waits are bounded in sim seconds; failures raise
    :class:`~sitl_peg.orchestrator.fleet.FleetCommandError` naming the vehicle and the step."""

    name: str

    async def set_param(self, name: str, value: float) -> None: ...

    async def upload_geofence(self, volume: EngagementVolume, home: GeoPoint) -> None: ...

    async def arm(self) -> None: ...

    async def takeoff(self, altitude_m: float) -> None:
        """Command a climb to ``altitude_m`` above home (returns once the command is accepted)."""
        ...

    def took_off(self, altitude_m: float) -> bool:
        """In the air and near ``altitude_m`` above home, by telemetry."""
        ...

    async def start_offboard(self, position_ned_m: FloatArray, yaw_rad: float) -> None:
        """Switch to OFFBOARD on top of the hold stream already set, and wait until the mode is reported."""
        ...

    async def land(self) -> None:
        """Command a landing (returns once the command is accepted)."""
        ...

    async def disarm(self) -> None:
        """Disarm a vehicle on the ground (returns once the command is accepted)."""
        ...

    def landed(self) -> bool:
        """On the ground and disarmed (PX4 auto-disarms after landing), by telemetry."""
        ...

    def answering(self) -> bool:
        """False once the vehicle has stopped answering (process gone, link lost): teardown skips it."""
        ...


class ManagedFleet(Fleet, Protocol):
    """A fleet together with its set-up controls."""

    @property
    def controls(self) -> Mapping[str, VehicleControl]: ...

    def set_hold(self, name: str, setpoint: PositionSetpoint | None) -> None:
        """While free-running, stream this position hold for ``name`` (None: stream nothing)."""
        ...

    def free_run(self, on: bool) -> None:
        """Run sim time by itself (set-up, teardown) or leave it to the match loop."""
        ...

    async def wait_sim(self, what: str, predicate: Callable[[], bool], timeout_s: float) -> None:
        """Let sim time run until ``predicate()``; FleetCommandError after ``timeout_s`` sim seconds."""
        ...


async def each(step: str, fleet: ManagedFleet, fn: Callable[[VehicleControl], Awaitable[None]],
               on_done: Callable[[str], None] | None = None) -> None:  # fmt: skip
    """Run ``fn`` on every vehicle at once; one FleetCommandError naming every vehicle that failed."""
    controls = list(fleet.controls.values())
    results = await asyncio.gather(*(fn(c) for c in controls), return_exceptions=True)
    for r in results:
        if isinstance(r, asyncio.CancelledError):
            raise r
    errors = [f"{c.name}: {r}" for c, r in zip(controls, results, strict=True) if isinstance(r, BaseException)]
    if errors:
        raise FleetCommandError(f"{step}: " + "; ".join(errors))
    if on_done is not None:
        on_done(f"{step}: done for all vehicles")


async def bring_up(
    fleet: ManagedFleet,
    volume: EngagementVolume,
    home: GeoPoint,
    starts_ned_m: Mapping[str, FloatArray],
    takeoff_timeout_s: float,
    log: Callable[[str], None],
) -> None:
    """Parameters and geofence, arm, take off to each start altitude, hold, OFFBOARD (see the module docstring)."""
    fleet.free_run(True)

    altitude = {name: max(1.0, -float(starts_ned_m[name][2])) for name in fleet.names}

    async def configure(c: VehicleControl) -> None:
        for name, value in MATCH_PARAMS.items():
            await c.set_param(name, value)
        # the takeoff altitude before arming: arm and takeoff then follow at once (PX4 disarms 10 s after arming
        # without a takeoff, and a parameter set can take seconds on a lossy link)
        await c.set_param("MIS_TAKEOFF_ALT", altitude[c.name])
        await c.upload_geofence(volume, home)

    await each("parameters and geofence", fleet, configure, log)
    await each("arm", fleet, lambda c: c.arm(), log)
    await each("takeoff command", fleet, lambda c: c.takeoff(altitude[c.name]))
    # every command is out before sim time runs on: the climbs then happen at the same sim times in every run
    await fleet.wait_sim("takeoff", lambda: all(c.took_off(altitude[c.name]) for c in fleet.controls.values()), takeoff_timeout_s)
    log("takeoff: done for all vehicles")
    for name in fleet.names:
        obs = fleet.observe(name)
        fleet.set_hold(name, PositionSetpoint(tuple(float(x) for x in obs.position_ned_m), 0.0))  # type: ignore[arg-type]

    async def offboard(c: VehicleControl) -> None:
        await c.start_offboard(fleet.observe(c.name).position_ned_m, 0.0)

    await each("offboard start", fleet, offboard, log)
    log("all vehicles in OFFBOARD")


async def bring_down(fleet: ManagedFleet, land_timeout_s: float, skip: set[str], log: Callable[[str], None]) -> None:
    """Land every vehicle that still answers and is armed (not those in ``skip``), in parallel; one armed on the
    ground (stopped before or during takeoff) is disarmed instead of waiting for PX4's pre-flight auto-disarm."""
    fleet.free_run(True)
    for name in fleet.names:
        fleet.set_hold(name, None)

    async def land(c: VehicleControl) -> VehicleControl | None:
        try:
            if not fleet.health(c.name).in_air:
                try:
                    await c.disarm()
                    return c
                except FleetCommandError:
                    pass  # lifting off as the telemetry said "on the ground": land it
            await c.land()
            return c
        except FleetCommandError as exc:
            log(f"{c.name}: {exc}")
            return None

    live = [c for n, c in fleet.controls.items() if n not in skip and c.answering() and fleet.health(n).armed]
    landing = [c for c in await asyncio.gather(*(land(c) for c in live)) if c is not None]
    try:
        await fleet.wait_sim("landing", lambda: all(c.landed() or not c.answering() for c in landing), land_timeout_s)
    except FleetCommandError as exc:
        log(str(exc))
    for c in landing:
        log(f"{c.name}: landed and disarmed" if c.landed() else f"{c.name}: did not land ({fleet.health(c.name).flight_mode})")
