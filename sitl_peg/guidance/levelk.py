"""Game-theoretic level-k guidance (thesis Algorithms 1 and 2) on the convex MPC: the ``"levelk_mpc"`` law.

Pursuer (Algorithm 1), decentralised for N pursuers vs one evader, keep-out from teammates' last broadcast
plans at every level:
  level 0: predict the evader at constant velocity and plan against it;
  level l = 1..k: predict the evader's best response (:class:`EvaderPlanner`) to this pursuer's level l-1
  plan together with the teammates' plans, then plan against that prediction. The algorithm needs a first
  U_p* before any optimisation; we take the level-0 assumption, this pursuer at constant velocity, so the
  evader predicted at level 1 is exactly what a level-0 evader does and level l best-responds to level
  l-1 (the usual level-k hierarchy). Level k costs 2k cone programs (k >= 1), level 0 one.
Evader (Algorithm 2), the mirror: level 0 plans against constant-velocity pursuers; level l predicts each
pursuer's tracking response to the evader's level l-1 plan (level 0: the evader at constant velocity, what
a level-0 pursuer assumes), from that pursuer's observed state and without the pursuers' mutual keep-out,
then re-plans against all of them.

Measured in seeded point-mass games (pursuer 8 m/s, evader 6 m/s, 10 s, 12 start pairs): a level-1
pursuer kept a 10 % smaller mean distance to a re-planning level-0 evader than a level-0 pursuer and was
closer in 10 of 12 games. The mirror does not hold for the evader: a level-1 evader kept a 12-17 % *smaller*
mean distance than a level-0 one against level-0 and level-1 pursuers. Its one-shot best response exploits
pursuer plans that the real pursuers revise every control period; level 0 is the better evader default.

Each decision respects a time budget (``MpcConfig.time_budget_s``): if the budget runs out, the highest
completed level is used and reported in ``SolverStats.level_k``.

Keep-out outcome in ``SolverStats`` (pursuers with teammates, see :mod:`~sitl_peg.guidance.keepout`; the keep-out
holds in continuous time for the plans as ``Plan.sample`` interpolates them):
  ``status = "solved"`` (or ``"solved_inaccurate"``): no keep-out needed, or the iterations converged;
  ``status = "keepout_unconverged"``: the iteration bound (or the time guard) stopped them, the plan returned
  is the last iterate that keeps the separation (safe, maybe suboptimal);
  ``status = "keepout_violated"``, ``fallback = "keepout_least_violating"``: no iterate kept the separation
  (physically infeasible against the teammates' broadcast plans, or cut short); the plan returned is the one
  farthest from them (among the iterates that leave the volume margin least);
  ``status = "volume_violated"``: the plan leaves the volume margin (soft-volume slack above
  ``VOLUME_SLACK_TOLERANCE_M``) because no plan from this state can stay inside it; it is the least violating
  one (per axis: a side-wall violation never excuses a vertical one). The first keep-out iteration always runs, however late, so a starved machine never
  silently flies the colliding unconstrained plan. Failure is never garbage: invalid inputs
(non-finite state, implausible speed, far outside the volume) and failed solves give a flagged fallback,
the previous plan shifted and re-propagated from the measured state, else a braking command.
Constant-velocity predictions are clamped to the engagement volume: the opponent cannot leave it without
losing the game, so a prediction through the wall is not sound.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance.base import (
    GuidanceDecision,
    Plan,
    PointMassState,
    Role,
    SolverStats,
)
from sitl_peg.guidance.evader import EvaderPlanner
from sitl_peg.guidance.problem import (
    YAW_MODES,
    GuidanceConfigError,
    MpcConfig,
    VehicleLimits,
    hover_input,
    make_discretisation,
    saturate_thrust,
    tighten_thrust,
)
from sitl_peg.guidance.pursuer import PursuerPlanner
from sitl_peg.guidance.setpoint import braking_plan, choose_yaw_rad, make_decision
from sitl_peg.guidance.socp import PlanOutcome, SocpSolution

FloatArray = NDArray[np.float64]

#: a plan whose positions leave the volume margin by more than this (soft-volume slack, metres) is flagged
#: ``status = "volume_violated"``: the exact-penalty slack is non-zero only when no plan can stay inside
VOLUME_SLACK_TOLERANCE_M = 0.01


class _SolveTally:
    """Adds up the cone programs of one decision (solves, interior-point iterations, solve time)."""

    def __init__(self) -> None:
        self.solves, self.iterations, self.solve_time_s = 0, 0, 0.0

    def count(self, out: PlanOutcome) -> PlanOutcome:
        self.solves += out.solves
        self.iterations += out.ipm_iterations
        self.solve_time_s += out.solve_time_s
        return out

    def totals(self) -> tuple[int, int, float]:
        return self.solves, self.iterations, self.solve_time_s


@dataclass(frozen=True)
class LevelKConfig:
    """Game-level tuning of the level-k law (the MPC itself is :class:`MpcConfig`)."""

    level_k: int = 1
    keepout_separation_m: float = 2.0
    keepout_max_iterations: int = 4
    keepout_tolerance_m: float = 0.1
    trust_region_m: float = 3.0
    evader_iterations: int = 3
    prediction_iterations: int = 1
    evader_tolerance: float = 1e-3
    yaw_mode: str = "velocity"
    fixed_yaw_rad: float = 0.0
    thrust_margin: float = 0.85
    max_plausible_speed_mps: float = 60.0
    max_plausible_breach_m: float = 100.0
    braking_gain_per_s: float = 1.0

    def __post_init__(self) -> None:
        def integer(name: str, lo: int, hi: int) -> None:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
                raise GuidanceConfigError(f"{name}: must be an integer in [{lo}, {hi}], got {v!r}")

        def number(name: str, lo: float, positive: bool = True) -> None:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(float(v)):
                raise GuidanceConfigError(f"{name}: must be a finite number, got {v!r}")
            if v < lo or (positive and v <= lo):
                raise GuidanceConfigError(f"{name}: must be {'>' if positive else '>='} {lo}, got {v!r}")

        integer("level_k", 0, 5)
        integer("keepout_max_iterations", 1, 50)
        integer("evader_iterations", 1, 50)
        integer("prediction_iterations", 1, 50)
        number("keepout_separation_m", 0.0, positive=False)
        number("keepout_tolerance_m", 0.0)
        number("trust_region_m", 0.0)
        number("evader_tolerance", 0.0, positive=False)
        number("fixed_yaw_rad", -1e9, positive=False)
        number("max_plausible_speed_mps", 0.0)
        number("max_plausible_breach_m", 0.0)
        number("braking_gain_per_s", 0.0)
        number("thrust_margin", 0.0)
        if self.thrust_margin > 1.0:
            raise GuidanceConfigError(f"thrust_margin: must be in (0, 1], got {self.thrust_margin!r}")
        if self.yaw_mode not in YAW_MODES:
            raise GuidanceConfigError(f"yaw_mode: must be one of {YAW_MODES}, got {self.yaw_mode!r}")


def constant_velocity_prediction(
    state: PointMassState, horizon_steps: int, dt_s: float, volume: EngagementVolume | None
) -> FloatArray:
    """Positions (N+1, 3) at k = 0..N of a vehicle holding its velocity, clamped to the volume."""
    k = np.arange(horizon_steps + 1)[:, None] * dt_s
    p: FloatArray = np.asarray(state.position_ned_m, float)[None] + k * np.asarray(state.velocity_ned_mps, float)[None]
    return p if volume is None else np.asarray(np.clip(p, volume.lower, volume.upper), dtype=np.float64)


def _finite_state(s: PointMassState) -> bool:
    p, v = np.asarray(s.position_ned_m, float), np.asarray(s.velocity_ned_mps, float)
    return p.shape == (3,) and v.shape == (3,) and bool(np.all(np.isfinite(p)) and np.all(np.isfinite(v)))


class LevelKGuidance:
    """Level-k convex-MPC guidance for one vehicle (pursuer or evader). Implements ``Guidance``.

    ``opponent_limits`` models what the opponent can do (defaults to this vehicle's own limits).
    Memory: the last plan (for the shifted-plan fallback and warm linearisation) and the last applied input
    (for ``Delta u_0``).
    """

    def __init__(
        self,
        role: Role,
        mpc: MpcConfig,
        game: LevelKConfig,
        limits: VehicleLimits,
        volume: EngagementVolume,
        opponent_limits: VehicleLimits | None = None,
        name: str = "",
    ) -> None:
        self.role, self.mpc, self.game, self.limits, self.volume, self.name = role, mpc, game, limits, volume, name
        self.opponent_limits = opponent_limits or limits
        self.disc = make_discretisation(mpc.discretisation, mpc.dt_s)
        self._own_pursuer = PursuerPlanner(mpc, limits, volume) if role is Role.PURSUER else None
        self._own_evader = EvaderPlanner(mpc, limits, volume) if role is Role.EVADER else None
        self._opp_pursuer = PursuerPlanner(mpc, self.opponent_limits, volume) if role is Role.EVADER else None
        self._opp_evader = EvaderPlanner(mpc, self.opponent_limits, volume) if role is Role.PURSUER else None
        self.reset()

    def reset(self) -> None:
        """Forget the memory (a new set of the game, a reposition)."""
        self._last_plan: Plan | None = None
        self._last_inputs: FloatArray | None = None
        self._last_u = hover_input()
        self._last_yaw = 0.0
        self._last_position = self.volume.centre_ned_m

    # ------------------------------------------------------------------ helpers
    def _sample_plans(self, plans: Sequence[Plan], t_s: float) -> FloatArray:
        """Teammates' broadcast plans at this vehicle's k = 0..N, (M, N+1, 3), as ``Plan.sample`` interpolates
        them (linear between their points, clamped at their ends), vectorised over the grid."""
        N = self.mpc.horizon_steps
        out = []
        for plan in plans:
            # a malformed broadcast (bad dt, wrong shapes, NaN) is ignored rather than trusted
            try:
                dt, t0 = float(plan.dt_s), float(plan.t0_s)
                if not (math.isfinite(dt) and dt > 0 and math.isfinite(t0)):
                    continue
                P = np.asarray(plan.positions_ned_m, float)
                n = int(plan.horizon_steps)
                if n < 1 or P.shape != (n + 1, 3):
                    continue
                tau = np.clip((t_s + self.mpc.dt_s * np.arange(N + 1) - t0) / dt, 0.0, float(n))
                k = np.minimum(tau.astype(np.int64), n - 1)
                a = (tau - k)[:, None]
                pts = (1.0 - a) * P[k] + a * P[k + 1]
            except (ValueError, IndexError, TypeError, AttributeError):
                continue
            if np.all(np.isfinite(pts)):
                out.append(pts)
        return np.array(out).reshape(len(out), N + 1, 3)

    def _plan_from(self, t_s: float, x0: FloatArray, sol: SocpSolution) -> tuple[Plan, float]:
        """Repair a non-tight relaxation (stretch ``||u_k|| < u_min``), re-propagate from x0, make a Plan."""
        U, _ = tighten_thrust(sol.inputs, self.limits)
        X = self.disc.propagate(x0, U)
        N = self.mpc.horizon_steps
        plan = Plan(t_s, self.mpc.dt_s, X[:, :3].copy(), X[:, 3:].copy(), U[:N].copy())
        return plan, sol.relaxation_gap_mps2

    def _prediction_plan(self, t_s: float, first: FloatArray, positions: FloatArray) -> Plan:
        """An opponent prediction (positions at k = 1..N) as a Plan; velocities by finite differences."""
        P = np.vstack([first[None], positions])
        V = np.gradient(P, self.mpc.dt_s, axis=0)
        A = np.diff(V, axis=0) / self.mpc.dt_s
        return Plan(t_s, self.mpc.dt_s, P, V, A - np.array([0.0, 0.0, 9.80665]))

    def _fallback(self, t_s: float, own: PointMassState, reason: str, t_start: float, opponents: Sequence[PointMassState]) -> GuidanceDecision:
        """Previous plan shifted to now and re-propagated from the measured state, else braking."""
        N = self.mpc.horizon_steps
        plan: Plan | None = None
        kind = "braking"
        if self._last_plan is not None and self._last_inputs is not None and _finite_state(own):
            shift = round((t_s - self._last_plan.t0_s) / self.mpc.dt_s)
            if 0 <= shift < N:
                U = self._last_inputs[shift:]
                pad = np.repeat(U[-1:], self._last_inputs.shape[0] - U.shape[0], axis=0)
                U = np.array([saturate_thrust(u, self.limits) for u in np.vstack([U, pad])])
                x0 = np.concatenate([own.position_ned_m, own.velocity_ned_mps])
                X = self.disc.propagate(x0, U)
                if np.all(np.isfinite(X)):
                    plan = Plan(t_s, self.mpc.dt_s, X[:, :3].copy(), X[:, 3:].copy(), U[:N].copy())
                    kind = "shifted_plan"
                    self._last_inputs = U
        if plan is None:
            pos = own.position_ned_m if _finite_state(own) else self._last_position
            vel = own.velocity_ned_mps if _finite_state(own) else np.zeros(3)
            plan = braking_plan(t_s, pos, vel, self.limits, self.volume, self.disc, N, self.game.braking_gain_per_s)
            self._last_inputs = None
        stats = SolverStats(
            status=reason if reason.startswith("fallback") else f"fallback:{reason}",
            solve_time_s=time.perf_counter() - t_start,
            fallback=kind,
            level_k=0,
            solves=0,
        )
        return self._finish(t_s, plan, stats, (), opponents, keep_plan=kind == "shifted_plan")

    def _finish(
        self,
        t_s: float,
        plan: Plan,
        stats: SolverStats,
        predictions: Sequence[Plan],
        opponents: Sequence[PointMassState],
        keep_plan: bool = True,
    ) -> GuidanceDecision:
        yaw = choose_yaw_rad(
            self.game.yaw_mode,
            plan.positions_ned_m[0],
            plan.velocities_ned_mps[min(1, plan.horizon_steps)],
            [o.position_ned_m for o in opponents],
            self._last_yaw,
            self.game.fixed_yaw_rad,
        )
        decision = make_decision(plan, stats, self.limits, yaw, predictions)
        self._last_yaw = yaw
        self._last_u = decision.acceleration_ned_mps2 - np.array([0.0, 0.0, 9.80665])
        if np.all(np.isfinite(plan.positions_ned_m[0])):
            self._last_position = plan.positions_ned_m[0].copy()
        self._last_plan = plan if keep_plan else None
        return decision

    # ------------------------------------------------------------------ decide
    def decide(
        self,
        t_s: float,
        own: PointMassState,
        opponents: Sequence[PointMassState],
        teammate_plans: Sequence[Plan] = (),
    ) -> GuidanceDecision:
        t_start = time.perf_counter()
        deadline = t_start + self.mpc.time_budget_s
        if not math.isfinite(t_s):
            return self._fallback(0.0 if self._last_plan is None else self._last_plan.t0_s, own, "invalid_time", t_start, ())
        if not _finite_state(own):
            return self._fallback(t_s, own, "invalid_own_state", t_start, ())
        if float(np.linalg.norm(own.velocity_ned_mps)) > self.game.max_plausible_speed_mps:
            return self._fallback(t_s, own, "implausible_speed", t_start, ())
        if self.volume.breach_depth_m(own.position_ned_m) > self.game.max_plausible_breach_m:
            return self._fallback(t_s, own, "far_outside_volume", t_start, ())
        valid_opps = [
            o
            for o in opponents
            if _finite_state(o) and float(np.linalg.norm(o.velocity_ned_mps)) <= self.game.max_plausible_speed_mps
        ]
        if not valid_opps:
            return self._fallback(t_s, own, "no_valid_opponent", t_start, ())
        x0 = np.concatenate([np.asarray(own.position_ned_m, float), np.asarray(own.velocity_ned_mps, float)])
        if self.role is Role.PURSUER:
            # one evader in the game; if several are reported, chase the nearest
            target = min(valid_opps, key=lambda o: float(np.linalg.norm(o.position_ned_m - x0[:3])))
            result = self._decide_pursuer(t_s, x0, target, teammate_plans, deadline)
        else:
            result = self._decide_evader(t_s, x0, valid_opps, deadline)
        final, predictions, level, totals = result
        if final is None or not final.ok:
            return self._fallback(t_s, own, final.solution.status if final is not None else "no_solution", t_start, valid_opps)
        plan, gap = self._plan_from(t_s, x0, final.solution)
        status, fallback = final.solution.status, None
        if final.keepout_status == "violated":
            status, fallback = "keepout_violated", "keepout_least_violating"
        elif final.solution.max_volume_slack_m > VOLUME_SLACK_TOLERANCE_M:
            status = "volume_violated"  # no plan stays inside the margin from this state: the least violating one
        elif final.keepout_status == "unconverged":
            status = "keepout_unconverged"  # safe (separation kept) but the iterations stopped early
        stats = SolverStats(
            status=status,
            iterations=totals[1],
            solve_time_s=time.perf_counter() - t_start,
            fallback=fallback,
            level_k=level,
            keepout_iterations=final.keepout_iterations,
            relaxation_gap_mps2=gap,
            solves=totals[0],
        )
        U_full, _ = tighten_thrust(final.solution.inputs, self.limits)
        decision = self._finish(t_s, plan, stats, predictions, valid_opps)
        self._last_inputs = U_full
        return decision

    def _decide_pursuer(
        self, t_s: float, x0: FloatArray, evader: PointMassState, teammate_plans: Sequence[Plan], deadline: float
    ) -> tuple[PlanOutcome | None, list[Plan], int, tuple[int, int, float]]:
        own_planner, opp_planner = self._own_pursuer, self._opp_evader
        assert own_planner is not None and opp_planner is not None
        N, dt, g = self.mpc.horizon_steps, self.mpc.dt_s, self.game
        mates_all = self._sample_plans(teammate_plans, t_s)
        mates, mates_start = mates_all[:, 1:], mates_all[:, 0]
        e_x0 = np.concatenate([evader.position_ned_m, evader.velocity_ned_mps])
        e_cv = constant_velocity_prediction(evader, N, dt, self.volume)[1:]
        # hover rollouts (constant velocity, unclamped) are dynamically feasible: MM starts and level-0 guesses
        hover = np.tile(hover_input(), (self.mpc.n_input_nodes, 1))
        e_rollout = self.disc.propagate(e_x0, hover)[1:, :3]
        tally = _SolveTally()
        count = tally.count

        def own_plan(reference: FloatArray, until: float = deadline) -> PlanOutcome:
            return count(
                own_planner.plan(
                    x0, self._last_u, reference, mates, g.keepout_separation_m, g.trust_region_m,
                    g.keepout_max_iterations, g.keepout_tolerance_m, until, mates_start,
                )
            )

        best: PlanOutcome | None = None
        best_pred, level = e_cv, 0
        # Algorithm 1 with U_p* initialised by the level-0 assumption (this pursuer at constant velocity):
        # the predicted evader at level 1 is then exactly a level-0 evader, and each level best-responds to
        # the level below.
        p_guess = self.disc.propagate(x0, hover)[1:, :3]
        e_guess = e_rollout
        for lvl in range(1, g.level_k + 1):
            if time.perf_counter() > deadline - 2e-3:
                break
            pursuers = np.concatenate([p_guess[None], mates], axis=0)
            br = count(
                opp_planner.plan(
                    e_x0, hover_input(), pursuers, e_guess, g.prediction_iterations, g.trust_region_m,
                    g.evader_tolerance, deadline,
                )
            )
            if not br.ok:
                break
            cand = own_plan(br.solution.positions_ned_m[1:])
            if not cand.ok:
                break
            best, best_pred, level = cand, br.solution.positions_ned_m[1:], lvl
            p_guess, e_guess = cand.solution.positions_ned_m[1:], best_pred
        if best is None:  # level 0 asked for, or no higher level completed in the budget
            best, best_pred, level = own_plan(e_cv, self._rescue_deadline(deadline)), e_cv, 0
        pred_plan = self._prediction_plan(t_s, np.asarray(evader.position_ned_m, float), best_pred)
        return best, [pred_plan], level, tally.totals()

    def _decide_evader(
        self, t_s: float, x0: FloatArray, pursuers: Sequence[PointMassState], deadline: float
    ) -> tuple[PlanOutcome | None, list[Plan], int, tuple[int, int, float]]:
        own_planner, opp_planner = self._own_evader, self._opp_pursuer
        assert own_planner is not None and opp_planner is not None
        N, dt, g = self.mpc.horizon_steps, self.mpc.dt_s, self.game
        guess = self._initial_guess(t_s, x0)
        tally = _SolveTally()
        count = tally.count

        best: PlanOutcome | None = None
        level = 0
        preds = np.array([constant_velocity_prediction(p, N, dt, self.volume)[1:] for p in pursuers])
        # Algorithm 2 with U_e* initialised by the level-0 assumption (this evader at constant velocity,
        # clamped to the hall as the pursuers' level-0 prediction is): the predicted pursuers at level 1 are
        # exactly level-0 pursuers.
        e_assumed = constant_velocity_prediction(PointMassState(x0[:3], x0[3:]), N, dt, self.volume)[1:]
        for lvl in range(1, g.level_k + 1):
            if time.perf_counter() > deadline - 2e-3:
                break
            responses = []
            for p in pursuers:
                p_x0 = np.concatenate([p.position_ned_m, p.velocity_ned_mps])
                out = count(opp_planner.plan(p_x0, hover_input(), e_assumed, deadline_s=deadline))
                if not out.ok:
                    break
                responses.append(out.solution.positions_ned_m[1:])
            if len(responses) != len(pursuers):
                break
            targets = np.array(responses)
            iters = g.evader_iterations if lvl == g.level_k else g.prediction_iterations
            cand = count(
                own_planner.plan(x0, self._last_u, targets, guess, iters, g.trust_region_m, g.evader_tolerance, deadline)
            )
            if not cand.ok:
                break
            best, preds_used, level = cand, targets, lvl
            e_assumed = guess = cand.solution.positions_ned_m[1:]
        if best is None:  # level 0 asked for, or no higher level completed in the budget
            best = count(
                own_planner.plan(
                    x0, self._last_u, preds, guess, g.evader_iterations, g.trust_region_m, g.evader_tolerance,
                    self._rescue_deadline(deadline),
                )
            )
            preds_used = preds
        pred_plans = [
            self._prediction_plan(t_s, np.asarray(p.position_ned_m, float), preds_used[j]) for j, p in enumerate(pursuers)
        ]
        return best, pred_plans, level, tally.totals()

    def _rescue_deadline(self, deadline: float) -> float:
        """The level-0 plan is the last resort before a fallback: if higher levels used up the budget it still
        gets a quarter of the budget (a short overrun beats flying a stale plan)."""
        return max(deadline, time.perf_counter() + 0.25 * self.mpc.time_budget_s)

    def _initial_guess(self, t_s: float, x0: FloatArray) -> FloatArray:
        """A dynamically feasible start for the evader's MM iterations: the previous inputs shifted and
        re-propagated from x0, else the hover (constant-velocity) rollout."""
        nu = self.mpc.n_input_nodes
        U = np.tile(hover_input(), (nu, 1))
        if self._last_plan is not None and self._last_inputs is not None:
            shift = round((t_s - self._last_plan.t0_s) / self.mpc.dt_s)
            if 0 <= shift < self.mpc.horizon_steps:
                tail = self._last_inputs[shift:]
                U = np.vstack([tail, np.repeat(tail[-1:], nu - tail.shape[0], axis=0)])
        return self.disc.propagate(x0, U)[1:, :3]


def with_overrides(limits: VehicleLimits, overrides: dict[str, float]) -> VehicleLimits:
    """Limits with some fields replaced (mission-file overrides), validated again."""
    return replace(limits, **overrides) if overrides else limits
