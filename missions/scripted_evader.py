"""A mission script: fly the quick 1-vs-1 mission with a scripted figure-eight evader of your own instead of
the mission's MPC evader, through the same orchestrator (vehicle processes, MAVSDK offboard, referee, log).

    python missions/scripted_evader.py [--speed-factor 4] [--log-dir logs] [--amplitude-m 4] [--period-s 8]

Any object with ``role`` and ``decide(t_s, own, opponents, teammate_plans) -> GuidanceDecision`` is a
guidance (``sitl_peg.guidance.base.Guidance``); the orchestrator calls it at the mission's control rate in
its own worker process with the evader's telemetry, and streams the returned plan as offboard setpoints.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sitl_peg.guidance.base import (
    GuidanceDecision,
    Plan,
    PointMassState,
    Role,
    SolverStats,
)
from sitl_peg.rotations import attitude_from_thrust_direction

GRAVITY_MPS2 = 9.80665


class FigureEightEvader:
    """A scripted evader: a horizontal figure-eight (lemniscate of Gerono) around where it stands when the
    game starts, ``r(tau) = c + (A sin(w tau), A/2 sin(2 w tau), 0)``, w = 2 pi / period.

    The plan is the exact curve (position, velocity, and the specific thrust ``u = a - g e3`` that flies
    it), so a vehicle tracking it with position+velocity+acceleration setpoints follows it closely. With an
    amplitude larger than the room it flies out of the volume, which the referee scores as a breach."""

    role = Role.EVADER

    def __init__(
        self,
        amplitude_m: float = 3.0,
        period_s: float = 8.0,
        horizon_steps: int = 10,
        dt_s: float = 0.1,
        max_specific_thrust_mps2: float = 2.5 * GRAVITY_MPS2,
    ) -> None:
        for name, value in (("amplitude_m", amplitude_m), ("period_s", period_s), ("dt_s", dt_s)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
        self.amplitude_m = float(amplitude_m)
        self.omega_radps = 2.0 * math.pi / float(period_s)
        self.horizon_steps = int(horizon_steps)
        self.dt_s = float(dt_s)
        self.max_specific_thrust_mps2 = float(max_specific_thrust_mps2)
        self._centre_ned_m: np.ndarray | None = None
        self._t_start_s = 0.0

    def reset(self) -> None:
        """Called by the orchestrator before every game: re-anchor the figure-eight at the next decision."""
        self._centre_ned_m = None

    def _curve(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, w = self.amplitude_m, self.omega_radps
        tau = t_s - self._t_start_s
        assert self._centre_ned_m is not None
        zeros = np.zeros_like(tau)
        pos = self._centre_ned_m + np.stack([a * np.sin(w * tau), 0.5 * a * np.sin(2 * w * tau), zeros], axis=1)
        vel = np.stack([a * w * np.cos(w * tau), a * w * np.cos(2 * w * tau), zeros], axis=1)
        acc = np.stack([-a * w * w * np.sin(w * tau), -2 * a * w * w * np.sin(2 * w * tau), zeros], axis=1)
        return pos, vel, acc

    def decide(
        self, t_s: float, own: PointMassState, opponents: Sequence[PointMassState], teammate_plans: Sequence[Plan]
    ) -> GuidanceDecision:
        if self._centre_ned_m is None:
            self._centre_ned_m = np.asarray(own.position_ned_m, dtype=float).copy()
            self._t_start_s = t_s
        times = t_s + self.dt_s * np.arange(self.horizon_steps + 1)
        pos, vel, acc = self._curve(times)
        thrust = acc[:-1] - np.array([0.0, 0.0, GRAVITY_MPS2])  # u = a - g e3 (NED, z down)
        plan = Plan(t0_s=t_s, dt_s=self.dt_s, positions_ned_m=pos, velocities_ned_mps=vel, specific_thrust_ned_mps2=thrust)
        yaw_rad = math.atan2(vel[0, 1], vel[0, 0])
        u0 = thrust[0]
        return GuidanceDecision(
            acceleration_ned_mps2=acc[0],
            attitude_q_wxyz=attitude_from_thrust_direction(u0, yaw_rad),
            thrust_normalised=float(min(1.0, np.linalg.norm(u0) / self.max_specific_thrust_mps2)),
            plan=plan,
            stats=SolverStats(status="scripted", solves=0),
        )


def main(argv: list[str] | None = None) -> int:
    from sitl_peg.orchestrator import run_match

    here = Path(__file__).resolve().parent
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mission", type=Path, default=here / "quick_one_vs_one.toml")
    p.add_argument("--speed-factor", type=float, default=4.0)
    p.add_argument("--log-dir", type=Path, default=here.parent / "logs")
    p.add_argument("--amplitude-m", type=float, default=3.0)
    p.add_argument("--period-s", type=float, default=8.0)
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    evader = FigureEightEvader(amplitude_m=args.amplitude_m, period_s=args.period_s)
    result = run_match(
        args.mission, guidance_overrides={"evader": evader}, speed_factor=args.speed_factor,
        log_dir=args.log_dir, quiet=args.quiet,
    )  # fmt: skip
    print(f"winner: {result.winner}  ({result.end_reason})  log: {result.log_path}")
    return 1 if result.aborted else 0


if __name__ == "__main__":
    sys.exit(main())
