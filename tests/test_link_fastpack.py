"""Precompiled MAVLink 2 packers: byte-for-byte pymavlink's own encoding, for random field values and sequence
numbers (zero-byte payload truncation and the CRC included), for the streamed set and for a wide sample of the
dialect."""

from __future__ import annotations

import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as m

from sitl_peg.link.fastpack import STREAMED, Frame, FramePacker, x25_crc

_INT_RANGES = {
    "uint8_t": (0, 2**8 - 1), "int8_t": (-(2**7), 2**7 - 1), "uint16_t": (0, 2**16 - 1), "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1), "int32_t": (-(2**31), 2**31 - 1), "uint64_t": (0, 2**64 - 1), "int64_t": (-(2**63), 2**63 - 1),
    "uint8_t_mavlink_version": (0, 255),
}  # fmt: skip


def _scalar(ftype: str) -> st.SearchStrategy[Any]:
    if ftype == "float":
        return st.one_of(st.just(0.0), st.floats(width=32))
    if ftype == "double":
        return st.one_of(st.just(0.0), st.floats())
    lo, hi = _INT_RANGES[ftype]
    return st.one_of(st.just(0), st.integers(lo, hi))


def _field(cls: type[Any], name: str) -> st.SearchStrategy[Any]:
    i = list(cls.fieldnames).index(name)
    ftype = cls.fieldtypes[i]
    n = cls.array_lengths[list(cls.ordered_fieldnames).index(name)]
    if ftype.startswith("char"):
        return st.binary(max_size=n).map(lambda b: b.replace(b"\x00", b"a"))
    if n:
        return st.lists(_scalar(ftype), min_size=n, max_size=n)
    return _scalar(ftype)


def _values(cls: type[Any]) -> st.SearchStrategy[tuple[Any, ...]]:
    return st.tuples(*[_field(cls, name) for name in cls.fieldnames])


def _reference(cls: type[Any], values: tuple[Any, ...], seq: int, sysid: int, compid: int) -> bytes:
    mav = m.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    return bytes(cls(*values).pack(mav))


SAMPLE = sorted(
    {p.message_class for p in STREAMED}
    | {
        m.MAVLink_command_ack_message, m.MAVLink_param_value_message, m.MAVLink_statustext_message,
        m.MAVLink_autopilot_version_message, m.MAVLink_mission_item_int_message, m.MAVLink_ping_message,
        m.MAVLink_timesync_message, m.MAVLink_set_position_target_local_ned_message, m.MAVLink_gps_raw_int_message,
    },
    key=lambda c: c.id,
)  # fmt: skip


@pytest.mark.parametrize("cls", SAMPLE, ids=lambda c: c.msgname)
@settings(max_examples=60, deadline=None)
@given(data=st.data(), seq=st.integers(0, 255), sysid=st.integers(1, 255), compid=st.integers(0, 255))
def test_frames_equal_pymavlink_byte_for_byte(cls: type[Any], data: Any, seq: int, sysid: int, compid: int) -> None:
    values = data.draw(_values(cls))
    packer = FramePacker(cls)
    assert packer.frame(seq, sysid, compid, values) == _reference(cls, values, seq, sysid, compid)


@pytest.mark.parametrize("cls", SAMPLE, ids=lambda c: c.msgname)
def test_an_all_zero_payload_keeps_one_byte(cls: type[Any]) -> None:
    values = tuple(
        (b"" if t.startswith("char") else [0] * n) if (n := cls.array_lengths[list(cls.ordered_fieldnames).index(name)]) else 0
        for name, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)
    )
    frame = FramePacker(cls).frame(3, 1, 1, values)
    assert frame == _reference(cls, values, 3, 1, 1)
    assert frame[1] == 1  # payload length byte: MAVLink 2 keeps one byte


def test_extension_fields_may_be_left_out_and_frames_parse() -> None:
    packer = FramePacker(m.MAVLink_sys_status_message)
    base = (0x2F, 0x2F, 0x2F, 100, 16800, 120, 87, 0, 0, 0, 0, 0, 0)
    frame = packer.frame(9, 1, 1, base)
    assert frame == _reference(m.MAVLink_sys_status_message, base, 9, 1, 1)
    rx = m.MAVLink(None)
    (msg,) = rx.parse_buffer(frame)
    assert msg.get_type() == "SYS_STATUS" and msg.voltage_battery == 16800 and msg.get_seq() == 9
    with pytest.raises(ValueError, match="SYS_STATUS"):
        packer.frame(0, 1, 1, base[:5])
    f = Frame(packer, base)
    assert f.get_type() == "SYS_STATUS" and f.get_msgId() == m.MAVLINK_MSG_ID_SYS_STATUS
    assert bytes(f.to_message().pack(m.MAVLink(None, srcSystem=1, srcComponent=1))) == packer.frame(0, 1, 1, base)


def test_checksum_is_crc16_mcrf4xx() -> None:
    assert x25_crc(b"123456789") == 0x6F91  # the algorithm's check value
    assert x25_crc(b"") == 0xFFFF
    assert struct.pack("<H", x25_crc(b"\x01\x02")) == struct.pack("<H", m.x25crc(b"\x01\x02").crc)


def test_the_vehicle_streams_decode_to_its_state() -> None:
    """Every streamed message the vehicle encodes with a packer parses (pymavlink) to the vehicle's state."""
    import math

    from vehicle_helpers import X500, free_udp_port

    from sitl_peg.airframe import load_airframe
    from sitl_peg.link import autopilot_link as al
    from sitl_peg.link.geo import ned_to_global
    from sitl_peg.rotations import quat_to_euler_zyx
    from sitl_peg.vehicle import Vehicle, VehicleConfig

    v = Vehicle(VehicleConfig(load_airframe(X500), api_port=free_udp_port(), local_port=0, gcs_port=0, start_ned_m=(2.0, -1.0, 0.0)))
    try:
        v.commander.arm(0.0)
        v.commander.takeoff(0.0, None)
        for _ in range(600):
            v.step()
        kin = v.physics.kinematics()
        p, vel, q, w = kin
        rx = m.MAVLink(None)
        got = {}
        for msgid in al.API_STREAMS_HZ:
            frame = v.link._build(msgid, kin)
            if frame is None and msgid == m.MAVLINK_MSG_ID_ORBIT_EXECUTION_STATUS:
                continue  # sent only in Orbit mode
            assert isinstance(frame, Frame)
            (msg,) = rx.parse_buffer(frame.packer.frame(1, 1, 1, frame.values))
            got[msg.get_type()] = msg
        t_ms = v.t_us // 1000
        lp = got["LOCAL_POSITION_NED"]
        assert lp.time_boot_ms == t_ms
        assert [lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz] == pytest.approx([*p, *vel], abs=1e-5)
        aq = got["ATTITUDE_QUATERNION"]
        assert [aq.q1, aq.q2, aq.q3, aq.q4, aq.rollspeed, aq.pitchspeed, aq.yawspeed] == pytest.approx([*q, *w], abs=1e-6)
        att = got["ATTITUDE"]
        assert [att.roll, att.pitch, att.yaw] == pytest.approx(list(quat_to_euler_zyx(q)), abs=1e-6)
        gp = got["GLOBAL_POSITION_INT"]
        lat, lon, alt = ned_to_global(v.link.home, *p)
        assert (gp.lat, gp.lon, gp.alt) == (round(lat * 1e7), round(lon * 1e7), round(alt * 1000))
        assert gp.relative_alt == round(-p[2] * 1000) and gp.vz == round(vel[2] * 100)
        od = got["ODOMETRY"]
        assert od.time_usec == v.t_us and (od.frame_id, od.child_frame_id) == (18, 8)
        assert list(od.q) == pytest.approx(list(q), abs=1e-6) and math.isnan(od.pose_covariance[0])
        hb = got["HEARTBEAT"]
        assert (hb.type, hb.autopilot, hb.custom_mode) == (m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, v.commander.mode.custom_mode)
        assert hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
        ss = got["SYS_STATUS"]
        assert ss.voltage_battery == int(v.commander.battery.voltage_v * 1000)
        bs = got["BATTERY_STATUS"]
        assert bs.voltages[0] == int(v.commander.battery.cell_voltage_v * 1000) and bs.energy_consumed == -1
        assert got["EXTENDED_SYS_STATE"].landed_state == int(v.commander.landed_state)
        hp = got["HOME_POSITION"]
        assert (hp.x, hp.y, hp.z) == pytest.approx((2.0, -1.0, 0.0)) and list(hp.q) == [1.0, 0.0, 0.0, 0.0]
        assert got["FENCE_STATUS"].breach_status == 0
    finally:
        v.close()
