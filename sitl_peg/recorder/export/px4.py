"""One ULog per vehicle with PX4 uORB topic and field names, for PX4 Flight Review, pyulog and PlotJuggler.

Timestamps are sim time in µs (the slot PX4 fills with time since boot): ``(log_time_ns - t0_ns) // 1000`` with
``t0_ns`` the run's ``wall_epoch_ns`` (or the first message, if that is earlier). Fields are ordered by size as
PX4's logger orders them; only fields the log has data for are written. What each uORB topic is made of
(``<v>`` is the vehicle; "telemetry" is the state as received through MAVSDK, "truth" the simulator's):

=====================================  =======================  ==================================================
uORB topic                             MCAP source              fields
=====================================  =======================  ==================================================
vehicle_local_position                 /<v>/telemetry/state     x y z vx vy vz z_deriv [m, m/s NED], heading [rad],
                                                                validity flags, ref_lat/ref_lon/ref_alt (home)
vehicle_local_position_groundtruth     /<v>/state (truth)       as vehicle_local_position
vehicle_attitude                       /<v>/telemetry/pose      q[4] (w, x, y, z; FRD body -> NED)
vehicle_attitude_groundtruth           /<v>/pose (truth)        q[4]
vehicle_angular_velocity               /<v>/state (truth)       xyz[3] [rad/s FRD]; the log has no estimated rates
vehicle_global_position                /<v>/telemetry/state     lat lon [deg], alt [m AMSL]; needs the home
vehicle_global_position_groundtruth    /<v>/state (truth)       as vehicle_global_position
vehicle_gps_position                   /<v>/state (truth)       a noiseless 3-D fix: lat lon [1e-7 deg], alt [mm],
                                                                NED velocity, time_utc_usec; needs the home
trajectory_setpoint                    /<v>/setpoint            position velocity acceleration [3], yaw; NaN = not
                                                                commanded (as in PX4); jerk, yawspeed NaN
vehicle_local_position_setpoint        /<v>/setpoint            x y z vx vy vz acceleration[3] yaw (same setpoint)
vehicle_attitude_setpoint              /<v>/setpoint            q_d[4], thrust_body[3]; only setpoints with attitude
vehicle_status                         /<v>/status              nav_state (flight mode), arming_state, armed_time,
                                                                takeoff_time, nav_state_timestamp
vehicle_land_detected                  /<v>/status              landed (= not in air)
sitl_peg_solver                        /<v>/solver              the numeric SolverStats fields, names as logged
sitl_peg_game_state                    /game/state              the numeric GameState fields (scoreboard, min
                                                                distance), names as logged
=====================================  =======================  ==================================================

The home (``[home]`` of the mission stored in the log) anchors ref_lat/ref_lon and the global topics; without it
they are left out. Text events on ``/events`` become logging messages (``L``) with their level; events of other
vehicles are left to those vehicles' files, shared ones (referee, orchestrator) are in every file with
``[source]`` in front. Info messages: ``sys_name``, ``ver_sw``, ``ver_hw``, ``sys_uuid`` (the vehicle name),
``sys_toolchain``/``sys_toolchain_ver``, ``time_ref_utc`` and ``sitl_peg_*`` keys for the run (mission, seed,
speed factor, versions, source log), plus the mission and airframe TOML as info-multiple messages. Parameters:
``MAV_TYPE`` (2, quadrotor, as the autopilot's heartbeat says) and the ones the logged airframe determines
(:func:`sitl_peg.autopilot.params.airframe_seeds`, e.g. ``MPC_XY_VEL_MAX``) with the values the built-in
autopilot starts with; the log holds no other parameter values.
"""

from __future__ import annotations

import fnmatch
import json
import math
import tomllib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from google.protobuf.descriptor import Descriptor, FieldDescriptor
from pymavlink.dialects.v20 import common as mavlink

from sitl_peg.airframe import AirframeError, parse_airframe
from sitl_peg.autopilot.params import ParamTable, ParamType, airframe_seeds
from sitl_peg.link.geo import GeoPoint, ned_to_global
from sitl_peg.recorder.export.tables import ExportError, require_vehicle
from sitl_peg.recorder.export.ulog import (
    DEBUG,
    EMERG,
    ERR,
    INFO,
    WARNING,
    ULogField,
    ULogWriter,
)
from sitl_peg.recorder.reader import FlightLog

# vehicle_status.nav_state of each flight mode the log can name (MAVSDK FlightMode names, PX4 NAVIGATION_STATE_*)
NAV_STATE: dict[str, int] = {
    "MANUAL": 0,
    "ALTCTL": 1,
    "POSCTL": 2,
    "MISSION": 3,
    "HOLD": 4,  # AUTO_LOITER
    "RETURN_TO_LAUNCH": 5,  # AUTO_RTL
    "ACRO": 10,
    "OFFBOARD": 14,
    "STABILIZED": 15,  # STAB
    "TAKEOFF": 17,  # AUTO_TAKEOFF
    "LAND": 18,  # AUTO_LAND
    "FOLLOW_ME": 19,  # AUTO_FOLLOW_TARGET
}
NAV_STATE_NONE = 31  # NAVIGATION_STATE_MAX: a mode with no PX4 nav_state (UNKNOWN, READY, ...)
ARMING_STATE_DISARMED, ARMING_STATE_ARMED = 1, 2
VEHICLE_TYPE_ROTARY_WING = 1
GPS_FIX_3D = 3
# foxglove.Log level -> ULog logging level
LOG_LEVEL: dict[int, int] = {0: INFO, 1: DEBUG, 2: INFO, 3: WARNING, 4: ERR, 5: EMERG}

MAX_LOGGING_TEXT_BYTES = 60_000  # a logging message's text, well inside the uint16 message size
_NAN = math.nan
_NAN3 = (_NAN, _NAN, _NAN)


def _f(name: str, n: int = 0) -> ULogField:
    return ULogField("float", name, n)


_TS = (ULogField("uint64_t", "timestamp"), ULogField("uint64_t", "timestamp_sample"))
LOCAL_POSITION = (
    *_TS,
    ULogField("uint64_t", "ref_timestamp"),
    ULogField("double", "ref_lat"),
    ULogField("double", "ref_lon"),
    *(_f(n) for n in ("x", "y", "z", "vx", "vy", "vz", "z_deriv", "heading", "ref_alt")),
    *(ULogField("bool", n) for n in ("xy_valid", "z_valid", "v_xy_valid", "v_z_valid", "xy_global", "z_global")),
)
ATTITUDE = (*_TS, _f("q", 4))
ANGULAR_VELOCITY = (*_TS, _f("xyz", 3))
GLOBAL_POSITION = (
    *_TS,
    ULogField("double", "lat"),
    ULogField("double", "lon"),
    _f("alt"),
    ULogField("bool", "lat_lon_valid"),
    ULogField("bool", "alt_valid"),
)
GPS_POSITION = (
    ULogField("uint64_t", "timestamp"),
    ULogField("uint64_t", "time_utc_usec"),
    ULogField("int32_t", "lat"),
    ULogField("int32_t", "lon"),
    ULogField("int32_t", "alt"),
    *(_f(n) for n in ("vel_m_s", "vel_n_m_s", "vel_e_m_s", "vel_d_m_s", "cog_rad")),
    ULogField("uint8_t", "fix_type"),
    ULogField("bool", "vel_ned_valid"),
)
TRAJECTORY_SETPOINT = (
    ULogField("uint64_t", "timestamp"),
    _f("position", 3),
    _f("velocity", 3),
    _f("acceleration", 3),
    _f("jerk", 3),
    _f("yaw"),
    _f("yawspeed"),
)
LOCAL_POSITION_SETPOINT = (
    ULogField("uint64_t", "timestamp"),
    *(_f(n) for n in ("x", "y", "z", "yaw", "yawspeed", "vx", "vy", "vz")),
    _f("acceleration", 3),
    _f("jerk", 3),
    _f("thrust", 3),
)
ATTITUDE_SETPOINT = (ULogField("uint64_t", "timestamp"), _f("q_d", 4), _f("thrust_body", 3))
VEHICLE_STATUS = (
    ULogField("uint64_t", "timestamp"),
    ULogField("uint64_t", "armed_time"),
    ULogField("uint64_t", "takeoff_time"),
    ULogField("uint64_t", "nav_state_timestamp"),
    ULogField("uint8_t", "arming_state"),
    ULogField("uint8_t", "nav_state"),
    ULogField("uint8_t", "vehicle_type"),
    ULogField("bool", "is_vtol"),
)
LAND_DETECTED = (ULogField("uint64_t", "timestamp"), ULogField("bool", "landed"))

_CUSTOM_TYPES = {
    FieldDescriptor.TYPE_DOUBLE: "double",
    FieldDescriptor.TYPE_FLOAT: "float",
    FieldDescriptor.TYPE_UINT32: "uint32_t",
    FieldDescriptor.TYPE_INT32: "int32_t",
    FieldDescriptor.TYPE_UINT64: "uint64_t",
    FieldDescriptor.TYPE_INT64: "int64_t",
    FieldDescriptor.TYPE_BOOL: "bool",
}


def _numeric_fields(desc: Descriptor) -> list[FieldDescriptor]:
    """The singular numeric/bool fields of a flat message (strings, repeated and nested fields are left out)."""
    out = []
    for f in desc.fields:
        repeated = getattr(f, "is_repeated", None)
        if repeated is None:
            repeated = f.label == FieldDescriptor.LABEL_REPEATED
        if not repeated and f.type in _CUSTOM_TYPES and f.name != "timestamp":
            out.append(f)
    return out


def home_from_log(log: FlightLog) -> GeoPoint | None:
    """The ``[home]`` of the mission stored in the log (run info or ``mission.toml`` attachment), if it has one."""
    text = log.run_info.get("mission_toml")
    if text is None and "mission.toml" in log.scan.attachments:
        text = log.scan.attachments["mission.toml"].decode("utf-8", "replace")
    if not text:
        return None
    try:
        h = tomllib.loads(text)["home"]
        return GeoPoint(float(h["lat_deg"]), float(h["lon_deg"]), float(h["alt_m_amsl"]))
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError):
        return None


def airframe_parameters(log: FlightLog, vehicle: str) -> list[tuple[str, int | float]]:
    """The PX4 parameters the vehicle's logged airframe determines, as the built-in autopilot stores them
    (``int`` for INT32, ``float`` for FLOAT); empty if the log has no complete airframe for it."""
    blob = log.scan.attachments.get(f"airframes/{vehicle}.toml")
    if blob is None:
        return []
    try:
        af = parse_airframe(blob, f"{log.path}:airframes/{vehicle}.toml")
    except AirframeError:
        return []
    table = ParamTable.for_airframe(af)
    out: list[tuple[str, int | float]] = []
    for name in airframe_seeds(af):
        if name in table:
            value = table.get(name)
            out.append((name, int(value) if table.spec(name).type is ParamType.INT32 else float(value)))
    return out


@dataclass(frozen=True)
class _Row:
    timestamp_us: int
    topic: str  # uORB name, or "" for a logging message
    values: tuple[Any, ...]  # data fields, or (level, text) for a logging message


@dataclass
class _Context:
    log: FlightLog
    vehicle: str
    t0_ns: int
    home: GeoPoint | None

    def us(self, log_time_ns: int) -> int:
        return max(0, (log_time_ns - self.t0_ns) // 1000)


def _q_wxyz(pose: Any) -> tuple[float, float, float, float]:
    o = pose.orientation
    return (o.w, o.x, o.y, o.z)


def _local_position(ctx: _Context, topic: str, source: str) -> Iterator[_Row]:
    h = ctx.home
    ref = (0, h.latitude_deg, h.longitude_deg) if h else (0, _NAN, _NAN)
    ref_alt = h.altitude_amsl_m if h else _NAN
    for raw, m in ctx.log.iter_records(source):
        t = ctx.us(raw.log_time_ns)
        yield _Row(
            t,
            topic,
            (
                t,
                t,
                *ref,
                m.north_m,
                m.east_m,
                m.down_m,
                m.vn_mps,
                m.ve_mps,
                m.vd_mps,
                m.vd_mps,
                m.yaw_rad,
                ref_alt,
                True,
                True,
                True,
                True,
                h is not None,
                h is not None,
            ),
        )


def _attitude(ctx: _Context, topic: str, source: str) -> Iterator[_Row]:
    for raw, m in ctx.log.iter_records(source):
        t = ctx.us(raw.log_time_ns)
        yield _Row(t, topic, (t, t, _q_wxyz(m.pose)))


def _angular_velocity(ctx: _Context, topic: str, source: str) -> Iterator[_Row]:
    for raw, m in ctx.log.iter_records(source):
        t = ctx.us(raw.log_time_ns)
        yield _Row(t, topic, (t, t, (m.roll_rate_radps, m.pitch_rate_radps, m.yaw_rate_radps)))


def _global_position(ctx: _Context, topic: str, source: str) -> Iterator[_Row]:
    if ctx.home is None:
        return
    for raw, m in ctx.log.iter_records(source):
        t = ctx.us(raw.log_time_ns)
        lat, lon, alt = ned_to_global(ctx.home, m.north_m, m.east_m, m.down_m)
        yield _Row(t, topic, (t, t, lat, lon, alt, True, True))


def _gps_position(ctx: _Context, topic: str, source: str) -> Iterator[_Row]:
    if ctx.home is None:
        return
    for raw, m in ctx.log.iter_records(source):
        t = ctx.us(raw.log_time_ns)
        lat, lon, alt = ned_to_global(ctx.home, m.north_m, m.east_m, m.down_m)
        yield _Row(
            t,
            topic,
            (
                t,
                raw.log_time_ns // 1000,  # the log time is UTC (wall epoch + sim time)
                round(lat * 1e7),
                round(lon * 1e7),
                round(alt * 1e3),
                math.hypot(m.vn_mps, m.ve_mps),
                m.vn_mps,
                m.ve_mps,
                m.vd_mps,
                math.atan2(m.ve_mps, m.vn_mps),
                GPS_FIX_3D,
                True,
            ),
        )


def _trajectory_setpoint(ctx: _Context, topic: str, source: str) -> Iterator[_Row]:
    for raw, m in ctx.log.iter_records(source):
        t = ctx.us(raw.log_time_ns)
        yield _Row(
            t,
            topic,
            (
                t,
                (m.position_north_m, m.position_east_m, m.position_down_m),
                (m.velocity_north_mps, m.velocity_east_mps, m.velocity_down_mps),
                (m.acceleration_north_mps2, m.acceleration_east_mps2, m.acceleration_down_mps2),
                _NAN3,
                m.yaw_rad,
                _NAN,
            ),
        )


def _local_position_setpoint(ctx: _Context, topic: str, source: str) -> Iterator[_Row]:
    for raw, m in ctx.log.iter_records(source):
        t = ctx.us(raw.log_time_ns)
        yield _Row(
            t,
            topic,
            (
                t,
                m.position_north_m,
                m.position_east_m,
                m.position_down_m,
                m.yaw_rad,
                _NAN,
                m.velocity_north_mps,
                m.velocity_east_mps,
                m.velocity_down_mps,
                (m.acceleration_north_mps2, m.acceleration_east_mps2, m.acceleration_down_mps2),
                _NAN3,
                _NAN3,
            ),
        )


def _attitude_setpoint(ctx: _Context, topic: str, source: str) -> Iterator[_Row]:
    for raw, m in ctx.log.iter_records(source):
        q = (m.q_w, m.q_x, m.q_y, m.q_z)
        if not all(math.isfinite(c) for c in q):
            continue
        t = ctx.us(raw.log_time_ns)
        yield _Row(t, topic, (t, q, (0.0, 0.0, -m.thrust_normalised)))


def _vehicle_status(ctx: _Context, topic: str, source: str) -> Iterator[_Row]:
    armed_time = takeoff_time = nav_time = 0
    last_mode: str | None = None
    was_armed = was_in_air = False
    for raw, m in ctx.log.iter_records(source):
        t = ctx.us(raw.log_time_ns)
        if m.armed and not was_armed:
            armed_time = t
        if m.in_air and not was_in_air:
            takeoff_time = t
        if m.flight_mode != last_mode:
            nav_time = t
        was_armed, was_in_air, last_mode = m.armed, m.in_air, m.flight_mode
        yield _Row(
            t,
            topic,
            (
                t,
                armed_time,
                takeoff_time,
                nav_time,
                ARMING_STATE_ARMED if m.armed else ARMING_STATE_DISARMED,
                NAV_STATE.get(m.flight_mode, NAV_STATE_NONE),
                VEHICLE_TYPE_ROTARY_WING,
                False,
            ),
        )


def _land_detected(ctx: _Context, topic: str, source: str) -> Iterator[_Row]:
    for raw, m in ctx.log.iter_records(source):
        t = ctx.us(raw.log_time_ns)
        yield _Row(t, topic, (t, not m.in_air))


def _numeric(ctx: _Context, topic: str, source: str) -> Iterator[_Row]:
    names: list[str] = []
    for raw, m in ctx.log.iter_records(source):
        if not names:
            names = [f.name for f in _numeric_fields(m.DESCRIPTOR)]
        t = ctx.us(raw.log_time_ns)
        yield _Row(t, topic, (t, *(getattr(m, n) for n in names)))


def _numeric_format(log: FlightLog, source: str) -> tuple[ULogField, ...]:
    first = next(log.iter_records(source), None)
    if first is None:
        return ()
    return (
        ULogField("uint64_t", "timestamp"),
        *(ULogField(_CUSTOM_TYPES[f.type], f.name) for f in _numeric_fields(first[1].DESCRIPTOR)),
    )


@dataclass(frozen=True)
class _Px4Topic:
    name: str
    source: str  # MCAP topic; "{v}" is the vehicle
    fields: tuple[ULogField, ...] | None  # None: built from the source's own numeric fields
    rows: Callable[[_Context, str, str], Iterator[_Row]]


PX4_TOPICS: tuple[_Px4Topic, ...] = (
    _Px4Topic("vehicle_local_position", "/{v}/telemetry/state", LOCAL_POSITION, _local_position),
    _Px4Topic("vehicle_local_position_groundtruth", "/{v}/state", LOCAL_POSITION, _local_position),
    _Px4Topic("vehicle_attitude", "/{v}/telemetry/pose", ATTITUDE, _attitude),
    _Px4Topic("vehicle_attitude_groundtruth", "/{v}/pose", ATTITUDE, _attitude),
    _Px4Topic("vehicle_angular_velocity", "/{v}/state", ANGULAR_VELOCITY, _angular_velocity),
    _Px4Topic("vehicle_global_position", "/{v}/telemetry/state", GLOBAL_POSITION, _global_position),
    _Px4Topic("vehicle_global_position_groundtruth", "/{v}/state", GLOBAL_POSITION, _global_position),
    _Px4Topic("vehicle_gps_position", "/{v}/state", GPS_POSITION, _gps_position),
    _Px4Topic("trajectory_setpoint", "/{v}/setpoint", TRAJECTORY_SETPOINT, _trajectory_setpoint),
    _Px4Topic("vehicle_local_position_setpoint", "/{v}/setpoint", LOCAL_POSITION_SETPOINT, _local_position_setpoint),
    _Px4Topic("vehicle_attitude_setpoint", "/{v}/setpoint", ATTITUDE_SETPOINT, _attitude_setpoint),
    _Px4Topic("vehicle_status", "/{v}/status", VEHICLE_STATUS, _vehicle_status),
    _Px4Topic("vehicle_land_detected", "/{v}/status", LAND_DETECTED, _land_detected),
    _Px4Topic("sitl_peg_solver", "/{v}/solver", None, _numeric),
    _Px4Topic("sitl_peg_game_state", "/game/state", None, _numeric),
)


def _events(ctx: _Context, vehicles: Iterable[str]) -> Iterator[_Row]:
    others = set(vehicles) - {ctx.vehicle}
    for raw, m in ctx.log.iter_records("/events"):
        if m.name in others:
            continue
        text = m.message if m.name == ctx.vehicle or not m.name else f"[{m.name}] {m.message}"
        if len(text.encode()) > MAX_LOGGING_TEXT_BYTES:
            text = text.encode()[:MAX_LOGGING_TEXT_BYTES].decode("utf-8", "ignore") + " [cut]"
        yield _Row(ctx.us(raw.log_time_ns), "", (LOG_LEVEL.get(m.level, INFO), text))


def _info(ctx: _Context) -> list[tuple[str, str | int, str]]:
    """(key, value, ULog type) info messages for the vehicle's file."""
    run = ctx.log.run_info
    try:
        versions = json.loads(run.get("software_versions", "{}"))
    except json.JSONDecodeError:
        versions = {}
    if not isinstance(versions, dict):
        versions = {}
    out: list[tuple[str, str | int, str]] = [
        ("sys_name", "sitl-peg", "char"),
        ("ver_sw", str(versions.get("sitl-peg") or versions.get("sitl_peg") or "unknown"), "char"),
        ("ver_hw", "SITL", "char"),
        ("sys_uuid", ctx.vehicle, "char"),
        ("sys_toolchain", "Python", "char"),
    ]
    if "python" in versions:
        out.append(("sys_toolchain_ver", str(versions["python"]), "char"))
    out.append(("time_ref_utc", 0, "int32_t"))
    out.append(("sitl_peg_vehicle", ctx.vehicle, "char"))
    out.append(("sitl_peg_source_log", ctx.log.path.name, "char"))
    for key in ("mission_name", "seed", "speed_factor", "software_versions", "command_line"):
        if key in run:
            out.append((f"sitl_peg_{key}", run[key], "char"))
    return out


def _t0_ns(log: FlightLog) -> int:
    first = log.scan.messages[0].log_time_ns if log.scan.messages else log.wall_epoch_ns
    return min(log.wall_epoch_ns, first)


def write_vehicle_ulog(
    log: FlightLog,
    vehicle: str,
    out: BinaryIO,
    *,
    topics: str | None = None,
    notes: Sequence[str] = (),
) -> dict[str, int]:
    """Write ``vehicle``'s ULog to ``out``; ``topics`` (comma-separated globs over uORB names) selects topics,
    ``notes`` become warning logging messages at the start (e.g. what a damaged log lost). Returns the
    number of samples per uORB topic (``"logging"`` for logging messages)."""
    ctx = _Context(log, vehicle, _t0_ns(log), home_from_log(log))
    globs = [g.strip() for g in (topics or "").split(",") if g.strip()]
    rows: list[_Row] = []
    formats: dict[str, tuple[ULogField, ...]] = {}
    for spec in PX4_TOPICS:
        if globs and not any(fnmatch.fnmatchcase(spec.name, g) for g in globs):
            continue
        source = spec.source.format(v=vehicle)
        got = list(spec.rows(ctx, spec.name, source))
        if got:
            formats[spec.name] = spec.fields if spec.fields is not None else _numeric_format(log, source)
            rows.extend(got)
    if not formats:
        raise ExportError(
            f"{log.path}: no data for {vehicle}'s ULog"
            + (f" in the uORB topics {topics!r}" if globs else "")
            + ("" if ctx.home else " (global positions need a [home] in the logged mission)")
        )
    rows.extend(_events(ctx, log.vehicles()))
    order = {name: i for i, name in enumerate(formats)}
    rows.sort(key=lambda r: (r.timestamp_us, order.get(r.topic, -1)))  # stable: a topic keeps its order
    start = rows[0].timestamp_us if rows else 0

    w = ULogWriter(out, start)
    for name, fields in formats.items():
        w.add_format(name, fields)
    for key, value, ulog_type in _info(ctx):
        w.info(key, value, ulog_type)
    if "mission_toml" in log.run_info:
        w.info_multiple("sitl_peg_mission_toml", log.run_info["mission_toml"])
    airframe = log.scan.attachments.get(f"airframes/{vehicle}.toml")
    if airframe is not None:
        w.info_multiple("sitl_peg_airframe_toml", airframe.decode("utf-8", "replace"))
    w.parameter("MAV_TYPE", mavlink.MAV_TYPE_QUADROTOR)  # what the built-in autopilot's heartbeat reports
    for name, param_value in airframe_parameters(log, vehicle):
        w.parameter(name, param_value)
    ids = {name: w.add_logged(name) for name in formats}
    for note in notes:
        w.logging(WARNING, start, note)
    counts: dict[str, int] = dict.fromkeys(formats, 0)
    counts["logging"] = len(notes)
    for r in rows:
        if r.topic:
            w.data(ids[r.topic], r.values)
            counts[r.topic] += 1
        else:
            w.logging(r.values[0], r.timestamp_us, r.values[1])
            counts["logging"] += 1
    return counts


@dataclass(frozen=True)
class ULogFile:
    """One written ULog: its path, vehicle and samples per uORB topic (``"logging"``: logging messages)."""

    path: Path
    vehicle: str
    counts: dict[str, int]


def write_ulogs(
    log: FlightLog,
    out: Path | None = None,
    *,
    vehicle: str | None = None,
    topics: str | None = None,
    notes: Sequence[str] = (),
) -> list[ULogFile]:
    """One ``<log stem>_<vehicle>.ulg`` per vehicle (or only ``vehicle``) into the folder ``out`` (default: the
    log's folder); ``out`` ending in ``.ulg`` names the file itself, which needs a single vehicle. Each file is
    written beside its target and renamed into place, so a failure leaves no partial ULog."""
    vehicles = log.vehicles()
    if vehicle is not None:
        require_vehicle(log, vehicle)
        vehicles = [vehicle]
    if not vehicles:
        raise ExportError(f"{log.path}: no vehicle topics (/<vehicle>/...) to make a ULog from")
    globs = [g.strip() for g in (topics or "").split(",") if g.strip()]
    names = [t.name for t in PX4_TOPICS]
    if globs and not any(fnmatch.fnmatchcase(n, g) for n in names for g in globs):
        raise ExportError(f"--topics {topics!r} matches no uORB topic of a ULog export ({', '.join(names)})")
    if out is not None and out.suffix == ".ulg":
        if len(vehicles) != 1:
            raise ExportError(
                f"--out {out} names one file but the log has {len(vehicles)} vehicles "
                f"({', '.join(vehicles)}): add --vehicle NAME, or give a folder"
            )
        targets = {vehicles[0]: out}
    else:
        folder = log.path.parent if out is None else out
        if folder.exists() and not folder.is_dir():
            raise ExportError(f"{folder}: exists and is not a directory (--out for ulog is a folder or a .ulg file)")
        targets = {v: folder / f"{log.path.stem}_{v}.ulg" for v in vehicles}
    written = []
    for v, path in targets.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        part = path.with_name(path.name + ".part")
        try:
            with open(part, "wb") as f:
                counts = write_vehicle_ulog(log, v, f, topics=topics, notes=notes)
            part.replace(path)
        finally:
            part.unlink(missing_ok=True)
        written.append(ULogFile(path, v, counts))
    return written
