"""Link faults inside the vehicle (fault injection): loss, bursts, latency/jitter and outages per direction, on the
API and GCS links, in sim time (so a lockstep run repeats exactly).

The decisions come from :class:`sitl_peg.faults.LinkDirection` (uplink: datagrams to the vehicle, downlink: from
it). A delayed datagram waits here and goes out (downlink) or is acted on (uplink) at the first physics step at or
after its due time. Only the partner's datagrams are impaired; a stranger's are dropped by the endpoint anyway.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from typing import Any

from sitl_peg.faults import VehicleFaults


class LinkImpairment:
    """Holds the delayed datagrams of every impaired endpoint; ``clock()`` is the vehicle's sim time."""

    def __init__(self, faults: VehicleFaults, clock: Callable[[], float]) -> None:
        self.faults = faults
        self.clock = clock
        self._out: list[tuple[float, int, Any, bytes, int]] = []
        self._in: list[tuple[float, int, Any, bytes, tuple[str, int]]] = []
        self._seq = 0

    def outgoing(self, ep: Any, data: bytes, frames: int = 1) -> bool:
        """True: send ``data`` now; False: dropped, or kept to be sent when due (by :meth:`release`)."""
        t = self.clock()
        d = self.faults.downlink.decide(t)
        if d is None:
            return False
        if d <= 0.0:
            return True
        self._seq += 1
        heapq.heappush(self._out, (t + d, self._seq, ep, data, frames))
        return False

    def incoming(self, ep: Any, data: bytes, addr: tuple[str, int]) -> bool:
        """True: act on the datagram now; False: dropped, or kept until due (:meth:`release` returns it then)."""
        t = self.clock()
        d = self.faults.uplink.decide(t)
        if d is None:
            return False
        if d <= 0.0:
            return True
        self._seq += 1
        heapq.heappush(self._in, (t + d, self._seq, ep, data, addr))
        return False

    def pending(self) -> bool:
        return bool(self._out or self._in)

    def release(self, t_s: float) -> list[tuple[Any, bytes, tuple[str, int]]]:
        """Send the delayed output due by ``t_s``; return the delayed input due by then (oldest first)."""
        out = self._out
        while out and out[0][0] <= t_s + 1e-9:
            _, _, ep, data, frames = heapq.heappop(out)
            ep.send_raw(data, frames)
        due = []
        inp = self._in
        while inp and inp[0][0] <= t_s + 1e-9:
            _, _, ep, data, addr = heapq.heappop(inp)
            due.append((ep, data, addr))
        return due
