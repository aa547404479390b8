"""Terminal scoreboard: one live status line (redrawn in place on a TTY, a line every few seconds
otherwise), event messages, and the final table. Pure formatting over the referee's snapshot."""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TextIO

from sitl_peg.orchestrator.sinks import NullSink
from sitl_peg.vocabulary import Role


def _f(x: Any, fmt: str = ".1f") -> str:
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        return "-" if (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)
    return str(x)


def format_status_line(
    t_s: float, snap: Mapping[str, Any], distances_m: Mapping[str, float], solver: Mapping[str, Mapping[str, Any]]
) -> str:
    """``t  set/game  points  games  sets  distances  solver health`` in one line."""
    pts, games, sets = snap.get("points", {}), snap.get("games", {}), snap.get("sets", {})
    dist = " ".join(f"{n}:{_f(d)}m" for n, d in distances_m.items())
    health = " ".join(
        f"{n}:{s.get('status', '-')}/{_f(s.get('solve_ms_p50', math.nan))}ms/fb{s.get('fallbacks', 0)}"
        for n, s in solver.items()
    )
    return (
        f"t={t_s:7.1f}s set {snap.get('set', '-')} game {snap.get('game', '-')} | "
        f"points P{pts.get('pursuer', 0)}-E{pts.get('evader', 0)} "
        f"games P{games.get('pursuer', 0)}-E{games.get('evader', 0)} "
        f"sets P{sets.get('pursuer', 0)}-E{sets.get('evader', 0)} | d {dist} | {health}"
    )


def format_final_table(result: Any) -> str:
    """The final table: score, outcome, and per-vehicle solver/schedule statistics."""
    snap = result.scoreboard
    lines = [
        f"== {result.mission}: winner {snap.get('winner') or 'none'} ({result.end_reason})"
        + ("  [ABORTED]" if result.aborted else ""),
        f"sets      pursuer {snap['sets']['pursuer']}  evader {snap['sets']['evader']}",
        f"games     played {snap.get('games_played', 0)}  voided {snap.get('games_voided', 0)}",
        f"points    pursuer {snap['time_points_total']['pursuer']}  evader {snap['time_points_total']['evader']}"
        f"  (total time-points)",
        f"breaches  pursuer {snap['breaches']['pursuer']}  evader {snap['breaches']['evader']}",
    ]
    for i, s in enumerate(snap.get("set_history", []), 1):
        lines.append(f"set {i}: {s}")
    header = (
        f"{'vehicle':<14}{'role':<9}{'decisions':>10}{'fallbk':>7}{'fail':>5}{'late':>5}"
        f"{'solve p50':>10}{'p99 ms':>8}{'latency p50 ms':>15}"
    )
    lines.append(header)
    for name, v in result.vehicles.items():
        lines.append(
            f"{name:<14}{v['role']:<9}{v['decisions']:>10}{v['fallbacks']:>7}{v['failures']:>5}{v['late_plans']:>5}"
            f"{_f(v['solve_ms_p50'], '.2f'):>10}{_f(v['solve_ms_p99'], '.2f'):>8}{_f(v['latency_ms_p50'], '.1f'):>15}"
        )
    k = result.speed_factor
    lines.append(f"fleet {result.fleet}, clock {result.clock}, judged from {result.judge}, speed factor "
                 f"{'max' if k == math.inf else format(k, 'g')}")  # fmt: skip
    if result.off_schedule:
        lines.append("OFF SCHEDULE: " + "; ".join(result.schedule.get("reasons", [])))
    if result.faults:
        lines.append("faults: " + "; ".join(f"{f['t_s']:.1f}s {f['reason']}" for f in result.faults))
    lines.append(f"sim {result.sim_duration_s:.1f} s in {result.wall_duration_s:.1f} s wall")
    if result.log_path:
        lines.append(f"log: {result.log_path}")
    if result.result_path:
        lines.append(f"result: {result.result_path}")
    return "\n".join(lines)


class Scoreboard:
    def __init__(
        self,
        mission: str,
        names: Sequence[str],
        roles: Mapping[str, Role],
        quiet: bool = False,
        stream: TextIO | None = None,
        refresh_wall_s: float = 0.5,
    ) -> None:
        self.mission = mission
        self.names = list(names)
        self.roles = dict(roles)
        self.quiet = quiet
        self.stream = stream or sys.stdout
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.refresh_wall_s = refresh_wall_s if self.tty else 5.0
        self._last_draw = -math.inf
        self._line_open = False
        self._line = ""
        self._pending: tuple[Any, ...] | None = None  # arguments of the newest update, formatted when needed
        self.mark = ""  # shown at the start of every status line once set (e.g. "OFF SCHEDULE")

    @property
    def last_line(self) -> str:
        """The status line of the newest :meth:`update` (formatted on demand: updates come at the referee
        rate, lines are drawn at most every ``refresh_wall_s``)."""
        if self._pending is not None:
            t_s, snap, distances_m, solver = self._pending
            line = format_status_line(t_s, snap, distances_m, solver() if callable(solver) else solver)
            self._line = f"[{self.mark}] {line}" if self.mark else line
            self._pending = None
        return self._line

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (ValueError, OSError):  # stream closed at shutdown
            pass

    def update(
        self,
        t_s: float,
        snap: Mapping[str, Any],
        distances_m: Mapping[str, float],
        solver: Mapping[str, Mapping[str, Any]] | Callable[[], Mapping[str, Mapping[str, Any]]],
    ) -> None:
        """New state; ``solver`` may be a function giving the solver health, called only when a line is drawn."""
        self._pending = (t_s, snap, distances_m, solver)
        if self.quiet:
            return
        now = time.monotonic()
        if now - self._last_draw < self.refresh_wall_s:
            return
        self._last_draw = now
        if self.tty:
            self._write("\r\x1b[2K" + self.last_line)
            self._line_open = True
        else:
            self._write(self.last_line + "\n")

    def message(self, text: str, level: str = "info") -> None:
        if self.quiet and level == "info":
            return
        prefix = "" if level == "info" else f"{level.upper()}: "
        self._write(("\r\x1b[2K" if self._line_open else "") + prefix + text + "\n")
        self._line_open = False

    def final(self, result: Any) -> None:
        if self._line_open:
            self._write("\n")
            self._line_open = False
        self._write(format_final_table(result) + "\n")


class ScoreboardSink(NullSink):
    """The terminal scoreboard as a run sink (see :mod:`sitl_peg.orchestrator.sinks`): the live status line with
    each vehicle's solver health, game/set/match and breach lines, the run's text lines, off-schedule warnings
    (also marked on the status line), and the final table."""

    def __init__(self, scoreboard: Scoreboard) -> None:
        self.board = scoreboard
        self._solve_ms: dict[str, deque[float]] = {}
        self._health: dict[str, dict[str, Any]] = {}
        self._distances: dict[str, float] = {}
        self.off_schedule: list[str] = []

    def on_decision(self, e: Any) -> None:
        times = self._solve_ms.setdefault(e.vehicle, deque(maxlen=100))
        times.append(e.solve_s * 1e3)
        h = self._health.setdefault(e.vehicle, {"fallbacks": 0, "late": 0})
        h["status"] = e.decision.stats.status
        h["fallbacks"] += 1 if e.decision.stats.fallback else 0
        h["late"] += 1 if e.late else 0

    def _solver(self) -> dict[str, dict[str, Any]]:
        out = {}
        for name, h in self._health.items():
            times = sorted(self._solve_ms.get(name, ()))
            out[name] = {**h, "solve_ms_p50": times[len(times) // 2] if times else math.nan}
        return out

    def on_referee(self, e: Any) -> None:
        up = e.update
        for b in up.breaches:
            self.board.message(f"breach: {b.vehicle} {b.depth_m:.2f} m outside ({b.action})", "warning")
        for ev in up.events:
            kind = getattr(ev.kind, "value", ev.kind)
            if kind in ("game_point", "set", "match", "game_void"):
                side = getattr(ev.side, "value", ev.side)
                self.board.message(f"{kind}: {side or '-'} {ev.detail}")
        if up.distances_m:
            self._distances = dict(up.distances_m)
        self.board.update(up.t_s, e.snapshot, self._distances, self._solver)

    def on_text(self, e: Any) -> None:
        self.board.message(e.text, e.level)

    def on_schedule_warning(self, e: Any) -> None:
        self.off_schedule.append(f"{e.vehicle}: {e.what}")
        self.board.mark = "OFF SCHEDULE"
        self.board.message(f"OFF SCHEDULE at t={e.t_s:.1f} s: {e.vehicle}: {e.what}", "warning")
