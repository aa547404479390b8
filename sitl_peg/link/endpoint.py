"""One UDP MAVLink 2 endpoint of a vehicle: a non-blocking socket, a pymavlink parser with bad-input
accounting, and peer (re-)learning so both ``udpin://`` and ``udpout://`` MAVSDK connections work.

The endpoint knows nothing about what messages mean; :mod:`sitl_peg.link.autopilot_link` does.
"""

from __future__ import annotations

import errno
import logging
import socket
import struct
import time
from dataclasses import dataclass, fields
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl_peg.link.fastpack import Frame

log = logging.getLogger("sitl_peg.link")

MAX_DATAGRAMS_PER_POLL = 256  # bounds the work one poll can do under a flood
MAX_DATAGRAM_BYTES = 2048  # MAVSDK's UDP receive buffer: it drops the rest of a longer datagram
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux: kernel receive time (CLOCK_REALTIME) per datagram
_TIMESPEC = struct.Struct("@qq")
_ANCILLARY_BYTES = socket.CMSG_SPACE(_TIMESPEC.size)


@dataclass
class RejectCounters:
    """Counts of every kind of input the vehicle threw away (shared by all endpoints of a vehicle)."""

    bad_data: int = 0  # bad CRC, bad magic, garbage bytes (pymavlink BAD_DATA)
    unknown_message: int = 0  # well-formed frame with a message id this dialect does not know
    truncated: int = 0  # datagram ended inside a frame
    wrong_target: int = 0  # addressed to another system/component
    invalid_value: int = 0  # NaN/inf/absurd field in a setpoint or command
    unsupported: int = 0  # command, frame or type mask the vehicle does not implement
    socket_error: int = 0
    clock_foreign: int = 0  # lockstep clock datagram from an address other than the orchestrator's
    clock_invalid: int = 0  # lockstep clock datagram that is not a well-formed GRANT (or until_us off the step grid)

    def as_dict(self) -> dict[str, int]:
        return {f.name: int(getattr(self, f.name)) for f in fields(self)}

    def total(self) -> int:
        return sum(self.as_dict().values())


class RateLimitedLog:
    """Logs a warning for a key at most once per ``period_wall_s``, summarising how many were suppressed."""

    def __init__(self, logger: logging.Logger, period_wall_s: float = 2.0) -> None:
        self._log = logger
        self._period = period_wall_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warn(self, key: str, message: str) -> None:
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self._period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        extra = self._suppressed.pop(key, 0)
        self._last[key] = now
        suffix = f" (+{extra} similar suppressed)" if extra else ""
        self._log.warning("%s%s", message, suffix)


class MavlinkEndpoint:
    """A UDP socket bound to ``bind_host:local_port`` that sends to the current peer.

    The peer starts as ``remote`` (PX4's fixed SITL target port) and is replaced by the source address of
    any datagram that contains at least one valid MAVLink frame, like PX4's ``mavlink -u ... -o ...``
    with broadcast off.
    """

    def __init__(
        self,
        name: str,
        bind_host: str,
        local_port: int,
        remote: tuple[str, int] | None,
        system_id: int,
        component_id: int,
        counters: RejectCounters,
        rate_log: RateLimitedLog | None = None,
    ) -> None:
        self.name = name
        self.counters = counters
        self._rate_log = rate_log or RateLimitedLog(log)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:  # room for bursts (a parameter list request, a fence upload, a junk flood) between polls
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        except OSError:
            pass
        try:
            self.sock.bind((bind_host, local_port))
        except OSError as exc:
            self.sock.close()
            raise OSError(exc.errno, f"{name} link: cannot bind UDP {bind_host}:{local_port}: {exc.strerror}") from exc
        self.peer: tuple[str, int] | None = remote
        self._tx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        self.messages_in = 0
        self.messages_out = 0
        self._rx_timestamps = False

    def enable_receive_timestamps(self) -> bool:
        """Ask the kernel to stamp each datagram with its arrival time (see :meth:`read_datagrams`)."""
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        except OSError:
            return False
        self._rx_timestamps = True
        return True

    @property
    def local_port(self) -> int:
        return int(self.sock.getsockname()[1])

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    def _reset_parser(self) -> None:
        """UDP carries whole frames: a frame cut at the end of a datagram is dropped, not glued to the next."""
        rx = self._rx
        if rx.buf_len() > 0:
            self.counters.truncated += 1
            self._rate_log.warn("truncated", f"{self.name} link: datagram ended inside a MAVLink frame")
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = mavlink.HEADER_LEN_V1 + 2  # pymavlink's initial state
        rx.have_prefix_error = False

    def parse_datagram(self, data: bytes) -> list[Any]:
        """Valid messages in one datagram; everything else is counted and dropped. Never raises."""
        good: list[Any] = []
        try:
            parsed = self._rx.parse_buffer(data) or []
        except Exception as exc:  # noqa: BLE001 - pymavlink raises on some malformed input even in robust mode
            self.counters.bad_data += 1
            self._rate_log.warn("parse_error", f"{self.name} link: parser error {type(exc).__name__}: {exc}")
            parsed = []
        for msg in parsed:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                reason = str(getattr(msg, "reason", ""))
                if "unknown MAVLink message ID" in reason:
                    self.counters.unknown_message += 1
                else:
                    self.counters.bad_data += 1
                self._rate_log.warn("bad_data", f"{self.name} link: dropped bad data ({reason or 'no reason'})")
            elif kind == "UNKNOWN" or msg.get_msgId() < 0:
                self.counters.unknown_message += 1
                self._rate_log.warn("unknown", f"{self.name} link: dropped unknown message id {msg.get_msgId()}")
            else:
                good.append(msg)
        self._reset_parser()
        return good

    def read_datagrams(self, max_datagrams: int = MAX_DATAGRAMS_PER_POLL) -> list[tuple[bytes, tuple[str, int], float | None]]:
        """Raw datagrams waiting on the socket (bounded), oldest first, without parsing them: (data, sender,
        kernel arrival time in CLOCK_REALTIME seconds, or None without :meth:`enable_receive_timestamps`)."""
        out: list[tuple[bytes, tuple[str, int], float | None]] = []
        sock = self.sock
        stamped = self._rx_timestamps
        for _ in range(max_datagrams):
            try:
                if stamped:
                    data, ancillary, _flags, addr = sock.recvmsg(65535, _ANCILLARY_BYTES)
                else:
                    data, addr = sock.recvfrom(65535)
            except BlockingIOError:
                break
            except OSError as exc:  # e.g. ECONNREFUSED reported for an earlier send
                if exc.errno not in (errno.ECONNREFUSED, errno.EAGAIN):
                    self.counters.socket_error += 1
                continue
            arrival: float | None = None
            if stamped:
                for level, kind, payload in ancillary:
                    if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                        sec, nsec = _TIMESPEC.unpack_from(payload)
                        arrival = sec + nsec * 1e-9
            out.append((data, addr, arrival))
        return out

    def accept(self, data: bytes, addr: tuple[str, int]) -> list[Any]:
        """The valid messages of one datagram from ``addr``; a datagram with any valid frame makes ``addr`` the peer."""
        msgs = self.parse_datagram(data)
        if msgs:
            self.peer = (addr[0], int(addr[1]))
            self.messages_in += len(msgs)
        return msgs

    def receive(self) -> list[Any]:
        """Drain the socket (bounded) and return the valid messages, learning the peer address."""
        out: list[Any] = []
        for data, addr, _ in self.read_datagrams():
            out.extend(self.accept(data, addr))
        return out

    def send(self, msg: Any) -> None:
        """Encode with this vehicle's sysid/compid and the running sequence number, send to the peer."""
        self.send_many([msg])

    def send_many(self, msgs: list[Any]) -> None:
        """Several frames in one datagram (one syscall); MAVLink receivers parse frame after frame. Each item is
        a pymavlink message or a :class:`~sitl_peg.link.fastpack.Frame`. Frames that would make a datagram longer
        than :data:`MAX_DATAGRAM_BYTES` go in the next one (MAVSDK reads at most that much of each datagram)."""
        if self.peer is None or not msgs:
            return
        tx = self._tx
        parts: list[bytes] = []
        size = 0
        for msg in msgs:
            if type(msg) is Frame:  # precompiled packer, same sequence counter
                frame = msg.packer.frame(tx.seq, tx.srcSystem, tx.srcComponent, msg.values)
            else:
                frame = msg.pack(tx)
            tx.seq = (tx.seq + 1) % 256
            if size + len(frame) > MAX_DATAGRAM_BYTES and parts:
                self._send_datagram(b"".join(parts), len(parts))
                parts, size = [], 0
            parts.append(frame)
            size += len(frame)
        self._send_datagram(b"".join(parts), len(parts))

    def _send_datagram(self, data: bytes, frames: int) -> None:
        try:
            self.sock.sendto(data, self.peer)  # type: ignore[arg-type]
            self.messages_out += frames
        except OSError as exc:
            if exc.errno not in (errno.ECONNREFUSED, errno.EAGAIN, errno.ENOBUFS):
                self.counters.socket_error += 1
                self._rate_log.warn("send", f"{self.name} link: send to {self.peer} failed: {exc}")
