"""End to end: real vehicle processes (``sitl-peg vehicle``) on free ports, real MAVSDK 4 clients, the real
guidance in worker processes, the real referee and recorder. Each test flies a short match at a speed
factor > 1 and checks what a user would see: the score, the log, the processes."""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from sitl_peg.mission import MISSIONS_DIR, load_mission
from sitl_peg.orchestrator import run_match
from sitl_peg.orchestrator.processes import VehicleLaunch, VehicleProcesses
from sitl_peg.recorder.reader import FlightLog, scan
from sitl_peg.recorder.summary import reconstruct_scoreboard

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parent.parent
QUICK = MISSIONS_DIR / "quick_one_vs_one.toml"
K = 4.0  # speed factor for these tests


def _longer_game(path: Path = QUICK, **extra):
    values = {
        "scoring.time_points_per_game": 100,
        "limits.game_time_limit_s": 15.0,
        "limits.match_time_limit_s": 120.0,
        **extra,
    }
    return load_mission(path).with_overrides(values=values)


def _events(log: FlightLog) -> list[tuple[float, str]]:
    return [(t, m.message) for t, m in log.messages("/events")]


def _children() -> set[int]:
    return {p.pid for p in psutil.Process().children(recursive=True)}


def _assert_closed_log(path: Path) -> FlightLog:
    s = scan(path)
    assert s.intact, f"log not closed properly: footer={s.footer} data_end={s.data_end} bad={s.chunks_bad}"
    return FlightLog(path)


def _interp(track: list[tuple[float, np.ndarray]], times: np.ndarray) -> np.ndarray:
    t = np.array([x[0] for x in track])
    p = np.array([x[1] for x in track])
    return np.stack([np.interp(times, t, p[:, i]) for i in range(3)], axis=1)


def _truth(log: FlightLog, vehicle: str) -> list[tuple[float, np.ndarray]]:
    return [(t, np.array([m.north_m, m.east_m, m.down_m])) for t, m in log.messages(f"/{vehicle}/state")]


def test_in_sitl_lockstep_the_sinks_catch_up_while_the_vehicles_step():
    """Each lockstep tick grants sim time to the vehicle processes and waits for their answers: the sinks' deferred
    work (the MCAP log's serialisation) is done in that wait, about once per tick."""
    from sitl_peg.orchestrator.sinks import CollectingSink, TruthSampled

    class Idles(CollectingSink):
        idles = 0

        def idle(self) -> None:
            self.idles += 1

    sink = Idles()
    result = run_match(QUICK, speed_factor=float("inf"), quiet=True, record=False, sinks=(sink,), output=io.StringIO())
    assert not result.aborted and result.clock == "lockstep", result.end_reason
    ticks = len([e for e in sink.of(TruthSampled) if e.vehicle == "pursuer"])  # one truth sample per tick and vehicle
    assert ticks > 100 and sink.idles >= 0.9 * ticks  # measured: 1936 for 1877 ticks


def test_quick_one_vs_one_flies_through_mavsdk_and_its_score_matches_the_logged_distances(tmp_path):
    before = _children()
    result = run_match(QUICK, speed_factor=K, log_dir=tmp_path, quiet=True)
    assert not result.aborted, result.end_reason
    assert result.winner in ("pursuer", "evader")
    assert result.scoreboard["is_over"] and result.scoreboard["winner"] == result.winner
    # the result JSON next to the log says the same
    data = json.loads(result.result_path.read_text())
    assert data["winner"] == result.winner and data["scoreboard"]["sets"] == result.scoreboard["sets"]
    log = _assert_closed_log(result.log_path)
    # the logged score events fold back into the printed scoreboard
    rebuilt = reconstruct_scoreboard(log)
    for key in ("sets", "games", "winner", "games_played", "time_points_total", "is_over"):
        assert rebuilt[key] == result.scoreboard[key], key
    # every time-point went to the side the logged distance says (sample-and-hold at the tick)
    mission = load_mission(QUICK)
    radius = mission.scoring.capture_radius_m
    states = [(t, m.min_distance_m) for t, m in log.messages("/game/state")]
    assert states, "no game state logged"
    points = [m for _, m in log.messages("/game/score_events") if m.kind == "time_point"]
    assert len(points) >= mission.scoring.time_points_per_game
    state_t = np.array([s[0] for s in states])
    for ev in points:
        i = int(np.searchsorted(state_t, ev.t_s + 1e-6, side="right")) - 1
        d = states[max(i, 0)][1]
        logged = float(re.search(r"distance ([0-9.]+) m", ev.detail).group(1))
        assert logged == pytest.approx(d, abs=2e-3)
        assert ev.side == ("pursuer" if d <= radius else "evader")
    # the distance the referee used (MAVSDK telemetry) agrees with the simulator truth
    tp, te = _truth(log, "pursuer"), _truth(log, "evader")
    truth_d = np.linalg.norm(_interp(tp, state_t) - _interp(te, state_t), axis=1)
    assert np.max(np.abs(truth_d - np.array([s[1] for s in states]))) < 1.0
    # everything landed and every process is gone
    texts = [x for _, x in _events(log)]
    assert any("pursuer: landed and disarmed" in x for x in texts)
    assert any("evader: landed and disarmed" in x for x in texts)
    assert _children() <= before


def _setpoints(log: FlightLog, vehicle: str) -> list[tuple[float, np.ndarray]]:
    return [
        (t, np.array([m.position_north_m, m.position_east_m, m.position_down_m]))
        for t, m in log.messages(f"/{vehicle}/setpoint")
    ]


def test_two_pursuers_keep_their_separation_above_the_keep_out(tmp_path):
    # Against the agile evader the keep-out stays feasible in this game. Against the x500 evader of two_vs_one the
    # two pursuers close on a slower target from both sides and, in this seed, no plan keeps 2 m: the least
    # violating one is flown and flagged (keepout_least_violating), commanding 1.45 m at the worst instant.
    mission = load_mission(MISSIONS_DIR / "two_vs_one_agile_evader.toml").with_overrides(
        values={
            "scoring.time_point_period_s": 0.2,
            "scoring.time_points_per_game": 40,
            "scoring.sets_per_match": 1,
            "scoring.sets_to_win_match": 1,
            "scoring.set_win_games": 1,
            "scoring.set_win_lead": 1,
            "limits.game_time_limit_s": 12.0,
            "limits.match_time_limit_s": 90.0,
            # The guidance bounds its keep-out iterations by a time budget (default 50 ms, of CPU time in
            # lockstep) that can cut them short. This test is about the geometry through the whole stack, so it
            # gives the solver room; the budget trade-off is reported.
            "vehicles[0].guidance.time_budget_s": 0.5,
            "vehicles[1].guidance.time_budget_s": 0.5,
        }
    )
    keepout = float(mission.vehicle("pursuer_1").guidance.params["keepout_separation_m"])
    result = run_match(mission, speed_factor=2.0, log_dir=tmp_path, quiet=True)
    assert not result.aborted, result.end_reason
    log = _assert_closed_log(result.log_path)
    states = log.messages("/game/state")
    t = np.linspace(states[0][0], states[-1][0], 400)  # the game window
    truth1, truth2 = _interp(_truth(log, "pursuer_1"), t), _interp(_truth(log, "pursuer_2"), t)
    sp1, sp2 = _interp(_setpoints(log, "pursuer_1"), t), _interp(_setpoints(log, "pursuer_2"), t)
    # What the orchestrator commanded (each pursuer's own plan sampled at the same sim time). The guidance
    # enforces the keep-out on whole plan segments (continuous time) against the teammate's last
    # broadcast plan; only across one replanning step can it dip, by up to `slack` (measured with that
    # guidance: at most 0.10 m in 3 runs; it was 0.5 m when the keep-out held only at the knots).
    slack = 0.25
    commanded = np.linalg.norm(sp1 - sp2, axis=1)
    assert commanded.min() >= keepout - slack, f"commanded separation {commanded.min():.2f} m (keep-out {keepout} m)"
    # what the vehicles flew: keep-out, less at most the two vehicles' own tracking error at that moment
    flown = np.linalg.norm(truth1 - truth2, axis=1)
    tracking = np.linalg.norm(truth1 - sp1, axis=1) + np.linalg.norm(truth2 - sp2, axis=1)
    worst = int(np.argmin(flown - (keepout - tracking)))
    assert np.all(flown >= keepout - tracking - slack), (
        f"flown separation {flown[worst]:.2f} m at t={t[worst]:.2f} s with tracking error {tracking[worst]:.2f} m"
    )
    assert flown.min() >= 0.5 * keepout, f"pursuers came {flown.min():.2f} m close (keep-out {keepout} m)"
    assert result.vehicles["pursuer_1"]["decisions"] > 10 and result.vehicles["pursuer_2"]["decisions"] > 10


def _scripted_evader_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("scripted_evader_e2e", REPO / "missions" / "scripted_evader.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_an_evader_leaving_the_volume_loses_the_game_per_the_breach_rule(tmp_path):
    mission = _longer_game()
    assert mission.scoring.breach_rule.value == "game_point_to_opponent"
    evader = _scripted_evader_module().FigureEightEvader(amplitude_m=12.0, period_s=10.0)
    result = run_match(mission, guidance_overrides={"evader": evader}, speed_factor=K, log_dir=tmp_path, quiet=True)
    assert not result.aborted, result.end_reason
    log = _assert_closed_log(result.log_path)
    events = [m for _, m in log.messages("/game/score_events")]
    breach = next(e for e in events if e.kind == "breach")
    assert breach.vehicle == "evader" and breach.side == "evader"
    after = events[events.index(breach) + 1]
    assert after.kind == "game_point" and after.side == "pursuer" and "breach by evader" in after.detail
    assert result.winner == "pursuer"
    # the simulator truth confirms the evader really was outside the volume (beyond the tolerance) then
    tol = mission.scoring.breach_tolerance_m
    te = _truth(log, "evader")
    near = [p for t, p in te if abs(t - breach.t_s) < 0.3]
    assert max(mission.volume.breach_depth_m(p) for p in near) > tol * 0.5
    breaches = log.messages("/game/breaches")
    assert len(breaches) == 1


def test_killing_a_vehicle_mid_match_ends_the_game_with_a_reason_and_exits_cleanly(tmp_path):
    mission = _longer_game()
    killed: dict[str, float] = {}

    def kill_evader(loop, t_s: float) -> None:
        start = loop.referee.game_start_s
        if start is not None and t_s - start > 1.0 and not killed:
            killed["t"] = t_s
            loop.fleet.processes.kill("evader")

    before = _children()
    result = run_match(mission, speed_factor=K, log_dir=tmp_path, quiet=True, tick_hook=kill_evader)
    assert killed
    assert result.aborted
    assert result.faults and result.faults[0]["kind"] == "vehicle_lost" and result.faults[0]["vehicle"] == "evader"
    log = _assert_closed_log(result.log_path)
    voids = [m for _, m in log.messages("/game/score_events") if m.kind == "game_void"]
    assert voids and "vehicle lost: evader" in voids[0].detail
    texts = [x for _, x in _events(log)]
    assert any("pursuer: landed and disarmed" in x for x in texts)
    assert result.scoreboard["games_voided"] == 1 and result.scoreboard["is_over"]
    assert _children() <= before


def test_connect_flies_against_vehicles_started_outside_the_orchestrator(tmp_path):
    mission = load_mission(QUICK)
    launches = [
        VehicleLaunch(v.name, v.airframe_path, i, mission.home.lat_deg, mission.home.lon_deg, mission.home.alt_m_amsl,
                      K, start_ned_m=(3.0 * i, -2.0, 0.0), truth_port=None)
        for i, v in enumerate(mission.vehicles)
    ]  # fmt: skip
    with VehicleProcesses(output_dir=tmp_path / "vehicles") as fleet:
        fleet.start(launches)
        urls = [fleet.processes[v.name].launch.mavsdk_url for v in mission.vehicles]
        result = run_match(mission, connect=urls, speed_factor=K, log_dir=tmp_path, quiet=True, save_rrd=True)
        assert fleet.dead() == []  # the orchestrator does not own external autopilots
    assert not result.aborted, result.end_reason
    log = _assert_closed_log(result.log_path)
    topics = log.topics()
    assert "/pursuer/telemetry/pose" in topics and "/evader/telemetry/pose" in topics
    assert "/pursuer/pose" not in topics  # no truth stream from external autopilots
    assert result.scoreboard["is_over"]
    assert result.rrd_path is not None and result.rrd_path.stat().st_size > 0  # --save-rrd


def test_the_python_mission_script_runs(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(REPO / "missions" / "scripted_evader.py"), "--log-dir", str(tmp_path), "--quiet",
         "--speed-factor", str(K)],
        capture_output=True, text=True, timeout=150,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "winner:" in proc.stdout
    logs = list(tmp_path.glob("*.mcap"))
    assert len(logs) == 1
    _assert_closed_log(logs[0])


def test_sigint_lands_everything_and_leaves_a_closed_log(tmp_path):
    mission_file = tmp_path / "long.toml"
    mission_file.write_text(_longer_game().to_toml())
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl_peg.cli", "run", str(mission_file), "--speed-factor", "3",
         "--log-dir", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    lines: list[str] = []
    pids: list[int] = []
    deadline = time.monotonic() + 120
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line)
        if "started vehicle processes" in line:
            pids = [int(x) for x in re.findall(r"pid (\d+)", line)]
        if "game 1: play" in line:
            break
        assert time.monotonic() < deadline, "".join(lines)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=120)
    lines.append(out)
    text = "".join(lines)
    assert proc.returncode == 130, text[-3000:]
    assert len(pids) == 2
    for pid in pids:
        assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    logs = list(tmp_path.glob("*.mcap"))
    assert len(logs) == 1
    log = _assert_closed_log(logs[0])
    texts = [x for _, x in _events(log)]
    assert any("pursuer: landed and disarmed" in x for x in texts), texts[-10:]
    assert any("evader: landed and disarmed" in x for x in texts), texts[-10:]
    result = json.loads(logs[0].with_suffix(".result.json").read_text())
    assert result["end_reason"].startswith("interrupted") and result["aborted"]
    assert log.result is not None


def test_a_stalled_event_loop_holds_the_vehicles_voids_the_game_and_the_match_recovers(tmp_path):
    mission = load_mission(QUICK)
    stalled: dict[str, float] = {}

    def stall_once(loop, t_s: float) -> None:
        start = loop.referee.game_start_s
        if start is not None and t_s - start > 0.4 and not stalled:
            stalled["t"] = t_s
            time.sleep(2.5)  # blocks the event loop: MAVSDK keeps re-sending the last setpoint meanwhile

    result = run_match(mission, speed_factor=K, clock="wall", log_dir=tmp_path, quiet=True, tick_hook=stall_once)
    assert stalled
    assert not result.aborted, result.end_reason
    assert result.faults and result.faults[0]["kind"] == "offboard_lost"
    assert result.scoreboard["games_voided"] == 1 and result.scoreboard["is_over"]
    log = _assert_closed_log(result.log_path)
    texts = [x for _, x in _events(log)]
    assert any("event loop stalled" in x for x in texts)
    assert any("OFFBOARD recovered" in x for x in texts)
    voids = [m for _, m in log.messages("/game/score_events") if m.kind == "game_void"]
    assert "offboard lost" in voids[0].detail


def _telemetry_rate_sim_hz(log: FlightLog, vehicle: str) -> float:
    """Telemetry samples per sim second in the log, over the span the setpoint stream covered."""
    sp = [t for t, _ in log.messages(f"/{vehicle}/setpoint")]
    tel = np.array([t for t, _ in log.messages(f"/{vehicle}/telemetry/state")])
    inside = tel[(tel >= sp[0] + 1.0) & (tel <= sp[-1])]
    return (len(inside) - 1) / (inside[-1] - inside[0])


@pytest.mark.parametrize(
    "mission_rates, override, flown, telemetry_hz",
    [
        ({"rates.setpoint_mode": "acceleration", "rates.telemetry_hz": 20.0}, None, "acceleration", 20.0),
        ({"rates.setpoint_mode": "acceleration"}, "attitude", "attitude", 50.0),  # --setpoint-mode wins
    ],
)
def test_mission_rates_choose_the_setpoint_type_and_the_telemetry_rate(tmp_path, mission_rates, override, flown, telemetry_hz):
    mission = load_mission(QUICK).with_overrides(values={"breach.rule": "ignore", **mission_rates})
    result = run_match(mission, speed_factor=K, log_dir=tmp_path, quiet=True, setpoint_mode=override)
    assert not result.aborted, result.end_reason
    assert result.scoreboard["is_over"] and result.winner in ("pursuer", "evader")
    log = _assert_closed_log(result.log_path)
    for vehicle in ("pursuer", "evader"):
        kinds = {m.kind for _, m in log.messages(f"/{vehicle}/setpoint")}
        assert kinds == {"position", flown}  # hold/reposition, then the guidance's setpoint type during the game
        # the autopilot streamed what the mission asked for (SET_MESSAGE_INTERVAL), and the log shows it
        assert _telemetry_rate_sim_hz(log, vehicle) == pytest.approx(telemetry_hz, rel=0.1)
    assert result.vehicles["pursuer"]["decisions"] > 5
    assert not any("not applied" in x for _, x in _events(log))  # no stream was refused


@pytest.mark.parametrize(
    "clock, reason", [("lockstep", "process stopped"), ("wall", "no telemetry")]
)
def test_a_vehicle_that_stops_answering_is_detected_and_the_others_land(tmp_path, clock, reason):
    mission = _longer_game()
    frozen: dict[str, int] = {}

    def freeze_evader(loop, t_s: float) -> None:
        start = loop.referee.game_start_s
        if start is not None and t_s - start > 1.0 and not frozen:
            proc = loop.fleet.processes.processes["evader"]
            frozen["pid"] = proc.pid
            proc.popen.send_signal(signal.SIGSTOP)  # alive, but silent: no heartbeat, no telemetry, no clock

    before = _children()
    t0 = time.monotonic()
    result = run_match(mission, speed_factor=K, clock=clock, log_dir=tmp_path, quiet=True, tick_hook=freeze_evader)
    assert frozen and result.aborted
    fault = result.faults[0]
    assert fault["kind"] == "vehicle_lost" and fault["vehicle"] == "evader" and reason in fault["reason"]
    log = _assert_closed_log(result.log_path)
    assert any("pursuer: landed and disarmed" in x for _, x in _events(log))
    assert time.monotonic() - t0 < 90
    assert _children() <= before  # the stopped process was killed at shutdown


@pytest.mark.skipif(bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")), reason="needs a headless machine")
def test_live_view_without_a_display_serves_grpc_and_the_run_still_finishes(tmp_path):
    out = io.StringIO()
    result = run_match(QUICK, speed_factor=K, log_dir=tmp_path, quiet=True, view=True, output=out)
    assert not result.aborted, result.end_reason
    assert "rerun --connect rerun+http://" in out.getvalue()
    _assert_closed_log(result.log_path)


def test_a_telemetry_stream_the_autopilot_refuses_is_reported_and_the_others_are_applied(tmp_path):
    import asyncio

    from sitl_peg.orchestrator.mavsdk_vehicle import MavsdkVehicle

    mission = load_mission(QUICK)
    v0 = mission.vehicles[0]
    launch = VehicleLaunch(v0.name, v0.airframe_path, 0, mission.home.lat_deg, mission.home.lon_deg,
                           mission.home.alt_m_amsl, 1.0, truth_port=None)  # fmt: skip

    async def fly(url: str) -> tuple[list[str], float]:
        v = MavsdkVehicle("probe", url)
        try:
            await v.connect(timeout_s=30.0)
            problems = await v.set_telemetry_rate(10.0, streams=("position_velocity_ned", "raw_imu"))  # no RAW_IMU here
            await asyncio.sleep(0.5)  # let the old rate drain
            v.take_position_samples()
            await asyncio.sleep(3.0)
            t = [s[0] for s in v.take_position_samples()]
            return problems, (len(t) - 1) / (t[-1] - t[0])
        finally:
            v.close()

    with VehicleProcesses(output_dir=tmp_path / "vehicles") as fleet:
        fleet.start([launch])
        problems, rate_hz = asyncio.run(fly(fleet.processes[v0.name].launch.mavsdk_url))
    assert len(problems) == 1 and problems[0].startswith("raw_imu at 10 Hz not applied"), problems
    assert rate_hz == pytest.approx(10.0, rel=0.15)  # speed factor 1: sim Hz = wall Hz


def test_kinematic_streams_the_adapter_does_not_read_are_slowed_on_its_link(tmp_path):
    import asyncio
    import time

    from sitl_peg.orchestrator.mavsdk_vehicle import IDLE_STREAM_RATE_HZ, MavsdkVehicle

    mission = load_mission(QUICK)
    v0 = mission.vehicles[0]
    launch = VehicleLaunch(v0.name, v0.airframe_path, 0, mission.home.lat_deg, mission.home.lon_deg,
                           mission.home.alt_m_amsl, 1.0, truth_port=None)  # fmt: skip

    async def fly(url: str) -> tuple[list[str], float, float]:
        v = MavsdkVehicle("probe", url)
        euler: list[float] = []
        try:
            await v.connect(timeout_s=30.0)
            tel = v._telemetry
            assert tel is not None
            handle = tel.subscribe_attitude_euler(lambda _data, _ud=None: euler.append(time.monotonic()))
            problems = await v.set_telemetry_rate(20.0)  # wall clock: reads position/velocity and the quaternion
            await asyncio.sleep(0.5)
            v.take_position_samples()
            euler.clear()
            await asyncio.sleep(4.0)
            t = [s[0] for s in v.take_position_samples()]
            tel.unsubscribe_attitude_euler(handle)
            return problems, (len(t) - 1) / (t[-1] - t[0]), len(euler) / 4.0
        finally:
            v.close()

    with VehicleProcesses(output_dir=tmp_path / "vehicles") as fleet:
        fleet.start([launch])
        problems, read_hz, euler_hz = asyncio.run(fly(fleet.processes[v0.name].launch.mavsdk_url))
    assert problems == []
    assert read_hz == pytest.approx(20.0, rel=0.15)  # speed factor 1: sim Hz = wall Hz
    assert euler_hz <= 2.0 * IDLE_STREAM_RATE_HZ  # ATTITUDE: 50 Hz by default, not read by the adapter
