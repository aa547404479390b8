"""A run sink that turns one match's typed events into result rows: one per game, one for the match.

Per game (from the referee's updates and the guidance decisions between its start and its end):

- ``time_to_first_capture_s``: sim time from the game's start to the first time-point the pursuers win (the
  closest pursuer within the capture radius at a scoring tick); NaN when the pursuers won none;
- ``closest_approach_m``: the smallest closest-pursuer distance over the game's referee updates (one per control
  tick, judged from truth);
- ``pursuer_separation_min_m``: the least distance between two pursuers over the simulator's truth samples while
  the game is played (NaN with one pursuer, or without truth: ``--connect``);
- time-points of each side and the pursuers' share, breaches of each side, the winner and why;
- per side: decisions, fallbacks, solve time p50/p99 and total (wall seconds of ``decide()`` in the worker that
  ran it, as the match loop measures it: it grows when other jobs load the machine) and, on the direct fleet, the
  decisions' CPU time p50/p99 and total (``cpu_by_decision``, filled by the worker's timing wrapper: independent of
  the load).

Per match: the same, summed or pooled over its games; ``time_to_first_capture_s`` is the play time (game time only,
repositioning excluded) from the first game's start to the first capture of the match.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sitl_peg.game.match import RefereePhase
from sitl_peg.game.scoring import ScoreEventKind
from sitl_peg.orchestrator.sinks import DecisionMade, NullSink, RefereeUpdated, RunStarted, TruthSampled
from sitl_peg.vocabulary import Role

SIDES: tuple[str, ...] = (Role.PURSUER.value, Role.EVADER.value)


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if values else math.nan


@dataclass
class _Side:
    decisions: int = 0
    fallbacks: int = 0
    solve_s: list[float] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)

    def add(self, e: DecisionMade, cpu_s: float | None) -> None:
        self.decisions += 1
        self.solve_s.append(float(e.solve_s))
        if cpu_s is not None:
            self.cpu_s.append(float(cpu_s))
        if e.decision.stats.fallback:
            self.fallbacks += 1


@dataclass
class _Game:
    number: int  # 1-based, in the match (voided games count)
    set_index: int  # 0-based
    game_index: int  # 0-based, in the set
    t0_s: float
    t1_s: float = math.nan
    winner: str | None = None  # "pursuer" | "evader" | "void" | "abandoned"
    reason: str = ""
    time_points: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SIDES, 0))
    breaches: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SIDES, 0))
    first_capture_s: float = math.nan
    closest_m: float = math.inf
    pursuer_separation_m: float = math.inf
    sides: dict[str, _Side] = field(default_factory=lambda: {s: _Side() for s in SIDES})


class CampaignCollector(NullSink):
    """Collects one match; :meth:`game_rows` and :meth:`match_summary` read it out after the run."""

    def __init__(self, cpu_by_decision: dict[tuple[str, float], float] | None = None) -> None:
        #: (vehicle, observation time) -> CPU seconds of that decision, filled by the worker's timing wrapper
        self.cpu_by_decision = cpu_by_decision if cpu_by_decision is not None else {}
        self.roles: dict[str, str] = {}
        self.games: list[_Game] = []
        self._current: _Game | None = None
        self._last_snapshot: dict[str, Any] = {}
        self._pursuers_at: dict[str, tuple[float, float, float]] = {}  # latest truth position of each pursuer (NED, m)

    # ------------------------------------------------------------------ events
    def on_run_started(self, e: RunStarted) -> None:
        self.roles = dict(e.roles)

    def on_truth(self, e: TruthSampled) -> None:
        if self.roles.get(e.vehicle) != Role.PURSUER.value:
            return
        p = e.state.position_ned_m
        at = self._pursuers_at[e.vehicle] = (float(p[0]), float(p[1]), float(p[2]))
        g = self._current
        if g is not None:
            for name, other in self._pursuers_at.items():
                if name != e.vehicle:
                    g.pursuer_separation_m = min(g.pursuer_separation_m, math.dist(at, other))

    def on_decision(self, e: DecisionMade) -> None:
        g = self._current
        if g is None:
            return
        side = self.roles.get(e.vehicle)
        if side in g.sides:
            g.sides[side].add(e, self.cpu_by_decision.pop((e.vehicle, float(e.t_s)), None))

    def on_referee(self, e: RefereeUpdated) -> None:
        up = e.update
        snap = dict(e.snapshot)
        if self._current is None and up.phase is RefereePhase.PLAYING:
            # start_game: the snapshot names the set (1-based, in progress) and the game number in the set
            set_no = int(snap.get("set", 1))
            game_no = int(snap.get("game", 1))
            self._current = _Game(len(self.games) + 1, set_no - 1, game_no - 1, float(up.t_s))
            self.games.append(self._current)
        g = self._current
        if g is not None:
            if math.isfinite(up.min_distance_m):
                g.closest_m = min(g.closest_m, float(up.min_distance_m))
            for b in up.breaches:
                side = b.side.value if isinstance(b.side, Role) else str(b.side)
                if side in g.breaches:
                    g.breaches[side] += 1
            for ev in up.events:
                self._event(g, ev)
            if (up.game_ended or up.match_over) and self._current is g:
                if g.winner is None:
                    g.winner = "abandoned"
                    g.reason = str(snap.get("end_reason") or "match ended")
                g.t1_s = float(up.t_s)
                self._current = None
        self._last_snapshot = snap

    def _event(self, g: _Game, ev: Any) -> None:
        side = ev.side.value if ev.side is not None else None
        if ev.kind is ScoreEventKind.TIME_POINT and side in g.time_points:
            g.time_points[side] += 1
            # a capture is a scored tick ("distance ..."), not a time-point awarded as a breach penalty
            if side == Role.PURSUER.value and math.isnan(g.first_capture_s) and ev.detail.startswith("distance"):
                g.first_capture_s = float(ev.t_s) - g.t0_s
        elif ev.kind is ScoreEventKind.GAME_POINT and g.winner is None:
            g.winner, g.reason = side, ev.detail
        elif ev.kind is ScoreEventKind.GAME_VOID and g.winner is None:
            g.winner, g.reason = "void", ev.detail

    # ------------------------------------------------------------------ rows
    def game_rows(self) -> list[dict[str, Any]]:
        rows = []
        for g in self.games:
            tp = g.time_points
            total = tp["pursuer"] + tp["evader"]
            row: dict[str, Any] = {
                "game": g.number,
                "set_index": g.set_index,
                "game_index": g.game_index,
                "game_start_s": g.t0_s,
                "game_duration_s": (g.t1_s - g.t0_s) if math.isfinite(g.t1_s) else math.nan,
                "game_winner": g.winner or "unfinished",
                "game_end_reason": g.reason,
                "captured": not math.isnan(g.first_capture_s),
                "time_to_first_capture_s": g.first_capture_s,
                "closest_approach_m": g.closest_m if math.isfinite(g.closest_m) else math.nan,
                "pursuer_separation_min_m": _finite_or_nan(g.pursuer_separation_m),
                "time_points_pursuer": tp["pursuer"],
                "time_points_evader": tp["evader"],
                "time_point_share_pursuer": tp["pursuer"] / total if total else math.nan,
                "breaches_pursuer": g.breaches["pursuer"],
                "breaches_evader": g.breaches["evader"],
            }
            for side in SIDES:
                st = g.sides[side]
                row.update(_side_columns(side, st.decisions, st.fallbacks, st.solve_s, st.cpu_s))
            rows.append(row)
        return rows

    def match_summary(self) -> dict[str, Any]:
        """Match-level columns pooled over the games."""
        played = [g for g in self.games if g.winner not in ("void",)]
        tp = {s: sum(g.time_points[s] for g in self.games) for s in SIDES}
        total = tp["pursuer"] + tp["evader"]
        play_time = 0.0
        first = math.nan
        for g in self.games:
            if not math.isnan(g.first_capture_s):
                first = play_time + g.first_capture_s
                break
            if math.isfinite(g.t1_s):
                play_time += g.t1_s - g.t0_s
        closest = min((g.closest_m for g in self.games), default=math.inf)
        out: dict[str, Any] = {
            "games_played": len(played),
            "games_won_pursuer": sum(1 for g in self.games if g.winner == "pursuer"),
            "games_won_evader": sum(1 for g in self.games if g.winner == "evader"),
            "games_voided": sum(1 for g in self.games if g.winner == "void"),
            "games_with_capture": sum(1 for g in self.games if not math.isnan(g.first_capture_s)),
            "time_to_first_capture_s": first,
            "closest_approach_m": closest if math.isfinite(closest) else math.nan,
            "pursuer_separation_min_m": _finite_or_nan(min((g.pursuer_separation_m for g in self.games), default=math.inf)),
            "time_points_pursuer": tp["pursuer"],
            "time_points_evader": tp["evader"],
            "time_point_share_pursuer": tp["pursuer"] / total if total else math.nan,
            "breaches_pursuer": sum(g.breaches["pursuer"] for g in self.games),
            "breaches_evader": sum(g.breaches["evader"] for g in self.games),
            "play_time_s": sum(g.t1_s - g.t0_s for g in self.games if math.isfinite(g.t1_s)),
        }
        for side in SIDES:
            solve = [x for g in self.games for x in g.sides[side].solve_s]
            cpu = [x for g in self.games for x in g.sides[side].cpu_s]
            out.update(_side_columns(side, sum(g.sides[side].decisions for g in self.games),
                                     sum(g.sides[side].fallbacks for g in self.games), solve, cpu))  # fmt: skip
        return out


def _finite_or_nan(x: float) -> float:
    return x if math.isfinite(x) else math.nan


def _side_columns(side: str, decisions: int, fallbacks: int, solve_s: list[float], cpu_s: list[float]) -> dict[str, Any]:
    return {
        f"cpu_ms_p50_{side}": _pct(cpu_s, 50) * 1e3,
        f"cpu_ms_p99_{side}": _pct(cpu_s, 99) * 1e3,
        f"cpu_s_total_{side}": float(sum(cpu_s)) if cpu_s else math.nan,
        f"decisions_{side}": decisions,
        f"fallbacks_{side}": fallbacks,
        f"solve_ms_p50_{side}": _pct(solve_s, 50) * 1e3,
        f"solve_ms_p99_{side}": _pct(solve_s, 99) * 1e3,
        f"solve_s_total_{side}": float(sum(solve_s)),
    }
