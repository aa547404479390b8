"""QP variant of the pursuer MPC: every cone replaced by a polyhedral *inner* approximation, solvable by any
QP solver that qpsolvers offers, selected by name (``qp_solver``: e.g. "clarabel", "osqp", "highs", "scs";
:func:`available_qp_solvers` lists what is installed).

Same objective, dynamics (C1's :class:`~sitl_peg.guidance.problem.Discretisation`), soft volume, wall braking and speed
slacks as the SOCP of :mod:`sitl_peg.guidance.socp`; the differences:

- Thrust: the SOCP's ``||u_k|| <= Gamma_k``, ``u_min <= Gamma_k <= u_max``, tilt cone becomes
  ``u_k in P`` where P is the convex hull of points of the true set ``K = {||u|| <= u_max, tilt <= theta_max,
  -e3' u >= u_min}``: rings of ``thrust_azimuths`` points at ``thrust_rings`` tilts on the ``u_max`` sphere
  cap, the pole, and the floor disc ``-e3' u = u_min`` at full tilt. K is convex and every vertex lies in it,
  so ``P subset K``: the QP's solution always satisfies the true thrust bounds *including* the non-convex
  lower bound ``||u|| >= u_min`` (because ``||u|| >= -e3' u >= u_min``), with no relaxation to repair. The
  price: a slightly smaller set (a lost sliver of ``1 - cos(pi / azimuths)`` of the cap's reach, and
  low-thrust inputs steeper than u_min horizontally are excluded).
- ``gamma_weight * Gamma_k`` becomes ``gamma_weight * (-e3' u_k)``, the linear part of ``||u_k||`` near hover.
- Horizontal speed ``||v_xy,k|| <= v_max + sigma_k``: an inscribed regular ``speed_facets``-gon, i.e.
  ``c_j' v_xy,k <= cos(pi / M) (v_max + sigma_k)``.

qpsolvers rebuilds the solver's problem on every call (there is no update path), which the benchmark shows
next to the Clarabel SOCP's update path.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import qpsolvers
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.spatial import ConvexHull

from sitl_peg.game.volume import EngagementVolume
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
    limits_from_params,
    make_discretisation,
)
from sitl_peg.guidance.socp import braking_coefficients_s, braking_steps
from sitl_peg.settings import Settings, SettingsError, setting

if TYPE_CHECKING:  # pragma: no cover
    from sitl_peg.airframe import Airframe

FloatArray = NDArray[np.float64]

#: Accuracy settings per backend so that different solvers agree to ~1e-5 on this problem.
_SOLVER_SETTINGS: dict[str, dict[str, Any]] = {
    "osqp": {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 40000, "polish": True, "time_limit": 2.0},
    "scs": {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iters": 50000},
    "clarabel": {},
    # HiGHS's QP solver stalls for minutes on a few instances at N >= 40: bounded, reported as not solved
    "highs": {"output_flag": False, "time_limit": 2.0},
}


def available_qp_solvers() -> list[str]:
    """The qpsolvers backends installed here that accept sparse matrices."""
    return sorted(set(qpsolvers.available_solvers) & set(qpsolvers.sparse_solvers))


def thrust_polytope(limits: VehicleLimits, azimuths: int = 12, rings: int = 2) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Inner polyhedral approximation ``{u : G u <= h}`` of the true thrust set (see module docstring).

    Returns (G (m, 3), h (m,), vertices (p, 3)).
    """
    if isinstance(azimuths, bool) or not isinstance(azimuths, int) or azimuths < 3:
        raise GuidanceConfigError("thrust_azimuths", f"must be an integer >= 3, got {azimuths!r}")
    if isinstance(rings, bool) or not isinstance(rings, int) or rings < 1:
        raise GuidanceConfigError("thrust_rings", f"must be an integer >= 1, got {rings!r}")
    th, umin, umax = limits.max_tilt_rad, limits.u_min_mps2, limits.u_max_mps2
    phi = 2.0 * math.pi * np.arange(azimuths) / azimuths
    pts = [np.array([0.0, 0.0, -umax]), np.array([0.0, 0.0, -umin])]
    for j in range(1, rings + 1):
        tilt = th * j / rings
        pts.extend(umax * np.column_stack([np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi), np.full(azimuths, -math.cos(tilt))]))
    floor_r = umin * math.tan(th)
    pts.extend(np.column_stack([floor_r * np.cos(phi), floor_r * np.sin(phi), np.full(azimuths, -umin)]))
    V = np.asarray(pts, dtype=float)
    hull = ConvexHull(V)
    G, h = hull.equations[:, :3], -hull.equations[:, 3]
    # merge coplanar triangles (ConvexHull triangulates facets): unique (normal, offset) rows
    key = np.round(np.column_stack([G, h / max(umax, 1.0)]), 9)
    _, idx = np.unique(key, axis=0, return_index=True)
    idx.sort()
    return G[idx], h[idx], V[hull.vertices]


@dataclass(frozen=True)
class QpSolution:
    """One QP solve. ``objective`` is the full cost (constant terms included), comparable with the NMPC's."""

    status: str
    ok: bool
    states: FloatArray  # (N+1, 6)
    inputs: FloatArray  # (n_u, 3)
    iterations: int  # -1 when the backend does not report it
    solve_time_s: float
    objective: float
    solver: str

    @property
    def positions_ned_m(self) -> FloatArray:
        return self.states[:, :3]


@dataclass(frozen=True)
class QpOptions(Settings):
    """Mission-file keys of ``qp_mpc``."""

    error = GuidanceConfigError

    qp_solver: str = setting("clarabel", doc="qpsolvers backend, one of available_qp_solvers() (sparse, installed)")
    thrust_azimuths: int = setting(12, lo=3, hi=256, doc="points per ring of the inner thrust polytope")
    thrust_rings: int = setting(2, lo=1, hi=256, doc="rings of the inner thrust polytope on the u_max sphere cap")
    speed_facets: int = setting(12, lo=3, hi=256, doc="sides of the regular polygon inscribed in the horizontal speed disc")

    def check(self, label: Callable[[str], str]) -> None:
        if self.qp_solver not in available_qp_solvers():
            raise SettingsError(label("qp_solver"),
                f"{self.qp_solver!r} is not an installed sparse qpsolvers backend (available: {', '.join(available_qp_solvers())})")  # fmt: skip


class QpMpcPlanner:
    """The pursuer's tracking QP of one shape; ``solver`` can be changed per call."""

    def __init__(self, config: MpcConfig, limits: VehicleLimits, volume: EngagementVolume, options: QpOptions | None = None) -> None:
        self.config, self.limits, self.volume = config, limits, volume
        self.options = options or QpOptions()
        self.disc = make_discretisation(config.discretisation, config.dt_s)
        self.thrust_G, self.thrust_h, self.thrust_vertices = thrust_polytope(
            limits, self.options.thrust_azimuths, self.options.thrust_rings
        )
        self._assemble()

    def _assemble(self) -> None:
        cfg, lim, disc = self.config, self.limits, self.disc
        N, nu = cfg.horizon_steps, cfg.n_input_nodes
        self.N, self.nu = N, nu
        nx = 6 * (N + 1)
        o_u, o_sv = nx, nx + 3 * nu
        o_ss = o_sv + N
        n = o_ss + N
        self.n_var, self._o_u, self._o_sv, self._o_ss = n, o_u, o_sv, o_ss
        w = np.full(N, cfg.q_weight)
        w[-1] *= cfg.terminal_weight
        self._w = w
        r_cols = (6 * np.arange(1, N + 1)[:, None] + np.arange(3)[None, :])  # (N, 3)
        self._r_cols = r_cols
        # objective
        diag = np.zeros(n)
        diag[r_cols.reshape(-1)] = 2.0 * np.repeat(w, 3)
        diag[o_sv:] = 2.0 * cfg.slack_quadratic_weight
        D = sp.eye(3 * nu, format="csc") - sp.eye(3 * nu, k=-3, format="csc")  # (D U)_0 = u_0 - u_last
        Pu = 2.0 * cfg.r_weight * (D.T @ D)
        P = sp.diags(diag, format="csc") + sp.block_diag([sp.csc_matrix((nx, nx)), Pu, sp.csc_matrix((2 * N, 2 * N))], format="csc")
        self._P = sp.csc_matrix(P)
        q0 = np.zeros(n)
        q0[o_u + 2 : o_u + 3 * nu : 3] = -cfg.gamma_weight
        q0[o_sv:o_ss] = cfg.volume_slack_weight
        q0[o_ss:] = cfg.speed_slack_weight
        self._q0 = q0
        # equalities: x_0 = x0; E_next x_{k+1} + E_now x_k + G_now u_k + G_next u_{k+1} = c
        Ax = sp.kron(sp.eye(N, N + 1, k=1), disc.E_next) + sp.kron(sp.eye(N, N + 1), disc.E_now)
        Au = sp.kron(sp.eye(N, nu), disc.G_now)
        if disc.uses_next_input:
            Au = Au + sp.kron(sp.eye(N, nu, k=1), disc.G_next)
        A_dyn = sp.hstack([Ax, Au, sp.csc_matrix((6 * N, 2 * N))])
        A_x0 = sp.hstack([sp.eye(6, n)])
        self._A = sp.csc_matrix(sp.vstack([A_x0, A_dyn]))
        self._b0 = np.concatenate([np.zeros(6), np.tile(disc.c, N)])
        # inequalities G z <= h
        Sel_r = sp.kron(sp.eye(N, N + 1, k=1), sp.hstack([sp.eye(3), sp.csc_matrix((3, 3))]))  # (3N, nx)
        Sel_vz = sp.kron(sp.eye(N, N + 1, k=1), sp.csc_matrix(([1.0], ([0], [5])), shape=(1, 6)))
        Sel_vxy = sp.kron(sp.eye(N, N + 1, k=1), sp.hstack([sp.csc_matrix((2, 3)), sp.eye(2, 3)]))
        ones3 = sp.kron(sp.eye(N), np.ones((3, 1)))

        def Z(r: int, c: int) -> sp.csc_matrix:
            return sp.csc_matrix((r, c))

        lo = volume_lo = self.volume.lower + cfg.volume_margin_m
        hi = self.volume.upper - cfg.volume_margin_m
        centre = self.volume.centre_ned_m
        lo = np.where(volume_lo < hi, volume_lo, centre)
        hi = np.where(volume_lo < hi, hi, centre)
        blocks, rhs = [], []
        # thrust polytope
        Gt = sp.kron(sp.eye(nu), self.thrust_G)
        blocks.append(sp.hstack([Z(Gt.shape[0], nx), Gt, Z(Gt.shape[0], 2 * N)]))
        rhs.append(np.tile(self.thrust_h, nu))
        # soft volume
        blocks.append(sp.hstack([Sel_r, Z(3 * N, 3 * nu), -ones3, Z(3 * N, N)]))
        rhs.append(np.tile(hi, N))
        blocks.append(sp.hstack([-Sel_r, Z(3 * N, 3 * nu), -ones3, Z(3 * N, N)]))
        rhs.append(np.tile(-lo, N))
        # soft wall braking (as the SOCP): r_k,i + c v_k,i - s_k <= hi_i and -(r_k,i + c v_k,i) - s_k <= -lo_i
        c_brake = braking_coefficients_s(lim, cfg.wall_braking_fraction)
        brake_step_mask = np.repeat(np.isin(np.arange(N), braking_steps(N, cfg.wall_braking_every_step)).astype(float), 3)
        Sel_v = sp.kron(sp.eye(N, N + 1, k=1), sp.hstack([sp.csc_matrix((3, 3)), sp.eye(3)]))  # (3N, nx)
        for side, sign in ((0, 1.0), (1, -1.0)):
            ci = np.tile(c_brake[side], N) * brake_step_mask  # only at the SOCP's braking steps
            keep = np.flatnonzero(ci > 0.0)
            if keep.size:
                rows_x = (sign * (Sel_r + sp.diags(ci) @ Sel_v)).tocsr()[keep]
                blocks.append(sp.hstack([rows_x, Z(keep.size, 3 * nu), -ones3.tocsr()[keep], Z(keep.size, N)]))
                rhs.append((np.tile(hi, N) if side == 0 else np.tile(-lo, N))[keep])
        # soft vertical speed
        blocks.append(sp.hstack([Sel_vz, Z(N, 3 * nu + N), -sp.eye(N)]))
        rhs.append(np.full(N, lim.max_descent_speed_mps))
        blocks.append(sp.hstack([-Sel_vz, Z(N, 3 * nu + N), -sp.eye(N)]))
        rhs.append(np.full(N, lim.max_climb_speed_mps))
        # soft horizontal speed polygon
        M = self.options.speed_facets
        ang = 2.0 * math.pi * np.arange(M) / M
        C = np.column_stack([np.cos(ang), np.sin(ang)])
        cm = math.cos(math.pi / M)
        Gv = sp.kron(sp.eye(N), C) @ Sel_vxy
        blocks.append(sp.hstack([Gv, Z(M * N, 3 * nu + N), -cm * sp.kron(sp.eye(N), np.ones((M, 1)))]))
        rhs.append(np.full(M * N, cm * lim.max_horizontal_speed_mps))
        self._G = sp.csc_matrix(sp.vstack(blocks))
        self._h = np.concatenate(rhs)
        self._lb = np.full(n, -np.inf)
        self._lb[o_sv:] = 0.0

    def solve(
        self,
        x0: FloatArray,
        u_last: FloatArray,
        reference_ned_m: FloatArray,
        solver: str | None = None,
    ) -> QpSolution:
        """Track ``reference_ned_m`` (N, 3) at k = 1..N from ``x0`` (6,) with last input ``u_last`` (3,)."""
        N = self.N
        name = self.options.qp_solver if solver is None else solver
        if name not in available_qp_solvers():
            raise ValueError(f"solver: {name!r} is not an installed sparse qpsolvers backend ({available_qp_solvers()})")
        x0 = np.asarray(x0, float)
        u_last = np.asarray(u_last, float)
        ref = np.asarray(reference_ned_m, float)
        if x0.shape != (6,) or u_last.shape != (3,) or ref.shape != (N, 3):
            raise ValueError(f"x0 (6,), u_last (3,), reference_ned_m ({N}, 3) expected, got {x0.shape}, {u_last.shape}, {ref.shape}")
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(u_last)) and np.all(np.isfinite(ref))):
            return self._failed("invalid_input", name)
        q = self._q0.copy()
        q[self._r_cols] = -2.0 * self._w[:, None] * ref
        q[self._o_u : self._o_u + 3] += -2.0 * self.config.r_weight * u_last
        b = self._b0.copy()
        b[:6] = x0
        const = float(np.sum(self._w * np.einsum("ki,ki->k", ref, ref)) + self.config.r_weight * u_last @ u_last)
        problem = qpsolvers.Problem(self._P, q, self._G, self._h, self._A, b, lb=self._lb)
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # non-convergence is reported through the status instead
            try:
                sol = qpsolvers.solve_problem(problem, solver=name, **_SOLVER_SETTINGS.get(name, {}))
            except Exception as exc:  # noqa: BLE001 - a backend failure is a failed solve, not a crash
                return self._failed(f"solver_error:{type(exc).__name__}", name, time.perf_counter() - t0)
        wall = time.perf_counter() - t0
        z = None if sol.x is None else np.asarray(sol.x, float)
        if not sol.found or z is None or z.shape != (self.n_var,) or not np.all(np.isfinite(z)):
            return self._failed("not_solved", name, wall)
        X = z[: 6 * (N + 1)].reshape(N + 1, 6)
        U = z[self._o_u : self._o_sv].reshape(self.nu, 3)
        return QpSolution(
            status="solved",
            ok=True,
            states=X,
            inputs=U,
            iterations=_iterations(name, sol.extras),
            solve_time_s=wall,
            objective=float(0.5 * z @ (self._P @ z) + q @ z + const),
            solver=name,
        )

    def _failed(self, status: str, solver: str, wall: float = 0.0) -> QpSolution:
        nan = math.nan
        return QpSolution(status, False, np.full((self.N + 1, 6), nan), np.full((self.nu, 3), nan), -1, wall, nan, solver)


def _iterations(solver: str, extras: Mapping[str, Any] | None) -> int:
    """Iteration count where the backend reports it through qpsolvers, else -1."""
    if not extras:
        return -1
    info = extras.get("info")
    if solver == "osqp" and info is not None:
        return int(getattr(info, "iter", -1))
    if solver == "scs" and isinstance(extras, Mapping):
        return int(extras.get("iter", -1))
    return -1


def make_qp_mpc(
    role: Role, params: Mapping[str, Any], airframe: Airframe | None, volume: EngagementVolume, name: str = ""
) -> BaselineMpcGuidance:
    """``qp_mpc``: keys of MpcConfig, BaselineOptions, QpOptions and (overrides of) VehicleLimits."""
    mpc, options, qp = read_kind_params("qp_mpc", params, [MpcConfig, BaselineOptions, QpOptions])
    limits = limits_from_params(params, airframe, options.thrust_margin)
    planner = QpMpcPlanner(mpc, limits, volume, qp)
    return BaselineMpcGuidance("qp_mpc", planner, mpc, options, limits, volume, role=role, name=name)


def _register() -> None:
    from sitl_peg.guidance import register_guidance

    register_guidance("qp_mpc", make_qp_mpc)


_register()
