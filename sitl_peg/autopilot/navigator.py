"""The automatic and manual flight modes besides Mission: Return (RTL), Goto (DO_REPOSITION in Hold), Orbit,
and Position / Altitude mode driven by a MAVLink joystick (MANUAL_CONTROL).

Pure logic in simulated time, used by :class:`~sitl_peg.autopilot.commander.Commander`; every class writes
into a reused :class:`TrajectorySetpoint` (no numpy arrays per step). Frames: local NED (m), yaw in rad.

Return (PX4's direct return to home, RTL_TYPE 0), in phases:

1. ``climb`` vertically to the return altitude: RTL_RETURN_ALT above home, or inside RTL_MIN_DIST of home the
   altitude of the RTL_CONE_ANG cone at the vehicle's distance (at least RTL_DESCEND_ALT); never lower than
   the current altitude;
2. ``return`` home at that altitude at MPC_XY_CRUISE (or a DO_CHANGE_SPEED), heading towards home;
3. ``descend`` to RTL_DESCEND_ALT above home (if higher) at MPC_Z_V_AUTO_DN;
4. ``loiter`` for RTL_LAND_DELAY seconds (-1: for ever, 0: not at all), facing home's heading;
5. ``land`` at home.

Orbit (MAV_CMD_DO_ORBIT): fly to the nearest point of the circle at the orbit altitude, then circle at the
commanded speed (positive radius clockwise seen from above; reached at :data:`ORBIT_SPEED_RAMP_MPS2`), the
speed limited to 10 m/s and to a centripetal acceleration of 2 m/s^2 (PX4's orbit limits), the yaw per
ORBIT_YAW_BEHAVIOUR.

Manual control: sticks x (forward), y (right), r (yaw right) in [-1, 1] and throttle z in [0, 1] (0.5 centre),
each with a deadzone of :data:`STICK_DEADZONE`. Position mode: sticks command horizontal velocity in the
heading frame (MPC_VEL_MANUAL, MPC_VEL_MAN_SIDE, MPC_VEL_MAN_BACK; MPC_ACC_HOR_MAX), throttle the climb rate
(MPC_Z_VEL_MAX_UP/DN), yaw stick the yaw rate (MPC_MAN_Y_MAX); centred sticks hold the position, altitude
and heading. Altitude mode: sticks command tilt (MPC_MAN_TILT_MAX) as horizontal acceleration, the rest as in
Position mode. On the ground the vehicle idles until the throttle passes :data:`TAKEOFF_THROTTLE`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl_peg.autopilot.mission import LandSetpointFn, NavContext, SpeedOverride
from sitl_peg.autopilot.params import ParamReader
from sitl_peg.autopilot.setpoints import TrajectorySetpoint
from sitl_peg.autopilot.trajectory import LineTracker, Vec3, rate_limited_yaw, set3, wrap_pi, write_hold
from sitl_peg.rotations import GRAVITY_MPS2

STICK_DEADZONE = 0.1  # fraction of full stick travel ignored around the centre
TAKEOFF_THROTTLE = 0.65  # throttle above which Position/Altitude mode lifts off the ground
ORBIT_MAX_SPEED_MPS = 10.0
ORBIT_MAX_CENTRIPETAL_MPS2 = 2.0
ORBIT_MIN_RADIUS_M = 1.0
ORBIT_DEFAULT_SPEED_MPS = 1.0
ON_CIRCLE_TOLERANCE_M = 1.0
ORBIT_HANDOFF_M = 0.5  # the approach ends this close to the circle's entry point
ORBIT_SPEED_RAMP_MPS2 = 1.0  # tangential acceleration from the approach's stop to the orbit speed
ARRIVED_M = 0.5


class _Auto:
    """Shared parameter access and the speeds of the automatic modes."""

    def __init__(self, params: ParamReader, speeds: SpeedOverride) -> None:
        self.params = params
        self.speeds = speeds  # shared with the mission (DO_CHANGE_SPEED applies to every automatic mode)
        self.tracker = LineTracker()
        self.sp = TrajectorySetpoint()

    def _p(self, name: str) -> float:
        return float(self.params.get(name))

    def cruise_mps(self, override_mps: float | None = None) -> float:
        s = override_mps if override_mps is not None else self.speeds.horizontal_mps
        return min(s, self._p("MPC_XY_VEL_MAX")) if s is not None else self._p("MPC_XY_CRUISE")

    def leg(self, start: Vec3, end: Vec3, speed_xy_mps: float | None = None, initial_speed_mps: float = 0.0) -> None:
        self.tracker.reset(
            start, end, speed_xy_mps=speed_xy_mps if speed_xy_mps is not None else self.cruise_mps(),
            speed_up_mps=self.speeds.climb_mps or self._p("MPC_Z_V_AUTO_UP"),
            speed_down_mps=self.speeds.descent_mps or self._p("MPC_Z_V_AUTO_DN"),
            accel_mps2=self._p("MPC_ACC_HOR"), initial_speed_mps=initial_speed_mps,
            max_error_m=self._p("MPC_XY_ERR_MAX"),
        )  # fmt: skip

    def yaw_rate_max(self) -> float:
        return math.radians(self._p("MPC_YAWRAUTO_MAX"))


# ------------------------------------------------------------------------------------------------- return
class ReturnToLaunch(_Auto):
    """PX4's Return mode in phases; see the module docstring."""

    PHASES = ("climb", "return", "descend", "loiter", "land")

    def __init__(self, params: ParamReader, speeds: SpeedOverride) -> None:
        super().__init__(params, speeds)
        self.phase = "climb"
        self.return_z_m = 0.0
        self._phase_since_s = 0.0
        self._yaw_sp = 0.0

    @property
    def landing(self) -> bool:
        return self.phase == "land"

    def return_height_m(self, dist_xy_m: float, height_m: float) -> float:
        """Return altitude above home for a vehicle ``dist_xy_m`` from home at ``height_m`` above it."""
        ret = self._p("RTL_RETURN_ALT")
        descend = self._p("RTL_DESCEND_ALT")
        cone = float(self.params.get("RTL_CONE_ANG"))
        if dist_xy_m <= self._p("RTL_MIN_DIST") and cone > 0:
            if cone >= 90:
                ret = min(ret, descend)
            else:
                ret = max(min(descend, ret), min(ret, dist_xy_m / math.tan(math.radians(cone))))
        return max(height_m, ret)

    def start(self, ctx: NavContext) -> None:
        p, h = ctx.position, ctx.home
        dist = math.hypot(p[0] - h[0], p[1] - h[1])
        height = h[2] - p[2]
        self.return_z_m = h[2] - self.return_height_m(dist, height)
        self._yaw_sp = ctx.yaw_rad
        self._set_phase("climb", ctx)
        self.leg(p, (p[0], p[1], self.return_z_m))

    def _set_phase(self, phase: str, ctx: NavContext) -> None:
        self.phase = phase
        self._phase_since_s = ctx.t_s

    def step(self, ctx: NavContext, home_yaw_rad: float, land: LandSetpointFn) -> TrajectorySetpoint | None:
        p, h, dt = ctx.position, ctx.home, ctx.dt_s
        if self.phase == "climb":
            self.tracker.step(dt, p)
            if self.tracker.at_end and p[2] <= self.return_z_m + 0.3:
                self._set_phase("return", ctx)
                self.leg(self.tracker.point, (h[0], h[1], self.return_z_m))
            else:
                return self.tracker.write(self.sp, self._yaw_sp)
        if self.phase == "return":
            self.tracker.step(dt, p)
            dn, de = h[0] - p[0], h[1] - p[1]
            dist = math.hypot(dn, de)
            goal = math.atan2(de, dn) if dist > max(2.0, self._p("RTL_MIN_DIST")) else home_yaw_rad
            self._yaw_sp = rate_limited_yaw(self._yaw_sp, goal, self.yaw_rate_max(), dt)
            if self.tracker.at_end and dist < ARRIVED_M:
                self._set_phase("descend", ctx)
                descend_z = h[2] - self._p("RTL_DESCEND_ALT")
                self.leg(self.tracker.point, (h[0], h[1], max(self.return_z_m, descend_z)))
            else:
                return self.tracker.write(self.sp, self._yaw_sp)
        if self.phase == "descend":
            self.tracker.step(dt, p)
            self._yaw_sp = rate_limited_yaw(self._yaw_sp, home_yaw_rad, self.yaw_rate_max(), dt)
            if self.tracker.at_end and abs(p[2] - self.tracker.end[2]) < 0.3:
                self._set_phase("loiter", ctx)
            else:
                return self.tracker.write(self.sp, self._yaw_sp)
        if self.phase == "loiter":
            delay = self._p("RTL_LAND_DELAY")
            if delay < 0 or ctx.t_s - self._phase_since_s < delay:
                self._yaw_sp = rate_limited_yaw(self._yaw_sp, home_yaw_rad, self.yaw_rate_max(), dt)
                return write_hold(self.sp, self.tracker.end, self._yaw_sp)
            self._set_phase("land", ctx)
        if not ctx.in_air:
            return None
        return land(h[0], h[1])


# ------------------------------------------------------------------------------------------------- goto
class Reposition(_Auto):
    """Hold mode's target: fly to a point (DO_REPOSITION, takeoff to a position) then hold it."""

    def __init__(self, params: ParamReader, speeds: SpeedOverride) -> None:
        super().__init__(params, speeds)
        self.active = False
        self.target: Vec3 = (0.0, 0.0, 0.0)
        self.yaw_rad = math.nan
        self.speed_mps: float | None = None
        self._yaw_sp = 0.0
        self._yaw_goal = math.nan

    def start(self, ctx: NavContext, target: Vec3, yaw_rad: float, speed_mps: float | None, from_point: Vec3 | None = None) -> None:
        self.active = True
        self.target = target
        self.yaw_rad = yaw_rad
        self.speed_mps = speed_mps if speed_mps is not None and speed_mps > 0 else None
        self._yaw_sp = ctx.yaw_rad
        start = from_point if from_point is not None else ctx.position
        self.leg(start, target, self.cruise_mps(self.speed_mps))

    def stop(self) -> None:
        self.active = False

    def settled(self) -> bool:
        """The point is at the target and the heading at its goal (nothing left to move)."""
        return self.tracker.at_end and self.tracker.speed_mps == 0.0 and self._yaw_goal == self._yaw_sp

    def step(self, ctx: NavContext) -> TrajectorySetpoint:
        p, dt = ctx.position, ctx.dt_s
        self.tracker.step(dt, p)
        if math.isfinite(self.yaw_rad):
            goal = self.yaw_rad
        else:
            dn, de = self.target[0] - p[0], self.target[1] - p[1]
            goal = math.atan2(de, dn) if math.hypot(dn, de) > 2.0 and not self.tracker.at_end else self._yaw_sp
        self._yaw_goal = wrap_pi(goal)
        self._yaw_sp = rate_limited_yaw(self._yaw_sp, goal, self.yaw_rate_max(), dt)
        return self.tracker.write(self.sp, self._yaw_sp)


# ------------------------------------------------------------------------------------------------- orbit
@dataclass
class OrbitRequest:
    centre_ne_m: tuple[float, float]
    radius_m: float  # positive clockwise seen from above
    speed_mps: float
    yaw_behaviour: int
    z_ned_m: float


class Orbit(_Auto):
    """Orbit mode; see the module docstring."""

    def __init__(self, params: ParamReader, speeds: SpeedOverride) -> None:
        super().__init__(params, speeds)
        self.req = OrbitRequest((0.0, 0.0), 5.0, ORBIT_DEFAULT_SPEED_MPS, 0, 0.0)
        self.phase = "approach"
        self.angle_rad = 0.0
        self.speed_mps = 0.0  # current tangential speed (ramps up to the commanded one)
        self._initial_yaw = 0.0
        self._yaw_sp = 0.0

    def limited_speed_mps(self) -> float:
        r = abs(self.req.radius_m)
        return min(abs(self.req.speed_mps), ORBIT_MAX_SPEED_MPS, math.sqrt(ORBIT_MAX_CENTRIPETAL_MPS2 * r), self._p("MPC_XY_VEL_MAX"))

    def start(self, ctx: NavContext, req: OrbitRequest) -> None:
        """Begin (or change) an orbit; an orbit already flown keeps its phase and angle."""
        changing = self.phase == "circle" and req.centre_ne_m == self.req.centre_ne_m and abs(req.radius_m) == abs(self.req.radius_m)
        self.req = req
        p = ctx.position
        self.angle_rad = math.atan2(p[1] - req.centre_ne_m[1], p[0] - req.centre_ne_m[0])
        self._initial_yaw = ctx.yaw_rad
        self._yaw_sp = ctx.yaw_rad
        if changing:
            return
        self.speed_mps = 0.0
        r = abs(req.radius_m)
        dist = math.hypot(p[0] - req.centre_ne_m[0], p[1] - req.centre_ne_m[1])
        if abs(dist - r) <= ON_CIRCLE_TOLERANCE_M and abs(p[2] - req.z_ned_m) <= ON_CIRCLE_TOLERANCE_M:
            self.phase = "circle"
            return
        c = math.cos(self.angle_rad) if dist > 1e-3 else 1.0
        s = math.sin(self.angle_rad) if dist > 1e-3 else 0.0
        entry = (req.centre_ne_m[0] + r * c, req.centre_ne_m[1] + r * s, req.z_ned_m)
        self.phase = "approach"
        self.leg(p, entry)

    def _yaw_goal(self, ctx: NavContext, direction: float) -> float:
        b = self.req.yaw_behaviour
        if b == 1:
            return self._initial_yaw
        if b == 2:
            return math.nan
        if b == 3:
            return wrap_pi(self.angle_rad + direction * math.pi / 2.0)
        return wrap_pi(self.angle_rad + math.pi)  # 0 (and 4, RC-controlled): front to the centre

    def step(self, ctx: NavContext) -> TrajectorySetpoint:
        dt = ctx.dt_s
        req = self.req
        direction = 1.0 if req.radius_m >= 0 else -1.0
        if self.phase == "approach":
            self.tracker.step(dt, ctx.position)
            p = ctx.position
            self.angle_rad = math.atan2(p[1] - req.centre_ne_m[1], p[0] - req.centre_ne_m[0])
            goal = self._yaw_goal(ctx, direction)
            self._yaw_sp = rate_limited_yaw(self._yaw_sp, goal, self.yaw_rate_max(), dt) if math.isfinite(goal) else ctx.yaw_rad
            if self.tracker.at_end and math.dist(self.tracker.end, ctx.position) < ORBIT_HANDOFF_M:
                self.phase = "circle"
                self.angle_rad = math.atan2(self.tracker.end[1] - req.centre_ne_m[1], self.tracker.end[0] - req.centre_ne_m[0])
            else:
                return self.tracker.write(self.sp, self._yaw_sp)
        r = abs(req.radius_m)
        v_goal = self.limited_speed_mps()
        a = min(ORBIT_SPEED_RAMP_MPS2, self._p("MPC_ACC_HOR"))
        v0 = self.speed_mps
        self.speed_mps = min(v_goal, v0 + a * dt) if v0 < v_goal else max(v_goal, v0 - a * dt)
        v = self.speed_mps
        a_t = (v - v0) / dt if dt > 0 else 0.0  # tangential acceleration of the ramp
        self.angle_rad = wrap_pi(self.angle_rad + direction * v / r * dt)
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        cn, ce = req.centre_ne_m
        sp = self.sp
        set3(sp.position_ned_m, cn + r * c, ce + r * s, req.z_ned_m)
        set3(sp.velocity_ned_mps, -direction * v * s, direction * v * c, 0.0)
        a_c = v * v / r
        set3(sp.acceleration_ned_mps2, -a_c * c - direction * a_t * s, -a_c * s + direction * a_t * c, math.nan)
        goal = self._yaw_goal(ctx, direction)
        if math.isfinite(goal):
            self._yaw_sp = rate_limited_yaw(self._yaw_sp, goal, self.yaw_rate_max(), dt)
            sp.yaw_rad = self._yaw_sp
        else:
            sp.yaw_rad = math.nan
        sp.yaw_rate_radps = math.nan
        return sp


# ------------------------------------------------------------------------------------------------- manual
def _deadzone(v: float) -> float:
    """Stick value with the centre deadzone removed and the rest rescaled to the full range."""
    if abs(v) <= STICK_DEADZONE:
        return 0.0
    return math.copysign((abs(v) - STICK_DEADZONE) / (1.0 - STICK_DEADZONE), v)


@dataclass
class Sticks:
    x: float = 0.0  # forward (pitch), [-1, 1]
    y: float = 0.0  # right (roll), [-1, 1]
    z: float = 0.5  # throttle, [0, 1], 0.5 centre
    r: float = 0.0  # yaw right, [-1, 1]
    time_s: float = -math.inf


class ManualControl:
    """Position and Altitude mode from MANUAL_CONTROL sticks; see the module docstring."""

    def __init__(self, params: ParamReader) -> None:
        self.params = params
        self.sticks = Sticks()
        self.seen = False
        self.sp = TrajectorySetpoint()
        self._vel_sp = [0.0, 0.0]
        self._hold_xy: tuple[float, float] | None = None
        self._hold_z: float | None = None
        self._yaw_hold: float | None = None

    def _p(self, name: str) -> float:
        return float(self.params.get(name))

    def input(self, x: float, y: float, z: float, r: float, t_s: float) -> None:
        s = self.sticks
        s.x, s.y, s.z, s.r = max(-1.0, min(1.0, x)), max(-1.0, min(1.0, y)), max(0.0, min(1.0, z)), max(-1.0, min(1.0, r))
        s.time_s = t_s
        self.seen = True

    def fresh(self, t_s: float) -> bool:
        return self.seen and t_s - self.sticks.time_s <= self._p("COM_RC_LOSS_T")

    def reset(self) -> None:
        """Entering a manual mode: start from the current motion, lock what the sticks leave centred."""
        self._vel_sp = [0.0, 0.0]
        self._hold_xy = None
        self._hold_z = None
        self._yaw_hold = None

    def wants_takeoff(self) -> bool:
        return self.sticks.z > TAKEOFF_THROTTLE

    def _vertical(self, ctx: NavContext) -> tuple[float, float]:
        """(position z or NaN, velocity z or NaN) from the throttle."""
        u = _deadzone((self.sticks.z - 0.5) * 2.0)
        if u == 0.0:
            if self._hold_z is None:
                self._hold_z = ctx.position[2]
            return self._hold_z, math.nan
        self._hold_z = None
        return math.nan, (-u * self._p("MPC_Z_VEL_MAX_UP") if u > 0 else -u * self._p("MPC_Z_VEL_MAX_DN"))

    def _yaw(self, ctx: NavContext) -> tuple[float, float]:
        """(yaw or NaN, yaw rate or NaN) from the yaw stick."""
        r = _deadzone(self.sticks.r)
        if r == 0.0:
            if self._yaw_hold is None:
                self._yaw_hold = ctx.yaw_rad
            return self._yaw_hold, math.nan
        self._yaw_hold = None
        return math.nan, r * math.radians(self._p("MPC_MAN_Y_MAX"))

    def position_mode(self, ctx: NavContext) -> TrajectorySetpoint:
        fwd, right = _deadzone(self.sticks.x), _deadzone(self.sticks.y)
        v_man = self._p("MPC_VEL_MANUAL")
        side = self._p("MPC_VEL_MAN_SIDE")
        back = self._p("MPC_VEL_MAN_BACK")
        v_fwd = fwd * (back if fwd < 0 and 0 <= back < v_man else v_man)
        v_right = right * (side if 0 <= side < v_man else v_man)
        c, s = math.cos(ctx.yaw_rad), math.sin(ctx.yaw_rad)
        goal_n, goal_e = c * v_fwd - s * v_right, s * v_fwd + c * v_right
        # acceleration-limited change of the velocity setpoint
        dv_n, dv_e = goal_n - self._vel_sp[0], goal_e - self._vel_sp[1]
        dv = math.hypot(dv_n, dv_e)
        step = self._p("MPC_ACC_HOR_MAX") * ctx.dt_s
        if dv > step:
            dv_n, dv_e = dv_n / dv * step, dv_e / dv * step
        self._vel_sp = [self._vel_sp[0] + dv_n, self._vel_sp[1] + dv_e]
        sp = self.sp
        z_pos, z_vel = self._vertical(ctx)
        if fwd == 0.0 and right == 0.0 and math.hypot(*self._vel_sp) < 0.05:
            if self._hold_xy is None:
                self._hold_xy = (ctx.position[0], ctx.position[1])
            self._vel_sp = [0.0, 0.0]
            set3(sp.position_ned_m, self._hold_xy[0], self._hold_xy[1], z_pos)
            set3(sp.velocity_ned_mps, math.nan, math.nan, z_vel)
        else:
            self._hold_xy = None
            set3(sp.position_ned_m, math.nan, math.nan, z_pos)
            set3(sp.velocity_ned_mps, self._vel_sp[0], self._vel_sp[1], z_vel)
        set3(sp.acceleration_ned_mps2, math.nan, math.nan, math.nan)
        sp.yaw_rad, sp.yaw_rate_radps = self._yaw(ctx)
        return sp

    def altitude_mode(self, ctx: NavContext) -> TrajectorySetpoint:
        tilt_max = math.radians(self._p("MPC_MAN_TILT_MAX"))
        a_fwd = GRAVITY_MPS2 * math.tan(_deadzone(self.sticks.x) * tilt_max)
        a_right = GRAVITY_MPS2 * math.tan(_deadzone(self.sticks.y) * tilt_max)
        c, s = math.cos(ctx.yaw_rad), math.sin(ctx.yaw_rad)
        sp = self.sp
        z_pos, z_vel = self._vertical(ctx)
        set3(sp.position_ned_m, math.nan, math.nan, z_pos)
        set3(sp.velocity_ned_mps, math.nan, math.nan, z_vel)
        set3(sp.acceleration_ned_mps2, c * a_fwd - s * a_right, s * a_fwd + c * a_right, math.nan)
        sp.yaw_rad, sp.yaw_rate_radps = self._yaw(ctx)
        self._hold_xy = None
        return sp
