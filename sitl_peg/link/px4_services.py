"""The PX4 behaviour the vehicle's link adds on top of offboard control: mission protocol, navigation commands,
the virtual joystick, the extra telemetry streams, the flight log, FTP/shell refusals and calibration.

:class:`Px4Extensions` is owned by :class:`~sitl_peg.link.autopilot_link.AutopilotLink`, which hands it
(1) every incoming message first (:meth:`~Px4Extensions.dispatch` returns True for what it consumed),
(2) every command first (:meth:`~Px4Extensions.command` returns an outcome for the commands it implements),
(3) every telemetry message id it cannot build itself (:meth:`~Px4Extensions.build`), and
(4) one call per physics step (:meth:`~Px4Extensions.service`: mission events to broadcast).

Commands (PX4 semantics; latitude/longitude of 0/0, NaN or INT32_MAX mean "the current position", a NaN
altitude "the current altitude"):

* MAV_CMD_NAV_TAKEOFF (22): param7 altitude AMSL (NaN: MIS_TAKEOFF_ALT), param5/6 (x/y) the position to fly
  to after the climb.
* MAV_CMD_DO_REPOSITION (192, MAVSDK ``goto_location``): Hold mode flying to x/y/z; param1 ground speed
  (<= 0: MPC_XY_CRUISE), param2 MAV_DO_REPOSITION_FLAGS (CHANGE_MODE switches to Hold; without it the command
  is refused outside Hold), param4 yaw rad (NaN: heading towards the target). z is AMSL for COMMAND_LONG and
  the global frames, above home for the relative-altitude frames.
* MAV_CMD_DO_CHANGE_SPEED (178, MAVSDK ``set_current_speed``): param1 speed type, param2 m/s (applies to the
  leg being flown at once and to Mission, Goto, Return and Orbit until the mission restarts).
* MAV_CMD_DO_ORBIT (34): param1 radius m (positive clockwise; NaN: keep the current orbit's), param2 speed
  m/s (NaN: keep, or 1 m/s), param3 ORBIT_YAW_BEHAVIOUR (NaN or 5: keep, or MC_ORBIT_YAW_MOD), x/y centre,
  z altitude AMSL whatever the frame (as PX4's orbit task reads it; MAVSDK sends the absolute altitude in a
  relative-altitude frame).
* MAV_CMD_DO_SET_MISSION_CURRENT (224), MAV_CMD_MISSION_START (300), MAV_CMD_DO_PAUSE_CONTINUE (193).
* MAV_CMD_PREFLIGHT_CALIBRATION (241): see :class:`~sitl_peg.link.services.Calibration`.

MANUAL_CONTROL (x, y, r in [-1000, 1000], z in [0, 1000]) feeds the commander's joystick input when
COM_RC_IN_MODE allows it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from pymavlink.dialects.v20 import common as M

from sitl_peg.autopilot.commander import Commander, CommandResult, FlightMode, Outcome
from sitl_peg.autopilot.navigator import ORBIT_DEFAULT_SPEED_MPS, OrbitRequest
from sitl_peg.autopilot.params import ParamTable
from sitl_peg.link.fence_mission import FenceMissionServer
from sitl_peg.link.geo import GeoPoint, global_to_ned
from sitl_peg.link.mission_protocol import MissionProtocol
from sitl_peg.link.px4_streams import API_EXTRA_HZ, GCS_EXTRA_HZ, Px4Telemetry
from sitl_peg.link.services import Calibration, FlightLog, Shell, ftp_refusal

Send = Callable[[Any], None]
Kinematics = tuple[Sequence[float], Sequence[float], Sequence[float], Sequence[float]]

CMD_NAV_TAKEOFF = M.MAV_CMD_NAV_TAKEOFF
CMD_DO_REPOSITION = M.MAV_CMD_DO_REPOSITION
CMD_DO_CHANGE_SPEED = M.MAV_CMD_DO_CHANGE_SPEED
CMD_DO_ORBIT = M.MAV_CMD_DO_ORBIT
CMD_DO_SET_MISSION_CURRENT = M.MAV_CMD_DO_SET_MISSION_CURRENT
CMD_MISSION_START = M.MAV_CMD_MISSION_START
CMD_DO_PAUSE_CONTINUE = M.MAV_CMD_DO_PAUSE_CONTINUE
CMD_PREFLIGHT_CALIBRATION = M.MAV_CMD_PREFLIGHT_CALIBRATION
REPOSITION_FLAG_CHANGE_MODE = 1
RELATIVE_ALT_FRAMES = {3, 6}  # MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT)
INT32_MAX = 2**31 - 1
MSG_FLIGHT_INFORMATION = M.MAVLINK_MSG_ID_FLIGHT_INFORMATION
PARAM_ERROR_DOES_NOT_EXIST, PARAM_ERROR_VALUE_OUT_OF_RANGE, PARAM_ERROR_TYPE_MISMATCH = 1, 2, 7
SERVICE_PERIOD_US = 20_000  # mission events, calibration texts and the flight log run at 50 Hz of sim time

__all__ = [
    "API_EXTRA_HZ", "GCS_EXTRA_HZ", "PARAM_ERROR_DOES_NOT_EXIST", "PARAM_ERROR_TYPE_MISMATCH",
    "PARAM_ERROR_VALUE_OUT_OF_RANGE", "Px4Extensions", "param_error",
]  # fmt: skip


def param_error(peer: tuple[int, int], name: str, index: int, error: int) -> Any:
    """PARAM_ERROR (what current PX4 answers for unknown parameters; MAVSDK maps the code to its result)."""
    return M.MAVLink_param_error_message(peer[0], peer[1], name.encode("ascii", "replace")[:16], index, error)


class Px4Extensions:
    """See the module docstring."""

    def __init__(
        self,
        *,
        system_id: int,
        commander: Commander,
        params: ParamTable,
        home: GeoPoint,
        fence: FenceMissionServer,
        accel_fn: Callable[[], Sequence[float] | Any],
        motors_fn: Callable[[], Sequence[float]],
        statustext: Callable[[int, str], None],
        cascade: Any = None,
        version: str = "1.15.0",
        on_log: Callable[[str], None] | None = None,
    ) -> None:
        self.system_id = system_id
        self.commander = commander
        self.params = params
        self.home = home
        self.telemetry = Px4Telemetry(
            commander=commander, params=params, home=home, system_id=system_id, accel_fn=accel_fn,
            motors_fn=motors_fn, cascade=cascade,
        )  # fmt: skip
        self.missions = MissionProtocol(home, commander, fence, on_log)
        self.telemetry.mission_current_fn = self.missions.mission_current
        self.flight_log = FlightLog(params, home, self.telemetry.boot_unix_time_us)
        self.shell = Shell(commander, params, version)
        self.calibration = Calibration(statustext)
        self.manual_inputs = 0
        self.next_service_us = 0

    # ----------------------------------------------------------------------------------- input
    def dispatch(
        self, msg: Any, kind: str, targeted_here: Callable[[Any], bool], reply: Send, flush: Callable[[], None], t_s: float, wall_s: float
    ) -> bool:
        """Handle ``msg`` if it belongs to one of these services (True: consumed, including wrong targets)."""
        if kind.startswith("MISSION_"):
            if targeted_here(msg):
                self.missions.handle(msg, wall_s, reply)
            return True
        if kind == "MANUAL_CONTROL":
            if int(msg.target) in (0, self.system_id):
                self.manual_inputs += 1
                self.commander.manual_input(t_s, msg.x / 1000.0, msg.y / 1000.0, msg.z / 1000.0, msg.r / 1000.0)
            else:
                targeted_here(msg)  # counted as another vehicle's
            return True
        if kind.startswith("LOG_"):
            if targeted_here(msg):
                self.flight_log.handle(msg, kind, reply, flush)
            return True
        if kind == "FILE_TRANSFER_PROTOCOL":
            if int(msg.target_system) in (0, self.system_id) and int(msg.target_component) in (0, 1):
                nak = ftp_refusal(msg)
                if nak is not None:
                    reply(nak)
            return True
        if kind == "SERIAL_CONTROL":
            return self.shell.handle(msg, reply)
        return False

    # ----------------------------------------------------------------------------------- commands
    def _ne(self, lat: float, lon: float) -> tuple[float, float] | None:
        """Local north/east of a latitude/longitude; None for 'no position' (NaN, 0/0, INT32_MAX)."""
        if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0.0 and lon == 0.0):
            return None
        if abs(lat) > 90.0 or abs(lon) > 180.0:
            raise ValueError(f"latitude/longitude {lat}, {lon} out of range")
        n, e, _ = global_to_ned(self.home, lat, lon, self.home.altitude_amsl_m)
        return n, e

    def _z_ned(self, alt_m: float, relative: bool) -> float:
        if not math.isfinite(alt_m):
            return math.nan
        if relative:
            return float(self.commander.home_position_ned_m[2]) - alt_m
        return self.home.altitude_amsl_m - alt_m

    def command(self, cmd: int, p: Sequence[float], frame: int | None, t_s: float) -> Outcome | None:
        """The outcome of the commands above (None: not one of them). ``p`` holds param1..7 with x/y already as
        degrees for COMMAND_INT; ``frame`` is COMMAND_INT's frame (None for COMMAND_LONG)."""
        c = self.commander
        try:
            if cmd == CMD_NAV_TAKEOFF:
                ne = self._ne(p[4], p[5])
                alt = p[6] if math.isfinite(p[6]) else None
                return c.takeoff(t_s, alt, self.home.altitude_amsl_m - float(c.home_position_ned_m[2]), target_ne_m=ne)
            if cmd == CMD_DO_REPOSITION:
                return self._reposition(p, frame, t_s)
            if cmd == CMD_DO_CHANGE_SPEED:
                return c.change_speed(t_s, p[0], p[1])
            if cmd == CMD_DO_ORBIT:
                return self._orbit(p, t_s)
        except ValueError as exc:
            return Outcome(CommandResult.DENIED, str(exc))
        if cmd == CMD_DO_SET_MISSION_CURRENT:
            if not math.isfinite(p[0]):
                return Outcome(CommandResult.DENIED, "param1 (mission item) not finite")
            return c.set_mission_current(int(p[0]))
        if cmd == CMD_MISSION_START:
            if math.isfinite(p[0]) and p[0] >= 0 and not c.set_mission_current(int(p[0])).ok:
                return Outcome(CommandResult.DENIED, f"mission item {int(p[0])} does not exist")
            return c.set_mode(FlightMode.MISSION, t_s)
        if cmd == CMD_DO_PAUSE_CONTINUE:
            if p[0] == 0.0:
                return c.set_mode(FlightMode.HOLD, t_s) if c.mode == FlightMode.MISSION else Outcome(CommandResult.ACCEPTED)
            return c.set_mode(FlightMode.MISSION, t_s)
        if cmd == CMD_PREFLIGHT_CALIBRATION:
            return self.calibration.command(p, t_s, c.armed)
        return None

    def _reposition(self, p: Sequence[float], frame: int | None, t_s: float) -> Outcome:
        c = self.commander
        flags = int(p[1]) if math.isfinite(p[1]) else 0
        if c.mode != FlightMode.HOLD and not flags & REPOSITION_FLAG_CHANGE_MODE:
            return Outcome(CommandResult.DENIED, "reposition outside Hold needs MAV_DO_REPOSITION_FLAGS_CHANGE_MODE")
        ne = self._ne(p[4], p[5])
        z = self._z_ned(p[6], frame in RELATIVE_ALT_FRAMES)
        target = (ne[0] if ne else math.nan, ne[1] if ne else math.nan, z)
        speed = p[0] if math.isfinite(p[0]) and p[0] > 0 else None
        yaw = p[3] if math.isfinite(p[3]) else math.nan
        return c.goto(t_s, target, yaw, speed)

    def _orbit(self, p: Sequence[float], t_s: float) -> Outcome:
        c = self.commander
        nav = c.refresh_nav(t_s)
        orbiting = c.mode == FlightMode.ORBIT
        current = c.orbit.req
        radius = p[0] if math.isfinite(p[0]) else (current.radius_m if orbiting else math.nan)
        if not math.isfinite(radius):
            return Outcome(CommandResult.DENIED, "orbit radius (param1) required")
        speed = p[1] if math.isfinite(p[1]) else (current.speed_mps if orbiting else ORBIT_DEFAULT_SPEED_MPS)
        yaw_b = int(p[2]) if math.isfinite(p[2]) and int(p[2]) != 5 else (current.yaw_behaviour if orbiting else int(self.params.get("MC_ORBIT_YAW_MOD")))
        ne = self._ne(p[4], p[5])
        if ne is None:
            ne = current.centre_ne_m if orbiting else (nav.position[0], nav.position[1])
        z = self._z_ned(p[6], relative=False)
        if not math.isfinite(z):
            z = current.z_ned_m if orbiting else nav.position[2]
        return c.start_orbit(t_s, OrbitRequest(ne, radius, abs(speed), yaw_b, z))

    # ----------------------------------------------------------------------------------- telemetry
    def build(self, msgid: int, kin: Kinematics, t_us: int) -> Any | None:
        if msgid == MSG_FLIGHT_INFORMATION:
            boot = self.telemetry.boot_unix_time_us
            return M.MAVLink_flight_information_message((t_us // 1000) & 0xFFFFFFFF, boot, boot, 0, 0)
        return self.telemetry.build(msgid, kin, t_us)

    def service(self, t_us: int, kinematics_fn: Callable[[], Kinematics], wall_s: float) -> list[Any]:
        """What to send on every link now (mission events); the link calls it once ``next_service_us`` is reached
        (every SERVICE_PERIOD_US of sim time)."""
        if t_us < self.next_service_us:
            return []
        self.next_service_us = t_us + SERVICE_PERIOD_US
        t_s = t_us * 1e-6
        self.shell.now_s = t_s
        self.calibration.poll(t_s)
        if self.flight_log.due(t_us):
            self.flight_log.sample(t_us, kinematics_fn(), self.commander)
        return self.missions.events()

    def on_statustext(self, t_us: int, severity: int, text: str) -> None:
        self.flight_log.text(t_us, severity, text)
