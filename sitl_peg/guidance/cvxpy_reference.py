"""The pursuer SOCP of :mod:`sitl_peg.guidance.socp` written a second time, in CVXPY (solved by Clarabel).

Only the benchmark and the tests import this module (cvxpy is a test extra, never on the flight path). It
serves two purposes: an independent statement of the same optimisation problem, so the hand-assembled
sparse matrices of the native path can be cross-checked on their optimum (objective and first input), and
the modelling-layer reference the benchmark measures the native update path against.

The problem (track mode, thesis eq. 3.3 / Problem 2 with soft volume and speed, as documented in ``socp``)::

    minimise   sum_k w_k ||r_k - p_k||^2 + r sum_k ||u_k - u_{k-1}||^2 + gamma_weight sum_k Gamma_k
               + sum_k (c_v s_k + c_q s_k^2) + sum_k (c_s sigma_k + c_q sigma_k^2)
    subject to x_0 = measured state, the discretised dynamics (implicit two-node form),
               ||u_k|| <= Gamma_k, u_min <= Gamma_k <= u_max, Gamma_k cos(theta_max) <= -e3' u_k,
               lo + margin - s_k <= r_k <= hi - margin + s_k, -climb - sigma_k <= v_z,k <= descent + sigma_k,
               ||v_xy,k|| <= v_max + sigma_k, s, sigma >= 0,
               wall braking lo + margin - s_k <= r_k + c v_k <= hi - margin + s_k (``socp.braking_coefficients_s``)

with ``u_{-1}`` the last applied input. The problem is built once per shape with CVXPY parameters for the
measured state, the last input and the reference (DPP), so a re-solve skips most canonicalisation.
The objective reported includes the constant terms, unlike Clarabel's ``obj_val``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance.problem import MpcConfig, VehicleLimits, make_discretisation
from sitl_peg.guidance.socp import (
    BRAKING_SLACK_FRACTION,
    braking_coefficients_s,
    braking_steps,
)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CvxpySolution:
    status: str
    ok: bool
    states: FloatArray  # (N+1, 6)
    inputs: FloatArray  # (n_u, 3)
    gamma: FloatArray  # (n_u,)
    objective: float
    iterations: int
    solve_time_s: float  # wall time of Problem.solve (canonicalisation + solver)
    solver_time_s: float  # what the solver itself reports


class CvxpyPursuerSocp:
    """The tracking SOCP of one shape as a parametrised CVXPY problem."""

    def __init__(self, config: MpcConfig, limits: VehicleLimits, volume: EngagementVolume) -> None:
        self.config, self.limits, self.volume = config, limits, volume
        cfg, lim = config, limits
        disc = make_discretisation(cfg.discretisation, cfg.dt_s)
        N, nu = cfg.horizon_steps, cfg.n_input_nodes
        self.N, self.nu = N, nu
        X = cp.Variable((N + 1, 6))
        U = cp.Variable((nu, 3))
        G = cp.Variable(nu)
        s = cp.Variable((N, 3), nonneg=True)  # volume slack per step and axis, as in the SOCP
        sig = cp.Variable(N, nonneg=True)
        self.x0, self.u_last, self.ref = cp.Parameter(6), cp.Parameter(3), cp.Parameter((N, 3))
        w = np.full(N, cfg.q_weight)
        w[-1] *= cfg.terminal_weight
        lo = cfg.volume_margin_m + volume.lower
        hi = volume.upper - cfg.volume_margin_m
        lo, hi = np.where(lo < hi, lo, volume.centre_ned_m), np.where(lo < hi, hi, volume.centre_ned_m)
        R = X[1:, :3]
        cons = [X[0] == self.x0]
        # dynamics, all steps at once: E_next x_{k+1} + E_now x_k + G_now u_k (+ G_next u_{k+1}) = c
        dyn = X[1:] @ disc.E_next.T + X[:-1] @ disc.E_now.T + U[:N] @ disc.G_now.T
        if disc.uses_next_input:
            dyn = dyn + U[1 : N + 1] @ disc.G_next.T
        cons.append(dyn == np.tile(disc.c, (N, 1)))
        cons += [
            cp.norm(U, 2, axis=1) <= G,
            G >= lim.u_min_mps2,
            G <= lim.u_max_mps2,
            G * lim.cos_tilt + U[:, 2] <= 0,
            R <= np.tile(hi, (N, 1)) + s,
            R >= np.tile(lo, (N, 1)) - s,
            X[1:, 5] <= lim.max_descent_speed_mps + sig,
            -X[1:, 5] <= lim.max_climb_speed_mps + sig,
            cp.norm(X[1:, 3:5], 2, axis=1) <= lim.max_horizontal_speed_mps + sig,
        ]
        # wall braking (socp): lo - s_k <= r_k + c v_k <= hi + s_k on the axes whose coefficient is > 0
        c = braking_coefficients_s(lim, cfg.wall_braking_fraction)
        # only at the SOCP's braking steps (k = 1 and k = N)
        ks = list(braking_steps(N, cfg.wall_braking_every_step))
        xs = [k + 1 for k in ks]
        sb = cp.Variable((len(ks), 3), nonneg=True)  # braking-row slacks, cheaper than position slacks (socp)
        for i in range(3):
            if c[0, i] > 0.0:
                cons.append(R[ks, i] + c[0, i] * X[xs, 3 + i] <= hi[i] + sb[:, i])
            if c[1, i] > 0.0:
                cons.append(R[ks, i] + c[1, i] * X[xs, 3 + i] >= lo[i] - sb[:, i])
        dU = cp.vstack([cp.reshape(U[0] - self.u_last, (1, 3), order="C"), U[1:] - U[:-1]])
        objective = (
            cp.sum(cp.multiply(np.repeat(w[:, None], 3, axis=1), cp.square(R - self.ref)))
            + cfg.r_weight * cp.sum_squares(dU)
            + cfg.gamma_weight * cp.sum(G)
            + cfg.volume_slack_weight * cp.sum(s)
            + BRAKING_SLACK_FRACTION * cfg.volume_slack_weight * cp.sum(sb)
            + cfg.speed_slack_weight * cp.sum(sig)
            + cfg.slack_quadratic_weight * (cp.sum_squares(s) + cp.sum_squares(sb) + cp.sum_squares(sig))
        )
        self.problem = cp.Problem(cp.Minimize(objective), cons)
        self._X, self._U, self._G = X, U, G

    def solve(self, x0: FloatArray, u_last: FloatArray, reference_ned_m: FloatArray) -> CvxpySolution:
        """Same inputs as ``SocpTemplate.solve`` in track mode."""
        self.x0.value = np.asarray(x0, float)
        self.u_last.value = np.asarray(u_last, float)
        self.ref.value = np.asarray(reference_ned_m, float)
        t0 = time.perf_counter()
        try:
            self.problem.solve(solver=cp.CLARABEL)
        except cp.SolverError as exc:
            return self._failed(f"solver_error:{exc}", time.perf_counter() - t0)
        wall = time.perf_counter() - t0
        status = str(self.problem.status)
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self._U.value is None:
            return self._failed(status, wall)
        stats = self.problem.solver_stats
        return CvxpySolution(
            status=status,
            ok=True,
            states=np.asarray(self._X.value, float),
            inputs=np.asarray(self._U.value, float),
            gamma=np.asarray(self._G.value, float),
            objective=float(self.problem.value),
            iterations=int(stats.num_iters or 0),
            solve_time_s=wall,
            solver_time_s=float(stats.solve_time or math.nan),
        )

    def _failed(self, status: str, wall: float) -> CvxpySolution:
        nan = math.nan
        return CvxpySolution(status, False, np.full((self.N + 1, 6), nan), np.full((self.nu, 3), nan), np.full(self.nu, nan), nan, 0, wall, nan)
