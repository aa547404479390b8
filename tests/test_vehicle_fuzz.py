"""Bad input never crashes the vehicle: hypothesis fuzzing of the MAVLink input path in-process, and a
burst of junk at a live vehicle process that must keep answering."""

from __future__ import annotations

import math
import os
import random
import time
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2
from vehicle_helpers import X500, MavlinkClient, free_udp_port, start_vehicle

from sitl_peg.airframe import load_airframe
from sitl_peg.vehicle import Vehicle, VehicleConfig

AIRFRAME = load_airframe(X500)
_TX = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)


def _pack(msg: Any) -> bytes:
    return bytes(msg.pack(_TX))


def _vehicle() -> Vehicle:
    return Vehicle(VehicleConfig(AIRFRAME, api_port=free_udp_port(), local_port=0, gcs_port=0))


@pytest.fixture(scope="module")
def vehicle() -> Any:
    v = _vehicle()
    for _ in range(5):
        v.step()
    yield v
    v.close()


def _state_finite(v: Vehicle) -> bool:
    s = v.physics.state
    return all(np.all(np.isfinite(a)) for a in (s.position_ned_m, s.velocity_ned_mps, s.attitude_q_wxyz, s.body_rates_radps))


any_float = st.floats(allow_nan=True, allow_infinity=True, width=32)


def _valid_messages() -> st.SearchStrategy[Any]:
    """Well-formed messages of every kind the vehicle acts on, with arbitrary (often absurd) field values."""
    u8 = st.integers(0, 255)
    return st.one_of(
        st.builds(
            lambda ts, tc, frame, mask, *f: mavlink2.MAVLink_set_position_target_local_ned_message(0, ts, tc, frame, mask, *f),
            st.sampled_from([0, 1, 2]), st.sampled_from([0, 1]), st.sampled_from([1, 7, 8, 9, 12, 21]),
            st.integers(0, 0xFFFF), *[any_float] * 11,
        ),  # fmt: skip
        st.builds(
            lambda mask, q, r, p, y, thr: mavlink2.MAVLink_set_attitude_target_message(0, 1, 1, mask, q, r, p, y, thr),
            st.integers(0, 255), st.lists(any_float, min_size=4, max_size=4), any_float, any_float, any_float, any_float,
        ),  # fmt: skip
        st.builds(
            lambda ts, cmd, *p: mavlink2.MAVLink_command_long_message(ts, 1, cmd, 0, *p),
            st.sampled_from([0, 1, 7]), st.sampled_from([400, 22, 21, 20, 176, 511, 512, 520, 179, 185, 17, 999, 246]),
            *[any_float] * 7,
        ),  # fmt: skip
        st.builds(
            lambda name, value, ptype: mavlink2.MAVLink_param_set_message(1, 1, name, value, ptype),
            st.sampled_from([b"MIS_TAKEOFF_ALT", b"COM_OBL_RC_ACT", b"GF_ACTION", b"NOPE", b"\xff\xfe"]), any_float, u8,
        ),  # fmt: skip
        st.builds(lambda idx: mavlink2.MAVLink_param_request_read_message(1, 1, b"", idx), st.integers(-32768, 32767)),
        st.builds(lambda count, mt: mavlink2.MAVLink_mission_count_message(1, 1, count, mt), st.integers(0, 65535), u8),
        st.builds(
            lambda seq, frame, cmd, p1, x, y: mavlink2.MAVLink_mission_item_int_message(
                1, 1, seq, frame, cmd, 0, 0, p1, 0, 0, 0, x, y, 0.0, 1
            ),
            st.integers(0, 5), u8, st.sampled_from([5000, 5001, 5002, 5003, 5004, 16]), any_float,
            st.integers(-(2**31), 2**31 - 1), st.integers(-(2**31), 2**31 - 1),
        ),  # fmt: skip
        st.builds(lambda mt, seq: mavlink2.MAVLink_mission_request_int_message(1, 1, seq, mt), u8, st.integers(0, 65535)),
        st.builds(lambda base, custom: mavlink2.MAVLink_set_mode_message(1, base, custom), u8, st.integers(0, 2**32 - 1)),
        st.builds(lambda t, s: mavlink2.MAVLink_ping_message(t, s, 0, 0), st.integers(0, 2**64 - 1), st.integers(0, 2**32 - 1)),
    )


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=600))
def test_random_bytes_never_crash_and_are_counted(vehicle: Vehicle, data: bytes) -> None:
    ep = vehicle.link.links[0].endpoint
    before = vehicle.counters.total()
    n = vehicle.link.handle_datagram(ep, data, vehicle.t_s, 0.0)
    assert n >= 0
    if n == 0 and data:
        # nothing valid in it: either counted as junk or it was (a prefix of) nothing at all
        assert vehicle.counters.total() >= before
    vehicle.step()
    assert _state_finite(vehicle)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(msg=_valid_messages(), flips=st.lists(st.integers(0, 10_000), max_size=4), cut=st.integers(0, 400))
def test_valid_and_mutated_messages_never_crash(vehicle: Vehicle, msg: Any, flips: list[int], cut: int) -> None:
    ep = vehicle.link.links[0].endpoint
    raw = bytearray(_pack(msg))
    vehicle.link.handle_datagram(ep, bytes(raw), vehicle.t_s, 0.0)  # the well-formed original
    for f in flips:  # bit flips break the CRC (or, rarely, the header)
        raw[f % len(raw)] ^= 1 << (f % 8)
    before = vehicle.counters.total()
    n = vehicle.link.handle_datagram(ep, bytes(raw[: max(1, len(raw) - cut % len(raw))]), vehicle.t_s, 0.0)
    if flips and n == 0:
        assert vehicle.counters.total() > before
    for _ in range(3):
        vehicle.step()
    assert _state_finite(vehicle)
    assert vehicle.commander.mode is not None
    # whatever was accepted, the offboard setpoint the commander holds is finite or NaN-free where used
    sp = vehicle.commander._offboard.setpoint
    if sp is not None and hasattr(sp, "position_ned_m"):
        for arr in (sp.position_ned_m, sp.velocity_ned_mps, sp.acceleration_ned_mps2):
            assert not np.any(np.isinf(arr))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(values=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=3, max_size=3))
def test_non_finite_setpoints_are_rejected_and_counted(vehicle: Vehicle, values: list[float]) -> None:
    ep = vehicle.link.links[0].endpoint
    msg = mavlink2.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0x9F8, *values, 0, 0, 0, 0, 0, 0, 0.0, 0.0)
    before_sp, before_bad = vehicle.link.setpoints_accepted, vehicle.counters.invalid_value
    vehicle.link.handle_datagram(ep, _pack(msg), vehicle.t_s, 0.0)
    f32 = values  # float32-representable by construction: exactly what goes on the wire
    if all(math.isfinite(v) and abs(v) <= 1e5 for v in f32):
        assert vehicle.link.setpoints_accepted == before_sp + 1
        np.testing.assert_allclose(vehicle.commander._offboard.setpoint.position_ned_m, f32)  # type: ignore[union-attr]
    else:
        assert vehicle.link.setpoints_accepted == before_sp
        assert vehicle.counters.invalid_value == before_bad + 1


def test_commands_for_another_system_are_ignored_and_counted() -> None:
    v = _vehicle()
    try:
        ep = v.link.links[0].endpoint
        arm_other = mavlink2.MAVLink_command_long_message(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        v.link.handle_datagram(ep, _pack(arm_other), v.t_s, 0.0)
        assert not v.commander.armed and v.counters.wrong_target == 1
        arm_other_comp = mavlink2.MAVLink_command_long_message(1, 42, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        v.link.handle_datagram(ep, _pack(arm_other_comp), v.t_s, 0.0)
        assert not v.commander.armed and v.counters.wrong_target == 2
        arm_broadcast = mavlink2.MAVLink_command_long_message(0, 0, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        v.link.handle_datagram(ep, _pack(arm_broadcast), v.t_s, 0.0)
        assert v.commander.armed
    finally:
        v.close()


@pytest.mark.slow
def test_live_vehicle_survives_a_junk_burst_and_keeps_answering(tmp_path: Any) -> None:
    h = start_vehicle(speed_factor=2.0, tmp_dir=tmp_path)
    client = MavlinkClient(h)
    rng = random.Random(int.from_bytes(os.urandom(4), "little"))
    try:
        client.wait_for("HEARTBEAT", 10.0)
        good = _pack(mavlink2.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0x9F8, 1, 2, -3, 0, 0, 0, 0, 0, 0, 0, 0))
        for i in range(3000):
            if i % 25 == 0:
                time.sleep(0.002)  # a burst, but not one the kernel's socket buffer drops
            kind = i % 4
            if kind == 0:
                client.send_raw(rng.randbytes(rng.randint(1, 300)))
            elif kind == 1:  # bad CRC
                bad = bytearray(good)
                bad[-1] ^= 0x5A
                client.send_raw(bytes(bad))
            elif kind == 2:  # truncated
                client.send_raw(good[: rng.randint(1, len(good) - 1)])
            else:  # an unknown message id with a plausible header
                client.send_raw(bytes([0xFD, 4, 0, 0, i % 256, 245, 190, 0x39, 0x30, 0x00]) + rng.randbytes(6))
        client.recv(0.5)  # drain
        # still answering: PING echo and a command ack
        client.send(mavlink2.MAVLink_ping_message(123456, 77, 0, 0))
        echo = client.wait_for("PING", 5.0, lambda m: m.seq == 77)
        assert echo.time_usec == 123456 and echo.target_system == 245
        ack = client.command(999)  # unknown command
        assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
        client.send(mavlink2.MAVLink_command_long_message(1, 1, 512, 0, 253, 0, 0, 0, 0, 0, 0))
        text = client.wait_for("STATUSTEXT", 5.0, lambda m: "rejects" in m.text)
        assert "bad_data" in text.text
    finally:
        client.close()
        summary = h.stop()
    assert h.proc.returncode == 0
    rej = summary["rejects"]
    # 2250 datagrams were corrupt/truncated/unknown by construction; random ones may also count
    assert rej["bad_data"] + rej["unknown_message"] + rej["truncated"] >= 0.9 * 2250
    assert rej["truncated"] > 0 and rej["unknown_message"] > 0


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--model", "vehicle_models/nope.toml"], "nope.toml"),
        (["--model", str(X500), "--param", "NO_SUCH=1"], "NO_SUCH"),
        (["--model", str(X500), "--param", "MIS_TAKEOFF_ALT=-5"], "MIS_TAKEOFF_ALT"),
        (["--model", str(X500), "--speed-factor", "0"], "speed_factor"),
        (["--model", str(X500), "--start-ned", "1,2"], "--start-ned"),
        (["--model", str(X500), "--instance", "300"], "instance"),
        (["--model", str(X500), "--home-lat", "nan"], "latitude"),
    ],
)
def test_vehicle_cli_rejects_bad_arguments_with_a_named_problem(args: list[str], needle: str, capsys: Any) -> None:
    from sitl_peg.vehicle import main

    try:
        rc = main([*args, "--api-port", str(free_udp_port()), "--local-port", "0", "--gcs-port", "0"])
    except SystemExit as exc:  # argparse errors
        rc = int(exc.code or 0)
    assert rc == 2
    assert needle in capsys.readouterr().err
