"""One UDP MAVLink 2 endpoint of a vehicle: a non-blocking socket, a pymavlink parser with bad-input
accounting, one partner address, optional MAVLink 2 signing and bounded work per poll.

Ownership: each link has exactly one partner endpoint, PX4 SITL's fixed remote port by default (API link to
127.0.0.1:14540+I, GCS link to 127.0.0.1:14550; overridable). Datagrams from any other address are counted in
``foreign_sender`` and dropped unread, so no other process can steer the link's output or command the vehicle
through it. ``learn_peer`` (for ``udpout://`` clients, which send first from a port of their own) makes the
first sender of a valid frame the partner, once; it is never re-targeted after that.

Signing (``signing_key``): every frame sent is signed (:mod:`sitl_peg.link.signing`); only correctly signed,
fresh frames from the partner are parsed, the rest are counted (``unsigned``, ``bad_signature``) and dropped.

Flood limits: a poll reads at most ``PollBudget`` datagrams, bytes and wall time from the socket (the rest
waits in the kernel, which drops what overflows its buffer); a datagram is parsed for at most
``MAX_FRAMES_PER_DATAGRAM`` frames and a poll for at most ``PollBudget.max_frames`` (the rest is counted in
``flood_dropped``). Replies to requests go through a byte budget per wall second (``REPLY_BYTES_PER_S``;
beyond it they are dropped and counted in ``replies_dropped``); every datagram sent stays under
``MAX_DATAGRAM_BYTES``.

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

from sitl_peg.link import signing as sg
from sitl_peg.link.fastpack import Frame

log = logging.getLogger("sitl_peg.link")

MAX_DATAGRAMS_PER_POLL = 64  # bounds the work one poll can do under a flood
MAX_BYTES_PER_POLL = 16 * 1024
MAX_FRAMES_PER_POLL = 256
MAX_POLL_WALL_S = 0.002
MAX_FRAMES_PER_DATAGRAM = 64  # MAVSDK sends a few frames per datagram; a datagram packed with thousands is a flood
MAX_DATAGRAM_BYTES = 1400  # every datagram sent fits an Ethernet MTU (and never reaches the 64 kB UDP limit)
REPLY_BYTES_PER_S = 64 * 1024  # replies to requests (acks, parameters, mission items, pings) per wall second
REPLY_BURST_BYTES = 16 * 1024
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
    setpoint_waits_timed_out: int = 0  # lockstep grants whose named setpoint did not arrive in time (stepped anyway)
    foreign_sender: int = 0  # datagram from an address that is not the link's partner (dropped unread)
    unsigned: int = 0  # frame without a signature on a signing link
    bad_signature: int = 0  # frame with a wrong signature, or a replayed/stale timestamp
    flood_dropped: int = 0  # frames beyond the per-datagram or per-poll frame budget
    replies_dropped: int = 0  # replies beyond the reply byte budget

    def as_dict(self) -> dict[str, int]:
        return {f.name: int(getattr(self, f.name)) for f in fields(self)}

    def total(self) -> int:
        return sum(self.as_dict().values())


class RateLimitedLog:
    """Logs a warning for a key at most once per ``period_wall_s``, and at most ``global_per_s`` warnings per wall
    second over every key together (a burst of ``global_burst``); each line says how many were suppressed, so a
    flood of different bad inputs cannot flood the log either."""

    def __init__(self, logger: logging.Logger, period_wall_s: float = 2.0, global_per_s: float = 1.0,
                 global_burst: float = 10.0) -> None:  # fmt: skip
        self._log = logger
        self._period = period_wall_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._rate = global_per_s
        self._burst = global_burst
        self._tokens = global_burst
        self._tokens_t = time.monotonic()
        self._global_suppressed = 0
        self.lines = 0

    def warn(self, key: str, message: str) -> None:
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self._period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        self._tokens = min(self._burst, self._tokens + (now - self._tokens_t) * self._rate)
        self._tokens_t = now
        if self._tokens < 1.0:
            self._global_suppressed += 1
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        self._tokens -= 1.0
        extra = self._suppressed.pop(key, 0)
        others = self._global_suppressed
        self._global_suppressed = 0
        self._last[key] = now
        suffix = f" (+{extra} similar suppressed)" if extra else ""
        if others:
            suffix += f" (+{others} warnings suppressed by the global limit)"
        self.lines += 1
        self._log.warning("%s%s", message, suffix)


class _ByteBucket:
    """A token bucket of bytes per wall second."""

    def __init__(self, rate_bps: float, burst: float) -> None:
        self.rate, self.burst = rate_bps, burst
        self.tokens = burst
        self.t = time.monotonic()

    def take(self, n: int) -> bool:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens < n:
            return False
        self.tokens -= n
        return True


class MavlinkEndpoint:
    """A UDP socket bound to ``bind_host:local_port`` that talks to one partner (see the module docstring).

    ``remote`` is the partner (PX4's fixed SITL target); with ``learn_peer`` and no ``remote`` the first sender
    of a valid frame becomes the partner, once.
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
        *,
        learn_peer: bool = False,
        signing_key: bytes | None = None,
        link_id: int = 0,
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
        self.learn_peer = learn_peer and remote is None
        self._tx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        self.signer = sg.Signer(signing_key, link_id) if signing_key is not None else None
        self.verifier = sg.Verifier(signing_key) if signing_key is not None else None
        self.messages_in = 0
        self.messages_out = 0
        self._rx_timestamps = False
        self._frames_this_poll = 0
        self._replies = _ByteBucket(REPLY_BYTES_PER_S, REPLY_BURST_BYTES)
        #: a link impairment (fault injection) or None; see :class:`sitl_peg.link.impair.LinkImpairment`
        self.impairment: Any = None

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

    def _limit_frames(self, data: bytes) -> bytes:
        """At most MAX_FRAMES_PER_DATAGRAM frames of a datagram, and no more than the poll's frame budget."""
        allowed = min(MAX_FRAMES_PER_DATAGRAM, MAX_FRAMES_PER_POLL - self._frames_this_poll)
        if allowed <= 0:
            self.counters.flood_dropped += max(1, sg.count_frames(data, 1 << 16))
            self._rate_log.warn("flood", f"{self.name} link: frame budget of this poll spent, datagram dropped")
            return b""
        n = sg.count_frames(data, allowed + 1)
        if n > allowed:
            total = sg.count_frames(data, 1 << 16)
            self.counters.flood_dropped += total - allowed
            self._rate_log.warn("flood", f"{self.name} link: datagram of {total} frames, only {allowed} parsed")
            data = sg.frames_prefix(data, allowed)
            n = allowed
        self._frames_this_poll += n
        return data

    def parse_datagram(self, data: bytes) -> list[Any]:
        """Valid messages in one datagram (bounded, verified when signing); everything else is counted and
        dropped. Never raises."""
        data = self._limit_frames(data)
        if not data:
            return []
        if self.verifier is not None:
            v = self.verifier
            unsigned, bad = v.unsigned, v.bad_signature + v.replayed
            data, dropped = v.filter(data)
            if dropped:
                self.counters.unsigned += v.unsigned - unsigned
                self.counters.bad_signature += v.bad_signature + v.replayed - bad
                self._rate_log.warn("signing", f"{self.name} link: dropped {dropped} unsigned or badly signed frame(s)")
            if not data:
                return []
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
        """Raw datagrams waiting on the socket (bounded in count, bytes and wall time), oldest first, without
        parsing them: (data, sender, kernel arrival time in CLOCK_REALTIME seconds, or None without
        :meth:`enable_receive_timestamps`). Starts a new poll's frame budget."""
        out: list[tuple[bytes, tuple[str, int], float | None]] = []
        sock = self.sock
        stamped = self._rx_timestamps
        self.new_poll()
        nbytes = 0
        t_end = time.monotonic() + MAX_POLL_WALL_S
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
            nbytes += len(data)
            if nbytes >= MAX_BYTES_PER_POLL or time.monotonic() > t_end:
                break
        return out

    def new_poll(self) -> None:
        """Start a new poll's frame budget (reading the socket does; so does each in-process datagram)."""
        self._frames_this_poll = 0

    def owns(self, addr: tuple[str, int]) -> bool:
        """Whether ``addr`` is this link's partner (or may become it: ``learn_peer`` before the first frame)."""
        peer = self.peer
        if peer is None:
            return self.learn_peer
        return addr[0] == peer[0] and int(addr[1]) == peer[1]

    def accept(self, data: bytes, addr: tuple[str, int]) -> list[Any]:
        """The valid messages of one datagram from ``addr``; a datagram from anyone but the partner is counted
        and dropped unread (with ``learn_peer``, the first sender of a valid frame becomes the partner)."""
        if not self.owns(addr):
            self.counters.foreign_sender += 1
            partner = f"{self.peer[0]}:{self.peer[1]}" if self.peer else "not chosen yet"
            self._rate_log.warn("foreign", f"{self.name} link: dropped a datagram from {addr[0]}:{addr[1]} (partner {partner})")
            return []
        msgs = self.parse_datagram(data)
        if msgs:
            if self.peer is None:
                self.peer = (addr[0], int(addr[1]))
                self.learn_peer = False
            self.messages_in += len(msgs)
        return msgs

    def receive(self) -> list[Any]:
        """Drain the socket (bounded) and return the valid messages from the partner."""
        out: list[Any] = []
        for data, addr, _ in self.read_datagrams():
            out.extend(self.accept(data, addr))
        return out

    def send(self, msg: Any) -> None:
        """Encode with this vehicle's sysid/compid and the running sequence number, send to the peer."""
        self.send_many([msg])

    def send_many(self, msgs: list[Any], reply: bool = False) -> None:
        """Frames in as few datagrams as fit MAX_DATAGRAM_BYTES (one syscall each); MAVLink receivers parse frame
        after frame. Each item is a pymavlink message or a :class:`~sitl_peg.link.fastpack.Frame`. ``reply``:
        the frames answer requests and go through the reply byte budget (dropped and counted beyond it)."""
        if self.peer is None or not msgs:
            return
        tx = self._tx
        signer = self.signer
        parts = []
        for msg in msgs:
            if type(msg) is Frame:  # precompiled packer, same sequence counter
                frame = msg.packer.frame(tx.seq, tx.srcSystem, tx.srcComponent, msg.values)
            else:
                frame = msg.pack(tx)
            tx.seq = (tx.seq + 1) % 256
            if signer is not None:
                signed = signer.sign(frame)
                if signed is None:
                    continue
                frame = signed
            parts.append(frame)
        if reply:
            kept = []
            for f in parts:
                if self._replies.take(len(f)):
                    kept.append(f)
                else:
                    self.counters.replies_dropped += 1
            if len(kept) < len(parts):
                self._rate_log.warn("replies", f"{self.name} link: reply budget of {REPLY_BYTES_PER_S} B/s spent, replies dropped")
            parts = kept
        batch: list[bytes] = []
        size = 0
        for f in parts:
            if batch and size + len(f) > MAX_DATAGRAM_BYTES:
                self._send_datagram(b"".join(batch), len(batch))
                batch, size = [], 0
            batch.append(f)
            size += len(f)
        if batch:
            self._send_datagram(b"".join(batch), len(batch))

    def _send_datagram(self, data: bytes, frames: int) -> None:
        imp = self.impairment
        if imp is not None and not imp.outgoing(self, data, frames):
            return  # dropped or delayed by the fault injection (it sends a delayed datagram itself later)
        self.send_raw(data, frames)

    def send_raw(self, data: bytes, frames: int = 1) -> None:
        peer = self.peer
        if peer is None:
            return
        try:
            self.sock.sendto(data, peer)
            self.messages_out += frames
        except OSError as exc:
            if exc.errno not in (errno.ECONNREFUSED, errno.EAGAIN, errno.ENOBUFS):
                self.counters.socket_error += 1
                self._rate_log.warn("send", f"{self.name} link: send to {peer} failed: {exc}")
