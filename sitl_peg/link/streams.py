"""Telemetry stream schedule of one link, in simulated time, changeable by SET_MESSAGE_INTERVAL.

PX4 semantics for MAV_CMD_SET_MESSAGE_INTERVAL: interval_us > 0 sets the period, -1 stops the stream,
0 restores the default. Only messages the vehicle can produce are accepted.
"""

from __future__ import annotations

import math


class StreamSchedule:
    """Message id -> period (sim s) and next due time (sim s)."""

    def __init__(self, default_rates_hz: dict[int, float], available: set[int] | None = None) -> None:
        for msgid, hz in default_rates_hz.items():
            if not (math.isfinite(hz) and hz >= 0):
                raise ValueError(f"stream rate for message {msgid} must be a finite rate >= 0 Hz, got {hz!r}")
        self._defaults = {m: (1.0 / hz if hz > 0 else None) for m, hz in default_rates_hz.items()}
        self._available = set(available) if available is not None else set(default_rates_hz)
        self._available |= set(default_rates_hz)
        self._period: dict[int, float | None] = dict(self._defaults)
        self._next: dict[int, float] = {m: 0.0 for m in self._period}
        self._next_any = self._earliest()

    def _earliest(self) -> float:
        due = [self._next[m] for m, period in self._period.items() if period is not None]
        return min(due) if due else math.inf

    def next_due_s(self) -> float:
        """Sim time at which the next message is due (inf when every stream is stopped)."""
        return self._next_any

    def is_available(self, msgid: int) -> bool:
        return msgid in self._available

    def period_s(self, msgid: int) -> float | None:
        return self._period.get(msgid)

    def set_interval_us(self, msgid: int, interval_us: float, now_s: float) -> bool:
        """Apply SET_MESSAGE_INTERVAL; False if the message cannot be streamed or the interval is invalid."""
        if msgid not in self._available or not math.isfinite(interval_us):
            return False
        if interval_us == -1:
            self._period[msgid] = None
        elif interval_us == 0:
            self._period[msgid] = self._defaults.get(msgid)
        elif interval_us > 0:
            self._period[msgid] = max(interval_us * 1e-6, 1e-3)  # at most 1 kHz
        else:
            return False
        period = self._period[msgid]
        # the stream stays on its period's grid from boot (not phased to the request's arrival): the same stream
        # comes at the same sim times whenever the request came
        self._next[msgid] = now_s if period is None else math.ceil(now_s / period - 1e-9) * period
        self._next_any = self._earliest()
        return True

    def due(self, now_s: float) -> list[int]:
        """Messages due at ``now_s``; each is rescheduled one period later (never in a burst to catch up)."""
        out: list[int] = []
        if now_s + 1e-9 < self._next_any:
            return out
        for msgid, period in self._period.items():
            if period is None:
                continue
            nxt = self._next[msgid]
            if now_s + 1e-9 >= nxt:
                out.append(msgid)
                nxt += period
                self._next[msgid] = nxt if nxt > now_s else now_s + period
        self._next_any = self._earliest()
        return out
