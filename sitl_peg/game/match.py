"""The referee: a pure driver that turns observed positions into scoring, shared by the MAVSDK orchestrator
and in-process fast simulators.

Feed it ``update(t_s, positions)`` at any rate (sim time, non-decreasing). It:

* emits time-points exactly every ``time_point_period_s`` of *game* time, at ``t0 + k Ts`` (k = 1, 2, ...;
  integer k, so no drift), however often or rarely it is called. A tick that falls between two updates is
  scored with the distance of the earlier update (causal sample-and-hold: the latest knowledge at the tick);
  a tick at the update time (within 1 ns) uses the current positions; ticks before the first update of a game
  use the first update's positions;
* ends the game when the evader survives ``game_time_limit_s`` (ticks at or before the limit are scored first);
* checks every vehicle against the :class:`EngagementVolume` and applies the breach rule once per excursion:
  an excursion starts when a vehicle is more than ``breach_tolerance_m`` outside and ends when it is back
  inside by ``breach_rearm_margin_m`` from every wall. Excursion state is reset at each game start, so a
  vehicle that starts a game outside is counted once in that game. Breaches are checked after the ticks of
  the same update, vehicles in the order of ``roles``;
* ends the match at ``match_time_limit_s`` after the first game start (repositioning time included); a game
  still in progress then is abandoned (its time-points stay in the totals, no game-point is awarded);
* after each game tells the caller to reposition (:class:`Reposition`: a new set -> new random starts, a new
  game in the same set -> the set's starts again) and pauses the game clock until :meth:`Referee.start_game`.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sitl_peg.game.scoring import (
    MatchScore,
    ScoreEvent,
    ScoringError,
    ScoringRules,
    _as_role,
    _check_time,
)
from sitl_peg.game.volume import EngagementVolume
from sitl_peg.vocabulary import Role

FloatArray = NDArray[np.float64]

_TIME_EPS_S = 1e-9


class RefereePhase(str, enum.Enum):
    AWAITING_START = "awaiting_start"  # vehicles to be (re)positioned, game clock paused
    PLAYING = "playing"
    OVER = "over"


class RepositionKind(str, enum.Enum):
    NEW_SET = "new_set"  # fresh random start positions (thesis: random starts per set)
    NEW_GAME = "new_game"  # next game of the same set (or a voided game replayed)


@dataclass(frozen=True)
class Reposition:
    """What the caller must set up before :meth:`Referee.start_game`: indices are 0-based, ready for
    ``sitl_peg.mission.sample_initial_positions(mission, set_index, game_index)``."""

    kind: RepositionKind
    set_index: int
    game_index: int


@dataclass(frozen=True)
class BreachReport:
    """One counted excursion; ``action`` is what the rule did ("penalised", "ignored (...)", or
    "not scored (game already ended)")."""

    t_s: float
    vehicle: str
    side: Role
    depth_m: float
    action: str


@dataclass(frozen=True)
class RefereeUpdate:
    """Result of one :meth:`Referee.update` (or :meth:`Referee.end_game` / :meth:`Referee.end_match`)."""

    t_s: float
    phase: RefereePhase
    events: tuple[ScoreEvent, ...] = ()
    breaches: tuple[BreachReport, ...] = ()
    distances_m: dict[str, float] = field(default_factory=dict)  # pursuer name -> distance to the evader
    min_distance_m: float = math.inf
    game_time_s: float | None = None  # time since the game started (None when not playing)
    game_ended: bool = False
    reposition: Reposition | None = None  # set when a game ended and the match goes on
    match_over: bool = False


class Referee:
    """Drives a :class:`MatchScore` from positions. ``roles`` maps vehicle name -> role (exactly one evader,
    at least one pursuer); its order is the order breaches are processed in. Starts in
    ``AWAITING_START`` with a ``NEW_SET`` reposition for set 0."""

    def __init__(self, rules: ScoringRules, volume: EngagementVolume, roles: Mapping[str, Role | str]) -> None:
        if not isinstance(volume, EngagementVolume):
            raise ScoringError(f"volume: expected EngagementVolume, got {type(volume).__name__}")
        self.rules = rules
        self.volume = volume
        self.score = MatchScore(rules)
        self.roles: dict[str, Role] = {}
        for name, role in roles.items():
            if not isinstance(name, str) or not name:
                raise ScoringError(f"roles: vehicle names must be non-empty strings, got {name!r}")
            self.roles[name] = _as_role(role, f"roles[{name!r}]")
        evaders = [n for n, r in self.roles.items() if r is Role.EVADER]
        self.pursuers: tuple[str, ...] = tuple(n for n, r in self.roles.items() if r is Role.PURSUER)
        if len(evaders) != 1:
            raise ScoringError(f"roles: expected exactly one evader, got {len(evaders)} ({evaders})")
        if not self.pursuers:
            raise ScoringError("roles: expected at least one pursuer, got none")
        self.evader: str = evaders[0]
        names = list(self.roles)
        self._evader_idx = names.index(self.evader)
        self._pursuer_idx = np.array([names.index(n) for n in self.pursuers])
        self._lower = volume.lower
        self._upper = volume.upper
        self._phase = RefereePhase.AWAITING_START
        self._pending: Reposition | None = Reposition(RepositionKind.NEW_SET, 0, 0)
        self._game_t0_s = 0.0
        self._match_t0_s: float | None = None
        self._next_tick = 1
        self._last_t_s = -math.inf
        self._last_min_distance_m: float | None = None
        self._in_excursion: dict[str, bool] = dict.fromkeys(self.roles, False)

    # ----- state ------------------------------------------------------------------------------------
    @property
    def phase(self) -> RefereePhase:
        return self._phase

    @property
    def pending_reposition(self) -> Reposition | None:
        """The reposition to perform before the next :meth:`start_game` (None while playing or over)."""
        return self._pending

    @property
    def last_t_s(self) -> float:
        """Sim time of the latest call (-inf before any): later calls must not be earlier."""
        return self._last_t_s

    @property
    def game_start_s(self) -> float | None:
        return self._game_t0_s if self._phase is RefereePhase.PLAYING else None

    def snapshot(self) -> dict[str, Any]:
        """The scoreboard plus the referee's phase and pending reposition."""
        snap = self.score.snapshot()
        snap["phase"] = self._phase.value
        snap["reposition"] = (
            None
            if self._pending is None
            else {"kind": self._pending.kind.value, "set_index": self._pending.set_index, "game_index": self._pending.game_index}
        )
        return snap

    # ----- control ----------------------------------------------------------------------------------
    def start_game(self, t_s: float) -> RefereeUpdate:
        """Start the game clock at ``t_s`` (vehicles are at their start positions)."""
        t = self._check_t(t_s)
        if self._phase is not RefereePhase.AWAITING_START:
            raise ScoringError(f"start_game: the referee is {self._phase.value}, not awaiting a start")
        if self._match_t0_s is None:
            self._match_t0_s = t
        if self._match_time_up(t):
            return self.end_match(t, "match_time_limit")
        self._phase = RefereePhase.PLAYING
        self._pending = None
        self._game_t0_s = t
        self._next_tick = 1
        self._last_min_distance_m = None
        self._in_excursion = dict.fromkeys(self.roles, False)
        self._last_t_s = t
        return RefereeUpdate(t_s=t, phase=self._phase, game_time_s=0.0)

    def update(self, t_s: float, positions_ned_m: Mapping[str, ArrayLike]) -> RefereeUpdate:
        """Observe every vehicle's NED position at sim time ``t_s``; score what is due."""
        t = self._check_t(t_s)
        pos = self._check_positions(positions_ned_m)  # (n, 3) in roles order
        gap = pos[self._pursuer_idx] - pos[self._evader_idx]
        dist_list = np.sqrt(np.einsum("ij,ij->i", gap, gap)).tolist()
        distances = dict(zip(self.pursuers, dist_list, strict=True))
        d_min = min(dist_list)
        self._last_t_s = t
        if self._phase is RefereePhase.AWAITING_START and self._match_time_up(t):
            over = self.end_match(t, "match_time_limit")
            return RefereeUpdate(
                t_s=t, phase=over.phase, events=over.events, distances_m=distances, min_distance_m=d_min,
                game_ended=False, match_over=True,
            )
        if self._phase is not RefereePhase.PLAYING:
            return RefereeUpdate(
                t_s=t, phase=self._phase, distances_m=distances, min_distance_m=d_min, reposition=self._pending,
                match_over=self._phase is RefereePhase.OVER,
            )
        before = self.score.games_completed
        events: list[ScoreEvent] = []
        rules = self.rules
        limit = rules.game_time_limit_s
        t0, ts = self._game_t0_s, rules.time_point_period_s
        held = d_min if self._last_min_distance_m is None else self._last_min_distance_m
        while not self._game_over_since(before):
            tick = t0 + self._next_tick * ts
            if tick > t + _TIME_EPS_S or (limit is not None and tick > t0 + limit + _TIME_EPS_S):
                break
            d = d_min if tick >= t - _TIME_EPS_S else held
            events += self.score.award_time_point(tick, d)
            self._next_tick += 1
        if not self._game_over_since(before) and limit is not None and t >= t0 + limit - _TIME_EPS_S:
            events += self.score.time_limit_reached(t0 + limit)
        self._last_min_distance_m = d_min
        breaches: list[BreachReport] = []
        depth_list = np.maximum(np.max(self._lower - pos, axis=1), np.max(pos - self._upper, axis=1)).tolist()
        margin = rules.breach_rearm_margin_m
        rearmed = np.all((pos >= self._lower + margin) & (pos <= self._upper - margin), axis=1).tolist()
        for k, (name, role) in enumerate(self.roles.items()):
            depth = max(0.0, depth_list[k])
            if not self._in_excursion[name]:
                if depth > rules.breach_tolerance_m:
                    self._in_excursion[name] = True
                    if self._game_over_since(before):
                        breaches.append(BreachReport(t, name, role, depth, "not scored (game already ended)"))
                    else:
                        action = self.score.breach_action(role)
                        events += self.score.apply_breach(t, name, role, depth)
                        breaches.append(BreachReport(t, name, role, depth, action))
            elif rearmed[k]:
                self._in_excursion[name] = False
        game_time = t - t0
        update = self._finish_update(t, before, events, breaches, distances, d_min, game_time)
        if not update.match_over and self._match_time_up(t):
            return self._merge(update, self.end_match(t, "match_time_limit"))
        return update

    def end_game(self, t_s: float, reason: str, winner: Role | str | None) -> RefereeUpdate:
        """End the game in progress for a fault ``reason``; ``winner=None`` voids it (see MatchScore.end_game)."""
        t = self._check_t(t_s)
        if self._phase is not RefereePhase.PLAYING:
            raise ScoringError(f"end_game: no game in progress (referee is {self._phase.value})")
        before = self.score.games_completed
        events = self.score.end_game(t, reason, winner)
        self._last_t_s = t
        return self._finish_update(t, before, events, [], {}, math.inf, t - self._game_t0_s)

    def end_match(self, t_s: float, reason: str) -> RefereeUpdate:
        """End the match now (match time limit, abort): see MatchScore.end_match for the winner."""
        t = self._check_t(t_s)
        if self._phase is RefereePhase.OVER:
            raise ScoringError("end_match: the match is already over")
        events = self.score.end_match(t, reason)
        self._phase = RefereePhase.OVER
        self._pending = None
        self._last_t_s = t
        return RefereeUpdate(t_s=t, phase=self._phase, events=tuple(events), game_ended=True, match_over=True)

    # ----- internals --------------------------------------------------------------------------------
    def _game_over_since(self, before: int) -> bool:
        return self.score.is_over or self.score.games_completed != before

    def _match_time_up(self, t: float) -> bool:
        lim = self.rules.match_time_limit_s
        return lim is not None and self._match_t0_s is not None and t >= self._match_t0_s + lim - _TIME_EPS_S

    def _finish_update(
        self,
        t: float,
        before: int,
        events: list[ScoreEvent],
        breaches: list[BreachReport],
        distances: dict[str, float],
        d_min: float,
        game_time: float,
    ) -> RefereeUpdate:
        ended = self._game_over_since(before)
        if self.score.is_over:
            self._phase, self._pending = RefereePhase.OVER, None
        elif ended:
            set_index = self.score.set_number - 1
            game_index = self.score.game_number - 1
            kind = RepositionKind.NEW_SET if game_index == 0 else RepositionKind.NEW_GAME
            self._phase, self._pending = RefereePhase.AWAITING_START, Reposition(kind, set_index, game_index)
        return RefereeUpdate(
            t_s=t,
            phase=self._phase,
            events=tuple(events),
            breaches=tuple(breaches),
            distances_m=distances,
            min_distance_m=d_min,
            game_time_s=None if self._phase is not RefereePhase.PLAYING and not ended else game_time,
            game_ended=ended,
            reposition=self._pending,
            match_over=self.score.is_over,
        )

    @staticmethod
    def _merge(first: RefereeUpdate, second: RefereeUpdate) -> RefereeUpdate:
        return RefereeUpdate(
            t_s=second.t_s,
            phase=second.phase,
            events=first.events + second.events,
            breaches=first.breaches,
            distances_m=first.distances_m,
            min_distance_m=first.min_distance_m,
            game_time_s=first.game_time_s,
            game_ended=True,
            reposition=None,
            match_over=True,
        )

    def _check_t(self, t_s: float) -> float:
        t = _check_time(t_s)
        if t < self._last_t_s - _TIME_EPS_S:
            raise ScoringError(f"t_s: {t} s is earlier than the previous call at {self._last_t_s} s")
        return t

    def _check_positions(self, positions: Mapping[str, ArrayLike]) -> FloatArray:
        if len(positions) != len(self.roles) or any(n not in positions for n in self.roles):
            missing = [n for n in self.roles if n not in positions]
            if missing:
                raise ScoringError(f"positions_ned_m: missing vehicle(s) {missing}")
            extra = [n for n in positions if n not in self.roles]
            raise ScoringError(f"positions_ned_m: unknown vehicle(s) {extra}; known: {list(self.roles)}")
        try:
            pos = np.array([positions[n] for n in self.roles], dtype=float)
        except (ValueError, TypeError):
            pos = np.empty(0)
        if pos.shape != (len(self.roles), 3) or not np.isfinite(pos).all():
            for n in self.roles:  # name the culprit
                try:
                    p = np.asarray(positions[n], dtype=float)
                except (ValueError, TypeError):
                    p = np.empty(0)
                if p.shape != (3,) or not np.all(np.isfinite(p)):
                    raise ScoringError(f"positions_ned_m[{n!r}]: expected three finite NED metres, got {positions[n]!r}")
        return pos
