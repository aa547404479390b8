"""The guidance interface: what every onboard guidance law (convex MPC, level-k, baselines, user
scripts) takes and returns. Pure data, no I/O, no asyncio, so the orchestrator, the tests, the
benchmarks and the fast in-process simulator all call the same objects.

Frames: NED, metres, seconds. ``specific thrust`` u is thrust per unit mass (m/s^2) in NED; the
translational model is ``v_dot = u + g e3`` (gravity down, so hover is u = -g e3).
"""

from __future__ import annotations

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


@dataclass(frozen=True)
class SolverStats:
    """Health of one guidance decision, logged and shown on the scoreboard."""

    # "solved" (keep-out met or not needed), "keepout_unconverged" (stopped early, plan still keeps the
    # separation), "keepout_violated" (no iterate kept it: the least violating one is flown),
    # "volume_violated" (no plan from this state stays inside the volume margin: the least violating is flown),
    # "keepout_and_volume_violated" (both), or "fallback:<reason>" when the shifted previous plan or a braking
    # command replaced the solve. The safety statuses judge the flown (repaired, re-propagated) plan.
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
    #: the flown plan (after the repair) breaks the keep-out / leaves the volume margin; both can hold at once
    keepout_violated: bool = False
    volume_violated: bool = False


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
