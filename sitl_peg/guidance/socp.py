"""The convexified MPC (thesis Problem 2) as a second-order cone program on Clarabel's native API.

One :class:`SocpTemplate` holds one problem *shape* (horizon, scheme, mode, number of opponents and
teammates): the sparse matrices P and A and the cone list are assembled once, with index maps to the few
entries that change between decisions. Each :meth:`SocpTemplate.solve` writes the new data into q, b and the
varying entries of A (linearisation normals) with vectorised numpy and calls ``DefaultSolver.update``
(which requires ``presolve_enable=False``; clarabel 0.11 has no primal/dual warm start), so no modelling
layer or re-factorisation of the structure runs in the loop.

Decision vector z (in this order): states x_k = (r_k, v_k) for k = 0..N, input nodes u_k, thrust slacks
Gamma_k, volume slacks s_k,i (k = 1..N, one per step and axis i: a slack shared by the axes would let every
other axis violate its walls for free up to the worst one, e.g. climb through the ceiling while braking hard
at a side wall), speed slacks sigma_k (one per step), then the optional keep-out slacks and, for an evader
facing more than one pursuer, the distance epigraph variables t_k (with one pursuer the linearised distance
enters the objective directly: no epigraph).

Constraints (Clarabel form A z + s = b, s in K):

- zero cone: x_0 = measured state; the discretised dynamics (implicit two-node form of
  :class:`~sitl_peg.guidance.problem.Discretisation`);
- non-negative cone: u_min <= Gamma_k <= u_max; tilt ``Gamma_k cos(theta_max) + e3' u_k <= 0`` (NED form of
  the thesis's z-up cone); soft volume ``lo + margin - s_k <= r_k <= hi - margin + s_k`` and wall braking
  ``lo + margin - s_k <= r_k + c v_k <= hi - margin + s_k`` (per axis) at k = 1 and N (:func:`braking_coefficients_s`); soft vertical
  speed; slacks >= 0; keep-out half-spaces ``m' (r_k - p_jk) >= d - s_ko,k`` for the normals m of both
  segments meeting at step k (:func:`segment_normals`, continuous-time keep-out), with ``keepout_headway_s``
  (tau) also ``m' (r_k - p_jk) + tau m' (v_k - vp_jk) >= d - s_kh,k`` (a time headway on the closing speed,
  m the normal of ``rbar_k - p_jk``, its slack as cheap as the wall braking's); trust region
  ``|r_k - rbar_k|_inf <= rho`` (unless the evader's trust region is proximal, below); evader epigraph
  ``t_k <= n_jk' (r_k - p_jk)``;
- second-order cones: ``||u_k|| <= Gamma_k`` and ``||v_xy,k|| <= v_max + sigma_k``.

Objective: thesis eq. 3.3 (``sum w_k q ||r_k - p_k||^2 + r ||Delta u_k||^2`` with ``Delta u_0 = u_0 - u_last``)
for tracking, or ``-sum w_k q t_k + r ||Delta u||^2`` for evasion (``t_k = n_k' (r_k - p_k)`` with one pursuer),
plus ``gamma_weight sum Gamma_k`` and linear + quadratic slack penalties (exact penalties: large enough that
slacks stay 0 whenever the hard problem is feasible).

Proximal trust region (evader, ``proximal_radius_m = rho``): instead of the box rows, the objective gets
``sum_k (mu_k / 2) ||r_k - rbar_k||^2`` with ``mu_k = w_k q / rho``, so that a free step along the distance
gradient has length rho. It is soft, so it can never hold a plan outside a (soft) wall the way a hard box
around a linearisation point beyond the wall does, and with one pursuer the problem has exactly the tracking
problem's structure (a diagonal quadratic on the positions): it costs what one tracking solve costs. The
minorize-maximize argument is unchanged (the proximal term is >= 0 and vanishes at rbar).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import clarabel
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance import budget as budget_clock
from sitl_peg.guidance.problem import MpcConfig, VehicleLimits, make_discretisation
from sitl_peg.rotations import GRAVITY_MPS2

FloatArray = NDArray[np.float64]

_STATUS_NAMES = {
    clarabel.SolverStatus.Solved: "solved",
    clarabel.SolverStatus.AlmostSolved: "solved_inaccurate",
    clarabel.SolverStatus.PrimalInfeasible: "infeasible",
    clarabel.SolverStatus.AlmostPrimalInfeasible: "infeasible",
    clarabel.SolverStatus.DualInfeasible: "unbounded",
    clarabel.SolverStatus.AlmostDualInfeasible: "unbounded",
    clarabel.SolverStatus.MaxIterations: "max_iterations",
    clarabel.SolverStatus.MaxTime: "time_limit",
    clarabel.SolverStatus.NumericalError: "numerical_error",
    clarabel.SolverStatus.InsufficientProgress: "insufficient_progress",
}
ACCEPTED_STATUSES = ("solved", "solved_inaccurate")
#: weight of a wall-braking-row slack relative to a position (volume) slack, per metre
BRAKING_SLACK_FRACTION = 0.05
_RETRY_STATUSES = ("numerical_error", "insufficient_progress", "max_iterations")


@dataclass(frozen=True)
class SocpSolution:
    """One cone program's answer. Arrays are meaningful only when ``ok``."""

    status: str
    ok: bool
    states: FloatArray  # (N+1, 6): r, v
    inputs: FloatArray  # (n_input_nodes, 3)
    gamma: FloatArray  # (n_input_nodes,)
    iterations: int
    solve_time_s: float
    objective: float
    relaxation_gap_mps2: float  # max_k Gamma_k - ||u_k||
    max_volume_slack_m: float
    max_speed_slack_mps: float
    max_keepout_slack_m: float
    epigraph: FloatArray = field(default_factory=lambda: np.zeros(0))  # evader: t_k, k = 1..N
    #: violation of the conservative wall-braking rows (not a position outside the margin; see BRAKING_SLACK_FRACTION)
    max_braking_slack_m: float = 0.0
    #: evader: C(z), the control, thrust-slack and soft-constraint part of the objective (up to a constant
    #: independent of z), so that the true objective is ``sum_k w_k min_j ||r_k - p_jk|| - C(z)``
    penalty_cost: float = math.nan

    @property
    def positions_ned_m(self) -> FloatArray:
        return self.states[:, :3]

    @property
    def velocities_ned_mps(self) -> FloatArray:
        return self.states[:, 3:]


class _Triplets:
    """COO builder that remembers where each entry lands in the final CSC data array."""

    def __init__(self) -> None:
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.vals: list[float] = []

    def add(self, row: int, col: int, val: float) -> int:
        self.rows.append(row)
        self.cols.append(col)
        self.vals.append(val)
        return len(self.vals) - 1

    def to_csc(self, shape: tuple[int, int]) -> tuple[sp.csc_matrix, NDArray[np.int64]]:
        """CSC matrix with every added entry kept (even zeros), and entry id -> position in ``data``."""
        rows = np.asarray(self.rows, dtype=np.int64)
        cols = np.asarray(self.cols, dtype=np.int64)
        vals = np.asarray(self.vals, dtype=float)
        order = np.lexsort((rows, cols))
        if np.any((np.diff(cols[order]) == 0) & (np.diff(rows[order]) == 0)):
            raise AssertionError("duplicate sparse entry in SOCP assembly")
        indptr = np.zeros(shape[1] + 1, dtype=np.int64)
        np.add.at(indptr, cols + 1, 1)
        indptr = np.cumsum(indptr)
        mat = sp.csc_matrix((vals[order], rows[order], indptr), shape=shape)
        position = np.empty_like(order)
        position[order] = np.arange(order.size)
        return mat, position


class SocpTemplate:
    """A pursuer ("track") or evader ("evade") MPC problem of fixed shape on one Clarabel solver.

    ``n_targets`` opponents enter the evader's epigraph (one row per opponent and step; none with one opponent);
    ``n_keepout`` teammates get keep-out half-spaces; ``trust_region`` adds ``|r_k - rbar_k|_inf <= rho`` rows
    (always for an evader, unless ``proximal_radius_m`` makes its trust region the proximal term of the module
    docstring; then ``solve``'s ``trust_radius_m`` is not used).
    """

    def __init__(
        self,
        config: MpcConfig,
        limits: VehicleLimits,
        volume: EngagementVolume,
        mode: str = "track",
        n_targets: int = 1,
        n_keepout: int = 0,
        trust_region: bool = False,
        proximal_radius_m: float | None = None,
    ) -> None:
        if mode not in ("track", "evade"):
            raise ValueError(f"mode: must be 'track' or 'evade', got {mode!r}")
        if mode == "evade" and n_targets < 1:
            raise ValueError("n_targets: an evader needs at least one opponent")
        if proximal_radius_m is not None and (mode != "evade" or not math.isfinite(proximal_radius_m) or proximal_radius_m <= 0):
            raise ValueError("proximal_radius_m: a finite radius > 0, for an evader only")
        self.config, self.limits, self.volume, self.mode = config, limits, volume, mode
        self.n_targets = n_targets if mode == "evade" else 0
        self.n_keepout = int(n_keepout)
        self.proximal_radius_m = None if proximal_radius_m is None else float(proximal_radius_m)
        #: the evader's linearised distances go through epigraph variables only with several pursuers
        self.epigraph = self.n_targets > 1
        self.trust_region = bool(trust_region or (mode == "evade" and self.proximal_radius_m is None))
        self.disc = make_discretisation(config.discretisation, config.dt_s)
        self._assemble()
        self._solver: clarabel.DefaultSolver | None = None
        self._settings_key: tuple[float, bool] = (math.nan, False)

    # ------------------------------------------------------------------ assembly
    def _assemble(self) -> None:
        cfg, lim, disc = self.config, self.limits, self.disc
        N, nu = cfg.horizon_steps, cfg.n_input_nodes
        self.N, self.nu = N, nu
        nx = 6 * (N + 1)
        o_u = nx
        o_g = o_u + 3 * nu
        o_sv = o_g + nu
        n_brake = 3 * len(braking_steps(N, cfg.wall_braking_every_step))
        o_sb = o_sv + 3 * N  # volume slacks: s_{k,i} at o_sv + 3 k + i; then the wall-braking slacks
        o_ss = o_sb + n_brake
        o_sk = o_ss + N
        # keep-out headway rows at every step (one slack per step, shared by the teammates)
        self._kh_steps = np.arange(N if self.n_keepout and cfg.keepout_headway_s > 0.0 else 0, dtype=np.int64)
        n_kh = int(self._kh_steps.size)
        o_skh = o_sk + (N if self.n_keepout else 0)
        o_t = o_skh + n_kh
        n = o_t + (N if self.epigraph else 0)
        self.n_var = n
        self._o = {"u": o_u, "g": o_g, "sv": o_sv, "sb": o_sb, "ss": o_ss, "sk": o_sk, "skh": o_skh, "t": o_t}
        self._n_brake = n_brake
        # the slack blocks that are present, as offsets into z[o_sv:o_t] (for one reduction per solve)
        blocks = [("sv", o_sv), ("sb", o_sb), ("ss", o_ss)] + ([("sk", o_sk)] if self.n_keepout else [])
        blocks += [("skh", o_skh)] if n_kh else []
        blocks = [(name, off) for name, off in blocks if name != "sb" or n_brake]
        self._slack_starts = np.array([off - o_sv for _, off in blocks], dtype=np.int64)
        self._slack_block = {name: i for i, (name, _) in enumerate(blocks)}
        ks = np.arange(1, N + 1)  # steps with a free state
        self._r_idx = (6 * ks[:, None] + np.arange(3)[None, :])  # (N, 3) indices of r_1..r_N

        # ---- objective: P (upper triangle) and constant part of q
        Pt = _Triplets()
        q0 = np.zeros(n)
        w = np.full(N, cfg.q_weight)
        w[-1] *= cfg.terminal_weight
        self._w = w
        self.step_weights = w  # w_k for k = 1..N (read-only use)
        self._wv = np.full(N, cfg.velocity_weight if self.mode == "track" else 0.0)
        if self.mode == "track":
            for k in range(N):
                for i in range(3):
                    j = self._r_idx[k, i]
                    Pt.add(j, j, 2.0 * w[k])
                    if self._wv[k] > 0.0:
                        Pt.add(j + 3, j + 3, 2.0 * self._wv[k])
        else:
            if self.epigraph:
                q0[o_t : o_t + N] = -w
            # proximal trust region (mu_k / 2) ||r_k - rbar_k||^2: P gets mu_k, q gets -mu_k rbar_k per solve
            self._mu = w / self.proximal_radius_m if self.proximal_radius_m is not None else np.zeros(N)
            if self.proximal_radius_m is not None:
                for k in range(N):
                    for i in range(3):
                        j = self._r_idx[k, i]
                        Pt.add(j, j, float(self._mu[k]))
        # r sum ||u_k - u_{k-1}||^2, u_{-1} = u_last (linear term set per solve)
        rw = cfg.r_weight
        for k in range(nu):
            diag = 2.0 * rw * (2.0 if k < nu - 1 else 1.0)
            for i in range(3):
                j = o_u + 3 * k + i
                Pt.add(j, j, diag)
                if k + 1 < nu:
                    Pt.add(j, j + 3, -2.0 * rw)
        q0[o_g : o_g + nu] = cfg.gamma_weight
        # the braking rows are a conservative linear proxy (c v >= the true stopping distance v^2 / 2a): their
        # slack is cheaper than a position slack, so the optimum never buys proxy margin with a real breach
        # (measured: full-weight braking slack made a pursuer braking hard at a side wall climb through the ceiling)
        slack_weights = [
            (o_sv, 3 * N, cfg.volume_slack_weight),
            (o_sb, n_brake, BRAKING_SLACK_FRACTION * cfg.volume_slack_weight),
            (o_ss, N, cfg.speed_slack_weight),
        ]
        if self.n_keepout:
            slack_weights.append((o_sk, N, cfg.keepout_slack_weight))
        if n_kh:  # a conservative proxy as the wall braking: its slack is as cheap
            slack_weights.append((o_skh, n_kh, BRAKING_SLACK_FRACTION * cfg.keepout_slack_weight))
        for off, count, lin in slack_weights:
            q0[off : off + count] = lin
            for k in range(count):
                Pt.add(off + k, off + k, 2.0 * cfg.slack_quadratic_weight)
        self._P, _ = Pt.to_csc((n, n))
        self._q0 = q0

        # ---- constraints
        At = _Triplets()
        b0: list[float] = []
        row = 0

        def new_row(bval: float) -> int:
            nonlocal row
            b0.append(bval)
            row += 1
            return row - 1

        # zero cone: initial state (b set per solve) and dynamics
        self._row_x0 = row
        for i in range(6):
            At.add(new_row(0.0), i, 1.0)
        for k in range(N):
            for i in range(6):
                rr = new_row(float(disc.c[i]))
                for j in range(6):
                    if disc.E_next[i, j] != 0.0:
                        At.add(rr, 6 * (k + 1) + j, float(disc.E_next[i, j]))
                    if disc.E_now[i, j] != 0.0:
                        At.add(rr, 6 * k + j, float(disc.E_now[i, j]))
                for j in range(3):
                    if disc.G_now[i, j] != 0.0:
                        At.add(rr, o_u + 3 * k + j, float(disc.G_now[i, j]))
                    if disc.G_next[i, j] != 0.0:
                        At.add(rr, o_u + 3 * (k + 1) + j, float(disc.G_next[i, j]))
        n_zero = row

        # non-negative cone
        cos_t = lim.cos_tilt
        for k in range(nu):
            At.add(new_row(lim.u_max_mps2), o_g + k, 1.0)
            At.add(new_row(-lim.u_min_mps2), o_g + k, -1.0)
            rr = new_row(0.0)
            At.add(rr, o_g + k, cos_t)
            At.add(rr, o_u + 3 * k + 2, 1.0)
        lo = self.volume.lower + cfg.volume_margin_m
        hi = self.volume.upper - cfg.volume_margin_m
        # a margin wider than half the box would invert it: collapse that axis to the centre plane
        centre = self.volume.centre_ned_m
        lo, hi = np.where(lo < hi, lo, centre), np.where(lo < hi, hi, centre)
        for k in range(N):
            for i in range(3):
                rr = new_row(float(hi[i]))
                At.add(rr, self._r_idx[k, i], 1.0)
                At.add(rr, o_sv + 3 * k + i, -1.0)
                rr = new_row(float(-lo[i]))
                At.add(rr, self._r_idx[k, i], -1.0)
                At.add(rr, o_sv + 3 * k + i, -1.0)
            vz = 6 * (k + 1) + 5
            rr = new_row(lim.max_descent_speed_mps)
            At.add(rr, vz, 1.0)
            At.add(rr, o_ss + k, -1.0)
            rr = new_row(lim.max_climb_speed_mps)
            At.add(rr, vz, -1.0)
            At.add(rr, o_ss + k, -1.0)
        slack_ranges = [(o_sv, 3 * N), (o_sb, n_brake), (o_ss, N)] + ([(o_sk, N)] if self.n_keepout else [])
        slack_ranges += [(o_skh, n_kh)] if n_kh else []
        for off, count in slack_ranges:
            for k in range(count):
                At.add(new_row(0.0), off + k, -1.0)
        # wall braking (viability): lo + margin - s_k <= r_k + c v_k <= hi - margin + s_k per axis, c = v_max / (2 a),
        # at the steps of braking_steps (k = 1 and N); b and the coefficients are fixed (braking_coefficients_s)
        c_brake = braking_coefficients_s(lim, cfg.wall_braking_fraction)
        for kb, k in enumerate(braking_steps(N, cfg.wall_braking_every_step)):
            for i in range(3):
                if c_brake[0, i] > 0.0:
                    rr = new_row(float(hi[i]))
                    At.add(rr, self._r_idx[k, i], 1.0)
                    At.add(rr, 6 * (k + 1) + 3 + i, float(c_brake[0, i]))
                    At.add(rr, o_sb + 3 * kb + i, -1.0)
                if c_brake[1, i] > 0.0:
                    rr = new_row(float(-lo[i]))
                    At.add(rr, self._r_idx[k, i], -1.0)
                    At.add(rr, 6 * (k + 1) + 3 + i, -float(c_brake[1, i]))
                    At.add(rr, o_sb + 3 * kb + i, -1.0)
        # keep-out on the segments of the linearly interpolated plan (see keepout.py): two rows per teammate j and
        # step k, -m' r_k - s_ko,k <= -(d + m' p_jk), with m the normal of segment k-1 -> k (row 0) and of
        # segment k -> k+1 (row 1). Normals and b per solve; inactive rows: m = 0, b = 0.
        self._ko_rows = np.zeros((self.n_keepout, N, 2), dtype=np.int64)
        self._ko_entries = np.zeros((self.n_keepout, N, 2, 3), dtype=np.int64)
        for j in range(self.n_keepout):
            for k in range(N):
                for side in range(2):
                    rr = new_row(0.0)
                    self._ko_rows[j, k, side] = rr
                    for i in range(3):
                        self._ko_entries[j, k, side, i] = At.add(rr, self._r_idx[k, i], 0.0)
                    At.add(rr, o_sk + k, -1.0)
        # keep-out headway at the steps of _kh_steps: -m' (r_k + tau v_k) - s_kh <= -(d + m' (p_jk + tau vp_jk)), m the
        # unit normal from teammate j's plan point to rbar_k, vp_jk the teammate's velocity on its plan segment into
        # step k, tau = keepout_headway_s. Normals and b per solve; inactive rows: m = 0, b = 0.
        self._kh_rows = np.zeros((self.n_keepout, n_kh), dtype=np.int64)
        self._kh_entries = np.zeros((self.n_keepout, n_kh, 2, 3), dtype=np.int64)  # [..., 0, :] r_k, [..., 1, :] v_k
        for j in range(self.n_keepout if n_kh else 0):
            for kb, k in enumerate(self._kh_steps.tolist()):
                rr = new_row(0.0)
                self._kh_rows[j, kb] = rr
                for i in range(3):
                    self._kh_entries[j, kb, 0, i] = At.add(rr, self._r_idx[k, i], 0.0)
                    self._kh_entries[j, kb, 1, i] = At.add(rr, self._r_idx[k, i] + 3, 0.0)
                At.add(rr, o_skh + kb, -1.0)
        # trust region around rbar (b per solve)
        self._tr_rows = np.zeros((N, 3, 2), dtype=np.int64)
        if self.trust_region:
            for k in range(N):
                for i in range(3):
                    rr = new_row(0.0)
                    At.add(rr, self._r_idx[k, i], 1.0)
                    self._tr_rows[k, i, 0] = rr
                    rr = new_row(0.0)
                    At.add(rr, self._r_idx[k, i], -1.0)
                    self._tr_rows[k, i, 1] = rr
        # evader epigraph (several pursuers): t_k - n' r_k <= -n' p
        n_ep = self.n_targets if self.epigraph else 0
        self._ep_rows = np.zeros((n_ep, N), dtype=np.int64)
        self._ep_entries = np.zeros((n_ep, N, 3), dtype=np.int64)
        for j in range(n_ep):
            for k in range(N):
                rr = new_row(0.0)
                self._ep_rows[j, k] = rr
                At.add(rr, o_t + k, 1.0)
                for i in range(3):
                    self._ep_entries[j, k, i] = At.add(rr, self._r_idx[k, i], 0.0)
        n_nonneg = row - n_zero

        # second-order cones
        for k in range(nu):
            At.add(new_row(0.0), o_g + k, -1.0)
            for i in range(3):
                At.add(new_row(0.0), o_u + 3 * k + i, -1.0)
        for k in range(N):
            At.add(new_row(lim.max_horizontal_speed_mps), o_ss + k, -1.0)
            for i in range(2):
                At.add(new_row(0.0), 6 * (k + 1) + 3 + i, -1.0)
        # (kind, dimension) in row order; the clarabel cone objects are made from it when the solver is built
        self._cone_spec = [("zero", n_zero), ("nonneg", n_nonneg)] + [("soc", 4)] * nu + [("soc", 3)] * N

        self.n_con = row
        self._A, pos = At.to_csc((row, n))
        self._ko_data = pos[self._ko_entries] if self.n_keepout else np.zeros((0, N, 2, 3), dtype=np.int64)
        self._kh_data = pos[self._kh_entries] if n_kh else np.zeros((0, 0, 2, 3), dtype=np.int64)
        self._ep_data = pos[self._ep_entries] if self.epigraph else np.zeros((0, N, 3), dtype=np.int64)
        self._A_data = self._A.data.copy()
        self._b0 = np.asarray(b0, dtype=float)
        # the rows of b that a solve writes (the rest keep their assembled values): updated in place, by index
        written = [np.arange(self._row_x0, self._row_x0 + 6), self._ep_rows.ravel(), self._ko_rows.ravel(), self._kh_rows.ravel()]
        if self.trust_region:
            written.append(self._tr_rows.ravel())
        self._b_rows = np.unique(np.concatenate(written)).astype(np.int64)
        self._b_rows_clarabel = self._b_rows.astype(np.uint64)

    def _make_cones(self) -> list[object]:
        make = {"zero": clarabel.ZeroConeT, "nonneg": clarabel.NonnegativeConeT, "soc": clarabel.SecondOrderConeT}
        return [make[kind](dim) for kind, dim in self._cone_spec]

    def __getstate__(self) -> dict[str, object]:
        """Picklable (e.g. for a spawn-started worker): the native solver is dropped and rebuilt on the next
        solve from the assembled data, so the copy gives the same answers."""
        state = self.__dict__.copy()
        state["_solver"] = None
        return state

    # ------------------------------------------------------------------ solving
    def _settings(self, time_limit_s: float, refine: bool = False) -> clarabel.DefaultSettings:
        """Solver settings. Iterative refinement of the KKT solves is off by default: measured on this
        problem it halves the solve time (1.7 -> 1.0 ms at N = 20) and moves the optimum by < 1e-6; a solve
        that ends in a numerical failure is retried once with refinement on."""
        s = clarabel.DefaultSettings()
        s.verbose = False
        s.presolve_enable = False  # required for DefaultSolver.update
        s.max_iter = self.config.max_solver_iterations
        s.time_limit = max(1e-4, float(time_limit_s))
        s.iterative_refinement_enable = refine
        tol = self.config.solver_tolerance
        if tol != 1e-8:  # Clarabel's defaults are 1e-8
            s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = tol
            s.tol_ktratio = max(tol, 1e-6)
        return s

    def solve(
        self,
        x0: FloatArray,
        u_last: FloatArray,
        reference_ned_m: FloatArray | None = None,
        targets_ned_m: FloatArray | None = None,
        linearisation_ned_m: FloatArray | None = None,
        keepout_plans_ned_m: FloatArray | None = None,
        keepout_separation_m: float = 0.0,
        trust_radius_m: float = 5.0,
        time_limit_s: float | None = None,
        keepout_start_ned_m: FloatArray | None = None,
        with_objective: bool = True,
    ) -> SocpSolution:
        """Solve for the measured state ``x0`` (6,) and the last applied input ``u_last`` (3,).

        track: ``reference_ned_m`` (N, 3) is the opponent's predicted position at k = 1..N.
        evade: ``targets_ned_m`` (n_targets, N, 3) are the pursuers' predicted positions, or (n_targets, H, N, 3)
        H hypotheses per pursuer whose distances the objective averages (``min_j mean_h ||r_k - p_jhk||``).
        ``linearisation_ned_m`` (N, 3) is rbar: the previous iterate about which the distance (evader) and
        keep-out normals are taken and around which the trust region is centred.
        ``keepout_plans_ned_m`` (n_keepout, N, 3) are teammates' broadcast positions at k = 1..N and
        ``keepout_start_ned_m`` (n_keepout, 3) their positions at k = 0 (without it the first segment, from the
        measured state to r_1, is linearised at r_1 alone).
        ``with_objective`` (evade): compute ``epigraph`` and ``penalty_cost`` (what a minorize-maximize loop's
        true objective needs); without it they stay empty / NaN.
        """
        N = self.N
        x0 = np.asarray(x0, float)
        u_last = np.asarray(u_last, float)
        q = self._q0.copy()
        b = self._b0.copy()
        A_data = self._A_data  # entries not touched below keep their assembled values
        b[self._row_x0 : self._row_x0 + 6] = x0
        q[self._o["u"] : self._o["u"] + 3] += -2.0 * self.config.r_weight * u_last
        rbar = None if linearisation_ned_m is None else np.asarray(linearisation_ned_m, float)
        nrm1: FloatArray | None = None  # one pursuer: the distance normals, whose linear term is in q
        const1: FloatArray | None = None
        if self.mode == "track":
            if reference_ned_m is None:
                raise ValueError("reference_ned_m: a tracking problem needs the opponent's predicted positions")
            ref = np.asarray(reference_ned_m, float)
            q[self._r_idx] = -2.0 * self._w[:, None] * ref
            if self.config.velocity_weight > 0.0:
                q[self._r_idx + 3] = -2.0 * self._wv[:, None] * reference_velocities(ref, self.config.dt_s)
        else:
            if targets_ned_m is None or rbar is None:
                raise ValueError("targets_ned_m, linearisation_ned_m: an evasion problem needs both")
            # (n_targets, H, N, 3): H hypotheses per pursuer, whose distances are averaged
            P_t = np.asarray(targets_ned_m, float).reshape(self.n_targets, -1, N, 3)
            diff = rbar[None, None, :, :] - P_t
            dist = np.sqrt(np.einsum("jhki,jhki->jhk", diff, diff))[..., None]
            if (dist > 1e-9).all():
                nrm = diff / dist
            else:  # a pursuer on the linearisation point: any unit vector keeps the minorant valid
                nrm = _unit_normals(diff, fallback=rbar[None, None, :, :] - self.volume.centre_ned_m)
            # the mean over hypotheses of n' (r - p) is g' r + c with g the mean normal
            grad = nrm[:, 0] if nrm.shape[1] == 1 else nrm.mean(axis=1)  # (n_targets, N, 3)
            const = -np.einsum("jhki,jhki->jk", nrm, P_t) / P_t.shape[1]
            if self.epigraph:
                A_data[self._ep_data] = -grad
                b[self._ep_rows] = const
            else:
                nrm1 = grad[0]
                const1 = const[0]
                q[self._r_idx] = -self._w[:, None] * nrm1
            if self.proximal_radius_m is not None:
                q[self._r_idx] += -self._mu[:, None] * rbar
        if self.n_keepout:
            if keepout_plans_ned_m is None or rbar is None:
                raise ValueError("keepout_plans_ned_m, linearisation_ned_m: keep-out needs teammates' plans and rbar")
            Pk = np.asarray(keepout_plans_ned_m, float).reshape(self.n_keepout, N, 3)
            start = None if keepout_start_ned_m is None else np.asarray(keepout_start_ned_m, float).reshape(self.n_keepout, 3)
            nrm, dist = segment_normals(x0[:3], rbar, start, Pk)  # (M, N, 2, 3), (M, N, 2)
            active = dist < keepout_separation_m + 2.0 * trust_radius_m + 1.0
            nrm = np.where(active[..., None], nrm, 0.0)
            A_data[self._ko_data] = -nrm
            b[self._ko_rows] = np.where(
                active, -(keepout_separation_m + np.einsum("jksi,jki->jks", nrm, Pk)), 0.0
            )
            if self._kh_steps.size:
                self._headway_rows(A_data, b, x0, rbar, start, Pk, keepout_separation_m, trust_radius_m)
        if self.trust_region:
            if rbar is None:
                raise ValueError("linearisation_ned_m: the trust region needs a centre")
            b[self._tr_rows[:, :, 0]] = rbar + trust_radius_m
            b[self._tr_rows[:, :, 1]] = -rbar + trust_radius_m
        budget = self.config.time_budget_s if time_limit_s is None else time_limit_s
        writes_a = bool(self.n_keepout or self.epigraph)  # only these write entries of A (normals)
        if not (np.isfinite(q).all() and np.isfinite(b).all() and (not writes_a or np.isfinite(A_data).all())):
            return self._failed("invalid_input")
        t_start = time.perf_counter()
        t_budget = budget_clock.now_s()
        key = (_guard_time_limit_s(budget_clock.solver_time_limit_s(budget)), False)
        if self._solver is None:
            A = self._A.copy()
            A.data = A_data.copy()
            self._solver = clarabel.DefaultSolver(self._P, q, A, b, self._make_cones(), self._settings(key[0]))
        else:
            b_rows = (self._b_rows_clarabel, b[self._b_rows])  # a partial update costs a third of a full one
            if writes_a:
                self._solver.update(q=q, b=b_rows, A=A_data)
            else:
                self._solver.update(q=q, b=b_rows)
            if key != self._settings_key:
                self._solver.update(settings=self._settings(key[0]))
        self._settings_key = key
        sol = self._solver.solve()
        status = _STATUS_NAMES.get(sol.status, str(sol.status))
        if status in _RETRY_STATUSES:
            remaining = budget - (budget_clock.now_s() - t_budget)
            if remaining > 1e-4:
                limit = budget_clock.solver_time_limit_s(remaining)
                self._settings_key = (limit, True)
                self._solver.update(settings=self._settings(limit, refine=True))
                sol = self._solver.solve()
                status = _STATUS_NAMES.get(sol.status, str(sol.status))
        wall = time.perf_counter() - t_start
        z = np.asarray(sol.x, dtype=float)
        ok = status in ACCEPTED_STATUSES and z.shape == (self.n_var,) and bool(np.isfinite(z).all())
        if not ok:
            return self._failed(status, int(sol.iterations), wall)
        o = self._o
        X = z[: 6 * (N + 1)].reshape(N + 1, 6)
        U = z[o["u"] : o["u"] + 3 * self.nu].reshape(self.nu, 3)
        G = z[o["g"] : o["g"] + self.nu]
        gap = float((G - np.sqrt(np.einsum("ki,ki->k", U, U))).max())
        # the largest slack of each kind in one reduction: volume, braking, speed, keep-out blocks are contiguous
        slack_max = np.maximum.reduceat(z[o["sv"] : o["t"]], self._slack_starts)
        epigraph = np.zeros(0)
        penalty_cost = math.nan
        if self.mode == "evade" and with_objective:
            R = X[1:, :3]
            if self.epigraph:
                epigraph = z[o["t"] : o["t"] + N].copy()
                distance_part = -float(np.sum(self._w * epigraph))
            else:  # t_k = g_k' r_k + c_k, the linearised (mean) distance itself
                assert nrm1 is not None and const1 is not None
                epigraph = np.einsum("ki,ki->k", nrm1, R) + const1
                distance_part = -float(np.sum(self._w[:, None] * nrm1 * R))
            prox_part = 0.0
            if self.proximal_radius_m is not None:
                assert rbar is not None
                prox_part = float(np.sum(self._mu[:, None] * (0.5 * R * R - rbar * R)))
            # C(z): control, thrust-slack and soft-constraint costs (up to a constant independent of z)
            penalty_cost = float(sol.obj_val) - distance_part - prox_part
        return SocpSolution(
            status=status,
            ok=True,
            states=X,
            inputs=U,
            gamma=G,
            iterations=int(sol.iterations),
            solve_time_s=wall,
            objective=float(sol.obj_val),
            relaxation_gap_mps2=max(0.0, gap),
            max_volume_slack_m=float(slack_max[0]),
            max_speed_slack_mps=float(slack_max[self._slack_block["ss"]]),
            max_keepout_slack_m=float(slack_max[self._slack_block["sk"]]) if self.n_keepout else 0.0,
            epigraph=epigraph,
            penalty_cost=penalty_cost,
            max_braking_slack_m=float(slack_max[self._slack_block["sb"]]) if self._n_brake else 0.0,
        )

    def _headway_rows(
        self, A_data: FloatArray, b: FloatArray, x0: FloatArray, rbar: FloatArray, start: FloatArray | None,
        Pk: FloatArray, separation_m: float, trust_radius_m: float,
    ) -> None:  # fmt: skip
        """Write the keep-out headway rows' normals and b (``MpcConfig.keepout_headway_s``): at the steps k of
        ``_kh_steps``, ``m' (r_k - p_jk) + tau m' (v_k - vp_jk) >= d`` with m the unit normal of ``rbar_k - p_jk``,
        so closing on a teammate's plan at speed w asks for ``tau w`` more than the separation (a time headway)."""
        tau, ks, dt = self.config.keepout_headway_s, self._kh_steps, self.config.dt_s
        first = Pk[:, :1] if start is None else start[:, None, :]
        P_full = np.concatenate([first, Pk], axis=1)  # (M, N + 1, 3) at k = 0..N
        p_k = Pk[:, ks]
        vp_k = (P_full[:, ks + 1] - P_full[:, ks]) / dt  # the teammate's velocity on its segment into step k
        diff = rbar[ks][None] - p_k
        nrm = _unit_normals(diff, fallback=np.broadcast_to(x0[:3][None, None] - P_full[:, :1], diff.shape))
        reach = separation_m + 2.0 * trust_radius_m + 1.0 + tau * 2.0 * self.limits.max_horizontal_speed_mps
        active = (np.linalg.norm(diff, axis=2) < reach)[..., None]
        nrm = np.where(active, nrm, 0.0)
        A_data[self._kh_data[:, :, 0]] = -nrm
        A_data[self._kh_data[:, :, 1]] = -tau * nrm
        b[self._kh_rows] = np.where(active[..., 0], -(separation_m + np.einsum("jki,jki->jk", nrm, p_k + tau * vp_k)), 0.0)

    def _failed(self, status: str, iterations: int = 0, wall: float = 0.0) -> SocpSolution:
        N, nu = self.N, self.nu
        nan = math.nan
        return SocpSolution(
            status=status,
            ok=False,
            states=np.full((N + 1, 6), nan),
            inputs=np.full((nu, 3), nan),
            gamma=np.full(nu, nan),
            iterations=iterations,
            solve_time_s=wall,
            objective=nan,
            relaxation_gap_mps2=0.0,
            max_volume_slack_m=nan,
            max_speed_slack_mps=nan,
            max_keepout_slack_m=nan,
        )


def reference_velocities(reference_ned_m: FloatArray, dt_s: float) -> FloatArray:
    """The opponent's velocities at k = 1..N implied by its predicted positions (N, 3) at k = 1..N: central
    differences inside the horizon, one-sided at k = N (the prediction carries no velocity of its own)."""
    ref = np.asarray(reference_ned_m, float)
    if ref.shape[0] < 2:
        return np.zeros_like(ref)
    out = np.empty_like(ref)  # np.gradient's formulas, without its generic axis handling (5x cheaper here)
    out[1:-1] = (ref[2:] - ref[:-2]) / (2.0 * dt_s)
    out[0] = (ref[1] - ref[0]) / dt_s
    out[-1] = (ref[-1] - ref[-2]) / dt_s
    return out


def _guard_time_limit_s(limit_s: float) -> float:
    """The solver's time limit is a guard, not a schedule: rounded up to a power of two of milliseconds (at
    most 2x the asked limit) so that consecutive solves rarely change the settings (an update costs ~0.05 ms)."""
    return float(2.0 ** math.ceil(math.log2(max(1e-4, float(limit_s)) * 1e3)) * 1e-3)


def braking_steps(horizon_steps: int, every_step: bool = False) -> tuple[int, ...]:
    """Indices (0-based into the plan steps k = 1..N) that carry the wall-braking rows: k = 1 and k = N (every
    step with ``every_step``, ``MpcConfig.wall_braking_every_step``).

    k = 1: the next state can still stop inside the margin (proportional to speed, so it also absorbs tracking
    lag); k = N: the last planned state can, which covers what lies beyond the horizon. In between the exact
    dynamics and the volume rows keep the plan inside. Rows at every step gave the same wall clearance in the
    closed-loop tests at ~35 % more solve time (more rows and ~1.5 more interior-point iterations).
    """
    if every_step:
        return tuple(range(int(horizon_steps)))
    return tuple(sorted({0, int(horizon_steps) - 1}))


def braking_coefficients_s(limits: VehicleLimits, fraction: float) -> FloatArray:
    """Coefficients c (2, 3) of the wall-braking condition ``lo <= r + c v`` (row 1) and ``r + c v <= hi`` (row 0).

    A vehicle moving at v >= 0 towards a wall with deceleration a stops within ``v^2 / (2 a) <= v v_max / (2 a)``
    (for v <= v_max), so ``r + (v_max / (2 a)) v <= hi`` is a linear, conservative "can still stop inside"
    condition; moving away it is looser than ``r <= hi``, which holds separately. Row 0 is the upper wall
    (north, east, floor: NED z down), row 1 the lower. ``fraction = 0`` turns the condition off.

    The decelerations are ``fraction`` of what one thrust vector gives on every axis at once: in a corner the
    rows of the side walls and of the ceiling or floor bind together, and the thrust set couples them. With
    ``a_xy = fraction * min(g tan(tilt), sqrt(u_max^2 - g^2))`` (what the limits allow while holding altitude),
    braking straight back along the horizontal velocity at ``a_xy`` stops each horizontal axis within
    ``v_i |v_xy| / (2 a_xy) <= v_i v_max / (2 a_xy)``, so one coefficient serves both side walls of a corner.
    That braking needs an upward thrust of ``a_xy / tan(tilt)``, which leaves ``g - a_xy / tan(tilt)`` to stop a
    climb (towards the ceiling, -z): ``min(fraction (g - u_min), g - a_xy / tan(tilt))``; stopping a descent
    ``min(fraction (u_max - g), sqrt(u_max^2 - a_xy^2) - g)``. The rest of the limits is left for tracking error.

    The horizontal rows add the distance ``v T`` flown while the thrust turns from full tilt towards the wall to
    full tilt away from it, ``T = 2 tilt / max_tilt_rate``: the horizontal acceleration passes from ``+a`` to
    ``-a`` in that time, so the speed at its end is the speed at its start (the ``a T^2 / 6`` the ramp adds
    is left to the margin). While it turns, the autopilot (as PX4's) applies the commanded thrust magnitude along
    a body axis still near the vertical, so a brake started too late also climbs. Vertical braking changes the
    collective thrust only, no attitude.
    """
    out = np.zeros((2, 3))
    if fraction <= 0.0:
        return out
    g = GRAVITY_MPS2
    tan_t = math.tan(limits.max_tilt_rad)
    a_xy = fraction * min(g * tan_t, math.sqrt(max(limits.u_max_mps2**2 - g * g, 1e-9)))  # norm over x and y
    a_down = min(fraction * (g - limits.u_min_mps2), g - a_xy / tan_t)  # >= (1 - fraction) g: a_xy <= fraction g tan
    a_up = min(fraction * (limits.u_max_mps2 - g), math.sqrt(max(limits.u_max_mps2**2 - a_xy * a_xy, 0.0)) - g)
    turn_s = 2.0 * limits.max_tilt_rad / limits.max_tilt_rate_radps
    out[:, :2] = limits.max_horizontal_speed_mps / (2.0 * a_xy) + turn_s
    out[0, 2] = limits.max_descent_speed_mps / (2.0 * max(a_up, 1e-3))
    out[1, 2] = limits.max_climb_speed_mps / (2.0 * max(a_down, 1e-3))  # fraction 1 leaves none beside a_xy
    return out


def segment_normals(
    own_start_ned_m: FloatArray, own_ned_m: FloatArray, mates_start_ned_m: FloatArray | None, mates_ned_m: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Keep-out normals of the relative segments, for both rows of every step.

    Relative points ``d_k = rbar_k - p_jk`` (k = 1..N; k = 0 from the starts). For segment k -> k+1 the normal
    is the unit vector to its point c closest to the origin; the whole segment lies in ``m' x >= ||c||``. Row 0
    of step k uses segment k-1 -> k, row 1 segment k -> k+1 (the last step: the point normal). Returns the
    normals (M, N, 2, 3) and the distances ||c|| (M, N, 2) used to switch far rows off.
    """
    P = np.asarray(mates_ned_m, float)
    M, N = P.shape[0], P.shape[1]
    d = np.asarray(own_ned_m, float)[None] - P  # (M, N, 3)
    if mates_start_ned_m is None:
        d0 = d[:, :1, :]
    else:
        d0 = (np.asarray(own_start_ned_m, float)[None] - np.asarray(mates_start_ned_m, float))[:, None, :]
    a = np.concatenate([d0, d[:, :-1, :]], axis=1)  # segment starts for segments 0..N-1 (ending at k = 1..N)
    e = d - a
    ee = np.einsum("mki,mki->mk", e, e)
    t = np.clip(-np.einsum("mki,mki->mk", a, e) / np.maximum(ee, 1e-12), 0.0, 1.0)
    c = a + t[..., None] * e  # (M, N, 3): closest points of segments ending at k = 1..N
    fallback = np.broadcast_to(np.asarray(own_start_ned_m, float)[None, None] - P[:, :1, :], c.shape)
    m_seg = _unit_normals(c, fallback=fallback)
    dist_seg = np.linalg.norm(c, axis=2)
    nrm = np.empty((M, N, 2, 3))
    dist = np.empty((M, N, 2))
    nrm[:, :, 0], dist[:, :, 0] = m_seg, dist_seg
    nrm[:, :-1, 1], dist[:, :-1, 1] = m_seg[:, 1:], dist_seg[:, 1:]
    nrm[:, -1, 1] = _unit_normals(d[:, -1], fallback=fallback[:, -1])
    dist[:, -1, 1] = np.linalg.norm(d[:, -1], axis=1)
    return nrm, dist


def _unit_normals(diff: FloatArray, fallback: FloatArray) -> FloatArray:
    """diff / ||diff|| row-wise; where diff ~ 0 use the fallback direction (any unit vector keeps the
    linearisation ``||x|| >= n' x`` a valid lower bound), and east if that is degenerate too."""
    d = np.asarray(diff, float)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    fb = np.broadcast_to(np.asarray(fallback, float), d.shape)
    fn = np.linalg.norm(fb, axis=-1, keepdims=True)
    east = np.zeros_like(d)
    east[..., 1] = 1.0
    safe_fb = np.where(fn > 1e-9, fb / np.maximum(fn, 1e-12), east)
    return np.where(n > 1e-9, d / np.maximum(n, 1e-12), safe_fb)


@dataclass(frozen=True)
class PlanOutcome:
    """The result of one planning stage (possibly several cone programs: keep-out or evader iterations)."""

    solution: SocpSolution
    solves: int
    ipm_iterations: int
    solve_time_s: float
    keepout_iterations: int = 0
    objective_history: tuple[float, ...] = ()
    #: keep-out outcome: "not_needed" (no teammate, or the free plan keeps clear), "converged", "unconverged"
    #: (iteration or time limit reached; the plan keeps the separation), "violated" (it does not, beyond tolerance)
    keepout_status: str = "not_needed"
    #: smallest continuous-time separation of the plan from the teammates' plans (inf without teammates)
    min_separation_m: float = math.inf
    #: the iterations stopped before their bound because a convergence test was met
    converged_early: bool = False
    #: the iterations started from the previous decision's plan (real-time iteration)
    warm_started: bool = False

    @property
    def ok(self) -> bool:
        return self.solution.ok


def combine(first: PlanOutcome, *rest: PlanOutcome) -> tuple[int, int, float]:
    """Total (solves, IPM iterations, solver time) over several stages."""
    items = (first, *rest)
    return (
        sum(o.solves for o in items),
        sum(o.ipm_iterations for o in items),
        sum(o.solve_time_s for o in items),
    )

