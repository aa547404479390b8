"""Orchestrator pieces that need no vehicle process: truth-stream parsing, schedules, guidance workers,
fleet launch validation, scoreboard formatting."""

from __future__ import annotations

import asyncio
import importlib.util
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from sitl_peg.guidance.base import (
    GuidanceDecision,
    Plan,
    PointMassState,
    Role,
    SolverStats,
)
from sitl_peg.link.geo import GeoPoint, ned_to_global
from sitl_peg.orchestrator.agent import GuidanceWorker
from sitl_peg.orchestrator.processes import VehicleLaunch, free_udp_ports
from sitl_peg.orchestrator.scoreboard import format_status_line
from sitl_peg.orchestrator.sitl_fleet import SimClock
from sitl_peg.orchestrator.truth import TruthParser

REPO = Path(__file__).resolve().parent.parent
HOME = GeoPoint(41.105, 29.025, 80.0)


def load_scripted_evader_module():
    spec = importlib.util.spec_from_file_location("scripted_evader", REPO / "missions" / "scripted_evader.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    sys.modules["scripted_evader"] = mod
    spec.loader.exec_module(mod)
    return mod


def _hil_bytes(t_s: float, pos: tuple[float, float, float], vel: tuple[float, float, float], q, rates, sysid: int = 1) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    lat, lon, alt = ned_to_global(HOME, *pos)
    msg = mavlink2.MAVLink_hil_state_quaternion_message(
        int(t_s * 1e6), list(q), rates[0], rates[1], rates[2],
        int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
        int(round(vel[0] * 100)), int(round(vel[1] * 100)), int(round(vel[2] * 100)),
        0, 0, 0, 0, 0,
    )  # fmt: skip
    return msg.pack(mav)


@settings(max_examples=40, deadline=None)
@given(
    st.tuples(*[st.floats(-500, 500)] * 3),
    st.tuples(*[st.floats(-30, 30)] * 3),
    st.floats(0, 1e5),
)
def test_truth_parser_recovers_ned_state_from_hil_state_quaternion(pos, vel, t_s):
    q = np.array([0.9, 0.1, -0.2, 0.3])
    q /= np.linalg.norm(q)
    parser = TruthParser(HOME)
    samples = parser.feed(_hil_bytes(t_s, pos, vel, q, (0.1, -0.2, 0.3)))
    assert len(samples) == 1
    s = samples[0]
    # degE7 quantisation is ~1.1 cm, mm altitude, cm/s velocity
    assert np.allclose(s.position_ned_m, pos, atol=0.03)
    assert np.allclose(s.velocity_ned_mps, vel, atol=0.006)
    assert np.allclose(s.attitude_q_wxyz, q, atol=1e-6)
    assert s.vehicle_time_s == pytest.approx(t_s, abs=1e-6)


def test_truth_parser_prefers_exact_local_position_on_the_truth_link():
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    local = mavlink2.MAVLink_local_position_ned_message(1500, 1.2345, -2.5, -3.25, 0.0, 0.0, 0.0).pack(mav)
    parser = TruthParser(HOME)
    samples = parser.feed(local + _hil_bytes(1.5, (1.2, -2.5, -3.2), (0, 0, 0), (1, 0, 0, 0), (0, 0, 0)))
    assert np.allclose(samples[0].position_ned_m, (1.2345, -2.5, -3.25))


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=600))
def test_truth_parser_never_raises_on_garbage(data):
    parser = TruthParser(HOME)
    out = parser.feed(data)
    for s in out:  # if random bytes happen to form a valid message, it must be finite
        assert np.all(np.isfinite(s.position_ned_m))


def _vehicle_truth_datagram(mav: mavlink2.MAVLink, k: int, pos, vel, q, rates) -> bytes:
    """What the vehicle sends on its truth link: LOCAL_POSITION_NED + HIL_STATE_QUATERNION + ACTUATOR_OUTPUT_STATUS."""
    t_ms = 1000 + 20 * k
    lat, lon, alt = ned_to_global(HOME, *pos)
    return b"".join((
        mavlink2.MAVLink_local_position_ned_message(t_ms, *pos, *vel).pack(mav),
        mavlink2.MAVLink_hil_state_quaternion_message(
            t_ms * 1000, list(q), *rates, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
            *(round(x * 100) for x in vel), 0, 0, 0, 0, 0,
        ).pack(mav),
        mavlink2.MAVLink_actuator_output_status_message(t_ms * 1000, 4, [0.6, 0.61, 0.59, 0.6] + [0.0] * 28).pack(mav),
    ))  # fmt: skip


class _PymavlinkOnly(TruthParser):
    """The reference: every datagram through pymavlink's byte-wise parser."""

    def _feed_frames(self, data, out):  # type: ignore[override]
        return False


@settings(max_examples=30, deadline=None)
@given(
    st.lists(
        st.tuples(st.tuples(*[st.floats(-50, 50)] * 3), st.tuples(*[st.floats(-20, 20)] * 3), st.floats(-3, 3)),
        min_size=1, max_size=5,
    ),
    st.integers(0, 4),
)  # fmt: skip
def test_fast_truth_decoding_matches_pymavlink_and_rejects_corruption(states, corrupt_at):
    """The struct fast path decodes exactly what pymavlink decodes; a datagram with a flipped bit in a used
    frame gives no sample (it falls back to pymavlink, which drops the frame on its CRC)."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    grams = []
    for k, (pos, vel, yaw) in enumerate(states):
        q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        grams.append(_vehicle_truth_datagram(mav, k, pos, vel, q, (0.1, -0.2, yaw)))
    fast, ref = TruthParser(HOME), _PymavlinkOnly(HOME)
    for g in grams:
        a, b = fast.feed(g), ref.feed(g)
        assert len(a) == len(b) == 1
        for f in ("vehicle_time_s", "position_ned_m", "velocity_ned_mps", "attitude_q_wxyz", "body_rates_radps"):
            assert np.array_equal(getattr(a[0], f), getattr(b[0], f)), f
    g = bytearray(grams[corrupt_at % len(grams)])
    g[len(g) // 3] ^= 0x10  # inside the HIL_STATE_QUATERNION frame
    parser = TruthParser(HOME)
    assert parser.feed(bytes(g)) == [] and parser.samples == 0
    assert len(parser.feed(grams[0])) == 1  # and the next good datagram decodes again


def test_free_udp_ports_are_distinct_and_bindable():
    import socket

    ports = free_udp_ports(6)
    assert len(set(ports)) == 6
    for p in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", p))
        s.close()


def test_vehicle_launch_command_uses_chosen_ports_and_rejects_bad_input():
    launch = VehicleLaunch("p1", Path("vehicle_models/x500.toml"), 2, 41.0, 29.0, 80.0, 3.0, start_ned_m=(1.0, 2.0, 0.0))
    with pytest.raises(ValueError, match="choose ports first"):
        launch.command()
    chosen = launch.with_free_ports()
    cmd = chosen.command("python")
    assert cmd[:4] == ["python", "-m", "sitl_peg.cli", "vehicle"]
    assert cmd[cmd.index("--api-port") + 1] == str(chosen.api_port)
    assert cmd[cmd.index("--truth-port") + 1] == str(chosen.truth_port)
    assert cmd[cmd.index("--instance") + 1] == "2"
    assert "--start-ned=1.0,2.0,0.0" in cmd
    assert chosen.mavsdk_url == f"udpin://127.0.0.1:{chosen.api_port}"
    with pytest.raises(ValueError, match="instance"):
        VehicleLaunch("bad", Path("x.toml"), -1, 0, 0, 0, 1.0)
    with pytest.raises(ValueError, match="speed_factor"):
        VehicleLaunch("bad", Path("x.toml"), 0, 0, 0, 0, 0.0)


def test_sim_clock_scales_wall_time():
    clock = SimClock(4.0, start_wall_s=time.monotonic() - 2.0)
    assert clock.now() == pytest.approx(8.0, abs=0.2)
    assert clock.wall_period(0.02) == pytest.approx(0.005)
    with pytest.raises(ValueError, match="speed_factor"):
        SimClock(0.0)


class _BusyPursuer:
    """A real (if simple) guidance that burns CPU in Python like a level-k loop and counts its calls."""

    role = Role.PURSUER

    def __init__(self, busy_s: float) -> None:
        self.busy_s = busy_s
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0

    def decide(self, t_s, own, opponents, teammate_plans):
        self.calls += 1
        end = time.perf_counter() + self.busy_s
        x = 0
        while time.perf_counter() < end:  # hold the GIL, as pure-Python work does
            x += 1
        target = opponents[0].position_ned_m if opponents else own.position_ned_m
        pos = np.stack([own.position_ned_m, target])
        vel = np.zeros((2, 3))
        u = np.array([[0.0, 0.0, -9.80665]])
        plan = Plan(t_s, 0.1, pos, vel, u)
        return GuidanceDecision(u[0] * 0, np.array([1.0, 0, 0, 0]), 0.5, plan, SolverStats("solved", iterations=self.calls))


def test_process_worker_keeps_guidance_memory_and_does_not_stall_the_loop():
    own = PointMassState(np.zeros(3), np.zeros(3))
    opp = PointMassState(np.array([5.0, 0.0, -3.0]), np.zeros(3))

    async def go() -> tuple[list[int], int, int]:
        worker = GuidanceWorker(_BusyPursuer(0.3), mode="process")
        worker.start()
        assert worker.pid != os.getpid()
        ticks = 0

        async def stream() -> None:
            nonlocal ticks
            while True:
                await asyncio.sleep(0.02)
                ticks += 1

        task = asyncio.create_task(stream())
        iters = []
        for i in range(3):
            d, solve_s = await worker.decide(float(i), own, [opp], [])
            iters.append(d.stats.iterations)
            assert solve_s >= 0.29
        await worker.reset()
        d, _ = await worker.decide(4.0, own, [opp], [])
        iters.append(d.stats.iterations)
        task.cancel()
        host = worker._host
        assert host is not None
        worker.close()
        assert host.process.exitcode == 0  # stopped by its message, not killed after the join timeout
        return iters, ticks, worker.pid or 0

    iters, ticks, _ = asyncio.run(go())
    assert iters == [1, 2, 3, 1]  # memory persists in the worker; reset() reaches it
    # 4 decisions x 0.3 s of GIL-holding work = 1.2 s; a 50 Hz stream on the loop kept ticking meanwhile
    assert ticks >= 20


class _Failing(_BusyPursuer):
    """Raises on its second decision and kills its own process on its third."""

    def decide(self, t_s, own, opponents, teammate_plans):
        if self.calls == 1:
            self.calls += 1
            raise ValueError("solver exploded at t = 1")
        if self.calls == 2:
            os._exit(7)
        return super().decide(t_s, own, opponents, teammate_plans)


def test_process_worker_returns_errors_and_names_a_dead_worker():
    own = PointMassState(np.zeros(3), np.zeros(3))

    async def go() -> list[str]:
        worker = GuidanceWorker(_Failing(0.0), mode="process")
        worker.start()
        out = []
        d, _ = await worker.decide(0.0, own, [], [])
        out.append(d.stats.status)
        for t in (1.0, 2.0, 3.0):
            try:
                await worker.decide(t, own, [], [])
            except Exception as exc:  # noqa: BLE001 - the test records what the caller sees
                out.append(f"{type(exc).__name__}: {exc}")
        worker.close()
        return out

    out = asyncio.run(asyncio.wait_for(go(), timeout=60))
    assert out[0] == "solved"
    assert out[1] == "ValueError: solver exploded at t = 1"  # the guidance's own error, as raised in the worker
    assert out[2].startswith("RuntimeError: guidance worker process gone") and "exit code 7" in out[2]
    assert out[3].startswith("RuntimeError: guidance worker process gone")  # and every later call says so at once


def test_scripted_evader_flies_a_consistent_figure_eight():
    mod = load_scripted_evader_module()
    ev = mod.FigureEightEvader(amplitude_m=3.0, period_s=8.0, horizon_steps=20, dt_s=0.1)
    start = np.array([1.0, -2.0, -5.0])
    d = ev.decide(10.0, PointMassState(start, np.zeros(3)), [], [])
    plan = d.plan
    assert np.allclose(plan.positions_ned_m[0], start)
    # the plan obeys its own dynamics: v_dot = u + g e3 (trapezoid on the exact curve, small dt)
    acc = plan.specific_thrust_ned_mps2 + np.array([0, 0, 9.80665])
    dv = np.diff(plan.velocities_ned_mps, axis=0)
    assert np.allclose(dv, acc * 0.1, atol=0.05)
    dp = np.diff(plan.positions_ned_m, axis=0)
    assert np.allclose(dp, 0.05 * (plan.velocities_ned_mps[1:] + plan.velocities_ned_mps[:-1]), atol=0.01)
    # a later call continues the same curve; reset() re-anchors at the new position
    d2 = ev.decide(12.0, PointMassState(plan.positions_ned_m[-1], np.zeros(3)), [], [])
    assert np.allclose(d2.plan.positions_ned_m[0], plan.positions_ned_m[-1], atol=1e-9)
    ev.reset()
    here = np.array([0.0, 0.0, -4.0])
    assert np.allclose(ev.decide(20.0, PointMassState(here, np.zeros(3)), [], []).plan.positions_ned_m[0], here)
    with pytest.raises(ValueError, match="period_s"):
        mod.FigureEightEvader(period_s=0.0)


def test_status_line_shows_score_distances_and_solver_health():
    snap = {"set": 1, "game": 2, "points": {"pursuer": 3, "evader": 4}, "games": {"pursuer": 1, "evader": 0},
            "sets": {"pursuer": 0, "evader": 0}}  # fmt: skip
    line = format_status_line(12.34, snap, {"p1": 2.5}, {"p1": {"status": "solved", "solve_ms_p50": 1.25, "fallbacks": 2}})
    assert "set 1 game 2" in line and "points P3-E4" in line and "games P1-E0" in line
    assert "p1:2.5m" in line and "p1:solved/1.2ms/fb2" in line
    assert math.isfinite(12.34)


def test_scoreboard_draws_at_its_refresh_rate_and_asks_for_solver_health_only_when_drawing():
    import io

    from sitl_peg.orchestrator.scoreboard import Scoreboard

    asked: list[int] = []

    def solver():
        asked.append(1)
        return {"pursuer": {"status": "solved", "solve_ms_p50": 4.0, "fallbacks": 0}}

    out = io.StringIO()  # not a tty: a line every 5 s of wall time
    board = Scoreboard("m", ["pursuer", "evader"], {"pursuer": Role.PURSUER, "evader": Role.EVADER}, stream=out)
    for i in range(300):  # 30 s of sim at the 10 Hz referee rate, in well under 5 s of wall time
        board.update(i * 0.1, {"set": 1, "game": 1, "points": {"pursuer": i, "evader": 0}}, {"pursuer": 3.0}, solver)
    assert out.getvalue().count("\n") == 1 and len(asked) == 1  # drawn once (the first update)
    assert "t=   29.9s" in board.last_line and "P299-E0" in board.last_line  # but the newest state is at hand
    assert len(asked) == 2


def test_a_timed_sink_counts_its_cpu_and_a_failing_one_is_named_by_the_sink_it_times():
    from sitl_peg.orchestrator.sinks import CollectingSink, FanoutSink, NullSink, TextLogged, TimedSink

    class Exploding(NullSink):
        def on_text(self, e: TextLogged) -> None:
            raise OSError("disk full")

    kept = TimedSink(CollectingSink())
    fan = FanoutSink([TimedSink(Exploding()), kept])
    fan.on_text(TextLogged(1.0, "hello", "info", "test"))
    assert fan.failed == {"Exploding": "OSError: disk full"}
    texts = [e.text for e in kept.inner.events]  # type: ignore[attr-defined]
    assert texts[0] == "Exploding stopped: OSError: disk full" and texts[-1] == "hello"
    assert kept.sink_label == "CollectingSink" and kept.cpu_s > 0.0


def test_waiting_for_the_vehicle_time_is_woken_by_the_telemetry_thread_and_times_out_without_it() -> None:
    import threading
    import time

    from sitl_peg.orchestrator.mavsdk_vehicle import MavsdkVehicle

    async def scenario() -> tuple[bool, float, bool, float]:
        v = MavsdkVehicle("probe", "udpin://127.0.0.1:0", lockstep=True)
        v._loop = asyncio.get_running_loop()

        def telemetry_thread() -> None:  # as MAVSDK's callback thread: a newer sample, then the wake
            time.sleep(0.05)
            v._vehicle_time_s = 2.0
            v._wake_time_waiter()

        threading.Thread(target=telemetry_thread).start()
        t0 = time.monotonic()
        woken = await v.wait_vehicle_time(1.98, timeout_s=5.0)
        woken_after = time.monotonic() - t0
        t0 = time.monotonic()
        stale = await v.wait_vehicle_time(3.0, timeout_s=0.1)
        return woken, woken_after, stale, time.monotonic() - t0

    woken, woken_after, stale, waited = asyncio.run(scenario())
    assert woken and woken_after < 4.0  # woken by the sample, long before its 5 s timeout
    assert not stale and waited >= 0.09  # no newer sample: the timeout, reported


def test_offboard_start_sets_the_setpoint_again_when_mavsdk_forgot_it() -> None:
    """MAVSDK drops a setpoint set before start() when a heartbeat shows the vehicle out of OFFBOARD more than 3 s
    after its last start: start() then fails with NO_SETPOINT_SET. Each attempt sets the setpoint right before it."""
    from types import SimpleNamespace

    from sitl_peg.orchestrator.mavsdk_vehicle import MavsdkVehicle

    class ForgetfulOffboard:
        """Forgets the setpoint once, as a heartbeat landing between the setpoint and start() makes MAVSDK do."""

        def __init__(self, vehicle: MavsdkVehicle) -> None:
            self.vehicle, self.has_setpoint, self.forgot, self.starts = vehicle, False, False, 0

        def set_position_ned(self, _sp: object) -> None:
            self.has_setpoint = True

        def start(self) -> None:
            self.starts += 1
            if not self.forgot:  # the heartbeat came after the last setpoint
                self.forgot, self.has_setpoint = True, False
            if not self.has_setpoint:
                raise ResultError("NO_SETPOINT_SET")
            self.vehicle.flight_mode = "OFFBOARD"

    class ResultError(Exception):
        """As MAVSDK's errors: the result's name in ``.result.name``."""

        def __init__(self, name: str) -> None:
            super().__init__(name)
            self.result = SimpleNamespace(name=name)

    async def scenario() -> int:
        v = MavsdkVehicle("probe", "udpin://127.0.0.1:0")
        fake = ForgetfulOffboard(v)
        v._offboard = fake  # type: ignore[assignment]
        await v.start_offboard((0.0, 0.0, -5.0), 0.0, timeout_s=5.0)
        return fake.starts

    assert asyncio.run(scenario()) == 2  # the first attempt found no setpoint, the second (set again) started
