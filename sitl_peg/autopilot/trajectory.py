"""Setpoint generation of the automatic modes: a point that travels a straight 3-D segment at a limited speed.

PX4's automatic modes (Mission, Return, Goto, Takeoff, the Orbit approach) feed the position controller from
a jerk-limited trajectory generator. :class:`LineTracker` is the simpler equivalent used here: the setpoint
moves from the segment's start towards its end with the speed limited per axis (horizontal cruise speed,
climb and descent speeds), accelerates and decelerates at a constant acceleration, arrives with a chosen end
speed, and slows down when the vehicle lags behind it by more than half of MPC_XY_ERR_MAX, stopping at
MPC_XY_ERR_MAX (PX4's time stretch slows from zero error; the small steady lag of this cascade at cruise
speed would then cost a tenth of the speed). The position
controller receives the moving point plus its velocity as feed-forward.

Pure floats (no numpy arrays per step): the tracker writes into a :class:`TrajectorySetpoint` in place.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from sitl_peg.autopilot.setpoints import TrajectorySetpoint

Vec3 = tuple[float, float, float]

#: vertical acceleration of the automatic modes' setpoint (as the Takeoff mode's ramp: a climb or descent that
#: stops harder overshoots its altitude with PX4's default gains)
VERTICAL_ACCEL_MPS2 = 1.0


def set3(arr: object, x: float, y: float, z: float) -> None:
    """Write three values into a length-3 array in place."""
    a = arr  # numpy array or list
    a[0] = x  # type: ignore[index]
    a[1] = y  # type: ignore[index]
    a[2] = z  # type: ignore[index]


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def vec3(v: Sequence[float]) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


class LineTracker:
    """A setpoint moving along the segment ``start -> end`` (NED m); see the module docstring.

    ``speed_xy_mps`` limits the horizontal part of the motion, ``speed_up_mps`` / ``speed_down_mps`` the
    vertical part; ``accel_mps2`` / ``accel_z_mps2`` limit the horizontal / vertical acceleration at both ends; ``end_speed_mps`` the
    speed the point keeps when it reaches ``end`` (0: it stops there). ``max_error_m`` > 0 slows the point
    linearly once the vehicle lags by more than half of it, and stops it at that lag.
    """

    def __init__(self) -> None:
        self.start: Vec3 = (0.0, 0.0, 0.0)
        self.end: Vec3 = (0.0, 0.0, 0.0)
        self.point: Vec3 = (0.0, 0.0, 0.0)
        self.direction: Vec3 = (0.0, 0.0, 0.0)
        self.length_m = 0.0
        self.travelled_m = 0.0
        self.speed_mps = 0.0
        self.max_speed_mps = 0.0
        self.accel_mps2 = 1.0
        self.end_speed_mps = 0.0
        self.max_error_m = 0.0
        self.accel_along_mps2 = 0.0

    def reset(
        self,
        start: Sequence[float],
        end: Sequence[float],
        *,
        speed_xy_mps: float,
        speed_up_mps: float,
        speed_down_mps: float,
        accel_mps2: float,
        end_speed_mps: float = 0.0,
        initial_speed_mps: float = 0.0,
        max_error_m: float = 0.0,
        accel_z_mps2: float = VERTICAL_ACCEL_MPS2,
    ) -> None:
        sx, sy, sz = vec3(start)
        ex, ey, ez = vec3(end)
        dx, dy, dz = ex - sx, ey - sy, ez - sz
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        self.start, self.end, self.point = (sx, sy, sz), (ex, ey, ez), (sx, sy, sz)
        self.length_m = length
        self.travelled_m = 0.0
        if length > 1e-9:
            ux, uy, uz = dx / length, dy / length, dz / length
        else:
            ux = uy = uz = 0.0
        self.direction = (ux, uy, uz)
        self.retime(speed_xy_mps, speed_up_mps, speed_down_mps)
        hxy, vz = math.hypot(ux, uy), abs(uz)
        a = math.inf
        if hxy > 1e-9:
            a = min(a, max(0.1, accel_mps2) / hxy)
        if vz > 1e-9:
            a = min(a, max(0.1, accel_z_mps2) / vz)
        self.accel_mps2 = 1.0 if math.isinf(a) else a
        self.end_speed_mps = min(max(0.0, end_speed_mps), self.max_speed_mps)
        self.speed_mps = min(max(0.0, initial_speed_mps), self.max_speed_mps)
        self.accel_along_mps2 = 0.0
        self.max_error_m = max(0.0, max_error_m)

    def retime(self, speed_xy_mps: float, speed_up_mps: float, speed_down_mps: float) -> None:
        """New speed limits for the rest of the segment (DO_CHANGE_SPEED while flying it)."""
        ux, uy, uz = self.direction
        # the largest speed along the path whose horizontal and vertical parts respect their limits
        limit = math.inf
        hxy = math.hypot(ux, uy)
        if hxy > 1e-9:
            limit = min(limit, max(0.1, speed_xy_mps) / hxy)
        if uz < -1e-9:
            limit = min(limit, max(0.1, speed_up_mps) / -uz)
        elif uz > 1e-9:
            limit = min(limit, max(0.1, speed_down_mps) / uz)
        self.max_speed_mps = 0.0 if math.isinf(limit) else limit
        self.end_speed_mps = min(self.end_speed_mps, self.max_speed_mps)

    @property
    def remaining_m(self) -> float:
        return max(0.0, self.length_m - self.travelled_m)

    @property
    def at_end(self) -> bool:
        return self.travelled_m >= self.length_m - 1e-6

    def step(self, dt_s: float, vehicle_position_ned_m: Sequence[float]) -> None:
        """Advance the point by one control period."""
        if self.at_end:
            self.speed_mps = self.end_speed_mps if self.length_m > 0 else 0.0
            self.accel_along_mps2 = 0.0
            self.point = self.end
            return
        a = self.accel_mps2
        cap = min(self.max_speed_mps, math.sqrt(self.end_speed_mps**2 + 2.0 * a * self.remaining_m))
        if self.max_error_m > 0.0:
            # the vehicle's lag behind the point: cross-track error plus how far it trails (being ahead is fine)
            px, py, pz = self.point
            ex = float(vehicle_position_ned_m[0]) - px
            ey = float(vehicle_position_ned_m[1]) - py
            ez = float(vehicle_position_ned_m[2]) - pz
            ux, uy, uz = self.direction
            along = ex * ux + ey * uy + ez * uz
            cross2 = max(0.0, ex * ex + ey * ey + ez * ez - along * along)
            lag = math.sqrt(cross2 + min(0.0, along) ** 2)
            half = 0.5 * self.max_error_m
            cap *= min(1.0, max(0.0, 2.0 - lag / half))
        s = self.speed_mps
        s = max(0.0, min(s + a * dt_s, cap) if s < cap else max(s - a * dt_s, cap))
        self.accel_along_mps2 = (s - self.speed_mps) / dt_s if dt_s > 0 else 0.0
        self.speed_mps = s
        self.travelled_m = min(self.length_m, self.travelled_m + self.speed_mps * dt_s)
        ux, uy, uz = self.direction
        sx, sy, sz = self.start
        t = self.travelled_m
        self.point = (sx + ux * t, sy + uy * t, sz + uz * t)

    def write(self, sp: TrajectorySetpoint, yaw_rad: float) -> TrajectorySetpoint:
        """The point, its velocity and its acceleration as a position setpoint with feed-forward."""
        set3(sp.position_ned_m, *self.point)
        ux, uy, uz = self.direction
        s = self.speed_mps
        set3(sp.velocity_ned_mps, ux * s, uy * s, uz * s)
        acc = self.accel_along_mps2
        set3(sp.acceleration_ned_mps2, ux * acc, uy * acc, uz * acc)
        sp.yaw_rad = yaw_rad
        sp.yaw_rate_radps = math.nan
        return sp


def write_hold(sp: TrajectorySetpoint, position_ned_m: Sequence[float], yaw_rad: float) -> TrajectorySetpoint:
    """A plain position hold."""
    set3(sp.position_ned_m, float(position_ned_m[0]), float(position_ned_m[1]), float(position_ned_m[2]))
    set3(sp.velocity_ned_mps, math.nan, math.nan, math.nan)
    set3(sp.acceleration_ned_mps2, math.nan, math.nan, math.nan)
    sp.yaw_rad = yaw_rad
    sp.yaw_rate_radps = math.nan
    return sp


def rate_limited_yaw(current_rad: float, target_rad: float, max_rate_radps: float, dt_s: float) -> float:
    """Move ``current`` towards ``target`` by at most ``max_rate * dt`` (shortest way round)."""
    if not math.isfinite(target_rad):
        return current_rad
    if not math.isfinite(current_rad):
        return target_rad
    err = wrap_pi(target_rad - current_rad)
    step = max_rate_radps * dt_s
    if abs(err) <= step:
        return wrap_pi(target_rad)
    return wrap_pi(current_rad + math.copysign(step, err))
