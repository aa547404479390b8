"""The vehicle's MAVLink personality: PX4 identity, telemetry streams, command/param/mission protocols.

:class:`AutopilotLink` owns the endpoints (API link to MAVSDK, GCS link, truth link) and translates between
MAVLink and the commander, the parameter table and the physics state. It never blocks: the vehicle loop
calls :meth:`AutopilotLink.handle_input` when a socket is readable, :meth:`AutopilotLink.service` once per
physics step and :meth:`AutopilotLink.poll_wall` on every wake. All MAVLink timestamps (time_boot_ms,
time_usec) are simulated time. Streamed telemetry is encoded by the precompiled packers of
:mod:`sitl_peg.link.fastpack`; replies and rare messages are pymavlink messages.

Addressing: messages with a target_system/target_component (0 = broadcast) that is not this vehicle are
counted in ``wrong_target`` and ignored. Replies go to the link the request came from.

Debug: REQUEST_MESSAGE for STATUSTEXT (253) answers with the reject counters as a STATUSTEXT.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl_peg.autopilot.commander import (
    Commander,
    CommandResult,
    FlightMode,
    Geofence,
    Outcome,
    Severity,
)
from sitl_peg.autopilot.params import ParamTable, ParamType
from sitl_peg.autopilot.setpoints import AttitudeSetpoint, TrajectorySetpoint
from sitl_peg.link import fastpack as fp
from sitl_peg.link import offboard_wire
from sitl_peg.link.endpoint import MavlinkEndpoint, RateLimitedLog, RejectCounters
from sitl_peg.link.fastpack import Frame
from sitl_peg.link.fence_mission import FenceMissionServer
from sitl_peg.link.geo import GeoPoint, global_to_ned, ned_to_global
from sitl_peg.link.px4_services import (
    API_EXTRA_HZ,
    GCS_EXTRA_HZ,
    PARAM_ERROR_DOES_NOT_EXIST,
    PARAM_ERROR_TYPE_MISMATCH,
    PARAM_ERROR_VALUE_OUT_OF_RANGE,
    Px4Extensions,
    param_error,
)
from sitl_peg.link.setpoint_decode import (
    SetpointRejected,
    decode_attitude_target,
    decode_position_target_local_ned,
)
from sitl_peg.link.streams import StreamSchedule
from sitl_peg.physics.floatmath import Quat, Vec3, qrotate_inv, yaw_of
from sitl_peg.rotations import GRAVITY_MPS2, quat_to_euler_zyx

log = logging.getLogger("sitl_peg.link")

# message ids
M = mavlink
MSG_HEARTBEAT = M.MAVLINK_MSG_ID_HEARTBEAT
MSG_SYS_STATUS = M.MAVLINK_MSG_ID_SYS_STATUS
MSG_ATTITUDE = M.MAVLINK_MSG_ID_ATTITUDE
MSG_ATTITUDE_QUATERNION = M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
MSG_LOCAL_POSITION_NED = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_GLOBAL_POSITION_INT = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_BATTERY_STATUS = M.MAVLINK_MSG_ID_BATTERY_STATUS
MSG_EXTENDED_SYS_STATE = M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
MSG_HOME_POSITION = M.MAVLINK_MSG_ID_HOME_POSITION
MSG_ODOMETRY = M.MAVLINK_MSG_ID_ODOMETRY
MSG_FENCE_STATUS = M.MAVLINK_MSG_ID_FENCE_STATUS
MSG_AUTOPILOT_VERSION = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MSG_STATUSTEXT = M.MAVLINK_MSG_ID_STATUSTEXT

# default stream rates (Hz of sim time) per link, like PX4's "onboard" and "normal" mavlink modes
API_STREAMS_HZ: dict[int, float] = {
    MSG_HEARTBEAT: 1.0,
    MSG_SYS_STATUS: 1.0,
    MSG_EXTENDED_SYS_STATE: 1.0,
    MSG_BATTERY_STATUS: 1.0,
    MSG_HOME_POSITION: 0.5,
    MSG_FENCE_STATUS: 1.0,
    MSG_LOCAL_POSITION_NED: 50.0,
    MSG_ATTITUDE_QUATERNION: 50.0,
    MSG_ATTITUDE: 50.0,
    MSG_GLOBAL_POSITION_INT: 5.0,
    MSG_ODOMETRY: 10.0,
    **API_EXTRA_HZ,  # GNSS, IMU, targets, ... at 1-5 Hz (sitl_peg.link.px4_streams)
}
GCS_STREAMS_HZ: dict[int, float] = {
    **API_STREAMS_HZ,  # a ground station needs the picture, not the control-rate streams
    MSG_LOCAL_POSITION_NED: 5.0,
    MSG_ATTITUDE_QUATERNION: 5.0,
    MSG_ATTITUDE: 10.0,
    MSG_ODOMETRY: 0.0,
    **GCS_EXTRA_HZ,  # PX4's "normal" mode rates
}
TRUTH_RATE_HZ = 50.0

# SYS_STATUS sensor bits: gyro, accel, mag, baro, GPS, prearm check (+ geofence, battery when relevant)
SENSORS_BASE = 0x1 | 0x2 | 0x4 | 0x8 | 0x20
SENSOR_PREARM = 0x10000000
SENSOR_GEOFENCE = M.MAV_SYS_STATUS_GEOFENCE
SENSOR_BATTERY = M.MAV_SYS_STATUS_SENSOR_BATTERY

CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reports itself as PX4 v1.15.0 release

FORCE_MAGIC = 21196
_GUIDED_MODES = frozenset({
    FlightMode.OFFBOARD, FlightMode.TAKEOFF, FlightMode.HOLD, FlightMode.LAND, FlightMode.RETURN_TO_LAUNCH,
    FlightMode.MISSION, FlightMode.ORBIT,
})  # fmt: skip
PARAMS_PER_STEP = 8  # PARAM_REQUEST_LIST answers per physics step (2000 per sim second at 250 Hz)
PARAM_LIST_WALL_PERIOD_S = 0.004  # ... and as often per wall second while sim time does not move
MAX_HOME_ALT_OFFSET_M = 10000.0  # DO_SET_HOME altitude within this of the boot home


def param_to_wire(value: float, ptype: ParamType) -> float:
    """PX4 'bytewise' encoding: an INT32's bits copied into the float field."""
    if ptype is ParamType.INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def param_from_wire(raw: float, ptype: ParamType) -> int | float:
    """Inverse of :func:`param_to_wire`."""
    if ptype is ParamType.INT32:
        return struct.unpack("<i", struct.pack("<f", raw))[0]
    return float(raw)


def _clamp_i16(v: float) -> int:
    return int(max(-32767, min(32767, round(v))))


def _clamp_i32(v: float) -> int:
    """An int32 field from any float (NaN -> 0): a state moved far by bad input never makes a send fail."""
    if math.isnan(v):
        return 0
    return round(max(-2147483647.0, min(2147483647.0, v)))


_POSITION_MSGS = frozenset({MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT, MSG_ODOMETRY})
_Q_IDENTITY = (1.0, 0.0, 0.0, 0.0)
_ZEROS4 = (0, 0, 0, 0)
_ZEROS28 = (0.0,) * 28
_NAN21 = (math.nan,) * 21


@dataclass
class _Link:
    endpoint: MavlinkEndpoint
    streams: StreamSchedule | None  # None: truth link (fixed content)


class AutopilotLink:
    """See the module docstring. ``kinematics_fn`` returns the current physics state as float tuples
    (position NED m, velocity NED m/s, attitude q wxyz, body rates FRD rad/s), ``accel_fn`` the NED
    acceleration (for the truth stream's specific force), ``motors_fn`` the last motor commands in [0, 1]."""

    def __init__(
        self,
        *,
        system_id: int,
        component_id: int,
        commander: Commander,
        params: ParamTable,
        home: GeoPoint,
        kinematics_fn: Callable[[], tuple[Vec3, Vec3, Quat, Vec3]],
        accel_fn: Callable[[], Sequence[float] | np.ndarray],
        motors_fn: Callable[[], Sequence[float]],
        api: MavlinkEndpoint,
        gcs: MavlinkEndpoint | None,
        truth: MavlinkEndpoint | None,
        counters: RejectCounters,
        rate_log: RateLimitedLog | None = None,
        cascade: Any = None,
    ) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.commander = commander
        self.params = params
        self.home = home
        self._kinematics_fn = kinematics_fn
        self._accel_fn = accel_fn
        self._motors_fn = motors_fn
        self.counters = counters
        self._rate_log = rate_log or RateLimitedLog(log)
        self.links: list[_Link] = [_Link(api, StreamSchedule(API_STREAMS_HZ))]
        if gcs is not None:
            self.links.append(_Link(gcs, StreamSchedule(GCS_STREAMS_HZ, available=set(API_STREAMS_HZ))))
        self.truth = truth
        self._next_truth_s = 0.0 if truth is not None else math.inf
        self.fence = FenceMissionServer(home, self._apply_fence, on_log=lambda m: log.info("%s", m))
        # missions, navigation commands, the joystick, the extra streams, log/FTP/shell/calibration
        self.px4 = Px4Extensions(
            system_id=system_id, commander=commander, params=params, home=home, fence=self.fence,
            accel_fn=accel_fn, motors_fn=motors_fn, statustext=self.statustext, cascade=cascade,
            on_log=lambda m: log.info("%s", m),
        )  # fmt: skip
        self.commands_handled = 0
        self._announced = (commander.armed, commander.mode)  # state the last heartbeat told the links
        self._last_heartbeat_wall_s = -1e9
        self.wall_keepalive_s: float | None = None  # the vehicle sets 1.0 when it runs slower than real time
        self.setpoints_accepted = 0
        self.last_setpoint_key = 0  # offboard_wire.message_key of the last offboard setpoint received
        self._t_s = 0.0
        self._t_us = 0
        self._wall_s = 0.0
        self._pending: dict[int, list[Any]] = {}
        self._next_due_s = self._earliest_due()
        self.setpoint_observer: Callable[[Any, float], None] | None = None  # bench hook: (msg, receive wall time)
        #: PARAM_REQUEST_LIST in progress per link: (endpoint, next index); sent a few per physics step
        self._param_lists: dict[int, tuple[MavlinkEndpoint, int]] = {}
        self._param_list_wall_s = -1e9
        #: fault injection: link impairment of the API/GCS links (sitl_peg.link.impair), the telemetry's position
        #: filter (t_s, p, v) -> (p, v) or None (no fix), and MAV_CMD_INJECT_FAILURE (unit, type, instance) -> Outcome
        self.impairment: Any = None
        self.gnss_filter: Callable[[float, Vec3, Vec3], tuple[Any, Any] | None] | None = None
        self.failure_injector: Callable[[int, int, int], Outcome] | None = None
        self._gnss_cache: tuple[float, Any] = (-1.0, None)

    # ----------------------------------------------------------------------------------- plumbing
    def fds(self) -> list[int]:
        return [lk.endpoint.fileno() for lk in self.links]

    def endpoint_for_fd(self, fd: int) -> MavlinkEndpoint | None:
        for lk in self.links:
            if lk.endpoint.fileno() == fd:
                return lk.endpoint
        return None

    def close(self) -> None:
        for lk in self.links:
            lk.endpoint.close()
        if self.truth is not None:
            self.truth.close()

    def _queue(self, ep: MavlinkEndpoint, msg: Any) -> None:
        self._pending.setdefault(id(ep), [ep]).append(msg)

    def _flush(self, reply: bool = False) -> None:
        """One datagram per link per step carrying every frame due (MAVSDK parses multi-frame datagrams); split
        where it would exceed the datagram size. ``reply``: answers to input (the endpoint's reply budget)."""
        for entry in self._pending.values():
            ep = entry[0]
            ep.send_many(entry[1:], reply=reply)
        self._pending.clear()

    def _set_time(self, t_s: float, wall_s: float) -> None:
        self._t_s, self._wall_s = t_s, wall_s
        self._t_us = round(t_s * 1e6)  # sim time is a whole number of physics steps: exact in microseconds

    def _time_boot_ms(self) -> int:
        return (self._t_us // 1000) & 0xFFFFFFFF

    def _time_usec(self) -> int:
        return self._t_us

    def _earliest_due(self) -> float:
        """Sim time of the next scheduled output on any link (streams, truth)."""
        due = self._next_truth_s
        for lk in self.links:
            if lk.streams is not None:
                due = min(due, lk.streams.next_due_s())
        return due

    def next_due_s(self) -> float:
        """Sim time at which :meth:`service` next has a stream to send (the vehicle loop sleeps until then)."""
        return self._next_due_s

    def next_wall_due_s(self) -> float:
        """Wall time at which :meth:`poll_wall` next has work (keepalive heartbeat, fence-upload retry)."""
        due = min(self.fence.next_poll_s(), self.px4.missions.next_poll_s())
        if self.impairment is not None and self.impairment.pending():
            due = min(due, self.impairment.next_wall_due_s())
        if self._param_lists:  # a parameter list also streams while sim time waits (lockstep between grants)
            due = min(due, self._wall_s + PARAM_LIST_WALL_PERIOD_S)
        if self.wall_keepalive_s is not None:
            due = min(due, self._last_heartbeat_wall_s + self.wall_keepalive_s)
        return due

    def _targeted_here(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.system_id) or tc not in (0, self.component_id):
            self.counters.wrong_target += 1
            return False
        return True

    def statustext(self, severity: int, text: str) -> None:
        """Send a STATUSTEXT on every link (PX4 broadcasts them)."""
        data = text.encode("ascii", "replace")[:50]
        self.px4.on_statustext(self._t_us, int(severity), text)
        for lk in self.links:
            self._queue(lk.endpoint, M.MAVLink_statustext_message(int(severity), data))

    def _apply_fence(self, fence: Geofence) -> None:
        self.commander.set_geofence(fence)

    # --------------------------------------------------------------------------------------- input
    def handle_input(self, ep: MavlinkEndpoint, t_s: float, wall_s: float) -> int:
        """Receive everything pending on ``ep`` (bounded) and act on it; returns the number of valid messages."""
        self._set_time(t_s, wall_s)
        if self.impairment is None:
            msgs = ep.receive()
            self._handle_messages(ep, msgs)
            return len(msgs)
        n = 0
        for data, addr, _ in ep.read_datagrams():
            n += self._receive(ep, data, addr)
        return n

    def handle_received(self, ep: MavlinkEndpoint, data: bytes, addr: tuple[str, int], t_s: float, wall_s: float) -> int:
        """Act on one datagram read earlier from ``ep``'s socket (sent by ``addr``); returns the valid messages."""
        self._set_time(t_s, wall_s)
        return self._receive(ep, data, addr)

    def _receive(self, ep: MavlinkEndpoint, data: bytes, addr: tuple[str, int]) -> int:
        imp = self.impairment
        if imp is not None and ep.impairment is not None and ep.owns(addr) and not imp.incoming(ep, data, addr):
            return 0  # lost or delayed by an injected link fault
        msgs = ep.accept(data, addr)
        self._handle_messages(ep, msgs)
        return len(msgs)

    def _release_impaired(self, t_s: float, wall_s: float | None = None) -> None:
        for ep, data, addr in self.impairment.release(t_s, wall_s):
            ep.new_poll()
            self._handle_messages(ep, ep.accept(data, addr))

    def handle_datagram(self, ep: MavlinkEndpoint, data: bytes, t_s: float, wall_s: float) -> int:
        """Act on one datagram as if it had arrived on ``ep`` (the in-process entry used by fuzzing)."""
        self._set_time(t_s, wall_s)
        ep.new_poll()
        msgs = ep.parse_datagram(data)
        self._handle_messages(ep, msgs)
        return len(msgs)

    def _handle_messages(self, ep: MavlinkEndpoint, msgs: list[Any]) -> None:
        for msg in msgs:
            try:
                self._dispatch(ep, msg)
            except Exception as exc:  # noqa: BLE001 - a handler bug must not take the vehicle down
                self.counters.invalid_value += 1
                self._rate_log.warn("handler", f"{ep.name} link: error handling {msg.get_type()}: {exc!r}")
        if msgs:
            self._next_due_s = self._earliest_due()  # SET_MESSAGE_INTERVAL may have moved a stream
        self._flush(reply=True)

    def _dispatch(self, ep: MavlinkEndpoint, msg: Any) -> None:
        kind = msg.get_type()
        if kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_GLOBAL_INT"):
            if self._targeted_here(msg):
                self._on_setpoint(msg, kind)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self._targeted_here(msg):
                self._on_command(ep, msg, kind == "COMMAND_INT")
        elif kind == "PING":
            if msg.target_system == 0 and msg.target_component == 0:
                self._queue(ep, M.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))
        elif kind in ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET"):
            if self._targeted_here(msg):
                self._on_param(ep, msg, kind)
        elif self.px4.dispatch(msg, kind, self._targeted_here, lambda out: self._queue(ep, out), self._flush, self._t_s, self._wall_s):
            pass  # missions (and the geofence), MANUAL_CONTROL, LOG_*, FTP, SERIAL_CONTROL
        elif kind == "SET_MODE":
            if msg.target_system == self.system_id:
                self._on_set_mode_msg(msg)
            else:
                self.counters.wrong_target += 1
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:  # a request: answer with our (sim) clock in ns, PX4 style
                self._queue(ep, M.MAVLink_timesync_message(self._t_us * 1000, msg.ts1))
        elif kind == "HEARTBEAT":
            if msg.type == M.MAV_TYPE_GCS:
                self.commander.gcs_heartbeat(self._t_s)
        # every other valid message needs no action

    # ----------------------------------------------------------------------------------- setpoints
    def _on_setpoint(self, msg: Any, kind: str) -> None:
        self.last_setpoint_key = offboard_wire.message_key(msg)
        pos, _, q, _ = self._kinematics_fn()
        sp: TrajectorySetpoint | AttitudeSetpoint
        try:
            if kind == "SET_ATTITUDE_TARGET":
                sp = decode_attitude_target(msg)
            elif kind == "SET_POSITION_TARGET_LOCAL_NED":
                sp = decode_position_target_local_ned(msg, np.array(pos), yaw_of(q))
            else:
                sp = self._decode_global(msg, pos)
        except SetpointRejected as exc:
            if exc.unsupported:
                self.counters.unsupported += 1
            else:
                self.counters.invalid_value += 1
            self._rate_log.warn("setpoint", f"rejected {kind}: {exc}")
            return
        self.setpoints_accepted += 1
        self.commander.offboard_setpoint(sp, self._t_s)
        if self.setpoint_observer is not None:
            self.setpoint_observer(msg, self._wall_s)

    def _decode_global(self, msg: Any, position_ned_m: Vec3) -> TrajectorySetpoint:
        """SET_POSITION_TARGET_GLOBAL_INT: convert lat/lon/alt to the local frame, then decode as LOCAL_NED."""
        frame = int(msg.coordinate_frame)
        if frame not in (0, 3, 5, 6):
            raise SetpointRejected(f"SET_POSITION_TARGET_GLOBAL_INT frame {frame} not supported", unsupported=True)
        lat, lon, alt = msg.lat_int * 1e-7, msg.lon_int * 1e-7, float(msg.alt)
        if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
            raise SetpointRejected(f"lat/lon/alt {lat}, {lon}, {alt} invalid")
        if frame in (3, 6):  # relative to home
            alt += self.home.altitude_amsl_m - float(self.commander.home_position_ned_m[2])
        n, e, d = global_to_ned(self.home, lat, lon, alt)

        fields = {name: getattr(msg, name) for name in ("type_mask", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate")}
        local = SimpleNamespace(x=n, y=e, z=d, coordinate_frame=1, **fields)
        return decode_position_target_local_ned(local, np.array(position_ned_m), 0.0)

    # ------------------------------------------------------------------------------------ commands
    def _ack(self, ep: MavlinkEndpoint, msg: Any, command: int, result: int, reason: str = "") -> None:
        self._queue(ep, M.MAVLink_command_ack_message(command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        if result != CommandResult.ACCEPTED and reason:
            self._rate_log.warn(f"cmd{command}", f"command {command} -> {CommandResult(result).name}: {reason}")

    def _on_command(self, ep: MavlinkEndpoint, msg: Any, is_int: bool) -> None:
        self.commands_handled += 1
        self._run_command(ep, msg, is_int)
        announced = (self.commander.armed, self.commander.mode)
        if announced != self._announced:
            # tell every link at once, right after the ack, instead of at the next 1 Hz heartbeat
            self._announced = announced
            for lk in self.links:
                self._queue(lk.endpoint, self._heartbeat())

    def _run_command(self, ep: MavlinkEndpoint, msg: Any, is_int: bool) -> None:
        cmd = int(msg.command)
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if is_int:
            p += [msg.x * 1e-7, msg.y * 1e-7, msg.z]
        else:
            p += [msg.param5, msg.param6, msg.param7]
        t = self._t_s
        c = self.commander
        nav_out = self.px4.command(cmd, p, int(msg.frame) if is_int else None, t)
        if nav_out is not None:  # takeoff, reposition, speed, orbit, mission, calibration
            self._ack(ep, msg, cmd, nav_out.result, nav_out.reason)
            return

        def need_finite(*idx: int) -> bool:
            bad = [i + 1 for i in idx if not math.isfinite(p[i])]
            if bad:
                self.counters.invalid_value += 1
                self._ack(ep, msg, cmd, CommandResult.DENIED, f"param{bad[0]} not finite")
                return False
            return True

        out: Outcome | None = None
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if not need_finite(0):
                return
            force = math.isfinite(p[1]) and int(p[1]) == FORCE_MAGIC
            if p[0] == 1.0:
                out = c.arm(t, force=force)
            elif p[0] == 0.0:
                out = c.disarm(t, force=force)
            else:
                self.counters.invalid_value += 1
                out = Outcome(CommandResult.DENIED, f"param1={p[0]} must be 0 or 1")
        elif cmd == M.MAV_CMD_NAV_LAND:
            out = c.land(t)
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            out = c.return_to_launch(t)
        elif cmd == M.MAV_CMD_NAV_LOITER_UNLIM:
            out = c.set_mode(FlightMode.HOLD, t)
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            if not need_finite(0, 1):
                return
            out = self._set_mode(int(p[0]), int(p[1]), int(p[2]) if math.isfinite(p[2]) else 0)
        elif cmd == M.MAV_CMD_DO_FLIGHTTERMINATION:
            if not need_finite(0):
                return
            if p[0] > 0.5:
                c.terminate(t, "commanded")
            out = Outcome(CommandResult.ACCEPTED)
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not need_finite(0, 1):
                return
            sched = self._schedule_for(ep)
            ok = sched is not None and sched.set_interval_us(int(p[0]), float(p[1]), t)
            out = Outcome(CommandResult.ACCEPTED if ok else CommandResult.DENIED, f"cannot stream message {int(p[0])}")
        elif cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            if not need_finite(0):
                return
            sched = self._schedule_for(ep)
            mid = int(p[0])
            if sched is None or not sched.is_available(mid):
                out = Outcome(CommandResult.DENIED, f"message {mid} not available")
            else:
                period = sched.period_s(mid)
                self._ack(ep, msg, cmd, CommandResult.ACCEPTED)
                self._queue(ep, M.MAVLink_message_interval_message(mid, -1 if period is None else int(period * 1e6)))
                return
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            if not need_finite(0):
                return
            mid = int(p[0])
            reply = self._build_on_request(mid)
            if reply is None:
                out = Outcome(CommandResult.DENIED, f"message {mid} cannot be requested")
            else:
                self._ack(ep, msg, cmd, CommandResult.ACCEPTED)
                for r in reply:
                    self._queue(ep, r)
                return
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(ep, msg, cmd, CommandResult.ACCEPTED)
            self._queue(ep, self._autopilot_version())
            return
        elif cmd == M.MAV_CMD_GET_HOME_POSITION:
            self._ack(ep, msg, cmd, CommandResult.ACCEPTED)
            self._queue(ep, self._home_position())
            return
        elif cmd == M.MAV_CMD_DO_SET_HOME:
            out = self._set_home(p)
        elif cmd == M.MAV_CMD_INJECT_FAILURE:
            if not need_finite(0, 1, 2):
                return
            if self.failure_injector is None:
                self.counters.unsupported += 1
                out = Outcome(CommandResult.UNSUPPORTED, "failure injection not available")
            else:
                out = self.failure_injector(int(p[0]), int(p[1]), int(p[2]))
        else:
            self.counters.unsupported += 1
            out = Outcome(CommandResult.UNSUPPORTED, "unknown command")
        self._ack(ep, msg, cmd, out.result, out.reason)

    def _schedule_for(self, ep: MavlinkEndpoint) -> StreamSchedule | None:
        for lk in self.links:
            if lk.endpoint is ep:
                return lk.streams
        return None

    def _set_mode(self, base_mode: int, main: int, sub: int) -> Outcome:
        if not base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.counters.unsupported += 1
            return Outcome(CommandResult.DENIED, f"base mode {base_mode} without CUSTOM_MODE_ENABLED not supported")
        mode = FlightMode.from_main_sub(main, sub)
        if mode is None:
            self.counters.invalid_value += 1
            return Outcome(CommandResult.DENIED, f"unknown PX4 mode main={main} sub={sub}")
        return self.commander.set_mode(mode, self._t_s)

    def _on_set_mode_msg(self, msg: Any) -> None:
        custom = int(msg.custom_mode)
        self._set_mode(int(msg.base_mode), (custom >> 16) & 0xFF, (custom >> 24) & 0xFF)

    def _set_home(self, p: list[float]) -> Outcome:
        c = self.commander
        if p[0] == 1.0:
            c.home_position_ned_m = np.array(c.last_position_ned_m, dtype=float)
            return Outcome(CommandResult.ACCEPTED)
        if not all(math.isfinite(v) for v in p[4:7]) or not (-90 <= p[4] <= 90 and -180 <= p[5] <= 180):
            self.counters.invalid_value += 1
            return Outcome(CommandResult.DENIED, "home lat/lon/alt invalid")
        if abs(p[6] - self.home.altitude_amsl_m) > MAX_HOME_ALT_OFFSET_M:
            self.counters.invalid_value += 1
            return Outcome(CommandResult.DENIED, f"home altitude {p[6]:g} m is more than {MAX_HOME_ALT_OFFSET_M:g} m from the boot home")
        c.home_position_ned_m = np.array(global_to_ned(self.home, p[4], p[5], p[6]))
        return Outcome(CommandResult.ACCEPTED)

    # -------------------------------------------------------------------------------------- params
    def _param_value(self, name: str) -> Any:
        spec = self.params.spec(name)
        value = self.params.stored(name)
        return M.MAVLink_param_value_message(
            name.encode("ascii"), param_to_wire(value, spec.type), spec.type.value, self.params.count, self.params.index_of(name)
        )

    def _on_param(self, ep: MavlinkEndpoint, msg: Any, kind: str) -> None:
        table = self.params
        if kind == "PARAM_REQUEST_LIST":
            # streamed over the next steps (PARAMS_PER_STEP each); a repeated request restarts it, never multiplies it
            self._param_lists[id(ep)] = (ep, 0)
            return
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
        name = name.rstrip("\x00")
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                try:
                    name = table.name_at(int(msg.param_index))
                except IndexError:
                    self.counters.invalid_value += 1
                    self._queue(ep, param_error(peer, "", int(msg.param_index), PARAM_ERROR_DOES_NOT_EXIST))
                    return
            if name not in table:
                self.counters.invalid_value += 1
                self._rate_log.warn("param", f"PARAM_REQUEST_READ for unknown parameter {name!r}")
                self._queue(ep, param_error(peer, name, -1, PARAM_ERROR_DOES_NOT_EXIST))  # as PX4 answers
                return
            self._queue(ep, self._param_value(name))
            return
        # PARAM_SET
        if name not in table:
            self.counters.invalid_value += 1
            self._rate_log.warn("param", f"PARAM_SET for unknown parameter {name!r}")
            self._queue(ep, param_error(peer, name, -1, PARAM_ERROR_DOES_NOT_EXIST))
            return
        spec = table.spec(name)
        if int(msg.param_type) != spec.type.value:
            # PX4 ignores a set of the wrong type; here the refusal is said (PARAM_ERROR) and the value echoed
            self.counters.invalid_value += 1
            self._rate_log.warn("param", f"PARAM_SET {name}: type {msg.param_type} is not {spec.type.name}")
            self._queue(ep, param_error(peer, name, table.index_of(name), PARAM_ERROR_TYPE_MISMATCH))
            self._queue(ep, self._param_value(name))
            return
        value = param_from_wire(float(msg.param_value), spec.type)
        try:
            stored, flown = table.set_any(name, value)
        except ValueError as exc:  # not finite (or not an int32): nothing PX4 could store either
            self.counters.invalid_value += 1
            self._rate_log.warn("param", f"PARAM_SET rejected: {exc}")
            self._queue(ep, param_error(peer, name, table.index_of(name), PARAM_ERROR_VALUE_OUT_OF_RANGE))
        else:
            if stored != flown:
                # PX4 stores any value (ranges are ground-station metadata) and answers with it; the simulated
                # autopilot flies with the value clamped into the range (a gain or limit outside it would make
                # the simulation meaningless) and says so
                self.statustext(Severity.WARNING, f"param {name}={stored:g} outside [{spec.min:g}, {spec.max:g}]: "
                                f"stored, flown as {flown:g}")  # fmt: skip
                self._rate_log.warn("param", f"PARAM_SET {name}={stored} outside its range: flown as {flown}")
        self._queue(ep, self._param_value(name))  # what is stored

    # ---------------------------------------------------------------------------------- telemetry
    def _build_on_request(self, msgid: int) -> list[Any] | None:
        if msgid == MSG_AUTOPILOT_VERSION:
            return [self._autopilot_version()]
        if msgid == MSG_STATUSTEXT:
            text = " ".join(f"{k}={v}" for k, v in self.counters.as_dict().items() if v) or "no rejects"
            return [M.MAVLink_statustext_message(Severity.INFO, ("rejects: " + text).encode()[:50])]
        msg = self._build(msgid, self._kinematics_fn())
        return None if msg is None else [msg]

    def _autopilot_version(self) -> Any:
        uid = 0x5349544C00000000 | self.system_id  # "SITL" + sysid
        return M.MAVLink_autopilot_version_message(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid, [0] * 18
        )

    def _home_position(self) -> Frame:
        h = self.commander.home_position_ned_m
        hn, he, hd = float(h[0]), float(h[1]), float(h[2])
        lat, lon, alt = ned_to_global(self.home, hn, he, hd)
        return Frame(
            fp.HOME_POSITION,
            (_clamp_i32(lat * 1e7), _clamp_i32(lon * 1e7), _clamp_i32(alt * 1000), hn, he, hd, _Q_IDENTITY, 0.0, 0.0, 0.0,
             self._t_us),
        )

    def _heartbeat(self) -> Frame:
        c = self.commander
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if c.armed else 0)
        if c.mode in _GUIDED_MODES:
            base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
            if c.mode not in (FlightMode.OFFBOARD, FlightMode.ORBIT):
                base |= M.MAV_MODE_FLAG_AUTO_ENABLED
        elif c.mode in (FlightMode.POSCTL, FlightMode.ALTCTL):
            base |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if c.failsafe_active and c.armed:
            status = M.MAV_STATE_CRITICAL
        else:
            status = M.MAV_STATE_ACTIVE if c.armed else M.MAV_STATE_STANDBY
        return Frame(fp.HEARTBEAT, (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, c.mode.custom_mode, status, 3))

    def _sys_status(self) -> Frame:
        c = self.commander
        bat = c.battery
        present = SENSORS_BASE | SENSOR_PREARM | SENSOR_BATTERY
        health = SENSORS_BASE | SENSOR_BATTERY
        if not c.armed and bat.remaining >= float(self.params.get("BAT_CRIT_THR")) and not c.in_air:
            health |= SENSOR_PREARM
        if not c.geofence.empty or self.params.get("GF_MAX_HOR_DIST") > 0 or self.params.get("GF_MAX_VER_DIST") > 0:
            present |= SENSOR_GEOFENCE
            if not c.fence_status.breached:
                health |= SENSOR_GEOFENCE
        if c.armed:
            health |= SENSOR_PREARM  # PX4 keeps the pre-arm bit once armed
        return Frame(
            fp.SYS_STATUS,
            (present, present, health, 100, int(bat.voltage_v * 1000), int(bat.current_a * 100), round(bat.remaining * 100),
             0, 0, 0, 0, 0, 0, 0, 0, 0),
        )  # fmt: skip

    def _battery_status(self) -> Frame:
        bat = self.commander.battery
        cell_mv = int(bat.cell_voltage_v * 1000)
        volts = [cell_mv] * min(bat.cells, 10) + [65535] * (10 - min(bat.cells, 10))
        rem = bat.remaining
        if rem < float(self.params.get("BAT_CRIT_THR")):
            charge = M.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif rem < float(self.params.get("BAT_LOW_THR")):
            charge = M.MAV_BATTERY_CHARGE_STATE_LOW
        else:
            charge = M.MAV_BATTERY_CHARGE_STATE_OK
        return Frame(
            fp.BATTERY_STATUS,
            (0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 2500, volts, int(bat.current_a * 100),
             int(bat.consumed_mah), -1, round(rem * 100), 0, charge, _ZEROS4, 0, 0),
        )  # fmt: skip

    def _gnss(self, kin: tuple[Vec3, Vec3, Quat, Vec3]) -> tuple[Vec3, Vec3, Quat, Vec3] | None:
        """The state as the position telemetry reports it (a GNSS fault may add noise or take the fix away); one
        draw per sim time, shared by every position message of that instant."""
        assert self.gnss_filter is not None
        t, cached = self._gnss_cache
        if t != self._t_s:
            cached = self.gnss_filter(self._t_s, kin[0], kin[1])
            self._gnss_cache = (self._t_s, cached)
        if cached is None:
            return None
        return (cached[0], cached[1], kin[2], kin[3])

    def _build(self, msgid: int, kin: tuple[Vec3, Vec3, Quat, Vec3]) -> Frame | None:
        """One telemetry message from the current state (None if this vehicle cannot produce it)."""
        if self.gnss_filter is not None and msgid in _POSITION_MSGS:
            filtered = self._gnss(kin)
            if filtered is None:
                return None
            kin = filtered
        if msgid == MSG_LOCAL_POSITION_NED:
            p, v = kin[0], kin[1]
            return Frame(fp.LOCAL_POSITION_NED, (self._time_boot_ms(), p[0], p[1], p[2], v[0], v[1], v[2]))
        if msgid == MSG_ATTITUDE_QUATERNION:
            q, w = kin[2], kin[3]
            return Frame(fp.ATTITUDE_QUATERNION, (self._time_boot_ms(), q[0], q[1], q[2], q[3], w[0], w[1], w[2], _ZEROS4))
        if msgid == MSG_ATTITUDE:
            r, pch, y = quat_to_euler_zyx(kin[2])
            w = kin[3]
            return Frame(fp.ATTITUDE, (self._time_boot_ms(), r, pch, y, w[0], w[1], w[2]))
        if msgid == MSG_HEARTBEAT:
            return self._heartbeat()
        if msgid == MSG_SYS_STATUS:
            return self._sys_status()
        if msgid == MSG_EXTENDED_SYS_STATE:
            return Frame(fp.EXTENDED_SYS_STATE, (M.MAV_VTOL_STATE_UNDEFINED, int(self.commander.landed_state)))
        if msgid == MSG_BATTERY_STATUS:
            return self._battery_status()
        if msgid == MSG_HOME_POSITION:
            return self._home_position()
        if msgid == MSG_GLOBAL_POSITION_INT:
            p, v, q = kin[0], kin[1], kin[2]
            lat, lon, alt = ned_to_global(self.home, p[0], p[1], p[2])
            rel = float(self.commander.home_position_ned_m[2]) - p[2]
            hdg = round(math.degrees(yaw_of(q)) % 360.0 * 100) % 36000
            return Frame(
                fp.GLOBAL_POSITION_INT,
                (self._time_boot_ms(), _clamp_i32(lat * 1e7), _clamp_i32(lon * 1e7), _clamp_i32(alt * 1000), _clamp_i32(rel * 1000),
                 _clamp_i16(v[0] * 100), _clamp_i16(v[1] * 100), _clamp_i16(v[2] * 100), hdg),
            )  # fmt: skip
        if msgid == MSG_ODOMETRY:
            p, v, q, w = kin
            # velocity in the body frame (PX4 sends child frame BODY_FRD; MAVSDK only maps 8/16/18, so 8 here)
            vb = qrotate_inv(q, v)
            return Frame(
                fp.ODOMETRY,
                (self._t_us, 18, 8,  # MAV_FRAME_ESTIM_NED, MAV_FRAME_BODY_NED
                 p[0], p[1], p[2], q, vb[0], vb[1], vb[2], w[0], w[1], w[2], _NAN21, _NAN21, 0,
                 M.MAV_ESTIMATOR_TYPE_NAIVE, 100),
            )  # fmt: skip
        if msgid == MSG_FENCE_STATUS:
            fs = self.commander.fence_status
            return Frame(
                fp.FENCE_STATUS,
                (1 if fs.breached else 0, fs.breach_count & 0xFFFF, int(fs.breach_type), int(fs.breach_time_s * 1000) & 0xFFFFFFFF, 0),
            )
        return self.px4.build(msgid, kin, self._t_us)  # GNSS, IMU, targets, ... (pymavlink messages)

    def _truth_datagram(self, kin: tuple[Vec3, Vec3, Quat, Vec3]) -> list[Frame]:
        """Exact state for the recorder: LOCAL_POSITION_NED + HIL_STATE_QUATERNION + ACTUATOR_OUTPUT_STATUS,
        all stamped with the same sim time (see sitl_peg.orchestrator.truth for the field mapping)."""
        p, v, q, w = kin
        lat, lon, alt = ned_to_global(self.home, p[0], p[1], p[2])
        a = self._accel_fn()
        f_body = qrotate_inv(q, (float(a[0]), float(a[1]), float(a[2]) - GRAVITY_MPS2))
        to_mg = 1000.0 / GRAVITY_MPS2
        speed_cm = min(65535, int(math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2) * 100))
        mo = self._motors_fn()
        motors = [float(mo[0]), float(mo[1]), float(mo[2]), float(mo[3]), *_ZEROS28]
        usec = self._t_us
        return [
            Frame(fp.LOCAL_POSITION_NED, (self._time_boot_ms(), p[0], p[1], p[2], v[0], v[1], v[2])),
            Frame(
                fp.HIL_STATE_QUATERNION,
                (usec, q, w[0], w[1], w[2], _clamp_i32(lat * 1e7), _clamp_i32(lon * 1e7), _clamp_i32(alt * 1000),
                 _clamp_i16(v[0] * 100), _clamp_i16(v[1] * 100), _clamp_i16(v[2] * 100), speed_cm, speed_cm,
                 _clamp_i16(f_body[0] * to_mg), _clamp_i16(f_body[1] * to_mg), _clamp_i16(f_body[2] * to_mg)),
            ),
            Frame(fp.ACTUATOR_OUTPUT_STATUS, (usec, 4, motors)),
        ]

    # ----------------------------------------------------------------------------------- service
    def service(self, t_s: float, wall_s: float, flush: bool = True) -> None:
        """Once per physics step: status texts, state-change heartbeats, the streams due per link, the truth
        stream. Costs a few comparisons on the steps where nothing is due. ``flush=False`` keeps the frames
        queued for :meth:`flush`, so that the steps a wake runs back to back leave in one datagram per link."""
        self._set_time(t_s, wall_s)
        if self.impairment is not None and self.impairment.pending():
            self._release_impaired(t_s)
        c = self.commander
        if c.has_events():
            for severity, text in c.drain_events():
                self.statustext(int(severity), text)
                log.info("status: %s", text)
        announced = (c.armed, c.mode)
        if announced != self._announced:
            # failsafes and auto-disarm change state without a command: tell every link now, not at 1 Hz
            self._announced = announced
            for lk in self.links:
                self._queue(lk.endpoint, self._heartbeat())
        if t_s + 1e-9 >= self._next_due_s:
            self._send_due(t_s, wall_s)
            self._next_due_s = self._earliest_due()
        if self._t_us >= self.px4.next_service_us:  # mission events, calibration texts, flight log (50 Hz)
            events = self.px4.service(self._t_us, self._kinematics_fn, wall_s)
            if events:  # MISSION_ITEM_REACHED / MISSION_CURRENT go to every link, as PX4 broadcasts them
                for lk in self.links:
                    for m in events:
                        self._queue(lk.endpoint, m)
        if self._param_lists:
            self._send_param_lists()
        if flush and self._pending:
            self._flush()

    def flush(self) -> None:
        """Send what :meth:`service` queued (one datagram per link, split where it would exceed the size)."""
        if self._pending:
            self._flush()

    def _send_param_lists(self) -> None:
        names = self.params.names()
        for key, (ep, i) in list(self._param_lists.items()):
            end = min(len(names), i + PARAMS_PER_STEP)
            for name in names[i:end]:
                self._queue(ep, self._param_value(name))
            if end >= len(names):
                del self._param_lists[key]
            else:
                self._param_lists[key] = (ep, end)

    def _send_due(self, t_s: float, wall_s: float) -> None:
        st = None
        for lk in self.links:
            assert lk.streams is not None
            due = lk.streams.due(t_s)
            if not due:
                continue
            if MSG_HEARTBEAT in due:
                self._last_heartbeat_wall_s = wall_s
            if st is None:
                st = self._kinematics_fn()
            for mid in due:
                msg = self._build(mid, st)
                if msg is not None:
                    self._queue(lk.endpoint, msg)
        if self.truth is not None and t_s + 1e-9 >= self._next_truth_s:
            self._next_truth_s = max(self._next_truth_s + 1.0 / TRUTH_RATE_HZ, t_s)
            if st is None:
                st = self._kinematics_fn()
            for m in self._truth_datagram(st):
                self._queue(self.truth, m)

    def poll_wall(self, wall_s: float) -> None:
        """Wall-clock duties, at every wake of the vehicle loop whether or not sim time moves: the keepalive
        heartbeat (``wall_keepalive_s``: below real time, or while lockstep sim time waits, MAVSDK would drop
        the link after 3 s of wall time without one) and fence-upload retries."""
        self._wall_s = wall_s
        if self.impairment is not None and self.impairment.pending():
            self._release_impaired(self._t_s, time.monotonic())
        if self.wall_keepalive_s is not None and wall_s - self._last_heartbeat_wall_s >= self.wall_keepalive_s:
            self._last_heartbeat_wall_s = wall_s
            self._announced = (self.commander.armed, self.commander.mode)
            for lk in self.links:
                self._queue(lk.endpoint, self._heartbeat())
        self.fence.poll(wall_s)
        self.px4.missions.poll(wall_s)
        if self._param_lists and wall_s >= self._param_list_wall_s + PARAM_LIST_WALL_PERIOD_S:
            self._param_list_wall_s = wall_s
            self._send_param_lists()
        if self._pending:
            self._flush()
