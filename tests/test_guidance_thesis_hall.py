"""Regression tests in the thesis hall (``missions/one_vs_one_agile_evader.toml``: the thesis mission's NED box
[-10, -10, -12] .. [10, 10, -2] m, x500 pursuer, agile evader, the shipped guidance parameters), one group per defect
of the level-k law:

1. the level-1 pursuer's evader model fleeing towards a wall stays inside the hall's margin (it used to start from
   an unclamped hover rollout inside a hard +-3 m trust region and end 2 m beyond the wall);
2. each side models its opponent with the opponent's airframe (or explicit ``opponent_*`` limits);
4. the safety statuses judge the flown plan, after the thrust repair, and report keep-out and volume together;
5. the evader's hedge over the pursuer models of every level (an unhedged level-1 or level-2 evader runs past the
   pursuer);
and the structure of the speed-up (programs per decision, the models' size, the carried linearisation), which is
counted here and timed only in ``sitl-peg bench guidance``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from sitl_peg.guidance import (
    GuidanceConfigError,
    LevelKGuidance,
    Plan,
    PointMassState,
    build_guidance,
)
from sitl_peg.guidance.keepout import SEPARATION_TOLERANCE_M, plan_separation_m
from sitl_peg.guidance.levelk import VOLUME_SLACK_TOLERANCE_M
from sitl_peg.guidance.problem import GRAVITY_MPS2, GRAVITY_NED_MPS2
from sitl_peg.mission import load_mission, sample_initial_positions

MISSION = load_mission("missions/one_vs_one_agile_evader.toml")
HALL = MISSION.volume
MARGIN_M = 0.5  # the shipped MpcConfig.volume_margin_m
LO, HI = HALL.lower + MARGIN_M, HALL.upper - MARGIN_M


def _law(name: str, with_opponents: bool = True, **overrides: Any) -> LevelKGuidance:
    """The vehicle's shipped guidance built as the orchestrator builds it (``prepare``), with a generous time budget
    so that a loaded machine never cuts a level or an iteration short (the budget is a guard, not a tuning)."""
    v = MISSION.vehicle(name)
    opponents = [o.airframe for o in MISSION.vehicles if o.role is not v.role] if with_opponents else []
    params = {**v.guidance.params_dict(), "time_budget_s": 2.0, **overrides}
    g = build_guidance(v.guidance.kind, v.role, params, v.airframe, HALL, name=v.name, opponent_airframes=opponents)
    assert isinstance(g, LevelKGuidance)
    return g


def _state(p: Any, v: Any = (0.0, 0.0, 0.0)) -> PointMassState:
    return PointMassState(np.array(p, dtype=float), np.array(v, dtype=float))


def _margin_excess_m(points: np.ndarray) -> float:
    return float(max(0.0, np.max(LO - points), np.max(points - HI)))


# ------------------------------------------------------------------ 1. the evader model at the wall
WALL_RUNS = {
    # the reproduction: evader at y = 5 m flying at 5 m/s towards the east wall (y = 10)
    "east_wall": ([0.0, 5.0, -7.0], [0.0, 5.0, 0.0], 1, +1),
    "north_wall": ([5.0, 0.0, -7.0], [5.0, 0.0, 0.0], 0, +1),
    "ceiling": ([0.0, 0.0, -9.0], [0.0, 0.0, -3.5], 2, -1),
}


@pytest.mark.parametrize("iterations", [1, 3])
@pytest.mark.parametrize("run", sorted(WALL_RUNS))
def test_evader_model_fleeing_to_a_wall_stays_inside_the_margin(run: str, iterations: int) -> None:
    """Before: the model ended at y = 12.0 (2.5 m of wall slack) with one prediction iteration, 9.5 with three.
    Now it reaches the wall's margin and stays there, cold (first decision) and carried forward (the next ones)."""
    p_e, v_e, axis, sign = WALL_RUNS[run]
    g = _law("pursuer", prediction_iterations=iterations)
    own = _state([0.0, 0.0, -7.0])  # the pursuer hovering in the middle
    for k in range(4):
        e = _state(np.array(p_e) + 0.1 * k * np.array(v_e), v_e)
        d = g.decide(0.1 * k, own, [e])
        assert d.stats.level_k == 1 and d.stats.warm_started == (k > 0)
        pred = d.predicted_opponents[0].positions_ned_m
        # it flees to the wall ...
        wall = HI[axis] if sign > 0 else LO[axis]
        assert sign * (pred[-1, axis] - wall) > -1.0, pred[-1]
        # ... and not beyond its margin (at most the few centimetres the exact hold bulges between model steps)
        assert _margin_excess_m(pred[1:]) < 0.1, pred[:, axis].max()
        assert sign * (pred[-1, axis] - wall) <= 0.01


coords = st.tuples(st.floats(-7.5, 7.5), st.floats(-7.5, 7.5), st.floats(-9.5, -4.5))
speeds = st.tuples(st.floats(-6.0, 6.0), st.floats(-6.0, 6.0), st.floats(-1.5, 1.5))


#: the agile evader's horizontal braking (m/s^2) and the time to tilt its thrust from level to full braking at
#: PX4's 220 deg/s roll/pitch rate (s): what the premise "it can stop before the margin" is judged with
AGILE_BRAKING_MPS2 = 14.0
AGILE_TILT_TIME_S = 0.25


def _can_stop_before_the_margin(p: np.ndarray, v: np.ndarray) -> bool:
    """Whether a vehicle at p flying at v can stop before the hall's margin on both horizontal axes: the distance
    flown while its thrust tilts plus the braking distance, towards the wall it flies at."""
    for i in (0, 1):
        room = (HI[i] - p[i]) if v[i] > 0 else (p[i] - LO[i])
        if abs(v[i]) * AGILE_TILT_TIME_S + v[i] ** 2 / (2.0 * AGILE_BRAKING_MPS2) > room:
            return False
    return True


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(p_e=coords, v_e=speeds, p_p=coords, v_p=speeds)
def test_property_evader_models_stay_in_the_margin_when_they_can_stop(p_e, v_e, p_p, v_p) -> None:  # type: ignore[no-untyped-def]
    """An evader that can still stop before the margin at the last of three decisions (checked with the agile
    airframe's ~14 m/s^2 of braking and its thrust's tilt time): its model must not leave the margin by more than the
    between-step bulge of the model grid. (At 6 m/s flown straight at a wall from 2.5 m inside, three decisions
    later it is 0.8 m from the margin and cannot stop: the model then leaves the margin as the vehicle would.)"""
    assume(_can_stop_before_the_margin(np.array(p_e) + 0.2 * np.array(v_e), np.array(v_e)))
    g = _law("pursuer")
    own, ev = np.array(p_p), np.array(p_e)
    for k in range(3):
        d = g.decide(0.1 * k, _state(own + 0.1 * k * np.array(v_p), v_p), [_state(ev + 0.1 * k * np.array(v_e), v_e)])
        assert _margin_excess_m(d.predicted_opponents[0].positions_ned_m[1:]) < 0.15


# ------------------------------------------------------------------ 2. the opponent's limits
def test_opponent_limits_come_from_the_opponents_airframes() -> None:
    pursuer, evader = _law("pursuer"), _law("evader")
    x500, agile = MISSION.vehicle("pursuer").airframe, MISSION.vehicle("evader").airframe
    margin = pursuer.game.thrust_margin
    (opp,) = pursuer.opponent_limits
    assert opp.max_tilt_rad == pytest.approx(agile.max_tilt_rad) == pytest.approx(math.radians(55.0))
    assert opp.u_max_mps2 == pytest.approx(margin * agile.max_specific_thrust_mps2)
    assert opp.max_horizontal_speed_mps == pytest.approx(agile.max_horizontal_speed_mps)
    (opp,) = evader.opponent_limits
    assert opp.max_tilt_rad == pytest.approx(x500.max_tilt_rad) and opp.u_min_mps2 == pytest.approx(x500.min_specific_thrust_mps2)
    # without the mission's opponents, the law can only assume its own limits
    assert _law("pursuer", with_opponents=False).opponent_limits == (pursuer.limits,)


def test_orchestrator_prepare_gives_every_law_its_opponents_airframes() -> None:
    from sitl_peg.orchestrator.api import prepare

    _, laws = prepare(MISSION)
    assert laws["pursuer"].opponent_limits[0].max_tilt_rad == pytest.approx(math.radians(55.0))  # type: ignore[attr-defined]
    assert laws["evader"].opponent_limits[0].max_tilt_rad == pytest.approx(math.radians(45.0))  # type: ignore[attr-defined]


def _max_lateral_accel_mps2(plan: Plan) -> float:
    a = plan.specific_thrust_ned_mps2 + GRAVITY_NED_MPS2
    return float(np.max(np.linalg.norm(a[:, :2], axis=1)))


def test_pursuer_models_the_evader_with_the_evader_lateral_acceleration() -> None:
    """The x500 can hold altitude with g tan(45 deg) = 9.8 m/s^2 laterally, the agile evader with g tan(55 deg) =
    14.0: a pursuer closing in fast on a hovering evader must model the evader's escape with the latter."""
    own, ev = _state([-3.0, 0.0, -7.0], [8.0, 0.0, 0.0]), _state([0.0, 0.0, -7.0])
    mission_law = _law("pursuer")
    pred = mission_law.decide(0.0, own, [ev]).predicted_opponents[0]
    assert _max_lateral_accel_mps2(pred) > GRAVITY_MPS2 * math.tan(math.radians(45.0)) + 1.0
    own_limits_law = _law("pursuer", with_opponents=False)  # the old behaviour, as a control
    pred = own_limits_law.decide(0.0, own, [ev]).predicted_opponents[0]
    assert _max_lateral_accel_mps2(pred) < own_limits_law.limits.u_max_mps2 * math.sin(own_limits_law.limits.max_tilt_rad) + 1e-6


def test_explicit_opponent_limits_override_and_are_named() -> None:
    g = _law("pursuer", opponent_max_tilt_rad=0.5, opponent_max_horizontal_speed_mps=6.0)
    assert g.opponent_limits[0].max_tilt_rad == 0.5 and g.opponent_limits[0].max_horizontal_speed_mps == 6.0
    g = _law("pursuer", with_opponents=False, opponent_max_tilt_rad=0.9)  # on top of its own limits
    assert g.opponent_limits[0].max_tilt_rad == 0.9 and g.opponent_limits[0].u_max_mps2 == g.limits.u_max_mps2
    with pytest.raises(GuidanceConfigError, match="opponent_max_tilt_rad"):
        _law("pursuer", opponent_max_tilt_rad=2.0)
    with pytest.raises(GuidanceConfigError, match="opponent_tilt"):
        _law("pursuer", opponent_tilt=0.5)


# ------------------------------------------------------------------ 4. statuses judge the flown plan
def _mate_plan(position: Any, t0_s: float, n: int = 20) -> Plan:
    P = np.tile(np.array(position, float), (n + 1, 1))
    return Plan(t0_s, 0.1, P, np.zeros((n + 1, 3)), np.tile(-GRAVITY_NED_MPS2, (n, 1)))


def _check_flags_describe_the_flown_plan(g: LevelKGuidance, d: Any, mates: list[Plan]) -> None:
    volume_bad = _margin_excess_m(d.plan.positions_ned_m[1:]) > VOLUME_SLACK_TOLERANCE_M
    assert d.stats.volume_violated == volume_bad
    keepout_bad = False
    if mates:
        times = d.plan.t0_s + d.plan.dt_s * np.arange(d.plan.horizon_steps + 1)
        others = np.array([[m.sample(t)[0] for t in times] for m in mates])
        sep = plan_separation_m(d.plan.positions_ned_m, others, g.game.keepout_separation_m)
        keepout_bad = sep < g.game.keepout_separation_m - SEPARATION_TOLERANCE_M
    assert d.stats.keepout_violated == keepout_bad
    expected = {(True, True): "keepout_and_volume_violated", (True, False): "keepout_violated", (False, True): "volume_violated"}
    if keepout_bad or volume_bad:
        assert d.stats.status == expected[(keepout_bad, volume_bad)]
    else:
        assert not d.stats.status.endswith("_violated")


def test_a_plan_the_thrust_repair_pushes_out_of_the_margin_is_flagged() -> None:
    """The solver's plan keeps inside the margin (no volume slack) but its thrust relaxation is not tight; the
    repair stretches the short inputs to u_min and the re-propagated, flown plan leaves the margin by ~2 cm. Before,
    the status was judged on the solver's plan and read "solved". The state was found with thesis eq. 3.3 alone (no
    velocity term): the case needs that cost."""
    g = _law("pursuer", level_k=0, velocity_weight=0.0)
    own, ev = _state([0.48, -6.26, -6.0], [-4.41, 6.39, -2.21]), _state([-9.1, 5.88, -6.36])
    x0 = np.concatenate([own.position_ned_m, own.velocity_ned_mps])
    solver_plan = g._own_pursuer.reference_template.solve(x0, g._last_u, reference_ned_m=g._cv_plan(0.0, ev).positions_ned_m[1:])  # type: ignore[union-attr]
    d = g.decide(0.0, own, [ev])
    # the premise: a solver plan inside the margin, and a repair that moves the flown plan out of it
    assert solver_plan.ok and solver_plan.max_volume_slack_m < VOLUME_SLACK_TOLERANCE_M
    assert d.stats.thrust_repair_mps2 > 1e-3
    assert _margin_excess_m(d.plan.positions_ned_m[1:]) > VOLUME_SLACK_TOLERANCE_M
    assert d.stats.status == "volume_violated" and d.stats.volume_violated and d.stats.fallback is None
    _check_flags_describe_the_flown_plan(g, d, [])


def test_keepout_and_volume_failing_together_are_both_reported() -> None:
    """Climbing fast just under the ceiling (no plan stays inside its margin) with a teammate hovering 0.8 m away
    (no plan gets 2 m away in time): both are broken, and both are reported."""
    g = _law("pursuer", keepout_separation_m=2.0, level_k=0)
    mate = _mate_plan([0.8, 0.0, -11.6], t0_s=0.0)
    d = g.decide(0.0, _state([0.0, 0.0, -11.6], [0.0, 0.0, -2.5]), [_state([5.0, 0.0, -8.0])], [mate])
    assert d.stats.status == "keepout_and_volume_violated", d.stats
    assert d.stats.keepout_violated and d.stats.volume_violated
    _check_flags_describe_the_flown_plan(g, d, [mate])


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(own_p=coords, own_v=speeds, opp_p=coords, opp_v=speeds, mate=coords, climb=st.floats(0.0, 3.0))
def test_property_safety_flags_describe_the_flown_plan(own_p, own_v, opp_p, opp_v, mate, climb) -> None:  # type: ignore[no-untyped-def]
    g = _law("pursuer", keepout_separation_m=2.0)
    own_v = (own_v[0], own_v[1], -climb)
    mates = [_mate_plan(mate, t0_s=-0.05)]
    d = g.decide(0.0, _state(own_p, own_v), [_state(opp_p, opp_v)], mates)
    assert d.stats.fallback in (None, "keepout_least_violating")
    _check_flags_describe_the_flown_plan(g, d, mates)


# ------------------------------------------------------------------ 5. the evader's hedge
def _game_outcome(pursuer_params: dict[str, Any], evader_params: dict[str, Any], sets: range, steps: int) -> tuple[int, float]:
    """Point-mass games (exact double integrator at the control period) of the shipped laws with some parameters
    replaced: the pursuer's time-points (within the capture radius) and the mean distance. The point mass answers
    its command at once, so the pursuer does not lead it (``actuation_lag_s`` 0)."""
    points, total = 0, 0.0
    for s in sets:
        start = sample_initial_positions(MISSION, s)
        p_law, e_law = _law("pursuer", **{"actuation_lag_s": 0.0, **pursuer_params}), _law("evader", **evader_params)
        P, E = np.array(start["pursuer"], float), np.array(start["evader"], float)
        vp, ve = np.zeros(3), np.zeros(3)
        for k in range(steps):
            sp, se = _state(P, vp), _state(E, ve)
            ap = p_law.decide(0.1 * k, sp, [se]).acceleration_ned_mps2
            ae = e_law.decide(0.1 * k, se, [sp]).acceleration_ned_mps2
            P, vp = P + 0.1 * vp + 0.005 * ap, vp + 0.1 * ap
            E, ve = E + 0.1 * ve + 0.005 * ae, ve + 0.1 * ae
            d = float(np.linalg.norm(P - E))
            points += int(d < MISSION.scoring.capture_radius_m)
            total += d
    return points, total / (len(sets) * steps)


def _pursuer_time_points(evader_params: dict[str, Any], sets: range, steps: int) -> int:
    return _game_outcome({}, evader_params, sets, steps)[0]


def test_level1_pursuer_stays_closer_than_level0_to_the_shipped_evader() -> None:
    """The capture statistics of the level-k hierarchy in the thesis hall (24 games of 20 s: mean distance 5.1 m at
    level 1, 8.4 m at level 0), here in 3 games of 10 s, with the tracking cost of thesis eq. 3.3 (the figures were
    measured with it; with the shipped velocity term level 0 closes in more: 5.1 m at level 1, 6.0 m at level 0)."""
    thesis = {"velocity_weight": 0.0}
    _, level0 = _game_outcome({"level_k": 0, **thesis}, {}, range(3), 100)
    _, level1 = _game_outcome({"level_k": 1, **thesis}, {}, range(3), 100)
    assert level1 < 0.85 * level0, (level1, level0)


@pytest.mark.parametrize("level, hedge", [(1, "mean"), (1, "worst"), (2, "worst")])
def test_unhedged_evader_runs_past_the_pursuer_and_the_hedged_one_does_not(level: int, hedge: str) -> None:
    """An evader best-responding only to its level-k model of the pursuer (level 1: a pursuer chasing its
    constant-velocity self; level 2: one chasing its level-1 self) dashes past the real pursuer. Weighing the models
    of every level 0..k it keeps clear (2 games of 8 s; see ``levelk`` for the 24-game figures)."""
    unhedged = _pursuer_time_points({"level_k": level, "evader_hedge": "none"}, range(2), 80)
    hedged = _pursuer_time_points({"level_k": level, "evader_hedge": hedge}, range(2), 80)
    assert unhedged > 10 and hedged < unhedged / 3, (unhedged, hedged)


def test_shipped_level1_evader_hedges_with_the_mean_distance() -> None:
    g = _law("evader")
    assert g.game.level_k == 1 and g.game.evader_hedge == "mean"
    with pytest.raises(GuidanceConfigError, match="evader_hedge"):
        _law("evader", evader_hedge="maybe")


# ------------------------------------------------------------------ the speed-up's structure (counted, not timed)
@pytest.mark.parametrize("role, level, programs", [("pursuer", 1, 2), ("pursuer", 2, 4), ("evader", 1, 2), ("evader", 2, 4)])
def test_warm_decisions_solve_one_own_program_and_small_models(role: str, level: int, programs: int) -> None:
    """Real-time iteration: from the second decision on every model is carried forward and refined once, so a
    level-k decision solves the flown plan's program plus 2k - 1 (pursuer) or k per pursuer plus k - 1 (evader)
    models, each on the 5x coarser grid (a fraction of the flown program's size)."""
    g = _law(role, level_k=level)
    own, opp = (_state([-4.0, 0.0, -7.0], [2.0, 0.0, 0.0]), _state([4.0, 2.0, -6.0], [0.0, 1.0, 0.0]))
    if role == "evader":
        own, opp = opp, own
    first = g.decide(0.0, own, [opp])
    assert not first.stats.warm_started and first.stats.level_k == level
    for k in range(1, 4):
        d = g.decide(0.1 * k, own, [opp])
        assert d.stats.warm_started and d.stats.level_k == level and d.stats.solves == programs
    own_tpl = g._own_pursuer.reference_template if role == "pursuer" else g._own_evader.template(1, g.game.proximal_radius_m)  # type: ignore[union-attr]
    model = g._opp_evader.template(1, g.game.proximal_radius_m) if role == "pursuer" else g._opp_pursuer(0, 1).reference_template  # type: ignore[union-attr]
    assert model.N == 4 and model.n_var < 0.3 * own_tpl.n_var
    g.reset()
    assert not g.decide(1.0, own, [opp]).stats.warm_started  # a reset forgets the carried models


def test_level1_pursuer_closes_on_a_target_that_flies_on() -> None:
    """With its own level-0 model at constant velocity, the evader model learnt to dash past the pursuer and the
    pursuer trailed a straight-flying target 2.2 m behind for 10 s; modelled with its carried plan it captures."""
    g = _law("pursuer")
    P, vp = np.array([-8.0, -6.0, -7.0]), np.zeros(3)
    E, ve = np.array([-2.0, -6.0, -6.5]), np.array([0.0, 2.0, 0.0])
    closest = math.inf
    for k in range(60):
        a = g.decide(0.1 * k, _state(P, vp), [_state(E, ve)]).acceleration_ned_mps2
        P, vp = P + 0.1 * vp + 0.005 * a, vp + 0.1 * a
        E = E + 0.1 * ve
        closest = min(closest, float(np.linalg.norm(P - E)))
    assert closest < MISSION.scoring.capture_radius_m, closest
