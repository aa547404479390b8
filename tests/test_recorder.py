"""Flight-log recorder: what a user gets in the MCAP file, read back with the independent mcap readers."""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from sitl_peg.game.scoring import ScoringRules
from sitl_peg.game.volume import EngagementVolume
from sitl_peg.orchestrator.fleet import ObservedState, TruthState
from sitl_peg.orchestrator.sinks import TelemetrySampled, TextLogged, TruthSampled
from sitl_peg.recorder import RecorderError, RunRecorder
from sitl_peg.recorder import schemas as S
from sitl_peg.recorder.check import check_log
from sitl_peg.recorder.cli import main as log_main
from sitl_peg.recorder.reader import FlightLog, LogReadError, scan
from sitl_peg.recorder.sink import McapSink
from sitl_peg.recorder.summary import reconstruct_scoreboard, summarize_log
from sitl_peg.recorder.synthetic import run_synthetic_match

EPOCH_NS = 1_796_000_000_000_000_000  # Dec 2026


def _decoded(path: Path) -> list[tuple[str, str, int, object]]:
    """(topic, schema, log_time, message) with the mcap library's own seeking reader and protobuf decoder."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [
            (c.topic, s.name, m.log_time, d)
            for s, c, m, d in reader.iter_decoded_messages()
        ]


@pytest.fixture(scope="module")
def match_2v1(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("rec") / "two_vs_one.mcap"
    return run_synthetic_match(path, pursuers=2, duration_s=12.0, seed=3)


def test_every_topic_present_at_expected_rate(match_2v1) -> None:
    msgs = _decoded(match_2v1.path)
    by_topic: dict[str, list[int]] = {}
    schema_of: dict[str, str] = {}
    for topic, schema, t, _ in msgs:
        by_topic.setdefault(topic, []).append(t)
        schema_of[topic] = schema
    expected_rates = {  # Hz: setpoint-rate streams 50, replanning streams 10
        "pose": 50,
        "state": 50,
        "telemetry/pose": 50,
        "telemetry/state": 50,
        "setpoint": 50,
        "mpc/prediction": 10,
        "mpc/opponent_prediction": 10,
        "solver": 10,
    }
    for v in ("pursuer_0", "pursuer_1", "evader"):
        for suffix, hz in expected_rates.items():
            times = np.array(by_topic[f"/{v}/{suffix}"]) * 1e-9
            rate = (len(times) - 1) / (times[-1] - times[0])
            assert rate == pytest.approx(hz, rel=0.02), (v, suffix, rate)
        assert len(by_topic[f"/{v}/status"]) == 1  # written on change only
    assert schema_of["/tf"] == "foxglove.FrameTransforms"
    assert schema_of["/evader/pose"] == "foxglove.PoseInFrame"
    assert schema_of["/evader/mpc/prediction"] == "foxglove.SceneUpdate"
    assert schema_of["/events"] == "foxglove.Log"
    assert schema_of["/game/state"] == "sitl_peg.GameState"
    assert schema_of["/evader/solver"] == "sitl_peg.SolverStats"
    # /tf: one per truth sample and vehicle plus the static world->ned transform
    assert len(by_topic["/tf"]) == 3 * len(by_topic["/evader/pose"]) + 1
    assert len(by_topic["/game/state"]) == pytest.approx(10 * 12, abs=2)
    assert len(by_topic["/game/arena"]) == 1
    assert by_topic["/game/score_events"] and by_topic["/events"]


def test_timestamps_are_sim_time_on_a_wall_epoch(match_2v1) -> None:
    log = FlightLog(match_2v1.path)
    epoch_s = log.wall_epoch_ns * 1e-9
    assert epoch_s > 1.7e9  # a 2020s date, not 1970
    poses = log.messages("/evader/pose")
    assert poses[0][0] == pytest.approx(0.0, abs=1e-9)
    assert poses[-1][0] == pytest.approx(12.0, abs=1e-6)
    # the Foxglove header stamp equals the log time
    t, m = poses[-1]
    assert m.timestamp.seconds + m.timestamp.nanos * 1e-9 == pytest.approx(
        epoch_s + t, abs=1e-6
    )


def test_reconstructed_scoreboard_matches_the_run(match_2v1) -> None:
    assert match_2v1.score_events > 0
    board = reconstruct_scoreboard(match_2v1.path)
    assert board == match_2v1.snapshot
    # the last logged game state agrees with the fold on the flat, plottable fields
    last = FlightLog(match_2v1.path).messages("/game/state")[-1][1]
    assert (last.pursuer_sets, last.evader_sets) == (
        board["sets"]["pursuer"],
        board["sets"]["evader"],
    )


def test_breach_is_recorded_and_scored(tmp_path: Path) -> None:
    res = run_synthetic_match(
        tmp_path / "b.mcap", pursuers=1, duration_s=3.0, breach_at_s=1.0
    )
    log = FlightLog(res.path)
    breaches = log.messages("/game/breaches")
    assert (
        len(breaches) == 1
        and breaches[0][1].vehicle == "evader"
        and breaches[0][1].depth_m == pytest.approx(0.8)
    )
    kinds = [m.kind for _, m in log.messages("/game/score_events")]
    assert "breach" in kinds
    assert any(
        "volume breach" in m.message and m.level == 3
        for _, m in log.messages("/events")
    )  # WARNING
    assert reconstruct_scoreboard(res.path)["breaches"]["evader"] == 1


def test_known_values_round_trip_exactly(tmp_path: Path) -> None:
    path = tmp_path / "k.mcap"
    q = np.array([0.9238795325, 0.0, 0.0, 0.3826834324])  # 45 deg yaw
    with RunRecorder(path, wall_epoch_ns=EPOCH_NS) as rec:
        rec.vehicle_truth(
            1.25, "uav0", [1.0, -2.0, -3.5], [0.5, 0.0, -1.0], q, [0.1, 0.2, 0.3]
        )
        rec.setpoint(
            1.25, "uav0", "velocity", velocity_ned_mps=(1.0, 2.0, 3.0), yaw_rad=0.5
        )
        rec.volume(0.0, EngagementVolume((-10.0, -10.0, -12.0), (10.0, 10.0, -2.0)))
    msgs = {(topic, t): m for topic, _, t, m in _decoded(path)}
    t_ns = EPOCH_NS + 1_250_000_000
    pose = msgs[("/uav0/pose", t_ns)]
    assert (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z) == (
        1.0,
        -2.0,
        -3.5,
    )
    o = pose.pose.orientation
    assert (o.w, o.x, o.y, o.z) == tuple(q)
    state = msgs[("/uav0/state", t_ns)]
    assert state.speed_mps == pytest.approx(math.hypot(0.5, 1.0))
    assert state.yaw_rad == pytest.approx(math.pi / 4)
    assert state.yaw_rate_radps == 0.3 and state.source == "truth"
    sp = msgs[("/uav0/setpoint", t_ns)]
    assert (sp.velocity_north_mps, sp.velocity_east_mps, sp.velocity_down_mps) == (
        1.0,
        2.0,
        3.0,
    )
    assert math.isnan(sp.position_north_m) and math.isnan(
        sp.thrust_normalised
    )  # not commanded -> NaN
    cube = msgs[("/game/arena", EPOCH_NS)].entities[0].cubes[0]
    assert (cube.size.x, cube.size.y, cube.size.z) == (20.0, 20.0, 10.0)
    assert cube.pose.position.z == -7.0
    tf = msgs[("/tf", t_ns)].transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("ned", "uav0")


@settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    t_s=st.floats(0.0, 1e5, allow_nan=False),
    p=st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=3, max_size=3),
    v=st.lists(st.floats(-100, 100, allow_nan=False), min_size=3, max_size=3),
)
def test_truth_round_trips_through_the_salvage_reader(
    tmp_path: Path, t_s: float, p: list, v: list
) -> None:
    path = tmp_path / "h.mcap"
    with RunRecorder(path, wall_epoch_ns=EPOCH_NS) as rec:
        rec.vehicle_truth(t_s, "uav0", p, v, [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    log = FlightLog(path)
    ((t, state),) = log.messages("/uav0/state")
    assert t == pytest.approx(t_s, abs=1e-9 + 1e-12 * t_s)
    assert [state.north_m, state.east_m, state.down_m] == p
    assert [state.vn_mps, state.ve_mps, state.vd_mps] == v


def test_bad_input_is_rejected_naming_the_parameter(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "bad.mcap")
    with pytest.raises(RecorderError, match="vehicle"):
        rec.vehicle_truth(0.0, "uav/0", [0, 0, 0], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0])
    with pytest.raises(RecorderError, match="reserved"):
        rec.vehicle_status(0.0, "game", "HOLD", False, False, True)
    with pytest.raises(RecorderError, match="vehicle"):
        rec.event(0.0, "x") or rec.breach(0.0, ["not", "a", "name"], 1.0, "x")  # type: ignore[arg-type]
    with pytest.raises(RecorderError, match="position_ned_m"):
        rec.vehicle_truth(0.0, "uav0", [0, 0], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0])
    with pytest.raises(RecorderError, match="attitude_q_wxyz"):
        rec.vehicle_telemetry(0.0, "uav0", [0, 0, 0], [0, 0, 0], [1, 0, 0])
    with pytest.raises(RecorderError, match="t_s"):
        rec.event(float("nan"), "x")
    with pytest.raises(RecorderError, match="level"):
        rec.event(0.0, "x", level="loud")
    with pytest.raises(RecorderError, match="chunk_size_bytes"):
        RunRecorder(tmp_path / "c.mcap", chunk_size_bytes=10)
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(RecorderError, match="closed"):
        rec.event(0.0, "late")
    assert check_log(tmp_path / "bad.mcap").intact


def test_keyboard_interrupt_leaves_a_closed_log(tmp_path: Path) -> None:
    path = tmp_path / "ki.mcap"
    with pytest.raises(KeyboardInterrupt), RunRecorder(path) as rec:
        rec.vehicle_status(2.0, "uav0", "OFFBOARD", True, True, True)
        raise KeyboardInterrupt
    report = check_log(path)
    assert report.intact
    texts = [m.message for _, m in FlightLog(path).messages("/events")]
    assert texts[-1] == "run ended abnormally: interrupted"
    assert "uav0: mode - -> OFFBOARD, armed, in air, connected" in texts


def _truth(k: int, down_m: float = -5.0) -> TruthSampled:
    state = TruthState(k * 0.02, np.array([float(k), 0.0, down_m]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    return TruthSampled("uav0", state)


def test_sink_writes_its_queued_events_in_order_when_the_run_goes_idle_and_at_close(tmp_path: Path) -> None:
    path = tmp_path / "q.mcap"
    sink = McapSink(path)
    written = sink.recorder.message_count
    for k in range(3):
        sink.on_truth(_truth(k))
    sink.on_text(TextLogged(0.05, "after three samples"))
    assert sink.recorder.message_count == written  # queued, not yet serialised
    sink.idle()
    assert sink.recorder.message_count == written + 3 * 3 + 1
    sink.on_truth(_truth(3))
    sink.close()
    log = FlightLog(path)
    assert [m.north_m for _, m in log.messages("/uav0/state")] == [0.0, 1.0, 2.0, 3.0]
    assert [m.message for _, m in log.messages("/events")] == ["after three samples"]
    assert check_log(path).intact


def test_sink_bounds_its_queue(tmp_path: Path) -> None:
    sink = McapSink(tmp_path / "b.mcap")
    for k in range(McapSink.max_pending + 10):
        sink.on_truth(_truth(k))
    assert sink.recorder.message_count >= 3 * McapSink.max_pending  # written without waiting for idle
    sink.close()
    assert len(FlightLog(tmp_path / "b.mcap").messages("/uav0/pose")) == McapSink.max_pending + 10


def test_a_bad_queued_event_is_named_and_the_log_keeps_everything_before_it(tmp_path: Path) -> None:
    path = tmp_path / "bad_q.mcap"
    sink = McapSink(path)
    sink.on_truth(_truth(0))
    sink.on_telemetry(TelemetrySampled("uav0", ObservedState(0.02, np.zeros(2), np.zeros(3), np.array([1.0, 0, 0, 0]))))
    with pytest.raises(RecorderError, match="position_ned_m"):
        sink.close()
    assert sink.closed
    assert check_log(path).intact
    assert len(FlightLog(path).messages("/uav0/state")) == 1


def test_queued_events_are_written_at_interpreter_exit(tmp_path: Path) -> None:
    path = tmp_path / "exit.mcap"
    script = textwrap.dedent(
        f"""
        import numpy as np
        from sitl_peg.orchestrator.fleet import TruthState
        from sitl_peg.orchestrator.sinks import TruthSampled
        from sitl_peg.recorder.sink import McapSink
        sink = McapSink({str(path)!r})
        for k in range(5):
            sink.on_truth(TruthSampled("uav0", TruthState(k * 0.02, np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))))
        """
    )
    subprocess.run([sys.executable, "-c", script], check=True, timeout=60)
    assert check_log(path).intact
    assert len(FlightLog(path).messages("/uav0/state")) == 5


def test_status_changes_become_events(tmp_path: Path) -> None:
    path = tmp_path / "st.mcap"
    with RunRecorder(path) as rec:
        for t in (0.0, 0.1, 0.2):
            rec.vehicle_status(
                t, "uav0", "HOLD", True, True, True
            )  # repeated: recorded once
        rec.vehicle_status(1.0, "uav0", "OFFBOARD", True, True, True)
        rec.vehicle_status(5.0, "uav0", "OFFBOARD", True, True, False)
    log = FlightLog(path)
    assert len(log.messages("/uav0/status")) == 3
    events = [(round(t, 3), m.level, m.message) for t, m in log.messages("/events")]
    assert (1.0, 2, "uav0: mode HOLD -> OFFBOARD") in events
    assert (5.0, 3, "uav0: connection lost") in events


def test_guidance_fallbacks_and_violated_plans_become_events_on_change(tmp_path: Path) -> None:
    from sitl_peg.guidance.base import GuidanceDecision, Plan, SolverStats

    plan = Plan(0.0, 0.1, np.zeros((3, 3)), np.zeros((3, 3)), np.tile([0.0, 0.0, -9.8], (2, 1)))

    def decision(status: str, fallback: str | None = None) -> GuidanceDecision:
        return GuidanceDecision(
            np.zeros(3), np.array([1.0, 0, 0, 0]), 0.5, plan, SolverStats(status=status, fallback=fallback)
        )

    path = tmp_path / "g.mcap"
    with RunRecorder(path) as rec:
        rec.guidance(0.0, "uav0", decision("solved"))
        rec.guidance(0.1, "uav0", decision("volume_violated"))
        rec.guidance(0.2, "uav0", decision("volume_violated"))  # unchanged: no second event
        rec.guidance(0.3, "uav0", decision("fallback:solver_failed", "braking"))
        rec.guidance(0.4, "uav0", decision("solved"))
    texts = [(round(t, 3), m.message) for t, m in FlightLog(path).messages("/events")]
    guidance = [x for x in texts if "guidance" in x[1]]
    assert [t for t, _ in guidance] == [0.1, 0.3, 0.4]
    assert "volume_violated" in guidance[0][1] and "braking" in guidance[1][1] and "back to solved" in guidance[2][1]


def test_run_info_reproduces_the_run(tmp_path: Path) -> None:
    path = tmp_path / "ri.mcap"
    rules = ScoringRules(time_points_per_game=7)
    with RunRecorder(path, wall_epoch_ns=EPOCH_NS) as rec:
        rec.write_run_info(
            mission_name="m",
            mission_toml="[mission]\nname='m'\n",
            airframes={"p": "mass_kg = 2.0\n"},
            seed=42,
            speed_factor=3.0,
            software_versions={"mavsdk": "4.1.0"},
            command_line=["sitl-peg", "run", "m.toml"],
            scoring_rules=rules,
        )
        rec.close({"winner": "evader"})
    log = FlightLog(path)
    info = log.run_info
    assert (
        info["seed"] == "42"
        and float(info["speed_factor"]) == 3.0
        and int(info["wall_epoch_ns"]) == EPOCH_NS
    )
    assert ScoringRules(**json.loads(info["scoring_rules"])) == rules
    assert log.scan.attachments["mission.toml"] == b"[mission]\nname='m'\n"
    assert log.scan.attachments["airframes/p.toml"] == b"mass_kg = 2.0\n"
    assert log.result == {"winner": "evader"}
    out = tmp_path / "extracted"
    assert log_main(["extract", str(path), str(out)]) == 0
    assert (out / "mission.toml").read_text() == "[mission]\nname='m'\n"
    assert (out / "airframes" / "p.toml").read_text() == "mass_kg = 2.0\n"
    extracted = json.loads((out / "run_info.json").read_text())
    assert extracted["seed"] == "42" and extracted["command_line"] == [
        "sitl-peg",
        "run",
        "m.toml",
    ]
    assert ScoringRules(**extracted["scoring_rules"]) == rules


def _chunk_offsets(path: Path) -> list[tuple[int, int]]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return [(c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes]


def test_truncated_log_is_reported_and_recovered(match_2v1, tmp_path: Path) -> None:
    chunks = _chunk_offsets(match_2v1.path)
    assert len(chunks) >= 4
    start, length = chunks[len(chunks) // 2]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(match_2v1.path.read_bytes()[: start + length // 2])  # mid-chunk
    with open(cut, "rb") as f, pytest.raises((McapError, struct.error, ValueError)):
        list(make_reader(f).iter_messages())  # the standard seeking reader gives up
    report = check_log(cut)
    assert not report.intact and not report.footer and report.truncated_at == start
    assert report.messages > 0 and report.time_span_s[1] < 12.0
    out = tmp_path / "recovered.mcap"
    assert log_main(["check", str(cut), "--recover", str(out)]) == 1
    recovered = _decoded(out)  # a closed, indexed file again
    assert len(recovered) == report.messages
    assert check_log(out).intact
    # statistics still work on what is left
    assert summarize_log(cut)["vehicles"]["evader"]["truth_samples"] > 0


def test_corrupt_chunk_is_skipped_not_fatal(match_2v1, tmp_path: Path) -> None:
    data = bytearray(match_2v1.path.read_bytes())
    start, length = _chunk_offsets(match_2v1.path)[1]
    for i in range(start + length - 200, start + length - 100):
        data[i] ^= 0xFF
    bad = tmp_path / "crc.mcap"
    bad.write_bytes(bytes(data))
    report = check_log(bad)
    assert (
        len(report.chunks_bad) == 1
        and report.chunks_ok == len(_chunk_offsets(match_2v1.path)) - 1
    )
    assert not report.intact and report.footer
    assert log_main(["check", str(bad)]) == 1


def test_not_an_mcap_file_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    p = tmp_path / "x.mcap"
    p.write_text("hello")
    with pytest.raises(LogReadError, match="not an MCAP file"):
        scan(p)
    assert log_main(["summary", str(p)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    assert log_main(["check", str(tmp_path / "missing.mcap")]) == 2


def test_log_cli_check_and_summary(match_2v1, capsys: pytest.CaptureFixture) -> None:
    assert log_main(["check", str(match_2v1.path)]) == 0
    out = capsys.readouterr().out
    assert "OK" in out and "/evader/pose" in out and "50.0" in out
    assert log_main(["summary", str(match_2v1.path)]) == 0
    out = capsys.readouterr().out
    board = match_2v1.snapshot
    assert f"sets P {board['sets']['pursuer']} - E {board['sets']['evader']}" in out
    for v in ("pursuer_0", "pursuer_1", "evader"):
        assert v in out
    s = summarize_log(match_2v1.path)
    assert (
        2.0 < s["vehicles"]["pursuer_0"]["solve_ms_p50"] < 20.0
    )  # the synthetic solver's log-normal (6 ms)
    assert s["vehicles"]["pursuer_0"]["min_distance_m"] >= 0.0


def test_committed_proto_matches_the_runtime_schema() -> None:
    committed = Path(S.__file__).with_name("sitl_peg.proto").read_text()
    assert committed == S.proto_source()


_KILL_CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from sitl_peg.recorder import RunRecorder
    rec = RunRecorder(Path(sys.argv[1]))
    t0 = time.monotonic()
    k = 0
    while True:
        t = k * 0.02
        for v in ("p0", "p1", "e"):
            rec.vehicle_truth(t, v, [t, 0.0, -5.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
            rec.setpoint(t, v, "velocity", velocity_ned_mps=[1.0, 0.0, 0.0])
        print(f"{t:.2f}", flush=True)
        k += 1
        time.sleep(max(0.0, t0 + k * 0.02 - time.monotonic()))
    """
)


@pytest.mark.slow
def test_sigkill_loses_at_most_about_a_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILL_CHILD, str(path)],
        stdout=subprocess.PIPE,
        text=True,
    )
    last = 0.0
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            last = float(line)
            if last >= 4.0:
                break
        proc.kill()
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    report = check_log(path)
    assert not report.footer and report.messages > 0
    _, last_logged = report.time_span_s
    # chunks close after 1 s of wall time; allow one tick and scheduling slack on a loaded machine
    assert last - last_logged <= 1.3, (last, last_logged)


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("small") / "small.mcap"
    # many small chunks, closed by size alone (not by wall-clock age), so the bytes do not depend on machine load
    with RunRecorder(path, chunk_size_bytes=4096, max_chunk_age_s=1e9) as rec:
        for k in range(300):
            rec.vehicle_truth(
                k * 0.02,
                "uav0",
                [k * 0.1, 0.0, -5.0],
                [5.0, 0.0, 0.0],
                [1, 0, 0, 0],
                [0, 0, 0],
            )
        rec.close({"ok": True})
    return path


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(frac=st.floats(0.0, 1.0))
def test_salvage_of_any_truncation_is_a_time_prefix(
    small_log: Path, tmp_path: Path, frac: float
) -> None:
    """Cut anywhere: the reader never crashes, and what it returns is exactly the first messages of the run."""
    data = small_log.read_bytes()
    cut = tmp_path / "t.mcap"
    cut.write_bytes(data[: max(8, int(len(data) * frac))])
    s = scan(cut)
    times = [m.log_time_ns for m in s.messages]
    assert times == sorted(times)
    n_state = sum(1 for m in s.messages if s.topic(m.channel_id) == "/uav0/state")
    assert n_state <= 300
    if n_state:
        xs = [m.north_m for _, m in FlightLog(cut).messages("/uav0/state")]
        assert xs == pytest.approx([k * 0.1 for k in range(n_state)])
    if frac < 0.999:
        assert not s.intact


def test_a_damaged_result_record_leaves_the_rest_of_the_log_readable(small_log: Path, tmp_path: Path) -> None:
    data = small_log.read_bytes()
    text = b'{"ok": true}'  # the result's JSON, stored as text in its metadata record
    assert data.count(text) >= 1
    bad = tmp_path / "r.mcap"
    bad.write_bytes(data.replace(text, b'{"ok"\x00 true}'))
    log = FlightLog(bad)
    assert log.result is None and log.undecodable == {"metadata:result": 1}
    assert len(log.messages("/uav0/state")) == 300
    summary = summarize_log(bad)
    assert summary["result"] is None and summary["off_schedule"] is None


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(pos=st.integers(8, 10**9), junk=st.binary(min_size=1, max_size=64))
def test_corruption_anywhere_never_crashes_the_reader(
    small_log: Path, tmp_path: Path, pos: int, junk: bytes
) -> None:
    data = bytearray(small_log.read_bytes())
    i = pos % (len(data) - 8) + 8
    data[i : i + len(junk)] = junk
    bad = tmp_path / "c.mcap"
    bad.write_bytes(bytes(data))
    report = check_log(bad)  # must not raise
    log = FlightLog(
        bad
    )  # decoding skips (and counts) damaged messages instead of raising
    for topic in log.topics():
        log.messages(topic)
    try:
        summarize_log(bad)
    except LogReadError:
        pass  # nothing readable left: a clear error, never a crash
    assert (
        report.messages <= 3 * 300 + 1
    )  # /tf, pose, state per sample + the static world->ned transform
    for t in report.topics:
        assert t.messages >= 1


def test_extract_refuses_attachment_names_escaping_the_directory(
    tmp_path: Path,
) -> None:
    from mcap.writer import Writer

    evil = tmp_path / "evil.mcap"
    with open(evil, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_attachment(0, 0, "../../escaped.txt", "text/plain", b"x")
        w.finish()
    assert log_main(["extract", str(evil), str(tmp_path / "out")]) == 2
    assert not (tmp_path / "escaped.txt").exists()


@pytest.mark.parametrize("kind", ["empty", "magic_only", "header_only", "concatenated", "truncated"])
def test_every_log_command_gives_a_non_zero_exit_and_a_message_on_a_bad_log(tmp_path, match_2v1, capsys, kind):
    """Empty or unreadable: exit 2 everywhere; damaged (truncated, a log with another appended): exit 1 after doing
    what the readable part allows, with the reason on stderr. Never a traceback, never exit 0."""
    from sitl_peg.replay.cli import main as replay_main

    good = match_2v1.path.read_bytes()
    data = {
        "empty": b"",
        "magic_only": good[:8],
        "header_only": good[:60],
        "concatenated": good + good,
        "truncated": good[: len(good) // 2],
    }[kind]
    bad = tmp_path / f"{kind}.mcap"
    bad.write_bytes(data)
    expect = 1 if kind in ("concatenated", "truncated") else 2
    for argv in (["check", str(bad)], ["summary", str(bad)], ["extract", str(bad), str(tmp_path / "x")]):
        capsys.readouterr()
        rc = log_main(argv)
        err = capsys.readouterr().err
        assert rc == (1 if argv[0] == "check" and expect == 2 and kind != "empty" else expect), (argv, rc, err)
        if argv[0] != "check":
            assert str(bad) in err and "Traceback" not in err
    capsys.readouterr()
    assert replay_main([str(bad), "--save", str(tmp_path / "x.rrd")]) == expect
    assert str(bad) in capsys.readouterr().err
    if kind == "concatenated":
        assert "after the end of the log" in check_log(bad).to_text()
