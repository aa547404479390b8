"""Link security and flood limits, as a stray local process or a flood would hit them: one partner per link,
MAVLink 2 signing, per-poll budgets, reply limits, a bounded warning log, and sends that never fail on a
state moved by bad input. In-process vehicle over real UDP sockets, stepped in sim time."""

from __future__ import annotations

import logging
import socket
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m
from vehicle_helpers import X500, MavlinkClient, free_udp_port

from sitl_peg.airframe import load_airframe
from sitl_peg.autopilot.commander import FlightMode
from sitl_peg.link import signing as sg
from sitl_peg.link.endpoint import MAX_DATAGRAM_BYTES, RateLimitedLog
from sitl_peg.vehicle import Vehicle, VehicleConfig

AIRFRAME = load_airframe(X500)
KEY = bytes(range(32))


class Rig:
    """An in-process vehicle, its partner client on the API port, and helpers to step it."""

    def __init__(self, **cfg: Any) -> None:
        port = free_udp_port()
        self.v = Vehicle(VehicleConfig(AIRFRAME, api_port=port, local_port=0, gcs_port=0, **cfg))
        self.ep = self.v.link.links[0].endpoint
        handle = SimpleNamespace(api_port=port, api_local_port=self.v.api_local_port, system_id=1)
        self.c = MavlinkClient(handle)  # type: ignore[arg-type]
        self.raw: list[bytes] = []

    def close(self) -> None:
        self.c.close()
        self.v.close()

    def pump(self, sim_s: float) -> list[Any]:
        got: list[Any] = []
        for _ in range(max(1, round(sim_s / self.v.dt_s))):
            self.v._handle_ready([self.ep.fileno()], {self.ep.fileno(): self.ep}, time.monotonic())
            self.v.step(time.monotonic())
            got.extend(self._recv())
        return got

    def _recv(self) -> list[Any]:
        out: list[Any] = []
        self.c.sock.setblocking(False)
        while True:
            try:
                data = self.c.sock.recv(65535)
            except BlockingIOError:
                return out
            self.raw.append(data)
            out.extend(x for x in (self.c.rx.parse_buffer(data) or []) if x.get_type() != "BAD_DATA")




def _stranger(system_id: int) -> tuple[socket.socket, Any]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s, m.MAVLink(None, srcSystem=system_id, srcComponent=190)


@pytest.mark.parametrize("sysid", [42, 255])
def test_a_stray_process_cannot_command_or_reconfigure_the_vehicle(rig: Rig, sysid: int) -> None:
    """What a stranger on another port tries: PARAM_SET, setpoints, DO_SET_MODE, flight termination and
    SET_MESSAGE_INTERVAL(-1) are dropped unread and counted; the partner keeps its link."""
    rig.c.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    time.sleep(0.005)
    rig.pump(0.05)
    assert rig.v.commander.armed and rig.v.commander.mode is FlightMode.HOLD
    s, mav = _stranger(sysid)
    target = ("127.0.0.1", rig.v.api_local_port)
    attacks = [
        m.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", 0.5, m.MAV_PARAM_TYPE_REAL32),
        m.MAVLink_param_set_message(1, 1, b"GF_ACTION", 0.0, m.MAV_PARAM_TYPE_INT32),
        m.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0x9F8, 20, 20, -5, 0, 0, 0, 0, 0, 0, 0, 0),
        m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 129, 4, 3, 0, 0, 0, 0),
        m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1, 0, 0, 0, 0, 0, 0),
        m.MAVLink_command_long_message(1, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, -1, 0, 0, 0, 0, 0),
        m.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
    ]
    xy_before = rig.v.params.get("MPC_XY_VEL_MAX")
    for msg in attacks * 5:
        s.sendto(msg.pack(mav), target)
    time.sleep(0.01)
    got = rig.pump(0.2)
    s.setblocking(False)
    with pytest.raises(BlockingIOError):
        s.recv(65535)  # nothing ever goes to the stranger
    s.close()
    assert rig.v.counters.foreign_sender == len(attacks) * 5
    assert rig.v.params.get("MPC_XY_VEL_MAX") == xy_before and rig.v.params.get("GF_ACTION") != 0
    assert rig.v.commander.armed and rig.v.commander.mode is FlightMode.HOLD  # not terminated, not switched
    assert rig.v.link.setpoints_accepted == 0
    assert sum(1 for x in got if x.get_type() == "LOCAL_POSITION_NED") >= 8  # the stream still flows to the partner


def test_learn_peer_latches_the_first_sender_once() -> None:
    r = Rig(learn_peer=True)
    try:
        r.c.send(m.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        time.sleep(0.005)
        assert any(x.get_type() == "HEARTBEAT" for x in r.pump(1.1))
        s, mav = _stranger(9)
        s.sendto(m.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav), ("127.0.0.1", r.v.api_local_port))
        time.sleep(0.005)
        r.pump(1.1)
        s.setblocking(False)
        with pytest.raises(BlockingIOError):
            s.recv(65535)
        s.close()
        assert r.v.counters.foreign_sender == 1
        assert r.ep.peer == ("127.0.0.1", r.c.sock.getsockname()[1])
    finally:
        r.close()


def test_one_datagram_of_thousands_of_param_list_requests_does_not_freeze_the_vehicle(rig: Rig) -> None:
    """A 65 kB datagram of 4,642 PARAM_REQUEST_LIST frames: parsed up to the per-datagram frame budget,
    answered with one parameter list (streamed, in datagrams under the MTU), and the physics keeps stepping."""
    frame = m.MAVLink_param_request_list_message(1, 1).pack(rig.c.mav)
    blob = frame * (65000 // len(frame))
    assert len(blob) > 60000
    rig.c.send_raw(blob)
    time.sleep(0.01)
    steps0 = rig.v.steps
    t0 = time.monotonic()
    got = rig.pump(0.5)
    wall = time.monotonic() - t0
    assert rig.v.steps - steps0 == 125
    assert wall < 5.0, f"0.5 s of sim took {wall:.1f} s of wall time"
    values = [x for x in got if x.get_type() == "PARAM_VALUE"]
    assert sorted(x.param_index for x in values) == list(range(rig.v.params.count))  # one list, not thousands
    assert rig.v.counters.flood_dropped >= len(blob) // len(frame) - 64
    assert max(len(d) for d in rig.raw) <= MAX_DATAGRAM_BYTES


def test_replies_are_rate_limited_and_streams_keep_flowing(rig: Rig) -> None:
    """PINGs by the thousand from the partner: replies stop at the byte budget, counted; heartbeats and telemetry
    keep their rates."""
    ping = m.MAVLink_ping_message(1, 1, 0, 0).pack(rig.c.mav)
    for _ in range(200):
        rig.c.send_raw(ping * 40)
    time.sleep(0.02)
    got = rig.pump(2.0)
    assert rig.v.counters.replies_dropped > 0
    assert sum(1 for x in got if x.get_type() == "HEARTBEAT") == 2
    assert sum(1 for x in got if x.get_type() == "LOCAL_POSITION_NED") >= 95


def test_signed_links_accept_only_correctly_signed_fresh_frames() -> None:
    r = Rig(signing_key=KEY)
    try:
        signer = sg.Signer(KEY, link_id=3)
        arm = m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(r.c.mav)
        r.c.send_raw(arm)  # unsigned
        time.sleep(0.005)
        r.pump(0.05)
        assert not r.v.commander.armed and r.v.counters.unsigned == 1
        wrong = sg.Signer(bytes(32), link_id=3).sign(arm)
        assert wrong is not None
        r.c.send_raw(wrong)  # signed with another key
        time.sleep(0.005)
        r.pump(0.05)
        assert not r.v.commander.armed and r.v.counters.bad_signature == 1
        # a forged frame with a far-future timestamp must not block the real stream
        forged = bytearray(sg.sign_frame(arm, bytes(32), 3, sg.now_timestamp() + 10**9))  # type: ignore[arg-type]
        r.c.send_raw(bytes(forged))
        good = signer.sign(arm)
        assert good is not None
        r.c.send_raw(good)
        time.sleep(0.005)
        got = r.pump(0.1)
        assert r.v.commander.armed
        r.c.send_raw(good)  # a replay of the same frame
        time.sleep(0.005)
        r.pump(0.05)
        assert r.v.counters.bad_signature == 3  # wrong key, forged, replayed
        # what the vehicle sends is signed with the key
        frames = [f for d in r.raw for f in sg.split_frames(d)[0]]
        assert frames and all(f.signed for f in frames)
        v = sg.Verifier(KEY)
        assert all(v.check(f) for f in frames)
        stripped = sg.strip_signature(frames[0].data)
        assert stripped is not None and m.MAVLink(None).parse_buffer(stripped)[0].get_type() != "BAD_DATA"
        assert any(x.get_type() == "COMMAND_ACK" for x in got)
    finally:
        r.close()


def test_key_files(tmp_path: Path) -> None:
    hexfile = tmp_path / "k.hex"
    hexfile.write_text(KEY.hex() + "\n")
    assert sg.load_key(hexfile) == KEY
    phrase = tmp_path / "k.txt"
    phrase.write_text("correct horse battery staple\n")
    assert len(sg.load_key(phrase)) == 32
    (tmp_path / "empty").write_text("  \n")
    with pytest.raises(sg.SigningKeyError, match="empty"):
        sg.load_key(tmp_path / "empty")
    with pytest.raises(sg.SigningKeyError, match="cannot read"):
        sg.load_key(tmp_path / "nope")


def test_streams_never_fail_after_bad_input_moved_home_or_state() -> None:
    """Regression: fuzzed input moved the home far away and GLOBAL_POSITION_INT packing raised struct.error. The
    home altitude is refused at the door, and the packers clamp whatever state they are given."""
    r = Rig()
    try:
        ack = r.c.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 0, 41.0, 29.0, 3.4e38))
        assert ack is None
        time.sleep(0.005)
        r.pump(0.05)
        assert r.v.counters.invalid_value == 1
        r.v.commander.home_position_ned_m = np.array([1e30, -1e30, 1e30])  # whatever else might move it
        got = r.pump(2.1)
        kinds = {x.get_type() for x in got}
        assert {"GLOBAL_POSITION_INT", "HOME_POSITION", "HEARTBEAT"} <= kinds
        assert r.v.counters.socket_error == 0
    finally:
        r.close()


def test_one_global_warning_limit_for_every_kind_of_bad_input(caplog: Any) -> None:
    rl = RateLimitedLog(logging.getLogger("sitl_peg.test_rate"), period_wall_s=2.0, global_per_s=1.0, global_burst=5.0)
    with caplog.at_level(logging.WARNING, logger="sitl_peg.test_rate"):
        for i in range(5000):
            rl.warn(f"cmd{i}", f"command {i} rejected")  # every line a different key
    assert rl.lines == 5
    assert len(caplog.records) == 5


def test_vehicle_keeps_flying_its_mode_under_a_junk_flood(rig: Rig) -> None:
    """Junk at the input budget: the physics keeps its steps and the heartbeats keep their sim-time rate."""
    junk = bytes(range(256)) * 4
    for _ in range(2000):
        rig.c.send_raw(junk)
    got = rig.pump(2.0)
    assert rig.v.commander.mode in (FlightMode.HOLD, FlightMode.TAKEOFF)
    assert sum(1 for x in got if x.get_type() == "HEARTBEAT") == 2


def test_a_parameter_list_is_answered_while_lockstep_sim_time_waits() -> None:
    """No grant, no physics step: the list still streams on the wall-clock duties (as MAVLink is served while sim
    time waits)."""
    r = Rig(lockstep_port=free_udp_port())
    try:
        r.c.send(m.MAVLink_param_request_list_message(1, 1))
        time.sleep(0.005)
        got: list[Any] = []
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end and len(got) < r.v.params.count:
            now = time.monotonic()
            r.v._handle_ready([r.ep.fileno()], {r.ep.fileno(): r.ep}, now)
            r.v.link.poll_wall(now)
            got.extend(x for x in r._recv() if x.get_type() == "PARAM_VALUE")
            time.sleep(0.002)
        assert r.v.steps == 0
        assert sorted(x.param_index for x in got) == list(range(r.v.params.count))
    finally:
        r.close()
