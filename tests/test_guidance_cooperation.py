"""Cooperative pursuit in the thesis hall (``missions/two_vs_one.toml``: two x500 pursuers with the 2 m keep-out of
thesis Problem 3 against one x500 evader, level-1 convex MPC): the capturer role (``capture_role_margin_m``).

With the keep-out alone, two pursuers near the evader push each other out of the 1 m capture radius (two vehicles
2 m apart can both be within 1 m of the evader only on opposite sides of it). With the role, the pursuer nearer
to the evader than every teammate by the margin plans without the keep-out and the others keep out of its
broadcast plan, so the separation between pursuers is still kept by one of each pair.
"""

from __future__ import annotations

import io
import itertools
import math
from typing import Any

import numpy as np
import pytest
from game_helpers import ONE_GAME

from sitl_peg.game.scoring import ScoreEventKind
from sitl_peg.guidance import LevelKGuidance, Plan, PointMassState, build_guidance
from sitl_peg.guidance.keepout import SEPARATION_TOLERANCE_M, plan_separation_m
from sitl_peg.guidance.problem import GRAVITY_NED_MPS2
from sitl_peg.mission import MISSIONS_DIR, load_mission
from sitl_peg.orchestrator import run_match
from sitl_peg.orchestrator.sinks import NullSink, RefereeUpdated, TruthSampled

MISSION = load_mission(MISSIONS_DIR / "two_vs_one.toml")
HALL = MISSION.volume


def _pursuer(name: str, **overrides: Any) -> LevelKGuidance:
    """The shipped pursuer at level 0 (the hovering evader predicted to hover: the geometry is the test's alone)."""
    v = MISSION.vehicle(name)
    params = {**v.guidance.params_dict(), "time_budget_s": 2.0, "level_k": 0, **overrides}
    g = build_guidance(v.guidance.kind, v.role, params, v.airframe, HALL, name=v.name,
                       opponent_airframes=[MISSION.vehicle("evader").airframe])  # fmt: skip
    assert isinstance(g, LevelKGuidance)
    return g


def _state(p: Any, v: Any = (0.0, 0.0, 0.0)) -> PointMassState:
    return PointMassState(np.array(p, dtype=float), np.array(v, dtype=float))


def _hover_plan(p: Any, n: int = 20) -> Plan:
    P = np.tile(np.array(p, dtype=float), (n + 1, 1))
    return Plan(0.0, 0.1, P, np.zeros((n + 1, 3)), np.tile(-GRAVITY_NED_MPS2, (n, 1)))


EVADER = _state([0.0, 0.0, -7.0])
#: pursuer_1 1.0 m from the evader, its teammate hovering beyond the evader, 1.38 m from it and 2.2 m from
#: pursuer_1: with the keep-out pursuer_1 can come no nearer to the evader than 2 - 1.38 = 0.62 m
NEAR, MATE = [-1.0, 0.0, -7.0], [1.0, 0.95, -7.0]


def _closest_planned_m(d: Any) -> float:
    return float(np.min(np.linalg.norm(d.plan.positions_ned_m - EVADER.position_ned_m, axis=1)))


def test_the_capturer_relaxes_the_keepout_and_closes_in() -> None:
    """With the keep-out alone pursuer_1 keeps 2 m from the teammate's plan and so 0.62 m or more from the evader;
    as the capturer (1.0 m from the evader against the teammate's 1.38 m, margin 0.3 m), without a keep-out of its
    own (``capturer_separation_m = 0``) or with the shipped 1.5 m, it plans nearer to the evader."""
    mate = _hover_plan(MATE)
    keep = _pursuer("pursuer_1", capture_role_margin_m=0.0).decide(0.0, _state(NEAR), [EVADER], [mate])
    shipped = _pursuer("pursuer_1")
    assert shipped.game.capture_role_margin_m == pytest.approx(0.3) and shipped.game.capturer_separation_m == pytest.approx(1.5)
    relaxed = shipped.decide(0.0, _state(NEAR), [EVADER], [mate])
    role = _pursuer("pursuer_1", capturer_separation_m=0.0).decide(0.0, _state(NEAR), [EVADER], [mate])
    sep_relaxed = plan_separation_m(relaxed.plan.positions_ned_m, mate.positions_ned_m[None], 1.5)
    sep_keep = plan_separation_m(keep.plan.positions_ned_m, mate.positions_ned_m[None], 2.0)
    sep_role = plan_separation_m(role.plan.positions_ned_m, mate.positions_ned_m[None], 2.0)
    assert sep_keep >= 2.0 - SEPARATION_TOLERANCE_M - 1e-6, sep_keep
    assert sep_role < 1.9 and keep.stats.keepout_iterations >= 1 and role.stats.keepout_iterations == 0
    # measured: the capturer plans to within 0.49 m of the evader in the 2 s horizon (1.76 m from the teammate), the
    # keep-out plan 0.70 m (exactly 2 m from the teammate)
    assert _closest_planned_m(role) < 0.55 < 0.62 < _closest_planned_m(keep)
    # the shipped capturer keeps 1.5 m from the teammate's plan (here it needs no keep-out iteration for that)
    assert sep_relaxed >= 1.5 - SEPARATION_TOLERANCE_M and _closest_planned_m(relaxed) < 0.55
    assert role.stats.fallback is None and keep.stats.fallback is None and relaxed.stats.fallback is None


@pytest.mark.parametrize(
    ("own_at", "mate_at"),
    [([-1.0, 0.0, -7.0], [0.9, 0.75, -7.0]), ([-1.5, 0.0, -7.0], [0.6, 0.3, -7.0])],
    ids=["within_the_margin", "nearer"],
)
def test_a_pursuer_that_is_not_the_capturer_keeps_out_of_it(own_at: list[float], mate_at: list[float]) -> None:
    """The teammate as near to the evader as pursuer_1 (1.17 m against 1.0 m: within the margin) or nearer (0.67 m
    against 1.5 m): pursuer_1 keeps the keep-out, so of two pursuers at most one drops it."""
    mate = _hover_plan(mate_at)
    d = _pursuer("pursuer_1", capture_role_margin_m=0.3).decide(0.0, _state(own_at), [EVADER], [mate])
    sep = plan_separation_m(d.plan.positions_ned_m, mate.positions_ned_m[None], 2.0)
    assert d.stats.keepout_iterations >= 1 and sep >= 2.0 - SEPARATION_TOLERANCE_M - 1e-6, sep


# ------------------------------------------------------------------ one game, in-process vehicles, lockstep
#: one game, with the campaign's guidance_time_budget_s: a guard only, so that a busy machine never cuts a decision short;
#: the evader solves every pursuer model each decision, as it did when the squeezes these games replay were found
GAME = {
    **ONE_GAME,
    **{f"vehicles[{i}].guidance.time_budget_s": 10.0 for i in range(3)},
    "vehicles[2].guidance.models_per_decision": 0,
}
#: the pursuers as before the capturer role: every one keeps the 2 m keep-out from every teammate
KEEPOUT_ONLY = {f"vehicles[{i}].guidance.capture_role_margin_m": 0.0 for i in range(2)}


class _Game(NullSink):
    """The pursuers' time-points of the first game and the least distance between the pursuers while it is played."""

    def __init__(self) -> None:
        self.points, self.playing, self.separation_m = 0, False, math.inf
        self.at: dict[str, np.ndarray] = {}

    def on_truth(self, e: TruthSampled) -> None:
        self.at[e.vehicle] = e.state.position_ned_m
        if self.playing:
            pursuers = [p for name, p in self.at.items() if name.startswith("pursuer")]
            for a, b in itertools.combinations(pursuers, 2):
                self.separation_m = min(self.separation_m, float(np.linalg.norm(a - b)))

    def on_referee(self, e: RefereeUpdated) -> None:
        self.playing = e.update.game_time_s is not None and not e.update.game_ended
        for ev in e.update.events:
            if ev.kind is ScoreEventKind.TIME_POINT and ev.side is not None and ev.side.value == "pursuer":
                self.points += 1


def _game(seed: int, **overrides: Any) -> _Game:
    m = load_mission(MISSIONS_DIR / "two_vs_one.toml").with_overrides(seed=seed, values={**GAME, **overrides})
    sink = _Game()
    r = run_match(m, fleet="direct", speed_factor=math.inf, quiet=True, output=io.StringIO(), record=False,
                  handle_signals=False, sinks=(sink,))  # fmt: skip
    assert not r.aborted and r.clock == "lockstep" and r.judge == "truth", r.end_reason
    assert sum(n for side, n in dict(r.scoreboard["breaches"]).items() if side != "evader") == 0
    return sink


def test_two_pursuers_with_the_capturer_role_hold_the_capture_where_the_keepout_pushed_them_out() -> None:
    """Seed 12 of the cooperation campaign's 2-vs-1: measured 88 time-points with the capturer role (pursuers at
    least 1.82 m apart), 5 with the keep-out alone (1.67 m)."""
    shipped = _game(12)
    assert shipped.points >= 70 and shipped.separation_m > 1.5, (shipped.points, shipped.separation_m)
    before = _game(12, **KEEPOUT_ONLY)
    assert before.points < 20, before.points


def test_the_reference_program_of_a_pursuer_with_teammates_has_the_keepout_shape() -> None:
    """What benchmarks divide a decision by: with a teammate's plan the reference is one keep-out program (it keeps
    the 2 m from the teammate, linearised at the constant-velocity path), without one the tracking program (it
    flies to the evader past the teammate)."""
    law = _pursuer("pursuer_1", capture_role_margin_m=0.0)
    mate = _hover_plan(MATE)
    free = law.reference_program(_state(NEAR), [EVADER])
    shaped = law.reference_program(_state(NEAR), [EVADER], 0.0, [mate])
    assert free.ok and shaped.ok
    sep_free = plan_separation_m(free.positions_ned_m, mate.positions_ned_m[None], 2.0)
    sep_shaped = plan_separation_m(shaped.positions_ned_m, mate.positions_ned_m[None], 2.0)
    assert sep_free < 1.9 and sep_shaped >= 2.0 - SEPARATION_TOLERANCE_M, (sep_free, sep_shaped)  # measured 1.76, 2.01


def test_the_keepout_headway_keeps_two_pursuers_apart_in_a_squeeze_at_a_wall() -> None:
    """Seed 6 of the cooperation campaign's 2-vs-1: without the headway the two pursuers, closing at 3-4 m/s near
    a wall, found no plan keeping the separation for several decisions and came within 0.38 m of each other
    (measured); with the shipped 0.15 s headway they stay 1.82 m apart (the game itself changes little: 9 and 11
    time-points)."""
    shipped = _game(6)
    assert shipped.separation_m > 1.5, shipped.separation_m
    without = _game(6, **{f"vehicles[{i}].guidance.keepout_headway_s": 0.0 for i in range(2)})
    assert without.separation_m < 1.0, without.separation_m


# ------------------------------------------------------------------ an evader facing several pursuers
def test_an_evader_facing_three_pursuers_solves_one_model_a_decision_and_carries_the_others() -> None:
    """``models_per_decision = 1``: after the first decision (every model solved, nothing to carry) each level-1
    decision solves one pursuer model, the longest-carried, and carries the other two: re-timed and
    re-propagated from where each pursuer is now, so every prediction starts at its pursuer's observed state."""
    m = load_mission(MISSIONS_DIR / "three_vs_one.toml")
    v = m.evader
    params = {**v.guidance.params_dict(), "time_budget_s": 2.0, "models_per_decision": 1}
    g = build_guidance(v.guidance.kind, v.role, params, v.airframe, m.volume, name=v.name,
                       opponent_airframes=[p.airframe for p in m.pursuers])  # fmt: skip
    assert isinstance(g, LevelKGuidance) and g.game.level_k == 1
    own = _state([0.0, 0.0, -7.0], [1.0, 0.0, 0.0])
    starts = ([-6.0, 3.0, -6.0], [5.0, -4.0, -8.0], [2.0, 6.0, -5.0])
    velocities = ([2.0, -1.0, 0.0], [-2.0, 1.5, 0.0], [0.0, -2.0, 0.5])

    def pursuers(t: float) -> list[PointMassState]:
        return [_state(np.array(p) + t * np.array(u), u) for p, u in zip(starts, velocities, strict=True)]

    first = g.decide(0.0, own, pursuers(0.0))
    assert first.stats.models_carried == 0 and first.stats.solves >= 4  # three models, the own plan's cold iterations
    solved_at: dict[int, list[float]] = {0: [], 1: [], 2: []}
    for k in range(1, 7):
        t = 0.1 * k
        now = pursuers(t)
        d = g.decide(t, _state(own.position_ned_m + t * own.velocity_ned_mps, own.velocity_ned_mps), now)
        assert d.stats.level_k == 1 and d.stats.fallback is None
        assert d.stats.models_carried == 2 and d.stats.solves == 2  # one model and the own plan
        for pred, p in zip(d.predicted_opponents, now, strict=True):
            np.testing.assert_allclose(pred.positions_ned_m[0], p.position_ned_m, atol=1e-9)
        for j in range(3):
            if g._memory.age_s(("pursuer", 1, j, 3), t) == 0.0:
                solved_at[j].append(round(t, 1))
    # round robin: each pursuer's model solved every third decision
    assert solved_at == {0: [0.1, 0.4], 1: [0.2, 0.5], 2: [0.3, 0.6]}
