"""The PX4 protocol additions of the vehicle's link over real UDP sockets, against an in-process vehicle stepped in
simulated time: extra telemetry streams, the MISSION protocol, PARAM_ERROR answers, MANUAL_CONTROL, the flight log
(LOG_*), FTP and shell answers, calibration, the capabilities reported."""

from __future__ import annotations

import io
import math
import struct
import time
from collections import Counter
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as m
from test_link_protocol import Rig

from sitl_peg.autopilot.commander import FlightMode
from sitl_peg.autopilot.params import ParamType
from sitl_peg.autopilot.sensors import isa_pressure_pa
from sitl_peg.link.autopilot_link import param_to_wire
from sitl_peg.link.geo import DEFAULT_HOME, ned_to_global


def _of(msgs: list[Any], kind: str) -> list[Any]:
    return [x for x in msgs if x.get_type() == kind]


def test_extra_streams_arrive_at_their_rates_with_sensor_values(rig: Rig) -> None:
    got = rig.pump(4.0)
    n = Counter(x.get_type() for x in got)
    for kind, hz in (("GPS_RAW_INT", 5), ("HIGHRES_IMU", 5), ("ALTITUDE", 5), ("VFR_HUD", 5), ("SCALED_IMU", 2),
                     ("SCALED_PRESSURE", 2), ("ESTIMATOR_STATUS", 1), ("SYSTEM_TIME", 1), ("WIND_COV", 1),
                     ("GPS_STATUS", 1), ("HIL_STATE_QUATERNION", 2), ("SERVO_OUTPUT_RAW", 2),
                     ("ACTUATOR_OUTPUT_STATUS", 2), ("MISSION_CURRENT", 1)):  # fmt: skip
        assert n[kind] == pytest.approx(4 * hz, abs=1), kind
    assert n["ATTITUDE_TARGET"] == 0 and n["POSITION_TARGET_LOCAL_NED"] == 0  # disarmed: no setpoint tracked
    gps = _of(got, "GPS_RAW_INT")[-1]
    assert (gps.fix_type, gps.satellites_visible) == (3, 10)
    assert gps.lat * 1e-7 == pytest.approx(DEFAULT_HOME.latitude_deg, abs=2e-5)  # within metres of home
    assert gps.alt * 1e-3 == pytest.approx(DEFAULT_HOME.altitude_amsl_m, abs=3.0)
    imu = _of(got, "HIGHRES_IMU")[-1]
    assert imu.zacc == pytest.approx(-9.81, abs=0.1) and abs(imu.xacc) < 0.1  # at rest: -g on body z
    assert math.hypot(imu.xmag, imu.ymag, imu.zmag) == pytest.approx(0.48, abs=0.02)
    assert imu.abs_pressure == pytest.approx(isa_pressure_pa(488.0) / 100, abs=0.1)
    press = _of(got, "SCALED_PRESSURE")[-1]
    assert press.press_abs == pytest.approx(isa_pressure_pa(488.0) / 100, abs=0.1)
    alt = _of(got, "ALTITUDE")[-1]
    assert alt.altitude_amsl == pytest.approx(488.0, abs=0.01) and alt.altitude_relative == pytest.approx(0.0, abs=0.01)
    st = _of(got, "SYSTEM_TIME")[-1]
    assert st.time_boot_ms == pytest.approx(rig.v.t_s * 1000, abs=1100)
    assert st.time_unix_usec > 1.6e15
    servo = _of(got, "SERVO_OUTPUT_RAW")[-1]
    assert servo.servo1_raw == 900  # disarmed


def test_targets_and_rate_changes_while_flying(rig: Rig) -> None:
    assert rig.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == m.MAV_RESULT_ACCEPTED
    assert rig.command(m.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7).result == m.MAV_RESULT_ACCEPTED
    got = rig.pump(2.0)
    pt = _of(got, "POSITION_TARGET_LOCAL_NED")
    assert pt and pt[-1].type_mask & 0b111 == 0 and pt[-1].z < 0  # climbing to a position
    at = _of(got, "ATTITUDE_TARGET")
    assert at and 0.2 < at[-1].thrust < 0.9
    hud = _of(got, "VFR_HUD")[-1]
    assert hud.climb > 0.2 and hud.throttle > 20
    gps = m.MAVLINK_MSG_ID_GPS_RAW_INT
    assert rig.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, gps, 50_000).result == m.MAV_RESULT_ACCEPTED  # 20 Hz
    assert len(_of(rig.pump(1.0), "GPS_RAW_INT")) == pytest.approx(20, abs=1)
    assert rig.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HIGHRES_IMU).result == m.MAV_RESULT_ACCEPTED
    assert _of(rig.last, "HIGHRES_IMU")


def test_capabilities_tell_the_truth(rig: Rig) -> None:
    assert rig.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == m.MAV_RESULT_ACCEPTED
    caps = _of(rig.last, "AUTOPILOT_VERSION")[0].capabilities
    assert caps & m.MAV_PROTOCOL_CAPABILITY_MISSION_INT and caps & m.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    assert not caps & m.MAV_PROTOCOL_CAPABILITY_FTP and not caps & m.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY


# ------------------------------------------------------------------------------------------------ missions
def _wp(seq: int, n: float, e: float, alt: float, frame: int = m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd: int = 16) -> Any:
    lat, lon, _ = ned_to_global(DEFAULT_HOME, n, e, 0.0)
    return m.MAVLink_mission_item_int_message(
        1, 1, seq, frame, cmd, 1 if seq == 0 else 0, 1, 0.0, 1.0, 0.0, float("nan"),
        round(lat * 1e7), round(lon * 1e7), alt, m.MAV_MISSION_TYPE_MISSION,
    )  # fmt: skip


def _upload(rig: Rig, items: list[Any]) -> Any:
    reqs = rig.request(m.MAVLink_mission_count_message(1, 1, len(items), m.MAV_MISSION_TYPE_MISSION), "MISSION_REQUEST_INT")
    acks = _of(rig.last, "MISSION_ACK")
    while reqs:
        rig.c.send(items[reqs[0].seq])
        time.sleep(0.002)
        got = rig.pump(0.02)
        reqs = _of(got, "MISSION_REQUEST_INT")
        acks += _of(got, "MISSION_ACK")
    return acks[0] if acks else None


def test_mission_upload_download_set_current_clear(rig: Rig) -> None:
    items = [_wp(0, 10.0, 0.0, 5.0), _wp(1, 10.0, 10.0, 5.0), _wp(2, 0.0, 10.0, 488.0 + 6.0, frame=m.MAV_FRAME_GLOBAL_INT)]
    ack = _upload(rig, items)
    assert ack.type == m.MAV_MISSION_ACCEPTED and ack.mission_type == m.MAV_MISSION_TYPE_MISSION
    runner = rig.v.commander.mission
    assert len(runner.items) == 3 and runner.items[2].alt_value_m == pytest.approx(-6.0)  # AMSL -> local z
    assert runner.items[1].east_m == pytest.approx(10.0, abs=0.01)
    counts = rig.request(m.MAVLink_mission_request_list_message(1, 1, m.MAV_MISSION_TYPE_MISSION), "MISSION_COUNT")
    assert counts[0].count == 3
    for seq, sent in enumerate(items):
        back = rig.request(m.MAVLink_mission_request_int_message(1, 1, seq, m.MAV_MISSION_TYPE_MISSION), "MISSION_ITEM_INT")[0]
        assert (back.x, back.y, back.z, back.frame, back.command) == (sent.x, sent.y, sent.z, sent.frame, sent.command)
    cur = rig.request(m.MAVLink_mission_set_current_message(1, 1, 2), "MISSION_CURRENT")
    assert cur[0].seq == 2 and cur[0].total == 3
    acks = rig.request(m.MAVLink_mission_clear_all_message(1, 1, m.MAV_MISSION_TYPE_MISSION), "MISSION_ACK")
    assert acks[0].type == m.MAV_MISSION_ACCEPTED and not runner.items


def test_mission_refusals_name_the_problem(rig: Rig) -> None:
    assert _upload(rig, [_wp(0, 5.0, 0.0, 5.0, frame=m.MAV_FRAME_LOCAL_NED)]).type == m.MAV_MISSION_UNSUPPORTED_FRAME
    assert _upload(rig, [_wp(0, 5.0, 0.0, 5.0, cmd=82)]).type == m.MAV_MISSION_UNSUPPORTED  # spline waypoint
    jump = m.MAVLink_mission_item_int_message(1, 1, 1, 2, 177, 0, 1, 9.0, 1.0, 0, 0, 0, 0, 0.0, 0)
    assert _upload(rig, [_wp(0, 5.0, 0.0, 5.0), jump]).type == m.MAV_MISSION_INVALID_PARAM1
    assert not rig.v.commander.mission.items  # nothing replaced


def test_mission_flown_reports_current_and_reached(rig: Rig) -> None:
    rig.v.params.set("NAV_ACC_RAD", 2.0)
    items = [m.MAVLink_mission_item_int_message(1, 1, 0, 6, 22, 1, 1, 0, 0, 0, float("nan"), 0, 0, 3.0, 0),
             _wp(1, 8.0, 0.0, 3.0)]  # fmt: skip
    assert _upload(rig, items).type == m.MAV_MISSION_ACCEPTED
    assert rig.command(m.MAV_CMD_DO_SET_MODE, 1, 4, 4).result == m.MAV_RESULT_ACCEPTED  # MISSION
    assert rig.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == m.MAV_RESULT_ACCEPTED
    got = rig.pump(15.0)
    assert [x.seq for x in _of(got, "MISSION_ITEM_REACHED")] == [0, 1]
    states = [(x.seq, x.mission_state) for x in _of(got, "MISSION_CURRENT")]
    assert (0, 3) in states and (1, 5) in states  # active at 0, complete at 1
    hb = _of(got, "HEARTBEAT")[-1]
    assert hb.custom_mode == FlightMode.MISSION.custom_mode


# ------------------------------------------------------------------------------------------------ params
def test_param_errors_answer_at_once(rig: Rig) -> None:
    errs = rig.request(m.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1), "PARAM_ERROR")
    assert errs and errs[0].error == 1 and errs[0].param_id == "NO_SUCH_PARAM"  # DOES_NOT_EXIST
    # out of its range: stored and echoed at once as PX4 does (no PARAM_ERROR), flown clamped, said in a STATUSTEXT
    echo = rig.request(m.MAVLink_param_set_message(1, 1, b"MPC_XY_CRUISE", 50.0, m.MAV_PARAM_TYPE_REAL32), "PARAM_VALUE")
    assert echo[0].param_value == pytest.approx(50.0) and not _of(rig.last, "PARAM_ERROR")
    spec = rig.v.params.spec("MPC_XY_CRUISE")
    assert rig.v.params.get("MPC_XY_CRUISE") == pytest.approx(spec.max)
    assert any("outside" in x.text for x in _of(rig.last, "STATUSTEXT"))
    for bad in (float("nan"), float("inf")):  # nothing PX4 could store either: refused at once
        rig.request(m.MAVLink_param_set_message(1, 1, b"MPC_XY_CRUISE", bad, m.MAV_PARAM_TYPE_REAL32), "PARAM_ERROR")
        assert _of(rig.last, "PARAM_ERROR")[0].error == 2
    rig.request(m.MAVLink_param_set_message(1, 1, b"MPC_XY_CRUISE", 5.0, m.MAV_PARAM_TYPE_REAL32), "PARAM_VALUE")
    wire = param_to_wire(3, ParamType.INT32)
    errs = rig.request(m.MAVLink_param_set_message(1, 1, b"MPC_XY_CRUISE", wire, m.MAV_PARAM_TYPE_INT32), "PARAM_ERROR")
    assert errs and errs[0].error == 7  # TYPE_MISMATCH
    ok = rig.request(m.MAVLink_param_set_message(1, 1, b"NAV_ACC_RAD", 2.0, m.MAV_PARAM_TYPE_REAL32), "PARAM_VALUE")
    assert ok[0].param_value == pytest.approx(2.0) and not _of(rig.last, "PARAM_ERROR")


def test_many_px4_params_with_metadata(rig: Rig) -> None:
    t = rig.v.params
    assert t.count > 140
    for name in ("MPC_XY_CRUISE", "NAV_ACC_RAD", "RTL_DESCEND_ALT", "RTL_LAND_DELAY", "COM_RC_IN_MODE", "NAV_RCL_ACT",
                 "MIS_YAW_TMT", "MC_ORBIT_RAD_MAX", "BAT_EMERGEN_THR", "CAL_ACC0_ID", "SYS_AUTOSTART"):  # fmt: skip
        assert name in t
    assert t.get("NAV_ACC_RAD") == pytest.approx(10.0) and t.spec("NAV_ACC_RAD").unit == "m"
    assert t.get("RTL_DESCEND_ALT") == pytest.approx(30.0) and t.get("COM_RC_IN_MODE") == 3


# ------------------------------------------------------------------------------------------------ joystick
def test_manual_control_enables_position_mode(rig: Rig) -> None:
    assert rig.command(m.MAV_CMD_DO_SET_MODE, 1, 3, 0).result == m.MAV_RESULT_DENIED  # no sticks yet
    rig.c.send(m.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0))
    time.sleep(0.002)
    rig.pump(0.02)
    assert rig.command(m.MAV_CMD_DO_SET_MODE, 1, 3, 0).result == m.MAV_RESULT_ACCEPTED
    assert rig.v.commander.mode == FlightMode.POSCTL
    rig.c.send(m.MAVLink_manual_control_message(9, 0, 0, 900, 0, 0))  # another vehicle's joystick
    time.sleep(0.002)
    rig.pump(0.02)
    assert rig.v.commander.manual.sticks.z == pytest.approx(0.5)


# ------------------------------------------------------------------------------------------------ services
def test_log_files_serve_a_ulog_of_the_flight(rig: Rig) -> None:
    from pyulog import ULog

    rig.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    rig.command(m.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7)
    rig.pump(3.0)
    entries = rig.request(m.MAVLink_log_request_list_message(1, 1, 0, 0xFFFF), "LOG_ENTRY")
    assert entries and entries[0].num_logs == 1 and entries[0].size > 1000
    size = entries[0].size
    rig.c.send(m.MAVLink_log_request_data_message(1, 1, 0, 0, 0xFFFFFFFF))
    data: dict[int, bytes] = {}
    deadline = time.monotonic() + 20.0
    while sum(len(v) for v in data.values()) < size and time.monotonic() < deadline:
        time.sleep(0.002)
        for x in _of(rig.pump(0.02), "LOG_DATA"):
            data[x.ofs] = bytes(x.data[: x.count])
    blob = b"".join(data[k] for k in sorted(data))
    assert len(blob) == size
    ulog = ULog(io.BytesIO(blob))
    pos = ulog.get_dataset("vehicle_local_position")
    assert min(pos.data["z"]) < -1.5  # the climb is in the log
    assert ulog.initial_parameters["MIS_TAKEOFF_ALT"] == pytest.approx(2.5)
    assert any("Armed" in msg.message for msg in ulog.logged_messages)


def test_ftp_is_refused_with_a_nak(rig: Rig) -> None:
    header = struct.pack("<HBBBBBBI", 7, 0, 3, 1, 0, 0, 0, 0) + b"/"  # seq 7, ListDirectory "/"
    naks = rig.request(m.MAVLink_file_transfer_protocol_message(0, 1, 1, list(header.ljust(251, b"\0"))), "FILE_TRANSFER_PROTOCOL")
    seq, _s, opcode, size, req, _b, _p, _o = struct.unpack_from("<HBBBBBBI", bytes(naks[0].payload))
    assert (seq, opcode, req, size, naks[0].payload[12]) == (8, 129, 3, 1, 7)  # NAK UnknownCommand
    assert (naks[0].target_system, naks[0].target_component) == (245, 190)


def test_shell_answers_commands(rig: Rig) -> None:
    def shell(line: str) -> str:
        data = (line + "\n").encode()
        out = rig.request(m.MAVLink_serial_control_message(10, 2, 0, 0, len(data), list(data.ljust(70, b"\0"))), "SERIAL_CONTROL")
        return "".join(bytes(x.data[: x.count]).decode() for x in out)

    assert "MIS_TAKEOFF_ALT" in shell("param show MIS_TAKEOFF_ALT") and "nsh> " in shell("help")
    assert "new: 4.0" in shell("param set MIS_TAKEOFF_ALT 4")
    assert rig.v.params.get("MIS_TAKEOFF_ALT") == pytest.approx(4.0)
    assert "command not found" in shell("listener vehicle_status")
    shell("commander arm")
    assert rig.v.commander.armed


def test_calibration_gyro_completes_and_accel_fails_with_a_reason(rig: Rig) -> None:
    assert rig.command(m.MAV_CMD_PREFLIGHT_CALIBRATION, 1, 0, 0, 0, 0, 0, 0).result == m.MAV_RESULT_ACCEPTED
    texts = [x.text for x in _of(rig.last + rig.pump(1.5), "STATUSTEXT")]
    assert texts[:4] == ["[cal] calibration started: 2 gyro", "[cal] progress <50>", "[cal] progress <100>", "[cal] calibration done: gyro"]
    assert rig.command(m.MAV_CMD_PREFLIGHT_CALIBRATION, 0, 0, 0, 0, 1, 0, 0).result == m.MAV_RESULT_ACCEPTED
    texts = [x.text for x in _of(rig.last, "STATUSTEXT")]
    assert any(t.startswith("[cal] calibration failed: accelerometer") for t in texts)


def test_takeoff_command_with_a_position_flies_there(rig: Rig) -> None:
    lat, lon, _ = ned_to_global(DEFAULT_HOME, 6.0, -4.0, 0.0)
    assert rig.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == m.MAV_RESULT_ACCEPTED
    assert rig.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), lat, lon, 488.0 + 3.0).result == m.MAV_RESULT_ACCEPTED
    rig.pump(15.0)
    p = rig.v.physics.state.position_ned_m
    assert rig.v.commander.mode == FlightMode.HOLD
    assert math.dist((p[0], p[1], p[2]), (6.0, -4.0, -3.0)) < 0.2


def test_reposition_needs_hold_or_the_change_mode_flag(rig: Rig) -> None:
    rig.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    rig.command(m.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7)
    rig.pump(6.0)
    lat, lon, _ = ned_to_global(DEFAULT_HOME, 5.0, 0.0, 0.0)
    rig.v.commander.mode = FlightMode.TAKEOFF  # not Hold
    assert rig.command(m.MAV_CMD_DO_REPOSITION, -1, 0, 0, float("nan"), lat, lon, 490.0).result == m.MAV_RESULT_DENIED
    assert rig.command(m.MAV_CMD_DO_REPOSITION, -1, 1, 0, float("nan"), lat, lon, 490.0).result == m.MAV_RESULT_ACCEPTED
    assert rig.v.commander.mode == FlightMode.HOLD
    rig.pump(8.0)
    p = rig.v.physics.state.position_ned_m
    assert math.dist((p[0], p[1], p[2]), (5.0, 0.0, -2.0)) < 0.2
