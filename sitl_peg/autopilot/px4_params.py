"""PX4 parameters beyond the control cascade's: navigator (mission, return, loiter, orbit), commander (manual
control, failsafes), trajectory limits of the automatic and manual modes, battery, and the sensor/system
parameters a ground station expects, with PX4's names, types, defaults, ranges and units.

Metadata follows PX4's parameter definitions (``*_params.yaml`` / ``*_params.c`` of the navigator, commander,
mc_pos_control, battery, sensors and flight-task modules). Where PX4 gives no bound the range here is the
widest the type allows (PX4 itself does not enforce ranges; ground stations do). Where a default differs from
PX4's, the description says why. Every parameter listed here either changes this vehicle's behaviour (the
description of those says "used") or exists so that scripts and ground stations that read or set it keep
working (their value is stored and reported, nothing else).

:func:`parse_qgc_params` reads a QGroundControl ``.params`` file (``sitl-peg vehicle --params FILE``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from sitl_peg.autopilot.params import INT32_MAX, INT32_MIN, ParamSpec, ParamTable, ParamType

F32_MAX = 3.0e38  # "no bound" for a FLOAT parameter (below float32's largest value)


def _F(name: str, default: float, lo: float | None, hi: float | None, unit: str, desc: str) -> ParamSpec:
    return ParamSpec(name, ParamType.FLOAT, float(default), -F32_MAX if lo is None else float(lo),
                     F32_MAX if hi is None else float(hi), desc, unit)  # fmt: skip


def _I(name: str, default: int, lo: int | None, hi: int | None, desc: str, unit: str = "") -> ParamSpec:
    return ParamSpec(name, ParamType.INT32, int(default), INT32_MIN if lo is None else int(lo),
                     INT32_MAX if hi is None else int(hi), desc, unit)  # fmt: skip


# fmt: off
PX4_PARAMS: tuple[ParamSpec, ...] = (
    # -- mission (navigator) ---------------------------------------------------------------------------------
    _F("NAV_ACC_RAD", 10.0, 0.05, 200.0, "m",
       "Used: default horizontal acceptance radius of a waypoint when the item's param2 is 0"),
    _F("NAV_MC_ALT_RAD", 0.8, 0.05, 200.0, "m", "Used: vertical acceptance radius of multicopter waypoints"),
    _F("NAV_FW_ALT_RAD", 10.0, 0.05, 200.0, "m", "Fixed-wing altitude acceptance radius (stored only)"),
    _F("NAV_LOITER_RAD", 80.0, -10000.0, 10000.0, "m", "Fixed-wing loiter radius (stored only)"),
    _F("NAV_MIN_LTR_ALT", -1.0, -1.0, None, "m", "Minimum loiter altitude above home (stored only)"),
    _I("NAV_FORCE_VT", 1, 0, 1, "Force VTOL takeoff and land (stored only)"),
    _I("NAV_TRAFF_AVOID", 1, 0, 5, "Traffic avoidance action (stored only)"),
    _I("NAV_RCL_ACT", 2, 1, 7,
       "Used: manual control loss action: 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm, 7 Hold (no failsafe)"),
    _F("MIS_YAW_TMT", 10.0, -1.0, 60.0, "s",
       "Used: waypoint heading timeout (0 don't wait, -1 wait indefinitely; a non-forced heading is accepted "
       "at once when the timeout is enabled, as PX4 does)"),
    _F("MIS_YAW_ERR", 12.0, 0.0, 90.0, "deg", "Used: yaw error within which a waypoint heading is reached"),
    _I("MIS_TKO_LAND_REQ", 0, 0, 5, "Mission takeoff/landing requirement (stored only)"),
    _F("MIS_DIST_1WP", 10000.0, -1.0, 100000.0, "m",
       "Used: a warning is sent if the first waypoint is farther than this from home (<= 0 off)"),
    _I("MIS_MNT_YAW_CTL", 0, 0, 1, "Gimbal yaw control in missions (stored only)"),
    _F("MIS_COMMAND_TOUT", 0.0, 0.0, None, "s", "Payload command timeout (stored only)"),
    # -- return mode -----------------------------------------------------------------------------------------
    _F("RTL_DESCEND_ALT", 30.0, 0.0, None, "m",
       "Used: after returning the vehicle descends to this height above home, waits RTL_LAND_DELAY, then lands"),
    _F("RTL_LAND_DELAY", 0.0, -1.0, None, "s",
       "Used: wait at RTL_DESCEND_ALT before landing (-1: loiter there without landing)"),
    _F("RTL_MIN_DIST", 10.0, 0.5, None, "m",
       "Used: within this horizontal distance of home the return altitude comes from RTL_CONE_ANG"),
    _I("RTL_TYPE", 0, 0, 6, "Return type (stored only: this vehicle always returns directly home, as with 0)"),
    _I("RTL_CONE_ANG", 45, 0, 90,
       "Used: half-angle of the return altitude cone around home (0: always RTL_RETURN_ALT, 90: RTL_DESCEND_ALT)",
       "deg"),
    _I("RTL_PLD_MD", 0, 0, 2, "Return precision land mode (stored only)"),
    _F("RTL_LOITER_RAD", 80.0, 25.0, None, "m", "Loiter radius of the return descent (fixed-wing; stored only)"),
    # -- commander: manual control, failsafes, arming --------------------------------------------------------
    _I("COM_RC_IN_MODE", 3, 0, 8,
       "Used: manual control source: 0 RC only (MANUAL_CONTROL ignored), 1 MAVLink only, 2 RC or MAVLink with "
       "fallback, 3 RC or MAVLink keep first, 4 disabled, 5-8 priority orders (the simulator has no RC receiver, "
       "so every value but 0 and 4 takes the MAVLink joystick)"),
    _F("COM_RC_LOSS_T", 0.5, 0.0, 35.0, "s", "Used: manual control loss timeout"),
    _I("COM_RCL_EXCEPT", 0, 0, 31,
       "Used: modes without manual control loss failsafe (bits: 0 Mission, 1 Auto modes, 2 Offboard)"),
    _I("COM_DLL_EXCEPT", 0, 0, 31, "Used: modes without datalink loss failsafe (bits: 0 Mission, 1 Auto, 2 Offboard)"),
    _I("COM_HOME_EN", 1, 0, 1, "Home position enabled (stored only; home is always set on arming)"),
    _I("COM_HOME_IN_AIR", 0, 0, 1, "Allow setting home after takeoff (stored only)"),
    _I("COM_ARM_WO_GPS", 1, 0, 2, "Arming without GNSS (stored only: the simulated GNSS always has a fix)"),
    _I("COM_LOW_BAT_ACT", 0, 0, 3,
       "Used: battery failsafe at BAT_CRIT_THR: 0 warning, 2 Land, 3 Return at critical and Land at emergency"),
    _F("COM_FAIL_ACT_T", 5.0, 0.0, 25.0, "s", "Delay before a failsafe action (stored only: actions apply at once)"),
    _I("COM_ARMABLE", 1, 0, 1, "Used: 0 disallows arming"),
    _F("COM_ARM_BAT_MIN", -1.0, -1.0, 0.9, "norm", "Used: minimum battery for arming (negative: BAT_CRIT_THR)"),
    _I("COM_ARM_MIS_REQ", 0, 0, 1, "Used: require a valid mission to arm"),
    _F("COM_SPOOLUP_TIME", 1.0, 0.0, 30.0, "s", "Delay between arming and navigation (stored only)"),
    _F("COM_POS_FS_EPH", 5.0, -1.0, 400.0, "m", "Horizontal position error failsafe threshold (stored only)"),
    _I("COM_FLT_TIME_MAX", -1, -1, None, "Maximum flight time before Return (stored only)", "s"),
    _F("COM_WIND_WARN", -1.0, -1.0, None, "m/s", "Wind speed warning threshold (stored only; the simulator has no wind)"),
    _I("COM_PREARM_MODE", 0, 0, 2, "Prearmed state condition (stored only)"),
    _I("COM_FORCE_SAFETY", 0, 0, 1, "Force safety on disarm (stored only)"),
    _I("COM_FLIGHT_UUID", 0, 0, None, "Next flight UUID (stored only)"),
    # -- trajectory limits of the automatic modes (mc_pos_control) -------------------------------------------
    _F("MPC_XY_CRUISE", 5.0, 3.0, 20.0, "m/s",
       "Used: horizontal speed of Mission, Return, Goto and Orbit approach unless a command sets another"),
    _F("MPC_Z_V_AUTO_UP", 3.0, 0.5, 8.0, "m/s", "Used: climb speed of the automatic modes"),
    _F("MPC_Z_V_AUTO_DN", 1.5, 0.5, 4.0, "m/s", "Used: descent speed of the automatic modes (landing: MPC_LAND_*)"),
    _F("MPC_JERK_AUTO", 4.0, 1.0, 80.0, "m/s^3", "Jerk limit of the automatic modes (stored only)"),
    _F("MPC_XY_TRAJ_P", 0.5, 0.1, 1.0, "", "Trajectory position error gain (stored only)"),
    _F("MPC_XY_ERR_MAX", 2.0, 0.0, 10.0, "m",
       "Used: the automatic modes' setpoint slows down as the tracking error approaches this (0 off)"),
    _I("MPC_YAW_MODE", 0, 0, 5,
       "Used: heading in Mission mode: 0 towards waypoint, 1 towards home, 2 away from home, 3 along trajectory, "
       "4 towards waypoint (yaw first, flown as 0), 5 fixed (Goto and Return always head towards their target)"),
    _F("MPC_YAWRAUTO_MAX", 60.0, 5.0, 360.0, "deg/s", "Used: yaw rate limit of the automatic modes"),
    _F("MPC_ACC_UP_MAX", 4.0, 2.0, 15.0, "m/s^2", "Maximum upwards acceleration in climb rate controlled modes (stored only)"),
    _F("MPC_ACC_DOWN_MAX", 3.0, 2.0, 15.0, "m/s^2", "Maximum downwards acceleration in climb rate controlled modes (stored only)"),
    _F("MPC_TKO_RAMP_T", 3.0, 0.0, 5.0, "s", "Smooth takeoff ramp time constant (stored only)"),
    _F("MPC_LAND_ALT3", 1.0, 0.0, 122.0, "m", "Landing crawl height with a distance sensor (stored only: none fitted)"),
    _F("MPC_LAND_CRWL", 0.3, 0.1, None, "m/s", "Landing crawl speed (stored only)"),
    # -- manual modes ----------------------------------------------------------------------------------------
    _I("MPC_POS_MODE", 4, 0, 4,
       "Position/Altitude mode variant (0 direct velocity, 4 acceleration based); both are flown as direct velocity "
       "with MPC_ACC_HOR_MAX as the acceleration limit"),
    _F("MPC_VEL_MANUAL", 10.0, 3.0, 20.0, "m/s", "Used: maximum horizontal velocity in Position mode"),
    _F("MPC_VEL_MAN_SIDE", -1.0, -1.0, 20.0, "m/s", "Used: maximum sideways velocity in Position mode (<0: MPC_VEL_MANUAL)"),
    _F("MPC_VEL_MAN_BACK", -1.0, -1.0, 20.0, "m/s", "Used: maximum backward velocity in Position mode (<0: MPC_VEL_MANUAL)"),
    _F("MPC_ACC_HOR_MAX", 5.0, 2.0, 15.0, "m/s^2", "Used: horizontal acceleration limit in Position mode"),
    _F("MPC_JERK_MAX", 8.0, 0.5, 500.0, "m/s^3", "Jerk limit in Position/Altitude mode (stored only)"),
    _F("MPC_MAN_TILT_MAX", 35.0, 1.0, 70.0, "deg", "Used: maximum tilt in Altitude mode"),
    _F("MPC_MAN_Y_MAX", 150.0, 0.0, 400.0, "deg/s", "Used: maximum yaw rate in Altitude and Position mode"),
    _F("MPC_MAN_Y_TAU", 0.08, 0.0, 5.0, "s", "Manual yaw rate input filter time constant (stored only)"),
    _F("MPC_MANTHR_MIN", 0.08, 0.0, 1.0, "norm", "Minimum collective thrust in Stabilized mode (stored only)"),
    _I("MPC_THR_CURVE", 0, 0, 2, "Thrust curve in Stabilized mode (stored only)"),
    _F("MPC_HOLD_MAX_XY", 0.8, 0.0, 3.0, "m/s", "Maximum horizontal velocity for position hold (stored only)"),
    _F("MPC_HOLD_MAX_Z", 0.6, 0.0, 3.0, "m/s", "Maximum vertical velocity for position hold (stored only)"),
    # -- orbit (flight task) ---------------------------------------------------------------------------------
    _F("MC_ORBIT_RAD_MAX", 1000.0, 1.0, 10000.0, "m", "Used: maximum orbit radius"),
    _I("MC_ORBIT_YAW_MOD", 0, 0, 4,
       "Used: default yaw behaviour in Orbit: 0 front to centre, 1 hold initial heading, 2 uncontrolled, 3 tangent, "
       "4 RC controlled (flown as 0)"),
    # -- battery ---------------------------------------------------------------------------------------------
    _F("BAT_EMERGEN_THR", 0.05, 0.03, 0.5, "norm", "Used: emergency battery level (COM_LOW_BAT_ACT 3 lands there)"),
    # -- simulated GNSS --------------------------------------------------------------------------------------
    _I("SIM_GPS_USED", 10, 0, 50, "Used: number of satellites the simulated GNSS reports (fewer than 6: no 3D fix)"),
    # -- system, sensors, calibration (what ground stations read at connection) ------------------------------
    _I("SYS_AUTOSTART", 4001, 0, 9999999, "Airframe id (4001: generic quadrotor X, as PX4's x500 SITL)"),
    _I("SYS_HITL", 0, -1, 2, "Hardware-in-the-loop (stored only)"),
    _I("SYS_PARAM_VER", 1, 0, None, "Parameter version (stored only)"),
    _I("SYS_HAS_GPS", 1, 0, 1, "GNSS fitted (stored only)"),
    _I("SYS_HAS_MAG", 1, 0, 4, "Number of magnetometers (stored only)"),
    _I("SYS_HAS_BARO", 1, 0, 1, "Barometer fitted (stored only)"),
    _I("MAV_TYPE", 2, 0, 50, "MAVLink vehicle type (2: quadrotor)"),
    _I("CAL_ACC0_ID", 1310988, None, None, "Device id of the simulated accelerometer (non-zero: calibrated)"),
    _I("CAL_GYRO0_ID", 1310988, None, None, "Device id of the simulated gyroscope (non-zero: calibrated)"),
    _I("CAL_MAG0_ID", 197388, None, None, "Device id of the simulated magnetometer (non-zero: calibrated)"),
    _I("CAL_MAG0_ROT", -1, -1, 40, "Magnetometer 0 rotation (-1: internal)"),
    _I("CAL_MAG1_ID", 0, None, None, "Magnetometer 1 device id (none)"),
    _I("CAL_MAG1_ROT", -1, -1, 40, "Magnetometer 1 rotation"),
    _I("CAL_MAG2_ID", 0, None, None, "Magnetometer 2 device id (none)"),
    _I("CAL_MAG2_ROT", -1, -1, 40, "Magnetometer 2 rotation"),
    _I("CAL_MAG3_ID", 0, None, None, "Magnetometer 3 device id (none)"),
    _I("CAL_MAG3_ROT", -1, -1, 40, "Magnetometer 3 rotation"),
    _I("SENS_BOARD_ROT", 0, 0, 40, "Board rotation (stored only)"),
    _F("SENS_BOARD_X_OFF", 0.0, None, None, "deg", "Board roll offset (stored only)"),
    _F("SENS_BOARD_Y_OFF", 0.0, None, None, "deg", "Board pitch offset (stored only)"),
    _F("SENS_BOARD_Z_OFF", 0.0, None, None, "deg", "Board yaw offset (stored only)"),
    _F("SENS_DPRES_OFF", 0.0, None, None, "Pa", "Differential pressure offset (stored only)"),
    _I("TRIG_MODE", 0, 0, 4, "Camera trigger mode (stored only: no camera)"),
    _I("UAVCAN_ENABLE", 0, 0, 3, "UAVCAN (stored only)"),
)
# fmt: on


def add_px4_params(table: ParamTable) -> None:
    """Append the parameters above that the table lacks (idempotent)."""
    for spec in PX4_PARAMS:
        if spec.name not in table:
            table.add(spec)


# ------------------------------------------------------------------------------------------ QGC .params files
@dataclass(frozen=True)
class ParamFileEntry:
    """One line of a QGroundControl parameter file."""

    line: int
    component_id: int
    name: str
    value: float
    mav_param_type: int


class ParamFileError(ValueError):
    """A parameter file that cannot be read; the message names the file and the line."""


#: MAV_PARAM_TYPE values of integer parameters (UINT8 .. INT64)
INTEGER_PARAM_TYPES = frozenset(range(1, 9))


def parse_qgc_params(path: str | Path) -> list[ParamFileEntry]:
    """Entries of a QGC ``.params`` file: ``vehicle-id<TAB>component-id<TAB>name<TAB>value<TAB>type`` per line,
    ``#`` comments (as QGroundControl writes and PX4's ``param import`` reads them)."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ParamFileError(f"{p}: cannot read parameter file: {exc}") from exc
    out: list[ParamFileEntry] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 5:
            raise ParamFileError(f"{p}:{number}: expected 'vehicle component name value type', got {raw!r}")
        try:
            comp, value, ptype = int(parts[1]), float(parts[3]), int(parts[4])
        except ValueError:
            raise ParamFileError(f"{p}:{number}: component, value and type must be numbers, got {raw!r}") from None
        if not math.isfinite(value):
            raise ParamFileError(f"{p}:{number}: {parts[2]} value {parts[3]} is not finite")
        out.append(ParamFileEntry(number, comp, parts[2], value, ptype))
    return out


@dataclass
class ParamFileResult:
    applied: list[str]
    unknown: list[str]  # names this vehicle does not have (a real PX4's file has ~1000)
    rejected: list[str]  # "NAME: reason"
    clamped: list[str] = dataclasses.field(default_factory=list)  # "NAME: stored v, flown as w" (outside its range)


def apply_param_entries(table: ParamTable, entries: Iterable[ParamFileEntry], skip: Iterable[str] = ()) -> ParamFileResult:
    """Set every known parameter of the autopilot component (1) from ``entries``; unknown names are skipped and
    reported, values the table refuses (not a number of the type) are reported and leave the parameter unchanged,
    values outside their range are stored as PX4 stores them and flown clamped (:meth:`ParamTable.set_any`,
    reported in ``clamped``)."""
    skipped = set(skip)
    res = ParamFileResult([], [], [])
    for e in entries:
        if e.component_id not in (0, 1) or e.name in skipped:
            continue
        if e.name not in table:
            res.unknown.append(e.name)
            continue
        spec = table.spec(e.name)
        value: float | int = e.value
        if spec.type is ParamType.INT32:
            if not float(value).is_integer():
                res.rejected.append(f"{e.name}: {e.value} is not an integer (line {e.line})")
                continue
            value = int(value)
        try:
            stored, flown = table.set_any(e.name, value)
        except ValueError as exc:
            res.rejected.append(f"{e.name}: {exc} (line {e.line})")
            continue
        res.applied.append(e.name)
        if stored != flown:
            res.clamped.append(f"{e.name}: stored {stored}, outside [{spec.min}, {spec.max}]: flown as {flown} (line {e.line})")
    return res
