"""Live view: the batched stream carries the same entities and samples as the offline conversion."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from test_replay import (  # tests/ is on sys.path (rootdir-less prepend import)
    _entities,
    _verify,
)

from sitl_peg.orchestrator.fleet import TruthState
from sitl_peg.orchestrator.sinks import FanoutSink, NullSink, TextLogged, TruthSampled
from sitl_peg.recorder.sink import McapSink
from sitl_peg.recorder.synthetic import run_synthetic_match
from sitl_peg.replay.convert import convert_log
from sitl_peg.replay.live import RerunLiveSink, RerunLiveView


def test_live_stream_matches_the_replay_layout(tmp_path: Path) -> None:
    live_rrd = tmp_path / "live.rrd"
    stream = rr.RecordingStream("sitl_peg_test_live")
    stream.save(live_rrd)
    view = RerunLiveView(
        ["pursuer_0", "pursuer_1", "evader"],
        ["pursuer_0", "pursuer_1"],
        sink=stream,
        batch_period_s=0.05,
    )
    mcap = tmp_path / "run.mcap"
    run_synthetic_match(
        mcap, pursuers=2, duration_s=8.0, seed=11, breach_at_s=3.0, sinks=(RerunLiveSink(view),)
    )
    assert view.closed  # the run's end closed the live view too
    _verify(live_rrd)
    replay = convert_log(mcap, tmp_path / "replay.rrd").rrd_path
    live_arche, live_rows, _ = _entities(live_rrd)
    replay_arche, replay_rows, _ = _entities(replay)
    drawn = {e for e in replay_arche if e.startswith(("/world", "/plots", "/events"))}
    assert drawn and drawn <= set(live_arche)
    for e in drawn:
        assert replay_arche[e] <= live_arche[e], e
    for e in (
        "/world/vehicles/evader",
        "/world/predictions/pursuer_1",
        "/plots/solver/pursuer_0",
        "/plots/distance/pursuer_1",
        "/world/breaches",
    ):
        assert live_rows[e] == replay_rows[e], (e, live_rows[e], replay_rows[e])
    # same text events (the log's and the live view's lines come from the same narration)
    assert live_rows["/events"] == replay_rows["/events"]


def test_live_view_rejects_bad_configuration() -> None:
    with pytest.raises(ValueError, match="pursuers"):
        RerunLiveView(["a"], ["b"], sink=rr.RecordingStream("x"))
    with pytest.raises(ValueError, match="sink"):
        RerunLiveView(["a"], [], sink="somewhere")


def test_failing_live_view_does_not_stop_the_recording(tmp_path: Path) -> None:
    class Broken(NullSink):
        def on_truth(self, e: TruthSampled) -> None:
            raise ConnectionError("viewer went away")

    path = tmp_path / "r.mcap"
    sink = FanoutSink([McapSink(path), Broken()])
    for k in range(3):
        state = TruthState(k * 0.02, np.array([0, 0, -5.0]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
        sink.on_truth(TruthSampled("uav0", state))
    sink.on_text(TextLogged(0.1, "still recording"))
    sink.close()
    from sitl_peg.recorder.reader import FlightLog

    log = FlightLog(path)
    assert len(log.messages("/uav0/pose")) == 3
    assert [m.message for _, m in log.messages("/events")] == [
        "Broken stopped: ConnectionError: viewer went away",
        "still recording",
    ]
    assert sink.failed == {"Broken": "ConnectionError: viewer went away"}
