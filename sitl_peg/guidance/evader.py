"""The evader's MPC: maximise the distance to the pursuers' predicted positions, a non-convex objective,
by minorize-maximize (successive linearisation with a trust region).

True objective (to be maximised) over a dynamically feasible plan z:

    F(z) = sum_k w_k min_j ||r_k - p_j,k||  -  r sum_k ||Delta u_k||^2  -  (Gamma and slack penalties)

Every norm is convex, so about the previous plan rbar, ``||r_k - p_j,k|| >= n_jk' (r_k - p_j,k)`` with
``n_jk = (rbar_k - p_j,k) / ||rbar_k - p_j,k||``, with equality at rbar. Replacing the distances by these
linear minorants (the min of them through an epigraph variable) gives a concave surrogate G(z | rbar) with
``G <= F`` everywhere and ``G(rbar | rbar) = F(rbar)``. Maximising G over the convex feasible set (an SOCP on
the same template as the pursuer) therefore never decreases F once rbar is itself a feasible plan:
``F(z+) >= G(z+ | rbar) >= G(rbar | rbar) = F(rbar)``. The trust region keeps each step where the linearisation
is informative: the box ``|r_k - rbar_k| <= rho`` contains rbar, and the proximal term ``(mu_k / 2) ||r_k -
rbar_k||^2`` (``proximal=True``, see :mod:`~sitl_peg.guidance.socp`) is >= 0 and vanishes at rbar, so the
argument holds for both. The volume keeps the evader honest: its soft bounds carry an exact penalty far above
the unit gradient of the distance. With several hypotheses per pursuer (targets (M, H, N, 3)) the distance to
pursuer j is the mean over them, a mean of convex norms, minorized by the mean of their linearisations.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance import budget as budget_clock
from sitl_peg.guidance.problem import MpcConfig, VehicleLimits
from sitl_peg.guidance.socp import PlanOutcome, SocpSolution, SocpTemplate

FloatArray = NDArray[np.float64]


def true_objective(solution: SocpSolution, template: SocpTemplate, pursuers_ned_m: FloatArray) -> float:
    """F(z) above for a solved evader plan, up to a constant independent of z (``r ||u_last||^2``):
    ``sum_k w_k min_j ||r_k - p_jk|| - C(z)`` with C the control and penalty costs the template reports (with
    hypotheses per pursuer, (M, H, N, 3), the distance to pursuer j is the mean over its hypotheses)."""
    P = np.asarray(pursuers_ned_m, float).reshape(template.n_targets, -1, template.N, 3)
    d = np.min(np.mean(np.linalg.norm(P - solution.positions_ned_m[1:][None, None], axis=3), axis=1), axis=0)
    return float(np.sum(template.step_weights * d)) - solution.penalty_cost


class EvaderPlanner:
    """Plans for one evader facing M pursuers (templates per M, built on first use).

    ``proximal``: the trust region is the proximal term of :mod:`~sitl_peg.guidance.socp` (radius = the
    ``trust_radius_m`` of :meth:`plan`) instead of hard box rows; see there."""

    def __init__(self, config: MpcConfig, limits: VehicleLimits, volume: EngagementVolume, proximal: bool = False) -> None:
        self.config, self.limits, self.volume, self.proximal = config, limits, volume, proximal
        self._templates: dict[tuple[int, float], SocpTemplate] = {}

    def template(self, n_pursuers: int, trust_radius_m: float = 3.0) -> SocpTemplate:
        key = (n_pursuers, float(trust_radius_m) if self.proximal else math.nan)
        tpl = self._templates.get(key)
        if tpl is None:
            radius = float(trust_radius_m) if self.proximal else None
            tpl = SocpTemplate(self.config, self.limits, self.volume, mode="evade", n_targets=n_pursuers, proximal_radius_m=radius)
            self._templates[key] = tpl
        return tpl

    def plan(
        self,
        x0: FloatArray,
        u_last: FloatArray,
        pursuers_ned_m: FloatArray,
        initial_guess_ned_m: FloatArray,
        iterations: int = 3,
        trust_radius_m: float = 3.0,
        tolerance: float = 1e-3,
        deadline_s: float | None = None,
        step_tolerance_m: float = 0.0,
    ) -> PlanOutcome:
        """Maximise distance to ``pursuers_ned_m`` (M, N, 3) starting from ``initial_guess_ned_m`` (N, 3), which
        should be a dynamically feasible plan from x0 (e.g. the previous plan re-propagated) for the ascent
        guarantee (any point serves as the first linearisation). Stops after ``iterations`` MM steps, when a step
        moves no position by more than ``step_tolerance_m`` from its linearisation point (a fixed point of the
        iteration: one solve suffices when the previous plan carried forward is already one), when F improves by
        less than ``tolerance`` (relative), either of which ``PlanOutcome.converged_early`` reports, or at the
        deadline. ``objective_history`` holds F after each step (empty for a single step, which needs no test)."""
        deadline = budget_clock.now_s() + self.config.time_budget_s if deadline_s is None else deadline_s
        P = np.asarray(pursuers_ned_m, float)
        tpl = self.template(P.shape[0], trust_radius_m)
        rbar = np.asarray(initial_guess_ned_m, float)
        best: SocpSolution | None = None
        history: list[float] = []
        solves = ipm = 0
        t_solver = 0.0
        early = False
        n_iter = max(1, iterations)
        for i in range(n_iter):
            remaining = deadline - budget_clock.now_s()
            if best is not None and remaining <= 1e-3:
                break
            sol = tpl.solve(
                x0,
                u_last,
                targets_ned_m=P,
                linearisation_ned_m=rbar,
                trust_radius_m=trust_radius_m,
                time_limit_s=max(1e-3, remaining),
                with_objective=n_iter > 1,  # a single step runs no objective test
            )
            solves += 1
            ipm += sol.iterations
            t_solver += sol.solve_time_s
            if not sol.ok:
                break
            best = sol
            if n_iter == 1:  # one step (a warm real-time iteration): no test to run, no history kept
                break
            step = float(np.max(np.abs(sol.positions_ned_m[1:] - rbar)))
            f = true_objective(sol, tpl, P)
            improved = not history or f - history[-1] > tolerance * max(1.0, abs(history[-1]))
            history.append(f)
            rbar = sol.positions_ned_m[1:]
            if step < step_tolerance_m or not improved:
                early = i + 1 < n_iter
                break
        if best is None:
            return PlanOutcome(sol, solves, ipm, t_solver)
        return PlanOutcome(best, solves, ipm, t_solver, objective_history=tuple(history), converged_early=early)
