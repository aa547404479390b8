"""Cooperative keep-out between pursuers (thesis Problem 3, successive convexification).

The keep-out ``||r_k - p_j,k|| >= d`` from teammate j's broadcast plan is non-convex. About the previous
iterate rbar it is replaced by the half-space ``n' (r_k - p_j,k) >= d`` with ``n = (rbar_k - p_j,k) /
||rbar_k - p_j,k||``. Because ``||x|| >= n' x`` for every unit n, the half-space lies inside the true feasible
set: every iterate is keep-out safe (up to the penalised slack), and a trust region ``|r_k - rbar_k| <= rho``
keeps the linearisation meaningful. Iterate until the plan stops moving (bounded iterations).

The thesis writes the constraint with a shape matrix H (``||H (r - p)|| >= 1``); a sphere of radius d is
``H = I / d``, which is what is implemented (the ellipsoidal case changes only the normal).
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from sitl_peg.guidance.socp import PlanOutcome, SocpSolution, SocpTemplate

FloatArray = NDArray[np.float64]


def min_separation_m(positions_ned_m: FloatArray, others_ned_m: FloatArray) -> float:
    """Smallest distance between a trajectory (N, 3) and others (M, N, 3) at equal times (inf if M = 0)."""
    others = np.asarray(others_ned_m, float)
    if others.size == 0:
        return float("inf")
    return float(np.min(np.linalg.norm(others - np.asarray(positions_ned_m, float)[None], axis=2)))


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
) -> PlanOutcome:
    """Pursuer plan tracking ``reference_ned_m`` (N, 3) that keeps ``separation_m`` from teammates (M, N, 3).

    First the plan without keep-out; if it already keeps the separation it is the answer (0 keep-out
    iterations). Otherwise successive convexification about the last iterate, until the positions move less
    than ``tolerance_m`` or ``max_iterations``. ``deadline_s`` (``time.perf_counter`` clock) bounds the loop;
    the last successful iterate is returned.
    """
    solves = ipm = 0
    t_solver = 0.0
    sol = free.solve(x0, u_last, reference_ned_m=reference_ned_m, time_limit_s=max(1e-3, deadline_s - time.perf_counter()))
    solves, ipm, t_solver = 1, sol.iterations, sol.solve_time_s
    if not sol.ok or teammates_ned_m.shape[0] == 0:
        return PlanOutcome(sol, solves, ipm, t_solver)
    if min_separation_m(sol.positions_ned_m[1:], teammates_ned_m) >= separation_m:
        return PlanOutcome(sol, solves, ipm, t_solver)
    best: SocpSolution = sol
    iterations = 0
    rbar = sol.positions_ned_m[1:]
    for _ in range(max_iterations):
        remaining = deadline_s - time.perf_counter()
        if remaining <= 1e-3:
            break
        nxt = constrained.solve(
            x0,
            u_last,
            reference_ned_m=reference_ned_m,
            linearisation_ned_m=rbar,
            keepout_plans_ned_m=teammates_ned_m,
            keepout_separation_m=separation_m,
            trust_radius_m=trust_radius_m,
            time_limit_s=remaining,
        )
        solves += 1
        ipm += nxt.iterations
        t_solver += nxt.solve_time_s
        if not nxt.ok:
            break
        iterations += 1
        best = nxt
        step = float(np.max(np.abs(nxt.positions_ned_m[1:] - rbar)))
        rbar = nxt.positions_ned_m[1:]
        if step < tolerance_m:
            break
    return PlanOutcome(best, solves, ipm, t_solver, keepout_iterations=iterations)
