"""Nonlinear MPC baseline: thesis Problem 1 with its original non-convex thrust set, solved by scipy SLSQP.

It exists to reproduce the thesis's comparison of nonlinear vs convex optimisation (sec. 6: same tracking
game, the convexified problem solved much faster). It optimises *the same objective and constraints* as the
pursuer SOCP of :mod:`sitl_peg.guidance.socp` (same :class:`~sitl_peg.guidance.problem.MpcConfig`, limits,
discretisation, soft volume, wall-braking and speed slacks with the same exact + quadratic penalties), except that the
thrust set is written directly, without the lossless-convexification slack Gamma:

- ``u_min^2 <= ||u_k||^2 <= u_max^2`` (the lower bound is the non-convex one),
- tilt ``-e3' u_k >= cos(theta_max) ||u_k||`` (NED form of the thesis's z-up cone),
- the SOCP's ``gamma_weight * sum Gamma_k`` becomes ``gamma_weight * sum ||u_k||`` (equal at a tight optimum).

So wherever the relaxation is tight the two problems have the same optimum, which the tests and the
benchmark use as a cross-check. The horizontal speed cone ``||v_xy,k|| <= v_max + sigma_k`` is written as
``(v_max + sigma_k)^2 - ||v_xy,k||^2 >= 0`` (smooth, equivalent because v_max + sigma_k > 0).

Decision vector z = (input nodes U (n_u x 3), volume slacks s (N), speed slacks sigma (N)); the states are
condensed out (an affine function of x0 and U precomputed once per shape), all gradients and Jacobians are
analytic. SLSQP is a dense local method: it is warm-started from the previous plan shifted by one step and
its cost grows roughly cubically with N, which is the point of the comparison.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance import budget as budget_clock
from sitl_peg.guidance.base import Role
from sitl_peg.guidance.baselines import (
    BaselineMpcGuidance,
    BaselineOptions,
    read_kind_params,
)
from sitl_peg.guidance.problem import (
    GuidanceConfigError,
    MpcConfig,
    VehicleLimits,
    hover_input,
    limits_from_params,
    make_discretisation,
)
from sitl_peg.guidance.socp import braking_coefficients_s, braking_steps
from sitl_peg.settings import Settings, setting

if TYPE_CHECKING:  # pragma: no cover
    from sitl_peg.airframe import Airframe

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class NmpcSolution:
    """One SLSQP solve. Arrays are meaningful only when ``ok``; ``objective`` includes the constant terms
    (``sum w_k ||p_k||^2``-type parts the SOCP drops), i.e. it is the true cost of the plan."""

    status: str
    ok: bool
    states: FloatArray  # (N+1, 6)
    inputs: FloatArray  # (n_u, 3)
    iterations: int
    solve_time_s: float
    objective: float
    max_constraint_violation: float
    message: str

    @property
    def positions_ned_m(self) -> FloatArray:
        return self.states[:, :3]

    @property
    def velocities_ned_mps(self) -> FloatArray:
        return self.states[:, 3:]


def condensed_state_map(config: MpcConfig) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(X_x0 (N+1, 6, 6), X_u (N+1, 6, 3 n_u), X_c (N+1, 6)) with ``x_k = X_x0[k] x0 + X_u[k] U + X_c[k]``.

    Obtained by running the implicit one-step model of :func:`make_discretisation` on the affine basis, so
    every scheme (ZOH, FOH, thesis trapezoidal) is condensed by the same code as it is simulated.
    """
    disc = make_discretisation(config.discretisation, config.dt_s)
    N, nu = config.horizon_steps, config.n_input_nodes
    n_w = 6 + 3 * nu + 1  # affine basis: x0, U, constant
    Einv = np.linalg.inv(disc.E_next)
    T = np.zeros((N + 1, 6, n_w))
    T[0, :, :6] = np.eye(6)
    for k in range(N):
        sel_now = np.zeros((3, n_w))
        sel_now[:, 6 + 3 * k : 6 + 3 * k + 3] = np.eye(3)
        rhs = -disc.E_now @ T[k] - disc.G_now @ sel_now
        if disc.uses_next_input:
            sel_next = np.zeros((3, n_w))
            sel_next[:, 6 + 3 * (k + 1) : 6 + 3 * (k + 1) + 3] = np.eye(3)
            rhs -= disc.G_next @ sel_next
        rhs[:, -1] += disc.c
        T[k + 1] = Einv @ rhs
    return T[:, :, :6].copy(), T[:, :, 6:-1].copy(), T[:, :, -1].copy()


class NmpcSlsqpPlanner:
    """The pursuer's tracking problem with the non-convex thrust set, one shape per instance."""

    def __init__(
        self,
        config: MpcConfig,
        limits: VehicleLimits,
        volume: EngagementVolume,
        max_iterations: int = 100,
        ftol: float = 1e-7,
        feasibility_tol: float = 1e-4,
        time_limit_s: float | None = None,
    ) -> None:
        if not (isinstance(max_iterations, int) and max_iterations >= 1):
            raise ValueError(f"max_iterations: must be an integer >= 1, got {max_iterations!r}")
        for name, v in (("ftol", ftol), ("feasibility_tol", feasibility_tol)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
        self.config, self.limits, self.volume = config, limits, volume
        if time_limit_s is not None and not (math.isfinite(time_limit_s) and time_limit_s > 0):
            raise ValueError(f"time_limit_s: must be a finite number > 0 or None, got {time_limit_s!r}")
        self.max_iterations, self.ftol, self.feasibility_tol = max_iterations, float(ftol), float(feasibility_tol)
        self.time_limit_s = time_limit_s
        N, nu = config.horizon_steps, config.n_input_nodes
        self.N, self.nu = N, nu
        self.n_var = 3 * nu + 2 * N
        X_x0, X_u, X_c = condensed_state_map(config)
        self._R_x0, self._R_u, self._R_c = X_x0[1:, :3], X_u[1:, :3], X_c[1:, :3]  # r_1..r_N
        self._V_x0, self._V_u, self._V_c = X_x0[1:, 3:], X_u[1:, 3:], X_c[1:, 3:]
        self._X_x0, self._X_u, self._X_c = X_x0, X_u, X_c
        w = np.full(N, config.q_weight)
        w[-1] *= config.terminal_weight
        self._w = w
        Ru = self._R_u.reshape(3 * N, 3 * nu)
        W3 = np.repeat(w, 3)
        # input differences: D U - d with (D U)_0 = u_0 and d_0 = u_last
        D = np.eye(3 * nu) - np.eye(3 * nu, k=-3)
        self._D = D
        self._H_u = 2.0 * Ru.T @ (W3[:, None] * Ru) + 2.0 * config.r_weight * D.T @ D
        self._Ru_flat, self._W3 = Ru, W3
        lo = volume.lower + config.volume_margin_m
        hi = volume.upper - config.volume_margin_m
        centre = volume.centre_ned_m
        self._lo = np.where(lo < hi, lo, centre)
        self._hi = np.where(lo < hi, hi, centre)
        self._build_linear_constraints()
        L = np.linalg.cholesky(self._H_u)
        L_inv_T = np.linalg.inv(L).T
        n_s = 2 * N
        s_scale = 1.0 / math.sqrt(2.0 * config.slack_quadratic_weight)
        self._precondition = np.zeros((self.n_var, self.n_var))
        self._precondition[: 3 * nu, : 3 * nu] = L_inv_T
        self._precondition[3 * nu :, 3 * nu :] = s_scale * np.eye(n_s)
        self._precondition_inv = np.zeros_like(self._precondition)
        self._precondition_inv[: 3 * nu, : 3 * nu] = L.T
        self._precondition_inv[3 * nu :, 3 * nu :] = np.eye(n_s) / s_scale
        self._last: FloatArray | None = None

    # ------------------------------------------------------------------ structure
    def _build_linear_constraints(self) -> None:
        """Soft volume, wall-braking and vertical speed rows ``A_lin z + b_lin(x0) >= 0`` (b set per solve).

        Per step: 6 volume rows (hi - r + s, r - lo + s per axis), 2 vertical speed rows, then the SOCP's wall
        braking rows ``hi - (r + c v) + s >= 0`` / ``(r + c v) - lo + s >= 0`` for the axes with c > 0."""
        N, nu = self.N, self.nu
        nU = 3 * nu
        c = braking_coefficients_s(self.limits, self.config.wall_braking_fraction)
        self._brake = [(side, i, float(c[side, i])) for side in (0, 1) for i in range(3) if c[side, i] > 0.0]
        rows = []
        for k in range(N):
            for i in range(3):
                for sign in (-1.0, 1.0):  # -1: hi - r + s >= 0, +1: r - lo + s >= 0
                    row = np.zeros(self.n_var)
                    row[:nU] = sign * self._R_u[k, i]
                    row[nU + k] = 1.0
                    rows.append(row)
            for sign in (-1.0, 1.0):  # -1: descent - v_z + sigma >= 0, +1: climb + v_z + sigma >= 0
                row = np.zeros(self.n_var)
                row[:nU] = sign * self._V_u[k, 2]
                row[nU + N + k] = 1.0
                rows.append(row)
            for side, i, ci in self._brake:
                sign = -1.0 if side == 0 else 1.0
                row = np.zeros(self.n_var)
                row[:nU] = sign * (self._R_u[k, i] + ci * self._V_u[k, i])
                row[nU + k] = 1.0
                rows.append(row)
        self._rows_per_step = 8 + len(self._brake)
        # the SOCP carries the braking rows only at its braking steps (k = 1 and k = N): keep the same rows here
        keep = np.ones((N, self._rows_per_step), dtype=bool)
        keep[:, 8:] = np.isin(np.arange(N), braking_steps(N, self.config.wall_braking_every_step))[:, None]
        self._row_keep = keep.reshape(-1)
        self._A_lin = np.asarray(rows)[self._row_keep]

    def _linear_offsets(self, x0: FloatArray) -> FloatArray:
        N = self.N
        r_free = self._R_x0 @ x0 + self._R_c  # (N, 3)
        v_free = self._V_x0 @ x0 + self._V_c
        b = np.empty((N, self._rows_per_step))
        b[:, 0:6:2] = self._hi - r_free
        b[:, 1:6:2] = r_free - self._lo
        b[:, 6] = self.limits.max_descent_speed_mps - v_free[:, 2]
        b[:, 7] = self.limits.max_climb_speed_mps + v_free[:, 2]
        for j, (side, i, ci) in enumerate(self._brake):
            if side == 0:
                b[:, 8 + j] = self._hi[i] - (r_free[:, i] + ci * v_free[:, i])
            else:
                b[:, 8 + j] = (r_free[:, i] + ci * v_free[:, i]) - self._lo[i]
        return b.reshape(-1)[self._row_keep]

    # ------------------------------------------------------------------ solving
    def solve(
        self,
        x0: FloatArray,
        u_last: FloatArray,
        reference_ned_m: FloatArray,
        initial_inputs: FloatArray | None = None,
        time_limit_s: float | None = None,
    ) -> NmpcSolution:
        """Track ``reference_ned_m`` (N, 3: the opponent's predicted positions at k = 1..N) from the
        measured state ``x0`` (6,), with ``u_last`` (3,) the last applied input. ``initial_inputs`` (n_u, 3)
        overrides the warm start (default: the previous solution shifted, else hover). ``time_limit_s``
        stops SLSQP after the first iteration past it (status ``"time_limit"``, not ok); default no limit
        (``self.time_limit_s``)."""
        cfg, lim = self.config, self.limits
        N, nu = self.N, self.nu
        nU = 3 * nu
        x0 = np.asarray(x0, float)
        u_last = np.asarray(u_last, float)
        ref = np.asarray(reference_ned_m, float)
        if x0.shape != (6,) or u_last.shape != (3,) or ref.shape != (N, 3):
            raise ValueError(f"x0 (6,), u_last (3,), reference_ned_m ({N}, 3) expected, got {x0.shape}, {u_last.shape}, {ref.shape}")
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(u_last)) and np.all(np.isfinite(ref))):
            return self._failed("invalid_input", "non-finite state, input or reference")
        t_start = time.perf_counter()
        e0 = (self._R_x0 @ x0 + self._R_c - ref).reshape(-1)  # tracking error with U = 0
        d = np.zeros(nU)
        d[:3] = u_last
        g_u = 2.0 * self._Ru_flat.T @ (self._W3 * e0) - 2.0 * cfg.r_weight * self._D.T @ d
        const = float(e0 @ (self._W3 * e0) + cfg.r_weight * d @ d)
        H = self._H_u
        gw, sqw = cfg.gamma_weight, cfg.slack_quadratic_weight
        lin_s = np.concatenate([np.full(N, cfg.volume_slack_weight), np.full(N, cfg.speed_slack_weight)])
        b_lin = self._linear_offsets(x0)
        v_free = self._V_x0 @ x0 + self._V_c  # (N, 3)
        Vu_xy = self._V_u[:, :2, :]  # (N, 2, nU)
        cos_t, vmax = lim.cos_tilt, lim.max_horizontal_speed_mps
        umin2, umax2 = lim.u_min_mps2**2, lim.u_max_mps2**2

        def true_cost(z: FloatArray) -> float:
            U, S = z[:nU], z[nU:]
            un = np.linalg.norm(U.reshape(nu, 3), axis=1)
            return float(0.5 * U @ H @ U + g_u @ U + const + gw * un.sum() + lin_s @ S + sqw * S @ S)

        def grad(z: FloatArray) -> FloatArray:
            U, S = z[:nU], z[nU:]
            Uk = U.reshape(nu, 3)
            un = np.maximum(np.linalg.norm(Uk, axis=1), 1e-9)
            out = np.empty_like(z)
            out[:nU] = H @ U + g_u + gw * (Uk / un[:, None]).reshape(-1)
            out[nU:] = lin_s + 2.0 * sqw * S
            return out

        def nonlinear(z: FloatArray) -> FloatArray:
            Uk = z[:nU].reshape(nu, 3)
            n2 = np.einsum("ki,ki->k", Uk, Uk)
            vxy = v_free[:, :2] + np.einsum("kij,j->ki", Vu_xy, z[:nU])
            sig = z[nU + N :]
            return np.concatenate(
                [n2 - umin2, umax2 - n2, -Uk[:, 2] - cos_t * np.sqrt(n2 + 1e-12), (vmax + sig) ** 2 - np.einsum("ki,ki->k", vxy, vxy)]
            )

        def nonlinear_jac(z: FloatArray) -> FloatArray:
            Uk = z[:nU].reshape(nu, 3)
            n = np.sqrt(np.einsum("ki,ki->k", Uk, Uk) + 1e-12)
            J = np.zeros((3 * nu + N, self.n_var))
            idx = np.arange(nu)
            for i in range(3):
                J[idx, 3 * idx + i] = 2.0 * Uk[:, i]
                J[nu + idx, 3 * idx + i] = -2.0 * Uk[:, i]
                J[2 * nu + idx, 3 * idx + i] = -cos_t * Uk[:, i] / n - (1.0 if i == 2 else 0.0)
            vxy = v_free[:, :2] + np.einsum("kij,j->ki", Vu_xy, z[:nU])
            sig = z[nU + N :]
            J[3 * nu :, :nU] = -2.0 * np.einsum("ki,kij->kj", vxy, Vu_xy)
            J[3 * nu + np.arange(N), nU + N + np.arange(N)] = 2.0 * (vmax + sig)
            return J

        z0 = np.zeros(self.n_var)
        if initial_inputs is not None:
            z0[:nU] = np.asarray(initial_inputs, float).reshape(-1)
        elif self._last is not None:
            z0[:nU] = np.concatenate([self._last[1:], self._last[-1:]]).reshape(-1)
        else:
            z0[:nU] = np.tile(hover_input(), nu)
        # start the slacks at the violation of the warm start so SLSQP begins feasible in them
        viol = np.full(self._row_keep.size, -np.inf)  # dropped braking rows never ask for slack
        viol[self._row_keep] = -(self._A_lin[:, :nU] @ z0[:nU] + b_lin)
        per_step = viol.reshape(N, self._rows_per_step)
        z0[nU : nU + N] = np.maximum(np.concatenate([per_step[:, :6], per_step[:, 8:]], axis=1).max(axis=1), 0.0)
        z0[nU + N :] = np.maximum(per_step[:, 6:8].max(axis=1), 0.0)
        # Precondition: z = T y with T = sqrt(f_scale) * blockdiag(L^-T, (2 sqw)^-1/2 I), H = L L'. The scaled
        # objective then has an identity Hessian in y (up to the small gamma term), which is exactly SLSQP's
        # initial BFGS guess; without it SLSQP spends ~n iterations learning the badly scaled Hessian.
        f_scale = max(1.0, true_cost(z0))
        T = self._precondition * math.sqrt(f_scale)
        T_inv = self._precondition_inv / math.sqrt(f_scale)
        A_lin_y = self._A_lin @ T
        limit = self.time_limit_s if time_limit_s is None else time_limit_s
        deadline = math.inf if limit is None else budget_clock.now_s() + float(limit)
        timed_out = [False]

        def stop_at_deadline(intermediate_result: Any) -> None:
            if budget_clock.now_s() > deadline:
                timed_out[0] = True
                raise StopIteration
        # rows scaled to O(1) so SLSQP's least-squares subproblem is well conditioned
        row_scale = np.concatenate(
            [np.full(2 * nu, 1.0 / umax2), np.full(nu, 1.0 / lim.u_max_mps2), np.full(N, 1.0 / vmax**2)]
        )
        res = minimize(
            lambda y: true_cost(T @ y) / f_scale,
            T_inv @ z0,
            jac=lambda y: T.T @ grad(T @ y) / f_scale,
            method="SLSQP",
            bounds=[(None, None)] * nU + [(0.0, None)] * (2 * N),
            constraints=[
                {"type": "ineq", "fun": lambda y: A_lin_y @ y + b_lin, "jac": lambda y: A_lin_y},
                {
                    "type": "ineq",
                    "fun": lambda y: row_scale * nonlinear(T @ y),
                    "jac": lambda y: row_scale[:, None] * (nonlinear_jac(T @ y) @ T),
                },
            ],
            options={"maxiter": self.max_iterations, "ftol": self.ftol},
            callback=stop_at_deadline,
        )
        res.x = T @ np.asarray(res.x, float)
        wall = time.perf_counter() - t_start
        z = np.asarray(res.x, float)
        if not np.all(np.isfinite(z)):
            return self._failed("numerical_error", str(res.message), int(res.nit), wall)
        violation = self._violation(self._A_lin @ z + b_lin, nonlinear(z))
        if timed_out[0]:
            status = "time_limit"
        elif res.success:
            status = "solved"
        elif res.status == 9:  # iteration limit
            status = "max_iterations"
        else:
            status = "failed"
        # an iteration-limited but feasible iterate is still a usable plan (SLSQP keeps feasibility late)
        ok = violation <= self.feasibility_tol and status in ("solved", "max_iterations")
        U = z[:nU].reshape(nu, 3)
        X = self._X_x0 @ x0 + np.einsum("kij,j->ki", self._X_u, z[:nU]) + self._X_c
        if ok:
            self._last = U.copy()
        return NmpcSolution(
            status=status if ok or status != "solved" else "infeasible",
            ok=ok,
            states=X,
            inputs=U,
            iterations=int(res.nit),
            solve_time_s=wall,
            objective=true_cost(z),
            max_constraint_violation=violation,
            message=str(res.message),
        )

    def _violation(self, linear: FloatArray, nonlinear: FloatArray) -> float:
        """Largest constraint violation in natural units: metres / m/s for the linear rows, m/s^2 for the
        thrust rows (squared norms converted back), m/s for the speed cone."""
        lim, nu = self.limits, self.nu
        n2_lo = nonlinear[:nu] + lim.u_min_mps2**2  # ||u||^2
        un = np.sqrt(np.maximum(n2_lo, 0.0))
        vmax = lim.max_horizontal_speed_mps
        sp = nonlinear[3 * nu :]  # (vmax + sigma)^2 - ||v||^2
        worst = [
            -float(np.min(linear, initial=0.0)),
            float(np.max(lim.u_min_mps2 - un, initial=0.0)),
            float(np.max(un - lim.u_max_mps2, initial=0.0)),
            -float(np.min(nonlinear[2 * nu : 3 * nu], initial=0.0)),
            -float(np.min(sp, initial=0.0)) / (2.0 * vmax),
        ]
        return max(0.0, *worst)

    def reset(self) -> None:
        """Forget the warm start (e.g. after a reposition)."""
        self._last = None

    def _failed(self, status: str, message: str, iterations: int = 0, wall: float = 0.0) -> NmpcSolution:
        nan = math.nan
        return NmpcSolution(
            status=status,
            ok=False,
            states=np.full((self.N + 1, 6), nan),
            inputs=np.full((self.nu, 3), nan),
            iterations=iterations,
            solve_time_s=wall,
            objective=nan,
            max_constraint_violation=nan,
            message=message,
        )


@dataclass(frozen=True)
class SlsqpOptions(Settings):
    """SLSQP settings (mission-file keys of ``nmpc_slsqp``)."""

    error = GuidanceConfigError

    slsqp_max_iterations: int = setting(100, lo=1, hi=10000, doc="SLSQP iterations per solve at most")
    slsqp_ftol: float = setting(1e-7, lo=0.0, lo_open=True, doc="SLSQP's objective tolerance")
    slsqp_time_limit_s: float = setting(0.0, unit="s", lo=0.0,
                                        doc="wall-clock limit of one solve (a late solve falls back); 0: no limit")  # fmt: skip


def make_nmpc_slsqp(
    role: Role, params: Mapping[str, Any], airframe: Airframe | None, volume: EngagementVolume, name: str = ""
) -> BaselineMpcGuidance:
    """``nmpc_slsqp``: keys of MpcConfig, BaselineOptions, SlsqpOptions and (overrides of) VehicleLimits."""
    mpc, options, slsqp = read_kind_params("nmpc_slsqp", params, [MpcConfig, BaselineOptions, SlsqpOptions])
    limits = limits_from_params(params, airframe, options.thrust_margin)
    planner = NmpcSlsqpPlanner(
        mpc, limits, volume, slsqp.slsqp_max_iterations, slsqp.slsqp_ftol,
        time_limit_s=slsqp.slsqp_time_limit_s or None,
    )
    return BaselineMpcGuidance("nmpc_slsqp", planner, mpc, options, limits, volume, role=role, name=name)


def _register() -> None:
    from sitl_peg.guidance import register_guidance

    register_guidance("nmpc_slsqp", make_nmpc_slsqp)


_register()
