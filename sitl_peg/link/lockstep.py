"""The vehicle's end of the lockstep clock channel (wire format and semantics: :mod:`sitl_peg.link.clock`).

A non-blocking UDP socket bound to any free port on 127.0.0.1. It sends HELLO to the orchestrator's port,
takes GRANTs only from that address and answers each with REACHED. Everything else that arrives (another
sender, a datagram that does not decode, a message other than GRANT, a grant for another system) is counted
in :class:`~sitl_peg.link.endpoint.RejectCounters` and dropped.
"""

from __future__ import annotations

import errno
import logging
import socket
from collections.abc import Sequence

from sitl_peg.link.clock import (
    ClockDecodeError,
    ClockFlags,
    Grant,
    Hello,
    Reached,
    decode,
    encode_hello,
    encode_reached,
)
from sitl_peg.link.endpoint import RateLimitedLog, RejectCounters

log = logging.getLogger("sitl_peg.link")

MAX_CLOCK_DATAGRAMS_PER_POLL = 64


class LockstepClockEndpoint:
    """Clock socket of one vehicle; the orchestrator listens on 127.0.0.1:``orchestrator_port``."""

    def __init__(
        self,
        orchestrator_port: int,
        system_id: int,
        counters: RejectCounters,
        rate_log: RateLimitedLog | None = None,
        bind_host: str = "127.0.0.1",
    ) -> None:
        if not 1 <= orchestrator_port <= 65535:
            raise ValueError(f"lockstep port must be in 1..65535, got {orchestrator_port}")
        self.system_id = system_id
        self.counters = counters
        self._rate_log = rate_log or RateLimitedLog(log)
        self.peer: tuple[str, int] = ("127.0.0.1", orchestrator_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            self.sock.bind((bind_host, 0))
        except OSError as exc:
            self.sock.close()
            raise OSError(exc.errno, f"lockstep clock: cannot bind UDP {bind_host}:0: {exc.strerror}") from exc
        self.granted = False  # a first GRANT has arrived (HELLO stops then)
        self.grants = 0
        self.hellos_sent = 0

    @property
    def local_port(self) -> int:
        return int(self.sock.getsockname()[1])

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    def _send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.peer)
        except OSError as exc:
            if exc.errno not in (errno.ECONNREFUSED, errno.EAGAIN, errno.ENOBUFS):
                self.counters.socket_error += 1
                self._rate_log.warn("clock_send", f"lockstep clock: send to {self.peer} failed: {exc}")

    def send_hello(self, t_us: int) -> None:
        self._send(encode_hello(Hello(sysid=self.system_id, t_us=t_us)))
        self.hellos_sent += 1

    def send_reached(
        self,
        seq: int,
        t_us: int,
        steps: int,
        flags: ClockFlags,
        position_ned_m: Sequence[float],
        velocity_ned_mps: Sequence[float],
        attitude_q_wxyz: Sequence[float],
        body_rates_frd_radps: Sequence[float],
        acceleration_ned_mps2: Sequence[float],
    ) -> None:
        p, v, q, w, a = position_ned_m, velocity_ned_mps, attitude_q_wxyz, body_rates_frd_radps, acceleration_ned_mps2
        self._send(
            encode_reached(
                Reached(
                    seq=seq, sysid=self.system_id, t_us=t_us, steps=steps, flags=flags,
                    position_ned_m=(float(p[0]), float(p[1]), float(p[2])),
                    velocity_ned_mps=(float(v[0]), float(v[1]), float(v[2])),
                    attitude_q_wxyz=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                    body_rates_frd_radps=(float(w[0]), float(w[1]), float(w[2])),
                    acceleration_ned_mps2=(float(a[0]), float(a[1]), float(a[2])),
                )
            )
        )  # fmt: skip

    def receive(self) -> list[Grant]:
        """The valid GRANTs waiting on the socket (bounded per call), oldest first."""
        out: list[Grant] = []
        for _ in range(MAX_CLOCK_DATAGRAMS_PER_POLL):
            try:
                data, addr = self.sock.recvfrom(4096)
            except BlockingIOError:
                break
            except OSError as exc:  # e.g. ECONNREFUSED for a HELLO sent before the orchestrator bound its port
                if exc.errno not in (errno.ECONNREFUSED, errno.EAGAIN):
                    self.counters.socket_error += 1
                continue
            if (addr[0], int(addr[1])) != self.peer:
                self.counters.clock_foreign += 1
                self._rate_log.warn("clock_foreign", f"lockstep clock: dropped a datagram from {addr}, not {self.peer}")
                continue
            try:
                msg = decode(data)
            except ClockDecodeError as exc:
                self.counters.clock_invalid += 1
                self._rate_log.warn("clock_invalid", f"lockstep clock: dropped a datagram: {exc}")
                continue
            if not isinstance(msg, Grant):
                self.counters.clock_invalid += 1
                self._rate_log.warn("clock_invalid", f"lockstep clock: dropped a {type(msg).__name__}, only GRANT is taken")
                continue
            if msg.sysid not in (0, self.system_id):
                self.counters.wrong_target += 1
                self._rate_log.warn("clock_target", f"lockstep clock: dropped a GRANT for system {msg.sysid}")
                continue
            self.granted = True
            self.grants += 1
            out.append(msg)
        return out
