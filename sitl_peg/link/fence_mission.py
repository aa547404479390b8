"""MAVLink mission protocol, FENCE type only: upload, download and clear a geofence as MAVSDK's geofence
plugin does it (MISSION_COUNT -> MISSION_REQUEST_INT ... MISSION_ITEM_INT -> MISSION_ACK).

Plans of type MISSION and RALLY are answered as empty (download) or UNSUPPORTED (upload), so a client
learns at once that this vehicle flies no missions instead of timing out.

Fence items: MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION 5001 / _EXCLUSION 5002 (param1 = vertex count of
the polygon, consecutive items), MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION 5003 / _EXCLUSION 5004 (param1 = radius
m), MAV_CMD_NAV_FENCE_RETURN_POINT 5000 (stored, unused). Global frames carry lat/lon (1e7 degrees in
MISSION_ITEM_INT); LOCAL_NED carries north/east metres (1e4 scaled in MISSION_ITEM_INT).

Retransmission timing is a network wait, so ``now_s`` here is whatever clock the caller keeps (the vehicle
passes wall time).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl_peg.autopilot.commander import FenceCircle, FencePolygon, Geofence
from sitl_peg.link.geo import GeoPoint, global_to_ned

MISSION_TYPE_MISSION, MISSION_TYPE_FENCE, MISSION_TYPE_RALLY, MISSION_TYPE_ALL = 0, 1, 2, 255
CMD_FENCE_RETURN_POINT = 5000
CMD_FENCE_POLYGON_INCLUSION, CMD_FENCE_POLYGON_EXCLUSION = 5001, 5002
CMD_FENCE_CIRCLE_INCLUSION, CMD_FENCE_CIRCLE_EXCLUSION = 5003, 5004
FENCE_COMMANDS = {CMD_FENCE_RETURN_POINT, CMD_FENCE_POLYGON_INCLUSION, CMD_FENCE_POLYGON_EXCLUSION,
                  CMD_FENCE_CIRCLE_INCLUSION, CMD_FENCE_CIRCLE_EXCLUSION}  # fmt: skip
GLOBAL_FRAMES = {0, 3, 5, 6, 10, 11}  # GLOBAL, GLOBAL_RELATIVE_ALT, their _INT forms, TERRAIN_ALT(_INT)
FRAME_LOCAL_NED = 1

ACK_ACCEPTED, ACK_ERROR, ACK_UNSUPPORTED_FRAME, ACK_UNSUPPORTED, ACK_NO_SPACE = 0, 1, 2, 3, 4
ACK_INVALID, ACK_INVALID_PARAM1, ACK_INVALID_SEQUENCE, ACK_DENIED = 5, 6, 13, 14

MAX_FENCE_ITEMS = 256
RETRY_PERIOD_S = 0.5
MAX_RETRIES = 5


@dataclass(frozen=True)
class FenceItem:
    """One stored fence item, exactly as uploaded (so a download returns the same plan)."""

    seq: int
    frame: int
    command: int
    param1: float
    x: int
    y: int
    z: float


class FenceItemError(ValueError):
    """An uploaded fence that cannot be applied; ``ack`` is the MAV_MISSION_RESULT to answer with."""

    def __init__(self, message: str, ack: int = ACK_INVALID) -> None:
        super().__init__(message)
        self.ack = ack


def fence_from_items(items: list[FenceItem], home: GeoPoint) -> Geofence:
    """Group uploaded items into polygons and circles in the local NED frame; raises FenceItemError."""
    polygons: list[FencePolygon] = []
    circles: list[FenceCircle] = []
    i = 0

    def ne(item: FenceItem) -> tuple[float, float]:
        if item.frame in GLOBAL_FRAMES:
            lat, lon = item.x * 1e-7, item.y * 1e-7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                raise FenceItemError(f"fence item {item.seq}: lat/lon {lat}, {lon} out of range")
            n, e, _ = global_to_ned(home, lat, lon, home.altitude_amsl_m)
            return n, e
        if item.frame == FRAME_LOCAL_NED:
            return item.x * 1e-4, item.y * 1e-4
        raise FenceItemError(f"fence item {item.seq}: frame {item.frame} not supported", ACK_UNSUPPORTED_FRAME)

    while i < len(items):
        it = items[i]
        if it.command in (CMD_FENCE_POLYGON_INCLUSION, CMD_FENCE_POLYGON_EXCLUSION):
            if not math.isfinite(it.param1) or it.param1 != int(it.param1) or it.param1 < 3:
                raise FenceItemError(f"fence item {it.seq}: polygon vertex count param1={it.param1} must be an integer >= 3", ACK_INVALID_PARAM1)
            count = int(it.param1)
            group = items[i : i + count]
            if len(group) < count or any(g.command != it.command or g.param1 != it.param1 for g in group):
                raise FenceItemError(f"fence items {it.seq}..: polygon of {count} vertices is incomplete or mixed")
            try:
                polygons.append(FencePolygon(tuple(ne(g) for g in group), it.command == CMD_FENCE_POLYGON_INCLUSION))
            except ValueError as exc:
                raise FenceItemError(f"fence item {it.seq}: {exc}") from exc
            i += count
        elif it.command in (CMD_FENCE_CIRCLE_INCLUSION, CMD_FENCE_CIRCLE_EXCLUSION):
            if not (math.isfinite(it.param1) and it.param1 > 0):
                raise FenceItemError(f"fence item {it.seq}: circle radius param1={it.param1} must be > 0", ACK_INVALID_PARAM1)
            circles.append(FenceCircle(ne(it), float(it.param1), it.command == CMD_FENCE_CIRCLE_INCLUSION))
            i += 1
        elif it.command == CMD_FENCE_RETURN_POINT:
            i += 1
        else:
            raise FenceItemError(f"fence item {it.seq}: command {it.command} is not a fence command", ACK_UNSUPPORTED)
    return Geofence(tuple(polygons), tuple(circles))


@dataclass
class _Upload:
    peer: tuple[int, int]
    count: int
    items: list[FenceItem]
    use_int: bool
    last_request_s: float
    retries: int = 0


Send = Callable[[Any], None]


class FenceMissionServer:
    """Server side of the mission protocol for FENCE plans. ``handle`` returns True if it consumed the message."""

    def __init__(self, home: GeoPoint, on_fence: Callable[[Geofence], None], on_log: Callable[[str], None] | None = None) -> None:
        self.home = home
        self._on_fence = on_fence
        self._log = on_log or (lambda _msg: None)
        self.items: list[FenceItem] = []
        self._upload: _Upload | None = None
        self._upload_send: Send = lambda _msg: None  # replies of the upload in progress go back on its link
        self.uploads_completed = 0
        #: the last finished upload: (peer, item count, ack result), to answer a re-sent last item whose ACK was lost
        self._finished: tuple[tuple[int, int], int, int] | None = None

    # ------------------------------------------------------------------------------------ helpers
    @staticmethod
    def _peer(msg: Any) -> tuple[int, int]:
        return int(msg.get_srcSystem()), int(msg.get_srcComponent())

    @staticmethod
    def _ack(peer: tuple[int, int], result: int, mission_type: int) -> Any:
        return mavlink.MAVLink_mission_ack_message(peer[0], peer[1], result, mission_type)

    def _request(self, up: _Upload, seq: int) -> Any:
        if up.use_int:
            return mavlink.MAVLink_mission_request_int_message(up.peer[0], up.peer[1], seq, MISSION_TYPE_FENCE)
        return mavlink.MAVLink_mission_request_message(up.peer[0], up.peer[1], seq, MISSION_TYPE_FENCE)

    # ------------------------------------------------------------------------------------ protocol
    def handle(self, msg: Any, now_s: float, send: Send) -> bool:
        kind = msg.get_type()
        if kind == "MISSION_COUNT":
            self._on_count(msg, now_s, send)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._on_item(msg, now_s, send, kind == "MISSION_ITEM_INT")
        elif kind == "MISSION_REQUEST_LIST":
            mt = int(msg.mission_type)
            count = len(self.items) if mt == MISSION_TYPE_FENCE else 0
            send(mavlink.MAVLink_mission_count_message(*self._peer(msg), count, mt))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._on_request(msg, send)
        elif kind == "MISSION_CLEAR_ALL":
            mt = int(msg.mission_type)
            if mt in (MISSION_TYPE_FENCE, MISSION_TYPE_ALL):
                self.items = []
                self._upload = None
                self._on_fence(Geofence())
                self._log("geofence cleared")
            send(self._ack(self._peer(msg), ACK_ACCEPTED, mt))
        elif kind == "MISSION_ACK":
            pass  # end of a download; nothing to do
        else:
            return False
        return True

    def _on_count(self, msg: Any, now_s: float, send: Send) -> None:
        peer, mt, count = self._peer(msg), int(msg.mission_type), int(msg.count)
        if mt != MISSION_TYPE_FENCE:
            send(self._ack(peer, ACK_UNSUPPORTED, mt))
            return
        if count > MAX_FENCE_ITEMS:
            send(self._ack(peer, ACK_NO_SPACE, mt))
            return
        if count == 0:
            self.items = []
            self._on_fence(Geofence())
            send(self._ack(peer, ACK_ACCEPTED, mt))
            return
        self._finished = None
        self._upload = _Upload(peer=peer, count=count, items=[], use_int=True, last_request_s=now_s)
        self._upload_send = send
        send(self._request(self._upload, 0))

    def _on_item(self, msg: Any, now_s: float, send: Send, is_int: bool) -> None:
        mt = int(msg.mission_type)
        up = self._upload
        if up is None and mt == MISSION_TYPE_FENCE and self._finished is not None:
            peer, count, result = self._finished
            if self._peer(msg) == peer and int(msg.seq) == count - 1:
                send(self._ack(peer, result, mt))  # the client re-sent the last item: its ACK was lost, say it again
                return
        if mt != MISSION_TYPE_FENCE or up is None or self._peer(msg) != up.peer:
            return  # stray or foreign item: no transfer in progress with this peer
        seq = int(msg.seq)
        expected = len(up.items)
        if seq != expected:
            # ahead: ask for the one missing; a repeat of the previous one: our request for the next was lost, ask again
            if seq > expected or seq == expected - 1:
                up.last_request_s = now_s
                send(self._request(up, expected))
            return
        command = int(msg.command)
        if command not in FENCE_COMMANDS:
            self._upload = None
            send(self._ack(up.peer, ACK_UNSUPPORTED, mt))
            self._log(f"geofence upload rejected: item {seq} command {command} is not a fence command")
            return
        if is_int:
            x, y = int(msg.x), int(msg.y)
        else:
            fx, fy = float(msg.x), float(msg.y)
            if not (math.isfinite(fx) and math.isfinite(fy)):
                self._upload = None
                send(self._ack(up.peer, ACK_INVALID, mt))
                return
            scale = 1e4 if int(msg.frame) == FRAME_LOCAL_NED else 1e7
            x, y = int(round(fx * scale)), int(round(fy * scale))
        up.items.append(FenceItem(seq, int(msg.frame), command, float(msg.param1), x, y, float(msg.z)))
        up.use_int = is_int
        up.retries = 0
        up.last_request_s = now_s
        if len(up.items) < up.count:
            send(self._request(up, len(up.items)))
            return
        self._upload = None
        try:
            fence = fence_from_items(up.items, self.home)
        except FenceItemError as exc:
            self._finished = (up.peer, up.count, exc.ack)
            send(self._ack(up.peer, exc.ack, mt))
            self._log(f"geofence upload rejected: {exc}")
            return
        self.items = up.items
        self._on_fence(fence)
        self.uploads_completed += 1
        self._finished = (up.peer, up.count, ACK_ACCEPTED)
        send(self._ack(up.peer, ACK_ACCEPTED, mt))
        self._log(f"geofence accepted: {len(fence.polygons)} polygon(s), {len(fence.circles)} circle(s)")

    def _on_request(self, msg: Any, send: Send) -> None:
        peer, mt, seq = self._peer(msg), int(msg.mission_type), int(msg.seq)
        if mt != MISSION_TYPE_FENCE or not 0 <= seq < len(self.items):
            send(self._ack(peer, ACK_INVALID_SEQUENCE, mt))
            return
        it = self.items[seq]
        send(
            mavlink.MAVLink_mission_item_int_message(
                peer[0], peer[1], it.seq, it.frame, it.command, 0, 0, it.param1, 0.0, 0.0, 0.0,
                it.x, it.y, it.z, MISSION_TYPE_FENCE,
            )
        )  # fmt: skip

    def next_poll_s(self) -> float:
        """Time (the clock :meth:`poll` is given) at which :meth:`poll` next has work; inf when none."""
        up = self._upload
        return math.inf if up is None else up.last_request_s + RETRY_PERIOD_S

    def poll(self, now_s: float) -> None:
        """Re-request a missing item after RETRY_PERIOD_S; abandon the upload after MAX_RETRIES."""
        send = self._upload_send
        up = self._upload
        if up is None or now_s - up.last_request_s < RETRY_PERIOD_S:
            return
        if up.retries >= MAX_RETRIES:
            self._upload = None
            send(self._ack(up.peer, ACK_ERROR, MISSION_TYPE_FENCE))
            self._log("geofence upload abandoned: client stopped sending items")
            return
        up.retries += 1
        up.last_request_s = now_s
        send(self._request(up, len(up.items)))
