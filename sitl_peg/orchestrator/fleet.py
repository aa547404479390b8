"""The fleet interface: what the match loop needs from a set of vehicles, whatever carries them.

A :class:`Fleet` gives, per vehicle, the state guidance may know (autopilot telemetry), the simulator truth where
one exists, link and flight-mode health, and takes offboard setpoints; it owns simulated time and advances it.
Two implementations: :class:`~sitl_peg.orchestrator.sitl_fleet.SitlFleet` (vehicle processes or external
autopilots through MAVSDK) and :class:`~sitl_peg.orchestrator.direct_fleet.DirectFleet` (the same physics,
autopilot cascade and commander stepped in-process). Bringing a fleet up (processes, MAVSDK, parameters,
geofence, arming, takeoff, offboard) and down again (landing, stopping) is each fleet's ``session`` context
manager, apart from the loop.

Frames and units everywhere: NED metres, m/s, m/s^2; quaternions (w, x, y, z) rotate body (FRD) to NED;
body rates FRD rad/s; times are sim seconds since the run started.

The offboard setpoints (:data:`OffboardCommand`) are the MAVSDK offboard calls the orchestrator uses; a fleet
puts each on the wire exactly as MAVSDK does (SET_POSITION_TARGET_LOCAL_NED / SET_ATTITUDE_TARGET), so the
vehicle decodes the same message in both fleets.
"""

from __future__ import annotations

import asyncio
import enum
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: ``--speed-factor max``: as fast as the slowest part allows (lockstep only).
SPEED_MAX = math.inf


class ClockMode(str, enum.Enum):
    """Who owns sim time. ``lockstep``: the orchestrator grants it (never late in sim time, results independent of
    machine load); ``wall``: every vehicle runs sim time = wall time x speed factor by itself (rehearsals at 1x,
    external autopilots)."""

    LOCKSTEP = "lockstep"
    WALL = "wall"


class JudgeSource(str, enum.Enum):
    """What the referee scores from: the simulator's truth (vehicles the orchestrator runs) or, without one
    (external autopilots), the autopilots' telemetry."""

    TRUTH = "truth"
    TELEMETRY = "telemetry"


# ----------------------------------------------------------------------------------------------- setpoints
@dataclass(frozen=True, slots=True)
class PositionSetpoint:
    """MAVSDK ``offboard.set_position_ned``: hold a position with a yaw (rad, NED heading)."""

    position_ned_m: tuple[float, float, float]
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class PositionVelocityAccelerationSetpoint:
    """MAVSDK ``offboard.set_position_velocity_acceleration_ned``: a trajectory point with feed-forwards."""

    position_ned_m: tuple[float, float, float]
    velocity_ned_mps: tuple[float, float, float]
    acceleration_ned_mps2: tuple[float, float, float]
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class AccelerationSetpoint:
    """MAVSDK ``offboard.set_acceleration_ned``: a kinematic acceleration (gravity not included), yaw free."""

    acceleration_ned_mps2: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """MAVSDK ``offboard.set_attitude``: Euler ZYX roll/pitch/yaw (rad) and collective thrust in [0, 1]."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    thrust_normalised: float


OffboardCommand = PositionSetpoint | PositionVelocityAccelerationSetpoint | AccelerationSetpoint | AttitudeSetpoint


# ----------------------------------------------------------------------------------------------- states
@dataclass(frozen=True, slots=True)
class ObservedState:
    """A vehicle as its autopilot reports it (what guidance may know). ``t_s`` is the sample's sim time where
    the fleet knows it, else the time it was read."""

    t_s: float
    position_ned_m: FloatArray
    velocity_ned_mps: FloatArray
    attitude_q_wxyz: FloatArray


@dataclass(frozen=True, slots=True)
class TruthState:
    """The simulator's exact state of a vehicle at sim time ``t_s``."""

    t_s: float
    position_ned_m: FloatArray
    velocity_ned_mps: FloatArray
    attitude_q_wxyz: FloatArray
    body_rates_frd_radps: FloatArray


@dataclass(frozen=True, slots=True)
class VehicleHealth:
    """Link and flight state of one vehicle. ``flight_mode`` uses MAVSDK's names ("OFFBOARD", "HOLD", ...);
    ``telemetry_age_s`` is sim seconds since the newest position telemetry; an age up to
    ``telemetry_age_floor_s`` never counts as a lost vehicle (wall clock: a process briefly descheduled on a busy
    machine); ``problem`` says why the vehicle is not alive or not connected ("" when it is)."""

    alive: bool
    connected: bool
    flight_mode: str
    armed: bool
    in_air: bool
    telemetry_age_s: float
    problem: str = ""
    telemetry_age_floor_s: float = 0.0


# ----------------------------------------------------------------------------------------------- the interface
@runtime_checkable
class Fleet(Protocol):
    """The vehicles of one run, as the match loop uses them (see the module docstring)."""

    kind: str  # "sitl" | "direct"
    clock_mode: ClockMode
    judge: JudgeSource
    names: tuple[str, ...]
    #: sim seconds between two ticks the loop may ask for (setpoints are sent once per tick)
    tick_s: float

    def now_s(self) -> float:
        """Current sim time."""
        ...

    def observe(self, name: str) -> ObservedState:
        """The newest telemetry of ``name`` (NaN before the first sample)."""
        ...

    def truth(self, name: str) -> TruthState | None:
        """The simulator truth of ``name`` at :meth:`now_s` (lockstep, in-process) or its newest sample (wall
        clock); None where no simulator truth exists (external autopilots)."""
        ...

    def health(self, name: str) -> VehicleHealth:
        ...

    def send(self, name: str, command: OffboardCommand) -> None:
        """Send one offboard setpoint now (never blocks)."""
        ...

    async def advance_to(self, t_s: float) -> None:
        """Let sim time reach ``t_s`` (lockstep: grant it and wait until every vehicle is there; wall clock:
        wait until it has passed). Never returns before ``now_s() >= t_s`` in lockstep."""
        ...

    async def restart_offboard(self, name: str, position_ned_m: FloatArray, yaw_rad: float) -> None:
        """Stream a position hold and switch ``name`` back into OFFBOARD (after an offboard loss); raises
        :class:`FleetCommandError` if the vehicle does not get there."""
        ...


class FleetCommandError(RuntimeError):
    """A vehicle did not do what the fleet asked in time; the message names the vehicle and the step."""


# ----------------------------------------------------------------------------------------------- pacing
def do_nothing() -> None:
    """A callback that does nothing (the default of optional hooks)."""


class Pacer:
    """Keeps sim time from running ahead of ``speed_factor`` x wall time (lockstep and in-process fleets); with
    :data:`SPEED_MAX` it never waits. Also measures the achieved pace."""

    def __init__(self, speed_factor: float) -> None:
        if not (speed_factor > 0):
            raise ValueError(f"speed_factor must be > 0 (or max), got {speed_factor!r}")
        self.speed_factor = float(speed_factor)
        self._wall0: float | None = None
        self._sim0 = 0.0

    def start(self, sim_t_s: float = 0.0) -> None:
        self._wall0 = time.monotonic()
        self._sim0 = sim_t_s

    async def wait_for(self, sim_t_s: float, while_waiting: Callable[[], None] = do_nothing) -> None:
        """Sleep until wall time allows sim time ``sim_t_s`` at the speed factor; ``while_waiting()`` runs first
        when it has to sleep (a sink's deferred work)."""
        if self._wall0 is None:
            self.start(sim_t_s)
            return
        if math.isinf(self.speed_factor):
            return
        due = self._wall0 + (sim_t_s - self._sim0) / self.speed_factor
        if due > time.monotonic():
            while_waiting()
            delay = due - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)

    def achieved(self, sim_t_s: float) -> float:
        """Sim seconds per wall second since :meth:`start` (nan before)."""
        if self._wall0 is None:
            return math.nan
        wall = time.monotonic() - self._wall0
        return (sim_t_s - self._sim0) / wall if wall > 0 else math.nan


def parse_speed_factor(text: str | float) -> float:
    """``"max"`` -> :data:`SPEED_MAX`; a positive finite number otherwise (ValueError naming the problem)."""
    if isinstance(text, str) and text.strip().lower() == "max":
        return SPEED_MAX
    try:
        k = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"speed factor must be a positive number or 'max', got {text!r}") from None
    if not (math.isfinite(k) and k > 0):
        raise ValueError(f"speed factor must be a positive finite number or 'max', got {text!r}")
    return k


__all__ = [
    "SPEED_MAX",
    "AccelerationSetpoint",
    "AttitudeSetpoint",
    "ClockMode",
    "Fleet",
    "FleetCommandError",
    "JudgeSource",
    "ObservedState",
    "OffboardCommand",
    "Pacer",
    "PositionSetpoint",
    "PositionVelocityAccelerationSetpoint",
    "TruthState",
    "VehicleHealth",
    "parse_speed_factor",
]
