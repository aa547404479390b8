"""The Clarabel SOCP: update path vs fresh build, constraints on every solution, relaxation tightness and its
repair, soft constraints, the evader's minorize-maximize iterations and the keep-out convexification."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance.evader import EvaderPlanner, true_objective
from sitl_peg.guidance.keepout import min_separation_continuous_m, min_separation_m
from sitl_peg.guidance.problem import (
    MpcConfig,
    VehicleLimits,
    check_plan,
    hover_input,
    make_discretisation,
    tighten_thrust,
)
from sitl_peg.guidance.pursuer import PursuerPlanner
from sitl_peg.guidance.socp import SocpTemplate

VOL = EngagementVolume((-25.0, -25.0, -15.0), (25.0, 25.0, -2.0))
LIM = VehicleLimits()
CFG = MpcConfig(time_budget_s=1.0)
TOL = 1e-5


def _scenario(rng: np.random.Generator, cfg: MpcConfig = CFG) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random measured state inside the volume and a constant-velocity reference to track."""
    x0 = np.concatenate([rng.uniform(VOL.lower + 2, VOL.upper - 2), rng.uniform(-3, 3, 3) * [1, 1, 0.3]])
    p = rng.uniform(VOL.lower + 2, VOL.upper - 2)
    v = rng.uniform(-4, 4, 3) * [1, 1, 0.3]
    ref = np.clip(p + cfg.dt_s * np.arange(1, cfg.horizon_steps + 1)[:, None] * v, VOL.lower, VOL.upper)
    u_last = hover_input() + rng.normal(0, 1, 3)
    return x0, ref, u_last


def test_update_path_matches_a_fresh_build() -> None:
    rng = np.random.default_rng(0)
    reused = SocpTemplate(CFG, LIM, VOL)
    for _ in range(6):
        x0, ref, u_last = _scenario(rng)
        a = reused.solve(x0, u_last, reference_ned_m=ref)
        b = SocpTemplate(CFG, LIM, VOL).solve(x0, u_last, reference_ned_m=ref)
        assert a.ok and b.ok
        np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-5)
        assert a.objective == pytest.approx(b.objective, rel=1e-6, abs=1e-6)


def test_update_path_matches_fresh_build_with_varying_normals() -> None:
    """The keep-out normals live in A: updating A's data must equal building with those values."""
    rng = np.random.default_rng(1)
    reused = SocpTemplate(CFG, LIM, VOL, n_keepout=2, trust_region=True)
    for _ in range(4):
        x0, ref, u_last = _scenario(rng)
        rbar = make_discretisation("zoh", CFG.dt_s).propagate(x0, np.tile(hover_input(), (CFG.horizon_steps, 1)))[1:, :3]
        mates = rbar[None] + rng.normal(0, 1.5, (2, 1, 3))
        kw = {
            "reference_ned_m": ref,
            "linearisation_ned_m": rbar,
            "keepout_plans_ned_m": mates,
            "keepout_separation_m": 2.0,
            "trust_radius_m": 3.0,
        }
        a = reused.solve(x0, u_last, **kw)
        b = SocpTemplate(CFG, LIM, VOL, n_keepout=2, trust_region=True).solve(x0, u_last, **kw)
        assert a.ok and b.ok
        np.testing.assert_allclose(a.inputs, b.inputs, atol=5e-4)  # solver tolerance, inputs ~10 m/s^2
        assert a.objective == pytest.approx(b.objective, rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("kind", ["zoh", "foh", "trapezoidal"])
def test_every_solution_satisfies_the_relaxed_constraints(kind: str) -> None:
    cfg = MpcConfig(time_budget_s=1.0, discretisation=kind)
    tpl = SocpTemplate(cfg, LIM, VOL)
    disc = make_discretisation(kind, cfg.dt_s)
    rng = np.random.default_rng(2)
    for _ in range(10):
        x0, ref, u_last = _scenario(rng, cfg)
        sol = tpl.solve(x0, u_last, reference_ned_m=ref)
        assert sol.status == "solved"
        U, G = sol.inputs, sol.gamma
        norms = np.linalg.norm(U, axis=1)
        assert np.all(norms <= G + TOL)
        assert np.all(G <= LIM.u_max_mps2 + TOL) and np.all(G >= LIM.u_min_mps2 - TOL)
        assert np.all(G * LIM.cos_tilt <= -U[:, 2] + TOL)  # NED tilt cone
        rep = check_plan(sol.positions_ned_m, sol.velocities_ned_mps, U, LIM, VOL, disc)
        assert rep.dynamics_residual < 1e-6
        assert rep.thrust_above_max_mps2 < TOL and rep.tilt_excess_rad < 1e-4
        assert rep.horizontal_speed_excess_mps < TOL and rep.vertical_speed_excess_mps < TOL
        assert rep.volume_breach_m < TOL  # feasible start: the soft bounds stay hard


def test_relaxation_is_tight_where_the_lower_bound_is_inactive_and_the_gap_is_repaired() -> None:
    """Lossless convexification: ||u_k|| = Gamma_k wherever Gamma_k > u_min. With a tracking objective the
    relaxation can still leave ||u_k|| < Gamma_k = u_min (a pursuer diving onto a target below it); the gap is
    reported and the repair puts every input back into the true non-convex set."""
    tpl = SocpTemplate(CFG, LIM, VOL)
    rng = np.random.default_rng(3)
    gaps = 0
    for i in range(30):
        x0, ref, u_last = _scenario(rng)
        if i % 2 == 0:  # a dive: target well below (NED +z), vehicle climbing
            x0[2], x0[5] = -14.0, -2.0
            ref[:, 2] = -2.5
        sol = tpl.solve(x0, u_last, reference_ned_m=ref)
        assert sol.ok
        norms = np.linalg.norm(sol.inputs, axis=1)
        above = sol.gamma > LIM.u_min_mps2 + 1e-3
        assert np.all(sol.gamma[above] - norms[above] < 1e-2)  # IPM tolerance on a flat optimum
        gap = np.max(sol.gamma - norms)
        assert sol.relaxation_gap_mps2 == pytest.approx(max(0.0, gap), abs=1e-12)
        if sol.relaxation_gap_mps2 > 1e-3:
            gaps += 1
            assert np.all(np.isclose(sol.gamma[norms < LIM.u_min_mps2 - 1e-3], LIM.u_min_mps2, atol=1e-4))
        U, shortfall = tighten_thrust(sol.inputs, LIM)
        assert shortfall == pytest.approx(max(0.0, float(np.max(LIM.u_min_mps2 - norms))), abs=1e-12)
        rep = check_plan(sol.positions_ned_m, sol.velocities_ned_mps, U, LIM, VOL)
        assert rep.thrust_below_min_mps2 == 0.0 and rep.thrust_above_max_mps2 < TOL and rep.tilt_excess_rad < 1e-4
    assert gaps > 0, "the dive scenarios are meant to exercise a non-tight relaxation"


def test_soft_volume_keeps_a_vehicle_outside_feasible_and_brings_it_back() -> None:
    tpl = SocpTemplate(CFG, LIM, VOL)
    x0 = np.array([30.0, 0.0, -8.0, 4.0, 0.0, 0.0])  # 5 m outside the north wall, still flying away
    sol = tpl.solve(x0, hover_input(), reference_ned_m=np.tile([35.0, 0.0, -8.0], (CFG.horizon_steps, 1)))
    assert sol.ok and sol.max_volume_slack_m > 0.0
    r = sol.positions_ned_m
    assert r[-1, 0] < r[0, 0]  # heads back in although the reference is outside
    assert r[-1, 0] <= VOL.upper[0] + 0.5  # back within the margin-shifted wall (plus tolerance) by the end


def test_absurd_speed_is_handled_by_the_speed_slack() -> None:
    tpl = SocpTemplate(CFG, LIM, VOL)
    x0 = np.array([0.0, 0.0, -8.0, 25.0, 0.0, 0.0])
    sol = tpl.solve(x0, hover_input(), reference_ned_m=np.zeros((CFG.horizon_steps, 3)) + [0, 0, -8.0])
    assert sol.ok and sol.max_speed_slack_mps > 0.0
    vh = np.linalg.norm(sol.velocities_ned_mps[:, :2], axis=1)
    assert np.all(np.diff(vh) <= 1e-6)  # decelerates monotonically towards the limit


def test_time_limit_is_reported_not_garbage() -> None:
    tpl = SocpTemplate(MpcConfig(horizon_steps=80, time_budget_s=1.0), LIM, VOL)
    x0, ref, u_last = _scenario(np.random.default_rng(4), MpcConfig(horizon_steps=80))
    sol = tpl.solve(x0, u_last, reference_ned_m=ref, time_limit_s=1e-5)
    assert not sol.ok and sol.status == "time_limit"


def test_nan_data_is_rejected_before_the_solver() -> None:
    tpl = SocpTemplate(CFG, LIM, VOL)
    x0, ref, u_last = _scenario(np.random.default_rng(5))
    x0[0] = np.nan
    sol = tpl.solve(x0, u_last, reference_ned_m=ref)
    assert not sol.ok and sol.status == "invalid_input"


def test_evader_mm_iterations_improve_the_true_objective() -> None:
    """F(z) = sum_k w_k min_j ||r_k - p_jk|| - costs never decreases over minorize-maximize iterations, and the
    result is farther from the pursuers than the constant-velocity rollout it started from."""
    rng = np.random.default_rng(6)
    planner = EvaderPlanner(CFG, LIM, VOL)
    disc = make_discretisation("zoh", CFG.dt_s)
    for _ in range(5):
        x0 = np.concatenate([rng.uniform(VOL.lower + 4, VOL.upper - 4), rng.uniform(-2, 2, 3) * [1, 1, 0.2]])
        start = disc.propagate(x0, np.tile(hover_input(), (CFG.horizon_steps, 1)))[1:, :3]
        pursuers = np.stack([start + rng.normal(0, 3, 3) for _ in range(2)])
        out = planner.plan(x0, hover_input(), pursuers, start, iterations=6, trust_radius_m=2.0, tolerance=0.0)
        assert out.ok and len(out.objective_history) >= 2
        hist = np.array(out.objective_history)
        assert np.all(np.diff(hist) >= -1e-4 * np.maximum(1.0, np.abs(hist[:-1])))
        d_start = np.min(np.linalg.norm(pursuers - start[None], axis=2), axis=0).sum()
        d_end = np.min(np.linalg.norm(pursuers - out.solution.positions_ned_m[1:][None], axis=2), axis=0).sum()
        assert d_end > d_start
        rep = check_plan(out.solution.positions_ned_m, out.solution.velocities_ned_mps, out.solution.inputs, LIM, VOL)
        assert rep.volume_breach_m < 1e-4 and rep.thrust_above_max_mps2 < TOL
        assert true_objective(out.solution, planner.template(2), pursuers) == pytest.approx(hist[-1])


def test_keepout_iterations_separate_a_pursuer_from_a_teammate_in_its_way() -> None:
    planner = PursuerPlanner(CFG, LIM, VOL)
    x0 = np.array([-10.0, 0.0, -8.0, 0.0, 0.0, 0.0])
    target = np.tile([10.0, 0.0, -8.0], (CFG.horizon_steps, 1))
    free = planner.plan(x0, hover_input(), target)
    mate = np.tile([-6.0, 0.0, -8.0], (1, CFG.horizon_steps, 1))  # hovering on the straight line
    assert min_separation_m(free.solution.positions_ned_m[1:], mate) < 2.0
    out = planner.plan(x0, hover_input(), target, mate, separation_m=2.0, trust_radius_m=3.0, keepout_max_iterations=8)
    assert out.ok and 1 <= out.keepout_iterations <= 8 and out.solves == out.keepout_iterations + 1
    assert min_separation_m(out.solution.positions_ned_m[1:], mate) >= 2.0 - 1e-3
    assert out.solution.max_keepout_slack_m < 1e-4
    assert out.solution.positions_ned_m[-1, 0] > -4.0  # still makes progress past the teammate


def _crossing_teammate(speed_east_mps: float, n: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A teammate crossing the pursuer's straight path (-10 -> +10 north) at (-4, *, -8), east at constant speed."""
    t = dt_s * np.arange(n + 1)
    path = np.stack([np.full(n + 1, -4.0), -6.0 + speed_east_mps * t, np.full(n + 1, -8.0)], axis=1)
    return path[0][None], path[1:][None]


def test_keepout_holds_between_the_plan_points_of_a_fast_crossing_teammate() -> None:
    """At 12 m/s relative speed a teammate moves 1.2 m per step: half-spaces at the points alone let the
    interpolated segments cut the keep-out sphere; the segment constraints keep the whole path clear."""
    planner = PursuerPlanner(CFG, LIM, VOL)
    N, dt = CFG.horizon_steps, CFG.dt_s
    x0 = np.array([-10.0, 0.0, -8.0, 8.0, 0.0, 0.0])
    target = np.tile([10.0, 0.0, -8.0], (N, 1))
    start, mate = _crossing_teammate(6.0, N, dt)
    out = planner.plan(x0, hover_input(), target, mate, 2.0, 3.0, 8, 0.05, teammates_start_ned_m=start)
    assert out.ok and out.keepout_iterations >= 1 and out.keepout_status in ("converged", "unconverged")
    own = out.solution.positions_ned_m
    others = np.concatenate([start[:, None], mate], axis=1)
    sep = min_separation_continuous_m(own, others)
    assert sep >= 2.0 - 1e-3 and sep == pytest.approx(out.min_separation_m)
    # dense check through the same interpolation the orchestrator uses
    tau = np.linspace(0.0, N, 40 * N + 1)
    k = np.minimum(tau.astype(int), N - 1)
    a = (tau - k)[:, None]
    dense = lambda P: (1 - a) * P[k] + a * P[k + 1]
    assert np.min(np.linalg.norm(dense(own) - dense(others[0]), axis=1)) >= 2.0 - 1e-3


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    mate_p=st.tuples(st.floats(-6, 6), st.floats(-6, 6), st.floats(-11, -5)),
    mate_v=st.tuples(st.floats(-8, 8), st.floats(-8, 8), st.floats(-1, 1)),
    own_v=st.tuples(st.floats(-6, 6), st.floats(-6, 6), st.floats(-1, 1)),
)
def test_property_keepout_plans_keep_clear_in_continuous_time(mate_p, mate_v, own_v) -> None:  # type: ignore[no-untyped-def]
    """Whenever the keep-out reports success (converged or stopped early but safe) the piecewise-linear plan
    keeps the separation from the teammate's piecewise-linear plan at every instant, not just at the points."""
    N, dt = CFG.horizon_steps, CFG.dt_s
    t = dt * np.arange(N + 1)[:, None]
    path = np.asarray(mate_p) + t * np.asarray(mate_v)
    x0 = np.array([-9.0, 0.0, -8.0, *own_v])
    if np.linalg.norm(path[0] - x0[:3]) < 2.5:
        return
    planner = PursuerPlanner(CFG, LIM, VOL)
    target = np.tile([9.0, 0.0, -8.0], (N, 1))
    out = planner.plan(x0, hover_input(), target, path[1:][None], 2.0, 3.0, 8, 0.05, teammates_start_ned_m=path[:1])
    assert out.ok
    sep = min_separation_continuous_m(out.solution.positions_ned_m, path[None])
    if out.keepout_status in ("not_needed", "converged", "unconverged"):
        assert sep >= 2.0 - 1e-3
    else:
        assert out.keepout_status == "violated" and sep == pytest.approx(out.min_separation_m)


def _teammate_in_the_way() -> tuple[PursuerPlanner, np.ndarray, np.ndarray, np.ndarray]:
    """A pursuer hovering at x = -10 m tracking a target at x = +10 m, with a teammate hovering on the line at -6 m."""
    N = CFG.horizon_steps
    x0 = np.array([-10.0, 0.0, -8.0, 0.0, 0.0, 0.0])
    target = np.tile([10.0, 0.0, -8.0], (N, 1))
    mate = np.tile([-6.0, 0.0, -8.0], (1, N, 1))
    return PursuerPlanner(CFG, LIM, VOL), x0, target, mate


def test_keepout_iteration_limit_is_flagged_and_returns_the_least_violating_iterate() -> None:
    """One iteration inside a 0.1 m trust region cannot clear a teammate hovering on the path: the result says
    so instead of "solved", and it is the iterate farthest from the teammate, not the free plan."""
    planner, x0, target, mate = _teammate_in_the_way()
    free = planner.plan(x0, hover_input(), target)
    sep_free = min_separation_continuous_m(free.solution.positions_ned_m[1:], mate)
    assert sep_free < 1.7
    out = planner.plan(x0, hover_input(), target, mate, 2.0, trust_radius_m=0.1, keepout_max_iterations=1)
    assert out.keepout_iterations == 1 and out.keepout_status == "violated"
    sep = min_separation_continuous_m(out.solution.positions_ned_m[1:], mate)
    assert sep == pytest.approx(out.min_separation_m) and sep_free < sep < 2.0
    # the same geometry with room to converge is reported as converged and keeps clear
    ok = planner.plan(x0, hover_input(), target, mate, 2.0, trust_radius_m=3.0, keepout_max_iterations=10)
    assert ok.keepout_status == "converged" and ok.min_separation_m >= 2.0 - 1e-3


def test_keepout_with_its_deadline_already_passed_still_runs_one_iteration() -> None:
    """A starved machine (deadline gone before the keep-out starts) must not hand back the colliding free plan:
    the first keep-out iteration always runs, and stopping after it is flagged as unconverged."""
    planner, x0, target, mate = _teammate_in_the_way()
    out = planner.plan(
        x0, hover_input(), target, mate, 2.0, 3.0, keepout_max_iterations=8, deadline_s=time.perf_counter() - 1.0
    )
    assert out.ok and out.keepout_iterations == 1
    assert out.keepout_status == "unconverged"
    assert min_separation_continuous_m(out.solution.positions_ned_m[1:], mate) >= 2.0 - 1e-3


def test_keepout_warm_started_from_the_carried_plan_skips_the_free_plan() -> None:
    """Real-time iteration of the keep-out: started about the previous (converged, safe) plan, the iterations need
    neither the plan that ignores the teammate nor more steps than the cold sequence, and the answer keeps clear."""
    planner, x0, target, mate = _teammate_in_the_way()
    cold = planner.plan(x0, hover_input(), target, mate, 2.0, 3.0, keepout_max_iterations=10)
    assert cold.keepout_status == "converged" and not cold.warm_started
    warm = planner.plan(x0, hover_input(), target, mate, 2.0, 3.0, keepout_max_iterations=10,
                        warm_start_ned_m=cold.solution.positions_ned_m[1:])
    assert warm.warm_started and warm.keepout_status == "converged" and warm.solves == warm.keepout_iterations
    assert warm.solves < cold.solves and warm.min_separation_m >= 2.0 - 1e-3


def test_keepout_real_time_iteration_refines_a_carried_plan_once_and_says_it_is_unconverged() -> None:
    """With ``warm_iterations = 1`` a carried plan gets one keep-out step when that step keeps the separation:
    one program, reported unconverged while the step still moved the plan by more than the tolerance. A carried
    plan straight through the teammate, in a trust region too small to clear it in one step, keeps iterating
    from the carried plan (no free plan) until an iterate keeps the separation."""
    planner, x0, target, mate = _teammate_in_the_way()
    first = planner.plan(x0, hover_input(), target, mate, 2.0, 3.0, keepout_max_iterations=1)
    assert first.keepout_status == "unconverged"
    once = planner.plan(x0, hover_input(), target, mate, 2.0, 3.0, keepout_max_iterations=10,
                        warm_start_ned_m=first.solution.positions_ned_m[1:], warm_iterations=1)
    assert once.warm_started and once.solves == once.keepout_iterations == 1
    assert once.keepout_status == "unconverged" and once.min_separation_m >= 2.0 - 1e-3
    through = planner.plan(x0, hover_input(), target).solution.positions_ned_m[1:]
    out = planner.plan(x0, hover_input(), target, mate, 2.0, trust_radius_m=0.3, keepout_max_iterations=10,
                       warm_start_ned_m=through, warm_iterations=1)
    assert out.warm_started and out.solves == out.keepout_iterations > 1
    assert out.min_separation_m >= 2.0 - 1e-3


def test_keepout_warm_start_that_finds_no_safe_plan_falls_back_to_the_cold_sequence() -> None:
    """A carried plan straight through the teammate (the free plan) inside a 0.1 m trust region gives no safe
    iterate in one step: the cold sequence (free plan, then iterations from it) runs after it, and says so."""
    planner, x0, target, mate = _teammate_in_the_way()
    through = planner.plan(x0, hover_input(), target).solution.positions_ned_m[1:]
    out = planner.plan(x0, hover_input(), target, mate, 2.0, trust_radius_m=0.1, keepout_max_iterations=1,
                       warm_start_ned_m=through)
    assert out.warm_started and out.solves == 3 and out.keepout_iterations == 2  # warm step, free plan, one cold step
    assert out.keepout_status in ("violated", "unconverged")
    assert out.min_separation_m == pytest.approx(min_separation_continuous_m(out.solution.positions_ned_m[1:], mate))


def test_keepout_headway_slows_the_approach_to_a_teammate_and_is_off_at_zero() -> None:
    """Flying at 5 m/s straight at a hovering teammate: the keep-out alone lets the plan arrive at the 2 m
    separation at speed; with a 0.6 s headway the plan slows down earlier and keeps more than 2 m (measured 2.00
    against 2.78 m, first-step speed 5.5 against 4.3 m/s). At 0 s the template has no headway rows."""
    N = CFG.horizon_steps
    x0 = np.array([-10.0, 0.0, -8.0, 5.0, 0.0, 0.0])
    target = np.tile([10.0, 0.0, -8.0], (N, 1))
    mate = np.tile([-5.0, 0.3, -8.0], (1, N, 1))
    plain = PursuerPlanner(CFG, LIM, VOL)
    headway = PursuerPlanner(replace(CFG, keepout_headway_s=0.6), LIM, VOL)
    assert plain.keepout_template(1).n_var + N == headway.keepout_template(1).n_var
    outs = [p.plan(x0, hover_input(), target, mate, 2.0, 3.0, keepout_max_iterations=10, teammates_start_ned_m=mate[:, 0])
            for p in (plain, headway)]  # fmt: skip
    assert all(o.ok and o.min_separation_m >= 2.0 - 1e-3 for o in outs)
    assert outs[1].min_separation_m > outs[0].min_separation_m + 0.5
    assert outs[1].solution.states[1, 3] < outs[0].solution.states[1, 3] - 0.5
