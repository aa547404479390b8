"""Baselines (pure pursuit, true PN, SLSQP NMPC, QP MPC) and the CVXPY cross-check of the Clarabel SOCP.

Physics and maths, not code against itself: point-mass closed loops against constant-velocity and crossing
targets, LOS kinematics against finite differences, the non-convex thrust set on every NMPC input, the QP's
polytope against the true cones, backend agreement, and the two independent writings of the SOCP agreeing.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance import (
    GUIDANCE_KINDS,
    GuidanceConfigError,
    PointMassState,
    Role,
    available_kinds,
    build_guidance,
)
from sitl_peg.guidance.baselines import (
    BaselineMpcGuidance,
    ReactiveConfig,
    ReactivePursuit,
    line_of_sight,
)
from sitl_peg.guidance.nmpc import NmpcSlsqpPlanner
from sitl_peg.guidance.problem import (
    GRAVITY_NED_MPS2,
    MpcConfig,
    VehicleLimits,
    check_plan,
    make_discretisation,
)
from sitl_peg.guidance.qp_mpc import (
    QpMpcPlanner,
    QpOptions,
    available_qp_solvers,
    thrust_polytope,
)
from sitl_peg.guidance.socp import SocpTemplate

VOL = EngagementVolume((-40.0, -40.0, -20.0), (40.0, 40.0, -1.0))
BIG = EngagementVolume((-300.0, -300.0, -100.0), (300.0, 300.0, -1.0))
LIM = VehicleLimits()
CAPTURE_M = 1.0  # thesis 4.1


def _thrust_ok(u: np.ndarray, lim: VehicleLimits, tol: float = 1e-6) -> bool:
    n = float(np.linalg.norm(u))
    tilt = math.acos(max(-1.0, min(1.0, -u[2] / n)))
    return lim.u_min_mps2 - tol <= n <= lim.u_max_mps2 + tol and tilt <= lim.max_tilt_rad + 1e-6


def _fly(guidance, own_p, target_p, target_v, dt: float = 0.05, duration_s: float = 40.0) -> tuple[float, float]:
    """Point-mass closed loop (exact ZOH of the double integrator); returns (capture time, control effort
    int ||u - u_hover|| dt). Capture time is inf if the target is never within 1 m."""
    p, v = np.array(own_p, float), np.zeros(3)
    pt, vt = np.array(target_p, float), np.array(target_v, float)
    effort = 0.0
    for i in range(int(duration_s / dt)):
        d = guidance.decide(i * dt, PointMassState(p, v), [PointMassState(pt, vt)], [])
        a = d.acceleration_ned_mps2
        assert np.all(np.isfinite(a))
        p, v = p + v * dt + 0.5 * a * dt * dt, v + a * dt
        pt = pt + vt * dt
        effort += float(np.linalg.norm(a)) * dt
        if np.linalg.norm(pt - p) < CAPTURE_M:
            return (i + 1) * dt, effort
    return math.inf, effort


def _reactive(law: str, volume: EngagementVolume = BIG, **kw) -> ReactivePursuit:
    return ReactivePursuit(law, ReactiveConfig(**kw), LIM, volume)


# ------------------------------------------------------------------------------------------ registry, config
def test_all_baseline_kinds_are_registered_and_buildable() -> None:
    kinds = available_kinds()
    for kind in ("pure_pursuit", "proportional_navigation", "nmpc_slsqp", "qp_mpc"):
        assert kind in kinds and kind in GUIDANCE_KINDS
        g = build_guidance(kind, Role.PURSUER, {}, None, VOL, name="p1")
        d = g.decide(0.0, PointMassState(np.array([0.0, 0.0, -5.0]), np.zeros(3)), [PointMassState(np.array([10.0, 0.0, -5.0]), np.zeros(3))], [])
        assert np.all(np.isfinite(d.acceleration_ned_mps2)) and d.stats.fallback is None


@pytest.mark.parametrize(
    "kind, params, name",
    [
        ("pure_pursuit", {"speed_gain": 1.0}, "speed_gain"),
        ("proportional_navigation", {"navigation_constant": -3.0}, "navigation_constant"),
        ("proportional_navigation", {"yaw_mode": "sideways"}, "yaw_mode"),
        ("nmpc_slsqp", {"slsqp_max_iterations": 0}, "slsqp_max_iterations"),
        ("nmpc_slsqp", {"horizon_steps": 1}, "horizon_steps"),
        ("qp_mpc", {"qp_solver": "no_such_solver"}, "qp_solver"),
        ("qp_mpc", {"thrust_azimuths": 2}, "thrust_azimuths"),
        ("qp_mpc", {"u_min_mps2": 12.0}, "u_min_mps2"),
    ],
)
def test_bad_parameters_are_named(kind: str, params: dict, name: str) -> None:
    with pytest.raises(GuidanceConfigError, match=name):
        build_guidance(kind, Role.PURSUER, params, None, VOL)


@pytest.mark.parametrize(
    "kind, params, name",
    [
        ("pure_pursuit", {"wall_margin_m": -1.0}, "wall_margin_m"),
        ("pure_pursuit", {"horizon_steps": 0}, "horizon_steps"),
        ("pure_pursuit", {"thrust_margin": 0.0}, "thrust_margin"),
        ("proportional_navigation", {"closing_speed_floor_fraction": "0.3"}, "closing_speed_floor_fraction"),
        ("pure_pursuit", {"max_tilt_rad": 1.6}, "max_tilt_rad"),
        ("nmpc_slsqp", {"slsqp_ftol": 0.0}, "slsqp_ftol"),
        ("nmpc_slsqp", {"slsqp_time_limit_s": -0.1}, "slsqp_time_limit_s"),
        ("nmpc_slsqp", {"max_plausible_speed_mps": 0.0}, "max_plausible_speed_mps"),
        ("qp_mpc", {"speed_facets": 257}, "speed_facets"),
        ("qp_mpc", {"thrust_rings": 1.0}, "thrust_rings"),
        ("qp_mpc", {"yaw_mode": "north"}, "yaw_mode"),
        # a kind without an MPC refuses time_budget_s by name (what the campaign's time-budget probe reads)
        ("pure_pursuit", {"time_budget_s": 1.0}, "time_budget_s"),
    ],
)
def test_wrong_values_name_the_key_as_written(kind: str, params: dict, name: str) -> None:
    with pytest.raises(GuidanceConfigError) as info:
        build_guidance(kind, Role.PURSUER, params, None, VOL)
    assert info.value.field == name and str(info.value).startswith(f"{name}: ")


def test_mpc_baselines_take_the_mpc_keys() -> None:
    g = build_guidance("nmpc_slsqp", Role.PURSUER, {"time_budget_s": 1.0, "horizon_steps": 8, "u_max_mps2": 15.0}, None, VOL)
    assert (g.mpc.time_budget_s, g.mpc.horizon_steps, g.limits.u_max_mps2) == (1.0, 8, 15.0)


@pytest.mark.parametrize("kind", ["pure_pursuit", "proportional_navigation", "nmpc_slsqp", "qp_mpc"])
def test_pursuit_baselines_refuse_the_evader_role(kind: str) -> None:
    with pytest.raises(GuidanceConfigError, match="role"):
        build_guidance(kind, Role.EVADER, {}, None, VOL)


# ------------------------------------------------------------------------------------------ LOS kinematics
vec = st.tuples(*(st.floats(-50.0, 50.0) for _ in range(3))).map(np.array)
vel = st.tuples(*(st.floats(-10.0, 10.0) for _ in range(3))).map(np.array)


@settings(max_examples=30, deadline=None)
@given(vec, vel, vec, vel)
def test_los_rate_and_closing_speed_match_finite_differences(p, v, pt, vt) -> None:  # type: ignore[no-untyped-def]
    r_hat, rng, omega, v_c = line_of_sight(p, v, pt, vt)
    if rng < 1.0:
        return
    h = 1e-6
    r_hat2, rng2, _, _ = line_of_sight(p + h * v, v, pt + h * vt, vt)
    np.testing.assert_allclose((r_hat2 - r_hat) / h, np.cross(omega, r_hat), atol=1e-4)  # d r_hat/dt = Omega x r_hat
    assert (rng - rng2) / h == pytest.approx(v_c, abs=1e-4)  # closing speed = -d range/dt
    assert abs(float(omega @ r_hat)) < 1e-9  # the LOS rate is perpendicular to the LOS


def test_pn_is_silent_on_a_collision_course_and_turns_towards_the_target_motion() -> None:
    pn = _reactive("proportional_navigation")
    own = PointMassState(np.array([0.0, 0.0, -10.0]), np.array([8.0, 0.0, 0.0]))
    # constant bearing: target ahead closing head-on -> no LOS rotation, no lateral command
    a = pn.desired_acceleration(own, PointMassState(np.array([50.0, 0.0, -10.0]), np.array([-2.0, 0.0, 0.0])))
    assert abs(a[1]) < 1e-9 and abs(a[2]) < 1e-9
    # target crossing east: PN leads it (positive east command)
    a = pn.desired_acceleration(own, PointMassState(np.array([50.0, 0.0, -10.0]), np.array([0.0, 4.0, 0.0])))
    assert a[1] > 0.5


# ------------------------------------------------------------------------------------------ reactive laws
state_p = st.tuples(st.floats(-60, 60), st.floats(-60, 60), st.floats(-30, 5)).map(np.array)
state_v = st.tuples(*(st.floats(-25.0, 25.0) for _ in range(3))).map(np.array)


@pytest.mark.parametrize("law", ["pure_pursuit", "proportional_navigation"])
@settings(max_examples=30, deadline=None)
@given(p=state_p, v=state_v, pt=state_p, vt=state_v)
def test_property_reactive_decisions_respect_the_thrust_envelope(law: str, p, v, pt, vt) -> None:  # type: ignore[no-untyped-def]
    g = _reactive(law, VOL)
    d = g.decide(1.0, PointMassState(p, v), [PointMassState(pt, vt)], [])
    u = d.acceleration_ned_mps2 - GRAVITY_NED_MPS2
    assert _thrust_ok(u, LIM)
    assert np.all(np.isfinite(d.plan.positions_ned_m)) and np.all(np.isfinite(d.attitude_q_wxyz))
    assert abs(float(np.linalg.norm(d.attitude_q_wxyz)) - 1.0) < 1e-9
    assert 0.0 <= d.thrust_normalised <= 1.0
    # the plan is the constant-input extrapolation of the commanded thrust
    np.testing.assert_allclose(d.plan.positions_ned_m[0], p)
    np.testing.assert_allclose(d.plan.velocities_ned_mps[1], v + d.acceleration_ned_mps2 * d.plan.dt_s, atol=1e-9)


@pytest.mark.parametrize("law", ["pure_pursuit", "proportional_navigation"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reactive_laws_capture_a_constant_velocity_target(law: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    target_p = np.array([*rng.uniform(-40, 40, 2), -10.0])
    target_v = np.array([*rng.uniform(-4, 4, 2), 0.0])
    t_capture, _ = _fly(_reactive(law), [0.0, 0.0, -10.0], target_p, target_v)
    assert t_capture < 30.0


def test_pn_intercepts_crossing_targets_faster_and_with_less_effort_than_pure_pursuit() -> None:
    rng = np.random.default_rng(7)
    wins_time = wins_effort = 0
    n = 6
    for _ in range(n):
        ang = rng.uniform(0, 2 * np.pi)
        rng_m = rng.uniform(30, 60)
        target_p = np.array([rng_m * np.cos(ang), rng_m * np.sin(ang), -10.0])
        speed = rng.uniform(4.0, 7.0) * rng.choice([-1.0, 1.0])
        target_v = np.array([-np.sin(ang), np.cos(ang), 0.0]) * speed  # perpendicular to the initial LOS
        t_pp, e_pp = _fly(_reactive("pure_pursuit"), [0.0, 0.0, -10.0], target_p, target_v)
        t_pn, e_pn = _fly(_reactive("proportional_navigation"), [0.0, 0.0, -10.0], target_p, target_v)
        assert math.isfinite(t_pn)
        wins_time += t_pn < t_pp
        wins_effort += e_pn < e_pp
    assert wins_time == n and wins_effort == n


def test_wall_guard_keeps_a_pursuer_inside_the_volume_when_the_target_leaves() -> None:
    vol = EngagementVolume((-20.0, -20.0, -15.0), (20.0, 20.0, -2.0))
    for law in ("pure_pursuit", "proportional_navigation"):
        g = _reactive(law, vol)
        p, v, pt, vt = np.array([0.0, 0.0, -8.0]), np.zeros(3), np.array([15.0, 5.0, -8.0]), np.array([6.0, 0.0, 0.0])
        worst = 0.0
        for i in range(300):
            d = g.decide(i * 0.05, PointMassState(p, v), [PointMassState(pt, vt)], [])
            a = d.acceleration_ned_mps2
            p, v, pt = p + v * 0.05 + 0.5 * a * 0.0025, v + a * 0.05, pt + vt * 0.05
            worst = max(worst, vol.breach_depth_m(p))
        assert worst == 0.0, law
        assert p[0] > 15.0  # it did follow the target up to the wall


@pytest.mark.parametrize("law", ["pure_pursuit", "proportional_navigation"])
def test_garbage_inputs_give_a_flagged_braking_fallback(law: str) -> None:
    g = _reactive(law, VOL)
    target = PointMassState(np.array([5.0, 0.0, -5.0]), np.zeros(3))
    for own, opps in [
        (PointMassState(np.array([np.nan, 0.0, -5.0]), np.zeros(3)), [target]),
        (PointMassState(np.array([0.0, 0.0, -5.0]), np.zeros(3)), [PointMassState(np.full(3, np.inf), np.zeros(3))]),
        (PointMassState(np.array([0.0, 0.0, -5.0]), np.zeros(3)), []),
    ]:
        d = g.decide(0.0, own, opps, [])
        assert d.stats.fallback == "braking" and d.stats.status.startswith("fallback")
        assert np.all(np.isfinite(d.acceleration_ned_mps2)) and _thrust_ok(d.acceleration_ned_mps2 - GRAVITY_NED_MPS2, LIM)


# ------------------------------------------------------------------------------------------ NMPC
def _random_problem(rng: np.random.Generator, N: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x0 = np.concatenate([rng.uniform(-25, 25, 3) * [1, 1, 0.3] + [0, 0, -10], rng.uniform(-4, 4, 3) * [1, 1, 0.4]])
    pe = rng.uniform(-25, 25, 3) * [1, 1, 0.3] + [0, 0, -10]
    ve = rng.uniform(-4, 4, 3) * [1, 1, 0.2]
    ref = pe + np.arange(1, N + 1)[:, None] * dt * ve
    u_last = -GRAVITY_NED_MPS2 + rng.normal(0, 1.0, 3)
    return x0, u_last, ref


def _socp_full_objective(sol, tpl: SocpTemplate, ref: np.ndarray, u_last: np.ndarray, cfg: MpcConfig) -> float:
    """Clarabel's obj_val plus the constant terms it drops (sum w ||p||^2 and r ||u_last||^2)."""
    return float(sol.objective + np.sum(tpl.step_weights * np.einsum("ki,ki->k", ref, ref)) + cfg.r_weight * u_last @ u_last)


def test_nmpc_respects_the_nonconvex_thrust_bound_at_every_step_of_a_closed_loop() -> None:
    g = build_guidance("nmpc_slsqp", Role.PURSUER, {"horizon_steps": 8}, None, VOL)
    p, v = np.array([-15.0, 0.0, -8.0]), np.array([0.0, 0.0, 2.5])  # descending: pulls ||u|| towards u_min
    pt, vt = np.array([10.0, 5.0, -3.0]), np.array([0.0, -2.0, 0.0])
    assert isinstance(g, BaselineMpcGuidance)
    lim = g.limits
    solved = 0
    for i in range(25):
        d = g.decide(i * 0.1, PointMassState(p, v), [PointMassState(pt, vt)], [])
        u0 = d.acceleration_ned_mps2 - GRAVITY_NED_MPS2
        assert _thrust_ok(u0, lim)
        if d.stats.fallback is None:
            solved += 1
            for u in d.plan.specific_thrust_ned_mps2:  # every planned input, not only the command
                assert _thrust_ok(u, lim, tol=1e-4)
            rep = check_plan(d.plan.positions_ned_m, d.plan.velocities_ned_mps, d.plan.specific_thrust_ned_mps2, lim, VOL)
            assert rep.thrust_below_min_mps2 <= 1e-4 and rep.tilt_excess_rad <= 1e-5
        a = d.acceleration_ned_mps2
        p, v, pt = p + v * 0.1 + 0.5 * a * 0.01, v + a * 0.1, pt + vt * 0.1
    assert solved >= 20


def test_nmpc_matches_the_convex_optimum_where_the_relaxation_is_tight() -> None:
    """Lossless convexification in action: the SOCP is a relaxation, so its optimum bounds the nonlinear
    problem's from below, and where it is tight the local SLSQP solution of the original problem equals it."""
    cfg = MpcConfig(horizon_steps=10)
    nm, tpl = NmpcSlsqpPlanner(cfg, LIM, VOL), SocpTemplate(cfg, LIM, VOL)
    rng = np.random.default_rng(3)
    tight = 0
    for _ in range(4):
        x0, u_last, ref = _random_problem(rng, cfg.horizon_steps, cfg.dt_s)
        s = tpl.solve(x0, u_last, reference_ned_m=ref)
        n = nm.solve(x0, u_last, ref, initial_inputs=np.tile(-GRAVITY_NED_MPS2, (cfg.n_input_nodes, 1)))
        assert s.ok and n.ok
        f_socp = _socp_full_objective(s, tpl, ref, u_last, cfg)
        assert n.objective >= f_socp - 1e-6 * f_socp
        if s.relaxation_gap_mps2 < 1e-4:
            tight += 1
            assert n.objective == pytest.approx(f_socp, rel=1e-5)
            np.testing.assert_allclose(n.inputs[0], s.inputs[0], atol=5e-3)
    assert tight >= 2


def test_nmpc_time_limit_is_flagged_and_the_guidance_falls_back() -> None:
    cfg = MpcConfig(horizon_steps=20)
    x0, u_last, ref = _random_problem(np.random.default_rng(2), cfg.horizon_steps, cfg.dt_s)
    out = NmpcSlsqpPlanner(cfg, LIM, VOL).solve(x0, u_last, ref, time_limit_s=1e-6)
    assert out.status == "time_limit" and not out.ok and out.iterations <= 2
    g = build_guidance("nmpc_slsqp", Role.PURSUER, {"horizon_steps": 20, "slsqp_time_limit_s": 1e-6}, None, VOL)
    d = g.decide(0.0, PointMassState(x0[:3], x0[3:]), [PointMassState(ref[0], np.zeros(3))], [])
    assert d.stats.status == "fallback:time_limit" and d.stats.fallback == "braking"
    assert _thrust_ok(d.acceleration_ned_mps2 - GRAVITY_NED_MPS2, LIM)


def test_nmpc_bad_inputs_are_flagged_not_solved() -> None:
    nm = NmpcSlsqpPlanner(MpcConfig(horizon_steps=5), LIM, VOL)
    out = nm.solve(np.full(6, np.nan), np.zeros(3), np.zeros((5, 3)))
    assert not out.ok and out.status == "invalid_input"
    with pytest.raises(ValueError, match="reference_ned_m"):
        nm.solve(np.zeros(6), np.zeros(3), np.zeros((4, 3)))


# ------------------------------------------------------------------------------------------ QP MPC
@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=40, max_size=40), st.floats(0.2, 1.2), st.floats(1.0, 8.0))
def test_property_thrust_polytope_lies_inside_the_true_set(weights, tilt, u_min) -> None:  # type: ignore[no-untyped-def]
    lim = VehicleLimits(u_min_mps2=u_min, max_tilt_rad=tilt)
    G, h, V = thrust_polytope(lim, azimuths=10, rings=2)
    w = np.resize(np.asarray(weights) + 1e-9, V.shape[0])
    u = (w / w.sum()) @ V  # any convex combination of the vertices
    assert np.all(G @ u <= h + 1e-9)
    assert _thrust_ok(u, lim, tol=1e-9)
    assert np.all(G @ V.T <= h[:, None] + 1e-9)


def test_qp_solution_satisfies_its_polytope_and_the_true_cones_and_backends_agree() -> None:
    solvers = available_qp_solvers()
    assert {"clarabel", "osqp"} <= set(solvers)
    cfg = MpcConfig(horizon_steps=12)
    qp = QpMpcPlanner(cfg, LIM, VOL, QpOptions())
    tpl = SocpTemplate(cfg, LIM, VOL)
    disc = make_discretisation(cfg.discretisation, cfg.dt_s)
    rng = np.random.default_rng(11)
    for _ in range(3):
        x0, u_last, ref = _random_problem(rng, cfg.horizon_steps, cfg.dt_s)
        sols = {name: qp.solve(x0, u_last, ref, solver=name) for name in solvers}
        base = sols["clarabel"]
        assert base.ok
        for u in base.inputs:
            assert np.all(qp.thrust_G @ u <= qp.thrust_h + 1e-6)
            assert _thrust_ok(u, LIM, tol=1e-6)  # including ||u|| >= u_min: no relaxation gap
        np.testing.assert_allclose(disc.propagate(x0, base.inputs), base.states, atol=1e-6)
        for name, sol in sols.items():
            assert sol.ok, name
            assert sol.objective == pytest.approx(base.objective, rel=1e-5), name
            np.testing.assert_allclose(sol.inputs[0], base.inputs[0], atol=2e-3, err_msg=name)
        # a restriction of the relaxed problem: never better than the SOCP (up to the gamma term's surrogate)
        s = tpl.solve(x0, u_last, reference_ned_m=ref)
        slack = cfg.gamma_weight * cfg.n_input_nodes * LIM.u_max_mps2
        assert base.objective >= _socp_full_objective(s, tpl, ref, u_last, cfg) - slack


def test_qp_mpc_captures_a_constant_velocity_target() -> None:
    g = build_guidance("qp_mpc", Role.PURSUER, {"qp_solver": "clarabel"}, None, VOL)
    t_capture, _ = _fly(g, [-20.0, 0.0, -10.0], [20.0, -10.0, -8.0], [0.0, 2.0, 0.0], dt=0.1, duration_s=20.0)
    assert t_capture < 15.0


_NMPC = build_guidance("nmpc_slsqp", Role.PURSUER, {"horizon_steps": 5}, None, VOL)
_QP = build_guidance("qp_mpc", Role.PURSUER, {"horizon_steps": 10}, None, VOL)


@pytest.mark.parametrize("guidance", [_NMPC, _QP], ids=["nmpc_slsqp", "qp_mpc"])
@settings(max_examples=10, deadline=None)
@given(p=state_p, v=state_v, pt=state_p, vt=state_v, t=st.floats(0.0, 100.0))
def test_property_mpc_baseline_decisions_are_finite_and_inside_the_true_thrust_set(guidance, p, v, pt, vt, t) -> None:  # type: ignore[no-untyped-def]
    """Random states, some outside the hall or above the speed limits (soft constraints) on a law with
    memory: whatever happens, the command is finite and in the true non-convex thrust set, and an unusable
    solve is flagged as a fallback."""
    d = guidance.decide(t, PointMassState(p, v), [PointMassState(pt, vt)], [])
    u0 = d.acceleration_ned_mps2 - GRAVITY_NED_MPS2
    assert _thrust_ok(u0, LIM)
    assert np.all(np.isfinite(d.plan.positions_ned_m)) and np.all(np.isfinite(d.plan.specific_thrust_ned_mps2))
    assert (d.stats.fallback is None) == (not d.stats.status.startswith("fallback"))
    if d.stats.fallback is None:
        np.testing.assert_allclose(d.plan.positions_ned_m[0], p, atol=1e-9)
        for u in d.plan.specific_thrust_ned_mps2:
            assert _thrust_ok(u, LIM, tol=1e-4)


# ------------------------------------------------------------------------------------------ CVXPY cross-check
@pytest.mark.parametrize("discretisation", ["zoh", "foh", "trapezoidal"])
def test_cvxpy_reference_and_native_clarabel_socp_agree(discretisation: str) -> None:
    pytest.importorskip("cvxpy")
    from sitl_peg.guidance.cvxpy_reference import CvxpyPursuerSocp

    cfg = MpcConfig(horizon_steps=10, discretisation=discretisation)
    tpl, ref_prob = SocpTemplate(cfg, LIM, VOL), CvxpyPursuerSocp(cfg, LIM, VOL)
    rng = np.random.default_rng(5)
    for i in range(3):
        x0, u_last, ref = _random_problem(rng, cfg.horizon_steps, cfg.dt_s)
        if i == 2:  # outside the volume and too fast: the soft constraints are active
            x0[:3] = [45.0, 0.0, -10.0]
            x0[3:] = [14.0, 0.0, 0.0]
        ours = tpl.solve(x0, u_last, reference_ned_m=ref)
        theirs = ref_prob.solve(x0, u_last, ref)
        assert ours.ok and theirs.ok
        f_ours = _socp_full_objective(ours, tpl, ref, u_last, cfg)
        assert theirs.objective == pytest.approx(f_ours, rel=1e-6)
        np.testing.assert_allclose(ours.inputs[0], theirs.inputs[0], atol=2e-3)


# ------------------------------------------------------------------------------------------ benchmark smoke
def test_bench_guidance_quick_produces_a_complete_table() -> None:
    from sitl_peg.bench.guidance import LEVELS, SHIPPED_MISSIONS, run

    res = run(quick=True)
    assert res.area == "guidance"
    # the headline: every shipped mission, pursuer and evader, every level, against one program of the same shape
    assert [(r["mission"], r["role"], r["k"]) for r in res.rows] == [
        (m, role, k) for m in SHIPPED_MISSIONS for role in ("pursuer", "evader") for k in LEVELS
    ]
    for r in res.rows:
        for key in ("dec_ms", "dec_p99_ms", "one_ms", "ratio", "programs"):
            assert math.isfinite(r[key]) and r[key] > 0, key
        assert r["programs"] >= 1 and r["n"] >= 10 and r["statuses"]
        assert r["nontight"] >= 0 and r["repaired"] >= 0 and r["cut"] >= 0
    for m in SHIPPED_MISSIONS:
        assert res.summary[f"{m}_games_time_points"] > 0
    for n in (10, 20, 40, 80):
        for key in ("ours_ms", "ours_cpu_ms", "cvxpy_ms"):
            assert math.isfinite(res.summary[f"solve_n{n}_{key}"]) and res.summary[f"solve_n{n}_{key}"] > 0
        assert res.summary[f"solve_n{n}_ours_it"] >= 1
    assert math.isfinite(res.summary["solve_n10_nmpc_ms"])
    for k in (0, 1, 2):
        for mode in ("free", "keepout"):
            assert math.isfinite(res.summary[f"levelk_k{k}_{mode}_median_ms"])
            assert res.summary[f"levelk_k{k}_{mode}_solves"] >= 1
    assert res.summary["levelk_k2_free_min_level_reached"] >= 0
    json_ok = res.to_json()
    assert json_ok["summary"]["qp_backends_available"]
