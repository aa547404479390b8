"""Classical pursuit baselines: pure (velocity) pursuit and 3-D true proportional navigation.

They exist to put the MPC in context: same ``Guidance`` interface, same limits, no optimisation.
Both compute a desired kinematic acceleration ``a`` (NED, m/s^2), turn it into specific thrust
``u = a - g e3`` and saturate ``u`` to the airframe's envelope ``u_min <= ||u|| <= u_max`` with tilt
``||u_xy|| <= tan(theta_max) * (-u_z)`` (:func:`sitl_peg.guidance.problem.saturate_thrust`, vertical thrust
has priority like PX4's thrust limiter). A wall guard brakes, per axis, before the engagement volume's faces.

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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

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
from sitl_peg.guidance.levelk import constant_velocity_prediction
from sitl_peg.guidance.problem import (
    YAW_MODES,
    GuidanceConfigError,
    MpcConfig,
    VehicleLimits,
    check_param_keys,
    hover_input,
    limits_from_params,
    make_discretisation,
    param_keys,
    read_params,
    saturate_thrust,
)
from sitl_peg.guidance.setpoint import braking_plan, choose_yaw_rad, make_decision
from sitl_peg.rotations import GRAVITY_MPS2
from sitl_peg.settings import Settings, setting

if TYPE_CHECKING:  # pragma: no cover
    from sitl_peg.airframe import Airframe

FloatArray = NDArray[np.float64]

_G_E3 = np.array([0.0, 0.0, GRAVITY_MPS2])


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


def clip_velocity(velocity_ned_mps: FloatArray, limits: VehicleLimits) -> FloatArray:
    """The nearest velocity inside the speed limits: horizontal norm, climb (-z) and descent (+z)."""
    v = np.array(velocity_ned_mps, dtype=float)
    h = float(math.hypot(v[0], v[1]))
    if h > limits.max_horizontal_speed_mps:
        v[:2] *= limits.max_horizontal_speed_mps / h
    v[2] = min(max(v[2], -limits.max_climb_speed_mps), limits.max_descent_speed_mps)
    return v




def pure_pursuit_acceleration(
    own: PointMassState, target: PointMassState, limits: VehicleLimits, speed_gain_per_s: float
) -> FloatArray:
    """Velocity pursuit: steer the velocity to full speed along the current line of sight (the desired
    velocity clipped to the horizontal/climb/descent limits); on top of the target, match its velocity."""
    r_hat, rng, _, _ = line_of_sight(
        own.position_ned_m, own.velocity_ned_mps, target.position_ned_m, target.velocity_ned_mps
    )
    v_des = limits.max_horizontal_speed_mps * r_hat if rng > 1e-9 else np.asarray(target.velocity_ned_mps, float)
    return speed_gain_per_s * (clip_velocity(v_des, limits) - np.asarray(own.velocity_ned_mps, float))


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
    left (``sqrt(2 a d)``) by capping that axis's acceleration; inside the margin the cap is zero and the
    guard pushes back in. ``brake_accel`` must be within what the envelope can deliver on every axis."""
    a = np.array(acceleration_ned_mps2, dtype=float)
    p = np.asarray(position_ned_m, float)
    v = np.asarray(velocity_ned_mps, float)
    d_hi = np.maximum(volume.upper - margin_m - p, 0.0)
    d_lo = np.maximum(p - (volume.lower + margin_m), 0.0)
    v_hi = np.sqrt(2.0 * brake_accel_mps2 * d_hi)
    v_lo = -np.sqrt(2.0 * brake_accel_mps2 * d_lo)
    # riding the stopping curve v = sqrt(2 a d) itself needs -brake_accel: that feed-forward removes the
    # lag a pure velocity loop would have (it overshot the margin by ~brake_accel / gain^2 metres)
    a = np.minimum(a, gain_per_s * (v_hi - v) - brake_accel_mps2)
    a = np.maximum(a, gain_per_s * (v_lo - v) + brake_accel_mps2)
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


def constant_velocity_plan(
    t0_s: float, dt_s: float, steps: int, state: PointMassState, volume: EngagementVolume
) -> Plan:
    """The opponent prediction these laws implicitly make, as a Plan: C1's constant-velocity prediction
    (clamped to the volume, which the opponent cannot leave without losing); thrust is hover."""
    pos = constant_velocity_prediction(state, steps, dt_s, volume)
    vel = np.gradient(pos, dt_s, axis=0) if steps > 1 else np.tile(state.velocity_ned_mps, (steps + 1, 1))
    return Plan(t0_s, dt_s, pos, np.asarray(vel, float), np.tile(-_G_E3, (steps, 1)))


@dataclass(frozen=True)
class ReactiveConfig(Settings):
    """Tuning of the pure-pursuit and PN laws (mission-file keys). The wall guard brakes at
    ``wall_brake_accel_mps2`` so the vehicle stops ``wall_margin_m`` inside the engagement volume
    (:func:`wall_guard_acceleration`)."""

    error = GuidanceConfigError

    navigation_constant: float = setting(4.0, lo=0.0, lo_open=True, doc="PN's N (3-5 is classical; only PN reads it)")
    speed_gain_per_s: float = setting(1.5, unit="1/s", lo=0.0, lo_open=True,
                                      doc="bandwidth of the velocity / closing-speed loop")  # fmt: skip
    closing_speed_floor_fraction: float = setting(0.3, lo=0.0,
                                                  doc="PN's closing speed is floored at this fraction of v_max")  # fmt: skip
    wall_margin_m: float = setting(1.0, unit="m", lo=0.0, doc="the wall guard stops the vehicle this far inside the volume")
    wall_brake_accel_mps2: float = setting(2.5, unit="m/s^2", lo=0.0, lo_open=True, doc="deceleration the wall guard plans with")
    wall_gain_per_s: float = setting(2.0, unit="1/s", lo=0.0, lo_open=True, doc="velocity gain of the wall guard")
    horizon_steps: int = setting(10, lo=1, hi=400, doc="steps of the constant-input plan handed back (logs, teammates, replay)")
    dt_s: float = setting(0.1, unit="s", lo=0.0, lo_open=True, doc="step length of that plan")
    yaw_mode: str = setting("velocity", choices=YAW_MODES, doc="heading flown: along the velocity, at the opponent, or fixed")
    fixed_yaw_rad: float = setting(0.0, unit="rad", doc='heading of yaw_mode "fixed" (NED, from north)')
    thrust_margin: float = setting(0.85, lo=0.0, lo_open=True, hi=1.0,
                                   doc="share of the airframe's full thrust guidance may use (the rest: attitude headroom)")  # fmt: skip


def _finite_state(s: PointMassState) -> bool:
    p = np.asarray(s.position_ned_m, float)
    v = np.asarray(s.velocity_ned_mps, float)
    return p.shape == (3,) and v.shape == (3,) and bool(np.all(np.isfinite(p)) and np.all(np.isfinite(v)))


def _nearest(own_position_ned_m: FloatArray, opponents: Sequence[PointMassState]) -> PointMassState | None:
    best, best_d = None, math.inf
    for o in opponents:
        d = float(np.linalg.norm(np.asarray(o.position_ned_m, float) - own_position_ned_m))
        if d < best_d:
            best, best_d = o, d
    return best


class ReactivePursuit:
    """Pure pursuit (``law="pure_pursuit"``) or true PN (``law="proportional_navigation"``) as a ``Guidance``.

    A pursuer chases the nearest opponent. Bad observations (NaN/shape) never produce NaN: the decision is a
    flagged ``"braking"`` fallback (C1's braking law: hover plus velocity damping).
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
            raise GuidanceConfigError("law", f"must be one of {', '.join(map(repr, self.LAWS))}, got {law!r}")
        if role is not Role.PURSUER:
            raise GuidanceConfigError("role", f"{law} is a pursuit law; it cannot fly the {role.value} role")
        self.law, self.config, self.limits, self.volume, self.name = law, config, limits, volume, name
        self.role: Role = role
        self._disc = make_discretisation("zoh", config.dt_s)
        self._last_yaw_rad = 0.0
        self._last_position = volume.centre_ned_m

    def desired_acceleration(self, own: PointMassState, target: PointMassState) -> FloatArray:
        """The law's kinematic acceleration before the wall guard and the thrust envelope."""
        cfg, lim = self.config, self.limits
        v_max = lim.max_horizontal_speed_mps
        v = np.asarray(own.velocity_ned_mps, float)
        if self.law == "pure_pursuit":
            return pure_pursuit_acceleration(own, target, lim, cfg.speed_gain_per_s)
        a = proportional_navigation_acceleration(
            own, target, cfg.navigation_constant, v_max, cfg.speed_gain_per_s, cfg.closing_speed_floor_fraction
        )
        # the vertical speed limits are tighter than the horizontal one PN was given: bleed the excess
        return a - cfg.speed_gain_per_s * (v - clip_velocity(v, lim)) * np.array([0.0, 0.0, 1.0])

    def decide(
        self,
        t_s: float,
        own: PointMassState,
        opponents: Sequence[PointMassState],
        teammate_plans: Sequence[Plan] = (),
    ) -> GuidanceDecision:
        start = time.perf_counter()
        cfg, lim = self.config, self.limits
        t0 = float(t_s) if math.isfinite(float(t_s)) else 0.0
        valid = [o for o in opponents if _finite_state(o)]
        own_ok = _finite_state(own) and math.isfinite(float(t_s))
        target = _nearest(np.asarray(own.position_ned_m, float), valid) if own_ok else None
        if target is None:
            pos = np.asarray(own.position_ned_m, float) if own_ok else self._last_position
            vel = np.asarray(own.velocity_ned_mps, float) if own_ok else np.zeros(3)
            plan = braking_plan(t0, pos, vel, lim, self.volume, self._disc, cfg.horizon_steps)
            status, fallback = ("fallback:no_valid_opponent" if own_ok else "fallback:invalid_own_state"), "braking"
        else:
            own_s = PointMassState(np.asarray(own.position_ned_m, float), np.asarray(own.velocity_ned_mps, float))
            a = self.desired_acceleration(own_s, target)
            a = wall_guard_acceleration(
                a, own_s.position_ned_m, own_s.velocity_ned_mps, self.volume,
                cfg.wall_margin_m, cfg.wall_brake_accel_mps2, cfg.wall_gain_per_s,
            )
            u = saturate_thrust(a - _G_E3, lim)
            plan = constant_input_plan(t0, cfg.dt_s, cfg.horizon_steps, own_s, u)
            status, fallback = "solved", None
            self._last_position = own_s.position_ned_m.copy()
        yaw = choose_yaw_rad(
            cfg.yaw_mode, plan.positions_ned_m[0], plan.velocities_ned_mps[1],
            [o.position_ned_m for o in valid], self._last_yaw_rad, cfg.fixed_yaw_rad,
        )
        self._last_yaw_rad = yaw
        predicted = tuple(constant_velocity_plan(t0, cfg.dt_s, cfg.horizon_steps, o, self.volume) for o in valid)
        stats = SolverStats(status=status, iterations=0, solve_time_s=time.perf_counter() - start, fallback=fallback, solves=0)
        return make_decision(plan, stats, lim, yaw, predicted)


# ---------------------------------------------------------------------------------------------------------
# Shared wrapper for the optimisation baselines (NMPC, QP MPC): same decision logic as the level-0 pursuer
# of ``levelk_mpc`` (constant-velocity prediction of the nearest evader, clamped to the volume), so the only
# difference a comparison sees is the optimisation problem and its solver.


class BaselineSolution(Protocol):
    """What a baseline planner returns (NmpcSolution, QpSolution)."""

    @property
    def status(self) -> str: ...
    @property
    def ok(self) -> bool: ...
    @property
    def states(self) -> FloatArray: ...
    @property
    def inputs(self) -> FloatArray: ...
    @property
    def iterations(self) -> int: ...


class BaselinePlanner(Protocol):
    def solve(self, x0: FloatArray, u_last: FloatArray, reference_ned_m: FloatArray) -> BaselineSolution: ...


@dataclass(frozen=True)
class BaselineOptions(Settings):
    """Decision-level options of the MPC baselines (mission-file keys, next to MpcConfig's)."""

    error = GuidanceConfigError

    yaw_mode: str = setting("velocity", choices=YAW_MODES, doc="heading flown: along the velocity, at the opponent, or fixed")
    fixed_yaw_rad: float = setting(0.0, unit="rad", doc='heading of yaw_mode "fixed" (NED, from north)')
    thrust_margin: float = setting(0.85, lo=0.0, lo_open=True, hi=1.0,
                                   doc="share of the airframe's full thrust guidance may use (the rest: attitude headroom)")  # fmt: skip
    braking_gain_per_s: float = setting(1.0, unit="1/s", lo=0.0, lo_open=True, doc="velocity damping of the braking fallback")
    max_plausible_speed_mps: float = setting(60.0, unit="m/s", lo=0.0, lo_open=True,
                                             doc="an observed state faster than this is invalid (fallback)")  # fmt: skip
    max_plausible_breach_m: float = setting(100.0, unit="m", lo=0.0, lo_open=True,
                                            doc="an own state farther outside the volume is invalid (fallback)")  # fmt: skip


class BaselineMpcGuidance:
    """A pursuer ``Guidance`` around any baseline planner (``planner.solve(x0, u_last, reference)``).

    Failure is never garbage: implausible inputs or an unusable solve give the previous plan shifted and
    re-propagated from the measured state, else C1's braking plan, flagged in ``SolverStats.fallback``.
    """

    def __init__(
        self,
        kind: str,
        planner: BaselinePlanner,
        mpc: MpcConfig,
        options: BaselineOptions,
        limits: VehicleLimits,
        volume: EngagementVolume,
        role: Role = Role.PURSUER,
        name: str = "",
    ) -> None:
        if role is not Role.PURSUER:
            raise GuidanceConfigError("role", f"{kind} tracks an opponent and flies only the pursuer role, not {role.value}")
        self.kind, self.planner, self.mpc, self.options = kind, planner, mpc, options
        self.limits, self.volume, self.name = limits, volume, name
        self.role: Role = role
        self.disc = make_discretisation(mpc.discretisation, mpc.dt_s)
        self.reset()

    def reset(self) -> None:
        self._last_plan: Plan | None = None
        self._last_inputs: FloatArray | None = None
        self._last_u = hover_input()
        self._last_yaw = 0.0
        self._last_position = self.volume.centre_ned_m

    def _plausible(self, s: PointMassState) -> bool:
        return _finite_state(s) and float(np.linalg.norm(s.velocity_ned_mps)) <= self.options.max_plausible_speed_mps

    def decide(
        self,
        t_s: float,
        own: PointMassState,
        opponents: Sequence[PointMassState],
        teammate_plans: Sequence[Plan] = (),
    ) -> GuidanceDecision:
        start = time.perf_counter()
        N, dt = self.mpc.horizon_steps, self.mpc.dt_s
        if not math.isfinite(float(t_s)):
            return self._fallback(self._last_plan.t0_s if self._last_plan else 0.0, own, "invalid_time", start, [])
        if not self._plausible(own):
            return self._fallback(t_s, own, "invalid_own_state", start, [])
        if self.volume.breach_depth_m(own.position_ned_m) > self.options.max_plausible_breach_m:
            return self._fallback(t_s, own, "far_outside_volume", start, [])
        valid = [o for o in opponents if self._plausible(o)]
        target = _nearest(np.asarray(own.position_ned_m, float), valid)
        if target is None:
            return self._fallback(t_s, own, "no_valid_opponent", start, [])
        predicted = constant_velocity_plan(float(t_s), dt, N, target, self.volume)
        x0 = np.concatenate([np.asarray(own.position_ned_m, float), np.asarray(own.velocity_ned_mps, float)])
        sol = self.planner.solve(x0, self._last_u, predicted.positions_ned_m[1:])
        if not sol.ok:
            return self._fallback(t_s, own, sol.status, start, valid)
        U = np.array([saturate_thrust(u, self.limits) for u in sol.inputs])
        X = self.disc.propagate(x0, U)
        plan = Plan(float(t_s), dt, X[:, :3].copy(), X[:, 3:].copy(), U[:N].copy())
        # neither baseline relaxes the thrust set (NMPC: exact non-convex bound, QP: inner polytope), so
        # there is no relaxation gap to report
        stats = SolverStats(
            status=sol.status, iterations=int(sol.iterations), solve_time_s=time.perf_counter() - start, solves=1
        )
        decision = self._finish(plan, stats, [predicted], valid)
        self._last_inputs = U
        return decision

    def _fallback(self, t_s: float, own: PointMassState, reason: str, start: float,
                  opponents: Sequence[PointMassState]) -> GuidanceDecision:
        N = self.mpc.horizon_steps
        plan: Plan | None = None
        kind = "braking"
        own_ok = self._plausible(own)
        if own_ok and self._last_plan is not None and self._last_inputs is not None:
            shift = round((t_s - self._last_plan.t0_s) / self.mpc.dt_s)
            if 0 <= shift < N:
                U = self._last_inputs[shift:]
                U = np.vstack([U, np.repeat(U[-1:], self._last_inputs.shape[0] - U.shape[0], axis=0)])
                x0 = np.concatenate([own.position_ned_m, own.velocity_ned_mps])
                X = self.disc.propagate(x0, U)
                if np.all(np.isfinite(X)):
                    plan = Plan(t_s, self.mpc.dt_s, X[:, :3].copy(), X[:, 3:].copy(), U[:N].copy())
                    kind = "shifted_plan"
                    self._last_inputs = U
        if plan is None:
            pos = np.asarray(own.position_ned_m, float) if own_ok else self._last_position
            vel = np.asarray(own.velocity_ned_mps, float) if own_ok else np.zeros(3)
            plan = braking_plan(t_s, pos, vel, self.limits, self.volume, self.disc, N, self.options.braking_gain_per_s)
            self._last_inputs = None
        stats = SolverStats(status=f"fallback:{reason}", solve_time_s=time.perf_counter() - start, fallback=kind, solves=0)
        return self._finish(plan, stats, [], opponents, keep_plan=kind == "shifted_plan")

    def _finish(self, plan: Plan, stats: SolverStats, predictions: Sequence[Plan],
                opponents: Sequence[PointMassState], keep_plan: bool = True) -> GuidanceDecision:
        yaw = choose_yaw_rad(
            self.options.yaw_mode, plan.positions_ned_m[0], plan.velocities_ned_mps[1],
            [o.position_ned_m for o in opponents], self._last_yaw, self.options.fixed_yaw_rad,
        )
        decision = make_decision(plan, stats, self.limits, yaw, predictions)
        self._last_yaw = yaw
        self._last_u = decision.acceleration_ned_mps2 - _G_E3
        self._last_position = plan.positions_ned_m[0].copy()
        self._last_plan = plan if keep_plan else None
        return decision


# ---------------------------------------------------------------------------------------------------------
# parameters and registration

def read_kind_params(kind: str, params: Mapping[str, Any], classes: Sequence[type[Settings]]) -> list[Any]:
    """One object per settings class from a flat mission-file guidance table, after refusing keys that none of
    them (nor VehicleLimits) declares; :func:`limits_from_params` reads the limits."""
    check_param_keys(kind, params, param_keys(*classes, VehicleLimits))
    return [read_params(c, params) for c in classes]


def _reactive_factory(law: str) -> Any:
    def factory(
        role: Role, params: Mapping[str, Any], airframe: Airframe | None, volume: EngagementVolume, name: str = ""
    ) -> ReactivePursuit:
        (cfg,) = read_kind_params(law, params, [ReactiveConfig])
        limits = limits_from_params(params, airframe, cfg.thrust_margin)
        return ReactivePursuit(law, cfg, limits, volume, role=role, name=name)

    factory.__doc__ = f"``{law}``: keys of ReactiveConfig and (overrides of) VehicleLimits."
    return factory


make_pure_pursuit = _reactive_factory("pure_pursuit")
make_proportional_navigation = _reactive_factory("proportional_navigation")


def _register() -> None:
    from sitl_peg.guidance import register_guidance

    register_guidance("pure_pursuit", make_pure_pursuit)
    register_guidance("proportional_navigation", make_proportional_navigation)


_register()
