"""The levelk_mpc law through its public API: factory and parameters, output mapping, fallbacks on garbage
input, and property tests over random states."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sitl_peg.airframe import load_airframe
from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance import (
    GUIDANCE_KINDS,
    DecisionStatus,
    GuidanceConfigError,
    GuidanceDecision,
    LevelKGuidance,
    Plan,
    PointMassState,
    Role,
    SolverStats,
    build_guidance,
    decision_kind,
    register_guidance,
)
from sitl_peg.guidance.levelk import LevelKConfig
from sitl_peg.guidance.problem import (
    GRAVITY_NED_MPS2,
    MpcConfig,
    VehicleLimits,
    check_plan,
    limits_from_params,
    make_discretisation,
    read_params,
)
from sitl_peg.mission import dumps_toml, load_mission
from sitl_peg.rotations import quat_to_euler_zyx, quat_to_rotation_matrix
from sitl_peg.settings import write as write_settings

VOL = EngagementVolume((-25.0, -25.0, -15.0), (25.0, 25.0, -2.0))
MODELS = Path(__file__).resolve().parents[1] / "vehicle_models"


def _pursuer(**params: object) -> LevelKGuidance:
    g = build_guidance("levelk_mpc", Role.PURSUER, {"time_budget_s": 2.0, **params}, None, VOL, "p1")
    assert isinstance(g, LevelKGuidance)
    return g


def _evader(**params: object) -> LevelKGuidance:
    g = build_guidance("levelk_mpc", Role.EVADER, {"time_budget_s": 2.0, **params}, None, VOL, "e")
    assert isinstance(g, LevelKGuidance)
    return g


def _state(p: object, v: object = (0.0, 0.0, 0.0)) -> PointMassState:
    return PointMassState(np.array(p, dtype=float), np.array(v, dtype=float))


def _assert_sane(d: GuidanceDecision, g: LevelKGuidance) -> None:
    """What the autopilot may rely on for every decision, solved or fallback."""
    lim = g.limits
    assert np.all(np.isfinite(d.acceleration_ned_mps2)) and np.all(np.isfinite(d.attitude_q_wxyz))
    u = d.acceleration_ned_mps2 - GRAVITY_NED_MPS2
    n = float(np.linalg.norm(u))
    assert lim.u_min_mps2 - 1e-9 <= n <= lim.u_max_mps2 + 1e-9
    assert math.acos(min(1.0, -u[2] / n)) <= lim.max_tilt_rad + 1e-6
    assert 0.0 <= d.thrust_normalised <= 1.0
    assert d.thrust_normalised == pytest.approx(n / lim.u_max_vehicle_mps2)
    for arr in (d.plan.positions_ned_m, d.plan.velocities_ned_mps, d.plan.specific_thrust_ned_mps2):
        assert np.all(np.isfinite(arr))
    assert d.plan.horizon_steps == g.mpc.horizon_steps


# ---------------------------------------------------------------------------- factory and parameters


def test_factory_registers_levelk_and_takes_airframe_limits() -> None:
    assert "levelk_mpc" in GUIDANCE_KINDS
    af = load_airframe(MODELS / "x500.toml")
    g = build_guidance("levelk_mpc", Role.PURSUER, {"thrust_margin": 0.8}, af, VOL)
    assert isinstance(g, LevelKGuidance)
    assert g.limits.u_max_mps2 == pytest.approx(0.8 * af.max_specific_thrust_mps2)
    assert g.limits.u_min_mps2 == pytest.approx(af.min_specific_thrust_mps2)
    assert g.limits.max_tilt_rad == pytest.approx(af.max_tilt_rad)
    d = g.decide(0.0, _state([0, 0, -8]), [_state([5, 0, -8])], [])
    assert d.thrust_normalised <= 0.8 + 1e-9  # headroom kept for the attitude loop


@pytest.mark.parametrize(
    "params, name",
    [
        ({"horizon_stepz": 10}, "horizon_stepz"),
        ({"level_k": -1}, "level_k"),
        ({"level_k": 1.5}, "level_k"),
        ({"dt_s": 0.0}, "dt_s"),
        ({"yaw_mode": "north"}, "yaw_mode"),
        ({"discretisation": "rk4"}, "discretisation"),
        ({"keepout_separation_m": float("nan")}, "keepout_separation_m"),
        ({"u_max_mps2": 5.0}, "u_max_mps2"),
        ({"r_weight": "big"}, "r_weight"),
    ],
)
def test_bad_parameters_are_named(params: dict, name: str) -> None:
    with pytest.raises(GuidanceConfigError, match=name):
        build_guidance("levelk_mpc", Role.PURSUER, params, None, VOL)


@pytest.mark.parametrize(
    "params, name",
    [
        ({"level_k": 6}, "level_k"),
        ({"keepout_separation_m": -0.5}, "keepout_separation_m"),
        ({"trust_region_m": 0.0}, "trust_region_m"),
        ({"model_step_ratio": 21}, "model_step_ratio"),
        ({"model_tolerance": 0.01}, "model_tolerance"),
        ({"evader_hedge": "maybe"}, "evader_hedge"),
        ({"thrust_margin": 1.2}, "thrust_margin"),
        ({"fixed_yaw_rad": float("nan")}, "fixed_yaw_rad"),
        ({"time_budget_s": -1.0}, "time_budget_s"),
        ({"u_min_mps2": 10.0}, "u_min_mps2"),
        ({"opponent_u_min_mps2": 10.0}, "opponent_u_min_mps2"),
        ({"opponent_u_max_mps2": 30.0}, "opponent_u_max_mps2"),
        ({"opponent_level_k": 1}, "opponent_level_k"),
        ({"horizon_steps": {"n": 20}}, "horizon_steps"),
    ],
)
def test_wrong_values_name_the_key_as_written(params: dict, name: str) -> None:
    """The message starts with the key as the guidance table writes it (the mission loader and the campaign's
    time-budget probe read it there)."""
    with pytest.raises(GuidanceConfigError) as info:
        build_guidance("levelk_mpc", Role.PURSUER, params, None, VOL)
    assert info.value.field == name and str(info.value).startswith(f"{name}: ")


SHIPPED_MISSIONS = sorted((Path(__file__).resolve().parents[1] / "missions").glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED_MISSIONS, ids=lambda p: p.stem)
def test_shipped_guidance_tables_round_trip_through_write_and_read(path: Path) -> None:
    """Each vehicle's guidance table read into its configs, written back as a TOML table with every key, read again:
    the same configs, the mission's own values unchanged, and the factory accepts the full table."""
    m = load_mission(path, check_guidance=False)
    for v in m.vehicles:
        assert v.guidance.kind == "levelk_mpc"
        params = v.guidance.params_dict()
        mpc, game = read_params(MpcConfig, params), read_params(LevelKConfig, params)
        limits = limits_from_params(params, v.airframe, game.thrust_margin)
        parts = [write_settings(c) for c in (mpc, game, limits)]
        table = {k: val for part in parts for k, val in part.items()}
        assert len(table) == sum(map(len, parts))  # the three configs' keys are disjoint
        back = tomllib.loads(dumps_toml({"guidance": {"kind": v.guidance.kind, **table}}))["guidance"]
        assert back.pop("kind") == "levelk_mpc"
        assert all(back[k] == val for k, val in params.items()), v.name
        assert read_params(MpcConfig, back) == mpc and read_params(LevelKConfig, back) == game
        assert read_params(VehicleLimits, back) == limits
        g = build_guidance("levelk_mpc", v.role, back, v.airframe, m.volume, v.name)
        assert isinstance(g, LevelKGuidance) and (g.mpc, g.game, g.limits) == (mpc, game, limits)


def test_unknown_kind_is_named_and_registry_accepts_new_kinds() -> None:
    with pytest.raises(GuidanceConfigError, match="no_such_law"):
        build_guidance("no_such_law", Role.PURSUER, {}, None, VOL)

    def factory(role, params, airframe, volume, name):  # type: ignore[no-untyped-def]
        return LevelKGuidance(role, _pursuer().mpc, _pursuer().game, _pursuer().limits, volume, name=name)

    register_guidance("test_only_kind", factory)
    assert "test_only_kind" in GUIDANCE_KINDS
    assert build_guidance("test_only_kind", Role.EVADER, {}, None, VOL, "x").role is Role.EVADER
    with pytest.raises(ValueError, match="already registered"):
        register_guidance("test_only_kind", lambda *a: None)  # type: ignore[arg-type,return-value]


# ---------------------------------------------------------------------------- output mapping


@pytest.mark.parametrize("yaw_mode", ["velocity", "opponent", "fixed"])
def test_decision_maps_thrust_to_attitude_and_acceleration(yaw_mode: str) -> None:
    g = _pursuer(yaw_mode=yaw_mode, fixed_yaw_rad=0.7)
    d = g.decide(0.0, _state([0, 0, -8], [0, 3, 0]), [_state([-10, 10, -8])], [])
    _assert_sane(d, g)
    u0 = d.plan.specific_thrust_ned_mps2[0]
    np.testing.assert_allclose(d.acceleration_ned_mps2, u0 + GRAVITY_NED_MPS2, atol=1e-6)
    body_up_ned = quat_to_rotation_matrix(d.attitude_q_wxyz) @ np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(body_up_ned, u0 / np.linalg.norm(u0), atol=1e-6)
    yaw = quat_to_euler_zyx(d.attitude_q_wxyz)[2]
    expected = {
        "fixed": 0.7,
        "opponent": math.atan2(10.0, -10.0),
        "velocity": math.atan2(d.plan.velocities_ned_mps[1, 1], d.plan.velocities_ned_mps[1, 0]),
    }[yaw_mode]
    assert math.remainder(yaw - expected, 2 * math.pi) == pytest.approx(0.0, abs=0.05)


def test_plan_is_consistent_with_the_model_and_starts_at_the_measured_state() -> None:
    for scheme in ("zoh", "foh", "trapezoidal"):
        g = _pursuer(discretisation=scheme)
        own = _state([3, -4, -9], [1, 2, 0.5])
        d = g.decide(1.0, own, [_state([10, 0, -5], [0, -1, 0])], [])
        assert d.stats.status == "solved" and d.plan.t0_s == 1.0
        np.testing.assert_allclose(d.plan.positions_ned_m[0], own.position_ned_m)
        np.testing.assert_allclose(d.plan.velocities_ned_mps[0], own.velocity_ned_mps)
        if scheme == "zoh":  # the plan holds N inputs: for two-node schemes the last node is not in the Plan
            rep = check_plan(d.plan.positions_ned_m, d.plan.velocities_ned_mps, d.plan.specific_thrust_ned_mps2,
                             g.limits, VOL, make_discretisation(scheme, g.mpc.dt_s))
            assert rep.dynamics_residual < 1e-9


def test_predicted_opponents_are_reported() -> None:
    p = _pursuer(level_k=1)
    d = p.decide(0.0, _state([0, 0, -8]), [_state([8, 2, -8], [1, 0, 0])], [])
    # level 1: the evader's best response to this pursuer at constant velocity (a cold start: up to
    # prediction_iterations steps on the model grid), then the pursuer's plan
    assert len(d.predicted_opponents) == 1 and d.stats.level_k == 1
    assert 2 <= d.stats.solves <= 1 + p.game.prediction_iterations and not d.stats.warm_started
    pred = d.predicted_opponents[0].positions_ned_m
    np.testing.assert_allclose(pred[0], [8, 2, -8])
    cv_end = np.array([8, 2, -8]) + p.mpc.horizon_steps * p.mpc.dt_s * np.array([1, 0, 0])
    assert np.linalg.norm(pred[-1]) > np.linalg.norm(cv_end)  # it flees the pursuer hovering at the origin
    d = p.decide(0.1, _state([0.1, 0, -8]), [_state([8.1, 2, -8], [1, 0, 0])], [])
    assert d.stats.solves == 2 and d.stats.warm_started  # then one step per decision from the carried model
    e = _evader(level_k=1)
    d = e.decide(0.0, _state([8, 2, -8]), [_state([0, 0, -8]), _state([-5, 5, -8])], [])
    assert len(d.predicted_opponents) == 2 and d.stats.level_k == 1


def test_commanded_thrust_respects_u_min_when_the_relaxation_is_not_tight() -> None:
    """The relaxation is not tight when the best tracking input is shorter than u_min (stopping a climb right
    at a hovering target): the gap is reported, and the command still has ||u|| >= u_min."""
    g = _pursuer()
    gaps = []
    for i in range(8):
        d = g.decide(0.1 * i, _state([0, 0, -14], [0, 0, -2.0]), [_state([0, 0, -14])], [])
        _assert_sane(d, g)
        gaps.append(d.stats.relaxation_gap_mps2)
        assert np.all(np.linalg.norm(d.plan.specific_thrust_ned_mps2, axis=1) >= g.limits.u_min_mps2 - 1e-9)
    assert max(gaps) > 1e-3


# ---------------------------------------------------------------------------- failure handling


@pytest.mark.parametrize(
    "own, reason",
    [
        (_state([np.nan, 0, -8]), "invalid_own_state"),
        (_state([0, 0, -8], [np.inf, 0, 0]), "invalid_own_state"),
        (_state([0, 0, -8], [300.0, 0, 0]), "implausible_speed"),
        (_state([5000.0, 0, -8]), "far_outside_volume"),
    ],
)
def test_garbage_own_state_gives_a_flagged_braking_fallback(own: PointMassState, reason: str) -> None:
    g = _pursuer()
    d = g.decide(0.0, own, [_state([5, 0, -8])], [])
    assert d.stats.status == f"fallback:{reason}" and d.stats.fallback == "braking"
    _assert_sane(d, g)


def test_failed_solve_after_a_good_one_shifts_the_previous_plan() -> None:
    g = _pursuer()
    good = g.decide(0.0, _state([0, 0, -8]), [_state([6, 0, -8])], [])
    assert good.stats.fallback is None
    bad = g.decide(0.1, _state([0.1, 0, -8]), [_state([np.nan, 0, -8])], [])
    assert bad.stats.fallback == "shifted_plan" and bad.stats.status.startswith("fallback")
    np.testing.assert_allclose(bad.plan.specific_thrust_ned_mps2[:-1], good.plan.specific_thrust_ned_mps2[1:], atol=1e-9)
    np.testing.assert_allclose(bad.plan.positions_ned_m[0], [0.1, 0, -8])
    _assert_sane(bad, g)


def test_malformed_teammate_plans_are_ignored() -> None:
    g = _pursuer(keepout_separation_m=2.0)
    good = g.decide(0.0, _state([0, 0, -8]), [_state([6, 0, -8])], [])
    n = g.mpc.horizon_steps
    broken = [
        Plan(0.0, 0.0, np.zeros((n + 1, 3)), np.zeros((n + 1, 3)), np.zeros((n, 3))),  # dt = 0
        Plan(0.0, 0.1, np.full((n + 1, 3), np.nan), np.zeros((n + 1, 3)), np.zeros((n, 3))),
        Plan(0.0, 0.1, np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((1, 2))),  # wrong shapes
    ]
    g.reset()
    d = g.decide(0.0, _state([0, 0, -8]), [_state([6, 0, -8])], broken)
    assert d.stats.fallback is None and d.stats.keepout_iterations == 0
    np.testing.assert_allclose(d.acceleration_ned_mps2, good.acceleration_ned_mps2, atol=1e-6)


def test_exhausted_time_budget_falls_back() -> None:
    g = _pursuer(horizon_steps=80, time_budget_s=1e-5)
    d = g.decide(0.0, _state([0, 0, -8]), [_state([6, 0, -8])], [])
    assert d.stats.fallback == "braking" and d.stats.status.startswith("fallback")
    _assert_sane(d, g)


def test_moderately_outside_is_solved_with_soft_bounds_and_heads_back() -> None:
    g = _evader()
    d = g.decide(0.0, _state([28.0, 0, -8], [2, 0, 0]), [_state([20, 0, -8])], [])
    # solved on the soft bounds, and flagged: no plan from outside the hall stays inside its margin
    assert d.stats.fallback is None and d.stats.status == "volume_violated"
    assert d.plan.positions_ned_m[-1, 0] < 28.0
    _assert_sane(d, g)


# ---------------------------------------------------------------------------- properties

coords = st.tuples(st.floats(-40, 40), st.floats(-40, 40), st.floats(-25, 5))
vels = st.tuples(st.floats(-15, 15), st.floats(-15, 15), st.floats(-6, 6))
_PURSUER = _pursuer(level_k=1, keepout_separation_m=2.0)
_EVADER = _evader(level_k=1)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(own_p=coords, own_v=vels, opp_p=coords, opp_v=vels, mate=coords, t=st.floats(0, 100))
def test_property_pursuer_decisions_are_always_sane(own_p, own_v, opp_p, opp_v, mate, t) -> None:  # type: ignore[no-untyped-def]
    mate_plan = _PURSUER.decide(t, _state(mate), [_state(opp_p, opp_v)], []).plan
    d = _PURSUER.decide(t, _state(own_p, own_v), [_state(opp_p, opp_v)], [mate_plan])
    _assert_sane(d, _PURSUER)
    if d.stats.fallback is None:
        assert d.stats.status in (
            "solved", "solved_inaccurate", "keepout_unconverged", "volume_violated", "keepout_violated",
            "keepout_and_volume_violated",
        )
        if d.stats.keepout_violated:  # without the least-violating fallback only the thrust repair breaks it
            assert d.stats.thrust_repair_mps2 > 0.0
        inside = VOL.contains(np.array(own_p), margin_m=3.0) and np.linalg.norm(own_v[:2]) < 4 and abs(own_v[2]) < 1.0
        if inside:  # a vehicle that can stop in time keeps its whole plan in the hall, unflagged
            assert max(VOL.breach_depth_m(p) for p in d.plan.positions_ned_m) < 1e-3
            assert not d.stats.volume_violated
        if not d.stats.volume_violated:
            # unflagged plans stay inside the 0.5 m margin (within the 1 cm flag tolerance): the flag judges the
            # flown plan, after the thrust repair of a non-tight relaxation and its re-propagation
            assert all(VOL.contains(p, margin_m=0.5 - 0.01 - 1e-9) for p in d.plan.positions_ned_m[1:])


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(own_p=coords, own_v=vels, opps=st.lists(st.tuples(coords, vels), min_size=1, max_size=3))
def test_property_evader_decisions_are_always_sane(own_p, own_v, opps) -> None:  # type: ignore[no-untyped-def]
    d = _EVADER.decide(0.0, _state(own_p, own_v), [_state(p, v) for p, v in opps], [])
    _assert_sane(d, _EVADER)
    if d.stats.fallback is None:
        assert len(d.predicted_opponents) == len(opps)


def test_guidance_survives_pickling_with_its_memory() -> None:
    """A spawn-started worker receives the guidance by pickle: the copy must carry the memory and decide the
    same (the native solver is rebuilt from the assembled data)."""
    import pickle

    g = _pursuer(level_k=1)
    own, opp = _state([0, 0, -5]), _state([5, 0, -5], [0, 1, 0])
    g.decide(0.0, own, [opp], [])
    copy = pickle.loads(pickle.dumps(g))
    a = g.decide(0.1, own, [opp], [])
    b = copy.decide(0.1, own, [opp], [])
    # the rebuilt solver takes its own numerical path to the same optimum: equal within solver tolerance (the
    # opponent model is solved to 1e-5, and the flown plan tracks it)
    np.testing.assert_allclose(a.acceleration_ned_mps2, b.acceleration_ned_mps2, atol=1e-5)
    np.testing.assert_allclose(a.plan.positions_ned_m, b.plan.positions_ned_m, atol=1e-5)


def _hovering_plan(p: object, t0_s: float, n: int = 20, dt_s: float = 0.1) -> Plan:
    P = np.tile(np.array(p, dtype=float), (n + 1, 1))
    return Plan(t0_s, dt_s, P, np.zeros((n + 1, 3)), np.tile(-GRAVITY_NED_MPS2, (n, 1)))


def test_decision_flags_a_keepout_it_could_not_meet_and_reports_success_when_it_did() -> None:
    """The SolverStats a user sees: a keep-out cut short by its iteration bound is not reported as "solved"."""
    own, evader = _state([-10, 0, -8]), _state([10, 0, -8])
    mate = _hovering_plan([-6, 0, -8], t0_s=-0.05)  # a teammate hovering on the line, plan on a staggered phase
    starved = _pursuer(level_k=0, keepout_separation_m=2.0, keepout_max_iterations=1, trust_region_m=0.1)
    d = starved.decide(0.0, own, [evader], [mate])
    assert d.stats.status == "keepout_violated" and d.stats.fallback == "keepout_least_violating"
    assert d.stats.keepout_iterations == 1
    _assert_sane(d, starved)
    ok = _pursuer(level_k=1, keepout_separation_m=2.0, keepout_max_iterations=10)
    d = ok.decide(0.0, own, [evader], [mate])
    assert d.stats.status == "solved" and d.stats.fallback is None and d.stats.keepout_iterations >= 1
    times = np.linspace(0.0, 2.0, 401)
    sep = min(float(np.linalg.norm(d.plan.sample(t)[0] - mate.sample(t)[0])) for t in times)
    assert sep >= 2.0 - 1e-3


@pytest.mark.parametrize(
    "status, kind",
    [
        ("solved", DecisionStatus.SOLVED),
        ("keepout_and_volume_violated", DecisionStatus.KEEPOUT_AND_VOLUME_VIOLATED),
        ("fallback:time_limit", DecisionStatus.FALLBACK),
        ("solved_inaccurate", DecisionStatus.OTHER),
    ],
)
def test_logged_statuses_stay_strings_and_map_to_one_enum(status: str, kind: DecisionStatus) -> None:
    assert decision_kind(status) is kind and SolverStats(status=status).kind() is kind
    assert DecisionStatus.VOLUME_VIOLATED == "volume_violated" and f"{DecisionStatus.SOLVED}" == "solved"
    assert kind.violates_safety == status.endswith("_violated")
