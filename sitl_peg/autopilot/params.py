"""The autopilot's parameter table: PX4 names, types, defaults, ranges, and change listeners.

The MAVLink edge serves it over the parameter protocol (PX4 encodes INT32 values bytewise in the float
field, so every value here is exactly representable as int32 or float32). The control cascade and the
commander read it live: a ``set`` changes behaviour from the next update.

Defaults are PX4's (v1.14) where PX4 has the parameter, except where an entry's description says why not.
:meth:`ParamTable.for_airframe` seeds the envelope parameters (speeds, tilt, hover thrust, battery) from an
:class:`~sitl_peg.airframe.Airframe`.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from sitl_peg.airframe import Airframe

INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
PARAM_ID_MAX_LEN = 16  # MAVLink param_id is char[16]


class ParamType(enum.Enum):
    """MAVLink parameter types the table uses (values are MAV_PARAM_TYPE)."""

    INT32 = 6
    FLOAT = 9  # MAV_PARAM_TYPE_REAL32


ParamValue = int | float
ParamListener = Callable[[str, ParamValue], None]


class ParamReader(Protocol):
    """What the autopilot's logic needs of a parameter table: a value by name."""

    def get(self, name: str) -> float: ...


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


@dataclass(frozen=True)
class ParamSpec:
    """Definition of one parameter; ``unit`` is informational (PX4's metadata unit string)."""

    name: str
    type: ParamType
    default: ParamValue
    min: ParamValue
    max: ParamValue
    description: str
    unit: str = ""

    def __post_init__(self) -> None:
        if not self.name or len(self.name) > PARAM_ID_MAX_LEN or not self.name.isascii():
            raise ValueError(f"parameter name {self.name!r} must be 1..{PARAM_ID_MAX_LEN} ASCII characters")
        if not isinstance(self.type, ParamType):
            raise ValueError(f"parameter {self.name}: type must be a ParamType, got {self.type!r}")
        for label in ("default", "min", "max"):
            v = getattr(self, label)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"parameter {self.name}: {label} must be a finite number, got {v!r}")
            if self.type is ParamType.INT32 and (not float(v).is_integer() or not INT32_MIN <= v <= INT32_MAX):
                raise ValueError(f"parameter {self.name}: INT32 {label} must be an int32, got {v!r}")
        if not self.min <= self.default <= self.max:
            raise ValueError(f"parameter {self.name}: default {self.default} outside [{self.min}, {self.max}]")

    def coerce(self, value: object, check_range: bool = True) -> ParamValue:
        """The value as it would be stored (int for INT32, float32-rounded float for FLOAT), or ValueError; without
        ``check_range`` any finite value of the type (an int32 for INT32) is taken."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"parameter {self.name}: value must be a number, got {type(value).__name__} {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"parameter {self.name}: value must be finite, got {value}")
        if self.type is ParamType.INT32:
            if not float(value).is_integer():
                raise ValueError(f"parameter {self.name} is INT32: value must be an integer, got {value}")
            lo, hi = (self.min, self.max) if check_range else (INT32_MIN, INT32_MAX)
        else:
            lo, hi = (_f32(float(self.min)), _f32(float(self.max))) if check_range else (-math.inf, math.inf)
        if not lo <= value <= hi:
            unit = f" {self.unit}" if self.unit else ""
            raise ValueError(f"parameter {self.name}: value {value} outside [{self.min}, {self.max}]{unit}")
        stored: ParamValue = int(value) if self.type is ParamType.INT32 else _f32(float(value))
        return stored


def _F(name: str, default: float, lo: float, hi: float, unit: str, desc: str) -> ParamSpec:
    return ParamSpec(name, ParamType.FLOAT, float(default), float(lo), float(hi), desc, unit)


def _I(name: str, default: int, lo: int, hi: int, desc: str, unit: str = "") -> ParamSpec:
    return ParamSpec(name, ParamType.INT32, int(default), int(lo), int(hi), desc, unit)


# fmt: off
DEFAULT_PARAMS: tuple[ParamSpec, ...] = (
    # -- multicopter position control (mc_pos_control) ------------------------------------------
    _F("MPC_XY_P", 0.95, 0.0, 2.0, "1/s", "Horizontal position error to velocity setpoint gain"),
    _F("MPC_Z_P", 1.0, 0.0, 1.5, "1/s", "Vertical position error to velocity setpoint gain"),
    _F("MPC_XY_VEL_P_ACC", 1.8, 1.2, 5.0, "1/s", "Horizontal velocity error to acceleration gain"),
    _F("MPC_XY_VEL_I_ACC", 0.4, 0.0, 60.0, "1/s^2", "Horizontal velocity integral gain"),
    _F("MPC_XY_VEL_D_ACC", 0.2, 0.1, 2.0, "", "Horizontal velocity derivative gain (on measured acceleration)"),
    _F("MPC_Z_VEL_P_ACC", 4.0, 2.0, 15.0, "1/s", "Vertical velocity error to acceleration gain"),
    _F("MPC_Z_VEL_I_ACC", 2.0, 0.2, 3.0, "1/s^2", "Vertical velocity integral gain"),
    _F("MPC_Z_VEL_D_ACC", 0.0, 0.0, 2.0, "", "Vertical velocity derivative gain (on measured acceleration)"),
    _F("MPC_VELD_LP", 5.0, 0.0, 10.0, "Hz", "Low-pass cutoff of the velocity derivative (0 = no filter)"),
    _F("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, "m/s", "Maximum horizontal velocity (seeded from the airframe)"),
    _F("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "m/s", "Maximum climb rate (seeded from the airframe)"),
    _F("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "m/s", "Maximum descent rate (seeded from the airframe)"),
    _F("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0, "deg", "Maximum tilt angle in air (seeded from the airframe)"),
    _F("MPC_ACC_HOR", 3.0, 2.0, 15.0, "m/s^2",
       "Horizontal acceleration of the automatic modes' trajectory generator (as in PX4, offboard setpoints "
       "are not limited by it; seeded from the airframe)"),
    _F("MPC_THR_HOVER", 0.5, 0.1, 0.8, "norm", "Hover thrust (seeded from the airframe's true hover thrust)"),
    _F("MPC_THR_MIN", 0.12, 0.05, 1.0, "norm", "Minimum collective thrust in position/velocity control"),
    _F("MPC_THR_MAX", 1.0, 0.0, 1.0, "norm", "Maximum collective thrust in position/velocity control"),
    _F("MPC_THR_XY_MARG", 0.3, 0.0, 0.5, "norm", "Horizontal thrust margin kept when vertical thrust saturates"),
    _F("MPC_TKO_SPEED", 1.5, 1.0, 5.0, "m/s", "Takeoff climb rate"),
    _F("MPC_LAND_SPEED", 0.7, 0.6, 4.0, "m/s", "Landing descent rate"),
    # -- multicopter attitude and rate control (mc_att_control, mc_rate_control) --------------
    _F("MC_ROLL_P", 6.5, 0.0, 12.0, "1/s", "Roll attitude error to rate gain"),
    _F("MC_PITCH_P", 6.5, 0.0, 12.0, "1/s", "Pitch attitude error to rate gain"),
    _F("MC_YAW_P", 2.8, 0.0, 5.0, "1/s", "Yaw attitude error to rate gain"),
    _F("MC_YAW_WEIGHT", 0.4, 0.0, 1.0, "", "Yaw weight in the attitude error: tilt is corrected first, yaw after"),
    _F("MC_ROLLRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "Maximum roll rate"),
    _F("MC_PITCHRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "Maximum pitch rate"),
    _F("MC_YAWRATE_MAX", 200.0, 0.0, 1800.0, "deg/s", "Maximum yaw rate (seeded from the airframe)"),
    _F("MC_ROLLRATE_P", 0.15, 0.01, 0.5, "", "Roll rate P gain (normalised torque per rad/s)"),
    _F("MC_ROLLRATE_I", 0.2, 0.0, 3.0, "", "Roll rate I gain"),
    _F("MC_ROLLRATE_D", 0.003, 0.0, 0.01, "", "Roll rate D gain"),
    _F("MC_RR_INT_LIM", 0.3, 0.0, 1.0, "", "Roll rate integrator limit"),
    _F("MC_PITCHRATE_P", 0.15, 0.01, 0.6, "", "Pitch rate P gain (normalised torque per rad/s)"),
    _F("MC_PITCHRATE_I", 0.2, 0.0, 3.0, "", "Pitch rate I gain"),
    _F("MC_PITCHRATE_D", 0.003, 0.0, 0.01, "", "Pitch rate D gain"),
    _F("MC_PR_INT_LIM", 0.3, 0.0, 1.0, "", "Pitch rate integrator limit"),
    _F("MC_YAWRATE_P", 0.2, 0.0, 0.6, "", "Yaw rate P gain (normalised torque per rad/s)"),
    _F("MC_YAWRATE_I", 0.1, 0.0, 0.6, "", "Yaw rate I gain"),
    _F("MC_YR_INT_LIM", 0.3, 0.0, 1.0, "", "Yaw rate integrator limit"),
    _F("MC_DTERM_CUTOFF", 30.0, 0.0, 1000.0, "Hz", "Low-pass cutoff of the rate D term (0 = no filter)"),
    # -- commander, failsafes, navigator ---------------------------------------------------------
    _F("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "s", "Offboard setpoint timeout before the COM_OBL_RC_ACT failsafe"),
    _I("COM_OBL_RC_ACT", 5, 0, 7,
       "Offboard loss action: 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm. "
       "PX4's default is 0 (Position), which needs RC sticks; a simulator has no RC, so the default here is 5 "
       "(Hold) to make the failsafe deterministic."),
    _F("COM_DISARM_LAND", 2.0, -1.0, 20.0, "s", "Auto-disarm this long after landing (-1 off)"),
    _F("COM_DISARM_PRFLT", 10.0, -1.0, 20.0, "s", "Auto-disarm this long after arming without takeoff (-1 off)"),
    _I("COM_DL_LOSS_T", 10, 5, 300, "GCS datalink loss timeout", "s"),
    _I("NAV_DLL_ACT", 0, 0, 6, "Datalink loss action: 0 off, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Lockdown"),
    _F("MIS_TAKEOFF_ALT", 2.5, 0.0, 1000.0, "m", "Takeoff altitude above home"),
    _F("RTL_RETURN_ALT", 60.0, 0.0, 1000.0, "m", "Return-to-launch altitude above home"),
    # -- geofence ------------------------------------------------------------------------------
    _I("GF_ACTION", 1, 0, 5,
       "Geofence breach action: 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land "
       "(PX4's default is 2 Hold; 1 here so a match referee, not the vehicle, decides)"),
    _F("GF_MAX_HOR_DIST", 0.0, 0.0, 10000.0, "m", "Maximum horizontal distance from home (0 off)"),
    _F("GF_MAX_VER_DIST", 0.0, 0.0, 10000.0, "m", "Maximum height above home (0 off)"),
    # -- system and battery ----------------------------------------------------------------------
    _I("MAV_SYS_ID", 1, 1, 250, "MAVLink system id (instance i uses i+1)"),
    _I("BAT_N_CELLS", 4, 1, 14, "Number of battery cells in series (seeded from the airframe)"),
    _F("BAT_CAPACITY", 5000.0, -1.0, 100000.0, "mAh", "Battery capacity (seeded from the airframe; PX4 -1 unknown)"),
    _F("BAT_LOW_THR", 0.15, 0.12, 0.5, "norm", "Low battery warning threshold (remaining fraction)"),
    _F("BAT_CRIT_THR", 0.07, 0.05, 0.5, "norm", "Critical battery threshold (remaining fraction)"),
    _F("SIM_SPEED_FACTOR", 1.0, 0.01, 100.0, "",
       "Simulated time per wall-clock second (PX4 takes this from the PX4_SIM_SPEED_FACTOR environment)"),
)
# fmt: on


def airframe_seeds(airframe: Airframe) -> dict[str, float]:
    """The parameters an airframe determines (PX4 names and units), before clipping into their ranges."""
    return {
        "MPC_XY_VEL_MAX": airframe.max_horizontal_speed_mps,
        "MPC_Z_VEL_MAX_UP": airframe.max_climb_speed_mps,
        "MPC_Z_VEL_MAX_DN": airframe.max_descent_speed_mps,
        "MPC_TILTMAX_AIR": math.degrees(airframe.max_tilt_rad),
        "MPC_ACC_HOR": airframe.max_horizontal_accel_mps2,
        "MPC_THR_HOVER": airframe.hover_thrust_normalised,
        "MC_YAWRATE_MAX": math.degrees(airframe.max_yaw_rate_radps),
        "MPC_THR_MIN": airframe.min_specific_thrust_mps2 / airframe.max_specific_thrust_mps2,
        "BAT_N_CELLS": airframe.battery_cells,
        "BAT_CAPACITY": airframe.battery_capacity_mah,
    }


class ParamTable:
    """Named parameters with PX4 types and ranges, stable indices (MAVLink param_index) and listeners."""

    def __init__(self, specs: Iterable[ParamSpec] = DEFAULT_PARAMS) -> None:
        self._specs: dict[str, ParamSpec] = {}
        self._values: dict[str, ParamValue] = {}
        self._order: list[str] = []
        self._index: dict[str, int] = {}
        self._listeners: list[ParamListener] = []
        self._version = 0
        #: values stored outside their range (PX4 stores any value: ranges are metadata); the vehicle flies with
        #: the value clamped into the range (:meth:`get`), the wire reports what is stored (:meth:`stored`)
        self._outside: dict[str, ParamValue] = {}
        for spec in specs:
            self.add(spec)

    @classmethod
    def for_airframe(cls, airframe: Airframe, specs: Iterable[ParamSpec] = DEFAULT_PARAMS) -> ParamTable:
        """A table whose envelope defaults come from the airframe (clipped into each param's range)."""
        table = cls(specs)
        for name, value in airframe_seeds(airframe).items():
            if name not in table._specs:
                continue
            spec = table._specs[name]
            clipped = min(max(value, spec.min), spec.max)
            if spec.type is ParamType.INT32:
                clipped = int(round(clipped))
            stored = spec.coerce(clipped)
            table._specs[name] = ParamSpec(spec.name, spec.type, stored, spec.min, spec.max, spec.description, spec.unit)
            table._values[name] = stored
        return table

    # ---- definition ---------------------------------------------------------------------------
    def add(self, spec: ParamSpec) -> None:
        """Append a parameter (index = current count). Task-specific modules extend the table this way."""
        if spec.name in self._specs:
            raise ValueError(f"parameter {spec.name} is already defined")
        self._specs[spec.name] = spec
        self._values[spec.name] = spec.coerce(spec.default)
        self._index[spec.name] = len(self._order)
        self._order.append(spec.name)

    # ---- access -------------------------------------------------------------------------------
    def get(self, name: str) -> ParamValue:
        try:
            return self._values[name]
        except KeyError:
            raise KeyError(f"unknown parameter {name!r}") from None

    def spec(self, name: str) -> ParamSpec:
        try:
            return self._specs[name]
        except KeyError:
            raise KeyError(f"unknown parameter {name!r}") from None

    def stored(self, name: str) -> ParamValue:
        """What is stored and reported for ``name``: its value, or the out-of-range value a PARAM_SET stored."""
        return self._outside.get(name, self.get(name))

    def set_any(self, name: str, value: object) -> tuple[ParamValue, ParamValue]:
        """PX4's PARAM_SET: store any finite value of the parameter's type; one outside the range is kept as sent
        (:meth:`stored`) and flown clamped into the range (:meth:`get`, listeners). Returns (stored, flown)."""
        spec = self.spec(name)
        raw = spec.coerce(value, check_range=False)
        flown = self.set(name, min(max(raw, spec.min), spec.max))
        if raw != flown:
            self._outside[name] = raw
        return raw, flown

    def set(self, name: str, value: object) -> ParamValue:
        """Store a value (range-checked, type-coerced) and notify listeners; returns what is stored."""
        spec = self.spec(name)
        stored = spec.coerce(value)
        self._outside.pop(name, None)
        changed = stored != self._values[name]
        self._values[name] = stored
        if changed:
            self._version += 1
            for cb in list(self._listeners):
                cb(name, stored)
        return stored

    def reset_to_defaults(self) -> None:
        for name in self._order:
            self.set(name, self._specs[name].default)

    def names(self) -> list[str]:
        return list(self._order)

    def index_of(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"unknown parameter {name!r}") from None

    def name_at(self, index: int) -> str:
        if not 0 <= index < len(self._order):
            raise IndexError(f"parameter index {index} out of range 0..{len(self._order) - 1}")
        return self._order[index]

    @property
    def count(self) -> int:
        return len(self._order)

    @property
    def version(self) -> int:
        """Increments on every effective change: readers cache derived values and refresh on change."""
        return self._version

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __len__(self) -> int:
        return len(self._order)

    # ---- listeners ------------------------------------------------------------------------------
    def add_listener(self, callback: ParamListener) -> None:
        """Call ``callback(name, stored_value)`` after every change."""
        self._listeners.append(callback)

    def remove_listener(self, callback: ParamListener) -> None:
        self._listeners.remove(callback)
