"""MAVLink mission protocol for MISSION plans (PX4's mission manager), in front of the geofence server.

Upload (MISSION_COUNT -> MISSION_REQUEST_INT ... MISSION_ITEM_INT -> MISSION_ACK), download
(MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT -> MISSION_ITEM_INT ... -> MISSION_ACK), clear
(MISSION_CLEAR_ALL), MISSION_SET_CURRENT (answered with MISSION_CURRENT), as MAVSDK's mission, mission_raw and
QGroundControl use them; the float forms (MISSION_ITEM, MISSION_REQUEST) work too. FENCE and RALLY plans go
to :class:`~sitl_peg.link.fence_mission.FenceMissionServer` (rally points are refused as UNSUPPORTED).

An upload is checked as a whole (:func:`~sitl_peg.autopilot.mission.check_mission`, frames, coordinates) and
refused with the matching MAV_MISSION_RESULT, keeping the previous mission; an accepted one replaces the
mission (not started, item 0; in Mission mode it restarts). Downloads return exactly the items uploaded.

Frames: GLOBAL and GLOBAL_INT (altitude AMSL), GLOBAL_RELATIVE_ALT(_INT) (altitude above home); MISSION for
items without a position. Local and terrain frames are refused (UNSUPPORTED_FRAME), as PX4 does. A
latitude/longitude of 0/0 (or NaN in the float form) means "the current position" (takeoff, land, loiter);
a NaN altitude the current altitude.

MISSION_ITEM_REACHED and MISSION_CURRENT (on every change of the current item or the mission state) come
from :meth:`MissionProtocol.events`; MISSION_CURRENT is also streamed at 1 Hz.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as M

from sitl_peg.autopilot.commander import Commander, FlightMode
from sitl_peg.autopilot.mission import (
    MAX_MISSION_ITEMS,
    MISSION_ACCEPTED,
    MISSION_ERROR,
    MISSION_INVALID_PARAM5_X,
    MISSION_INVALID_PARAM6_Y,
    MISSION_INVALID_SEQUENCE,
    MISSION_NO_SPACE,
    MISSION_UNSUPPORTED_FRAME,
    POSITION_COMMANDS,
    AltRef,
    MissionCheckError,
    NavItem,
    check_mission,
)
from sitl_peg.link.fastpack import Frame, FramePacker
from sitl_peg.link.fence_mission import FenceMissionServer
from sitl_peg.link.geo import GeoPoint, global_to_ned

MISSION_TYPE_MISSION, MISSION_TYPE_ALL = 0, 255
FRAME_GLOBAL, FRAME_LOCAL_NED, FRAME_MISSION, FRAME_GLOBAL_RELATIVE_ALT = 0, 1, 2, 3
FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT = 5, 6
AMSL_FRAMES = {FRAME_GLOBAL, FRAME_GLOBAL_INT}
RELATIVE_FRAMES = {FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT}
INT32_MAX = 2**31 - 1
RETRY_PERIOD_S = 0.5
MAX_RETRIES = 5

Send = Callable[[Any], None]
_MISSION_CURRENT = FramePacker(M.MAVLink_mission_current_message)


@dataclass(frozen=True)
class MissionItem:
    """One mission item exactly as uploaded (MISSION_ITEM_INT fields; x/y are degrees * 1e7)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float


class MissionItemError(ValueError):
    def __init__(self, message: str, result: int) -> None:
        super().__init__(message)
        self.result = result


def to_nav_item(item: MissionItem, home: GeoPoint) -> NavItem:
    """The executor's view of an uploaded item (local NED frame around ``home``, the NED origin)."""
    common = dict(
        param1=item.param1, param2=item.param2, param3=item.param3, param4=item.param4,
        autocontinue=bool(item.autocontinue),
    )  # fmt: skip
    if item.command not in POSITION_COMMANDS:
        return NavItem(item.seq, item.command, **common)  # type: ignore[arg-type]
    if item.frame not in AMSL_FRAMES | RELATIVE_FRAMES:
        raise MissionItemError(f"item {item.seq}: frame {item.frame} is not supported", MISSION_UNSUPPORTED_FRAME)
    north = east = math.nan
    if (item.x, item.y) != (0, 0) and INT32_MAX not in (item.x, item.y):
        lat, lon = item.x * 1e-7, item.y * 1e-7
        if not -90.0 <= lat <= 90.0:
            raise MissionItemError(f"item {item.seq}: latitude {lat} out of range", MISSION_INVALID_PARAM5_X)
        if not -180.0 <= lon <= 180.0:
            raise MissionItemError(f"item {item.seq}: longitude {lon} out of range", MISSION_INVALID_PARAM6_Y)
        north, east, _ = global_to_ned(home, lat, lon, home.altitude_amsl_m)
    z = float(item.z)
    if not math.isfinite(z):
        return NavItem(item.seq, item.command, north, east, AltRef.HOME, math.nan, **common)  # type: ignore[arg-type]
    if item.frame in AMSL_FRAMES:
        return NavItem(item.seq, item.command, north, east, AltRef.LOCAL, home.altitude_amsl_m - z, **common)  # type: ignore[arg-type]
    return NavItem(item.seq, item.command, north, east, AltRef.HOME, z, **common)  # type: ignore[arg-type]


@dataclass
class _Upload:
    peer: tuple[int, int]
    count: int
    items: list[MissionItem]
    use_int: bool
    last_request_s: float
    send: Send
    retries: int = 0


class MissionProtocol:
    """Serves MISSION plans and forwards the other plan types to ``fence``. ``handle`` returns True if it consumed
    the message."""

    def __init__(self, home: GeoPoint, commander: Commander, fence: FenceMissionServer, on_log: Callable[[str], None] | None = None) -> None:
        self.home = home
        self.commander = commander
        self.fence = fence
        self._log = on_log or (lambda _m: None)
        self.items: list[MissionItem] = []
        self._upload: _Upload | None = None
        self._announced: tuple[int, int, int] | None = None
        self.uploads_completed = 0

    # ------------------------------------------------------------------------------------ helpers
    @staticmethod
    def _peer(msg: Any) -> tuple[int, int]:
        return int(msg.get_srcSystem()), int(msg.get_srcComponent())

    @staticmethod
    def _ack(peer: tuple[int, int], result: int) -> Any:
        return M.MAVLink_mission_ack_message(peer[0], peer[1], result, MISSION_TYPE_MISSION)

    @staticmethod
    def _request(up: _Upload, seq: int) -> Any:
        if up.use_int:
            return M.MAVLink_mission_request_int_message(up.peer[0], up.peer[1], seq, MISSION_TYPE_MISSION)
        return M.MAVLink_mission_request_message(up.peer[0], up.peer[1], seq, MISSION_TYPE_MISSION)

    def _mission_type(self, msg: Any) -> int:
        return int(getattr(msg, "mission_type", MISSION_TYPE_MISSION))

    # ------------------------------------------------------------------------------------ protocol
    def handle(self, msg: Any, now_wall_s: float, send: Send) -> bool:
        kind = msg.get_type()
        if kind == "MISSION_SET_CURRENT":
            self.commander.set_mission_current(int(msg.seq))
            send(self.mission_current())
            return True
        if kind == "MISSION_CLEAR_ALL" and self._mission_type(msg) == MISSION_TYPE_ALL:
            self._clear()
            return self.fence.handle(msg, now_wall_s, send)  # clears the fence and acknowledges once
        if self._mission_type(msg) != MISSION_TYPE_MISSION:
            return self.fence.handle(msg, now_wall_s, send)
        if kind == "MISSION_COUNT":
            self._on_count(msg, now_wall_s, send)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._on_item(msg, now_wall_s, send, kind == "MISSION_ITEM_INT")
        elif kind == "MISSION_REQUEST_LIST":
            send(M.MAVLink_mission_count_message(*self._peer(msg), len(self.items), MISSION_TYPE_MISSION))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._on_request(msg, send, kind == "MISSION_REQUEST_INT")
        elif kind == "MISSION_CLEAR_ALL":
            self._clear()
            send(self._ack(self._peer(msg), MISSION_ACCEPTED))
        elif kind == "MISSION_ACK":
            pass  # the end of a download
        else:
            return False
        return True

    def _clear(self) -> None:
        self.items = []
        self._upload = None
        c = self.commander
        c.mission.clear()
        if c.mode == FlightMode.MISSION:
            c.set_mode(FlightMode.HOLD, c.nav.t_s)
        self._log("mission cleared")

    def _on_count(self, msg: Any, now_s: float, send: Send) -> None:
        peer, count = self._peer(msg), int(msg.count)
        if count > MAX_MISSION_ITEMS:
            send(self._ack(peer, MISSION_NO_SPACE))
            return
        if count == 0:
            self._accept([], peer, send)
            return
        self._upload = _Upload(peer=peer, count=count, items=[], use_int=True, last_request_s=now_s, send=send)
        send(self._request(self._upload, 0))

    def _on_item(self, msg: Any, now_s: float, send: Send, is_int: bool) -> None:
        up = self._upload
        if up is None or self._peer(msg) != up.peer:
            return  # no upload in progress with this peer
        seq = int(msg.seq)
        expected = len(up.items)
        if seq != expected:
            if seq > expected:
                send(self._request(up, expected))
            return  # a duplicate of an item already received
        if is_int:
            x, y = int(msg.x), int(msg.y)
        else:
            fx, fy = float(msg.x), float(msg.y)
            x = round(fx * 1e7) if math.isfinite(fx) else 0
            y = round(fy * 1e7) if math.isfinite(fy) else 0
        up.items.append(MissionItem(
            seq, int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue), float(msg.param1),
            float(msg.param2), float(msg.param3), float(msg.param4), x, y, float(msg.z),
        ))  # fmt: skip
        up.use_int = is_int
        up.retries = 0
        up.last_request_s = now_s
        if len(up.items) < up.count:
            send(self._request(up, len(up.items)))
            return
        self._upload = None
        self._accept(up.items, up.peer, send)

    def _accept(self, items: list[MissionItem], peer: tuple[int, int], send: Send) -> None:
        try:
            nav = [to_nav_item(it, self.home) for it in items]
            check_mission(nav)
        except (MissionItemError, MissionCheckError) as exc:
            send(self._ack(peer, exc.result))
            self._log(f"mission upload rejected: {exc}")
            return
        self.items = list(items)
        c = self.commander
        c.mission.load(nav)
        if c.mode == FlightMode.MISSION:
            c.mission.begin(c.refresh_nav())
        self.uploads_completed += 1
        send(self._ack(peer, MISSION_ACCEPTED))
        self._log(f"mission accepted: {len(items)} item(s)")

    def _on_request(self, msg: Any, send: Send, as_int: bool) -> None:
        peer, seq = self._peer(msg), int(msg.seq)
        if not 0 <= seq < len(self.items):
            send(self._ack(peer, MISSION_INVALID_SEQUENCE))
            return
        it = self.items[seq]
        current = 1 if seq == self.commander.mission.current_seq else 0
        if as_int:
            send(M.MAVLink_mission_item_int_message(
                peer[0], peer[1], it.seq, it.frame, it.command, current, it.autocontinue, it.param1, it.param2,
                it.param3, it.param4, it.x, it.y, it.z, MISSION_TYPE_MISSION,
            ))  # fmt: skip
        else:
            send(M.MAVLink_mission_item_message(
                peer[0], peer[1], it.seq, it.frame, it.command, current, it.autocontinue, it.param1, it.param2,
                it.param3, it.param4, it.x * 1e-7, it.y * 1e-7, it.z, MISSION_TYPE_MISSION,
            ))  # fmt: skip

    def poll(self, now_wall_s: float) -> None:
        """Re-request a missing item after RETRY_PERIOD_S of wall time; abandon the upload after MAX_RETRIES."""
        up = self._upload
        if up is None or now_wall_s - up.last_request_s < RETRY_PERIOD_S:
            return
        if up.retries >= MAX_RETRIES:
            self._upload = None
            up.send(self._ack(up.peer, MISSION_ERROR))
            self._log("mission upload abandoned: the client stopped sending items")
            return
        up.retries += 1
        up.last_request_s = now_wall_s
        up.send(self._request(up, len(up.items)))

    def next_poll_s(self) -> float:
        return math.inf if self._upload is None else self._upload.last_request_s + RETRY_PERIOD_S

    # ------------------------------------------------------------------------------------ events
    def mission_current(self) -> Any:
        m = self.commander.mission
        if self.commander.mode == FlightMode.MISSION and int(m.state) == 3:
            mode = 1  # MISSION_MODE_MISSION
        else:
            mode = 0 if not m.items else 2  # unknown / suspended
        return Frame(_MISSION_CURRENT, (m.current_seq, len(m.items), int(m.state), mode))

    def events(self) -> list[Any]:
        """MISSION_ITEM_REACHED for items reached since the last call, MISSION_CURRENT if it changed."""
        m = self.commander.mission
        out: list[Any] = [M.MAVLink_mission_item_reached_message(seq) for seq in m.drain_reached()]
        announced = (m.current_seq, int(m.state), len(m.items))
        if announced != self._announced:
            self._announced = announced
            out.append(self.mission_current())
        return out
