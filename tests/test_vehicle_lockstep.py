"""Lockstep clock: real ``sitl-peg vehicle --lockstep-port`` processes driven by a test-side clock socket.

Sim time moves only through GRANTs; REACHED carries the exact state at the granted time; the same grants and
inputs give the bit-identical trajectory, equal to an in-process ``Vehicle.step()`` loop; MAVLink (and a
real MAVSDK client) is served while sim time waits. Wall-clock waits are generous and nothing asserts a speed.
"""

from __future__ import annotations

import asyncio
import math
import os
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as m
from vehicle_helpers import X500, ClockPeer, MavlinkClient, MavsdkClient, VehicleHandle, free_udp_port, start_vehicle

from sitl_peg.airframe import load_airframe
from sitl_peg.link.clock import ClockFlags, Grant, Reached, encode_grant, encode_hello
from sitl_peg.link.clock import Hello as ClockHello
from sitl_peg.vehicle import PHYSICS_STEP_US, Vehicle, VehicleConfig

pytestmark = pytest.mark.slow

AIRFRAME = load_airframe(X500)
NAN = math.nan


@dataclass
class Rig:
    clock: ClockPeer
    handle: VehicleHandle
    mav: MavlinkClient


@pytest.fixture
def lockstep(tmp_path: Any) -> Iterator[Any]:
    rigs: list[Rig] = []

    def _start(**kw: Any) -> Rig:
        clock = ClockPeer()
        h = start_vehicle(lockstep_port=clock.port, tmp_dir=tmp_path, **kw)
        rig = Rig(clock, h, MavlinkClient(h))
        rigs.append(rig)
        return rig

    yield _start
    for r in rigs:
        r.mav.close()
        summary = r.handle.stop()
        r.clock.close()
        assert summary, f"vehicle exited without its summary; stderr:\n{r.handle.stderr_text()[-2000:]}"
        assert summary["clock"] == "lockstep"
        assert summary["rejects"]["socket_error"] == 0


# ----------------------------------------------------------------------------------- a scripted run
def _setpoint(i: int) -> Any:
    """An offboard position setpoint that moves a little every time (so a late one would show)."""
    return m.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0x9F8, 0.1 * i, -0.05 * i, -2.5 - 0.02 * i, 0, 0, 0, 0, 0, 0, 0.03 * i, 0
    )


def _command(cmd: int, *p: float) -> Any:
    return m.MAVLink_command_long_message(1, 1, cmd, 0, *(list(p) + [0.0] * (7 - len(p))))


# (kind, payload): "grant" n steps more | "cmd" a command whose ack is awaited | "sp" a message sent with no wait
SCRIPT: list[tuple[str, Any]] = [
    ("grant", 25),
    ("cmd", _command(400, 1.0)),  # arm
    ("cmd", _command(22, *([NAN] * 7))),  # takeoff
    *[("grant", 25)] * 24,
    *[item for i in range(30) for item in (("sp", _setpoint(i)), ("grant", 7 if i % 3 else 13))],
    ("cmd", _command(176, 129, 6, 0)),  # OFFBOARD (the setpoint stream is fresh)
    *[item for i in range(30, 60) for item in (("sp", _setpoint(i)), ("grant", 5))],
]


def _run_on_process(rig: Rig) -> list[Reached]:
    clock, mav = rig.clock, rig.mav
    clock.wait_hello()
    t_us = 0
    out: list[Reached] = []
    for kind, item in SCRIPT:
        if kind == "grant":
            t_us += item * PHYSICS_STEP_US
            out.append(clock.grant(t_us))
        elif kind == "cmd":
            ack = mav.command(item.command, item.param1, item.param2, item.param3, item.param4, item.param5, item.param6, item.param7, timeout_s=30.0)
            assert ack.result == 0, f"command {item.command} -> {ack.result}"
        else:
            mav.send(item)  # no wait: the grant right after it must still see it
    return out


def _state_of(v: Vehicle) -> tuple[Any, ...]:
    p, vel, q, w = v.physics.kinematics()
    return (v.t_us, v.steps, p, vel, q, w, tuple(v.physics.acceleration_ned_mps2.tolist()))


def _reached_state(r: Reached) -> tuple[Any, ...]:
    return (r.t_us, r.steps, r.position_ned_m, r.velocity_ned_mps, r.attitude_q_wxyz, r.body_rates_frd_radps, r.acceleration_ned_mps2)


def _run_in_process() -> list[tuple[Any, ...]]:
    v = Vehicle(VehicleConfig(AIRFRAME, api_port=free_udp_port(), local_port=0, gcs_port=0))
    tx = m.MAVLink(None, srcSystem=245, srcComponent=190)
    ep = v.link.links[0].endpoint
    out = []
    try:
        for kind, item in SCRIPT:
            if kind == "grant":
                for _ in range(item):
                    v.step()
                out.append(_state_of(v))
            else:
                data = bytes(item.pack(tx))
                tx.seq = (tx.seq + 1) % 256
                v.link.handle_datagram(ep, data, v.t_s, 0.0)
    finally:
        v.close()
    return out


def test_hello_then_sim_time_stands_still_without_grants(lockstep: Any) -> None:
    rig = lockstep()
    hello = rig.clock.wait_hello()
    assert hello.sysid == 1 and hello.t_us == 0
    assert "clock_local_port" in rig.handle.ready
    r = rig.clock.grant(50 * PHYSICS_STEP_US)
    assert (r.t_us, r.steps) == (200_000, 50)
    # no grant for a while: MAVLink is served (heartbeats, requests), sim-time stamps stand still
    stamps: list[int] = []
    beats = 0
    deadline = time.monotonic() + 2.5
    while time.monotonic() < deadline:
        for msg in rig.mav.recv(0.1):
            if msg.get_type() == "ATTITUDE_QUATERNION":
                stamps.append(msg.time_boot_ms)
            elif msg.get_type() == "HEARTBEAT":
                beats += 1
    assert beats >= 1
    assert stamps and max(stamps) <= 200
    rig.mav.send(_command(512, m.MAVLINK_MSG_ID_ATTITUDE_QUATERNION))  # REQUEST_MESSAGE while paused
    att = rig.mav.wait_for("ATTITUDE_QUATERNION", 30.0)
    assert att.time_boot_ms == 200
    again = rig.clock.grant(50 * PHYSICS_STEP_US)  # a grant at the current time: the same answer, no step
    assert (again.t_us, again.steps) == (200_000, 50)


def test_grant_of_k_steps_reaches_exactly_with_the_truth_state(lockstep: Any) -> None:
    rig = lockstep(start_ned=(1.0, -2.0, 0.0))
    rig.clock.wait_hello()
    r = rig.clock.grant(250 * PHYSICS_STEP_US)
    assert (r.t_us, r.steps) == (1_000_000, 250)
    assert r.position_ned_m == (1.0, -2.0, 0.0) and r.attitude_q_wxyz == (1.0, 0.0, 0.0, 0.0)
    assert r.flags == ClockFlags.LANDED
    assert rig.mav.command(400, 1.0, timeout_s=30.0).result == 0
    assert rig.mav.command(22, *([NAN] * 7), timeout_s=30.0).result == 0
    t_us = r.t_us
    for _ in range(10):  # 2.5 s of climbing in grants of 63 steps, one of them off the step grid
        t_us += 63 * PHYSICS_STEP_US
        r = rig.clock.grant(t_us)
        assert r.t_us == t_us
    assert r.flags & ClockFlags.ARMED and r.flags & ClockFlags.IN_AIR and not r.flags & ClockFlags.LANDED
    assert r.position_ned_m[2] < -1.0 and r.velocity_ned_mps[2] < 0.0
    off_grid = rig.clock.grant(t_us + 6000)  # 1.5 steps: the vehicle never passes the grant, so it stops at 1
    assert off_grid.t_us == t_us + 4000 and off_grid.steps == r.steps + 1
    # the streams of the granted time went out before REACHED
    got = [x for x in rig.mav.recv(1.0) if x.get_type() == "LOCAL_POSITION_NED"]
    assert got and max(x.time_boot_ms for x in got) <= (t_us + 4000) // 1000
    summary = rig.handle.stop()
    assert summary["rejects"]["clock_invalid"] == 1
    assert summary["steps"] == off_grid.steps


def test_same_grants_and_setpoints_give_the_bit_identical_trajectory(lockstep: Any) -> None:
    a = _run_on_process(lockstep())
    b = _run_on_process(lockstep())
    ref = _run_in_process()
    assert len(a) == len(b) == len(ref)
    assert a[-1].flags & ClockFlags.IN_AIR
    for ra, rb, rr in zip(a, b, ref):
        assert _reached_state(ra) == _reached_state(rb) == rr  # bit for bit, not approximately


def test_a_setpoint_sent_just_before_a_grant_acts_from_its_first_step(lockstep: Any) -> None:
    """One step after a new setpoint: the process equals the in-process run that applied it before that step,
    and differs from one that applied it after."""
    pre = [("cmd", _command(400, 1.0)), ("cmd", _command(22, *([NAN] * 7))), *[("grant", 25)] * 20]
    rig = lockstep()
    rig.clock.wait_hello()
    t_us = 0
    for kind, item in pre:
        if kind == "grant":
            t_us += item * PHYSICS_STEP_US
            rig.clock.grant(t_us)
        else:
            assert rig.mav.command(item.command, item.param1, item.param2, item.param3, item.param4, item.param5, item.param6, item.param7, timeout_s=30.0).result == 0
    for i in range(5):
        rig.mav.send(_setpoint(i))
        t_us += 5 * PHYSICS_STEP_US
        rig.clock.grant(t_us)
    assert rig.mav.command(176, 129, 6, 0, timeout_s=30.0).result == 0
    jump = m.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0x9F8, 4.0, 3.0, -5.0, 0, 0, 0, 0, 0, 0, 1.0, 0)
    rig.mav.send(jump)
    got = rig.clock.grant(t_us + PHYSICS_STEP_US)

    def in_process(jump_before_step: bool) -> tuple[Any, ...]:
        v = Vehicle(VehicleConfig(AIRFRAME, api_port=free_udp_port(), local_port=0, gcs_port=0))
        tx = m.MAVLink(None, srcSystem=245, srcComponent=190)
        ep = v.link.links[0].endpoint

        def feed(msg: Any) -> None:
            v.link.handle_datagram(ep, bytes(msg.pack(tx)), v.t_s, 0.0)
            tx.seq = (tx.seq + 1) % 256

        try:
            for kind, item in pre:
                if kind == "grant":
                    for _ in range(item):
                        v.step()
                else:
                    feed(item)
            for i in range(5):
                feed(_setpoint(i))
                for _ in range(5):
                    v.step()
            feed(_command(176, 129, 6, 0))
            if jump_before_step:
                feed(jump)
            v.step()
            if not jump_before_step:
                feed(jump)
            return _state_of(v)
        finally:
            v.close()

    assert _reached_state(got) == in_process(True)
    assert _reached_state(got) != in_process(False)


def test_mavsdk_stays_connected_and_is_served_while_sim_time_waits(lockstep: Any) -> None:
    rig = lockstep()
    rig.mav.close()  # MAVSDK takes the API port
    rig.clock.wait_hello()

    async def scenario() -> None:
        c = await MavsdkClient(rig.handle.mavsdk_url).connect(timeout_s=60.0)
        try:
            drops: list[bool] = []

            async def watch() -> None:
                async for connected in c.system.is_connected_state():
                    if not connected:
                        drops.append(True)

            watcher = asyncio.create_task(watch())
            first = rig.clock.grant(100 * PHYSICS_STEP_US)  # the streams' first messages (health, home)
            await c.wait_for("health_all_ok", bool, 60.0)
            wall0 = time.monotonic()
            stamp0 = (await c.telemetry.attitude_quaternion()).timestamp_us
            assert stamp0 <= first.t_us
            await c.action.arm()  # served while sim time waits
            assert await c.param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(2.5)
            await c.wait_for("armed", bool, 30.0)
            while time.monotonic() - wall0 < 6.0:  # > MAVSDK's 3 s heartbeat timeout without a grant
                assert await c.system.is_connected()
                await asyncio.sleep(0.25)
            assert not drops
            assert (await c.telemetry.attitude_quaternion()).timestamp_us == stamp0
            later = rig.clock.grant(first.t_us + 500 * PHYSICS_STEP_US)
            assert later.flags & ClockFlags.ARMED  # no auto-disarm while sim time waited

            async def advanced() -> bool:
                return (await c.telemetry.attitude_quaternion()).timestamp_us > stamp0

            deadline = time.monotonic() + 30.0
            while not await advanced():
                assert time.monotonic() < deadline, "telemetry did not follow the grant"
                await asyncio.sleep(0.05)
            watcher.cancel()
        finally:
            await c.close()

    asyncio.run(asyncio.wait_for(scenario(), 180.0))


def test_foreign_and_malformed_clock_datagrams_are_counted_and_ignored(lockstep: Any) -> None:
    rig = lockstep()
    rig.clock.wait_hello()
    r0 = rig.clock.grant(10 * PHYSICS_STEP_US)
    assert rig.clock.vehicle_addr is not None
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder.bind(("127.0.0.1", 0))
    try:
        for seq in range(5):  # a real GRANT, from the wrong address
            intruder.sendto(encode_grant(Grant(seq=100 + seq, until_us=10_000_000)), rig.clock.vehicle_addr)
    finally:
        intruder.close()
    s = rig.clock.sock
    s.sendto(b"junk", rig.clock.vehicle_addr)
    s.sendto(encode_hello(ClockHello(sysid=1, t_us=0)), rig.clock.vehicle_addr)  # right size, wrong kind
    s.sendto(encode_grant(Grant(seq=7, until_us=10_000_000, sysid=9)), rig.clock.vehicle_addr)  # another system
    # the vehicle did not move: a grant at the current time answers with the same state
    r1 = rig.clock.grant(r0.t_us)
    assert _reached_state(r1) == _reached_state(r0)
    summary = rig.handle.stop()
    rej = summary["rejects"]
    assert rej["clock_foreign"] == 5 and rej["clock_invalid"] == 2 and rej["wrong_target"] == 1
    assert summary["steps"] == 10


def test_a_lost_reply_is_recovered_by_granting_again(lockstep: Any) -> None:
    rig = lockstep()
    rig.clock.wait_hello()
    seq = rig.clock.send_grant(40 * PHYSICS_STEP_US)
    first = rig.clock.wait_reached(seq)  # the test "loses" this answer and asks again with the same grant
    again = rig.clock.send_grant(40 * PHYSICS_STEP_US, seq=seq)
    second = rig.clock.wait_reached(again)
    assert second.seq == first.seq and _reached_state(second) == _reached_state(first)
    older = rig.clock.grant(20 * PHYSICS_STEP_US)  # an old grant never runs time backwards
    assert (older.t_us, older.steps) == (first.t_us, 40)
    assert isinstance(first, Reached)


def test_vehicle_launch_passes_the_lockstep_port() -> None:
    from pathlib import Path

    from sitl_peg.orchestrator.processes import VehicleLaunch

    paced = VehicleLaunch("p1", Path("vehicle_models/x500.toml"), 0, 41.0, 29.0, 80.0, 1.0).with_free_ports()
    assert "--lockstep-port" not in paced.command("python")
    locked = VehicleLaunch("p1", Path("vehicle_models/x500.toml"), 0, 41.0, 29.0, 80.0, 1.0, lockstep_port=45678)
    cmd = locked.with_free_ports().command("python")
    assert cmd[cmd.index("--lockstep-port") + 1] == "45678"


@pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="SCHED_BATCH is Linux's")
def test_a_lockstep_vehicle_runs_as_a_batch_task_and_a_paced_one_does_not(lockstep: Any, vehicle: Any) -> None:
    rig = lockstep()
    paced = vehicle(speed_factor=1.0)
    deadline = time.monotonic() + 10.0  # the policy is set right after start-up
    while os.sched_getscheduler(rig.handle.proc.pid) != os.SCHED_BATCH and time.monotonic() < deadline:
        time.sleep(0.05)
    assert os.sched_getscheduler(rig.handle.proc.pid) == os.SCHED_BATCH
    assert os.sched_getscheduler(paced.proc.pid) == os.SCHED_OTHER  # wall-clock pacing keeps its wake-ups
