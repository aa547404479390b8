"""6-DoF quadrotor rigid body (thesis eq. 2.1 with a quaternion attitude), rotors and ground contact.

Equations (NED inertial, FRD body, q rotates body -> NED):

    p' = v
    v' = g e3 + R(q) (f_rotors + f_drag) / m + f_ext / m,   f_rotors = (0, 0, -sum e_i k w_i^2),
                                                           f_drag = -diag(d_u, d_v, d_w) R(q)^T (v - v_wind)
    q' = q ⊗ (0, omega) / 2
    omega' = I^-1 (tau_rotors - omega x I omega - diag(d_p, d_q, d_r) omega + tau_ext)
    w_i' = (u_i w_max - w_i) / tau_motor,  u_i in [0, 1]

``v_wind`` (:attr:`QuadrotorPhysics.wind_ned_mps`, NED m/s) is the air's velocity: drag acts on the airspeed.
``e_i`` (:attr:`QuadrotorPhysics.motor_efficiency`) is the share of rotor i's thrust and torque that is left
(1 healthy, 0 failed): fault injection. With no wind and healthy motors the trajectory is bit-identical to the
model without them.

Rotor torques follow PX4's quad X (see :mod:`sitl_peg.airframe`): a rotor at body (x, y) pushing up with
thrust T gives roll torque -y T and pitch torque +x T; spin s = +1 (CCW) gives yaw torque +c w^2.

Integration (fixed step, typically 1/250 s): the motor lag is linear, so the rotor speeds are advanced
exactly over the step and the rotor forces are applied at their exact step average of w^2 (zero-order
hold of the force impulse); the rigid body is then integrated with classical RK4 and the quaternion is
renormalised. Ground contact is a projection after each step (inelastic: no sinking, no bounce) with
Coulomb friction while the landing gear carries weight; resting on the ground holds the vehicle level.

The step runs compiled (``sitl_peg/physics/_rigid_body.c``, built on install): the same floating-point
operations in the same order as the plain-float Python reference :meth:`QuadrotorPhysics._step_python`, so the
two give bit-identical trajectories (a test steps both); set :attr:`QuadrotorPhysics.reference_python` to run
the reference.
The model has no stochastic terms; ``seed`` is kept so that callers can add seeded disturbances
through ``external_force_ned_n`` / ``external_torque_body_nm`` deterministically.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sitl_peg.airframe import Airframe
from sitl_peg.physics import _rigid_body
from sitl_peg.physics.floatmath import Quat, Vec3, qnormalize, yaw_of
from sitl_peg.rotations import GRAVITY_MPS2

FloatArray = NDArray[np.float64]

_CONTACT_EPS_M = 1e-9


def _floats3(value: FloatArray | Sequence[float]) -> list[float]:
    """Three Python floats from a float array (the usual case) or any 3-sequence."""
    if type(value) is np.ndarray and value.dtype == np.float64:
        return value.tolist()  # type: ignore[no-any-return]
    return [float(value[0]), float(value[1]), float(value[2])]


def _zeros3() -> FloatArray:
    return np.zeros(3)


@dataclass
class RigidBodyState:
    """Full truth state of a vehicle (NED, FRD, SI units)."""

    position_ned_m: FloatArray = field(default_factory=_zeros3)
    velocity_ned_mps: FloatArray = field(default_factory=_zeros3)
    attitude_q_wxyz: FloatArray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    body_rates_radps: FloatArray = field(default_factory=_zeros3)
    rotor_speeds_radps: FloatArray = field(default_factory=lambda: np.zeros(4))


class QuadrotorPhysics:
    """One quadrotor in a flat world with ground at ``ground_z_ned_m``; advance it with :meth:`step`."""

    reference_python: bool = False
    """Step with the Python reference instead of the compiled kernel (both give the same bits)."""

    def __init__(
        self,
        airframe: Airframe,
        initial_position_ned_m: Sequence[float] = (0.0, 0.0, 0.0),
        ground_z_ned_m: float = 0.0,
        seed: int = 0,
    ) -> None:
        if not isinstance(airframe, Airframe):
            raise TypeError(f"airframe must be an Airframe, got {type(airframe).__name__}")
        if not math.isfinite(ground_z_ned_m):
            raise ValueError(f"ground_z_ned_m must be finite, got {ground_z_ned_m}")
        self.airframe = airframe
        self.ground_z_ned_m = float(ground_z_ned_m)
        self.seed = int(seed)
        self.external_force_ned_n: FloatArray = np.zeros(3)
        """Extra force in NED (wind, tether, fault injection); applied every step until changed."""
        self.external_torque_body_nm: FloatArray = np.zeros(3)
        """Extra body torque in FRD (fault injection); applied every step until changed."""
        self.wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
        """Velocity of the air (NED m/s): drag acts on the airspeed; applied every step until changed."""
        self.motor_efficiency: list[float] = [1.0, 1.0, 1.0, 1.0]
        """Share of each rotor's thrust and torque left (PX4 motor order; 1 healthy, 0 failed)."""

        af = airframe
        self._m = af.mass_kg
        self._ixx, self._iyy, self._izz = af.inertia_diag_kgm2
        self._du, self._dv, self._dw = af.linear_drag_body_n_per_mps
        self._dp, self._dq, self._dr = af.angular_drag_body_nm_per_radps
        self._k = af.rotor_thrust_coeff_n_per_radps2
        self._c = af.rotor_torque_coeff_nm_per_radps2
        self._wmax = af.rotor_max_speed_radps
        self._tau_m = af.motor_time_constant_s
        self._mu = af.ground_friction_coeff
        pos = af.rotor_positions_frd_m
        spin = af.rotor_spin_directions
        # per-rotor torque per unit w^2: roll -y k, pitch +x k, yaw s c
        self._roll_coef = tuple(-p[1] * self._k for p in pos)
        self._pitch_coef = tuple(p[0] * self._k for p in pos)
        self._yaw_coef = tuple(s * self._c for s in spin)
        # rigid-body constants of the derivative, in the order _derivative unpacks them
        self._body_consts = (
            self._du, self._dv, self._dw, 1.0 / self._m, self._ixx, self._iyy, self._izz, self._dp, self._dq, self._dr
        )
        # the compiled step's constants, in the order _rigid_body.step reads them
        self._native_consts = (
            self._k, self._wmax, self._m, self._du, self._dv, self._dw, self._ixx, self._iyy, self._izz,
            self._dp, self._dq, self._dr, self._mu, *self._roll_coef, *self._pitch_coef, *self._yaw_coef, GRAVITY_MPS2,
        )  # fmt: skip
        self._lag_cache_dt = -1.0
        self._lag = (0.0, 0.0, 0.0)

        self.time_s = 0.0
        self._thrust_n = 0.0
        self._accel_ned = (0.0, 0.0, 0.0)
        self._contact = False
        self._landed = False
        self._state_cache: RigidBodyState | None = None
        p0 = self._vec3(initial_position_ned_m, "initial_position_ned_m")
        self.reset(p0, 0.0)

    # ---- public API ---------------------------------------------------------------------------
    @property
    def state(self) -> RigidBodyState:
        """A snapshot of the state (fresh arrays after every step; modify through :meth:`set_state`)."""
        if self._state_cache is None:
            self._state_cache = RigidBodyState(
                position_ned_m=np.array(self._p),
                velocity_ned_mps=np.array(self._v),
                attitude_q_wxyz=np.array(self._q),
                body_rates_radps=np.array(self._w),
                rotor_speeds_radps=np.array(self._rotor),
            )
        return self._state_cache

    def kinematics(self) -> tuple[Vec3, Vec3, Quat, Vec3]:
        """(position NED m, velocity NED m/s, attitude q wxyz body -> NED, body rates FRD rad/s) as float tuples.

        The allocation-free view of :attr:`state` for the per-step loop: each step replaces the tuples, so a
        caller may keep them as a snapshot."""
        return self._p, self._v, self._q, self._w

    @property
    def landed(self) -> bool:
        """On the ground with the landing gear carrying weight (thrust below what lifts it)."""
        return self._landed

    @property
    def in_ground_contact(self) -> bool:
        return self._contact

    @property
    def total_thrust_n(self) -> float:
        """Collective rotor thrust averaged over the last step (for battery/current models)."""
        return self._thrust_n

    @property
    def acceleration_ned_mps2(self) -> FloatArray:
        """Mean kinematic acceleration over the last step, ground reaction included (0 at rest on the ground).

        An accelerometer reads the specific force R^T (a - g e3)."""
        return np.array(self._accel_ned)

    def reset(self, position_ned_m: Sequence[float], yaw_rad: float = 0.0) -> None:
        """Place the vehicle at rest, level at ``yaw_rad``, rotors stopped. Sim time keeps running."""
        p = self._vec3(position_ned_m, "position_ned_m")
        if not math.isfinite(yaw_rad):
            raise ValueError(f"yaw_rad must be finite, got {yaw_rad}")
        self._p: Vec3 = (p[0], p[1], min(p[2], self.ground_z_ned_m))
        self._v: Vec3 = (0.0, 0.0, 0.0)
        self._q: Quat = (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad))
        self._w: Vec3 = (0.0, 0.0, 0.0)
        self._rotor = [0.0, 0.0, 0.0, 0.0]
        self._thrust_n = 0.0
        self._accel_ned = (0.0, 0.0, 0.0)
        self._contact = self._p[2] >= self.ground_z_ned_m - _CONTACT_EPS_M
        self._landed = self._contact
        self._state_cache = None

    def set_state(self, state: RigidBodyState) -> None:
        """Overwrite the state (tests, teleports); validates shapes and finiteness."""
        p = self._vec3(state.position_ned_m, "position_ned_m")
        v = self._vec3(state.velocity_ned_mps, "velocity_ned_mps")
        w = self._vec3(state.body_rates_radps, "body_rates_radps")
        q = [float(x) for x in np.asarray(state.attitude_q_wxyz, dtype=float).reshape(-1)]
        r = [float(x) for x in np.asarray(state.rotor_speeds_radps, dtype=float).reshape(-1)]
        if len(q) != 4 or not all(math.isfinite(x) for x in q) or math.sqrt(sum(x * x for x in q)) < 1e-6:
            raise ValueError(f"attitude_q_wxyz must be 4 finite numbers with non-zero norm, got {q}")
        if len(r) != 4 or not all(math.isfinite(x) and 0.0 <= x <= self._wmax * 1.0001 for x in r):
            raise ValueError(f"rotor_speeds_radps must be 4 numbers in [0, {self._wmax}], got {r}")
        self._p, self._v, self._w = p, v, w
        self._q = qnormalize((q[0], q[1], q[2], q[3]))
        self._rotor = r
        self._contact = self._p[2] >= self.ground_z_ned_m - _CONTACT_EPS_M
        self._landed = False
        self._state_cache = None

    def step(self, motor_commands_normalised: Sequence[float] | FloatArray, dt_s: float) -> None:
        """Advance by ``dt_s`` holding the four motor commands (PX4 order; clipped to [0, 1])."""
        if isinstance(motor_commands_normalised, np.ndarray):
            u = motor_commands_normalised.ravel().tolist()
        else:
            u = list(motor_commands_normalised)
        if len(u) != 4:
            raise ValueError(f"motor_commands_normalised must have 4 entries (PX4 motor order), got {len(u)}")
        for i in range(4):
            ui = u[i]
            if type(ui) is float and 0.0 <= ui <= 1.0:
                continue  # the usual case: a float command in range
            if isinstance(ui, bool) or not isinstance(ui, (int, float)) or not -math.inf < ui < math.inf:
                raise ValueError(f"motor_commands_normalised[{i}] must be a finite number, got {ui!r}")
            u[i] = 0.0 if ui < 0.0 else (1.0 if ui > 1.0 else float(ui))
        if not (dt_s > 0.0 and dt_s < 1.0):
            raise ValueError(f"dt_s must be in (0, 1) s, got {dt_s}")

        # -- rotors: the exact first-order lag over dt (cached per dt) ----------------------------
        if dt_s != self._lag_cache_dt:
            r = dt_s / self._tau_m
            e = math.exp(-r)
            self._lag = (e, (1.0 - e) / r, (1.0 - e * e) / (2.0 * r))
            self._lag_cache_dt = dt_s
        if self.reference_python:
            self._step_python(u, dt_s)
        else:
            (self._p, self._v, self._q, self._w, self._accel_ned, self._thrust_n, self._contact, self._landed) = (
                _rigid_body.step(
                    self._native_consts, u, self._rotor, self.motor_efficiency, self._p, self._v, self._q, self._w,
                    _floats3(self.external_force_ned_n), _floats3(self.external_torque_body_nm), self.wind_ned_mps,
                    dt_s, self._lag, self.ground_z_ned_m,
                )
            )  # fmt: skip
        self.time_s += dt_s
        self._state_cache = None

    def _step_python(self, u: list[float], dt_s: float) -> None:
        """The step in plain Python floats: the reference the compiled kernel reproduces bit for bit."""
        # -- rotors: exact first-order lag, exact step-mean of w^2 --------------------------------
        e, a1, a2 = self._lag
        rotor = self._rotor
        wmax = self._wmax
        thrust_w2 = 0.0
        tx = ty = tz = 0.0
        rc, pc, yc = self._roll_coef, self._pitch_coef, self._yaw_coef
        eff = self.motor_efficiency
        for i in range(4):
            c = u[i] * wmax
            d = rotor[i] - c
            w2 = (c * c + 2.0 * c * d * a1 + d * d * a2) * eff[i]
            rotor[i] = c + d * e
            thrust_w2 += w2
            tx += rc[i] * w2
            ty += pc[i] * w2
            tz += yc[i] * w2
        thrust = self._k * thrust_w2
        self._thrust_n = thrust
        efx, efy, efz = _floats3(self.external_force_ned_n)
        etx, ety, etz = _floats3(self.external_torque_body_nm)
        tx += etx
        ty += ety
        tz += etz
        m = self._m
        fex, fey, fez = efx / m, efy / m, efz / m + GRAVITY_MPS2

        # -- rigid body: RK4 (the stages written out: the same sums as a loop over the 10 states) ---------------
        f = self._derivative
        px, py, pz = self._p
        s0 = (*self._v, *self._q, *self._w)
        wind = self.wind_ned_mps
        k1 = f(s0, thrust, tx, ty, tz, fex, fey, fez, wind)
        h2 = 0.5 * dt_s
        a0, a1_, a2_, a3, a4, a5, a6, a7, a8, a9 = s0
        b0, b1, b2, b3, b4, b5, b6, b7, b8, b9 = k1
        s1 = (a0 + h2 * b0, a1_ + h2 * b1, a2_ + h2 * b2, a3 + h2 * b3, a4 + h2 * b4, a5 + h2 * b5, a6 + h2 * b6,
              a7 + h2 * b7, a8 + h2 * b8, a9 + h2 * b9)  # fmt: skip
        k2 = f(s1, thrust, tx, ty, tz, fex, fey, fez, wind)
        c0, c1, c2, c3, c4, c5, c6, c7, c8, c9 = k2
        s2 = (a0 + h2 * c0, a1_ + h2 * c1, a2_ + h2 * c2, a3 + h2 * c3, a4 + h2 * c4, a5 + h2 * c5, a6 + h2 * c6,
              a7 + h2 * c7, a8 + h2 * c8, a9 + h2 * c9)  # fmt: skip
        k3 = f(s2, thrust, tx, ty, tz, fex, fey, fez, wind)
        d0, d1, d2, d3, d4, d5, d6, d7, d8, d9 = k3
        s3 = (a0 + dt_s * d0, a1_ + dt_s * d1, a2_ + dt_s * d2, a3 + dt_s * d3, a4 + dt_s * d4, a5 + dt_s * d5,
              a6 + dt_s * d6, a7 + dt_s * d7, a8 + dt_s * d8, a9 + dt_s * d9)  # fmt: skip
        e0, e1, e2, e3, e4, e5, e6, e7, e8, e9 = f(s3, thrust, tx, ty, tz, fex, fey, fez, wind)
        h6 = dt_s / 6.0
        # p' = v at each stage: p += dt/6 (v0 + 2 v1 + 2 v2 + v3)
        px += h6 * (a0 + 2.0 * s1[0] + 2.0 * s2[0] + s3[0])
        py += h6 * (a1_ + 2.0 * s1[1] + 2.0 * s2[1] + s3[1])
        pz += h6 * (a2_ + 2.0 * s1[2] + 2.0 * s2[2] + s3[2])
        q = qnormalize((a3 + h6 * (b3 + 2.0 * c3 + 2.0 * d3 + e3), a4 + h6 * (b4 + 2.0 * c4 + 2.0 * d4 + e4),
                        a5 + h6 * (b5 + 2.0 * c5 + 2.0 * d5 + e5), a6 + h6 * (b6 + 2.0 * c6 + 2.0 * d6 + e6)))  # fmt: skip
        v = [a0 + h6 * (b0 + 2.0 * c0 + 2.0 * d0 + e0), a1_ + h6 * (b1 + 2.0 * c1 + 2.0 * d1 + e1),
             a2_ + h6 * (b2 + 2.0 * c2 + 2.0 * d2 + e2)]  # fmt: skip
        w = [a7 + h6 * (b7 + 2.0 * c7 + 2.0 * d7 + e7), a8 + h6 * (b8 + 2.0 * c8 + 2.0 * d8 + e8),
             a9 + h6 * (b9 + 2.0 * c9 + 2.0 * d9 + e9)]  # fmt: skip

        # -- ground contact ------------------------------------------------------------------------
        gz = self.ground_z_ned_m
        contact = pz >= gz - _CONTACT_EPS_M
        landed = False
        if contact:
            pz = gz
            v[2] = min(v[2], 0.0)
            qx, qy = q[1], q[2]
            r22 = 1.0 - 2.0 * (qx * qx + qy * qy)  # cos(tilt)
            normal_n = m * fez - thrust * r22  # what the ground must push up to hold the vehicle
            if normal_n > 0.0 and v[2] >= 0.0:  # pressed onto the ground, not separating from it
                landed = True
                # Coulomb friction on the horizontal velocity; the gear keeps it level and unrotated.
                vh = math.hypot(v[0], v[1])
                dv = self._mu * normal_n / m * dt_s
                if vh <= dv:
                    v[0] = v[1] = 0.0
                else:
                    scale = (vh - dv) / vh
                    v[0] *= scale
                    v[1] *= scale
                yaw = yaw_of(q)
                q = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
                w = [0.0, 0.0, 0.0]
        self._accel_ned = ((v[0] - s0[0]) / dt_s, (v[1] - s0[1]) / dt_s, (v[2] - s0[2]) / dt_s)
        self._contact = contact
        self._landed = landed
        self._p = (px, py, pz)
        self._v = (v[0], v[1], v[2])
        self._q = q
        self._w = (w[0], w[1], w[2])

    # ---- internals -------------------------------------------------------------------------------
    def _derivative(
        self,
        s: Sequence[float],
        thrust: float,
        tx: float,
        ty: float,
        tz: float,
        gx: float,
        gy: float,
        gz: float,
        wind: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> tuple[float, ...]:
        """d/dt of (v, q, omega) with constant rotor thrust/torques; (gx, gy, gz) = g e3 + f_ext/m; drag on the
        airspeed v - wind."""
        vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = s
        du, dv, dw, im, ixx, iyy, izz, dp, dq, dr = self._body_consts
        # rotation matrix entries (q may be slightly non-unit inside RK stages; fine to first order)
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        wx_, wy_, wz_ = qw * qx, qw * qy, qw * qz
        r00, r01, r02 = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz_), 2.0 * (xz + wy_)
        r10, r11, r12 = 2.0 * (xy + wz_), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx_)
        r20, r21, r22 = 2.0 * (xz - wy_), 2.0 * (yz + wx_), 1.0 - 2.0 * (xx + yy)
        # body airspeed and body force (thrust along -z, linear drag)
        ax_, ay_, az_ = vx - wind[0], vy - wind[1], vz - wind[2]
        ub = r00 * ax_ + r10 * ay_ + r20 * az_
        vb = r01 * ax_ + r11 * ay_ + r21 * az_
        wb = r02 * ax_ + r12 * ay_ + r22 * az_
        fbx = -du * ub
        fby = -dv * vb
        fbz = -thrust - dw * wb
        ax = gx + im * (r00 * fbx + r01 * fby + r02 * fbz)
        ay = gy + im * (r10 * fbx + r11 * fby + r12 * fbz)
        az = gz + im * (r20 * fbx + r21 * fby + r22 * fbz)
        # q' = 0.5 q ⊗ (0, omega)
        dqw = 0.5 * (-qx * wx - qy * wy - qz * wz)
        dqx = 0.5 * (qw * wx + qy * wz - qz * wy)
        dqy = 0.5 * (qw * wy - qx * wz + qz * wx)
        dqz = 0.5 * (qw * wz + qx * wy - qy * wx)
        # Euler's equations with diagonal inertia: I w' = tau - w x I w - D w
        dwx = (tx + (iyy - izz) * wy * wz - dp * wx) / ixx
        dwy = (ty + (izz - ixx) * wz * wx - dq * wy) / iyy
        dwz = (tz + (ixx - iyy) * wx * wy - dr * wz) / izz
        return (ax, ay, az, dqw, dqx, dqy, dqz, dwx, dwy, dwz)

    @staticmethod
    def _vec3(value: Sequence[float] | FloatArray, name: str) -> tuple[float, float, float]:
        arr = np.asarray(value, dtype=float).reshape(-1)
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
        return (float(arr[0]), float(arr[1]), float(arr[2]))
