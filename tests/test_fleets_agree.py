"""The two fleets fly the same match: the in-process fleet and the SITL fleet in lockstep (vehicle processes,
MAVSDK in the loop) from the same mission and seeds, and a lockstep SITL match does not depend on machine load.

Stated tolerances between the fleets (the SITL fleet's guidance sees float32 MAVLink telemetry, and its set-up
takes a different amount of sim time): the same winner and sets, time-points per side within 2, closest approach
within 0.5 m. Two SITL lockstep runs of one seed are the same match: equal scoreboards and the same closest
approach to 1e-9 m, at any speed factor and beside a CPU hog (every grant waits for the setpoint MAVSDK was
handed, every tick for the telemetry of its instant, and set-up starts at one fixed sim time).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import time
from pathlib import Path

import pytest

from sitl_peg.mission import MISSIONS_DIR, load_mission
from sitl_peg.orchestrator import run_match
from sitl_peg.recorder.summary import summarize_log

pytestmark = pytest.mark.slow

QUICK = MISSIONS_DIR / "quick_one_vs_one.toml"
POINTS_TOLERANCE = 2
CLOSEST_TOLERANCE_M = 0.5
SITL_REPEAT_TOLERANCE_M = 1e-9


def _fly(tmp_path: Path, fleet: str, seed: int, speed_factor: float = math.inf) -> dict:
    mission = load_mission(QUICK).with_overrides(seed=seed)
    r = run_match(mission, fleet=fleet, speed_factor=speed_factor, quiet=True, log_dir=tmp_path, handle_signals=False)
    assert not r.aborted, r.end_reason
    assert r.clock == "lockstep" and r.judge == "truth" and not r.off_schedule
    closest = summarize_log(r.log_path)["vehicles"]["pursuer"]["min_distance_m"]
    if fleet == "sitl":  # every grant found the setpoint it named (MAVSDK's wire values reproduced exactly)
        logs = sorted(r.log_path.parent.glob(r.log_path.stem + "_*.vehicle.log"))
        assert len(logs) == len(mission.vehicles), logs
        for log in logs:
            exit_line = json.loads(log.read_text().strip().splitlines()[-1])
            assert exit_line["event"] == "exit" and exit_line["rejects"]["setpoint_waits_timed_out"] == 0, log
    return {"winner": r.winner, "sets": r.scoreboard["sets"], "points": r.scoreboard["time_points_total"],
            "closest_m": closest}  # fmt: skip


def _agree(a: dict, b: dict, closest_tol_m: float, points_tol: int = POINTS_TOLERANCE) -> None:
    assert a["winner"] == b["winner"] and a["sets"] == b["sets"]
    for side in ("pursuer", "evader"):
        assert abs(a["points"][side] - b["points"][side]) <= points_tol, (a, b)
    assert abs(a["closest_m"] - b["closest_m"]) <= closest_tol_m, (a, b)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_direct_and_sitl_lockstep_fleets_give_the_same_match(tmp_path, seed):
    _agree(_fly(tmp_path, "direct", seed), _fly(tmp_path, "sitl", seed), CLOSEST_TOLERANCE_M)


def _spin(stop_at: float) -> None:
    x = 0
    while time.monotonic() < stop_at:
        x += 1


def test_a_sitl_lockstep_match_is_the_same_at_any_speed_factor_and_beside_a_cpu_hog(tmp_path):
    quiet = _fly(tmp_path, "sitl", 1, math.inf)
    paced = _fly(tmp_path, "sitl", 1, 3.0)
    _agree(quiet, paced, SITL_REPEAT_TOLERANCE_M, points_tol=0)
    # two processes spinning on the two cores for at most two minutes while the match flies
    hogs = [multiprocessing.Process(target=_spin, args=(time.monotonic() + 120.0,), daemon=True) for _ in range(2)]
    for h in hogs:
        h.start()
    try:
        loaded = _fly(tmp_path, "sitl", 1, math.inf)
    finally:
        for h in hogs:
            h.terminate()
            h.join(timeout=5)
    _agree(quiet, loaded, SITL_REPEAT_TOLERANCE_M, points_tol=0)
