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

    async def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        """Climb to ``altitude_m`` above home and wait until it is reached."""
        ...

    async def start_offboard(self, position_ned_m: FloatArray, yaw_rad: float) -> None:
        """Switch to OFFBOARD on top of the hold stream already set, and wait until the mode is reported."""
        ...

    async def land(self, timeout_s: float) -> None:
        """Land and wait until on the ground and disarmed."""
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

    async def configure(c: VehicleControl) -> None:
        for name, value in MATCH_PARAMS.items():
            await c.set_param(name, value)
        await c.upload_geofence(volume, home)

    await each("parameters and geofence", fleet, configure, log)
    await each("arm", fleet, lambda c: c.arm(), log)
    await each(
        "takeoff", fleet, lambda c: c.takeoff(max(1.0, -float(starts_ned_m[c.name][2])), takeoff_timeout_s), log
    )
    for name in fleet.names:
        obs = fleet.observe(name)
        fleet.set_hold(name, PositionSetpoint(tuple(float(x) for x in obs.position_ned_m), 0.0))  # type: ignore[arg-type]

    async def offboard(c: VehicleControl) -> None:
        await c.start_offboard(fleet.observe(c.name).position_ned_m, 0.0)

    await each("offboard start", fleet, offboard, log)
    log("all vehicles in OFFBOARD")


async def bring_down(fleet: ManagedFleet, land_timeout_s: float, skip: set[str], log: Callable[[str], None]) -> None:
    """Land every vehicle that still answers and is armed (not those in ``skip``), in parallel."""
    fleet.free_run(True)
    for name in fleet.names:
        fleet.set_hold(name, None)

    async def land(c: VehicleControl) -> None:
        try:
            await c.land(land_timeout_s)
            log(f"{c.name}: landed and disarmed")
        except FleetCommandError as exc:
            log(f"{c.name}: {exc}")

    live = [c for n, c in fleet.controls.items() if n not in skip and c.answering() and fleet.health(n).armed]
    await asyncio.gather(*(land(c) for c in live))
