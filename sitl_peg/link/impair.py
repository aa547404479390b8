"""Link faults inside the vehicle (fault injection): loss, bursts, latency/jitter and outages per direction, on the
API and GCS links, decided in sim time (so a lockstep run repeats exactly).

The decisions come from :class:`sitl_peg.faults.LinkDirection` (uplink: datagrams to the vehicle, downlink: from
it). A delayed datagram waits here and goes out (downlink) or is acted on (uplink) at the first physics step at or
after its due sim time, or once as much wall time has passed while sim time stood still (lockstep between grants,
when the orchestrator waits for an answer before it grants more time). So a run is exactly repeatable whenever sim
time runs at least as fast as wall time while a datagram waits. Only the partner's datagrams are impaired; a
stranger's are dropped by the endpoint anyway.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from sitl_peg.faults import VehicleFaults


class LinkImpairment:
    """Holds the delayed datagrams of every impaired endpoint; ``clock()`` is the vehicle's sim time."""

    def __init__(self, faults: VehicleFaults, clock: Callable[[], float]) -> None:
        self.faults = faults
        self.clock = clock
        # (due sim s, due wall s, seq, endpoint, data, frames or sender address)
        self._out: list[tuple[float, float, int, Any, bytes, int]] = []
        self._in: list[tuple[float, float, int, Any, bytes, tuple[str, int]]] = []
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
        self._out.append((t + d, time.monotonic() + d, self._seq, ep, data, frames))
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
        self._in.append((t + d, time.monotonic() + d, self._seq, ep, data, addr))
        return False

    def pending(self) -> bool:
        return bool(self._out or self._in)

    def next_wall_due_s(self) -> float:
        return min([item[1] for item in self._out] + [item[1] for item in self._in], default=math.inf)

    def release(self, t_s: float, wall_s: float | None = None) -> list[tuple[Any, bytes, tuple[str, int]]]:
        """Send the delayed output due by sim time ``t_s`` (or wall time ``wall_s``); return the delayed input due by
        then, in the order it arrived."""
        wall = time.monotonic() if wall_s is None else wall_s
        if self._out:
            keep = []
            for item in self._out:
                if item[0] <= t_s + 1e-9 or item[1] <= wall:
                    item[3].send_raw(item[4], item[5])
                else:
                    keep.append(item)
            self._out = keep
        due = []
        if self._in:
            keep_in = []
            for it in self._in:
                if it[0] <= t_s + 1e-9 or it[1] <= wall:
                    due.append((it[3], it[4], it[5]))
                else:
                    keep_in.append(it)
            self._in = keep_in
        return due
