"""From a planned input to what the autopilot consumes, and the safe commands used when planning fails.

The first input u_0 (specific thrust, NED) becomes (a) a kinematic acceleration setpoint ``u_0 + g e3`` for
PX4-style acceleration control and (b) an attitude + normalised collective thrust for attitude control:
the body -z axis along u_0 (``sitl_peg.rotations.attitude_from_thrust_direction``) with a chosen yaw, and
``||u_0|| / u_max_vehicle`` as PX4 interprets SET_ATTITUDE_TARGET thrust.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance.base import GuidanceDecision, Plan, SolverStats
from sitl_peg.guidance.problem import (
    GRAVITY_NED_MPS2,
    YAW_MODES,
    Discretisation,
    VehicleLimits,
    hover_input,
    make_discretisation,
    saturate_thrust,
)
from sitl_peg.rotations import attitude_from_thrust_direction

FloatArray = NDArray[np.float64]

_MIN_SPEED_FOR_YAW_MPS = 0.5


def choose_yaw_rad(
    yaw_mode: str,
    own_position_ned_m: FloatArray,
    planned_velocity_ned_mps: FloatArray,
    opponent_positions_ned_m: Sequence[FloatArray],
    last_yaw_rad: float,
    fixed_yaw_rad: float = 0.0,
) -> float:
    """Yaw for the attitude setpoint: face the planned velocity ("velocity"), the nearest opponent
    ("opponent", e.g. to keep a camera on it) or a constant ("fixed"). Keeps the last yaw when the choice is
    undefined (hovering, opponent overhead), so the heading never jumps for no reason."""
    if yaw_mode not in YAW_MODES:
        raise ValueError(f"yaw_mode: must be one of {YAW_MODES}, got {yaw_mode!r}")
    if yaw_mode == "fixed":
        return float(fixed_yaw_rad)
    if yaw_mode == "velocity":
        v = np.asarray(planned_velocity_ned_mps, float)
        if np.all(np.isfinite(v[:2])) and math.hypot(v[0], v[1]) > _MIN_SPEED_FOR_YAW_MPS:
            return math.atan2(v[1], v[0])
        return float(last_yaw_rad)
    best, best_d = None, math.inf
    for p in opponent_positions_ned_m:
        d = np.asarray(p, float) - np.asarray(own_position_ned_m, float)
        if np.all(np.isfinite(d)) and math.hypot(d[0], d[1]) > 1e-3 and float(np.linalg.norm(d)) < best_d:
            best, best_d = d, float(np.linalg.norm(d))
    return math.atan2(best[1], best[0]) if best is not None else float(last_yaw_rad)


def make_decision(
    plan: Plan,
    stats: SolverStats,
    limits: VehicleLimits,
    yaw_rad: float,
    predicted_opponents: Sequence[Plan] = (),
) -> GuidanceDecision:
    """Decision for the autopilot from a plan whose first input is the command. The command is passed
    through :func:`~sitl_peg.guidance.problem.saturate_thrust`, so it satisfies the vehicle's real thrust
    set even if the solver's tolerance or a repair left it a hair outside."""
    u0 = saturate_thrust(plan.specific_thrust_ned_mps2[0], limits)
    return GuidanceDecision(
        acceleration_ned_mps2=u0 + GRAVITY_NED_MPS2,
        attitude_q_wxyz=attitude_from_thrust_direction(u0, yaw_rad),
        thrust_normalised=min(1.0, max(0.0, math.sqrt(float(u0 @ u0)) / limits.u_max_vehicle_mps2)),
        plan=plan,
        stats=stats,
        predicted_opponents=tuple(predicted_opponents),
    )


def braking_input(
    position_ned_m: FloatArray,
    velocity_ned_mps: FloatArray,
    limits: VehicleLimits,
    volume: EngagementVolume,
    gain_per_s: float = 1.0,
) -> FloatArray:
    """A safe specific thrust: hover plus velocity damping, plus a pull back towards the volume when outside.

    Used when no optimised plan can be trusted. It needs no solver and cannot fail: non-finite states give
    plain hover.
    """
    p = np.asarray(position_ned_m, float)
    v = np.asarray(velocity_ned_mps, float)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        return hover_input()
    lo, hi = volume.lower, volume.upper
    outside = np.clip(p, lo, hi) - p  # points back inside, zero inside
    a_des = -gain_per_s * v + 0.5 * gain_per_s * gain_per_s * outside
    return saturate_thrust(a_des - GRAVITY_NED_MPS2, limits)


def braking_plan(
    t0_s: float,
    position_ned_m: FloatArray,
    velocity_ned_mps: FloatArray,
    limits: VehicleLimits,
    volume: EngagementVolume,
    disc: Discretisation,
    horizon_steps: int,
    gain_per_s: float = 1.0,
) -> Plan:
    """The braking law rolled out over the horizon (re-evaluated at each node) as a finite plan.

    The rollout holds each input over its step (zero-order hold, what the vehicle does with a held
    setpoint) whatever the planning scheme. A state that is not finite cannot be rolled out; the plan then holds the volume centre at rest, which is
    a placeholder clearly flagged by the ``braking`` fallback, never NaN.
    """
    p = np.asarray(position_ned_m, float)
    v = np.asarray(velocity_ned_mps, float)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        p, v = volume.centre_ned_m, np.zeros(3)
    zoh = disc if not disc.uses_next_input else make_discretisation("zoh", disc.dt_s)
    X = np.empty((horizon_steps + 1, 6))
    U = np.empty((horizon_steps, 3))
    X[0] = np.concatenate([p, v])
    for k in range(horizon_steps):
        U[k] = braking_input(X[k, :3], X[k, 3:], limits, volume, gain_per_s)
        X[k + 1] = zoh.propagate(X[k], U[k : k + 1])[1]
    return Plan(t0_s, disc.dt_s, X[:, :3].copy(), X[:, 3:].copy(), U)
