"""Game-theoretic level-k guidance (thesis Algorithms 1 and 2) on the convex MPC: the ``"levelk_mpc"`` law.

Pursuer (Algorithm 1), decentralised for N pursuers vs one evader, keep-out from teammates' last broadcast
plans at every level:
  level 0: predict the evader at constant velocity (clamped to the hall) and plan against it;
  level l = 1..k: model the evader's best response (:class:`EvaderPlanner`) to this pursuer's level l-1 plan
  together with the teammates' plans, then plan against that model. The algorithm needs a first U_p* before
  any optimisation: the pursuer's previous plan carried forward (constant velocity on a cold start), see
  :meth:`LevelKGuidance._self_model`.
Evader (Algorithm 2), the mirror: level 0 plans against constant-velocity pursuers; level l models each
pursuer's tracking response to the evader's level l-1 plan (level 0: the evader at constant velocity, what a
level-0 pursuer assumes), from that pursuer's observed state, with that pursuer's limits and without the
pursuers' mutual keep-out. ``evader_hedge`` says how the flown plan weighs the pursuer models of levels 0..k
(the evader does not know at which level the pursuers think): ``"mean"`` (default) maximises the mean distance
over them, ``"worst"`` the smallest, ``"none"`` uses level k alone, whose best response runs past pursuers that do
not behave as modelled.

Opponent models (:mod:`~sitl_peg.guidance.prediction`) run on a grid of ``model_step_ratio`` own steps per
step over the same horizon and carry their linearisation from one decision to the next (real-time iteration:
one minorize-maximize step per decision, ``warm_iterations``); only the flown plan is solved on the own grid. A
level-1 decision costs one own-grid program plus one model of about a quarter of its cost; level k adds
``2k - 1`` models (pursuer) or ``k`` per pursuer plus ``k - 1`` (evader; with ``models_per_decision``, below,
fewer). While the keep-out binds, a pursuer
starts its keep-out iterations from its carried plan (:func:`~sitl_peg.guidance.keepout.plan_with_keepout`) and
ends them after ``warm_iterations`` once an iterate keeps the separation: the keep-out linearisation too is
refined once per decision and carried on, so a level-1 decision in a squeeze costs one own-grid program plus the
model, as outside it. Measured in the cooperation campaign's games (seeds 1-30, one game each, as below), the
iterations to convergence (tolerance ``keepout_tolerance_m``) against one refinement: programs per pursuer
decision in the bench's recorded games median 3 -> 2 (mean 3.5 -> 2.7 in two_vs_one); mean time-point share
25.5 -> 24.4 % (two_vs_one) and 21.4 -> 21.2 % (three_vs_one), games with a capture 100 -> 93 % and 97 -> 100 %,
pursuer decisions flying a least-violating keep-out plan 7.3 -> 6.2 % and 10.4 -> 9.5 %, least distance between
two pursuers in any game 1.18 -> 0.38 m and 0.85 -> 1.09 m, pursuer breaches 0 -> 0 and 0 -> 1 (games are
chaotic: single games move both ways, these differences are within the spread of 30 games). The opponents' limits
come from their airframes (``build_guidance``'s ``opponent_airframes``) or the ``opponent_*`` parameters.

The evader maximises the sum of its (unsquared) distances, where thesis eq. 3.3 uses one quadratic J for both
sides. The gradient of the squared distance shrinks with the distance, so an evader maximising it cares least
about a pursuer exactly when it is close. Measured (24 thesis games as below, against the level-1 pursuer): the
squared objective gave away 9 time-points (4 with a proximal radius scaled down by the gradient's size, 0.6 m)
against 2, at a similar mean distance (5.5 / 5.2 m against 5.1 m); with the previous box-trust-region evader the
gap was wider (8 games: 23 time-points against 5 without tracking lag, 13 against 0 with 0.15 s of lag). The
pursuer keeps the thesis's quadratic tracking cost.

Measured in 24 seeded thesis 1-vs-1 point-mass games (``missions/one_vs_one_agile_evader.toml``: the thesis
hall, the x500 pursuer against the agile evader, the shipped guidance parameters, start positions as the mission
draws them for sets 12-35, 20 s each, no tracking lag; a time-point is a control period with the pursuer within the 1 m capture radius), the other side flying its
shipped level-1 law: pursuer level 0 / 1 / 2 took 0 / 2 / 2 time-points at a mean distance of 8.4 / 5.1 / 7.1 m;
evader level 0 / 1 (mean hedge) / 1 (worst hedge) / 2 (mean hedge) gave away 0 / 2 / 220 / 798 time-points
(median closest approach 2.5 / 1.6 / 1.0 / 0.5 m). Level 1 is the better pursuer; for the evader level 0 is as
good as the hedged level 1 or a little better, and level 2 is worse in every variant measured (12 games, sets
0-11: unhedged 1736 of 2400 time-points, worst hedge 178).

The pursuer's capture hold (``MpcConfig.velocity_weight``, ``LevelKConfig.actuation_lag_s``). With thesis eq. 3.3
alone the pursuer reached the evader but could not stay within the capture radius: it arrived with several m/s of
closing speed (2.5-9 m/s relative speed on entering the radius), flew through and spent its thrust braking while
the evader turned away, and when it did follow, it trailed ~0.8 m behind (its plan expected to close in; about a
quarter of each planned velocity change was lost to the vehicle's actuation lag). Measured in the thesis 1-vs-1
campaign (``missions/campaigns/thesis_one_vs_one.toml``, 30 seeded matches, 180 games, in-process vehicles,
lockstep, 20 ms compute latency), the x500 pursuer against the shipped level-1 evader: games with a capture
74 % -> 96 %, pursuer time-points per game mean 3.8 -> 32.2 (max 17 -> 90), median closest approach 0.75 -> 0.37 m,
no breaches before or after, pursuer decision CPU (median) 2.24 -> 2.38 ms (the unchanged evader's 2.33 -> 2.39 ms
in the same runs; ``sitl-peg bench guidance``: one_vs_one level-1 pursuer 1.51 -> 1.57 cone programs a decision).
On the 10 held-back seeds (60 games): captures 77 -> 92 %, time-points per game 4.3 -> 31.6 (max 17 -> 86). The
cooperative missions (seeds 1-4, 24 games each, same settings): two_vs_one 5.8 -> 15.4 time-points per game,
three_vs_one 9.2 -> 14.5, no pursuer breach (one before, in three_vs_one). Each term alone helps far less (seeds 1-3, 18 games: 3.5
time-points per game without either, 19.6 with velocity_weight 2.0 alone, 44.1 with both; seeds 1-15, 90 games:
5.6 with the lead alone against 3.6). With a 15 s game time limit the pursuer won no game: the best games
reached 80-90 of the 100 time-points at the limit. Measured and not kept: a Huber tracking cost (iteratively reweighted, 1 or 2 m),
geometrically discounted tracking weights (0.8, 0.9), terminal_weight 10, r_weight 0.01 alone (more time-points,
and a pursuer breach at a top corner in 90 games), velocity_weight 0.5 with the lead (breaches at the ceiling in
top corners), wall_braking_fraction 0.6 (the pursuer stays away from an evader near a wall: 17 % captures) and
velocity_weight 1.0, 3.0 or 5.0 (fewer time-points than 2.0).

Where the shipped pursuer loses its time-points (the same campaign, 12 games traced tick by tick: the first game of
seeds 1-12). After the first capture both vehicles fly at the ceiling's margin, mostly at 5-8 m/s along the walls.
Of the 415 time-points lost after a first capture, 371 come in 16 runs of 5 or more (10 of them right after
the first capture). Such a run follows a capture entered at 1.3-5.6 m/s of relative speed (median 2.4) that held
2-14 time-points (median 5): the evader turns away (doubles back, often out of a corner) while the pursuer
still brakes the speed it arrived with (when the evader leaves the radius: evader 3.9-8.5 m/s, median 5.8, pursuer
1.8-8.2 m/s, median 3.6), opens 1.3-7.2 m, and the pursuer needs 1-5 s to close in again. The 16 shorter losses
follow captures entered at 0.7-2.8 m/s (median 1.2) that held 4-32 time-points (median 17). The approach to the
first capture takes 5.8 s on average (2.2-10 s, barely tied to the 6-20 m start distance; in 7 of the 12 traced
games the vertical offset averages 1.2-2.5 m during it, with descent limited to 1.5 m/s). So with a 15 s game time
limit no game was won: a win needed at most 49 of the first 150 time-points outside the radius, approach included. The level-1 evader model is the better predictor (mean error 0.53 / 1.7 /
5.4 m at 0.5 / 1 / 2 s ahead, constant velocity 0.90 / 3.1 / 8.0 m). With the game time limit at 17.5 s (as the
thesis missions now ship it) / 19.5 s instead of 15 s the same pursuer wins 7 of 194 / 41 of 245 games (30
matches; at 17.5 s 2 of 64 games on the 10 held-back seeds). Measured on seeds 1-10 (60 games;
shipped: 36.6 time-points a game, median 24, captures 98 %) and not kept: velocity weight 5 / 10 within 3 m of the
evader (17.7 / 8.2, captures 85 / 68 %: the pursuer matches a fleeing evader's velocity and stops closing in), 0.5
within 3 m (15.4), 5 within 1.2 m and 4 within 1.5 m (36.0 / 36.5), a horizon of 10 steps (6.8), aiming 0.3 m
from the evader towards the hall's vertical centre line within 3 m (29.1), the vertical tracking weight x3 / x0.3
(31.7 / 34.2), ``thrust_margin`` 0.95 (31.6), ``wall_braking_fraction`` 1.0 (0.2, captures 7 %), and an evader
model that mirrors Algorithm 2 (the evader's own pursuer models, tracking and constant velocity, mean hedge) in
place of the best response to the carried plan (5.9, captures 28 %; its prediction error 0.68 m at 0.5 s).

The capturer role between pursuers (``capture_role_margin_m``, ``capturer_separation_m``). With the 2 m keep-out on
every pursuer, two pursuers can both be within the 1 m capture radius only on opposite sides of the evader, so
near the evader they push each other out of it: more pursuers scored fewer time-points. The pursuer nearer to the
evader than every teammate by the margin (0.3 m) keeps only 1.5 m from its teammates' plans; the others keep the
full 2 m, also from its plan. Measured (``missions/campaigns/cooperation.toml`` as in its header, seeds 1-12, one
game each; without -> with the role): two_vs_one captures 92 -> 100 %, mean time-point share 13.7 -> 29.5 %
(17.5 -> 42.2 time-points a game), three_vs_one 92 -> 100 %, 11.0 -> 30.2 % (13.3 -> 43.1), against the one
pursuer's 100 % and 26.1 % (37.6); least distance between two pursuers in any game 1.75 -> 1.18 m and 1.10 -> 0.85 m;
least-violating keep-out fallbacks 5.4 -> 5.6 % and 9.8 -> 9.8 % of the pursuers' decisions; no pursuer breach.
On the 5 held-back seeds: share 12.0 -> 10.5 % (two_vs_one) and 7.6 -> 23.4 % (three_vs_one), least distance
1.73 -> 1.29 m and 1.66 -> 1.58 m. Measured and not kept (the same 12 games, with the missions' own time budget):
the capturer without any keep-out (share 30.7 / 20.9 %, least distance 1.01 / 0.42 m, one pursuer breach in
three_vs_one) and with 1.0 m (29.6 / 29.8 %, 1.13 / 0.75 m).

The keep-out headway (``MpcConfig.keepout_headway_s``, 0.15 s in the cooperative missions). The keep-out alone
holds against the teammates' broadcast plans, which change from one decision to the next: two pursuers closing
at 3-4 m/s from 2.4 m apart near a wall (one chasing the evader towards the other) found no plan keeping the
separation for 8 decisions in a row and came within 0.38 m. The headway asks for the separation plus 0.15 s of
the closing speed along the keep-out normal at every step of the keep-out iterations (they run whenever the plan
without the keep-out comes within the separation in the horizon), so pursuers slow their approach early in the
plan. Measured over seeds 1-30 (one game each, as above; headway 0 / 0.15 / 0.3 s): least distance between two
pursuers 0.38 / 1.32 / 1.21 m (two_vs_one) and 1.09 / 1.23 / 1.19 m (three_vs_one);
pursuer decisions flying a least-violating keep-out plan 6.2 / 4.8 / 5.0 % and 9.5 / 7.7 / 6.2 %; mean
time-point share 24.4 / 24.8 / 20.9 % and 21.2 / 18.2 / 18.1 %; games with a capture 93 / 100 / 93 % and
100 / 97 / 97 %; pursuer breaches 0 / 2 / 0 and 1 / 0 / 0. The one pursuer on the same seeds: share 26.8 %,
captures 93 %, first capture 6.3 s (two and three pursuers: 4.9 and 4.6 s).

Carried pursuer models (``models_per_decision``, 1 in ``two_vs_one`` and ``three_vs_one``). An evader facing M
pursuers solves one pursuer model per pursuer and level; with ``models_per_decision = n < M`` it solves n of them
per level and decision, those carried longest (round robin), and carries the others: their last solve's inputs
re-timed to now and re-propagated from where that pursuer is now
(:meth:`~sitl_peg.guidance.prediction.ModelMemory.carried`), counted in ``SolverStats.models_carried``. A model
that has none young enough to carry is solved. Measured on the shipped missions' recorded point-mass games (as
``sitl-peg bench guidance`` replays them, 2 sets of 60 decisions), in cone programs of the flown plan's shape per
evader decision, all solved -> one solved: level 1 1.64 -> 1.50 (two_vs_one) and 1.74 -> 1.47 (three_vs_one),
level 2 2.27 -> 2.00 and 2.57 -> 2.02. Over seeds 1-30 (one game each, as above): pursuer time-point share
24.8 -> 20.7 % and 18.2 -> 13.8 % (paired difference per game -4.2 +- 4.2 and -4.5 +- 3.4 points, one standard
error: within the spread), games with a capture 100 -> 97 % and 97 -> 100 %, the evader's median decision CPU
4.82 -> 4.42 ms and 5.71 -> 4.75 ms; the pursuers (unchanged) came within 1.42 / 0.88 m of each other at least,
against 1.32 / 1.23 m, with 0 / 1 pursuer breaches against 2 / 0 (single games of chaotic play, as above).
Measured and not kept, the pursuer's mirror: solving its evader model every other decision and carrying it in
between (the same seeds, with the evader as shipped): share 26.8 -> 17.7 % in one_vs_one (-9.1 +- 3.5 points),
20.7 -> 12.2 % in two_vs_one (-8.4 +- 3.0), 13.8 -> 18.0 % in three_vs_one (+4.2 +- 2.5), for a median pursuer
decision 3.34 -> 3.00 ms (one_vs_one): a pursuer needs its prediction of the evader fresh at every decision.

Each decision respects a time budget (``MpcConfig.time_budget_s``): if the budget runs out, the highest
completed level is used and reported in ``SolverStats.level_k``.

Keep-out outcome in ``SolverStats`` (pursuers with teammates, see :mod:`~sitl_peg.guidance.keepout`; the keep-out
holds in continuous time for the plans as ``Plan.sample`` interpolates them):
  ``status = "solved"`` (or ``"solved_inaccurate"``): no keep-out needed, or the iterations converged;
  ``status = "keepout_unconverged"``: the iteration bound (or the time guard) stopped them, the plan returned
  is the last iterate that keeps the separation (safe, maybe suboptimal);
  ``status = "keepout_violated"``: the flown plan misses the separation by more than ``SEPARATION_TOLERANCE_M``;
  with ``fallback = "keepout_least_violating"`` because no iterate kept it (physically infeasible against the
  teammates' broadcast plans, or cut short: the plan returned is the one farthest from them among the iterates
  that leave the volume margin least), without a fallback because the thrust repair moved the plan;
  ``status = "volume_violated"``: the flown plan leaves the volume margin by more than ``VOLUME_SLACK_TOLERANCE_M``
  (the soft-volume slack is non-zero only when no plan from this state can stay inside it; it is the least
  violating one, per axis: a side-wall violation never excuses a vertical one);
  ``status = "keepout_and_volume_violated"``: both. The flags ``keepout_violated`` and ``volume_violated`` say the
  same. These statuses judge the plan that is flown and broadcast, after :func:`tighten_thrust` repaired a
  non-tight relaxation (``thrust_repair_mps2``) and the plan was re-propagated.
The first keep-out iteration always runs, however late, so a starved machine never silently flies the colliding
unconstrained plan. Failure is never garbage: invalid inputs (non-finite state, implausible speed, far outside
the volume) and failed solves give a flagged fallback, the previous plan shifted and re-propagated from the
measured state, else a braking command. Constant-velocity predictions are clamped to the engagement volume:
the opponent cannot leave it without losing the game, so a prediction through the wall is not sound; the
linearisation of an evader model starts inside the volume margin (never from a path through a wall) and its
trust region is soft (proximal), so a model is never held beyond a soft wall by a hard trust region.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance import budget as budget_clock
from sitl_peg.guidance.base import (
    DecisionStatus,
    GuidanceDecision,
    Plan,
    PointMassState,
    Role,
    SolverStats,
    fallback_status,
)
from sitl_peg.guidance.evader import EvaderPlanner
from sitl_peg.guidance.keepout import SEPARATION_TOLERANCE_M, plan_separation_m
from sitl_peg.guidance.prediction import (
    CarriedModel,
    ModelGrid,
    ModelMemory,
    clipped_constant_velocity,
    margin_box,
)
from sitl_peg.guidance.problem import (
    GRAVITY_NED_MPS2,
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
from sitl_peg.settings import Settings, setting

FloatArray = NDArray[np.float64]

#: a flown plan that leaves the volume margin by more than this (metres) is flagged ``volume_violated`` (the
#: exact-penalty slack is non-zero only when no plan can stay inside); one that misses the keep-out separation by
#: more than ``keepout.SEPARATION_TOLERANCE_M`` (1 mm, the keep-out iterations' own test) ``keepout_violated``
VOLUME_SLACK_TOLERANCE_M = 0.01
#: how a level-k evader weighs its pursuer models of levels 0..k: only level k ("none"), the worst of them
#: ("worst"), or the mean distance over them ("mean")
EVADER_HEDGES: tuple[str, ...] = ("none", "worst", "mean")


class _SolveTally:
    """Adds up the cone programs of one decision (solves, interior-point iterations, solve time), the iteration
    loops a convergence test stopped early, the warm starts used and the opponent models carried unsolved."""

    def __init__(self) -> None:
        self.solves, self.iterations, self.solve_time_s = 0, 0, 0.0
        self.early_stops = 0
        self.warm_starts = 0
        self.models_carried = 0

    def count(self, out: PlanOutcome) -> PlanOutcome:
        self.solves += out.solves
        self.iterations += out.ipm_iterations
        self.solve_time_s += out.solve_time_s
        self.early_stops += int(out.converged_early)
        self.warm_starts += int(out.warm_started)
        return out


@dataclass(frozen=True)
class LevelKConfig(Settings):
    """Game-level tuning of the level-k law (the MPC itself is :class:`MpcConfig`); mission-file keys of
    ``levelk_mpc``.

    The minorize-maximize loops (the evader's own plan, the evader models) stop early when a step moves no
    position by more than ``evader_step_tolerance_m`` from its linearisation point or the true objective improves
    by less than ``evader_tolerance`` (relative); a loop whose linearisation is carried from the previous decision
    (real-time iteration) runs at most ``warm_iterations`` steps.

    ``actuation_lag_s`` (T): the MPC models ``v' = u + g``, but a multirotor turns its thrust by tilting, so its
    horizontal acceleration follows the command with a lag (the x500 behind PX4-style control: ~0.1 s, measured
    as the delay that best aligns the commanded and the flown acceleration). The flown command leads the plan's
    first input by the first-order-lag inverse on the horizontal axes, ``u_cmd = u_0 + (T / dt) (u_0 - u_prev)``
    (``u_prev`` the previous plan's first input), saturated to the thrust set; the collective (vertical) thrust
    responds at the rotor time constant and is sent unchanged. The plan, the carried inputs and ``Delta u_0``
    keep the planned input. Not applied to fallbacks.
    """

    error = GuidanceConfigError

    level_k: int = setting(1, lo=0, hi=5, doc="reasoning level k (0: plan against constant-velocity opponents)")
    keepout_separation_m: float = setting(2.0, unit="m", lo=0.0,
                                          doc="least distance to the teammates' broadcast plans (pursuers)")  # fmt: skip
    keepout_max_iterations: int = setting(4, lo=1, hi=50, doc="keep-out iterations per decision at most")
    keepout_tolerance_m: float = setting(0.1, unit="m", lo=0.0, lo_open=True,
                                         doc="the keep-out iterations stop when no position moves by more")  # fmt: skip
    trust_region_m: float = setting(3.0, unit="m", lo=0.0, lo_open=True, doc="box trust region of the keep-out iterations")
    proximal_radius_m: float = setting(6.0, unit="m", lo=0.0, lo_open=True,
        doc="free step of the evader's minorize-maximize iterations (their proximal trust region)")  # fmt: skip
    evader_iterations: int = setting(3, lo=1, hi=50, doc="minorize-maximize steps for the evader's own plan at most")
    prediction_iterations: int = setting(3, lo=1, hi=50,
                                         doc="minorize-maximize steps for an evader model on a cold start at most")  # fmt: skip
    evader_tolerance: float = setting(1e-3, lo=0.0, doc="relative objective improvement that ends a minorize-maximize loop")
    evader_step_tolerance_m: float = setting(0.05, unit="m", lo=0.0,
                                             doc="largest position step that ends a minorize-maximize loop")  # fmt: skip
    model_step_ratio: int = setting(5, lo=1, hi=20, doc="own steps per step of the opponent models' grid (1: the own grid)")
    model_tolerance: float = setting(1e-5, lo=0.0, lo_open=True, hi=1e-3, doc="solver tolerance of the opponent models")
    models_per_decision: int = setting(0, lo=0, hi=50,
        doc="evader: pursuer models solved per level and decision at most, the longest-carried first; the others carried (0: all solved)")  # fmt: skip
    warm_iterations: int = setting(1, lo=1, hi=50,
        doc="steps of a loop with a carried linearisation (minorize-maximize; keep-out once an iterate keeps the separation)")  # fmt: skip
    evader_hedge: str = setting("mean", choices=EVADER_HEDGES, doc="how the evader weighs its pursuer models of levels 0..k")
    yaw_mode: str = setting("velocity", choices=YAW_MODES, doc="heading flown: along the velocity, at the opponent, or fixed")
    fixed_yaw_rad: float = setting(0.0, unit="rad", doc='heading of yaw_mode "fixed" (NED, from north)')
    thrust_margin: float = setting(0.85, lo=0.0, lo_open=True, hi=1.0,
                                   doc="share of the airframe's full thrust guidance may use (the rest: attitude headroom)")  # fmt: skip
    max_plausible_speed_mps: float = setting(60.0, unit="m/s", lo=0.0, lo_open=True,
                                             doc="an observed state faster than this is invalid (fallback)")  # fmt: skip
    max_plausible_breach_m: float = setting(100.0, unit="m", lo=0.0, lo_open=True,
                                            doc="an own state farther outside the volume is invalid (fallback)")  # fmt: skip
    actuation_lag_s: float = setting(0.0, unit="s", lo=0.0, hi=1.0,
                                     doc="first-order lag of the vehicle's acceleration response that the command leads (0: off)")  # fmt: skip
    braking_gain_per_s: float = setting(1.0, unit="1/s", lo=0.0, lo_open=True, doc="velocity damping of the braking fallback")
    capture_role_margin_m: float = setting(0.0, unit="m", lo=0.0,
        doc="pursuers: the one nearer to the evader than every teammate by this margin keeps only capturer_separation_m (0: off)")  # fmt: skip
    capturer_separation_m: float = setting(0.0, unit="m", lo=0.0,
        doc="the capturer's relaxed keep-out from its teammates' plans (0: none; they keep out of its plan)")  # fmt: skip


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

    ``opponent_limits`` models what the opponents can do: one VehicleLimits, or one per opponent in the order
    ``decide`` receives them (the mission's order); defaults to this vehicle's own limits.
    Memory: the last plan (for the shifted-plan fallback and the warm linearisation of the evader's own MM
    iterations), the last applied input (for ``Delta u_0``) and the opponent models of the last decision, one
    per level (:class:`~sitl_peg.guidance.prediction.ModelMemory`, the real-time iteration).
    """

    def __init__(
        self,
        role: Role,
        mpc: MpcConfig,
        game: LevelKConfig,
        limits: VehicleLimits,
        volume: EngagementVolume,
        opponent_limits: VehicleLimits | Sequence[VehicleLimits] | None = None,
        name: str = "",
    ) -> None:
        self.role, self.mpc, self.game, self.limits, self.volume, self.name = role, mpc, game, limits, volume, name
        if opponent_limits is None:
            opp: tuple[VehicleLimits, ...] = (limits,)
        elif isinstance(opponent_limits, VehicleLimits):
            opp = (opponent_limits,)
        else:
            opp = tuple(opponent_limits) or (limits,)
        self.opponent_limits = opp
        self.disc = make_discretisation(mpc.discretisation, mpc.dt_s)
        self.grid = ModelGrid.for_config(mpc, game.model_step_ratio, game.model_tolerance)
        model_cfg = self.grid.config
        if role is Role.PURSUER:
            self._own_pursuer: PursuerPlanner | None = PursuerPlanner(mpc, limits, volume)
            self._own_model_pursuer: PursuerPlanner | None = PursuerPlanner(model_cfg, limits, volume)
            self._opp_evader: EvaderPlanner | None = EvaderPlanner(model_cfg, opp[0], volume, proximal=True)
            self._own_evader: EvaderPlanner | None = None
            self._own_model_evader: EvaderPlanner | None = None
        else:
            self._own_pursuer = self._own_model_pursuer = self._opp_evader = None
            self._own_evader = EvaderPlanner(mpc, limits, volume, proximal=True)
            self._own_model_evader = EvaderPlanner(model_cfg, limits, volume, proximal=True)
        self._opp_pursuers: dict[VehicleLimits, PursuerPlanner] = {}
        self._model_cfg = model_cfg
        self._margin_lo, self._margin_hi = margin_box(volume, mpc.volume_margin_m)
        self._memory = ModelMemory(self.grid, self._margin_lo, self._margin_hi)
        self.reset()

    def reset(self) -> None:
        """Forget the memory (a new set of the game, a reposition)."""
        self._last_plan: Plan | None = None
        self._last_inputs: FloatArray | None = None
        self._last_u = hover_input()
        self._last_yaw = 0.0
        self._last_position = self.volume.centre_ned_m
        self._memory.clear()
        self._keepout_active = False  # the last plan needed the keep-out: start its iterations from that plan

    # ------------------------------------------------------------------ helpers
    def _opp_pursuer(self, j: int, n_pursuers: int) -> PursuerPlanner:
        """The model planner of pursuer j (its limits by mission order when one per opponent is known)."""
        opp = self.opponent_limits
        lim = opp[j] if len(opp) == n_pursuers else opp[0]
        planner = self._opp_pursuers.get(lim)
        if planner is None:
            planner = self._opp_pursuers[lim] = PursuerPlanner(self._model_cfg, lim, self.volume)
        return planner

    def _sample_plans(self, plans: Sequence[Plan], times_s: FloatArray) -> FloatArray:
        """Teammates' broadcast plans at ``times_s`` (K,), (M, K, 3), as ``Plan.sample`` interpolates them (linear
        between their points, clamped at their ends), vectorised over the instants."""
        times = np.asarray(times_s, float)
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
                tau = np.clip((times - t0) / dt, 0.0, float(n))
                k = np.minimum(tau.astype(np.int64), n - 1)
                a = (tau - k)[:, None]
                pts = (1.0 - a) * P[k] + a * P[k + 1]
            except (ValueError, IndexError, TypeError, AttributeError):
                continue
            if np.all(np.isfinite(pts)):
                out.append(pts)
        return np.array(out).reshape(len(out), times.size, 3)

    def _own_times_s(self, t_s: float) -> FloatArray:
        return t_s + self.mpc.dt_s * np.arange(self.mpc.horizon_steps + 1, dtype=np.float64)

    def _plan_from(self, t_s: float, x0: FloatArray, sol: SocpSolution) -> tuple[Plan, FloatArray, float]:
        """Repair a non-tight relaxation (stretch ``||u_k|| < u_min``), re-propagate from x0, make a Plan.
        Returns the plan, the repaired input nodes and the largest repaired shortfall (m/s^2, 0 when tight)."""
        U, shortfall = tighten_thrust(sol.inputs, self.limits)
        X = self.disc.propagate(x0, U)
        N = self.mpc.horizon_steps
        plan = Plan(t_s, self.mpc.dt_s, X[:, :3].copy(), X[:, 3:].copy(), U[:N].copy())
        return plan, U, shortfall

    def _cv_plan(self, t_s: float, opponent: PointMassState) -> Plan:
        """The level-0 prediction (constant velocity, clamped to the volume) as a Plan on the own grid."""
        N, dt = self.mpc.horizon_steps, self.mpc.dt_s
        P = constant_velocity_prediction(opponent, N, dt, self.volume)
        V = np.gradient(P, dt, axis=0)
        return Plan(t_s, dt, P, V, np.tile(hover_input(), (N, 1)))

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
            status=fallback_status(reason),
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
        flown = plan
        lag = self.game.actuation_lag_s
        if lag > 0.0 and stats.fallback is None and np.all(np.isfinite(plan.specific_thrust_ned_mps2[0])):
            u0 = plan.specific_thrust_ned_mps2[0]
            lead = u0.copy()
            lead[:2] += (lag / self.mpc.dt_s) * (u0[:2] - self._last_u[:2])
            lead = saturate_thrust(lead, self.limits)
            U = plan.specific_thrust_ned_mps2.copy()
            U[0] = lead
            flown = replace(plan, specific_thrust_ned_mps2=U)
        decision = make_decision(flown, stats, self.limits, yaw, predictions)
        self._last_yaw = yaw
        if lag > 0.0:  # the planned input, not the led command, is where the next plan's Delta u_0 starts
            self._last_u = saturate_thrust(plan.specific_thrust_ned_mps2[0], self.limits)
        else:
            self._last_u = decision.acceleration_ned_mps2 - GRAVITY_NED_MPS2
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
        deadline = budget_clock.now_s() + self.mpc.time_budget_s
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
        tally = _SolveTally()
        separation = self.game.keepout_separation_m  # from the teammates' plans, this decision
        mates_all = np.zeros((0, self.mpc.horizon_steps + 1, 3))
        if self.role is Role.PURSUER:
            # one evader in the game; if several are reported, chase the nearest
            target = min(valid_opps, key=lambda o: float(np.linalg.norm(o.position_ned_m - x0[:3])))
            if self.game.keepout_separation_m > 0.0 and teammate_plans:
                mates_all = self._sample_plans(teammate_plans, self._own_times_s(t_s))
            model_mates = mates_all.shape[0] > 0
            if model_mates and self._is_capturer(x0, target, mates_all):
                # the teammates keep out of this plan: the capturer keeps only the relaxed separation (or none)
                separation = self.game.capturer_separation_m
                if separation <= 0.0:
                    mates_all = np.zeros((0, self.mpc.horizon_steps + 1, 3))
            final, predictions, level = self._decide_pursuer(
                t_s, x0, target, teammate_plans, mates_all, deadline, tally, model_mates, separation
            )
        else:
            final, predictions, level = self._decide_evader(t_s, x0, valid_opps, deadline, tally)
        if final is None or not final.ok:
            return self._fallback(t_s, own, final.solution.status if final is not None else "no_solution", t_start, valid_opps)
        plan, U_full, repaired = self._plan_from(t_s, x0, final.solution)
        # the status judges the plan that is flown and broadcast (after the thrust repair), not the solver's
        volume_bad = self._volume_excess_m(plan) > VOLUME_SLACK_TOLERANCE_M
        keepout_bad = False
        self._keepout_active = False
        if mates_all.shape[0]:
            sep = plan_separation_m(plan.positions_ned_m, mates_all, separation)
            keepout_bad = sep < separation - SEPARATION_TOLERANCE_M
            # the next decision starts its keep-out iterations from this plan while the keep-out binds (a plan that
            # needed it and touches the separation, within the iterations' tolerance)
            self._keepout_active = (
                final.keepout_status != "not_needed"
                and sep < separation + self.game.keepout_tolerance_m
            )
        status = final.solution.status
        if keepout_bad and volume_bad:
            status = DecisionStatus.KEEPOUT_AND_VOLUME_VIOLATED
        elif keepout_bad:
            status = DecisionStatus.KEEPOUT_VIOLATED  # no iterate kept it (least violating flown), or the repair broke it
        elif volume_bad:
            status = DecisionStatus.VOLUME_VIOLATED  # no plan stays inside the margin from this state: the least violating one
        elif final.keepout_status in ("unconverged", "violated"):
            status = DecisionStatus.KEEPOUT_UNCONVERGED  # safe (separation kept) but the iterations stopped early
        stats = SolverStats(
            status=status,
            iterations=tally.iterations,
            solve_time_s=time.perf_counter() - t_start,
            fallback="keepout_least_violating" if final.keepout_status == "violated" and keepout_bad else None,
            level_k=level,
            keepout_iterations=final.keepout_iterations,
            relaxation_gap_mps2=final.solution.relaxation_gap_mps2,
            solves=tally.solves,
            thrust_repair_mps2=repaired,
            early_stops=tally.early_stops,
            warm_started=tally.warm_starts > 0,
            models_carried=tally.models_carried,
            keepout_violated=keepout_bad,
            volume_violated=volume_bad,
        )
        decision = self._finish(t_s, plan, stats, predictions, valid_opps)
        self._last_inputs = U_full
        return decision

    def reference_program(
        self,
        own: PointMassState,
        opponents: Sequence[PointMassState],
        t_s: float = 0.0,
        teammate_plans: Sequence[Plan] = (),
    ) -> SocpSolution:
        """One cone program of the shape of the flown plan's program, solved from this state against the
        constant-velocity predictions (the level-0 problem), without touching the law's memory: the unit in which
        benchmarks state what a whole decision costs. Pursuer: the tracking program; with ``teammate_plans`` (and
        a keep-out) the keep-out program of that many teammates, linearised at this pursuer's constant-velocity
        path (the shape of a plan flown from the keep-out iterations). Evader: the evasion program with as many
        targets as its flown plan has at ``level_k`` (with the hedge, one per pursuer and level 0..k), linearised
        at its constant-velocity path."""
        N, dt = self.mpc.horizon_steps, self.mpc.dt_s
        x0 = np.concatenate([np.asarray(own.position_ned_m, float), np.asarray(own.velocity_ned_mps, float)])
        preds = np.array([constant_velocity_prediction(o, N, dt, self.volume)[1:] for o in opponents])
        if self.role is Role.PURSUER:
            assert self._own_pursuer is not None
            mates = self._sample_plans(teammate_plans, self._own_times_s(t_s)) if teammate_plans else np.zeros((0, N + 1, 3))
            if self.game.keepout_separation_m <= 0.0 or not mates.shape[0]:
                return self._own_pursuer.reference_template.solve(x0, self._last_u, reference_ned_m=preds[0])
            return self._own_pursuer.keepout_template(mates.shape[0]).solve(
                x0, self._last_u, reference_ned_m=preds[0],
                linearisation_ned_m=self._cold_guess(x0, dt * np.arange(1, N + 1, dtype=np.float64)),
                keepout_plans_ned_m=mates[:, 1:], keepout_separation_m=self.game.keepout_separation_m,
                trust_radius_m=self.game.trust_region_m, keepout_start_ned_m=mates[:, 0],
            )  # fmt: skip
        assert self._own_evader is not None
        copies = self.game.level_k + 1 if (self.game.evader_hedge != "none" and self.game.level_k >= 1) else 1
        targets = np.stack([preds] * copies, axis=1)  # (M, hypotheses, N, 3)
        if self.game.evader_hedge == "worst":
            targets = targets.reshape(-1, N, 3)
        tpl = self._own_evader.template(targets.shape[0], self.game.proximal_radius_m)
        guess = self._cold_guess(x0, dt * np.arange(1, N + 1, dtype=np.float64))
        return tpl.solve(x0, self._last_u, targets_ned_m=targets, linearisation_ned_m=guess)

    def _volume_excess_m(self, plan: Plan) -> float:
        """How far the plan's states k = 1..N leave the volume shrunk by the planning margin (0 inside)."""
        lo, hi = self._margin_lo, self._margin_hi
        R = plan.positions_ned_m[1:]
        return float(max(0.0, np.max(lo - R), np.max(R - hi)))

    def _cold_guess(self, state: FloatArray, times_s: FloatArray) -> FloatArray:
        """Cold linearisation point: the constant-velocity path clipped to the volume margin (inside the hall)."""
        return clipped_constant_velocity(state[:3], state[3:], times_s, self.volume, self.mpc.volume_margin_m)

    def _evader_model_guess(self, level: int, t_s: float, state: FloatArray, tally: _SolveTally) -> tuple[FloatArray, int]:
        """Linearisation of an evader model: the last decision's model of this level carried forward (warm, one
        MM step: ``warm_iterations``), else the cold guess (``prediction_iterations``)."""
        warm = self._memory.warm_start(level, t_s, state)
        if warm is not None:
            tally.warm_starts += 1
            return warm, self.game.warm_iterations
        return self._cold_guess(state, self.grid.times_s(0.0)[1:]), self.game.prediction_iterations

    def _decide_pursuer(
        self,
        t_s: float,
        x0: FloatArray,
        evader: PointMassState,
        teammate_plans: Sequence[Plan],
        mates_all: FloatArray,
        deadline: float,
        tally: _SolveTally,
        model_mates: bool = False,
        separation_m: float | None = None,
    ) -> tuple[PlanOutcome | None, list[Plan], int]:
        own_planner, own_model, evader_model = self._own_pursuer, self._own_model_pursuer, self._opp_evader
        assert own_planner is not None and own_model is not None and evader_model is not None
        g = self.game
        mates, mates_start = mates_all[:, 1:], mates_all[:, 0]
        e_x0 = np.concatenate([evader.position_ned_m, evader.velocity_ned_mps])
        count = tally.count

        warm_keepout = None
        if self._keepout_active and mates.shape[0]:
            carried, is_warm = self._initial_guess(t_s, x0)
            warm_keepout = carried if is_warm else None

        separation = g.keepout_separation_m if separation_m is None else separation_m

        def own_plan(reference: FloatArray, until: float = deadline) -> PlanOutcome:
            return count(
                own_planner.plan(
                    x0, self._last_u, reference, mates, separation, g.trust_region_m,
                    g.keepout_max_iterations, g.keepout_tolerance_m, until, mates_start, warm_keepout, g.warm_iterations,
                )
            )

        best: PlanOutcome | None = None
        prediction: Plan | None = None
        level = 0
        if g.level_k >= 1:
            # Algorithm 1 with U_p* initialised by the level-0 assumption (this pursuer at constant velocity):
            # the evader model at level 1 is what a level-0 evader does, and each level best-responds to the one
            # below. The models run on the coarse grid; only the last, flown plan runs on the own grid.
            tc = self.grid.times_s(t_s)
            mates_c = self._sample_plans(teammate_plans, tc[1:]) if model_mates else np.zeros((0, self.grid.steps, 3))
            p_model = self._self_model(t_s, x0)
            e_model: SocpSolution | None = None
            reached = 0
            for lvl in range(1, g.level_k + 1):
                if budget_clock.now_s() > deadline - 2e-3:
                    break
                guess, iters = self._evader_model_guess(lvl, t_s, e_x0, tally)
                pursuers = np.concatenate([p_model[None], mates_c], axis=0)
                br = count(
                    evader_model.plan(
                        e_x0, hover_input(), pursuers, guess, iters, g.proximal_radius_m, g.evader_tolerance, deadline,
                        g.evader_step_tolerance_m,
                    )
                )
                if not br.ok:
                    break
                self._memory.store(lvl, t_s, br.solution.inputs)
                e_model, reached = br.solution, lvl
                if lvl < g.level_k:  # this pursuer's response to it: what the next level's evader answers
                    resp = count(own_model.plan(x0, self._last_u, br.solution.positions_ned_m[1:], deadline_s=deadline))
                    if not resp.ok:
                        break
                    p_model = resp.solution.positions_ned_m[1:]
            if e_model is not None:
                prediction = self.grid.plan(t_s, e_model.states, e_model.inputs, self.volume)
                cand = own_plan(prediction.positions_ned_m[1:])
                if cand.ok:
                    best, level = cand, reached
        if best is None:  # level 0 asked for, or no higher level completed in the budget
            prediction = self._cv_plan(t_s, evader)
            best, level = own_plan(prediction.positions_ned_m[1:], self._rescue_deadline(deadline)), 0
        assert prediction is not None
        return best, [prediction], level

    def _is_capturer(self, x0: FloatArray, evader: PointMassState, mates_all: FloatArray) -> bool:
        """Whether this pursuer is the capturer (``capture_role_margin_m`` > 0): nearer to the evader than every
        teammate (their broadcast plans sampled at now) by more than the margin. The capturer keeps only
        ``capturer_separation_m`` from its teammates' plans (none at 0); every other pursuer keeps the full
        keep-out, also from the capturer's plan. Two pursuers both take the role only if their broadcast plans at
        now are off from where they are by more than the margin together."""
        margin = self.game.capture_role_margin_m
        if margin <= 0.0 or not mates_all.shape[0]:
            return False
        e = np.asarray(evader.position_ned_m, float)
        d_own = float(np.linalg.norm(e - x0[:3]))
        d_mates = np.linalg.norm(mates_all[:, 0] - e[None], axis=1)
        return bool(d_own + margin < float(np.min(d_mates)))

    def _decide_evader(
        self, t_s: float, x0: FloatArray, pursuers: Sequence[PointMassState], deadline: float, tally: _SolveTally
    ) -> tuple[PlanOutcome | None, list[Plan], int]:
        own_planner, own_model = self._own_evader, self._own_model_evader
        assert own_planner is not None and own_model is not None
        g = self.game
        count = tally.count
        M = len(pursuers)
        level = 0
        responses: list[SocpSolution | CarriedModel] = []
        all_levels: list[list[SocpSolution | CarriedModel]] = []
        if g.level_k >= 1:
            # Algorithm 2 with U_e* initialised by the level-0 assumption (this evader at constant velocity,
            # clamped to the hall as the pursuers' level-0 prediction is): the pursuer models at level 1 are
            # exactly level-0 pursuers. Models on the coarse grid, the flown plan on the own grid.
            e_model = self._self_model(t_s, x0)
            for lvl in range(1, g.level_k + 1):
                if budget_clock.now_s() > deadline - 2e-3:
                    break
                outs: list[SocpSolution | CarriedModel] = []
                solve = self._pursuer_models_to_solve(lvl, t_s, M)
                for j, p in enumerate(pursuers):
                    p_x0 = np.concatenate([p.position_ned_m, p.velocity_ned_mps])
                    key = ("pursuer", lvl, j, M)
                    carried = None if j in solve else self._memory.carried(key, t_s, p_x0)
                    if carried is not None:
                        tally.models_carried += 1
                        outs.append(carried)
                        continue
                    out = count(self._opp_pursuer(j, M).plan(p_x0, hover_input(), e_model, deadline_s=deadline))
                    if not out.ok:
                        break
                    if len(solve) < M:  # carrying: this model may stand in for the next decisions' solves
                        self._memory.store(key, t_s, out.solution.inputs)
                    outs.append(out.solution)
                if len(outs) != M:
                    break
                responses, level = outs, lvl
                all_levels.append(outs)
                if lvl < g.level_k:  # this evader's answer to them: what the next level's pursuers respond to
                    targets_c = np.array([r.positions_ned_m[1:] for r in outs])
                    guess, iters = self._evader_model_guess(lvl, t_s, x0, tally)
                    em = count(own_model.plan(
                        x0, self._last_u, targets_c, guess, iters, g.proximal_radius_m, g.evader_tolerance, deadline,
                        g.evader_step_tolerance_m,
                    ))
                    if not em.ok:
                        break
                    self._memory.store(lvl, t_s, em.solution.inputs)
                    e_model = em.solution.positions_ned_m[1:]
        guess, warm = self._initial_guess(t_s, x0)
        if warm:
            tally.warm_starts += 1
        iters = g.warm_iterations if warm else g.evader_iterations
        best: PlanOutcome | None = None
        pred_plans: list[Plan] = []
        if level >= 1:
            pred_plans = [self.grid.plan(t_s, r.states, r.inputs, self.volume) for r in responses]
            targets = np.array([pp.positions_ned_m[1:] for pp in pred_plans])
            if g.evader_hedge != "none":  # the pursuer models of every level 0..k, not only level k
                per_level = [[self.grid.plan(t_s, r.states, r.inputs, self.volume).positions_ned_m[1:] for r in rs] for rs in all_levels[:-1]]
                N, dt = self.mpc.horizon_steps, self.mpc.dt_s  # level 0: the pursuers at constant velocity (as _cv_plan)
                per_level.append([constant_velocity_prediction(p, N, dt, self.volume)[1:] for p in pursuers])
                hyp = np.concatenate([targets[:, None], np.array(per_level).transpose(1, 0, 2, 3)], axis=1)  # (M, k+1, N, 3)
                targets = hyp if g.evader_hedge == "mean" else hyp.reshape(-1, self.mpc.horizon_steps, 3)
            best = count(own_planner.plan(
                x0, self._last_u, targets, guess, iters, g.proximal_radius_m, g.evader_tolerance, deadline, g.evader_step_tolerance_m,
            ))
        if best is None or not best.ok:  # level 0 asked for, or no higher level completed in the budget
            pred_plans = [self._cv_plan(t_s, p) for p in pursuers]
            targets = np.array([pp.positions_ned_m[1:] for pp in pred_plans])
            best = count(
                own_planner.plan(
                    x0, self._last_u, targets, guess, iters, g.proximal_radius_m, g.evader_tolerance,
                    self._rescue_deadline(deadline), g.evader_step_tolerance_m,
                )
            )
            level = 0
        return best, pred_plans, level

    def _pursuer_models_to_solve(self, level: int, t_s: float, n_pursuers: int) -> set[int]:
        """Which pursuers' models of ``level`` this evader decision solves (``models_per_decision``): all of them
        (0, or at least as many as there are pursuers), else that many, the longest-carried first (round robin);
        the others are carried from their last solve, unless they have none young enough to carry."""
        n = self.game.models_per_decision
        if n <= 0 or n >= n_pursuers:
            return set(range(n_pursuers))
        age = {j: self._memory.age_s(("pursuer", level, j, n_pursuers), t_s) for j in range(n_pursuers)}
        return set(sorted(age, key=lambda j: (-age[j], j))[:n])

    def _self_model(self, t_s: float, x0: FloatArray) -> FloatArray:
        """What this vehicle's opponent models assume it does at level 0, on the model grid (steps, 3).

        Pursuer: its previous plan carried forward (inputs shifted to now, re-propagated from the measured state,
        the last input held past the old horizon), else constant velocity. A best response to a pursuer assumed
        to hold its velocity learns to dash past it, and a pursuer planning against that trails a target that
        simply flies on (measured: 2.2 m behind a constant-velocity target for 10 s, never capturing). Evader:
        constant velocity (clamped to the hall), what level-0 pursuers assume; the carried plan measured worse
        (the pursuer took 2 time-points instead of 0 in 12 thesis games, median closest approach 1.6 m instead of 2.7 m).
        """
        def cv() -> FloatArray:
            return constant_velocity_prediction(PointMassState(x0[:3], x0[3:]), self.grid.steps, self.grid.dt_s, self.volume)[1:]

        if self.role is Role.EVADER or self._last_plan is None or self._last_inputs is None:
            return cv()
        shift = round((t_s - self._last_plan.t0_s) / self.mpc.dt_s)
        if not 0 <= shift < self.mpc.horizon_steps:
            return cv()
        n_fine = self.grid.steps * self.grid.ratio
        tail = self._last_inputs[shift:]
        extra = n_fine + (self.mpc.n_input_nodes - self.mpc.horizon_steps) - tail.shape[0]
        U = np.vstack([tail, np.repeat(tail[-1:], max(0, extra), axis=0)])
        X = self.disc.propagate(x0, U)
        return np.asarray(np.clip(X[self.grid.ratio :: self.grid.ratio, :3][: self.grid.steps], self.volume.lower, self.volume.upper))

    def _rescue_deadline(self, deadline: float) -> float:
        """The level-0 plan is the last resort before a fallback: if higher levels used up the budget it still
        gets a quarter of the budget (a short overrun beats flying a stale plan)."""
        return max(deadline, budget_clock.now_s() + 0.25 * self.mpc.time_budget_s)

    def _initial_guess(self, t_s: float, x0: FloatArray) -> tuple[FloatArray, bool]:
        """A start for the evader's own MM iterations and whether it is warm: the previous inputs shifted and
        re-propagated from x0 (dynamically feasible, so the first step already ascends), else the cold guess."""
        nu = self.mpc.n_input_nodes
        if self._last_plan is not None and self._last_inputs is not None:
            shift = round((t_s - self._last_plan.t0_s) / self.mpc.dt_s)
            if 0 <= shift < self.mpc.horizon_steps:
                tail = self._last_inputs[shift:]
                U = np.vstack([tail, np.repeat(tail[-1:], nu - tail.shape[0], axis=0)])
                return self.disc.propagate(x0, U)[1:, :3], True
        return self._cold_guess(x0, self.mpc.dt_s * np.arange(1, self.mpc.horizon_steps + 1, dtype=np.float64)), False


def with_overrides(limits: VehicleLimits, overrides: dict[str, float]) -> VehicleLimits:
    """Limits with some fields replaced (mission-file overrides), validated again."""
    return replace(limits, **overrides) if overrides else limits
