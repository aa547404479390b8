"""MAVLink protocol behaviour of the vehicle's link, over real UDP sockets against an in-process vehicle
that the test steps in simulated time (deterministic, no subprocess)."""

from __future__ import annotations

import math
import select
import socket
import struct
import time
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as m
from vehicle_helpers import X500, MavlinkClient, free_udp_port

from sitl_peg.airframe import load_airframe
from sitl_peg.autopilot.commander import FlightMode
from sitl_peg.autopilot.params import ParamType
from sitl_peg.link.autopilot_link import param_from_wire, param_to_wire
from sitl_peg.link.geo import DEFAULT_HOME, ned_to_global
from sitl_peg.link.setpoint_decode import (
    SetpointRejected,
    decode_attitude_target,
    decode_position_target_local_ned,
)
from sitl_peg.vehicle import Vehicle, VehicleConfig

AIRFRAME = load_airframe(X500)


class Rig:
    """An in-process vehicle plus a pymavlink client on its API link; ``pump`` advances sim time."""

    def __init__(self, **params: float) -> None:
        port = free_udp_port()
        self.v = Vehicle(VehicleConfig(AIRFRAME, api_port=port, local_port=0, gcs_port=0, params=dict(params)))
        self.ep = self.v.link.links[0].endpoint
        handle = SimpleNamespace(api_port=port, api_local_port=self.v.api_local_port, system_id=1)
        self.c = MavlinkClient(handle)  # type: ignore[arg-type]

    def close(self) -> None:
        self.c.close()
        self.v.close()

    def pump(self, sim_s: float = 0.02) -> list[Any]:
        """Step the vehicle for sim_s, handling its input, and return what the client received."""
        got: list[Any] = []
        n = max(1, int(round(sim_s / self.v.dt_s)))
        for _ in range(n):
            r, _, _ = select.select([self.ep.fileno()], [], [], 0)
            if r:
                self.v.link.handle_input(self.ep, self.v.t_s, time.monotonic())
            self.v.step(time.monotonic())
            got.extend(self.c.recv(0))
        return got

    def request(self, msg: Any, kind: str, sim_s: float = 0.1, settle_wall_s: float = 0.002) -> list[Any]:
        self.c.send(msg)
        time.sleep(settle_wall_s)  # let the datagram reach the vehicle's socket
        self.last = self.pump(sim_s)  # everything received, for tests that look beyond the reply
        return [x for x in self.last if x.get_type() == kind]

    def command(self, cmd: int, *p: float, target: int = 1) -> Any:
        pp = list(p) + [0.0] * (7 - len(p))
        acks = self.request(m.MAVLink_command_long_message(target, 1, cmd, 0, *pp), "COMMAND_ACK")
        acks = [a for a in acks if a.command == cmd]
        return acks[0] if acks else None




# ------------------------------------------------------------------------------------- identity
def test_heartbeat_identity_and_sim_timestamps(rig: Rig) -> None:
    got = rig.pump(2.1)
    hbs = [x for x in got if x.get_type() == "HEARTBEAT"]
    assert len(hbs) == 2  # 1 Hz of sim time
    hb = hbs[-1]
    assert (hb.type, hb.autopilot) == (m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == FlightMode.HOLD.custom_mode and hb.system_status == m.MAV_STATE_STANDBY
    assert hbs[-1].get_srcSystem() == 1 and hbs[-1].get_srcComponent() == 1
    lp = [x for x in got if x.get_type() == "LOCAL_POSITION_NED"]
    assert len(lp) == pytest.approx(2.1 * 50, abs=2)
    assert lp[-1].time_boot_ms == pytest.approx(rig.v.t_s * 1000, abs=25)  # sim time, not wall time
    ss = [x for x in got if x.get_type() == "SYS_STATUS"][-1]
    assert ss.onboard_control_sensors_health & 0x1000002F == 0x1000002F  # gyro acc mag baro gps prearm
    assert ss.voltage_battery == pytest.approx(4 * 4200, abs=50)


def test_request_message_and_autopilot_version(rig: Rig) -> None:
    assert rig.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == m.MAV_RESULT_ACCEPTED
    av = [x for x in rig.last if x.get_type() == "AUTOPILOT_VERSION"]
    assert av and av[0].capabilities & m.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert av[0].capabilities & m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    rig.c.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0, m.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))
    time.sleep(0.002)
    home = [x for x in rig.pump(0.02) if x.get_type() == "HOME_POSITION" and x.time_usec > 0]
    assert home and home[0].latitude == round(DEFAULT_HOME.latitude_deg * 1e7)
    assert rig.command(m.MAV_CMD_REQUEST_MESSAGE, 12345).result == m.MAV_RESULT_DENIED


def test_unknown_command_unsupported_and_nan_params_denied(rig: Rig) -> None:
    assert rig.command(31999).result == m.MAV_RESULT_UNSUPPORTED
    bad = rig.v.counters.invalid_value
    assert rig.command(m.MAV_CMD_COMPONENT_ARM_DISARM, float("nan")).result == m.MAV_RESULT_DENIED
    assert rig.v.counters.invalid_value == bad + 1 and not rig.v.commander.armed
    assert rig.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target=9) is None  # another vehicle's: no answer
    assert rig.v.counters.wrong_target >= 1 and not rig.v.commander.armed


def test_do_set_mode_triplets_as_mavsdk_sends_them(rig: Rig) -> None:
    assert rig.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == m.MAV_RESULT_ACCEPTED
    assert rig.command(m.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7).result == m.MAV_RESULT_ACCEPTED
    assert rig.v.commander.mode == FlightMode.TAKEOFF
    rig.pump(4.0)
    assert rig.command(m.MAV_CMD_DO_SET_MODE, 129, 4, 3).result == m.MAV_RESULT_ACCEPTED  # hold
    assert rig.v.commander.mode == FlightMode.HOLD
    assert rig.command(m.MAV_CMD_DO_SET_MODE, 129, 6, 0).result == m.MAV_RESULT_DENIED  # offboard: no stream
    assert rig.command(m.MAV_CMD_DO_SET_MODE, 129, 3, 0).result == m.MAV_RESULT_DENIED  # POSCTL needs RC
    assert rig.command(m.MAV_CMD_DO_SET_MODE, 129, 4, 5).result == m.MAV_RESULT_ACCEPTED  # RTL
    assert rig.v.commander.mode == FlightMode.RETURN_TO_LAUNCH
    hb = [x for x in rig.last if x.get_type() == "HEARTBEAT"]
    assert hb and hb[0].custom_mode == FlightMode.RETURN_TO_LAUNCH.custom_mode  # sent at once on a change


def test_ping_is_echoed_to_the_requester(rig: Rig) -> None:
    pings = rig.request(m.MAVLink_ping_message(987654321, 42, 0, 0), "PING")
    assert len(pings) == 1
    assert (pings[0].time_usec, pings[0].seq, pings[0].target_system, pings[0].target_component) == (987654321, 42, 245, 190)


def test_a_foreign_sender_never_becomes_the_peer(rig: Rig) -> None:
    """One partner per link: a HEARTBEAT from another port is counted and dropped, and the output stays with the
    partner (PX4 SITL's fixed port), so a later udpin client still connects."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
        other.bind(("127.0.0.1", 0))
        mav = m.MAVLink(None, srcSystem=245, srcComponent=190)
        other.sendto(m.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav), ("127.0.0.1", rig.v.api_local_port))
        time.sleep(0.002)
        got = rig.pump(0.1)
        other.setblocking(False)
        with pytest.raises(BlockingIOError):
            other.recv(65535)
    assert rig.v.counters.foreign_sender == 1
    assert any(x.get_type() == "LOCAL_POSITION_NED" for x in got)  # the partner still gets everything


# ---------------------------------------------------------------------------------------- streams
def test_set_message_interval_changes_stream_rate_in_sim_time(rig: Rig) -> None:
    lp = m.MAVLINK_MSG_ID_LOCAL_POSITION_NED

    def count(sim_s: float) -> int:
        return sum(1 for x in rig.pump(sim_s) if x.get_type() == "LOCAL_POSITION_NED")

    assert rig.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, lp, 100_000).result == m.MAV_RESULT_ACCEPTED  # 10 Hz
    assert count(2.0) == pytest.approx(20, abs=1)
    assert rig.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, lp, -1).result == m.MAV_RESULT_ACCEPTED
    assert count(1.0) == 0
    assert rig.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, lp, 0).result == m.MAV_RESULT_ACCEPTED  # default 50 Hz
    assert count(1.0) == pytest.approx(50, abs=1)
    assert rig.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, 54321, 1000).result == m.MAV_RESULT_DENIED


# ----------------------------------------------------------------------------------------- params
@given(st.integers(-(2**31), 2**31 - 1))
def test_px4_bytewise_int_encoding_round_trips(value: int) -> None:
    wire = param_to_wire(value, ParamType.INT32)
    packed = struct.pack("<f", wire)  # what goes on the wire
    assert struct.unpack("<i", packed)[0] == value or math.isnan(wire)
    if not math.isnan(wire):
        assert param_from_wire(wire, ParamType.INT32) == value


def test_param_list_read_set(rig: Rig) -> None:
    rig.c.send(m.MAVLink_param_request_list_message(1, 1))
    time.sleep(0.005)
    values = [x for x in rig.pump(0.2) if x.get_type() == "PARAM_VALUE"]
    table = rig.v.params
    assert len(values) == table.count
    assert sorted(x.param_index for x in values) == list(range(table.count))
    by_name = {x.param_id: x for x in values}
    pv = by_name["COM_OBL_RC_ACT"]
    assert pv.param_type == m.MAV_PARAM_TYPE_INT32
    assert param_from_wire(pv.param_value, ParamType.INT32) == table.get("COM_OBL_RC_ACT")
    # read by index
    idx = table.index_of("MIS_TAKEOFF_ALT")
    got = rig.request(m.MAVLink_param_request_read_message(1, 1, b"", idx), "PARAM_VALUE")
    assert got[0].param_id == "MIS_TAKEOFF_ALT" and got[0].param_value == pytest.approx(2.5)
    # set int bytewise, echo
    wire = param_to_wire(3, ParamType.INT32)
    echo = rig.request(m.MAVLink_param_set_message(1, 1, b"GF_ACTION", wire, m.MAV_PARAM_TYPE_INT32), "PARAM_VALUE")
    assert param_from_wire(echo[0].param_value, ParamType.INT32) == 3 and table.get("GF_ACTION") == 3
    # out of range: stored and echoed as PX4 does, flown clamped into the range (said in a STATUSTEXT)
    echo = rig.request(m.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 5000.0, m.MAV_PARAM_TYPE_REAL32), "PARAM_VALUE")
    assert echo[0].param_value == pytest.approx(5000.0) and table.get("MIS_TAKEOFF_ALT") == pytest.approx(1000.0)
    assert table.stored("MIS_TAKEOFF_ALT") == pytest.approx(5000.0)
    again = rig.request(m.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1), "PARAM_VALUE")
    assert again[0].param_value == pytest.approx(5000.0)  # what is stored, as PX4 reports it
    echo = rig.request(m.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 2.5, m.MAV_PARAM_TYPE_REAL32), "PARAM_VALUE")
    assert echo[0].param_value == pytest.approx(2.5) and table.get("MIS_TAKEOFF_ALT") == table.stored("MIS_TAKEOFF_ALT")
    # unknown name: no answer (PX4), counted
    bad = rig.v.counters.invalid_value
    assert rig.request(m.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1), "PARAM_VALUE") == []
    assert rig.v.counters.invalid_value == bad + 1


# ------------------------------------------------------------------------------------------ fence
def _fence_items(corners_ne: list[tuple[float, float]], command: int = 5001) -> list[Any]:
    items = []
    for seq, (n, e) in enumerate(corners_ne):
        lat, lon, _ = ned_to_global(DEFAULT_HOME, n, e, 0.0)
        items.append(m.MAVLink_mission_item_int_message(
            1, 1, seq, m.MAV_FRAME_GLOBAL_INT, command, 0, 0, float(len(corners_ne)), 0, 0, 0,
            int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0, m.MAV_MISSION_TYPE_FENCE,
        ))  # fmt: skip
    return items


def _upload(rig: Rig, items: list[Any]) -> Any:
    requests = rig.request(m.MAVLink_mission_count_message(1, 1, len(items), m.MAV_MISSION_TYPE_FENCE), "MISSION_REQUEST_INT")
    acks: list[Any] = []
    while requests:
        seq = requests[0].seq
        rig.c.send(items[seq])
        time.sleep(0.002)
        got = rig.pump(0.02)
        requests = [x for x in got if x.get_type() == "MISSION_REQUEST_INT"]
        acks += [x for x in got if x.get_type() == "MISSION_ACK"]
    return acks[0] if acks else None


def test_fence_upload_download_clear(rig: Rig) -> None:
    corners = [(-10.0, -10.0), (10.0, -10.0), (10.0, 10.0), (-10.0, 10.0)]
    ack = _upload(rig, _fence_items(corners))
    assert ack is not None and ack.type == m.MAV_MISSION_ACCEPTED and ack.mission_type == m.MAV_MISSION_TYPE_FENCE
    fence = rig.v.commander.geofence
    assert len(fence.polygons) == 1 and fence.polygons[0].inclusion
    np.testing.assert_allclose(fence.polygons[0].vertices_ne_m, corners, atol=0.02)
    # download returns what was uploaded
    counts = rig.request(m.MAVLink_mission_request_list_message(1, 1, m.MAV_MISSION_TYPE_FENCE), "MISSION_COUNT")
    assert counts[0].count == 4
    item = rig.request(m.MAVLink_mission_request_int_message(1, 1, 2, m.MAV_MISSION_TYPE_FENCE), "MISSION_ITEM_INT")[0]
    assert (item.command, item.x, item.param1) == (5001, _fence_items(corners)[2].x, 4.0)
    # an invalid fence is refused and the old one kept
    ack = _upload(rig, _fence_items(corners[:2]))
    assert ack.type == m.MAV_MISSION_INVALID_PARAM1
    assert len(rig.v.commander.geofence.polygons) == 1
    # clear
    acks = rig.request(m.MAVLink_mission_clear_all_message(1, 1, m.MAV_MISSION_TYPE_FENCE), "MISSION_ACK")
    assert acks[0].type == m.MAV_MISSION_ACCEPTED and rig.v.commander.geofence.empty


def test_rally_plans_are_unsupported_not_silent_and_missions_are_served(rig: Rig) -> None:
    acks = rig.request(m.MAVLink_mission_count_message(1, 1, 3, m.MAV_MISSION_TYPE_RALLY), "MISSION_ACK")
    assert acks[0].type == m.MAV_MISSION_UNSUPPORTED
    counts = rig.request(m.MAVLink_mission_request_list_message(1, 1, m.MAV_MISSION_TYPE_MISSION), "MISSION_COUNT")
    assert counts[0].count == 0
    reqs = rig.request(m.MAVLink_mission_count_message(1, 1, 3, m.MAV_MISSION_TYPE_MISSION), "MISSION_REQUEST_INT")
    assert reqs[0].seq == 0 and reqs[0].mission_type == m.MAV_MISSION_TYPE_MISSION


def test_fence_upload_re_requests_a_lost_item(rig: Rig) -> None:
    reqs = rig.request(m.MAVLink_mission_count_message(1, 1, 4, m.MAV_MISSION_TYPE_FENCE), "MISSION_REQUEST_INT")
    assert reqs[0].seq == 0
    time.sleep(0.6)  # retransmission is a network wait: wall clock
    again = [x for x in rig.pump(0.02) if x.get_type() == "MISSION_REQUEST_INT"]
    assert again and again[0].seq == 0


# -------------------------------------------------------------------------------------- setpoints
def _sp(mask: int, frame: int = 1, **f: float) -> SimpleNamespace:
    base = dict(x=1.0, y=2.0, z=-3.0, vx=0.5, vy=-0.5, vz=0.1, afx=0.2, afy=0.3, afz=-0.4, yaw=0.7, yaw_rate=0.2)
    base.update(f)
    return SimpleNamespace(type_mask=mask, coordinate_frame=frame, **base)


@pytest.mark.parametrize(
    ("mask", "pos", "vel", "acc", "yaw", "yaw_rate"),
    [(0x9F8, True, False, False, True, False), (0x9C7, False, True, False, True, False),
     (0xC3F, False, False, True, False, False), (0x9C0, True, True, False, True, False),
     (0x800, True, True, True, True, False)],
)  # fmt: skip
def test_mavsdk_type_masks_select_the_right_fields(mask: int, pos: bool, vel: bool, acc: bool, yaw: bool, yaw_rate: bool) -> None:
    sp = decode_position_target_local_ned(_sp(mask), np.zeros(3), 0.0)
    assert np.all(np.isfinite(sp.position_ned_m)) == pos and np.all(np.isnan(sp.position_ned_m)) == (not pos)
    assert np.all(np.isfinite(sp.velocity_ned_mps)) == vel
    assert np.all(np.isfinite(sp.acceleration_ned_mps2)) == acc
    assert math.isfinite(sp.yaw_rad) == yaw and math.isfinite(sp.yaw_rate_radps) == yaw_rate


def test_body_frame_velocity_is_rotated_by_yaw() -> None:
    sp = decode_position_target_local_ned(_sp(0x5C7, frame=8, vx=1.0, vy=0.0), np.array([5.0, 5.0, -2.0]), math.pi / 2)
    np.testing.assert_allclose(sp.velocity_ned_mps[:2], [0.0, 1.0], atol=1e-12)  # nose east: forward = east
    assert math.isfinite(sp.yaw_rate_radps) and math.isnan(sp.yaw_rad)
    with pytest.raises(SetpointRejected, match="coordinate_frame"):
        decode_position_target_local_ned(_sp(0x9F8, frame=21), np.zeros(3), 0.0)


@settings(max_examples=300, deadline=None)
@given(
    mask=st.integers(0, 0xFFF).filter(lambda x: not x & 512),
    vals=st.lists(st.floats(-99.0, 99.0, width=32), min_size=11, max_size=11),  # inside every plausibility limit
)
def test_decoded_setpoint_holds_exactly_the_used_fields(mask: int, vals: list[float]) -> None:
    names = ["x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz"]
    msg = _sp(mask, **dict(zip(names + ["yaw", "yaw_rate"], [float(v) for v in vals])))
    msg.yaw, msg.yaw_rate = max(-12.0, min(12.0, msg.yaw)), max(-40.0, min(40.0, msg.yaw_rate))
    try:
        sp = decode_position_target_local_ned(msg, np.zeros(3), 0.0)
    except SetpointRejected:
        assert mask & 0x1FF == 0x1FF  # only 'everything ignored' is refused for finite in-range values
        return
    got = np.concatenate([sp.position_ned_m, sp.velocity_ned_mps, sp.acceleration_ned_mps2])
    for i, name in enumerate(names):
        if mask & (1 << i):
            assert math.isnan(got[i])
        else:
            assert got[i] == getattr(msg, name)


def test_attitude_target_masks() -> None:
    q = [math.cos(0.1), math.sin(0.1), 0.0, 0.0]
    att = decode_attitude_target(SimpleNamespace(type_mask=7, q=q, body_roll_rate=9, body_pitch_rate=9, body_yaw_rate=9, thrust=0.5))
    assert att.body_rates_radps is None and att.attitude_q_wxyz is not None and att.thrust_normalised == 0.5
    rates = decode_attitude_target(SimpleNamespace(type_mask=128, q=[0, 0, 0, 0], body_roll_rate=0.1, body_pitch_rate=0.2, body_yaw_rate=0.3, thrust=0.4))
    assert rates.attitude_q_wxyz is None
    np.testing.assert_allclose(rates.body_rates_radps, [0.1, 0.2, 0.3], rtol=1e-6)
    for bad in (dict(thrust=1.5), dict(thrust=float("nan")), dict(q=[0.0, 0.0, 0.0, 0.0]), dict(q=[1.0, float("inf"), 0, 0])):
        fields = dict(type_mask=7, q=q, body_roll_rate=0, body_pitch_rate=0, body_yaw_rate=0, thrust=0.5)
        fields.update(bad)
        with pytest.raises(SetpointRejected):
            decode_attitude_target(SimpleNamespace(**fields))


def test_truth_stream_carries_the_exact_simulated_state() -> None:
    truth_port = free_udp_port()
    v = Vehicle(VehicleConfig(AIRFRAME, api_port=free_udp_port(), local_port=0, gcs_port=0, truth_port=truth_port))
    rx = m.MAVLink(None)
    rx.robust_parsing = True
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", truth_port))
            s.setblocking(False)
            v.commander.arm(0.0)
            v.commander.takeoff(0.0, None)
            for _ in range(250):  # 1 s of sim time: 50 truth datagrams
                v.step()
            frames: list[Any] = []
            while True:
                try:
                    frames += rx.parse_buffer(s.recv(65535)) or []
                except BlockingIOError:
                    break
        hil = [f for f in frames if f.get_type() == "HIL_STATE_QUATERNION"]
        lpn = [f for f in frames if f.get_type() == "LOCAL_POSITION_NED"]
        act = [f for f in frames if f.get_type() == "ACTUATOR_OUTPUT_STATUS"]
        assert len(hil) == pytest.approx(50, abs=1) and len(lpn) == len(hil) == len(act)
        last, last_lp = hil[-1], lpn[-1]
        st_ = v.physics.state
        # the last sample was taken after the last step: it is the current state, stamped with sim time
        assert last.time_usec == pytest.approx(v.t_s * 1e6, abs=1)
        assert last_lp.time_boot_ms == int(v.t_s * 1000)
        np.testing.assert_allclose([last_lp.x, last_lp.y, last_lp.z], st_.position_ned_m, atol=1e-5)
        np.testing.assert_allclose(last.attitude_quaternion, st_.attitude_q_wxyz, atol=1e-6)
        np.testing.assert_allclose([last.vx, last.vy, last.vz], st_.velocity_ned_mps * 100, atol=0.51)
        assert last.alt == pytest.approx((DEFAULT_HOME.altitude_amsl_m - st_.position_ned_m[2]) * 1000, abs=1)
        assert last.zacc == pytest.approx(-1000.0 * (9.80665 - v.physics.acceleration_ned_mps2[2]) / 9.80665, abs=60)
        np.testing.assert_allclose(act[-1].actuator[:4], v.motors, atol=1e-6)
    finally:
        v.close()
