"""Classical pursuit baselines: pure (velocity) pursuit and 3-D true proportional navigation.

They exist to put the MPC in context: same ``Guidance`` interface, same limits, no optimisation.
Both compute a desired kinematic acceleration ``a`` (NED, m/s^2), turn it into specific thrust
``u = a - g e3`` and saturate ``u`` to the airframe's envelope ``u_min <= ||u|| <= u_max`` with tilt
``||u_xy|| <= tan(theta_max) * (-u_z)`` (:func:`saturate_specific_thrust`, vertical thrust has priority
like PX4's thrust limiter). A wall guard brakes, per axis, before the engagement volume's faces.

Pure pursuit (velocity pursuit): the desired velocity points at the target at full speed,
``a = k_v (v_max r_hat - v)``. It chases the target's current position and so lags a crossing target.

True proportional navigation (TPN, navigation constant ``N``, default 4):
``a_perp = N V_c (Omega x r_hat)`` with the line-of-sight (LOS) rate ``Omega = (r x v_rel) / |r|^2`` and
closing speed ``V_c = -r_hat . v_rel`` (r = target - own, v_rel = v_target - v_own). PN alone only rotates
the LOS; a multirotor starting from hover has ``V_c = 0`` and would never start the chase, so an axial
term regulates ``V_c`` to the collision-course value that uses the full speed ``v_max`` once the lateral
relative velocity is nulled: ``a_par = k_v (V_c_des - V_c) r_hat``. ``V_c`` in the PN term is floored at a
fraction of ``v_max`` so the law steers while it accelerates.

The plan handed back is a short constant-input extrapolation (exact for the double integrator) and the
opponent prediction is constant velocity: these laws have no model of the future beyond that.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance.base import GuidanceDecision, PointMassState, Plan, Role, SolverStats
from sitl_peg.guidance.problem import YAW_MODES, GuidanceConfigError, VehicleLimits, config_from_mapping
from sitl_peg.rotations import GRAVITY_MPS2, attitude_from_thrust_direction

if TYPE_CHECKING:  # pragma: no cover
    from sitl_peg.airframe import Airframe

FloatArray = NDArray[np.float64]

_G_E3 = np.array([0.0, 0.0, GRAVITY_MPS2])


def saturate_specific_thrust(
    u_desired_ned_mps2: FloatArray, u_min_mps2: float, u_max_mps2: float, max_tilt_rad: float
) -> FloatArray:
    """Project a desired specific thrust into the airframe envelope, vertical component first.

    The envelope is the non-convex set ``u_min <= ||u|| <= u_max`` intersected with the tilt cone
    ``||u_xy|| <= tan(theta_max) (-u_z)``. Like PX4's thrust limiter the upward component is kept (clipped to
    (0, u_max]) and the horizontal component gets what the tilt and the maximum thrust leave; a result
    shorter than ``u_min`` is stretched radially, which keeps the tilt (the cone is scale invariant).
    """
    u = np.asarray(u_desired_ned_mps2, dtype=float)
    if u.shape != (3,) or not np.all(np.isfinite(u)):
        raise ValueError(f"u_desired_ned_mps2 must be three finite numbers, got {u!r}")
    up = min(max(-float(u[2]), 1e-6 * u_max_mps2), u_max_mps2)
    h = u[:2].copy()
    h_norm = float(math.hypot(h[0], h[1]))
    h_cap = min(up * math.tan(max_tilt_rad), math.sqrt(max(u_max_mps2 * u_max_mps2 - up * up, 0.0)))
    if h_norm > h_cap:
        h *= h_cap / h_norm
    out = np.array([h[0], h[1], -up])
    n = float(np.linalg.norm(out))
    if n < u_min_mps2:
        out *= u_min_mps2 / n
    return out


def line_of_sight(
    own_position_ned_m: FloatArray,
    own_velocity_ned_mps: FloatArray,
    target_position_ned_m: FloatArray,
    target_velocity_ned_mps: FloatArray,
) -> tuple[FloatArray, float, FloatArray, float]:
    """(r_hat, range_m, LOS rate Omega_radps (3,), closing speed V_c_mps) of the target seen from own."""
    r = np.asarray(target_position_ned_m, float) - np.asarray(own_position_ned_m, float)
    v_rel = np.asarray(target_velocity_ned_mps, float) - np.asarray(own_velocity_ned_mps, float)
    rng = float(np.linalg.norm(r))
    if rng < 1e-9:
        return np.zeros(3), 0.0, np.zeros(3), 0.0
    r_hat = r / rng
    omega = np.cross(r, v_rel) / (rng * rng)
    return r_hat, rng, omega, float(-r_hat @ v_rel)


def pure_pursuit_acceleration(
    own: PointMassState, target: PointMassState, max_speed_mps: float, speed_gain_per_s: float
) -> FloatArray:
    """Velocity pursuit: steer the velocity to full speed along the current line of sight."""
    r_hat, rng, _, _ = line_of_sight(
        own.position_ned_m, own.velocity_ned_mps, target.position_ned_m, target.velocity_ned_mps
    )
    if rng < 1e-9:  # on top of the target: match its velocity
        return speed_gain_per_s * (np.asarray(target.velocity_ned_mps, float) - own.velocity_ned_mps)
    return speed_gain_per_s * (max_speed_mps * r_hat - np.asarray(own.velocity_ned_mps, float))


def proportional_navigation_acceleration(
    own: PointMassState,
    target: PointMassState,
    navigation_constant: float,
    max_speed_mps: float,
    speed_gain_per_s: float,
    closing_speed_floor_fraction: float = 0.3,
) -> FloatArray:
    """True PN perpendicular to the LOS plus an axial closing-speed regulator (see module docstring)."""
    v_own = np.asarray(own.velocity_ned_mps, float)
    v_tgt = np.asarray(target.velocity_ned_mps, float)
    r_hat, rng, omega, v_c = line_of_sight(own.position_ned_m, v_own, target.position_ned_m, v_tgt)
    if rng < 1e-9:
        return speed_gain_per_s * (v_tgt - v_own)
    v_c_eff = max(v_c, closing_speed_floor_fraction * max_speed_mps)
    a_perp = navigation_constant * v_c_eff * np.cross(omega, r_hat)
    tgt_along = float(v_tgt @ r_hat)
    tgt_lateral_sq = max(float(v_tgt @ v_tgt) - tgt_along * tgt_along, 0.0)
    own_along_des = math.sqrt(max(max_speed_mps * max_speed_mps - tgt_lateral_sq, 0.0))
    v_c_des = own_along_des - tgt_along
    a_par = speed_gain_per_s * (v_c_des - v_c) * r_hat
    a = a_perp + a_par
    speed = float(np.linalg.norm(v_own))
    if speed > max_speed_mps:  # PN does not know the speed limit: bleed the excess off
        a -= speed_gain_per_s * (speed - max_speed_mps) * v_own / speed
    return a


def wall_guard_acceleration(
    acceleration_ned_mps2: FloatArray,
    position_ned_m: FloatArray,
    velocity_ned_mps: FloatArray,
    volume: EngagementVolume,
    margin_m: float,
    brake_accel_mps2: float,
    gain_per_s: float,
) -> FloatArray:
    """Per axis, cap the velocity towards each face at what a ``brake_accel`` stop allows in the distance
    left (``sqrt(2 a d)``), by overriding that axis's acceleration; inside the margin the cap is zero."""
    a = np.array(acceleration_ned_mps2, dtype=float)
    p = np.asarray(position_ned_m, float)
    v = np.asarray(velocity_ned_mps, float)
    d_hi = np.maximum(volume.upper - margin_m - p, 0.0)
    d_lo = np.maximum(p - (volume.lower + margin_m), 0.0)
    v_hi = np.sqrt(2.0 * brake_accel_mps2 * d_hi)
    v_lo = -np.sqrt(2.0 * brake_accel_mps2 * d_lo)
    a = np.minimum(a, gain_per_s * (v_hi - v))
    a = np.maximum(a, gain_per_s * (v_lo - v))
    return a


def constant_input_plan(
    t0_s: float, dt_s: float, steps: int, own: PointMassState, specific_thrust_ned_mps2: FloatArray
) -> Plan:
    """Exact double-integrator extrapolation with the input held for ``steps`` steps."""
    k = np.arange(steps + 1, dtype=float)[:, None] * dt_s
    a = np.asarray(specific_thrust_ned_mps2, float) + _G_E3
    pos = own.position_ned_m + k * own.velocity_ned_mps + 0.5 * k * k * a
    vel = own.velocity_ned_mps + k * a
    return Plan(t0_s, dt_s, pos, vel, np.tile(specific_thrust_ned_mps2, (steps, 1)))


def constant_velocity_plan(t0_s: float, dt_s: float, steps: int, state: PointMassState) -> Plan:
    """The opponent prediction these laws implicitly make; thrust is hover (zero acceleration)."""
    k = np.arange(steps + 1, dtype=float)[:, None] * dt_s
    pos = state.position_ned_m + k * state.velocity_ned_mps
    vel = np.tile(state.velocity_ned_mps, (steps + 1, 1))
    return Plan(t0_s, dt_s, pos, vel, np.tile(-_G_E3, (steps, 1)))


def clip_velocity(velocity_ned_mps: FloatArray, limits: VehicleLimits) -> FloatArray:
    """The nearest velocity inside the speed limits: horizontal norm, climb (-z) and descent (+z)."""
    v = np.array(velocity_ned_mps, dtype=float)
    h = float(math.hypot(v[0], v[1]))
    if h > limits.max_horizontal_speed_mps:
        v[:2] *= limits.max_horizontal_speed_mps / h
    v[2] = min(max(v[2], -limits.max_climb_speed_mps), limits.max_descent_speed_mps)
    return v


@dataclass(frozen=True)
class ReactiveConfig:
    """Tuning of the pure-pursuit and PN laws (mission-file keys).

    ``navigation_constant`` is PN's N (3-5 is classical; only PN reads it). ``speed_gain_per_s`` is the
    bandwidth of the velocity/closing-speed loop. The wall guard brakes at ``wall_brake_accel_mps2`` so the
    vehicle stops ``wall_margin_m`` inside the engagement volume. ``horizon_steps`` x ``dt_s`` is the length
    of the constant-input plan handed back (for logs, teammates and the replay).
    """

    navigation_constant: float = 4.0
    speed_gain_per_s: float = 1.5
    closing_speed_floor_fraction: float = 0.3
    wall_margin_m: float = 1.0
    wall_brake_accel_mps2: float = 2.5
    wall_gain_per_s: float = 2.0
    horizon_steps: int = 10
    dt_s: float = 0.1
    yaw_mode: str = "velocity"
    thrust_margin: float = 0.85

    def __post_init__(self) -> None:
        for name in ("navigation_constant", "speed_gain_per_s", "wall_brake_accel_mps2", "wall_gain_per_s", "dt_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise GuidanceConfigError(f"{name}: must be a finite number > 0, got {v!r}")
        for name in ("closing_speed_floor_fraction", "wall_margin_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise GuidanceConfigError(f"{name}: must be a finite number >= 0, got {v!r}")
        if not (isinstance(self.horizon_steps, int) and not isinstance(self.horizon_steps, bool)) or not (
            1 <= self.horizon_steps <= 400
        ):
            raise GuidanceConfigError(f"horizon_steps: must be an integer in [1, 400], got {self.horizon_steps!r}")
        if self.yaw_mode not in YAW_MODES:
            raise GuidanceConfigError(f"yaw_mode: must be one of {YAW_MODES}, got {self.yaw_mode!r}")
        if isinstance(self.thrust_margin, bool) or not isinstance(self.thrust_margin, (int, float)) or not (
            0.0 < self.thrust_margin <= 1.0
        ):
            raise GuidanceConfigError(f"thrust_margin: must be in (0, 1], got {self.thrust_margin!r}")


def _finite_state(s: PointMassState) -> bool:
    p = np.asarray(s.position_ned_m, float)
    v = np.asarray(s.velocity_ned_mps, float)
    return p.shape == (3,) and v.shape == (3,) and bool(np.all(np.isfinite(p)) and np.all(np.isfinite(v)))


def _yaw_rad(mode: str, own: PointMassState, target: PointMassState | None, last_yaw_rad: float) -> float:
    if mode == "opponent" and target is not None:
        d = np.asarray(target.position_ned_m, float) - own.position_ned_m
    elif mode == "velocity":
        d = np.asarray(own.velocity_ned_mps, float)
    else:
        return last_yaw_rad
    if math.hypot(d[0], d[1]) < 0.3:  # too slow / straight above: keep the heading instead of spinning
        return last_yaw_rad
    return math.atan2(d[1], d[0])


class ReactivePursuit:
    """Pure pursuit (``law="pure_pursuit"``) or true PN (``law="proportional_navigation"``) as a ``Guidance``.

    A pursuer chases the nearest opponent. Bad observations (NaN/shape) never produce NaN: the decision is a
    flagged ``"braking"`` fallback that holds altitude and bleeds the velocity off.
    """

    LAWS = ("pure_pursuit", "proportional_navigation")

    def __init__(
        self,
        law: str,
        config: ReactiveConfig,
        limits: VehicleLimits,
        volume: EngagementVolume,
        role: Role = Role.PURSUER,
        name: str = "",
    ) -> None:
        if law not in self.LAWS:
            raise GuidanceConfigError(f"law: must be one of {self.LAWS}, got {law!r}")
        if role is not Role.PURSUER:
            raise GuidanceConfigError(f"role: {law} is a pursuit law; it cannot fly the {role.value} role")
        self.law, self.config, self.limits, self.volume, self.role, self.name = law, config, limits, volume, role, name
        self._yaw_rad = 0.0

    def _desired_acceleration(self, own: PointMassState, target: PointMassState) -> FloatArray:
        cfg, lim = self.config, self.limits
        v_max = lim.max_horizontal_speed_mps
        if self.law == "pure_pursuit":
            r_hat, rng, _, _ = line_of_sight(own.position_ned_m, own.velocity_ned_mps, target.position_ned_m, target.velocity_ned_mps)
            v_des = clip_velocity(v_max * r_hat if rng > 1e-9 else np.asarray(target.velocity_ned_mps, float), lim)
            return cfg.speed_gain_per_s * (v_des - own.velocity_ned_mps)
        a = proportional_navigation_acceleration(
            own, target, cfg.navigation_constant, v_max, cfg.speed_gain_per_s, cfg.closing_speed_floor_fraction
        )
        # the vertical speed limits are tighter than the horizontal one PN was given
        v = np.asarray(own.velocity_ned_mps, float)
        return a - cfg.speed_gain_per_s * (v - clip_velocity(v, lim)) * np.array([0.0, 0.0, 1.0])

    def decide(
        self,
        t_s: float,
        own: PointMassState,
        opponents: Sequence[PointMassState],
        teammate_plans: Sequence[Plan],
    ) -> GuidanceDecision:
        start = time.perf_counter()
        cfg, lim = self.config, self.limits
        valid = [o for o in opponents if _finite_state(o)]
        fallback: str | None = None
        if not _finite_state(own) or not math.isfinite(float(t_s)):
            # nothing trustworthy to act on: hover thrust at level attitude
            u = saturate_specific_thrust(-_G_E3, lim.u_min_mps2, lim.u_max_mps2, lim.max_tilt_rad)
            own_s = PointMassState(np.zeros(3), np.zeros(3))
            target = None
            fallback = "braking"
            t0 = float(t_s) if math.isfinite(float(t_s)) else 0.0
        else:
            own_s = PointMassState(np.asarray(own.position_ned_m, float), np.asarray(own.velocity_ned_mps, float))
            t0 = float(t_s)
            if valid:
                d = [float(np.linalg.norm(np.asarray(o.position_ned_m, float) - own_s.position_ned_m)) for o in valid]
                target = valid[int(np.argmin(d))]
                a = self._desired_acceleration(own_s, target)
            else:  # no usable opponent: stop
                target = None
                fallback = "braking"
                a = -cfg.speed_gain_per_s * own_s.velocity_ned_mps
            a = wall_guard_acceleration(
                a, own_s.position_ned_m, own_s.velocity_ned_mps, self.volume,
                cfg.wall_margin_m, cfg.wall_brake_accel_mps2, cfg.wall_gain_per_s,
            )
            u = saturate_specific_thrust(a - _G_E3, lim.u_min_mps2, lim.u_max_mps2, lim.max_tilt_rad)
        self._yaw_rad = _yaw_rad(cfg.yaw_mode, own_s, target, self._yaw_rad)
        plan = constant_input_plan(t0, cfg.dt_s, cfg.horizon_steps, own_s, u)
        predicted = tuple(constant_velocity_plan(t0, cfg.dt_s, cfg.horizon_steps, o) for o in valid)
        stats = SolverStats(
            status="fallback" if fallback else "solved",
            iterations=0,
            solve_time_s=time.perf_counter() - start,
            fallback=fallback,
            solves=0,
        )
        return GuidanceDecision(
            acceleration_ned_mps2=u + _G_E3,
            attitude_q_wxyz=attitude_from_thrust_direction(u, self._yaw_rad),
            thrust_normalised=float(min(1.0, np.linalg.norm(u) / lim.u_max_vehicle_mps2)),
            plan=plan,
            stats=stats,
            predicted_opponents=predicted,
        )


def _split_params(params: Mapping[str, Any]) -> dict[str, Any]:
    if not isinstance(params, Mapping):
        raise GuidanceConfigError(f"params: must be a mapping of parameter names to values, got {type(params).__name__}")
    return dict(params)


def make_reactive(
    law: str,
    role: Role,
    params: Mapping[str, Any],
    airframe: "Airframe | None",
    volume: EngagementVolume,
    name: str = "",
) -> ReactivePursuit:
    """Factory for ``pure_pursuit`` / ``proportional_navigation`` from mission-file params."""
    cfg = config_from_mapping(ReactiveConfig, _split_params(params))
    limits = VehicleLimits.from_airframe(airframe, cfg.thrust_margin) if airframe is not None else VehicleLimits()
    return ReactivePursuit(law, cfg, limits, volume, role=role, name=name)
