"""The pursuer's convex MPC: track the evader's predicted trajectory (thesis eq. 3.3, Problem 2), optionally
keeping clear of teammates (Problem 3). One cone-program template per problem shape, built on first use."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance import budget as budget_clock
from sitl_peg.guidance.keepout import plan_with_keepout
from sitl_peg.guidance.problem import MpcConfig, VehicleLimits
from sitl_peg.guidance.socp import PlanOutcome, SocpTemplate

FloatArray = NDArray[np.float64]


class PursuerPlanner:
    """Plans for one pursuer. ``plan`` takes predictions sampled at k = 1..N of the pursuer's own grid."""

    def __init__(self, config: MpcConfig, limits: VehicleLimits, volume: EngagementVolume) -> None:
        self.config, self.limits, self.volume = config, limits, volume
        self._free = SocpTemplate(config, limits, volume, mode="track")
        self._keepout: dict[int, SocpTemplate] = {}

    @property
    def reference_template(self) -> SocpTemplate:
        """The tracking program without keep-out (the first program of every plan)."""
        return self._free

    def keepout_template(self, n_teammates: int) -> SocpTemplate:
        """The tracking program with keep-out rows for ``n_teammates`` and the trust region."""
        tpl = self._keepout.get(n_teammates)
        if tpl is None:
            tpl = SocpTemplate(self.config, self.limits, self.volume, mode="track", n_keepout=n_teammates, trust_region=True)
            self._keepout[n_teammates] = tpl
        return tpl

    def plan(
        self,
        x0: FloatArray,
        u_last: FloatArray,
        evader_ned_m: FloatArray,
        teammates_ned_m: FloatArray | None = None,
        separation_m: float = 0.0,
        trust_radius_m: float = 3.0,
        keepout_max_iterations: int = 4,
        keepout_tolerance_m: float = 0.05,
        deadline_s: float | None = None,
        teammates_start_ned_m: FloatArray | None = None,
        warm_start_ned_m: FloatArray | None = None,
        warm_iterations: int | None = None,
    ) -> PlanOutcome:
        """Track ``evader_ned_m`` (N, 3); with teammates (M, N, 3) at k = 1..N and ``separation_m > 0`` keep clear
        of them in continuous time (``teammates_start_ned_m`` (M, 3): their positions at k = 0; see ``keepout``,
        also for ``warm_start_ned_m``, the previous plan carried forward, and ``warm_iterations``)."""
        deadline = budget_clock.now_s() + self.config.time_budget_s if deadline_s is None else deadline_s
        mates = np.zeros((0, self.config.horizon_steps, 3)) if teammates_ned_m is None else np.asarray(teammates_ned_m, float)
        if separation_m <= 0.0 or mates.shape[0] == 0:
            sol = self._free.solve(
                x0, u_last, reference_ned_m=evader_ned_m,
                time_limit_s=max(self.config.time_budget_s, deadline - budget_clock.now_s()),
            )
            return PlanOutcome(sol, 1, sol.iterations, sol.solve_time_s)
        return plan_with_keepout(
            self._free,
            self.keepout_template(mates.shape[0]),
            x0,
            u_last,
            evader_ned_m,
            mates,
            separation_m,
            trust_radius_m,
            keepout_max_iterations,
            keepout_tolerance_m,
            deadline,
            teammates_start_ned_m,
            warm_start_ned_m,
            warm_iterations,
        )
