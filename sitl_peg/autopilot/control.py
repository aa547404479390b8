"""PX4-like multicopter control cascade: setpoint -> four motor commands (pure numerics, plain floats).

Structure (as PX4's mc_pos_control, mc_att_control, mc_rate_control and the quad X mixer):

1. position P (MPC_XY_P, MPC_Z_P) -> velocity setpoint (+ feed-forward), limited to MPC_XY_VEL_MAX
   (position part has priority over feed-forward) and MPC_Z_VEL_MAX_UP/DN;
2. velocity PID (MPC_*_VEL_P/I/D_ACC; D on the measured, low-passed acceleration) -> acceleration
   setpoint (+ feed-forward);
3. acceleration -> normalised thrust vector via the hover thrust (MPC_THR_HOVER), tilt limit
   (MPC_TILTMAX_AIR), thrust limits (MPC_THR_MIN/MAX) with vertical priority and a horizontal margin
   (MPC_THR_XY_MARG), tracking anti-windup of the velocity integrator; the attitude setpoint has its
   body z along the thrust and the commanded (or held) yaw;
4. quaternion attitude P (MC_*_P) with PX4's reduced-attitude priority: the tilt error is corrected in full
   and the yaw error is weighted by MC_YAW_WEIGHT; body-rate limits MC_*RATE_MAX;
5. body-rate PID (MC_*RATE_P/I/D, integrator limits, D on measured rate) -> normalised torques;
6. quad X mixer (PX4 legacy normalisation: roll/pitch +-0.707, yaw +-1 per motor, in units of one
   rotor's maximum thrust) with saturation handling: roll/pitch keep priority by shifting collective
   thrust, yaw gets what headroom is left; motor command = sqrt(rotor thrust fraction), the exact inverse
   of the airframe's quadratic rotor model.

One deliberate difference from PX4: step 3 tilts the thrust along the exact specific-force direction
(a - g e3) rather than PX4's (a_xy, -g); PX4's choice scales the achieved horizontal acceleration by
(g - a_z)/g whenever a vertical acceleration is demanded, which would bias guidance's acceleration
feed-forward (``v' = u + g e3``).

TrajectorySetpoint NaN semantics are PX4's, per axis: position given -> position control (velocity and
acceleration add as feed-forward); only velocity -> velocity control (+ acceleration feed-forward); only
acceleration -> acceleration control; an axis with nothing commanded gets zero acceleration. A NaN yaw
holds the heading (integrating ``yaw_rate_radps`` if given).

The TrajectorySetpoint path runs compiled (``sitl_peg/autopilot/_cascade.c``, built on install): the same
floating-point operations in the same order as the Python stages below (``_update_filters``, ``_trajectory``,
``_attitude``, ``_rates``, ``_mix``), which stay the reference and fly AttitudeSetpoints; the two give
bit-identical motor commands (a test flies both). :attr:`ControlCascade.reference_python` runs the reference.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from sitl_peg.airframe import ROTOR_LAYOUT_X, Airframe
from sitl_peg.autopilot import _cascade
from sitl_peg.autopilot.params import ParamTable
from sitl_peg.autopilot.setpoints import AttitudeSetpoint, TrajectorySetpoint
from sitl_peg.physics.floatmath import (
    Quat,
    attitude_from_body_z,
    body_z_ned,
    qconj,
    qmul,
    qnormalize,
    qrotate_inv,
    quat_between,
    yaw_of,
)
from sitl_peg.physics.quadrotor import RigidBodyState
from sitl_peg.rotations import GRAVITY_MPS2

FloatArray = NDArray[np.float64]

_G = GRAVITY_MPS2
_INV_SQRT2 = 1.0 / math.sqrt(2.0)
# PX4 quad X mixer rows (per motor): d(thrust fraction) per unit roll, pitch, yaw normalised torque.
_MIX = tuple((-sy * _INV_SQRT2, sx * _INV_SQRT2, s) for sx, sy, s in ROTOR_LAYOUT_X)
_MIX_ROLL, _MIX_PITCH, _MIX_YAW = (tuple(row[k] for row in _MIX) for k in range(3))
_I_FACTOR_RATE_RADPS = math.radians(400.0)  # PX4: integrate less when the rate error is large


def _lpf_alpha(dt_s: float, cutoff_hz: float) -> float:
    if cutoff_hz <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt_s / (dt_s + rc)


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _constrain_xy(v0x: float, v0y: float, v1x: float, v1y: float, vmax: float) -> tuple[float, float]:
    """Limit |v0 + v1| to vmax keeping v0 (position part) first, then as much of v1 as fits."""
    sx, sy = v0x + v1x, v0y + v1y
    if sx * sx + sy * sy <= vmax * vmax:
        return sx, sy
    n0 = math.hypot(v0x, v0y)
    if n0 >= vmax:
        return v0x / n0 * vmax, v0y / n0 * vmax
    # largest s in [0, 1] with |v0 + s v1| = vmax: a s^2 + b s + c = 0
    a = v1x * v1x + v1y * v1y
    b = 2.0 * (v0x * v1x + v0y * v1y)
    c = n0 * n0 - vmax * vmax
    s = (-b + math.sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a) if a > 0.0 else 0.0
    return v0x + s * v1x, v0y + s * v1y


class ControlCascade:
    """The vehicle's inner loops; call :meth:`update` at the physics rate with the latest setpoint."""

    reference_python: bool = False
    """Fly TrajectorySetpoints with the Python reference instead of the compiled kernel (both give the same bits)."""

    def __init__(self, airframe: Airframe, params: ParamTable) -> None:
        if not isinstance(airframe, Airframe):
            raise TypeError(f"airframe must be an Airframe, got {type(airframe).__name__}")
        if not isinstance(params, ParamTable):
            raise TypeError(f"params must be a ParamTable, got {type(params).__name__}")
        self.airframe = airframe
        self.params = params
        self._param_version = -1
        self._alpha_dt_s = -1.0
        self._alpha_v = self._alpha_w = 1.0
        self.reset()

    # ---- public API ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget integrators, filters and the held heading (e.g. on arming or a mode change)."""
        self._vel_int = [0.0, 0.0, 0.0]
        self._rate_int = [0.0, 0.0, 0.0]
        self._vel_prev: Sequence[float] | None = None
        self._acc_f = [0.0, 0.0, 0.0]
        self._rate_prev: Sequence[float] | None = None
        self._dw_f = [0.0, 0.0, 0.0]
        self._yaw_hold: float | None = None
        self._sat_pos = [False, False, False]  # mixer could not give more torque on that axis
        self._sat_neg = [False, False, False]
        self._last_kind: type | None = None
        self.last_thrust_normalised = 0.0
        self._last_q_sp: Quat = (1.0, 0.0, 0.0, 0.0)
        self._last_rate_sp: list[float] = [0.0, 0.0, 0.0]

    @property
    def last_attitude_setpoint_q_wxyz(self) -> FloatArray:
        """Attitude setpoint of the last :meth:`update` (w, x, y, z, body -> NED)."""
        return np.array(self._last_q_sp)

    @property
    def last_rate_setpoint_radps(self) -> FloatArray:
        """Body-rate setpoint (FRD) of the last :meth:`update`."""
        return np.array(self._last_rate_sp)

    @property
    def hover_thrust_normalised(self) -> float:
        """Collective thrust believed to hover (MPC_THR_HOVER)."""
        self._refresh_params()
        return self._hover

    def thrust_normalised(self, specific_thrust_mps2: float) -> float:
        """PX4's mapping of a specific thrust (m/s^2, magnitude) to an attitude setpoint's thrust in [0, 1]."""
        self._refresh_params()
        if not math.isfinite(specific_thrust_mps2) or specific_thrust_mps2 < 0.0:
            raise ValueError(f"specific_thrust_mps2 must be finite and >= 0, got {specific_thrust_mps2}")
        return min(1.0, specific_thrust_mps2 * self._hover / _G)

    def specific_thrust_mps2(self, thrust_normalised: float) -> float:
        """Inverse of :meth:`thrust_normalised`."""
        self._refresh_params()
        if not math.isfinite(thrust_normalised) or not 0.0 <= thrust_normalised <= 1.0:
            raise ValueError(f"thrust_normalised must be in [0, 1], got {thrust_normalised}")
        return thrust_normalised * _G / self._hover

    def update(
        self,
        state: RigidBodyState,
        setpoint: TrajectorySetpoint | AttitudeSetpoint,
        dt_s: float,
        landed: bool = False,
    ) -> FloatArray:
        """Motor commands in [0, 1] (PX4 motor order) for this control period.

        ``landed`` (from the land detector) resets the rate integrators and freezes the velocity
        integrator, as PX4 does on the ground, so nothing winds up before takeoff.
        """
        motors = self.update_floats(
            state.position_ned_m.tolist(),
            state.velocity_ned_mps.tolist(),
            state.attitude_q_wxyz.tolist(),
            state.body_rates_radps.tolist(),
            setpoint,
            dt_s,
            landed,
        )
        return np.array(motors)

    def update_floats(
        self,
        p: Sequence[float],
        v: Sequence[float],
        qs: Sequence[float],
        w: Sequence[float],
        setpoint: TrajectorySetpoint | AttitudeSetpoint,
        dt_s: float,
        landed: bool = False,
    ) -> list[float]:
        """:meth:`update` on plain floats: position NED m, velocity NED m/s, attitude q (w, x, y, z), body rates
        FRD rad/s in; the four motor commands in [0, 1] out (the vehicle's per-step path, no numpy)."""
        if not (dt_s > 0.0 and dt_s < 1.0):
            raise ValueError(f"dt_s must be in (0, 1) s, got {dt_s}")
        if self.params.version != self._param_version:
            self._refresh_params()
        if len(p) != 3 or len(v) != 3 or len(qs) != 4 or len(w) != 3 or not math.isfinite(sum(p) + sum(v) + sum(qs) + sum(w)):
            raise ValueError("state must hold finite position(3), velocity(3), attitude quaternion(4), body rates(3)")
        kind = type(setpoint)
        if kind is not self._last_kind:
            self._vel_int = [0.0, 0.0, 0.0]  # PX4 starts the position controller afresh on a mode change
            self._last_kind = kind
        if kind is TrajectorySetpoint and not self.reference_python:
            return self._trajectory_compiled(p, v, qs, w, setpoint, dt_s, landed)  # type: ignore[arg-type]

        q: Quat = qnormalize((qs[0], qs[1], qs[2], qs[3]))
        yaw_now = yaw_of(q)
        self._update_filters(v, w, dt_s)

        if isinstance(setpoint, TrajectorySetpoint):
            q_sp, thrust, yaw_rate_ff = self._trajectory(p, v, yaw_now, setpoint, dt_s, landed)
            rate_sp = self._attitude(q, q_sp, yaw_rate_ff)
        elif isinstance(setpoint, AttitudeSetpoint):
            thrust = float(setpoint.thrust_normalised)
            if not math.isfinite(thrust) or not 0.0 <= thrust <= 1.0:
                raise ValueError(f"AttitudeSetpoint.thrust_normalised must be in [0, 1], got {thrust}")
            ff = self._vec_or_none(setpoint.body_rates_radps, 3, "AttitudeSetpoint.body_rates_radps")
            if setpoint.attitude_q_wxyz is not None:
                qd = self._vec_or_none(setpoint.attitude_q_wxyz, 4, "AttitudeSetpoint.attitude_q_wxyz")
                assert qd is not None
                if math.sqrt(sum(x * x for x in qd)) < 1e-6:
                    raise ValueError("AttitudeSetpoint.attitude_q_wxyz must have a non-zero norm (use None for rates only)")
                q_sp = qnormalize((qd[0], qd[1], qd[2], qd[3]))
                rate_sp = self._attitude(q, q_sp, 0.0)
                if ff is not None:
                    rate_sp = [self._clamp_rate(i, rate_sp[i] + ff[i]) for i in range(3)]
            elif ff is not None:
                q_sp = q
                rate_sp = [self._clamp_rate(i, ff[i]) for i in range(3)]
            else:
                raise ValueError("AttitudeSetpoint needs attitude_q_wxyz or body_rates_radps")
            self._yaw_hold = yaw_of(q_sp)
        else:
            raise TypeError(f"setpoint must be a TrajectorySetpoint or AttitudeSetpoint, got {kind.__name__}")

        torque = self._rates(w, rate_sp, dt_s, landed)
        self.last_thrust_normalised = thrust
        self._last_q_sp = q_sp
        self._last_rate_sp = rate_sp
        return self._mix(thrust, torque)

    def _trajectory_compiled(
        self, p: Sequence[float], v: Sequence[float], qs: Sequence[float], w: Sequence[float],
        sp: TrajectorySetpoint, dt_s: float, landed: bool,
    ) -> list[float]:  # fmt: skip
        """The TrajectorySetpoint path of :meth:`update_floats` in one call of the compiled kernel."""
        pos_sp, vel_ff, acc_ff, yaw_sp, yaw_rate = self._trajectory_inputs(sp)
        self._filter_alphas_for(dt_s)
        motors, thrust, q_sp, rate_sp, self._yaw_hold = _cascade.trajectory_step(
            self._native_params, p, v, qs, w, self._vel_prev, self._rate_prev, self._acc_f, self._dw_f, self._vel_int,
            self._rate_int, self._sat_pos, self._sat_neg, self._yaw_hold, pos_sp, vel_ff, acc_ff, yaw_sp, yaw_rate,
            dt_s, landed, self._alpha_v, self._alpha_w,
        )  # fmt: skip
        self._vel_prev = v
        self._rate_prev = w
        self.last_thrust_normalised = thrust
        self._last_q_sp = q_sp
        self._last_rate_sp = rate_sp
        return motors

    # ---- stages ---------------------------------------------------------------------------------
    def _trajectory_inputs(self, sp: TrajectorySetpoint) -> tuple[list[float], list[float], list[float], float, float]:
        """The setpoint's position, velocity and acceleration (NaN = free) and yaw, yaw rate, validated."""
        pos_sp = self._vec_or_nan(sp.position_ned_m, "TrajectorySetpoint.position_ned_m")
        vel_ff = self._vec_or_nan(sp.velocity_ned_mps, "TrajectorySetpoint.velocity_ned_mps")
        acc_ff = self._vec_or_nan(sp.acceleration_ned_mps2, "TrajectorySetpoint.acceleration_ned_mps2")
        yaw_sp, yaw_rate = float(sp.yaw_rad), float(sp.yaw_rate_radps)
        if math.isinf(yaw_sp) or math.isinf(yaw_rate):
            raise ValueError("TrajectorySetpoint yaw_rad / yaw_rate_radps must be finite or NaN")
        return pos_sp, vel_ff, acc_ff, yaw_sp, yaw_rate

    def _trajectory(
        self, p: Sequence[float], v: Sequence[float], yaw_now: float, sp: TrajectorySetpoint, dt_s: float, landed: bool
    ) -> tuple[Quat, float, float]:
        """Position/velocity/acceleration loops -> (attitude setpoint, collective thrust, yaw-rate ff)."""
        pos_sp, vel_ff, acc_ff, yaw_sp, yaw_rate = self._trajectory_inputs(sp)

        # heading: commanded, or held (integrating a yaw-rate setpoint)
        if self._yaw_hold is None:
            self._yaw_hold = yaw_now
        yaw_rate_ff = 0.0
        if yaw_sp == yaw_sp:
            self._yaw_hold = yaw_sp
            if yaw_rate == yaw_rate:
                yaw_rate_ff = yaw_rate
        elif yaw_rate == yaw_rate:
            yaw_rate = max(-self._yaw_rate_max, min(self._yaw_rate_max, yaw_rate))
            self._yaw_hold = _wrap_pi(self._yaw_hold + yaw_rate * dt_s)
            yaw_rate_ff = yaw_rate

        # position P -> velocity setpoint; NaN marks axes without velocity control
        gp = self._gain_pos
        vsp = [math.nan, math.nan, math.nan]
        vpos = [0.0, 0.0, 0.0]
        for i in range(3):
            has_p = pos_sp[i] == pos_sp[i]
            has_v = vel_ff[i] == vel_ff[i]
            if has_p:
                vpos[i] = gp[i] * (pos_sp[i] - p[i])
                vsp[i] = vpos[i] + (vel_ff[i] if has_v else 0.0)
            elif has_v:
                vsp[i] = vel_ff[i]
        if vsp[0] == vsp[0] and vsp[1] == vsp[1]:
            vsp[0], vsp[1] = _constrain_xy(vpos[0], vpos[1], vsp[0] - vpos[0], vsp[1] - vpos[1], self._vxy_max)
        elif vsp[0] == vsp[0] or vsp[1] == vsp[1]:  # one horizontal axis only: limit it alone
            for i in (0, 1):
                if vsp[i] == vsp[i]:
                    vsp[i] = max(-self._vxy_max, min(self._vxy_max, vsp[i]))
        if vsp[2] == vsp[2]:
            vsp[2] = max(-self._vz_up, min(self._vz_dn, vsp[2]))

        # velocity PID -> acceleration setpoint (+ feed-forward)
        gvp = self._gain_vel_p
        gvd = self._gain_vel_d
        acc = [0.0, 0.0, 0.0]
        verr = [0.0, 0.0, 0.0]
        vel_int, acc_f = self._vel_int, self._acc_f
        for i in range(3):
            ff = acc_ff[i] if acc_ff[i] == acc_ff[i] else 0.0
            if vsp[i] == vsp[i]:
                verr[i] = vsp[i] - v[i]
                acc[i] = gvp[i] * verr[i] + vel_int[i] - gvd[i] * acc_f[i] + ff
            else:
                acc[i] = ff

        # acceleration -> normalised thrust (exact specific-force direction), limits with priorities
        h_over_g = self._hover / _G
        up = (_G - acc[2]) * h_over_g  # vertical thrust demand, positive up
        hx, hy = acc[0] * h_over_g, acc[1] * h_over_g
        up_min = self._thr_min * self._cos_tilt
        sat_low = up < up_min
        if sat_low:
            up = up_min
        hmax = up * self._tan_tilt
        hn = math.hypot(hx, hy)
        if hn > hmax:
            hx, hy, hn = hx / hn * hmax, hy / hn * hmax, hmax
        thr_max = self._thr_max
        up_cap = math.sqrt(max(thr_max * thr_max - min(hn, self._xy_margin) ** 2, 0.0))
        sat_high = up > up_cap
        if sat_high:
            up = up_cap
        h_cap = math.sqrt(max(thr_max * thr_max - up * up, 0.0))
        if hn > h_cap:
            hx, hy, hn = (hx / hn * h_cap, hy / hn * h_cap, h_cap) if hn > 0.0 else (0.0, 0.0, 0.0)
        collective = math.sqrt(hn * hn + up * up)
        if collective < self._thr_min:  # tiny demand: keep the direction, lift the magnitude
            scale = self._thr_min / collective if collective > 1e-9 else 0.0
            hx, hy, up = hx * scale, hy * scale, (up * scale if collective > 1e-9 else self._thr_min)
            collective = self._thr_min

        # anti-windup: vertical clamping, horizontal tracking (Rundqwist) as PX4
        if (sat_low and verr[2] >= 0.0) or (sat_high and verr[2] <= 0.0):
            verr[2] = 0.0
        if vsp[0] == vsp[0] and vsp[1] == vsp[1]:
            ax_prod, ay_prod = hx / h_over_g, hy / h_over_g
            if acc[0] * acc[0] + acc[1] * acc[1] > ax_prod * ax_prod + ay_prod * ay_prod:
                arw = 2.0 / self._xy_vp
                verr[0] -= arw * (acc[0] - ax_prod)
                verr[1] -= arw * (acc[1] - ay_prod)
        if not landed:
            gvi = self._gain_vel_i
            for i in range(3):
                if vsp[i] == vsp[i]:
                    vel_int[i] += verr[i] * gvi[i] * dt_s
        # keep the vertical integral within what thrust can express (PX4 bounds it by g)
        vel_int[2] = max(-_G, min(_G, vel_int[2]))

        n = collective
        body_z = (-hx / n, -hy / n, up / n)
        return attitude_from_body_z(body_z, self._yaw_hold), collective, yaw_rate_ff

    def _attitude(self, q: Quat, qd: Quat, yaw_rate_ff: float) -> list[float]:
        """Quaternion attitude P with tilt priority (PX4's reduced attitude, MC_YAW_WEIGHT)."""
        e_z = body_z_ned(q)
        e_zd = body_z_ned(qd)
        dot = e_z[0] * e_zd[0] + e_z[1] * e_zd[1] + e_z[2] * e_zd[2]
        if dot < -1.0 + 1e-6:  # upside down w.r.t. the setpoint: no unique tilt rotation, use full attitude
            qd_red = qd
        else:
            qd_red = qmul(quat_between(e_z, e_zd), q)
        q_mix = qmul(qconj(qd_red), qd)
        if q_mix[0] < 0.0:
            q_mix = (-q_mix[0], -q_mix[1], -q_mix[2], -q_mix[3])
        yw = self._yaw_w
        mw = max(-1.0, min(1.0, q_mix[0]))
        mz = max(-1.0, min(1.0, q_mix[3]))
        qd_mixed = qmul(qd_red, (math.cos(yw * math.acos(mw)), 0.0, 0.0, math.sin(yw * math.asin(mz))))
        qe = qmul(qconj(q), qd_mixed)
        sgn = 2.0 if qe[0] >= 0.0 else -2.0
        ex, ey, ez = sgn * qe[1], sgn * qe[2], sgn * qe[3]
        rx, ry, rz = self._roll_p * ex, self._pitch_p * ey, self._yaw_p_eff * ez
        if yaw_rate_ff != 0.0:
            zb = qrotate_inv(q, (0.0, 0.0, 1.0))
            rx, ry, rz = rx + zb[0] * yaw_rate_ff, ry + zb[1] * yaw_rate_ff, rz + zb[2] * yaw_rate_ff
        lx, ly, lz = self._rate_max
        return [max(-lx, min(lx, rx)), max(-ly, min(ly, ry)), max(-lz, min(lz, rz))]

    def _rates(self, w: Sequence[float], rate_sp: list[float], dt_s: float, landed: bool) -> list[float]:
        """Body-rate PID -> normalised torques, with saturation-aware integrators."""
        kp, ki, kd, lim = self._rate_p, self._rate_i, self._rate_d, self._rate_int_lim
        rate_int, sat_pos, sat_neg, dw_f = self._rate_int, self._sat_pos, self._sat_neg, self._dw_f
        out = [0.0, 0.0, 0.0]
        for i in range(3):
            err = rate_sp[i] - w[i]
            if landed:
                rate_int[i] = 0.0
            else:
                blocked = (sat_pos[i] and err > 0.0) or (sat_neg[i] and err < 0.0)
                if not blocked:
                    i_factor = max(0.0, 1.0 - (err / _I_FACTOR_RATE_RADPS) ** 2)
                    acc = rate_int[i] + i_factor * ki[i] * err * dt_s
                    rate_int[i] = max(-lim[i], min(lim[i], acc))
            out[i] = kp[i] * err + rate_int[i] - kd[i] * dw_f[i]
        return out

    def _mix(self, thrust: float, torque: list[float]) -> list[float]:
        """Quad X allocation with roll/pitch over yaw priority; returns motor commands in [0, 1]."""
        roll, pitch, yaw = torque
        rp = [mr * roll + mp * pitch for mr, mp in zip(_MIX_ROLL, _MIX_PITCH, strict=True)]
        lo, hi = min(rp), max(rp)
        spread = hi - lo
        sat_pos = [False, False, False]
        sat_neg = [False, False, False]
        if spread > 1.0:  # not even full differential can give this roll/pitch: scale it down
            s = 1.0 / spread
            rp = [x * s for x in rp]
            lo, hi = lo * s, hi * s
            for i, val in ((0, roll), (1, pitch)):
                if val > 0.0:
                    sat_pos[i] = True
                elif val < 0.0:
                    sat_neg[i] = True
        # shift collective thrust so that roll/pitch fit in [0, 1]
        t = min(max(thrust, -lo), 1.0 - hi)
        base = [t + x for x in rp]
        # yaw: the largest fraction of the demand that still fits
        ys = 1.0
        for b, my in zip(base, _MIX_YAW, strict=True):
            dy = my * yaw
            if dy > 0.0 and b + dy > 1.0:
                ys = min(ys, (1.0 - b) / dy)
            elif dy < 0.0 and b + dy < 0.0:
                ys = min(ys, -b / dy)
        ys = max(0.0, ys)
        if ys < 1.0:
            if yaw > 0.0:
                sat_pos[2] = True
            elif yaw < 0.0:
                sat_neg[2] = True
        self._sat_pos, self._sat_neg = sat_pos, sat_neg
        out = []
        sqrt = math.sqrt
        for b, my in zip(base, _MIX_YAW, strict=True):
            f = b + ys * my * yaw
            f = 0.0 if f < 0.0 else (min(f, 1.0))
            out.append(sqrt(f))
        return out

    # ---- helpers ----------------------------------------------------------------------------------
    def _filter_alphas_for(self, dt_s: float) -> None:
        """The low-pass coefficients for ``dt_s`` (recomputed only when dt or the parameters changed)."""
        if dt_s != self._alpha_dt_s:
            self._alpha_v = _lpf_alpha(dt_s, self._veld_lp)
            self._alpha_w = _lpf_alpha(dt_s, self._dterm_lp)
            self._alpha_dt_s = dt_s

    def _update_filters(self, v: Sequence[float], w: Sequence[float], dt_s: float) -> None:
        self._filter_alphas_for(dt_s)
        vp = self._vel_prev
        if vp is not None:
            a = self._alpha_v
            f = self._acc_f
            for i in range(3):
                f[i] += a * ((v[i] - vp[i]) / dt_s - f[i])
        wp = self._rate_prev
        if wp is not None:
            a = self._alpha_w
            f = self._dw_f
            for i in range(3):
                f[i] += a * ((w[i] - wp[i]) / dt_s - f[i])
        self._vel_prev = v
        self._rate_prev = w

    def _clamp_rate(self, i: int, r: float) -> float:
        lim = self._rate_max[i]
        return max(-lim, min(lim, r))

    @staticmethod
    def _vec_or_nan(value: FloatArray, name: str) -> list[float]:
        if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (3,):
            vals = value.tolist()  # the usual case: no conversion needed
        else:
            vals = np.asarray(value, dtype=float).reshape(-1).tolist()
        isinf = math.isinf
        if len(vals) != 3 or isinf(vals[0]) or isinf(vals[1]) or isinf(vals[2]):
            raise ValueError(f"{name} must be 3 numbers, each finite or NaN (free), got {value!r}")
        return vals

    @staticmethod
    def _vec_or_none(value: FloatArray | None, n: int, name: str) -> list[float] | None:
        if value is None:
            return None
        vals = np.asarray(value, dtype=float).reshape(-1).tolist()
        if len(vals) != n or not all(math.isfinite(x) for x in vals):
            raise ValueError(f"{name} must be {n} finite numbers, got {value!r}")
        return vals

    def _refresh_params(self) -> None:
        """Cache parameter values; re-read only when the table changed (params are read live)."""
        pt = self.params
        if pt.version == self._param_version:
            return
        g = pt.get
        self._xy_p, self._z_p = float(g("MPC_XY_P")), float(g("MPC_Z_P"))
        self._xy_vp, self._xy_vi, self._xy_vd = float(g("MPC_XY_VEL_P_ACC")), float(g("MPC_XY_VEL_I_ACC")), float(g("MPC_XY_VEL_D_ACC"))
        self._z_vp, self._z_vi, self._z_vd = float(g("MPC_Z_VEL_P_ACC")), float(g("MPC_Z_VEL_I_ACC")), float(g("MPC_Z_VEL_D_ACC"))
        self._veld_lp = float(g("MPC_VELD_LP"))
        self._vxy_max = float(g("MPC_XY_VEL_MAX"))
        self._vz_up, self._vz_dn = float(g("MPC_Z_VEL_MAX_UP")), float(g("MPC_Z_VEL_MAX_DN"))
        tilt = math.radians(float(g("MPC_TILTMAX_AIR")))
        self._cos_tilt, self._tan_tilt = math.cos(tilt), math.tan(tilt)
        self._hover = float(g("MPC_THR_HOVER"))
        self._thr_min, self._thr_max = float(g("MPC_THR_MIN")), float(g("MPC_THR_MAX"))
        self._thr_max = max(self._thr_max, self._thr_min)  # PX4 also lets MIN win over a MAX set below it
        self._xy_margin = float(g("MPC_THR_XY_MARG"))
        self._roll_p, self._pitch_p = float(g("MC_ROLL_P")), float(g("MC_PITCH_P"))
        yaw_w = float(g("MC_YAW_WEIGHT"))
        self._yaw_w = yaw_w
        self._yaw_p_eff = float(g("MC_YAW_P")) / yaw_w if yaw_w > 1e-4 else 0.0
        self._rate_max = (
            math.radians(float(g("MC_ROLLRATE_MAX"))),
            math.radians(float(g("MC_PITCHRATE_MAX"))),
            math.radians(float(g("MC_YAWRATE_MAX"))),
        )
        self._yaw_rate_max = self._rate_max[2]
        self._rate_p = (float(g("MC_ROLLRATE_P")), float(g("MC_PITCHRATE_P")), float(g("MC_YAWRATE_P")))
        self._rate_i = (float(g("MC_ROLLRATE_I")), float(g("MC_PITCHRATE_I")), float(g("MC_YAWRATE_I")))
        self._rate_d = (float(g("MC_ROLLRATE_D")), float(g("MC_PITCHRATE_D")), 0.0)
        self._rate_int_lim = (float(g("MC_RR_INT_LIM")), float(g("MC_PR_INT_LIM")), float(g("MC_YR_INT_LIM")))
        self._dterm_lp = float(g("MC_DTERM_CUTOFF"))
        self._gain_pos = (self._xy_p, self._xy_p, self._z_p)
        self._gain_vel_p = (self._xy_vp, self._xy_vp, self._z_vp)
        self._gain_vel_i = (self._xy_vi, self._xy_vi, self._z_vi)
        self._gain_vel_d = (self._xy_vd, self._xy_vd, self._z_vd)
        # the compiled kernel's parameters, in the order _cascade.trajectory_step reads them
        self._native_params = (
            *self._gain_pos, *self._gain_vel_p, *self._gain_vel_d, *self._gain_vel_i, self._vxy_max, self._vz_up,
            self._vz_dn, self._hover, self._thr_min, self._cos_tilt, self._tan_tilt, self._thr_max, self._xy_margin,
            self._xy_vp, self._yaw_rate_max, self._yaw_w, self._roll_p, self._pitch_p, self._yaw_p_eff, *self._rate_max,
            *self._rate_p, *self._rate_i, *self._rate_d, *self._rate_int_lim, _I_FACTOR_RATE_RADPS, _G, *_MIX_ROLL,
            *_MIX_PITCH, *_MIX_YAW,
        )  # fmt: skip
        self._alpha_dt_s = -1.0  # low-pass coefficients are recomputed for the next dt
        self._param_version = pt.version
