"""Mission mode (PX4 AUTO.MISSION): the uploaded mission, its checks, and the executor the commander runs.

Pure logic in simulated time; the MAVLink mission protocol (:mod:`sitl_peg.link.mission_protocol`) converts
uploaded MISSION_ITEM_INTs into :class:`NavItem` (positions in the local NED frame) and reports
:attr:`MissionRunner.current_seq`, :attr:`MissionRunner.state` and the reached items as MISSION_CURRENT and
MISSION_ITEM_REACHED.

Items flown (PX4 multicopter semantics):

* NAV_WAYPOINT (16): fly there; reached when horizontally within the acceptance radius (param2, or
  NAV_ACC_RAD when 0) and vertically within NAV_MC_ALT_RAD; then the heading param4 (degrees, NaN: heading
  per MPC_YAW_MODE) must be within MIS_YAW_ERR (accepted at once when MIS_YAW_TMT > 0, as PX4 does for
  headings that are not forced); then hold param1 seconds. Consecutive waypoints without hold are flown
  through: the setpoint keeps a corner speed set by the turn angle.
* NAV_TAKEOFF (22): climb vertically at MPC_TKO_SPEED to the item altitude (reached within NAV_MC_ALT_RAD,
  or half the takeoff height if that is smaller), then fly to the item's latitude/longitude if it has one.
  A mission started on the ground whose current item is not a takeoff first climbs to the larger of
  MIS_TAKEOFF_ALT and the item's height.
* NAV_LAND (21): fly to the item's position (if given) at the current altitude, descend at the landing
  speed; reached on touchdown (the commander then auto-disarms after COM_DISARM_LAND).
* NAV_RETURN_TO_LAUNCH (20): reached at once; the commander switches to Return mode.
* NAV_LOITER_UNLIM (17): fly there and hold (reported reached on arrival, never left).
* NAV_LOITER_TIME (19): fly there, hold param1 seconds.  NAV_LOITER_TO_ALT (31): flown as a waypoint.
* NAV_DELAY (93): hold the current position param1 seconds.
* DO_CHANGE_SPEED (178): param1 speed type (0 airspeed and 1 ground speed set the horizontal speed, 2 climb,
  3 descent), param2 m/s (-1 no change, -2 default); applies from the next leg, until the mission restarts.
* DO_JUMP (177): jump to item param1, param2 times (-1: for ever).
* Payload and camera DO_/IMAGE_/VIDEO_/gimbal items are accepted and skipped (the vehicle carries no payload).

A mission finishes (state COMPLETE) after its last item; the vehicle then holds the last position in the air
(PX4 loiters there in Mission mode). Starting a finished mission again restarts it at item 0.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from sitl_peg.autopilot.params import ParamReader
from sitl_peg.autopilot.setpoints import TrajectorySetpoint
from sitl_peg.autopilot.trajectory import LineTracker, Vec3, rate_limited_yaw, wrap_pi, write_hold

# MAV_CMD values used in missions
NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TURNS, NAV_LOITER_TIME = 16, 17, 18, 19
NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF, NAV_LOITER_TO_ALT, NAV_DELAY = 20, 21, 22, 31, 93
DO_JUMP, DO_CHANGE_SPEED = 177, 178

#: commands this executor flies (positional ones carry a position, the others act on the mission)
POSITION_COMMANDS = frozenset({NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF, NAV_LOITER_TO_ALT})
FLOWN_COMMANDS = POSITION_COMMANDS | {NAV_RETURN_TO_LAUNCH, NAV_DELAY, DO_JUMP, DO_CHANGE_SPEED}
#: accepted and skipped: payload, camera, gimbal, ROI and marker items (no payload is simulated)
SKIPPED_COMMANDS = frozenset({
    179,  # DO_SET_HOME
    181, 182, 183, 184,  # DO_SET_RELAY, DO_REPEAT_RELAY, DO_SET_SERVO, DO_REPEAT_SERVO
    189,  # DO_LAND_START (marker)
    195, 196, 197, 201,  # DO_SET_ROI_LOCATION, _WPNEXT_OFFSET, _NONE, DO_SET_ROI
    203, 204, 205, 206,  # DO_DIGICAM_CONTROL, DO_MOUNT_CONFIGURE, DO_MOUNT_CONTROL, DO_SET_CAM_TRIGG_DIST
    211, 214,  # DO_GRIPPER, DO_SET_CAM_TRIGG_INTERVAL
    530, 531,  # SET_CAMERA_MODE, SET_CAMERA_ZOOM
    1000, 1001,  # DO_GIMBAL_MANAGER_PITCHYAW, _CONFIGURE
    2000, 2001, 2003, 2004, 2500, 2501,  # IMAGE_START/STOP_CAPTURE, DO_TRIGGER_CONTROL, VIDEO_START/STOP
    3000,  # DO_VTOL_TRANSITION (not a VTOL)
})  # fmt: skip
SUPPORTED_COMMANDS = FLOWN_COMMANDS | SKIPPED_COMMANDS

# MAV_MISSION_RESULT
MISSION_ACCEPTED, MISSION_ERROR, MISSION_UNSUPPORTED_FRAME, MISSION_UNSUPPORTED = 0, 1, 2, 3
MISSION_NO_SPACE, MISSION_INVALID, MISSION_INVALID_PARAM1, MISSION_INVALID_PARAM2 = 4, 5, 6, 7
MISSION_INVALID_PARAM4, MISSION_INVALID_PARAM5_X, MISSION_INVALID_PARAM6_Y, MISSION_INVALID_PARAM7 = 9, 10, 11, 12
MISSION_INVALID_SEQUENCE, MISSION_DENIED = 13, 14

MAX_MISSION_ITEMS = 2000
TAKEOFF_ACCEL_MPS2 = 1.0  # same ramp as the Takeoff mode's
YAW_TOWARDS_MIN_DIST_M = 2.0  # closer than this to the target, heading-towards-waypoint is frozen
CORNER_SPEED_ACCEL_FRACTION = 0.5


class MissionState(enum.IntEnum):
    """MISSION_STATE of MISSION_CURRENT."""

    UNKNOWN = 0
    NO_MISSION = 1
    NOT_STARTED = 2
    ACTIVE = 3
    PAUSED = 4
    COMPLETE = 5


class AltRef(enum.Enum):
    LOCAL = "local"  # z_ned_m given
    HOME = "home"  # height above home given


@dataclass(frozen=True)
class NavItem:
    """One mission item in the local frame. NaN north/east: the current position; NaN altitude: the current one."""

    seq: int
    command: int
    north_m: float = math.nan
    east_m: float = math.nan
    alt_ref: AltRef = AltRef.HOME
    alt_value_m: float = math.nan  # z_ned_m (LOCAL) or height above home (HOME)
    param1: float = math.nan
    param2: float = math.nan
    param3: float = math.nan
    param4: float = math.nan
    autocontinue: bool = True

    @property
    def has_position(self) -> bool:
        return math.isfinite(self.north_m) and math.isfinite(self.east_m)

    def z_ned(self, home_z_m: float, current_z_m: float) -> float:
        if not math.isfinite(self.alt_value_m):
            return current_z_m
        if self.alt_ref is AltRef.LOCAL:
            return self.alt_value_m
        return home_z_m - self.alt_value_m


class MissionCheckError(ValueError):
    """A mission this vehicle refuses; ``result`` is the MAV_MISSION_RESULT to answer with."""

    def __init__(self, message: str, result: int) -> None:
        super().__init__(message)
        self.result = result


def check_mission(items: Sequence[NavItem]) -> None:
    """Raise :class:`MissionCheckError` for a mission that cannot be flown (unsupported command, bad jump, ...)."""
    if len(items) > MAX_MISSION_ITEMS:
        raise MissionCheckError(f"mission of {len(items)} items exceeds {MAX_MISSION_ITEMS}", MISSION_NO_SPACE)
    for it in items:
        if it.command not in SUPPORTED_COMMANDS:
            raise MissionCheckError(f"item {it.seq}: command {it.command} is not supported", MISSION_UNSUPPORTED)
        if it.command == DO_JUMP:
            target = it.param1
            if not (math.isfinite(target) and target == int(target) and 0 <= target < len(items)) or int(target) == it.seq:
                raise MissionCheckError(f"item {it.seq}: DO_JUMP target {target} is not another item", MISSION_INVALID_PARAM1)
            if not (math.isfinite(it.param2) and it.param2 == int(it.param2) and it.param2 >= -1):
                raise MissionCheckError(f"item {it.seq}: DO_JUMP repeat count {it.param2} invalid", MISSION_INVALID_PARAM2)
        if it.command in (NAV_LOITER_TIME, NAV_DELAY) and not (math.isfinite(it.param1) and it.param1 >= 0):
            raise MissionCheckError(f"item {it.seq}: time param1={it.param1} must be >= 0", MISSION_INVALID_PARAM1)
        if it.command in (NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_LOITER_TO_ALT) and not it.has_position:
            raise MissionCheckError(f"item {it.seq}: command {it.command} needs a position", MISSION_INVALID_PARAM5_X)
        if it.command == NAV_WAYPOINT and math.isfinite(it.param1) and it.param1 < 0:
            raise MissionCheckError(f"item {it.seq}: hold time param1={it.param1} must be >= 0", MISSION_INVALID_PARAM1)


@dataclass
class NavContext:
    """What the commander tells the mission each step (NED m, m/s, rad, sim s)."""

    t_s: float = 0.0
    dt_s: float = 0.004
    position: Vec3 = (0.0, 0.0, 0.0)
    velocity: Vec3 = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    in_air: bool = False
    home: Vec3 = (0.0, 0.0, 0.0)


@dataclass
class _ItemProgress:
    phase: str = "start"  # start, climb, approach, yaw, hold, descend, done
    target: Vec3 = (math.nan, math.nan, math.nan)  # resolved when the item starts
    reached_at_s: float = math.nan
    reported: bool = False


@dataclass
class SpeedOverride:
    """Speeds set by DO_CHANGE_SPEED (None: the parameter's)."""

    horizontal_mps: float | None = None
    climb_mps: float | None = None
    descent_mps: float | None = None

    def reset(self) -> None:
        self.horizontal_mps = self.climb_mps = self.descent_mps = None

    def apply(self, speed_type: float, speed_mps: float, max_horizontal_mps: float) -> bool:
        """Apply one DO_CHANGE_SPEED; False if the speed type is unknown."""
        if not math.isfinite(speed_type) or int(speed_type) not in (0, 1, 2, 3):
            return False
        if not math.isfinite(speed_mps) or speed_mps == -1.0:
            return True  # no change
        value: float | None = None if speed_mps <= -2.0 or speed_mps <= 0.0 else float(speed_mps)
        kind = int(speed_type)
        if kind in (0, 1):
            self.horizontal_mps = None if value is None else min(value, max_horizontal_mps)
        elif kind == 2:
            self.climb_mps = value
        else:
            self.descent_mps = value
        return True


LandSetpointFn = Callable[[float, float], TrajectorySetpoint]


class MissionRunner:
    """Executes the uploaded mission; the commander calls :meth:`step` each physics step in MISSION mode."""

    def __init__(self, params: ParamReader) -> None:
        self.params = params
        self.items: list[NavItem] = []
        self.current_seq = 0
        self.state = MissionState.NO_MISSION
        self.speeds = SpeedOverride()
        self.landing = False  # the current item is descending to land (the land detector needs to know)
        self.request_rtl = False  # set when a NAV_RETURN_TO_LAUNCH item is reached
        self.mission_id = 0  # changes with every upload
        self._reached: list[int] = []
        self._events: list[tuple[str, str]] = []  # (severity name, text)
        self._pr = _ItemProgress()
        self._jump_counts: dict[int, int] = {}
        self._tracker = LineTracker()
        self._tracker_live = False  # the tracker's point is the current setpoint (legs start from it)
        self._hold_point: Vec3 | None = None
        self._yaw_sp = math.nan
        self._sp = TrajectorySetpoint()

    # ------------------------------------------------------------------------------------ mission
    @property
    def valid(self) -> bool:
        return bool(self.items)

    @property
    def finished(self) -> bool:
        return self.state == MissionState.COMPLETE

    def load(self, items: Sequence[NavItem], current: int = 0) -> None:
        """A new mission (already checked): not started, at item ``current``."""
        self.items = list(items)
        self.mission_id = (self.mission_id + 1) & 0xFFFFFFFF
        self.state = MissionState.NOT_STARTED if self.items else MissionState.NO_MISSION
        self.current_seq = current if 0 <= current < len(self.items) else 0
        self.speeds.reset()
        self._restart_item(reset_jumps=True)

    def clear(self) -> None:
        self.load([])

    def set_current(self, seq: int) -> bool:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT: continue from item ``seq``."""
        if not 0 <= seq < len(self.items):
            return False
        self.current_seq = seq
        self._restart_item(reset_jumps=True)
        if self.state == MissionState.COMPLETE:
            self.state = MissionState.PAUSED
        return True

    def begin(self, ctx: NavContext) -> None:
        """Mission mode entered: start, resume, or restart a finished mission."""
        if not self.items:
            return
        if self.state == MissionState.COMPLETE:
            self.current_seq = 0
            self.speeds.reset()
            self._restart_item(reset_jumps=True)
        else:
            self._restart_item(reset_jumps=False)
        if self.state in (MissionState.NOT_STARTED, MissionState.COMPLETE):
            self._warn_first_waypoint(ctx)
        self._yaw_sp = ctx.yaw_rad
        self.state = MissionState.ACTIVE

    def pause(self) -> None:
        """Mission mode left (Hold, another mode, a failsafe)."""
        if self.state == MissionState.ACTIVE:
            self.state = MissionState.PAUSED
        self.landing = False

    def drain_reached(self) -> list[int]:
        out, self._reached = self._reached, []
        return out

    def drain_events(self) -> list[tuple[str, str]]:
        out, self._events = self._events, []
        return out

    def _restart_item(self, reset_jumps: bool) -> None:
        self._pr = _ItemProgress()
        self._tracker_live = False
        self._hold_point = None
        self.landing = False
        self.request_rtl = False
        if reset_jumps:
            self._jump_counts.clear()

    def _warn_first_waypoint(self, ctx: NavContext) -> None:
        limit = float(self.params.get("MIS_DIST_1WP"))
        first = next((it for it in self.items if it.has_position and it.command != NAV_TAKEOFF), None)
        if limit > 0 and first is not None:
            d = math.hypot(first.north_m - ctx.home[0], first.east_m - ctx.home[1])
            if d > limit:
                self._events.append(("WARNING", f"First waypoint too far: {d:.0f} m, MIS_DIST_1WP {limit:.0f} m"))

    # ------------------------------------------------------------------------------------ speeds
    def _p(self, name: str) -> float:
        return float(self.params.get(name))

    def cruise_speed_mps(self) -> float:
        s = self.speeds.horizontal_mps
        return min(s, self._p("MPC_XY_VEL_MAX")) if s is not None else self._p("MPC_XY_CRUISE")

    def _climb_mps(self) -> float:
        return self.speeds.climb_mps or self._p("MPC_Z_V_AUTO_UP")

    def _descent_mps(self) -> float:
        return self.speeds.descent_mps or self._p("MPC_Z_V_AUTO_DN")

    def retime_leg(self) -> None:
        """A speed change while a leg is flown applies to that leg at once."""
        if self._tracker_live and self._pr.phase == "approach":
            self._tracker.retime(self.cruise_speed_mps(), self._climb_mps(), self._descent_mps())

    # --------------------------------------------------------------------------------- execution
    def step(self, ctx: NavContext, land_setpoint: LandSetpointFn) -> TrajectorySetpoint | None:
        """The setpoint for this step (None: motors idle on the ground)."""
        if self.state != MissionState.ACTIVE or not self.items:
            return self._hold(ctx)
        for _ in range(2 * len(self.items) + 2):  # items without motion finish within the step
            item = self.items[self.current_seq]
            sp = self._run_item(item, ctx, land_setpoint)
            if self._pr.phase != "done":
                return sp
            if self.state != MissionState.ACTIVE:  # RTL item, or autocontinue off
                return self._hold(ctx)
            if not self._advance():
                return self._hold(ctx)
        return self._hold(ctx)  # a loop of DO_JUMPs without a position item

    def _hold(self, ctx: NavContext) -> TrajectorySetpoint | None:
        """Hold: the leg being flown is finished (PX4 loiters at the last waypoint), else the vehicle's position."""
        if not ctx.in_air:
            self._hold_point = None
            return None
        if not math.isfinite(self._yaw_sp):
            self._yaw_sp = ctx.yaw_rad
        if self._tracker_live:
            self._tracker.end_speed_mps = 0.0
            self._tracker.step(ctx.dt_s, ctx.position)
            return self._tracker.write(self._sp, self._yaw_sp)
        if self._hold_point is None:
            self._hold_point = ctx.position
        return write_hold(self._sp, self._hold_point, self._yaw_sp)

    def _mark_reached(self) -> None:
        if not self._pr.reported:
            self._pr.reported = True
            self._reached.append(self.items[self.current_seq].seq)

    def _done(self) -> None:
        self._mark_reached()
        self._pr.phase = "done"

    def _advance(self) -> bool:
        """Move past the current item, resolving DO_JUMPs; False when the mission is complete."""
        nxt = self.current_seq + 1
        for _ in range(len(self.items) + 1):
            if nxt >= len(self.items):
                break
            it = self.items[nxt]
            if it.command != DO_JUMP:
                self.current_seq = nxt
                self._pr = _ItemProgress()
                self._hold_point = None
                return True
            count = self._jump_counts.get(it.seq, 0)
            repeat = int(it.param2)
            self._reached.append(it.seq)
            if repeat == -1 or count < repeat:
                self._jump_counts[it.seq] = count + 1
                nxt = int(it.param1)
            else:
                nxt += 1
        self.state = MissionState.COMPLETE
        self.landing = False
        self._hold_point = None
        self._events.append(("INFO", "Mission finished"))
        return False

    def _run_item(self, item: NavItem, ctx: NavContext, land_setpoint: LandSetpointFn) -> TrajectorySetpoint | None:
        cmd = item.command
        if cmd in SKIPPED_COMMANDS:
            self._done()
            return None
        if cmd == DO_CHANGE_SPEED:
            self.speeds.apply(item.param1, item.param2, self._p("MPC_XY_VEL_MAX"))
            self._done()
            return None
        if cmd == DO_JUMP:  # current at a jump (mission start or set_current): resolve it from the item before
            self.current_seq -= 1
            self._pr = _ItemProgress(phase="done", reported=True)
            return None  # _advance from the item before resolves the jump (from -1 for a jump at item 0)
        if cmd == NAV_RETURN_TO_LAUNCH:
            self._done()
            self.request_rtl = True
            self.state = MissionState.COMPLETE
            return None
        if cmd == NAV_DELAY:
            return self._run_delay(item, ctx)
        return self._run_position_item(item, ctx, land_setpoint)

    def _run_delay(self, item: NavItem, ctx: NavContext) -> TrajectorySetpoint | None:
        pr = self._pr
        if pr.phase == "start":
            pr.phase = "hold"
            pr.reached_at_s = ctx.t_s
        if ctx.t_s - pr.reached_at_s + 1e-9 >= item.param1:
            self._done()
            return None
        return self._hold(ctx)

    # ---- positional items -------------------------------------------------------------------
    def _resolve_target(self, item: NavItem, ctx: NavContext) -> Vec3:
        n = item.north_m if math.isfinite(item.north_m) else ctx.position[0]
        e = item.east_m if math.isfinite(item.east_m) else ctx.position[1]
        z = ctx.position[2] if item.command == NAV_LAND else item.z_ned(ctx.home[2], ctx.position[2])
        return (n, e, z)

    def _acceptance_radius_m(self, item: NavItem) -> float:
        if item.command == NAV_WAYPOINT and math.isfinite(item.param2) and item.param2 > 1e-6:
            return float(item.param2)
        return self._p("NAV_ACC_RAD")

    def _corner_speed_mps(self, item: NavItem, start: Vec3, target: Vec3, ctx: NavContext) -> float:
        """Speed kept through a fly-through waypoint: cruise scaled by the cosine of the turn (0 at 90 degrees or
        more), limited so the turn fits in the acceptance radius."""
        if item.command != NAV_WAYPOINT or (math.isfinite(item.param1) and item.param1 > 0) or not item.autocontinue:
            return 0.0
        nxt = None
        for it in self.items[self.current_seq + 1 :]:
            if it.command in (DO_CHANGE_SPEED,) or it.command in SKIPPED_COMMANDS:
                continue
            nxt = it
            break
        if nxt is None or nxt.command != NAV_WAYPOINT or not nxt.has_position:
            return 0.0
        nt = self._resolve_target(nxt, ctx)
        a = (target[0] - start[0], target[1] - start[1])
        b = (nt[0] - target[0], nt[1] - target[1])
        na, nb = math.hypot(*a), math.hypot(*b)
        if na < 1e-3 or nb < 1e-3:
            return 0.0
        cos_turn = (a[0] * b[0] + a[1] * b[1]) / (na * nb)
        by_radius = math.sqrt(CORNER_SPEED_ACCEL_FRACTION * self._p("MPC_ACC_HOR") * self._acceptance_radius_m(item))
        return max(0.0, cos_turn) * min(self.cruise_speed_mps(), by_radius)

    def _heading_target(self, item: NavItem, target: Vec3, ctx: NavContext) -> float:
        yaw_item = item.param4 if item.command in (NAV_WAYPOINT, NAV_LOITER_TIME, NAV_TAKEOFF, NAV_LAND) else math.nan
        if math.isfinite(yaw_item):
            return wrap_pi(math.radians(yaw_item))
        mode = int(self.params.get("MPC_YAW_MODE"))
        p, h = ctx.position, ctx.home
        dn, de = target[0] - p[0], target[1] - p[1]
        hn, he = h[0] - p[0], h[1] - p[1]
        if mode in (0, 4) and math.hypot(dn, de) > YAW_TOWARDS_MIN_DIST_M:
            return math.atan2(de, dn)
        if mode == 1 and math.hypot(hn, he) > YAW_TOWARDS_MIN_DIST_M:
            return math.atan2(he, hn)
        if mode == 2 and math.hypot(hn, he) > YAW_TOWARDS_MIN_DIST_M:
            return math.atan2(-he, -hn)
        if mode == 3 and math.hypot(ctx.velocity[0], ctx.velocity[1]) > 0.5:
            return math.atan2(ctx.velocity[1], ctx.velocity[0])
        return self._yaw_sp

    def _start_leg(self, start: Vec3, target: Vec3, initial_speed: float, end_speed: float) -> None:
        self._tracker.reset(
            start, target, speed_xy_mps=self.cruise_speed_mps(), speed_up_mps=self._climb_mps(),
            speed_down_mps=self._descent_mps(), accel_mps2=self._p("MPC_ACC_HOR"), end_speed_mps=end_speed,
            initial_speed_mps=initial_speed, max_error_m=self._p("MPC_XY_ERR_MAX"),
        )  # fmt: skip
        self._tracker_live = True

    def _start_climb(self, ctx: NavContext, target_z: float) -> None:
        p = ctx.position
        self._tracker.reset(
            p, (p[0], p[1], min(target_z, p[2])), speed_xy_mps=self.cruise_speed_mps(),
            speed_up_mps=self._p("MPC_TKO_SPEED"), speed_down_mps=self._descent_mps(), accel_mps2=TAKEOFF_ACCEL_MPS2,
        )  # fmt: skip
        self._tracker_live = True

    def _start_approach(self, item: NavItem, ctx: NavContext) -> None:
        pr = self._pr
        start = self._tracker.point if self._tracker_live else ctx.position
        speed = self._tracker.speed_mps if self._tracker_live else 0.0
        end_speed = self._corner_speed_mps(item, start, pr.target, ctx)
        self._start_leg(start, pr.target, speed, end_speed)
        pr.phase = "approach"

    def _run_position_item(self, item: NavItem, ctx: NavContext, land_setpoint: LandSetpointFn) -> TrajectorySetpoint | None:
        pr = self._pr
        dt = ctx.dt_s
        if not math.isfinite(self._yaw_sp):
            self._yaw_sp = ctx.yaw_rad
        if pr.phase == "start":
            pr.target = self._resolve_target(item, ctx)
            on_ground = not ctx.in_air or ctx.home[2] - ctx.position[2] < 0.5
            if item.command == NAV_TAKEOFF:
                pr.phase = "climb"
                self._start_climb(ctx, pr.target[2])
            elif on_ground and item.command == NAV_LAND:
                self._done()
                return None
            elif on_ground:
                # PX4 takes off before flying to a position item of a mission started on the ground
                pr.phase = "climb"
                self._start_climb(ctx, min(pr.target[2], ctx.home[2] - self._p("MIS_TAKEOFF_ALT")))
            else:
                self._start_approach(item, ctx)
        target = pr.target
        if pr.phase == "climb":
            self._tracker.step(dt, ctx.position)
            sp = self._tracker.write(self._sp, self._yaw_sp)
            climb_z = self._tracker.end[2]
            alt_rad = self._p("NAV_MC_ALT_RAD")
            height = ctx.home[2] - climb_z
            if item.command == NAV_TAKEOFF and 0 < height < alt_rad:
                alt_rad = height / 2.0
            if not (self._tracker.at_end and ctx.position[2] < climb_z + alt_rad):
                return sp
            far = math.hypot(target[0] - ctx.position[0], target[1] - ctx.position[1]) > self._acceptance_radius_m(item)
            if item.command == NAV_TAKEOFF and not (item.has_position and far):
                return self._position_reached(item, ctx, sp)
            self._start_approach(item, ctx)
        if pr.phase == "approach":
            self._tracker.step(dt, ctx.position)
            self._yaw_sp = rate_limited_yaw(
                self._yaw_sp, self._heading_target(item, target, ctx), math.radians(self._p("MPC_YAWRAUTO_MAX")), dt
            )
            sp = self._tracker.write(self._sp, self._yaw_sp)
            dxy = math.hypot(target[0] - ctx.position[0], target[1] - ctx.position[1])
            if item.command == NAV_LAND:
                if not (self._tracker.at_end and dxy <= 1.0):
                    return sp
                pr.phase = "descend"
            elif dxy <= self._acceptance_radius_m(item) and abs(target[2] - ctx.position[2]) <= self._p("NAV_MC_ALT_RAD"):
                return self._position_reached(item, ctx, sp)
            else:
                return sp
        if pr.phase == "descend":
            if not ctx.in_air:
                self.landing = False
                self._tracker_live = False
                self._done()
                return None
            self.landing = True
            return land_setpoint(target[0], target[1])
        if pr.phase in ("yaw", "hold"):
            self._tracker.step(dt, ctx.position)
            return self._after_reached(item, ctx, self._tracker.write(self._sp, self._yaw_sp))
        return None

    def _position_reached(self, item: NavItem, ctx: NavContext, sp: TrajectorySetpoint) -> TrajectorySetpoint | None:
        self._pr.phase = "yaw"
        self._pr.reached_at_s = ctx.t_s
        return self._after_reached(item, ctx, sp)

    def _after_reached(self, item: NavItem, ctx: NavContext, sp: TrajectorySetpoint) -> TrajectorySetpoint | None:
        pr = self._pr
        if pr.phase == "yaw":
            yaw_item = item.param4 if item.command in (NAV_WAYPOINT, NAV_LOITER_TIME) else math.nan
            if math.isfinite(yaw_item):
                goal = wrap_pi(math.radians(yaw_item))
                self._yaw_sp = rate_limited_yaw(self._yaw_sp, goal, math.radians(self._p("MPC_YAWRAUTO_MAX")), ctx.dt_s)
                sp.yaw_rad = self._yaw_sp
                close = abs(wrap_pi(goal - ctx.yaw_rad)) < math.radians(self._p("MIS_YAW_ERR"))
                if not (close or self._p("MIS_YAW_TMT") >= 1e-6):
                    return sp
            pr.phase = "hold"
            pr.reached_at_s = ctx.t_s
        if item.command == NAV_LOITER_UNLIM:
            self._mark_reached()
            return sp
        hold_s = item.param1 if item.command in (NAV_WAYPOINT, NAV_LOITER_TIME) and math.isfinite(item.param1) else 0.0
        if ctx.t_s - pr.reached_at_s + 1e-9 < hold_s:
            return sp
        self._done()
        if not item.autocontinue:
            self.state = MissionState.PAUSED
        return sp
