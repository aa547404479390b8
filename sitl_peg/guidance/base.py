"""The guidance interface: what every onboard guidance law (convex MPC, level-k, baselines, user
scripts) takes and returns. Pure data, no I/O, no asyncio, so the orchestrator, the tests, the
benchmarks and the fast in-process simulator all call the same objects.

Frames: NED, metres, seconds. ``specific thrust`` u is thrust per unit mass (m/s^2) in NED; the
translational model is ``v_dot = u + g e3`` (gravity down, so hover is u = -g e3).
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from sitl_peg.vocabulary import Role

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PointMassState:
    """Translational state of a vehicle as guidance sees it (observed, not truth)."""

    position_ned_m: FloatArray
    velocity_ned_mps: FloatArray


@dataclass(frozen=True)
class Plan:
    """A predicted trajectory: states at t0 + k dt for k = 0..N and inputs for k = 0..N-1."""

    t0_s: float
    dt_s: float
    positions_ned_m: FloatArray  # (N+1, 3)
    velocities_ned_mps: FloatArray  # (N+1, 3)
    specific_thrust_ned_mps2: FloatArray  # (N, 3)

    @property
    def horizon_steps(self) -> int:
        return int(self.specific_thrust_ned_mps2.shape[0])

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(position, velocity, acceleration) at time t by linear interpolation, clamped to the plan."""
        n = self.horizon_steps
        tau = min(max((t_s - self.t0_s) / self.dt_s, 0.0), float(n))
        k = min(int(tau), n - 1)
        a = tau - k
        pos = (1 - a) * self.positions_ned_m[k] + a * self.positions_ned_m[k + 1]
        vel = (1 - a) * self.velocities_ned_mps[k] + a * self.velocities_ned_mps[k + 1]
        acc = self.specific_thrust_ned_mps2[k] + np.array([0.0, 0.0, 9.80665])
        return pos, vel, acc


class DecisionStatus(enum.StrEnum):
    """What one guidance decision's flown plan is; the values are the strings logged and shown.

    Solver outcomes other than these (e.g. ``"solved_inaccurate"``, ``"max_iterations"`` of a baseline) pass
    through as the solver names them; :meth:`SolverStats.kind` maps every status to one of these members."""

    SOLVED = "solved"  # keep-out met or not needed, every planned position inside the volume margin
    KEEPOUT_UNCONVERGED = "keepout_unconverged"  # iterations stopped early; the plan still keeps the separation
    KEEPOUT_VIOLATED = "keepout_violated"  # no iterate kept the separation: the least violating one is flown
    VOLUME_VIOLATED = "volume_violated"  # no plan from this state stays inside the margin: the least violating one
    KEEPOUT_AND_VOLUME_VIOLATED = "keepout_and_volume_violated"
    FALLBACK = "fallback"  # logged as "fallback:<reason>": the shifted previous plan or a braking command flown
    OTHER = "other"  # a solver's own status (kind() only)

    @property
    def violates_safety(self) -> bool:
        return self in (DecisionStatus.KEEPOUT_VIOLATED, DecisionStatus.VOLUME_VIOLATED,
                        DecisionStatus.KEEPOUT_AND_VOLUME_VIOLATED)  # fmt: skip


def fallback_status(reason: str) -> str:
    """The logged status of a fallback for ``reason`` (``"fallback:<reason>"``)."""
    prefix = f"{DecisionStatus.FALLBACK.value}:"
    return reason if reason.startswith(prefix) else prefix + reason


def decision_kind(status: str) -> DecisionStatus:
    """A logged status as a :class:`DecisionStatus` member (``"fallback:..."`` -> FALLBACK, unknown -> OTHER)."""
    if status == DecisionStatus.FALLBACK or status.startswith(f"{DecisionStatus.FALLBACK.value}:"):
        return DecisionStatus.FALLBACK
    try:
        return DecisionStatus(status)
    except ValueError:
        return DecisionStatus.OTHER


@dataclass(frozen=True)
class SolverStats:
    """Health of one guidance decision, logged and shown on the scoreboard."""

    #: a :class:`DecisionStatus` value, ``"fallback:<reason>"``, or a solver's own accepted status; the safety
    #: statuses judge the flown (repaired, re-propagated) plan
    status: str
    iterations: int = 0
    solve_time_s: float = 0.0
    fallback: str | None = None  # None, "shifted_plan", "braking", ...
    level_k: int = 0
    keepout_iterations: int = 0
    relaxation_gap_mps2: float = 0.0  # max over k of Gamma_k - ||u_k|| before repair
    solves: int = 1  # number of cone programs solved in this decision (opponent models included)
    #: largest ``u_min - ||u_k||`` the repair of a non-tight relaxation stretched away in the flown plan (0: none)
    thrust_repair_mps2: float = 0.0
    #: iteration loops (minorize-maximize, keep-out) that a convergence test stopped before their bound
    early_stops: int = 0
    #: some linearisation was carried from the previous decision (real-time iteration) instead of a cold guess
    warm_started: bool = False
    #: opponent models carried from an earlier decision (re-timed, re-propagated) instead of solved again
    models_carried: int = 0
    #: the flown plan (after the repair) breaks the keep-out / leaves the volume margin; both can hold at once
    keepout_violated: bool = False
    volume_violated: bool = False

    def kind(self) -> DecisionStatus:
        return decision_kind(self.status)


@dataclass(frozen=True)
class GuidanceDecision:
    """What guidance hands the autopilot edge for the next control period."""

    acceleration_ned_mps2: FloatArray  # kinematic acceleration setpoint (u + g e3)
    attitude_q_wxyz: FloatArray  # attitude whose thrust axis follows u, with the chosen yaw
    thrust_normalised: float  # ||u|| / u_max_vehicle in [0, 1]
    plan: Plan
    stats: SolverStats
    predicted_opponents: tuple[Plan, ...] = field(default_factory=tuple)


@runtime_checkable
class Guidance(Protocol):
    """An onboard guidance law. ``decide`` must be pure in its inputs plus the law's own memory
    (previous plan for warm starting / fallback)."""

    role: Role

    def decide(
        self,
        t_s: float,
        own: PointMassState,
        opponents: Sequence[PointMassState],
        teammate_plans: Sequence[Plan],
    ) -> GuidanceDecision: ...
