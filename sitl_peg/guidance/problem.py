"""The onboard MPC problem definition shared by every MPC-style guidance law (Clarabel SOCP, QP and NMPC
baselines): vehicle limits, tuning, and the discretised 3-DoF translational model.

Model (per vehicle, NED, SI): state x = (r, v), input u = commanded specific thrust (thrust / mass, m/s^2,
NED), ``r_dot = v``, ``v_dot = u + g e3``. Hover is ``u = -g e3``.

Thrust limits as in thesis Problem 1/2 (lossless convexification with the slack Gamma):
``||u_k|| <= Gamma_k``, ``u_min <= Gamma_k <= u_max`` with ``u_min > 0`` and the tilt cone. The thesis writes
the tilt cone in a z-*up* frame as ``Gamma cos(theta_max) <= e3' u``; in NED "up" is ``-e3`` so the cone
here is ``Gamma_k cos(theta_max) <= -e3' u_k``.

Discretisations (``MpcConfig.discretisation``):

- ``"zoh"`` (default): exact zero-order hold of the double integrator. It is the default because it is what
  the vehicle actually receives: the first input is sent as a setpoint and held until the next replanning,
  so with the replanning period equal to ``dt_s`` the prediction is exact for the executed input.
- ``"foh"``: exact first-order hold (input linear between nodes, N+1 input nodes).
- ``"trapezoidal"``: the thesis's Problem 2 scheme, velocity by the trapezoidal rule and position by the
  trapezoidal rule with the ``dt^2/12`` end correction. The thesis prints the correction as
  ``+dt^2/12 (a_{k+1} - a_k)``; the Euler-Maclaurin formula ``int_0^h v = h/2 (v_0 + v_1) - h^2/12 (a_1 - a_0)``
  has the opposite sign, and only that sign is exact for a linearly varying acceleration (with the printed
  sign the position error is O(dt^2) per step, see tests). We implement the physically sound sign, written as
  an implicit two-node constraint; for this model it coincides with the exact first-order hold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from functools import cached_property
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.rotations import GRAVITY_MPS2

if TYPE_CHECKING:  # pragma: no cover - import only for type checkers
    from sitl_peg.airframe import Airframe

FloatArray = NDArray[np.float64]
DiscretisationKind = Literal["zoh", "foh", "trapezoidal"]
DISCRETISATIONS: tuple[str, ...] = ("zoh", "foh", "trapezoidal")
YAW_MODES: tuple[str, ...] = ("velocity", "opponent", "fixed")

GRAVITY_NED_MPS2 = np.array([0.0, 0.0, GRAVITY_MPS2])


class GuidanceConfigError(ValueError):
    """A guidance parameter is missing, unknown, of the wrong type or out of range; the message names it."""


def _require(cond: bool, name: str, message: str) -> None:
    if not cond:
        raise GuidanceConfigError(f"{name}: {message}")


def _finite_positive(name: str, value: float) -> None:
    _require(isinstance(value, (int, float)) and not isinstance(value, bool), name, f"must be a number, got {value!r}")
    _require(math.isfinite(float(value)) and float(value) > 0.0, name, f"must be finite and > 0, got {value!r}")


def _finite_nonnegative(name: str, value: float) -> None:
    _require(isinstance(value, (int, float)) and not isinstance(value, bool), name, f"must be a number, got {value!r}")
    _require(math.isfinite(float(value)) and float(value) >= 0.0, name, f"must be finite and >= 0, got {value!r}")


@dataclass(frozen=True)
class VehicleLimits:
    """What the guidance may ask of the vehicle (already including control headroom).

    ``u_max_vehicle_mps2`` is the airframe's full specific thrust, used only to normalise the thrust command
    the way PX4 does (``thrust_normalised = ||u|| / u_max_vehicle``). ``max_tilt_rate_radps`` is how fast the
    attitude loop turns the thrust direction: the roll/pitch rate limit (MC_ROLLRATE_MAX, MC_PITCHRATE_MAX;
    PX4's default 220 deg/s, which every vehicle here flies with).
    """

    u_min_mps2: float = 2.0
    u_max_mps2: float = 17.0
    max_tilt_rad: float = math.radians(35.0)
    max_horizontal_speed_mps: float = 10.0
    max_climb_speed_mps: float = 4.0
    max_descent_speed_mps: float = 3.0
    u_max_vehicle_mps2: float = 20.0
    max_tilt_rate_radps: float = math.radians(220.0)

    def __post_init__(self) -> None:
        for f in fields(self):
            _finite_positive(f.name, getattr(self, f.name))
        _require(self.u_min_mps2 < GRAVITY_MPS2, "u_min_mps2", f"must be below g={GRAVITY_MPS2} so the vehicle can descend")
        _require(self.u_max_mps2 > GRAVITY_MPS2, "u_max_mps2", f"must exceed g={GRAVITY_MPS2} so the vehicle can hover")
        _require(self.u_max_mps2 <= self.u_max_vehicle_mps2 * (1 + 1e-9), "u_max_mps2", "must not exceed u_max_vehicle_mps2")
        _require(self.max_tilt_rad < math.pi / 2, "max_tilt_rad", "must be below pi/2")

    @property
    def cos_tilt(self) -> float:
        return math.cos(self.max_tilt_rad)

    @classmethod
    def from_airframe(cls, airframe: Airframe, thrust_margin: float = 0.85) -> VehicleLimits:
        """Limits from an airframe. ``thrust_margin`` (0, 1] keeps ``1 - margin`` of the full thrust as
        headroom for the attitude loop (PX4's mixer needs differential thrust to keep rotating the vehicle
        while guidance saturates the collective)."""
        _require(0.0 < thrust_margin <= 1.0, "thrust_margin", f"must be in (0, 1], got {thrust_margin!r}")
        u_full = float(airframe.max_specific_thrust_mps2)
        return cls(
            u_min_mps2=float(airframe.min_specific_thrust_mps2),
            u_max_mps2=thrust_margin * u_full,
            max_tilt_rad=float(airframe.max_tilt_rad),
            max_horizontal_speed_mps=float(airframe.max_horizontal_speed_mps),
            max_climb_speed_mps=float(airframe.max_climb_speed_mps),
            max_descent_speed_mps=float(airframe.max_descent_speed_mps),
            u_max_vehicle_mps2=u_full,
        )


@dataclass(frozen=True)
class MpcConfig:
    """Tuning of one MPC problem (one vehicle). Weights are per horizon step.

    ``q_weight`` weights the squared position error (m^2) to the opponent's prediction (thesis Q = q I);
    ``r_weight`` the squared input change (thesis R = r I), with ``Delta u_0 = u_0 - u_last_applied``.
    ``gamma_weight`` is a small linear penalty on the thrust slack Gamma (it makes Gamma tight above u_min).
    Slack weights are exact-penalty weights for the soft volume, speed and keep-out constraints (per metre
    or m/s of violation, per step) plus a quadratic term to keep the slack small once it is needed. They are
    two orders of magnitude above the largest tracking gradient in a hall of ~50 m (``2 q ||r - p||`` ~ 100
    per step), so a slack is non-zero only when the hard constraint is physically infeasible.

    ``volume_margin_m`` (0.5 m) keeps planned positions that far inside the walls: the real vehicle's
    position-tracking error through PX4-style offboard control is 0.2-0.4 m at the speeds flown in the
    missions, and the game scores a breach at ``breach.tolerance_m`` (0.2 m) outside the box.
    ``wall_braking_fraction`` adds the condition ``lo + margin <= r_k + c v_k <= hi - margin`` per axis, with
    ``c = v_max / (2 a)`` and a that fraction of the deceleration the limits allow
    on all axes at once (a corner), plus the distance flown while the thrust turns round
    (:func:`sitl_peg.guidance.socp.braking_coefficients_s`), at k = 1 and k = N: the next state and the last
    planned state can still stop inside the margin, also beyond the horizon, which a short horizon (N = 10,
    1 s) otherwise does not see; being proportional to speed it also absorbs tracking lag. 0 turns it off.
    ``wall_braking_every_step`` puts the wall-braking rows at every step instead (the level-k law's opponent models
    do: on their coarse grid a vehicle arriving fast at a wall can pass the margin between two steps).
    ``solver_tolerance``: Clarabel's feasibility and duality-gap tolerances (absolute and relative; its default
    1e-8). The level-k law's opponent models, which are not flown, use a looser one
    (``LevelKConfig.model_tolerance``).
    """

    horizon_steps: int = 20
    dt_s: float = 0.1
    q_weight: float = 1.0
    r_weight: float = 0.05
    gamma_weight: float = 1e-2
    discretisation: str = "zoh"
    volume_margin_m: float = 0.5
    volume_slack_weight: float = 2000.0
    speed_slack_weight: float = 500.0
    keepout_slack_weight: float = 2000.0
    slack_quadratic_weight: float = 50.0
    time_budget_s: float = 0.05
    max_solver_iterations: int = 60
    terminal_weight: float = 1.0
    wall_braking_fraction: float = 0.8
    wall_braking_every_step: bool = False
    solver_tolerance: float = 1e-8

    def __post_init__(self) -> None:
        _require(
            isinstance(self.horizon_steps, int) and not isinstance(self.horizon_steps, bool),
            "horizon_steps",
            f"must be an integer, got {self.horizon_steps!r}",
        )
        _require(2 <= self.horizon_steps <= 400, "horizon_steps", f"must be in [2, 400], got {self.horizon_steps}")
        _finite_positive("dt_s", self.dt_s)
        _require(self.dt_s <= 2.0, "dt_s", f"must be <= 2 s, got {self.dt_s}")
        _finite_positive("q_weight", self.q_weight)
        _finite_positive("r_weight", self.r_weight)
        _finite_nonnegative("gamma_weight", self.gamma_weight)
        _finite_nonnegative("volume_margin_m", self.volume_margin_m)
        for name in ("volume_slack_weight", "speed_slack_weight", "keepout_slack_weight", "slack_quadratic_weight"):
            _finite_positive(name, getattr(self, name))
        _finite_positive("time_budget_s", self.time_budget_s)
        _require(
            isinstance(self.max_solver_iterations, int) and self.max_solver_iterations >= 5,
            "max_solver_iterations",
            f"must be an integer >= 5, got {self.max_solver_iterations!r}",
        )
        _finite_positive("terminal_weight", self.terminal_weight)
        _require(isinstance(self.wall_braking_every_step, bool), "wall_braking_every_step", f"must be true or false, got {self.wall_braking_every_step!r}")
        _finite_positive("solver_tolerance", self.solver_tolerance)
        _require(self.solver_tolerance <= 1e-3, "solver_tolerance", f"must be <= 1e-3, got {self.solver_tolerance}")
        _finite_nonnegative("wall_braking_fraction", self.wall_braking_fraction)
        _require(self.wall_braking_fraction <= 1.0, "wall_braking_fraction", f"must be in [0, 1], got {self.wall_braking_fraction}")
        _require(
            self.discretisation in DISCRETISATIONS,
            "discretisation",
            f"must be one of {DISCRETISATIONS}, got {self.discretisation!r}",
        )

    @property
    def n_input_nodes(self) -> int:
        """Number of input nodes: N for zero-order hold, N+1 for the two-node schemes."""
        return self.horizon_steps + (0 if self.discretisation == "zoh" else 1)


#: longer rollouts loop instead of using the dense (6 (n+1) x 6 n) convolution map (1.7 MB at n = 100)
_ROLLOUT_MAP_MAX_STEPS = 100


@dataclass(frozen=True)
class Discretisation:
    """One step of the discretised model as an implicit linear equation

    ``E_next x_{k+1} + E_now x_k + G_now u_k + G_next u_{k+1} = c``

    with x = (r, v). ZOH has ``G_next = 0``. This single form lets the SOCP write every scheme as equality
    constraints and lets :meth:`propagate` simulate a plan.
    """

    kind: str
    dt_s: float
    E_next: FloatArray = field(repr=False)
    E_now: FloatArray = field(repr=False)
    G_now: FloatArray = field(repr=False)
    G_next: FloatArray = field(repr=False)
    c: FloatArray = field(repr=False)

    @cached_property
    def uses_next_input(self) -> bool:
        return bool(np.any(self.G_next != 0.0))

    @cached_property
    def _explicit(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``x_{k+1} = M x_k + B0 u_k + B1 u_{k+1} + d`` (E_next is invertible for every scheme)."""
        inv = np.linalg.inv(self.E_next)
        return -inv @ self.E_now, -inv @ self.G_now, -inv @ self.G_next, inv @ self.c

    def propagate(self, x0: FloatArray, inputs: FloatArray) -> FloatArray:
        """States (N+1, 6) from x0 and the input nodes ((N, 3) for ZOH, (N+1, 3) otherwise)."""
        u = np.asarray(inputs, dtype=float)
        M, B0, B1, d = self._explicit
        if self.uses_next_input:
            n = u.shape[0] - 1
            W = u[:n] @ B0.T + u[1 : n + 1] @ B1.T + d
        else:
            n = u.shape[0]
            W = u @ B0.T + d
        if n <= _ROLLOUT_MAP_MAX_STEPS:
            Phi, Conv = self._rollout_maps(n)
            return (Phi @ np.asarray(x0, dtype=float) + Conv @ W.reshape(-1)).reshape(n + 1, 6)
        X = np.empty((n + 1, 6))
        X[0] = np.asarray(x0, dtype=float)
        for k in range(n):
            X[k + 1] = M @ X[k] + W[k]
        return X

    def _rollout_maps(self, n: int) -> tuple[FloatArray, FloatArray]:
        """``X = Phi x0 + Conv w`` for n steps of ``x_{k+1} = M x_k + w_k`` (cached per n): one matrix product
        instead of a Python loop per plan."""
        cache: dict[int, tuple[FloatArray, FloatArray]] = self.__dict__.setdefault("_rollout_cache", {})
        maps = cache.get(n)
        if maps is None:
            M = self._explicit[0]
            powers = [np.eye(6)]
            for _ in range(n):
                powers.append(M @ powers[-1])
            Phi = np.vstack(powers)  # (6 (n+1), 6)
            Conv = np.zeros((6 * (n + 1), 6 * n))
            for k in range(1, n + 1):
                for j in range(k):
                    Conv[6 * k : 6 * k + 6, 6 * j : 6 * j + 6] = powers[k - 1 - j]
            maps = cache[n] = (Phi, Conv)
        return maps


def make_discretisation(kind: str, dt_s: float) -> Discretisation:
    """The one-step model for ``kind`` in :data:`DISCRETISATIONS` (see module docstring)."""
    _require(kind in DISCRETISATIONS, "discretisation", f"must be one of {DISCRETISATIONS}, got {kind!r}")
    _finite_positive("dt_s", dt_s)
    I3, Z3 = np.eye(3), np.zeros((3, 3))
    g = GRAVITY_NED_MPS2
    h = float(dt_s)
    if kind in ("zoh", "foh"):
        A = np.block([[I3, h * I3], [Z3, I3]])
        if kind == "zoh":
            B0 = np.vstack([0.5 * h * h * I3, h * I3])
            B1 = np.zeros((6, 3))
        else:
            B0 = np.vstack([h * h / 3.0 * I3, 0.5 * h * I3])
            B1 = np.vstack([h * h / 6.0 * I3, 0.5 * h * I3])
        c = np.concatenate([0.5 * h * h * g, h * g])
        return Discretisation(kind, h, np.eye(6), -A, -B0, -B1, c)
    # Trapezoidal with the Euler-Maclaurin dt^2/12 correction, acceleration a = u + g e3:
    #   r1 - r0 - h/2 (v0 + v1) - h^2/12 (a0 - a1) = 0
    #   v1 - v0 - h/2 (a0 + a1)                    = 0
    E_next = np.block([[I3, -0.5 * h * I3], [Z3, I3]])
    E_now = np.block([[-I3, -0.5 * h * I3], [Z3, -I3]])
    G_now = np.vstack([-h * h / 12.0 * I3, -0.5 * h * I3])
    G_next = np.vstack([h * h / 12.0 * I3, -0.5 * h * I3])
    # gravity terms: r row: h^2/12 (g - g) = 0; v row: h/2 (g + g) = h g
    c = np.concatenate([np.zeros(3), h * g])
    return Discretisation("trapezoidal", h, E_next, E_now, G_now, G_next, c)


@dataclass(frozen=True)
class ConstraintReport:
    """Largest violation of each constraint over a plan (0 when satisfied); thrust values in m/s^2."""

    thrust_above_max_mps2: float
    thrust_below_min_mps2: float
    tilt_excess_rad: float
    horizontal_speed_excess_mps: float
    vertical_speed_excess_mps: float
    volume_breach_m: float
    dynamics_residual: float

    def worst(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


def check_plan(
    positions_ned_m: FloatArray,
    velocities_ned_mps: FloatArray,
    inputs_ned_mps2: FloatArray,
    limits: VehicleLimits,
    volume: EngagementVolume,
    discretisation: Discretisation | None = None,
) -> ConstraintReport:
    """Measure how far a plan violates the *original* (non-convex) constraints of thesis Problem 1.

    Checks the states k = 1..N (k = 0 is the measured state, which guidance cannot change) and every input.
    With ``discretisation`` given, also the residual of the model equations.
    """
    r = np.asarray(positions_ned_m, float)
    v = np.asarray(velocities_ned_mps, float)
    u = np.asarray(inputs_ned_mps2, float)
    norm_u = np.linalg.norm(u, axis=1)
    up = -u[:, 2]
    tilt = np.arccos(np.clip(up / np.maximum(norm_u, 1e-12), -1.0, 1.0))
    vh = np.linalg.norm(v[1:, :2], axis=1)
    vz = v[1:, 2]
    breach = max((volume.breach_depth_m(p) for p in r[1:]), default=0.0)
    resid = 0.0
    if discretisation is not None:
        X = np.hstack([r, v])
        resid = float(np.max(np.abs(discretisation.propagate(X[0], u) - X)))
    return ConstraintReport(
        thrust_above_max_mps2=float(max(0.0, np.max(norm_u - limits.u_max_mps2))),
        thrust_below_min_mps2=float(max(0.0, np.max(limits.u_min_mps2 - norm_u))),
        tilt_excess_rad=float(max(0.0, np.max(tilt - limits.max_tilt_rad))),
        horizontal_speed_excess_mps=float(max(0.0, np.max(vh - limits.max_horizontal_speed_mps, initial=0.0))),
        vertical_speed_excess_mps=float(
            max(0.0, np.max(-vz - limits.max_climb_speed_mps, initial=0.0), np.max(vz - limits.max_descent_speed_mps, initial=0.0))
        ),
        volume_breach_m=float(breach),
        dynamics_residual=resid,
    )


def hover_input() -> FloatArray:
    """Specific thrust that holds a vehicle still: ``-g e3``."""
    return -GRAVITY_NED_MPS2.copy()


def config_from_mapping(cls: type, values: dict[str, Any], prefix: str = "") -> Any:
    """Build a frozen config dataclass from a mapping, rejecting unknown keys by name."""
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise GuidanceConfigError(f"{prefix}{unknown[0]}: unknown parameter (known: {', '.join(sorted(names))})")
    return cls(**values)


def saturate_thrust(u_ned_mps2: FloatArray, limits: VehicleLimits) -> FloatArray:
    """Map any specific thrust into the true (non-convex) thrust set of thesis Problem 1:
    ``u_min <= ||u|| <= u_max`` and ``angle(u, -e3) <= theta_max``.

    The upward component has priority (as in PX4's thrust limiter): it is clipped to
    ``[u_min cos(theta_max), u_max]``, the horizontal part gets what the tilt cone and ``u_max`` leave, and a
    result shorter than ``u_min`` is stretched radially (the cone is scale invariant, so the tilt is kept).
    Non-finite input gives hover, the one command that is always safe to hold.
    """
    u = np.asarray(u_ned_mps2, dtype=float)
    if u.shape != (3,) or not np.all(np.isfinite(u)):
        return hover_input()
    up = min(max(-float(u[2]), limits.u_min_mps2 * limits.cos_tilt), limits.u_max_mps2)
    h = u[:2].copy()
    h_norm = math.hypot(h[0], h[1])
    h_cap = min(up * math.tan(limits.max_tilt_rad), math.sqrt(max(limits.u_max_mps2**2 - up * up, 0.0)))
    if h_norm > h_cap:
        h *= h_cap / h_norm
    out = np.array([h[0], h[1], -up])
    n = float(np.linalg.norm(out))
    if n < limits.u_min_mps2:
        out *= limits.u_min_mps2 * (1.0 + 1e-12) / n
    return out


def tighten_thrust(inputs_ned_mps2: FloatArray, limits: VehicleLimits) -> tuple[FloatArray, float]:
    """Repair step for a non-tight relaxation: stretch every ``||u_k|| < u_min`` radially to ``u_min``.

    In the relaxed problem ``||u_k|| <= Gamma_k`` and ``Gamma_k cos(theta_max) <= -e3' u_k``, so a short u_k
    still points inside the tilt cone and the stretched input satisfies the original constraints exactly.
    Returns the repaired inputs and the largest shortfall ``u_min - ||u_k||`` found (0 when tight).
    """
    U = np.array(inputs_ned_mps2, dtype=float)
    norms = np.linalg.norm(U, axis=1)
    short = norms < limits.u_min_mps2
    shortfall = float(np.max(limits.u_min_mps2 - norms[short])) if np.any(short) else 0.0
    if np.any(short):
        # a few ulps above u_min so that the stretched norm is >= u_min after rounding
        scale = limits.u_min_mps2 * (1.0 + 1e-12) / np.maximum(norms[short], 1e-9)
        U[short] *= scale[:, None]
        # a numerically zero input has no direction: hover (inside the set) instead
        tiny = norms < 1e-9
        U[tiny] = hover_input()
    return U, shortfall
