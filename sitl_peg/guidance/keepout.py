"""Cooperative keep-out between pursuers (thesis Problem 3, successive convexification), in continuous time.

The keep-out ``||r(t) - p_j(t)|| >= d`` from teammate j's broadcast plan is non-convex. Plans are flown as the
orchestrator samples them (:meth:`~sitl_peg.guidance.base.Plan.sample`): positions linear between the plan
points, so the relative position ``x(t) = r(t) - p_j(t)`` is piecewise linear with knots ``x_k``. About the
previous iterate rbar, every segment k -> k+1 gets the normal m_k towards its point closest to the origin
(:func:`~sitl_peg.guidance.socp.segment_normals`) and both of its end points must satisfy ``m_k' x >= d``. A
half-space is convex, so the whole segment lies in it, and ``||x|| >= m_k' x`` makes it keep-out safe:

    with zero keep-out slack, ``||x(t)|| >= d`` for every t on [t0 + dt, t0 + N dt], and on [t0, t0 + dt]
    too when the measured state itself satisfies ``m_0' x_0 >= d``.

The bound is exact when the teammate's plan has its knots on this vehicle's grid; with staggered replanning
phases the teammate's sampled path deviates from the chord by at most ``a_mate dt^2 / 4`` (its change of
velocity across one knot), ~0.04 m at 17 m/s^2 and dt = 0.1 s. Because the segment half-space contains the
segment of rbar whenever rbar keeps clear, every safe iterate stays feasible for the next one, and a trust
region ``|r_k - rbar_k| <= rho`` keeps the linearisation meaningful.

Honesty under load: the loop is bounded by ``max_iterations`` first; the wall-clock deadline is only a guard
after the first keep-out iteration, which always runs (its solver gets at least the full budget). The result
reports whether it converged and the true continuous-time separation; when the iterations stop early the
safest iterate is returned (the last one keeping the separation, else the one with the largest separation)
and flagged (:attr:`PlanOutcome.keepout_status`).

The thesis writes the constraint with a shape matrix H (``||H (r - p)|| >= 1``); a sphere of radius d is
``H = I / d``, which is what is implemented (the ellipsoidal case changes only the normal).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from sitl_peg.guidance import budget as budget_clock
from sitl_peg.guidance.socp import PlanOutcome, SocpSolution, SocpTemplate

FloatArray = NDArray[np.float64]

#: a plan counts as keeping the separation if it is at most this much short (solver tolerance, metres)
SEPARATION_TOLERANCE_M = 1e-3


def min_separation_m(positions_ned_m: FloatArray, others_ned_m: FloatArray) -> float:
    """Smallest distance between a trajectory (N, 3) and others (M, N, 3) at equal times (inf if M = 0)."""
    others = np.asarray(others_ned_m, float)
    if others.size == 0:
        return float("inf")
    return float(np.min(np.linalg.norm(others - np.asarray(positions_ned_m, float)[None], axis=2)))


def min_separation_continuous_m(positions_ned_m: FloatArray, others_ned_m: FloatArray) -> float:
    """Smallest distance between trajectories linearly interpolated between common knots: own (K, 3) and
    others (M, K, 3). Exact for the piecewise-linear paths (closest point of each relative segment)."""
    others = np.asarray(others_ned_m, float)
    if others.size == 0:
        return float("inf")
    x = np.asarray(positions_ned_m, float)[None] - others  # (M, K, 3)
    if x.shape[1] == 1:
        return float(np.min(np.linalg.norm(x, axis=2)))
    a, e = x[:, :-1], np.diff(x, axis=1)
    ee = np.einsum("mki,mki->mk", e, e)
    t = np.clip(-np.einsum("mki,mki->mk", a, e) / np.maximum(ee, 1e-12), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[..., None] * e, axis=2)))


def plan_separation_m(positions_ned_m: FloatArray, mates_ned_m: FloatArray, separation_m: float) -> float:
    """Continuous-time separation of a plan (K, 3) from teammates' plans (M, K, 3) on the same instants k = 0..,
    judged from the first plan point on when the measured start (k = 0) is already closer than ``separation_m``
    to a teammate (no plan can change where the vehicle is now)."""
    own = np.asarray(positions_ned_m, float)
    others = np.asarray(mates_ned_m, float)
    if others.shape[0] == 0:
        return float("inf")
    if float(np.min(np.linalg.norm(others[:, 0] - own[None, 0], axis=1))) < separation_m:
        own, others = own[1:], others[:, 1:]
    return min_separation_continuous_m(own, others)


def _least_violating_key(solution: SocpSolution, separation_m: float) -> tuple[float, float]:
    """Order of the least-violating choice: first the volume (leaving the hall is a lost point as surely as
    a collision, and the volume is the one constraint the plan alone controls), then the separation. Volume
    slacks within 1 cm count as equal so that solver noise does not override the separation."""
    return (-round(solution.max_volume_slack_m / 0.01), separation_m)


def plan_with_keepout(
    free: SocpTemplate,
    constrained: SocpTemplate,
    x0: FloatArray,
    u_last: FloatArray,
    reference_ned_m: FloatArray,
    teammates_ned_m: FloatArray,
    separation_m: float,
    trust_radius_m: float,
    max_iterations: int,
    tolerance_m: float,
    deadline_s: float,
    teammates_start_ned_m: FloatArray | None = None,
    warm_start_ned_m: FloatArray | None = None,
    warm_iterations: int | None = None,
) -> PlanOutcome:
    """Pursuer plan tracking ``reference_ned_m`` (N, 3) that keeps ``separation_m`` from teammates (M, N, 3) at
    k = 1..N (``teammates_start_ned_m`` (M, 3) at k = 0, for the first segment) in continuous time.

    First the plan without keep-out; if it already keeps the separation it is the answer (0 keep-out
    iterations, ``keepout_status = "not_needed"``). Otherwise successive convexification about the last
    iterate until the positions move less than ``tolerance_m`` with no keep-out slack ("converged"), or
    ``max_iterations`` or the ``deadline_s`` guard (on the :mod:`~sitl_peg.guidance.budget` clock, checked from the second
    iteration on) stop it ("unconverged" if the returned plan keeps the separation, "violated" if not).

    ``warm_start_ned_m`` (N, 3), the previous decision's plan carried forward while the keep-out was active
    (real-time iteration): the iterations start about it, without the plan that ignores the teammates. If none of
    them keeps the separation, the cold sequence above runs after them (within the same guard). It rarely finds a
    safe plan there (1 of 33 such squeezes in the bench's games) but gives a better least-violating one: without
    it (only the free plan after the carried one) the least distance between two pursuers over 30 three_vs_one
    games fell from 1.23 to 0.99 m and the least-violating plans rose from 7.7 to 8.5 % of the decisions.
    ``warm_iterations``: the iterations from the carried plan end after this many once an iterate keeps the
    separation (one refinement per decision; the linearisation carries on to the next), reported ``"unconverged"``
    unless that step also met the tolerance; an iterate that misses the separation goes on up to
    ``max_iterations``. None: up to ``max_iterations``, as the cold sequence.
    """
    budget = free.config.time_budget_s
    mates = np.asarray(teammates_ned_m, float)
    starts = None if teammates_start_ned_m is None else np.asarray(teammates_start_ned_m, float)
    solves = ipm = 0
    t_solver = 0.0

    def separation(s: SocpSolution) -> float:
        if starts is None:
            return min_separation_continuous_m(s.positions_ned_m[1:], mates)
        return plan_separation_m(s.positions_ned_m, np.concatenate([starts[:, None, :], mates], axis=1), separation_m)

    def iterate(rbar: FloatArray, best: SocpSolution | None, best_sep: float, first: bool, safe_after: int) -> tuple[
        tuple[SocpSolution, float] | None, SocpSolution | None, float, int, bool
    ]:
        """Successive convexification from ``rbar``: (last safe iterate, least violating, its separation,
        iterations, converged); a safe iterate ends it from the ``safe_after``-th iteration on."""
        nonlocal solves, ipm, t_solver
        last_safe: tuple[SocpSolution, float] | None = None
        iterations = 0
        converged = False
        for _ in range(max_iterations):
            remaining = deadline_s - budget_clock.now_s()
            if (iterations >= 1 or not first) and remaining <= 1e-3:
                break  # the guard: the first keep-out iteration always runs
            nxt = constrained.solve(
                x0,
                u_last,
                reference_ned_m=reference_ned_m,
                linearisation_ned_m=rbar,
                keepout_plans_ned_m=mates,
                keepout_separation_m=separation_m,
                trust_radius_m=trust_radius_m,
                time_limit_s=max(remaining, budget if iterations == 0 and first else 1e-3),
                keepout_start_ned_m=starts,
            )
            solves += 1
            ipm += nxt.iterations
            t_solver += nxt.solve_time_s
            if not nxt.ok:
                break
            iterations += 1
            sep = separation(nxt)
            if sep >= separation_m - SEPARATION_TOLERANCE_M:
                last_safe = (nxt, sep)
            if best is None or _least_violating_key(nxt, sep) > _least_violating_key(best, best_sep):
                best, best_sep = nxt, sep
            step = float(np.max(np.abs(nxt.positions_ned_m[1:] - rbar)))
            rbar = nxt.positions_ned_m[1:]
            if step < tolerance_m and nxt.max_keepout_slack_m <= SEPARATION_TOLERANCE_M:
                converged = last_safe is not None and last_safe[0] is nxt
                break
            if iterations >= safe_after and last_safe is not None and last_safe[0] is nxt:
                break
        return last_safe, best, best_sep, iterations, converged

    def outcome(last_safe: tuple[SocpSolution, float] | None, best: SocpSolution, best_sep: float, iterations: int,
                converged: bool, warm: bool) -> PlanOutcome:
        if last_safe is not None:
            chosen, chosen_sep = last_safe
            status = "converged" if converged else "unconverged"
        else:
            chosen, chosen_sep, status = best, best_sep, "violated"
        out = PlanOutcome(chosen, solves, ipm, t_solver, keepout_iterations=iterations)
        early = converged and iterations < max_iterations
        return replace(out, keepout_status=status, min_separation_m=chosen_sep, converged_early=early, warm_started=warm)

    warm_steps = 0
    warm_best: SocpSolution | None = None
    warm_sep = -math.inf
    warm = warm_start_ned_m is not None and mates.shape[0] > 0
    if warm:
        assert warm_start_ned_m is not None
        last_safe, warm_best, warm_sep, warm_steps, converged = iterate(
            np.asarray(warm_start_ned_m, float), None, -math.inf, True,
            max_iterations if warm_iterations is None else warm_iterations,
        )
        if last_safe is not None and warm_best is not None:
            return outcome(last_safe, warm_best, warm_sep, warm_steps, converged, warm=True)
        # no safe iterate from the carried plan: the cold sequence (its failed steps stay counted)

    sol = free.solve(x0, u_last, reference_ned_m=reference_ned_m, time_limit_s=max(budget, deadline_s - budget_clock.now_s()))
    solves += 1
    ipm += sol.iterations
    t_solver += sol.solve_time_s
    if not sol.ok or mates.shape[0] == 0:
        if sol.ok or warm_best is None:
            return PlanOutcome(sol, solves, ipm, t_solver, keepout_iterations=warm_steps, warm_started=warm)
        return outcome(None, warm_best, warm_sep, warm_steps, False, warm=True)
    sep_free = separation(sol)
    if sep_free >= separation_m - SEPARATION_TOLERANCE_M:
        return PlanOutcome(sol, solves, ipm, t_solver, keepout_iterations=warm_steps, min_separation_m=sep_free, warm_started=warm)
    best, best_sep = sol, sep_free
    if warm_best is not None and _least_violating_key(warm_best, warm_sep) > _least_violating_key(best, best_sep):
        best, best_sep = warm_best, warm_sep
    last_safe, best_it, best_sep, iterations, converged = iterate(sol.positions_ned_m[1:], best, best_sep, not warm, max_iterations)
    assert best_it is not None
    return outcome(last_safe, best_it, best_sep, warm_steps + iterations, converged, warm=warm)
