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
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from functools import cached_property
from typing import TYPE_CHECKING, Any, Literal, TypeVar

import numpy as np
from numpy.typing import NDArray

from sitl_peg import settings
from sitl_peg.game.volume import EngagementVolume
from sitl_peg.rotations import GRAVITY_MPS2
from sitl_peg.settings import Settings, SettingsError, setting

if TYPE_CHECKING:  # pragma: no cover - import only for type checkers
    from sitl_peg.airframe import Airframe

FloatArray = NDArray[np.float64]
DiscretisationKind = Literal["zoh", "foh", "trapezoidal"]
DISCRETISATIONS: tuple[str, ...] = ("zoh", "foh", "trapezoidal")
YAW_MODES: tuple[str, ...] = ("velocity", "opponent", "fixed")

GRAVITY_NED_MPS2 = np.array([0.0, 0.0, GRAVITY_MPS2])

_S = TypeVar("_S", bound=Settings)


class GuidanceConfigError(SettingsError):
    """A guidance parameter is missing, unknown, of the wrong type or out of range: ``field`` (the parameter as
    the mission's guidance table names it) and ``reason``; the message is ``"field: reason"``."""

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.field, self.reason))


@dataclass(frozen=True)
class VehicleLimits(Settings):
    """What the guidance may ask of the vehicle (already including control headroom); mission-file keys of every
    guidance kind, overriding what the airframe gives (:meth:`from_airframe`)."""

    error = GuidanceConfigError

    u_min_mps2: float = setting(2.0, unit="m/s^2", lo=0.0, lo_open=True, hi=GRAVITY_MPS2, hi_open=True,
                                doc="least specific thrust (below g so the vehicle can descend)")  # fmt: skip
    u_max_mps2: float = setting(17.0, unit="m/s^2", lo=GRAVITY_MPS2, lo_open=True,
                                doc="largest specific thrust guidance may command (above g so the vehicle can hover)")  # fmt: skip
    max_tilt_rad: float = setting(math.radians(35.0), unit="rad", lo=0.0, lo_open=True, hi=math.pi / 2, hi_open=True,
                                  doc="largest angle between the thrust and up (-e3, NED)")  # fmt: skip
    max_horizontal_speed_mps: float = setting(10.0, unit="m/s", lo=0.0, lo_open=True, doc="largest NED horizontal speed")
    max_climb_speed_mps: float = setting(4.0, unit="m/s", lo=0.0, lo_open=True, doc="largest upward (-z NED) speed")
    max_descent_speed_mps: float = setting(3.0, unit="m/s", lo=0.0, lo_open=True, doc="largest downward (+z NED) speed")
    u_max_vehicle_mps2: float = setting(20.0, unit="m/s^2", lo=0.0, lo_open=True,
        doc="the airframe's full specific thrust: normalises the thrust command as PX4 does (||u|| / u_max_vehicle)")  # fmt: skip
    max_tilt_rate_radps: float = setting(math.radians(220.0), unit="rad/s", lo=0.0, lo_open=True,
        doc="how fast the attitude loop turns the thrust direction: the roll/pitch rate limit (MC_ROLLRATE_MAX, "
            "MC_PITCHRATE_MAX; PX4's default 220 deg/s, which every vehicle here flies with)")  # fmt: skip

    def check(self, label: Callable[[str], str]) -> None:
        if self.u_max_mps2 > self.u_max_vehicle_mps2 * (1 + 1e-9):
            raise SettingsError(label("u_max_mps2"), f"must not exceed u_max_vehicle_mps2 ({self.u_max_vehicle_mps2:g} m/s^2)")

    @property
    def cos_tilt(self) -> float:
        return math.cos(self.max_tilt_rad)

    @classmethod
    def from_airframe(cls, airframe: Airframe, thrust_margin: float = 0.85) -> VehicleLimits:
        """Limits from an airframe. ``thrust_margin`` (0, 1] keeps ``1 - margin`` of the full thrust as
        headroom for the attitude loop (PX4's mixer needs differential thrust to keep rotating the vehicle
        while guidance saturates the collective)."""
        if not 0.0 < thrust_margin <= 1.0:
            raise GuidanceConfigError("thrust_margin", f"must be in (0, 1], got {thrust_margin!r}")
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
class MpcConfig(Settings):
    """Tuning of one MPC problem (one vehicle); mission-file keys of the MPC guidance kinds.

    Weights are per horizon step, in cost per unit of what they penalise (the cost is a pure number). The slack
    weights are exact-penalty weights for the soft volume, speed and keep-out constraints plus a quadratic term
    that keeps a slack small once it is needed. They are two orders of magnitude above the largest tracking
    gradient in a hall of ~50 m (``2 q ||r - p||`` ~ 100 per step), so a slack is non-zero only when the hard
    constraint is physically infeasible.

    ``volume_margin_m`` (0.5 m): the real vehicle's position-tracking error through PX4-style offboard control is
    0.2-0.4 m at the speeds flown in the missions, and the game scores a breach at ``breach.tolerance_m`` (0.2 m)
    outside the box. ``wall_braking_fraction`` adds the condition ``lo + margin <= r_k + c v_k <= hi - margin``
    per axis, with ``c = v_max / (2 a)`` and a that fraction of the deceleration the limits allow
    on all axes at once (a corner), plus the distance flown while the thrust turns round
    (:func:`sitl_peg.guidance.socp.braking_coefficients_s`), at k = 1 and k = N: the next state and the last
    planned state can still stop inside the margin, also beyond the horizon, which a short horizon (N = 10, 1 s)
    otherwise does not see; being proportional to speed it also absorbs tracking lag. The level-k law's opponent
    models, which are not flown, put the wall-braking rows at every step (on their coarse grid a vehicle arriving
    fast at a wall can pass the margin between two steps) and use a looser solver tolerance
    (``LevelKConfig.model_tolerance``).

    ``velocity_weight`` (tracking only, SOCP template) adds ``sum_k w_v ||v_k - vhat_k||^2`` to thesis eq. 3.3,
    with ``vhat`` the opponent's velocity implied by its predicted positions
    (:func:`sitl_peg.guidance.socp.reference_velocities`): the position term alone lets a pursuer arrive at the
    evader with several m/s of closing speed, fly through the capture radius and spend its thrust braking while
    the evader turns away; with the velocity term it arrives at matched velocity and can follow the next turn.
    """

    error = GuidanceConfigError

    horizon_steps: int = setting(20, lo=2, hi=400, doc="N, planned steps")
    dt_s: float = setting(0.1, unit="s", lo=0.0, lo_open=True, hi=2.0, doc="step length of the plan")
    q_weight: float = setting(1.0, unit="1/m^2", lo=0.0, lo_open=True,
                              doc="q: squared position error to the opponent's prediction (thesis Q = q I)")  # fmt: skip
    r_weight: float = setting(0.05, unit="s^4/m^2", lo=0.0, lo_open=True,
                              doc="r: squared input change (thesis R = r I), Delta u_0 = u_0 - u_last_applied")  # fmt: skip
    gamma_weight: float = setting(1e-2, unit="s^2/m", lo=0.0,
                                  doc="linear penalty on the thrust slack Gamma (makes Gamma tight above u_min)")  # fmt: skip
    discretisation: str = setting("zoh", choices=DISCRETISATIONS, doc="the model's hold between input nodes (module docstring)")
    volume_margin_m: float = setting(0.5, unit="m", lo=0.0, doc="planned positions keep this far inside the walls")
    volume_slack_weight: float = setting(2000.0, unit="1/m", lo=0.0, lo_open=True,
                                         doc="exact penalty per metre outside the volume margin")  # fmt: skip
    speed_slack_weight: float = setting(500.0, unit="s/m", lo=0.0, lo_open=True,
                                        doc="exact penalty per m/s above the speed limits")  # fmt: skip
    keepout_slack_weight: float = setting(2000.0, unit="1/m", lo=0.0, lo_open=True,
                                          doc="exact penalty per metre inside the keep-out separation")  # fmt: skip
    slack_quadratic_weight: float = setting(50.0, lo=0.0, lo_open=True,
                                            doc="quadratic penalty on every slack (per m^2 or (m/s)^2)")  # fmt: skip
    time_budget_s: float = setting(0.05, unit="s", lo=0.0, lo_open=True, doc="wall-clock budget of one decision")
    max_solver_iterations: int = setting(60, lo=5, doc="interior-point iterations per cone program")
    terminal_weight: float = setting(1.0, lo=0.0, lo_open=True, doc="multiplies q at the last step k = N")
    velocity_weight: float = setting(0.0, unit="s^2/m^2", lo=0.0,
        doc="tracking only: squared velocity error to the opponent's predicted velocity (0: off)")  # fmt: skip
    wall_braking_fraction: float = setting(0.8, lo=0.0, hi=1.0,
                                           doc="share of the allowed deceleration the wall-braking rows assume; 0: off")  # fmt: skip
    wall_braking_every_step: bool = setting(False, doc="wall-braking rows at every step instead of k = 1 and k = N")
    keepout_headway_s: float = setting(0.0, unit="s", lo=0.0, hi=5.0,
        doc="pursuers: the keep-out also for the relative position plus this many seconds of relative velocity (0: off)")  # fmt: skip
    solver_tolerance: float = setting(1e-8, lo=0.0, lo_open=True, hi=1e-3,
                                      doc="Clarabel's feasibility and duality-gap tolerances (absolute and relative)")  # fmt: skip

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
    if kind not in DISCRETISATIONS:
        raise GuidanceConfigError("discretisation", f"must be one of {', '.join(map(repr, DISCRETISATIONS))}, got {kind!r}")
    if isinstance(dt_s, bool) or not isinstance(dt_s, (int, float)) or not (math.isfinite(dt_s) and dt_s > 0.0):
        raise GuidanceConfigError("dt_s", f"must be a finite number > 0, got {dt_s!r}")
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


def param_keys(*classes: type[Settings]) -> frozenset[str]:
    """The mission-file keys the settings classes declare."""
    return frozenset(settings.file_key(f) for c in classes for f in fields(c) if settings.spec_of(f) is not None)  # type: ignore[arg-type]


def check_param_keys(kind: str, params: Any, known: frozenset[str]) -> Mapping[str, Any]:
    """``params`` when it is a mapping whose keys are all ``known``, else GuidanceConfigError naming the first
    unknown key (or ``params``) and the kind."""
    if not isinstance(params, Mapping):
        raise GuidanceConfigError("params", f"must be a mapping of parameter names to values, got {type(params).__name__}")
    unknown = sorted(str(k) for k in set(params) - known)
    if unknown:
        raise GuidanceConfigError(unknown[0], f"unknown {kind} parameter (known: {', '.join(sorted(known))})")
    return params


def read_params(cls: type[_S], params: Mapping[str, Any], prefix: str = "", base: _S | None = None) -> _S:
    """``cls`` from the keys it declares in a flat guidance table (other keys are ignored: see
    :func:`check_param_keys`); an absent key keeps ``base``'s value, else the default. Errors name the key as
    ``prefix + key``."""
    obj, _ = settings.read(cls, params, prefix, base)
    return obj


#: explicit opponent limits in a guidance table: ``opponent_<VehicleLimits key>``
OPPONENT_PREFIX = "opponent_"


def limits_from_params(
    params: Mapping[str, Any], airframe: Airframe | None, thrust_margin: float, prefix: str = ""
) -> VehicleLimits:
    """The airframe's limits (the defaults without one) with the VehicleLimits keys of ``params`` as overrides;
    with ``prefix`` only the keys ``prefix + <field>`` are read (and named so in errors)."""
    base = VehicleLimits.from_airframe(airframe, thrust_margin) if airframe is not None else VehicleLimits()
    if prefix:
        params = {k[len(prefix) :]: v for k, v in params.items() if isinstance(k, str) and k.startswith(prefix)}
    return read_params(VehicleLimits, params, prefix, base)


def saturate_thrust(u_ned_mps2: FloatArray, limits: VehicleLimits) -> FloatArray:
    """Map any specific thrust into the true (non-convex) thrust set of thesis Problem 1:
    ``u_min <= ||u|| <= u_max`` and ``angle(u, -e3) <= theta_max``.

    The upward component has priority (as in PX4's thrust limiter): it is clipped to
    ``[u_min cos(theta_max), u_max]``, the horizontal part gets what the tilt cone and ``u_max`` leave, and a
    result shorter than ``u_min`` is stretched radially (the cone is scale invariant, so the tilt is kept).
    Non-finite input gives hover, the one command that is always safe to hold.
    """
    u = np.asarray(u_ned_mps2, dtype=float)
    if u.shape != (3,):
        return hover_input()
    ux, uy, uz = float(u[0]), float(u[1]), float(u[2])  # floats: ~10x cheaper than numpy on a 3-vector
    if not (math.isfinite(ux) and math.isfinite(uy) and math.isfinite(uz)):
        return hover_input()
    up = min(max(-uz, limits.u_min_mps2 * limits.cos_tilt), limits.u_max_mps2)
    h_norm = math.hypot(ux, uy)
    h_cap = min(up * math.tan(limits.max_tilt_rad), math.sqrt(max(limits.u_max_mps2**2 - up * up, 0.0)))
    if h_norm > h_cap:
        ux, uy = ux * (h_cap / h_norm), uy * (h_cap / h_norm)
    out = np.array([ux, uy, -up])
    n = math.sqrt(ux * ux + uy * uy + up * up)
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
