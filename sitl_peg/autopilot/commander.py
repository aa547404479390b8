"""The vehicle's commander: flight modes, arming, failsafes, geofence and battery, with PX4 semantics.

Pure logic, no I/O and no clocks of its own: every method takes the simulated time ``t_s``. Each physics
step the vehicle calls :meth:`Commander.update`, which returns the setpoint the control cascade must track,
or ``None`` when the motors must be stopped (disarmed, or armed but idling on the ground).

Modes and their PX4 custom_mode encoding (``(main << 16) | (sub << 24)``) are in :class:`FlightMode`.
Failsafe choices (documented where PX4 needs a pilot):

* offboard loss (no setpoint for COM_OF_LOSS_T) -> COM_OBL_RC_ACT: 0 Position, 1 Altitude, 2 Stabilized
  need stick input: with a live MAVLink joystick 0 and 1 enter Position / Altitude mode; otherwise (and
  always for 2, Stabilized is not flown) they fall back to HOLD (PX4 would walk its mode-fallback chain;
  with no sticks that ends in a loiter or the manual-control-loss action). 3 Return, 4 Land, 5 Hold,
  6 Terminate (motors off), 7 Disarm.
* manual control loss (no MANUAL_CONTROL for COM_RC_LOSS_T once one was seen, in a mode not excepted by
  COM_RCL_EXCEPT) -> NAV_RCL_ACT: 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm, 7 Hold without failsafe.
* battery at BAT_CRIT_THR / BAT_EMERGEN_THR -> COM_LOW_BAT_ACT: 0 warning, 2 Land, 3 Return then Land.
* geofence breach -> GF_ACTION: 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land.
* data-link loss (no GCS HEARTBEAT for COM_DL_LOSS_T, once one was seen, in a mode not excepted by
  COM_DLL_EXCEPT) -> NAV_DLL_ACT: 0 off, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Lockdown (motors off).

Mission, Return, Goto (DO_REPOSITION: Hold with a target), Orbit and the joystick-driven Position and
Altitude modes are flown by :mod:`sitl_peg.autopilot.mission` and :mod:`sitl_peg.autopilot.navigator`.
* auto-disarm COM_DISARM_LAND s after a landing is detected, COM_DISARM_PRFLT s after arming without
  taking off (either disabled when <= 0).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sitl_peg.autopilot.mission import MissionRunner, MissionState, NavContext
from sitl_peg.autopilot.navigator import ManualControl, Orbit, OrbitRequest, Reposition, ReturnToLaunch
from sitl_peg.autopilot.params import ParamReader, ParamSpec, ParamTable, ParamType
from sitl_peg.autopilot.px4_params import add_px4_params
from sitl_peg.autopilot.setpoints import Setpoint, TrajectorySetpoint
from sitl_peg.physics.floatmath import yaw_of

FloatArray = NDArray[np.float64]



# Parameters the commander reads beyond the shared table (PX4 names and defaults).
COMMANDER_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("MPC_LAND_ALT1", ParamType.FLOAT, 10.0, 0.0, 122.0,
              "Height above home below which the landing descent slows from MPC_Z_VEL_MAX_DN", "m"),
    ParamSpec("MPC_LAND_ALT2", ParamType.FLOAT, 5.0, 0.0, 122.0,
              "Height above home below which the landing descent is MPC_LAND_SPEED", "m"),
)  # fmt: skip


def add_commander_params(table: ParamTable) -> None:
    """Append the commander's own parameters and the navigator's PX4 parameters (:mod:`px4_params`) to a
    table that lacks them (idempotent)."""
    for spec in COMMANDER_PARAMS:
        if spec.name not in table:
            table.add(spec)
    add_px4_params(table)


class FlightMode(enum.Enum):
    """PX4 (main mode, sub mode) pairs, as MAVSDK decodes them from HEARTBEAT.custom_mode."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    ORBIT = (3, 1)  # PX4 reports Orbit as POSCTL with sub mode ORBIT (MAVSDK shows POSCTL)
    TAKEOFF = (4, 2)
    HOLD = (4, 3)
    MISSION = (4, 4)
    RETURN_TO_LAUNCH = (4, 5)
    LAND = (4, 6)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> FlightMode | None:
        for mode in cls:
            if mode.value == (main, sub):
                return mode
        if main == 4 and sub == 0:  # AUTO without a sub mode: PX4 treats it as LOITER
            return cls.HOLD
        return None


SUPPORTED_MODES = frozenset({
    FlightMode.TAKEOFF, FlightMode.HOLD, FlightMode.RETURN_TO_LAUNCH, FlightMode.LAND, FlightMode.OFFBOARD,
    FlightMode.MISSION, FlightMode.POSCTL, FlightMode.ALTCTL, FlightMode.ORBIT,
})  # fmt: skip
MANUAL_MODES = frozenset({FlightMode.POSCTL, FlightMode.ALTCTL})
#: COM_RCL_EXCEPT / COM_DLL_EXCEPT bit of each mode that can be excepted from the manual-control / datalink loss failsafe
EXCEPTION_BIT = {
    FlightMode.MISSION: 1, FlightMode.HOLD: 2, FlightMode.TAKEOFF: 2, FlightMode.LAND: 2,
    FlightMode.RETURN_TO_LAUNCH: 2, FlightMode.ORBIT: 2, FlightMode.OFFBOARD: 4,
}  # fmt: skip

# Acceleration limit of the takeoff ramp at its start and end (PX4 smooths the same ramp with its jerk-limited
# trajectory generator; constant acceleration is the simplest profile without velocity steps).
TAKEOFF_RAMP_ACCEL_MPS2 = 1.0
HOLD_BRAKE_MIN_SPEED_MPS = 0.5  # slower than this, Hold holds the position where it was entered


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class CommandResult(enum.IntEnum):
    """MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class Severity(enum.IntEnum):
    """MAV_SEVERITY of STATUSTEXT."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6


class FenceBreach(enum.IntEnum):
    """FENCE_BREACH of FENCE_STATUS."""

    NONE = 0
    MINALT = 1
    MAXALT = 2
    BOUNDARY = 3


@dataclass(frozen=True)
class Outcome:
    """A command's result plus the reason a user reads when it is not ACCEPTED."""

    result: CommandResult
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.result == CommandResult.ACCEPTED


ACCEPTED = Outcome(CommandResult.ACCEPTED)


# ---------------------------------------------------------------------------------------------- geofence
@dataclass(frozen=True)
class FencePolygon:
    """Polygon fence in the local frame: (north_m, east_m) vertices, inclusion or exclusion."""

    vertices_ne_m: tuple[tuple[float, float], ...]
    inclusion: bool

    def __post_init__(self) -> None:
        if len(self.vertices_ne_m) < 3:
            raise ValueError(f"fence polygon needs at least 3 vertices, got {len(self.vertices_ne_m)}")
        for v in self.vertices_ne_m:
            if len(v) != 2 or not all(math.isfinite(c) for c in v):
                raise ValueError(f"fence polygon vertex {v!r} must be two finite numbers")

    def contains(self, north_m: float, east_m: float) -> bool:
        """Even-odd ray casting (vertices on the boundary count as either)."""
        inside = False
        pts = self.vertices_ne_m
        j = len(pts) - 1
        for i in range(len(pts)):
            ni, ei = pts[i]
            nj, ej = pts[j]
            if (ei > east_m) != (ej > east_m):
                n_cross = ni + (east_m - ei) * (nj - ni) / (ej - ei)
                if north_m < n_cross:
                    inside = not inside
            j = i
        return inside


@dataclass(frozen=True)
class FenceCircle:
    """Circular fence in the local frame."""

    centre_ne_m: tuple[float, float]
    radius_m: float
    inclusion: bool

    def __post_init__(self) -> None:
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"fence circle radius_m must be finite and > 0, got {self.radius_m!r}")
        if not all(math.isfinite(c) for c in self.centre_ne_m):
            raise ValueError(f"fence circle centre {self.centre_ne_m!r} must be finite")

    def contains(self, north_m: float, east_m: float) -> bool:
        dn, de = north_m - self.centre_ne_m[0], east_m - self.centre_ne_m[1]
        return dn * dn + de * de <= self.radius_m * self.radius_m


@dataclass(frozen=True)
class Geofence:
    """PX4 semantics: inside at least one inclusion area (if any exist) and outside every exclusion area."""

    polygons: tuple[FencePolygon, ...] = ()
    circles: tuple[FenceCircle, ...] = ()

    @property
    def empty(self) -> bool:
        return not self.polygons and not self.circles

    def violation(self, north_m: float, east_m: float) -> str | None:
        areas: tuple[FencePolygon | FenceCircle, ...] = (*self.polygons, *self.circles)
        inclusions = [a for a in areas if a.inclusion]
        if inclusions and not any(a.contains(north_m, east_m) for a in inclusions):
            return "outside the inclusion fence"
        for a in areas:
            if not a.inclusion and a.contains(north_m, east_m):
                return "inside an exclusion fence"
        return None


# ----------------------------------------------------------------------------------------------- battery
@dataclass
class BatteryModel:
    """Coulomb-counting pack: current from thrust (rotor power ~ thrust^1.5), linear open-circuit voltage
    per cell in the state of charge, and a sag of ``internal_resistance_ohm`` times the current."""

    cells: int
    capacity_mah: float
    cell_full_v: float
    cell_empty_v: float
    idle_current_a: float
    hover_current_a: float
    hover_thrust_sum: float  # sum of squared motor commands in hover (thrust is quadratic in the command)
    internal_resistance_ohm: float = 0.02
    consumed_mah: float = 0.0
    current_a: float = 0.0

    @property
    def remaining(self) -> float:
        """State of charge in [0, 1]."""
        return max(0.0, 1.0 - self.consumed_mah / self.capacity_mah)

    @property
    def voltage_v(self) -> float:
        ocv = self.cells * (self.cell_empty_v + (self.cell_full_v - self.cell_empty_v) * self.remaining)
        return max(0.0, ocv - self.current_a * self.internal_resistance_ohm)

    @property
    def cell_voltage_v(self) -> float:
        return self.voltage_v / self.cells

    def update(self, motor_commands: Sequence[float] | FloatArray | None, armed: bool, dt_s: float) -> None:
        if not armed:
            self.current_a = 0.0
            return
        if motor_commands is None:
            self.current_a = self.idle_current_a
        else:
            thrust_sum = 0.0
            for c in motor_commands:
                thrust_sum += float(c) * float(c)
            ratio = max(0.0, thrust_sum / self.hover_thrust_sum)
            self.current_a = self.idle_current_a + (self.hover_current_a - self.idle_current_a) * ratio**1.5
        self.consumed_mah += self.current_a * dt_s / 3.6


# --------------------------------------------------------------------------------------------- commander
def _set3(arr: FloatArray, x: float, y: float, z: float) -> None:
    arr[0] = x
    arr[1] = y
    arr[2] = z


@dataclass
class _Event:
    severity: Severity
    text: str


@dataclass
class FenceStatus:
    breached: bool = False
    breach_count: int = 0
    breach_type: FenceBreach = FenceBreach.NONE
    breach_time_s: float = 0.0


@dataclass
class _OffboardInput:
    setpoint: Setpoint | None = None
    time_s: float = -math.inf


@dataclass
class Commander:
    """Flight-mode state machine over a live parameter table. See the module docstring for semantics.

    ``home_position_ned_m`` is where the vehicle boots on the ground (the local frame's ground level there is
    the takeoff/landing reference); it is reset to the current position on arming, as PX4 does.
    """

    params: ParamReader
    battery: BatteryModel
    home_position_ned_m: FloatArray
    mode: FlightMode = FlightMode.HOLD
    armed: bool = False
    geofence: Geofence = field(default_factory=Geofence)
    fence_status: FenceStatus = field(default_factory=FenceStatus)

    def __post_init__(self) -> None:
        self.home_position_ned_m = np.array(self.home_position_ned_m, dtype=float)
        self.home_yaw_rad = 0.0
        self._offboard = _OffboardInput()
        self._events: list[_Event] = []
        self.history: deque[tuple[float, Severity, str]] = deque(maxlen=256)  # (t_s, severity, text), for diagnostics
        self._now_s = 0.0
        self._in_air = False
        self._landed_since_s: float | None = None  # time the current landing was detected
        self._armed_at_s = 0.0
        self._took_off_since_arming = False
        self._hold_sp: TrajectorySetpoint | None = None
        self._target_sp = TrajectorySetpoint()  # reused for moving setpoints
        self._takeoff_target_z = 0.0
        self._takeoff_ramp_z = 0.0
        self._takeoff_ramp_speed_mps = 0.0
        self.nav = NavContext()  # the state the mission and navigator modes see, refreshed each step they run
        self.mission = MissionRunner(self.params)
        self.rtl = ReturnToLaunch(self.params, self.mission.speeds)
        self.reposition = Reposition(self.params, self.mission.speeds)
        self.orbit = Orbit(self.params, self.mission.speeds)
        self.manual = ManualControl(self.params)  # type: ignore[arg-type]
        self._manual_lost = False
        self._battery_action_level = 0  # 0 none, 1 critical action taken, 2 emergency action taken
        self._takeoff_target_ne: tuple[float, float] | None = None
        self._land_fn = lambda north_m, east_m: self._land_setpoint((north_m, east_m))
        self.last_setpoint: Setpoint | None = None  # what the cascade tracked at the last step (telemetry)
        self._land_xy = np.zeros(2)
        self._still_since_s: float | None = None
        self._next_fence_check_s = 0.0
        self._battery_warned = 0  # 0 none, 1 low, 2 critical
        self._gcs_seen_s: float | None = None
        self._datalink_lost = False
        self.failsafe_active = False
        self.last_yaw_rad = 0.0
        self.last_position_ned_m: Sequence[float] | FloatArray = np.array(self.home_position_ned_m, dtype=float)
        self.last_velocity_ned_mps: Sequence[float] | FloatArray = np.zeros(3)

    # ------------------------------------------------------------------------------------ queries
    @property
    def in_air(self) -> bool:
        return self._in_air

    @property
    def landed_state(self) -> LandedState:
        if not self._in_air:
            return LandedState.ON_GROUND
        if self.mode == FlightMode.TAKEOFF:
            return LandedState.TAKEOFF
        if self._landing_now():
            return LandedState.LANDING
        return LandedState.IN_AIR

    def _landing_now(self) -> bool:
        """The current mode is descending to land (LAND, Return's land phase, a mission NAV_LAND)."""
        m = self.mode
        return (
            m == FlightMode.LAND
            or (m == FlightMode.RETURN_TO_LAUNCH and self.rtl.landing)
            or (m == FlightMode.MISSION and self.mission.landing)
        )

    def refresh_nav(self, t_s: float | None = None, dt_s: float | None = None) -> NavContext:
        """The navigation context from the last known state (positions as float tuples)."""
        n = self.nav
        if t_s is not None:
            n.t_s = t_s
        if dt_s is not None:
            n.dt_s = dt_s
        p, v, h = self.last_position_ned_m, self.last_velocity_ned_mps, self.home_position_ned_m
        n.position = (float(p[0]), float(p[1]), float(p[2]))
        n.velocity = (float(v[0]), float(v[1]), float(v[2]))
        n.home = (float(h[0]), float(h[1]), float(h[2]))
        n.yaw_rad = self.last_yaw_rad
        n.in_air = self._in_air
        return n

    def has_events(self) -> bool:
        """True when :meth:`drain_events` has something to return."""
        return bool(self._events)

    def drain_events(self) -> list[tuple[Severity, str]]:
        """Status messages since the last call (the link sends them as STATUSTEXT)."""
        out = [(e.severity, e.text) for e in self._events]
        self._events.clear()
        return out

    def _emit(self, severity: Severity, text: str) -> None:
        self._events.append(_Event(severity, text))
        self.history.append((self._now_s, severity, text))
        if len(self._events) > 64:  # nobody drains: keep the newest
            del self._events[0]

    def _p(self, name: str) -> float:
        return float(self.params.get(name))

    def _ground_z(self) -> float:
        return float(self.home_position_ned_m[2])

    # ----------------------------------------------------------------------------------- commands
    def arm(self, t_s: float, force: bool = False) -> Outcome:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 1. Checks are skipped when forced."""
        if self.armed:
            return ACCEPTED
        if not force:
            if self._in_air:
                return self._deny("Arming denied: vehicle not landed")
            if self._p("COM_ARMABLE") < 0.5:
                return self._deny("Arming denied: arming disabled (COM_ARMABLE 0)")
            if self.mode not in (FlightMode.HOLD, FlightMode.TAKEOFF, FlightMode.OFFBOARD, FlightMode.MISSION, *MANUAL_MODES):
                return self._deny(f"Arming denied: not possible in {self.mode.name} mode")
            if self.mode == FlightMode.OFFBOARD and not self._offboard_fresh(t_s):
                return self._deny("Arming denied: no offboard setpoint stream")
            if (self.mode == FlightMode.MISSION or self._p("COM_ARM_MIS_REQ") >= 0.5) and not self.mission.valid:
                return self._deny("Arming denied: no valid mission")
            if self.mode in MANUAL_MODES and not self._manual_available(t_s):
                return self._deny("Arming denied: no manual control input")
            arm_min = self._p("COM_ARM_BAT_MIN")
            threshold = arm_min if arm_min >= 0 else self._p("BAT_CRIT_THR")
            if self.battery.remaining < threshold:
                return self._deny(f"Arming denied: battery {self.battery.remaining:.0%} below {threshold:.0%}")
            where = self.geofence.violation(float(self.last_position_ned_m[0]), float(self.last_position_ned_m[1]))
            if where is not None:
                return self._deny(f"Arming denied: {where}")
        self.armed = True
        self._armed_at_s = t_s
        self._took_off_since_arming = self._in_air
        self._landed_since_s = None
        if not self._in_air:
            self.home_position_ned_m = np.array(self.last_position_ned_m, dtype=float)
            self.home_yaw_rad = self.last_yaw_rad
        self._emit(Severity.INFO, "Armed" + (" (forced)" if force else ""))
        self._battery_action_level = 0
        if self.mode == FlightMode.TAKEOFF:
            self._start_takeoff(None)
        elif self.mode == FlightMode.MISSION and self.mission.state != MissionState.ACTIVE:
            self.mission.begin(self.refresh_nav(t_s))
        elif self.mode in MANUAL_MODES:
            self.manual.reset()
        return ACCEPTED

    def disarm(self, t_s: float, force: bool = False, reason: str = "") -> Outcome:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 0. In the air only when forced (the vehicle falls)."""
        if not self.armed:
            return ACCEPTED
        if self._in_air and not force:
            return self._deny("Disarming denied: not landed")
        self.armed = False
        self._hold_sp = None
        self._landed_since_s = None
        self._emit(Severity.INFO, "Disarmed" + (f" ({reason})" if reason else " (forced)" if force else ""))
        if self.mode in (FlightMode.TAKEOFF, FlightMode.LAND, FlightMode.RETURN_TO_LAUNCH, FlightMode.ORBIT):
            self.mode = FlightMode.HOLD
        self.reposition.stop()
        return ACCEPTED

    def set_mode(self, mode: FlightMode, t_s: float) -> Outcome:
        """MAV_CMD_DO_SET_MODE; idempotent (re-entering the current mode keeps its state)."""
        if mode == self.mode and mode != FlightMode.TAKEOFF:
            return ACCEPTED
        if mode not in SUPPORTED_MODES:
            return Outcome(CommandResult.DENIED, f"{mode.name} mode not available in this vehicle")
        if mode == FlightMode.MISSION:
            if not self.mission.valid:
                return self._deny("Mission mode denied: no valid mission uploaded")
            self._enter(FlightMode.MISSION)
            return ACCEPTED
        if mode in MANUAL_MODES:
            if not self._manual_available(t_s):
                return self._deny(f"{mode.name} denied: no manual control input (RC or MAVLink joystick)")
            self._enter(mode)
            return ACCEPTED
        if mode == FlightMode.ORBIT:
            return self._deny("Orbit denied: start an orbit with MAV_CMD_DO_ORBIT")
        if mode == FlightMode.OFFBOARD:
            if not self._offboard_fresh(t_s):
                return self._deny("Offboard denied: no setpoint stream (send setpoints first)")
            self._enter(FlightMode.OFFBOARD)
            return ACCEPTED
        if mode == FlightMode.TAKEOFF:
            return self.takeoff(t_s, None)
        if mode == FlightMode.LAND:
            return self.land(t_s)
        if mode == FlightMode.RETURN_TO_LAUNCH:
            return self.return_to_launch(t_s)
        self._enter(mode)
        return ACCEPTED

    def takeoff(
        self,
        t_s: float,
        altitude_amsl_m: float | None,
        home_alt_amsl_m: float | None = None,
        target_ne_m: tuple[float, float] | None = None,
    ) -> Outcome:
        """MAV_CMD_NAV_TAKEOFF: climb to param7 (AMSL, when finite) or MIS_TAKEOFF_ALT above home, then HOLD;
        with ``target_ne_m`` (the command's latitude/longitude) the vehicle then flies there and holds.

        Accepted while disarmed too (PX4 switches the mode; the vehicle lifts off once armed)."""
        height_m: float | None = None
        if altitude_amsl_m is not None:
            if home_alt_amsl_m is None or not math.isfinite(altitude_amsl_m):
                return self._deny("Takeoff denied: altitude not finite")
            height_m = altitude_amsl_m - home_alt_amsl_m
            if not 0.5 <= height_m <= 1000.0:
                return self._deny(f"Takeoff denied: altitude {height_m:.1f} m above home outside 0.5..1000 m")
        if target_ne_m is not None and not all(math.isfinite(c) for c in target_ne_m):
            return self._deny("Takeoff denied: position not finite")
        self.mode = FlightMode.TAKEOFF
        self.failsafe_active = False
        self._takeoff_target_ne = target_ne_m
        self._start_takeoff(height_m)
        return ACCEPTED

    def land(self, t_s: float) -> Outcome:
        self._enter(FlightMode.LAND)
        return ACCEPTED

    def return_to_launch(self, t_s: float) -> Outcome:
        if not self._in_air:
            return self._deny("Return denied: vehicle not in air")
        self._enter(FlightMode.RETURN_TO_LAUNCH)
        return ACCEPTED

    # ---- navigation commands (Goto, speed, Orbit, mission current) ---------------------------------------
    def goto(self, t_s: float, target_ned_m: tuple[float, float, float], yaw_rad: float, speed_mps: float | None) -> Outcome:
        """MAV_CMD_DO_REPOSITION: Hold mode flying to ``target`` (NaN components: keep the current one)."""
        if not (self.armed and self._in_air):
            return self._deny("Reposition denied: vehicle not flying")
        nav = self.refresh_nav(t_s)
        p = nav.position
        target = tuple(t if math.isfinite(t) else c for t, c in zip(target_ned_m, p, strict=True))
        if self.mode != FlightMode.HOLD:
            self._enter(FlightMode.HOLD)
        self.reposition.start(nav, target, yaw_rad, speed_mps)  # type: ignore[arg-type]
        return ACCEPTED

    def change_speed(self, t_s: float, speed_type: float, speed_mps: float) -> Outcome:
        """MAV_CMD_DO_CHANGE_SPEED for the automatic modes (the leg being flown is re-timed at once)."""
        if not self.mission.speeds.apply(speed_type, speed_mps, self._p("MPC_XY_VEL_MAX")):
            return Outcome(CommandResult.DENIED, f"speed type {speed_type} not supported")
        for auto in (self.reposition, self.rtl, self.orbit):
            auto.tracker.retime(auto.cruise_mps(), self._p("MPC_Z_V_AUTO_UP"), self._p("MPC_Z_V_AUTO_DN"))
        self.mission.retime_leg()
        if self.mode == FlightMode.ORBIT and self.mission.speeds.horizontal_mps is not None:
            self.orbit.req.speed_mps = self.mission.speeds.horizontal_mps
        return ACCEPTED

    def start_orbit(self, t_s: float, req: OrbitRequest) -> Outcome:
        """MAV_CMD_DO_ORBIT (radius positive clockwise, NaN speed: keep or 1 m/s, NaN altitude: current)."""
        if not (self.armed and self._in_air):
            return self._deny("Orbit denied: vehicle not flying")
        r = abs(req.radius_m)
        if not (math.isfinite(r) and 1.0 <= r <= self._p("MC_ORBIT_RAD_MAX")):
            return self._deny(f"Orbit denied: radius {req.radius_m} m outside 1..{self._p('MC_ORBIT_RAD_MAX'):g} m")
        nav = self.refresh_nav(t_s)
        self.mode = FlightMode.ORBIT
        self.failsafe_active = False
        self.orbit.start(nav, req)
        return ACCEPTED

    def set_mission_current(self, seq: int) -> Outcome:
        if not self.mission.set_current(seq):
            return Outcome(CommandResult.DENIED, f"mission item {seq} does not exist")
        if self.mode == FlightMode.MISSION:
            self.mission.begin(self.refresh_nav())
        return ACCEPTED

    # ---- manual control (MANUAL_CONTROL as a joystick) -------------------------------------------------
    def _manual_source_enabled(self) -> bool:
        mode = int(self._p("COM_RC_IN_MODE"))
        return mode not in (0, 4)  # 0 RC only (no RC receiver here), 4 manual control disabled

    def _manual_available(self, t_s: float) -> bool:
        return self._manual_source_enabled() and self.manual.fresh(t_s)

    def manual_input(self, t_s: float, x: float, y: float, z: float, r: float) -> bool:
        """MANUAL_CONTROL sticks (x, y, r in [-1, 1], z throttle in [0, 1]); False if COM_RC_IN_MODE ignores it."""
        if not self._manual_source_enabled():
            return False
        self.manual.input(x, y, z, r, t_s)
        if self._manual_lost:
            self._manual_lost = False
            self._emit(Severity.INFO, "Manual control regained")
        return True

    def _check_manual_loss(self, t_s: float) -> None:
        if self._manual_lost or not self.manual.seen or not self._manual_source_enabled():
            return
        if self.manual.fresh(t_s):
            return
        self._manual_lost = True
        bit = EXCEPTION_BIT.get(self.mode, 0)
        if self.mode not in MANUAL_MODES and int(self._p("COM_RCL_EXCEPT")) & bit:
            self._emit(Severity.WARNING, "Manual control lost")
            return
        action = int(self._p("NAV_RCL_ACT"))
        if action == 7:
            self._emit(Severity.WARNING, "Manual control lost, switching to Hold")
            self._enter(FlightMode.HOLD)
            return
        self._emit(Severity.CRITICAL, "Failsafe: manual control lost")
        self._apply_nav_action(action, t_s, "manual control lost")

    def _apply_nav_action(self, action: int, t_s: float, why: str) -> None:
        """NAV_RCL_ACT / NAV_DLL_ACT style action: 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm/lockdown."""
        if action == 2 and self._in_air:
            self._enter(FlightMode.RETURN_TO_LAUNCH)
        elif action == 3:
            self._enter(FlightMode.LAND)
        elif action == 5:
            self.terminate(t_s, why)
            self._enter(FlightMode.HOLD)
        elif action == 6:
            self.disarm(t_s, force=True, reason=f"failsafe: {why}")
            self._enter(FlightMode.HOLD)
        else:
            self._enter(FlightMode.HOLD)
        self.failsafe_active = True

    def terminate(self, t_s: float, reason: str) -> None:
        """Flight termination: motors off now, whatever the state."""
        self._emit(Severity.EMERGENCY, f"Flight termination: {reason}")
        self.disarm(t_s, force=True, reason=f"terminated: {reason}")

    def gcs_heartbeat(self, t_s: float) -> None:
        """A ground station's HEARTBEAT arrived (feeds the NAV_DLL_ACT datalink-loss failsafe)."""
        self._gcs_seen_s = t_s
        if self._datalink_lost:
            self._datalink_lost = False
            self._emit(Severity.INFO, "Data link regained")

    def _check_datalink_loss(self, t_s: float) -> None:
        """PX4: no GCS heartbeat for COM_DL_LOSS_T -> NAV_DLL_ACT (0 off, 1 Hold, 2 Return, 3 Land, 5 Terminate,
        6 Lockdown = motors off). Only once a GCS has been seen, as PX4 does."""
        action = int(self._p("NAV_DLL_ACT"))
        if action == 0 or self._gcs_seen_s is None or self._datalink_lost:
            return
        if t_s - self._gcs_seen_s <= self._p("COM_DL_LOSS_T"):
            return
        self._datalink_lost = True
        why = "data link lost"
        if int(self._p("COM_DLL_EXCEPT")) & EXCEPTION_BIT.get(self.mode, 0):
            self._emit(Severity.WARNING, "Data link lost")
            return
        self._emit(Severity.CRITICAL, f"Failsafe: {why}")
        self._apply_nav_action(action, t_s, why)

    def offboard_setpoint(self, setpoint: Setpoint, t_s: float) -> None:
        """A valid offboard setpoint arrived (in any mode: PX4 needs the stream before OFFBOARD)."""
        self._offboard.setpoint = setpoint
        self._offboard.time_s = t_s

    def set_geofence(self, fence: Geofence) -> None:
        self.geofence = fence
        self.fence_status = FenceStatus(breach_count=self.fence_status.breach_count)

    def _deny(self, reason: str) -> Outcome:
        self._emit(Severity.CRITICAL, reason)
        return Outcome(CommandResult.DENIED, reason)

    def _offboard_fresh(self, t_s: float) -> bool:
        return self._offboard.setpoint is not None and t_s - self._offboard.time_s <= self._p("COM_OF_LOSS_T")

    # ------------------------------------------------------------------------------ mode entries
    def _enter(self, mode: FlightMode) -> None:
        if self.mode == FlightMode.MISSION and mode != FlightMode.MISSION:
            self.mission.pause()
        self.mode = mode
        self.failsafe_active = False
        pos = self.last_position_ned_m
        self.reposition.stop()
        if mode == FlightMode.MISSION:
            self.mission.begin(self.refresh_nav())
        elif mode in MANUAL_MODES:
            self.manual.reset()
        if mode == FlightMode.HOLD:
            self._hold_sp = TrajectorySetpoint(
                position_ned_m=np.array(pos, dtype=float), yaw_rad=self.last_yaw_rad
            )
            self._brake_into_hold()
        elif mode == FlightMode.LAND:
            self._land_xy = np.array(pos[:2], dtype=float)
            self._still_since_s = None
        elif mode == FlightMode.RETURN_TO_LAUNCH:
            self.rtl.start(self.refresh_nav())
            self._still_since_s = None

    def _brake_into_hold(self) -> None:
        """Entering Hold while moving: decelerate at MPC_ACC_HOR to the stopping point and hold there, as PX4's
        loiter does, instead of flying back to where Hold was entered."""
        if not self._in_air:
            return
        v = self.last_velocity_ned_mps
        vn, ve = float(v[0]), float(v[1])
        speed = math.hypot(vn, ve)
        if speed < HOLD_BRAKE_MIN_SPEED_MPS:
            return
        nav = self.refresh_nav()
        d = speed * speed / (2.0 * self._p("MPC_ACC_HOR"))
        p = nav.position
        stop = (p[0] + vn / speed * d, p[1] + ve / speed * d, p[2])
        self.reposition.start(nav, stop, self.last_yaw_rad, speed, from_point=p)
        self.reposition.tracker.speed_mps = min(speed, self.reposition.tracker.max_speed_mps)
        self._hold_sp = TrajectorySetpoint(position_ned_m=np.array(stop), yaw_rad=self.last_yaw_rad)

    def _start_takeoff(self, height_m: float | None) -> None:
        if height_m is None:
            height_m = self._p("MIS_TAKEOFF_ALT")
        self._takeoff_target_z = self._ground_z() - height_m
        self._takeoff_ramp_z = float(self.last_position_ned_m[2])
        self._takeoff_ramp_speed_mps = 0.0
        self._hold_sp = TrajectorySetpoint(
            position_ned_m=np.array([self.last_position_ned_m[0], self.last_position_ned_m[1], self._takeoff_target_z]),
            yaw_rad=self.last_yaw_rad,
        )

    def _failsafe(self, action: int, t_s: float, why: str) -> None:
        """Apply a PX4 failsafe action code of COM_OBL_RC_ACT's enumeration."""
        names = {0: "Hold", 1: "Hold", 2: "Hold", 3: "Return", 4: "Land", 5: "Hold", 6: "Terminate", 7: "Disarm"}
        if action in (0, 1) and self._in_air and self._manual_available(t_s):
            manual = FlightMode.POSCTL if action == 0 else FlightMode.ALTCTL
            self._emit(Severity.CRITICAL, f"Failsafe: {why}, activating {manual.name}")
            self._enter(manual)
            self.failsafe_active = True
            return
        self._emit(Severity.CRITICAL, f"Failsafe: {why}, activating {names.get(action, 'Hold')}")
        if action in (6, 7):
            if action == 6:
                self.terminate(t_s, why)
            else:
                self.disarm(t_s, force=True, reason=f"failsafe: {why}")
            self._enter(FlightMode.HOLD)  # leave OFFBOARD: re-arming must not resume a dead stream
        elif action == 3 and self._in_air:
            self._enter(FlightMode.RETURN_TO_LAUNCH)
        elif action == 4:
            self._enter(FlightMode.LAND)
        else:
            self._enter(FlightMode.HOLD)
        self.failsafe_active = True

    # --------------------------------------------------------------------------------- the step
    def update(
        self,
        t_s: float,
        position_ned_m: Sequence[float] | FloatArray,
        velocity_ned_mps: Sequence[float] | FloatArray,
        attitude_q_wxyz: Sequence[float] | FloatArray,
        ground_contact: bool,
        dt_s: float,
    ) -> Setpoint | None:
        """Advance the state machine one step; the setpoint to track, or None for motors off.

        The state may be numpy arrays or float tuples (the vehicle passes the physics' tuples); the commander
        keeps references to them as ``last_position_ned_m`` / ``last_velocity_ned_mps`` and never mutates them."""
        self._now_s = t_s
        self.last_position_ned_m = position_ned_m
        self.last_velocity_ned_mps = velocity_ned_mps
        self.last_yaw_rad = yaw_of(attitude_q_wxyz)
        self._update_land_detector(t_s, ground_contact, velocity_ned_mps)
        if self.armed:
            self._auto_disarm(t_s)
        if self.armed:
            self._check_offboard_loss(t_s)
        if self.armed:
            self._check_datalink_loss(t_s)
        if self.armed and self.manual.seen:
            self._check_manual_loss(t_s)
        if t_s >= self._next_fence_check_s:
            self._next_fence_check_s = t_s + 0.02
            self._check_geofence(t_s)
            self._check_battery(t_s)
        if not self.armed:
            self.last_setpoint = None
            return None
        sp = self._mode_setpoint(t_s, dt_s)
        self.last_setpoint = sp
        return sp

    def _update_land_detector(self, t_s: float, ground_contact: bool, vel: Sequence[float] | FloatArray) -> None:
        """In air once the physics leaves the ground while armed; landed on ground contact, or (PX4's land
        detector) after 1 s of commanding a descent without moving."""
        if self._in_air:
            descending = self._landing_now()
            speed = math.sqrt(float(vel[0]) ** 2 + float(vel[1]) ** 2 + float(vel[2]) ** 2)
            if descending and speed < 0.15:
                if self._still_since_s is None:
                    self._still_since_s = t_s
            else:
                self._still_since_s = None
            stuck = self._still_since_s is not None and t_s - self._still_since_s > 1.0
            if (ground_contact and (descending or not self.armed or float(vel[2]) >= -0.05)) or stuck:
                self._in_air = False
                self._landed_since_s = t_s
                self._emit(Severity.INFO, "Landing detected")
        elif not ground_contact and self.armed:
            self._in_air = True
            self._took_off_since_arming = True
            self._landed_since_s = None
            self._still_since_s = None
        elif not ground_contact and not self.armed:
            self._in_air = True  # falling after a forced disarm / termination

    def _auto_disarm(self, t_s: float) -> None:
        if self._in_air:
            return
        if self._took_off_since_arming and self._landed_since_s is not None:
            delay = self._p("COM_DISARM_LAND")
            if delay > 0 and t_s - self._landed_since_s >= delay:
                self.disarm(t_s, reason="auto-disarm after landing")
        elif not self._took_off_since_arming:
            delay = self._p("COM_DISARM_PRFLT")
            if delay > 0 and t_s - self._armed_at_s >= delay:
                self.disarm(t_s, reason="auto-disarm: no takeoff")

    def _check_offboard_loss(self, t_s: float) -> None:
        if self.mode == FlightMode.OFFBOARD and not self._offboard_fresh(t_s):
            self._failsafe(int(self._p("COM_OBL_RC_ACT")), t_s, "offboard signal lost")

    def _check_geofence(self, t_s: float) -> None:
        pos = self.last_position_ned_m
        breach = FenceBreach.NONE
        where = ""
        height = self._ground_z() - float(pos[2])
        max_ver = self._p("GF_MAX_VER_DIST")
        max_hor = self._p("GF_MAX_HOR_DIST")
        if max_ver > 0 and height > max_ver:
            breach, where = FenceBreach.MAXALT, f"altitude {height:.1f} m above max {max_ver:.1f} m"
        else:
            dn, de = float(pos[0] - self.home_position_ned_m[0]), float(pos[1] - self.home_position_ned_m[1])
            if max_hor > 0 and math.hypot(dn, de) > max_hor:
                breach, where = FenceBreach.BOUNDARY, f"{math.hypot(dn, de):.1f} m from home, max {max_hor:.1f} m"
            else:
                v = self.geofence.violation(float(pos[0]), float(pos[1]))
                if v is not None:
                    breach, where = FenceBreach.BOUNDARY, v
        status = self.fence_status
        if breach == FenceBreach.NONE:
            status.breached = False
            return
        if status.breached or not (self.armed and self._in_air):
            return
        status.breached = True
        status.breach_count += 1
        status.breach_type = breach
        status.breach_time_s = t_s
        action = int(self._p("GF_ACTION"))
        if action == 0:
            return
        self._emit(Severity.CRITICAL, f"Geofence breached: {where}")
        if action == 2:
            self._enter(FlightMode.HOLD)
        elif action == 3:
            self._enter(FlightMode.RETURN_TO_LAUNCH)
        elif action == 4:
            self.terminate(t_s, "geofence breached")
        elif action == 5:
            self._enter(FlightMode.LAND)
        self.failsafe_active = action >= 2

    def _check_battery(self, t_s: float) -> None:
        rem = self.battery.remaining
        if rem < self._p("BAT_CRIT_THR") and self._battery_warned < 2:
            self._battery_warned = 2
            self._emit(Severity.CRITICAL, f"Critical battery level {rem:.0%}")
        elif rem < self._p("BAT_LOW_THR") and self._battery_warned < 1:
            self._battery_warned = 1
            self._emit(Severity.WARNING, f"Low battery level {rem:.0%}")
        action = int(self._p("COM_LOW_BAT_ACT"))
        if action == 0 or not (self.armed and self._in_air):
            return
        if rem < self._p("BAT_EMERGEN_THR") and self._battery_action_level < 2 and action in (2, 3):
            self._battery_action_level = 2
            if self.mode != FlightMode.LAND:
                self._emit(Severity.CRITICAL, "Failsafe: emergency battery level, landing")
                self._enter(FlightMode.LAND)
                self.failsafe_active = True
        elif rem < self._p("BAT_CRIT_THR") and self._battery_action_level < 1:
            self._battery_action_level = 1
            target = FlightMode.LAND if action == 2 else FlightMode.RETURN_TO_LAUNCH
            if self.mode not in (target, FlightMode.LAND):
                self._emit(Severity.CRITICAL, f"Failsafe: critical battery level, activating {target.name}")
                self._enter(target)
                self.failsafe_active = True

    def _mode_setpoint(self, t_s: float, dt_s: float) -> Setpoint | None:
        mode = self.mode
        if mode == FlightMode.OFFBOARD:
            return self._offboard.setpoint
        if mode == FlightMode.TAKEOFF:
            return self._takeoff_setpoint(dt_s)
        if mode == FlightMode.LAND:
            return self._land_setpoint(self._land_xy) if self._in_air else None
        if mode == FlightMode.RETURN_TO_LAUNCH:
            return self.rtl.step(self.refresh_nav(t_s, dt_s), self.home_yaw_rad, self._land_fn)
        if mode == FlightMode.MISSION:
            return self._mission_setpoint(t_s, dt_s)
        if mode in MANUAL_MODES:
            return self._manual_setpoint(t_s, dt_s)
        if self.mission.state == MissionState.ACTIVE:
            self.mission.pause()  # left Mission mode by a direct mode change
        if mode == FlightMode.ORBIT:
            if self._in_air:
                return self.orbit.step(self.refresh_nav(t_s, dt_s))
            self._enter(FlightMode.HOLD)
            return None
        # HOLD: idle on the ground, hold the captured position (or fly to the Goto target) in the air
        if not self._in_air:
            return None
        if self.reposition.active:
            sp = self.reposition.step(self.refresh_nav(t_s, dt_s))
            if self.reposition.settled():  # arrived and facing the goal: a plain hold from here on
                self._hold_sp = TrajectorySetpoint(position_ned_m=np.array(self.reposition.tracker.end), yaw_rad=sp.yaw_rad)
                self.reposition.stop()
            return sp
        if self._hold_sp is None:
            self._enter(FlightMode.HOLD)
        return self._hold_sp

    def _mission_setpoint(self, t_s: float, dt_s: float) -> Setpoint | None:
        m = self.mission
        sp = m.step(self.refresh_nav(t_s, dt_s), self._land_fn)
        for severity, text in m.drain_events():
            self._emit(Severity[severity], text)
        if m.request_rtl:
            m.request_rtl = False
            if self._in_air:
                self._enter(FlightMode.RETURN_TO_LAUNCH)
                return self.rtl.step(self.refresh_nav(t_s, dt_s), self.home_yaw_rad, self._land_fn)
        return sp

    def _manual_setpoint(self, t_s: float, dt_s: float) -> Setpoint | None:
        nav = self.refresh_nav(t_s, dt_s)
        if not self._in_air and not self.manual.wants_takeoff():
            self.manual.reset()
            return None  # idle on the ground until the throttle asks for a climb
        if self.mode == FlightMode.POSCTL:
            return self.manual.position_mode(nav)
        return self.manual.altitude_mode(nav)

    def _takeoff_setpoint(self, dt_s: float) -> Setpoint:
        """Vertical ramp at MPC_TKO_SPEED to the takeoff altitude (velocity feed-forward), then HOLD there.

        The ramp's speed is acceleration-limited at both ends (TAKEOFF_RAMP_ACCEL_MPS2: it speeds up from rest
        and slows down as sqrt(2 a d) for the remaining distance d), as PX4's jerk-limited takeoff does. A
        velocity step at either end winds up the velocity integrator while the motors spin up and then
        overshoots the takeoff altitude by ~0.2-0.3 m with PX4's default gains.
        """
        target_z = self._takeoff_target_z
        remaining_m = max(0.0, self._takeoff_ramp_z - target_z)
        accel = TAKEOFF_RAMP_ACCEL_MPS2
        speed = min(
            self._p("MPC_TKO_SPEED"),
            self._takeoff_ramp_speed_mps + accel * dt_s,
            math.sqrt(2.0 * accel * remaining_m),
        )
        ramp_accel_up_mps2 = (speed - self._takeoff_ramp_speed_mps) / dt_s if dt_s > 0 else 0.0
        self._takeoff_ramp_speed_mps = speed
        self._takeoff_ramp_z = max(target_z, self._takeoff_ramp_z - speed * dt_s)
        assert self._hold_sp is not None
        sp = self._target_sp  # reused: its arrays are written in place every step
        hold = self._hold_sp.position_ned_m
        climbing = self._takeoff_ramp_z > target_z
        _set3(sp.position_ned_m, float(hold[0]), float(hold[1]), self._takeoff_ramp_z)
        _set3(sp.velocity_ned_mps, math.nan, math.nan, -speed if climbing else 0.0)
        _set3(sp.acceleration_ned_mps2, math.nan, math.nan, -ramp_accel_up_mps2 if climbing else 0.0)
        sp.yaw_rad = self._hold_sp.yaw_rad
        sp.yaw_rate_radps = float("nan")
        if abs(float(self.last_position_ned_m[2]) - target_z) < 0.1 and self._takeoff_ramp_z <= target_z:
            self._emit(Severity.INFO, "Takeoff complete")
            self.mode = FlightMode.HOLD  # hold the takeoff point, not wherever the vehicle is now
            self._hold_sp = TrajectorySetpoint(
                position_ned_m=np.array(sp.position_ned_m), yaw_rad=self._hold_sp.yaw_rad
            )
            if self._takeoff_target_ne is not None:  # takeoff to a position: fly there at the takeoff altitude
                n, e = self._takeoff_target_ne
                self._takeoff_target_ne = None
                here = (float(sp.position_ned_m[0]), float(sp.position_ned_m[1]), target_z)
                self.reposition.start(self.refresh_nav(), (n, e, target_z), math.nan, None, from_point=here)
        return sp

    def _descent_speed_mps(self) -> float:
        """PX4: MPC_LAND_SPEED below MPC_LAND_ALT2, the full MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1, linear between."""
        height = self._ground_z() - float(self.last_position_ned_m[2])
        slow, fast = self._p("MPC_LAND_SPEED"), self._p("MPC_Z_VEL_MAX_DN")
        alt1, alt2 = self._p("MPC_LAND_ALT1"), self._p("MPC_LAND_ALT2")
        if height <= alt2 or alt1 <= alt2:
            return slow
        if height >= alt1:
            return max(slow, fast)
        a = (height - alt2) / (alt1 - alt2)
        return slow + a * (max(slow, fast) - slow)

    def _land_setpoint(self, xy: Sequence[float] | FloatArray) -> TrajectorySetpoint:
        sp = self._target_sp  # reused: its arrays are written in place every step
        _set3(sp.position_ned_m, float(xy[0]), float(xy[1]), math.nan)
        _set3(sp.velocity_ned_mps, math.nan, math.nan, self._descent_speed_mps())
        _set3(sp.acceleration_ned_mps2, math.nan, math.nan, math.nan)
        sp.yaw_rad = float("nan")
        sp.yaw_rate_radps = 0.0
        return sp
