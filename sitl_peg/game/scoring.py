"""Game scoring of thesis section 4.1 as a pure, deterministic state machine.

Hierarchy (every number comes from :class:`ScoringRules`, i.e. from the mission file):

* **time-point** -- every ``time_point_period_s`` (Ts) of game time one time-point is awarded: to the
  pursuer side if the closest pursuer is within ``capture_radius_m`` of the evader (distance <= radius;
  the thesis leaves D == 1 open, we give the boundary to the pursuer), otherwise to the evader.
* **game-point** -- the first side to collect ``time_points_per_game`` time-points in a game wins it. The
  evader also wins a game by surviving ``game_time_limit_s`` (:meth:`MatchScore.time_limit_reached`).
  A game ended by a fault (vehicle lost, offboard lost) is either awarded to a side or voided
  (:meth:`MatchScore.end_game` with ``winner=None``): a void game does not count and is replayed with the
  same game number. A game can never be drawn.
* **set** -- won by the first side with a lead of ``set_win_lead`` game-points or reaching
  ``set_win_games`` game-points (thesis: two-point lead or three), whichever comes first. The side that
  wins the deciding game always wins the set.
* **match** -- ``sets_per_match`` sets (thesis: five); a side that takes ``sets_to_win_match`` sets (three)
  wins. Validation requires ``2 * sets_to_win_match > sets_per_match`` so the winner is unique.
  After the match is decided, ``after_match_decided`` says what happens to the remaining sets:
  ``"stop"`` (default) ends the match at once (:attr:`MatchScore.is_over`); ``"play_out"`` keeps playing
  the remaining sets for statistics -- the winner stays the side that reached ``sets_to_win_match`` (it
  cannot lose the majority), :attr:`MatchScore.winner` is set from the moment of decision, and the match is
  over after ``sets_per_match`` sets. If all sets are played and no side reached ``sets_to_win_match``
  (possible only when ``sets_to_win_match`` exceeds a simple majority) the match is a draw (winner None).
  :meth:`MatchScore.end_match` ends a match early (match time limit, abort); the winner is then the
  decided side, else the side with more sets, else None (draw).

Volume breaches (:meth:`MatchScore.apply_breach`, one call per excursion of one vehicle -- the debouncing
lives in :class:`sitl_peg.game.match.Referee`): ``breach_rule`` ``"game_point_to_opponent"`` (the breaching
side loses the current game), ``"time_points_penalty"`` (the opponent is awarded
``breach_penalty_time_points`` time-points; points beyond the end of the game are discarded, not carried
over) or ``"ignore"`` (recorded only). ``breach_applies_to`` (``"all"``, ``"pursuers"``, ``"evader"``)
says whose breaches are penalised; a penalty always counts against the breaching vehicle's side, and
every breach is recorded.

Every state change emits :class:`ScoreEvent` records in time order; :func:`scoreboard_from_events` folds a
list of events (e.g. read back from a log) into the same dictionary as :meth:`MatchScore.snapshot`.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from sitl_peg.settings import Settings, SettingsError, setting
from sitl_peg.vocabulary import Role

_TIME_EPS_S = 1e-9


class ScoringError(ValueError):
    """Bad input to the scoring state machine (message names the parameter)."""


class ScoringRulesError(ScoringError, SettingsError):
    """An invalid :class:`ScoringRules` field; ``field`` names it (the dataclass field, or the file key)."""

    def __init__(self, field: str, message: str) -> None:
        SettingsError.__init__(self, field, message)


class MatchOverError(ScoringError):
    """A scoring call after the match is over."""


class AfterMatchDecided(str, enum.Enum):
    STOP = "stop"
    PLAY_OUT = "play_out"


class BreachRule(str, enum.Enum):
    GAME_POINT_TO_OPPONENT = "game_point_to_opponent"
    TIME_POINTS_PENALTY = "time_points_penalty"
    IGNORE = "ignore"


class BreachAppliesTo(str, enum.Enum):
    ALL = "all"
    PURSUERS = "pursuers"
    EVADER = "evader"


class ScoreEventKind(str, enum.Enum):
    TIME_POINT = "time_point"
    GAME_POINT = "game_point"
    SET = "set"
    MATCH = "match"
    BREACH = "breach"
    GAME_VOID = "game_void"


def opponent(side: Role) -> Role:
    return Role.EVADER if side is Role.PURSUER else Role.PURSUER


def _as_role(value: Role | str, name: str) -> Role:
    if isinstance(value, Role):
        return value
    try:
        return Role(value)
    except ValueError:
        raise ScoringError(f"{name}: expected 'pursuer' or 'evader', got {value!r}") from None


def _check_time(t_s: float, name: str = "t_s") -> float:
    if isinstance(t_s, bool) or not isinstance(t_s, (int, float)) or not math.isfinite(t_s):
        raise ScoringError(f"{name}: expected a finite number of seconds, got {t_s!r}")
    return float(t_s)


@dataclass(frozen=True)
class ScoringRules(Settings):
    """All numbers of the game; defaults are the thesis's (sec. 4.1). Validated on construction.

    ``game_time_limit_s`` / ``match_time_limit_s`` of None mean no limit. The breach fields are used by the
    :class:`~sitl_peg.game.match.Referee`. File keys are a mission file's (``scoring.*``, ``limits.*``,
    ``breach.*``).
    """

    error = ScoringRulesError

    time_point_period_s: float = setting(0.1, unit="s", lo=0.0, lo_open=True, key="scoring.time_point_period_s",
                                         doc="Ts: a time-point is awarded every Ts of game time")  # fmt: skip
    capture_radius_m: float = setting(1.0, unit="m", lo=0.0, lo_open=True, key="scoring.capture_radius_m",
                                      doc="the pursuers take the time-point when the closest is within this distance")  # fmt: skip
    time_points_per_game: int = setting(100, lo=1, key="scoring.time_points_per_game",
                                        doc="time-points that win a game-point")  # fmt: skip
    game_time_limit_s: float | None = setting(None, unit="s", lo=0.0, lo_open=True, key="limits.game_time_limit_s",
                                              doc="the evader also wins a game by surviving this long (absent: no limit)")  # fmt: skip
    set_win_lead: int = setting(2, lo=1, key="scoring.set_win_lead", doc="a set goes to a lead of this many games ...")
    set_win_games: int = setting(3, lo=1, key="scoring.set_win_games", doc="... or to this many games")
    sets_per_match: int = setting(5, lo=1, key="scoring.sets_per_match", doc="sets in a match")
    sets_to_win_match: int = setting(3, lo=1, key="scoring.sets_to_win_match", doc="sets that win the match")
    after_match_decided: AfterMatchDecided = setting(AfterMatchDecided.STOP, key="scoring.after_match_decided",
                                                     doc="stop when a side has won, or play_out the remaining sets")  # fmt: skip
    match_time_limit_s: float | None = setting(None, unit="s", lo=0.0, lo_open=True, key="limits.match_time_limit_s",
                                               doc="sim time after the first game start that ends the match (absent: none)")  # fmt: skip
    breach_rule: BreachRule = setting(BreachRule.GAME_POINT_TO_OPPONENT, key="breach.rule",
                                      doc="what a volume breach costs")  # fmt: skip
    breach_penalty_time_points: int = setting(0, lo=0, key="breach.penalty_time_points",
                                              doc="time-points to the opponent for time_points_penalty")  # fmt: skip
    breach_applies_to: BreachAppliesTo = setting(BreachAppliesTo.ALL, key="breach.applies_to",
                                                 doc="whose breaches are scored")  # fmt: skip
    breach_tolerance_m: float = setting(0.0, unit="m", lo=0.0, key="breach.tolerance_m",
                                        doc="how far outside the volume counts as a breach")  # fmt: skip
    breach_rearm_margin_m: float = setting(0.1, unit="m", lo=0.0, key="breach.rearm_margin_m",
                                           doc="how far back inside, from every wall, before a new excursion counts")  # fmt: skip

    @property
    def longest_game_s(self) -> float:
        """The longest a game can last on time-points alone: someone scores every Ts, so by (2 N - 1) Ts one side
        has N time-points."""
        return (2 * self.time_points_per_game - 1) * self.time_point_period_s

    def check(self, label: Callable[[str], str]) -> None:
        if self.sets_to_win_match > self.sets_per_match:
            raise ScoringRulesError(
                label("sets_to_win_match"),
                f"{self.sets_to_win_match} cannot exceed sets_per_match = {self.sets_per_match}",
            )
        if 2 * self.sets_to_win_match <= self.sets_per_match:
            raise ScoringRulesError(
                label("sets_to_win_match"),
                f"{self.sets_to_win_match} of {self.sets_per_match} sets is not a majority: both sides could reach it",
            )
        if self.breach_rule is BreachRule.TIME_POINTS_PENALTY and self.breach_penalty_time_points == 0:
            raise ScoringRulesError(
                label("breach_penalty_time_points"), "must be >= 1 when breach_rule is 'time_points_penalty'"
            )
        limit = self.game_time_limit_s
        if limit is not None and limit < self.time_point_period_s:
            raise ScoringRulesError(
                label("game_time_limit_s"),
                f"{limit} s is shorter than one time-point period ({self.time_point_period_s} s)",
            )
        if limit is not None and limit >= self.longest_game_s - _TIME_EPS_S:
            raise ScoringRulesError(
                label("game_time_limit_s"),
                f"{limit:g} s can never be reached: someone scores every {self.time_point_period_s:g} s, so a game "
                f"ends after at most (2 x {self.time_points_per_game} - 1) x {self.time_point_period_s:g} = "
                f"{self.longest_game_s:g} s; use a limit below that (or none)",
            )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (enums as their string values)."""
        out = asdict(self)
        for k, v in out.items():
            if isinstance(v, enum.Enum):
                out[k] = v.value
        return out

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


@dataclass(frozen=True)
class ScoreEvent:
    """One scoring record. ``side`` is who gained (time_point, game_point, set, match: the winner, None for a
    drawn match), who breached (breach), or None (game_void). ``vehicle`` names the breaching vehicle."""

    t_s: float
    kind: ScoreEventKind
    side: Role | None
    detail: str = ""
    vehicle: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "t_s": self.t_s,
            "kind": self.kind.value,
            "side": None if self.side is None else self.side.value,
            "detail": self.detail,
            "vehicle": self.vehicle,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ScoreEvent:
        try:
            kind = ScoreEventKind(data["kind"])
        except (KeyError, ValueError):
            raise ScoringError(f"score event kind: unknown {data.get('kind')!r}") from None
        side_raw = data.get("side")
        side = None if side_raw in (None, "") else _as_role(side_raw, "score event side")
        return cls(
            t_s=_check_time(data.get("t_s", float("nan")), "score event t_s"),
            kind=kind,
            side=side,
            detail=str(data.get("detail", "")),
            vehicle=data.get("vehicle") or None,
        )


def _zero() -> dict[Role, int]:
    return {Role.PURSUER: 0, Role.EVADER: 0}


def _by_side(d: Mapping[Role, int]) -> dict[str, int]:
    return {Role.PURSUER.value: d[Role.PURSUER], Role.EVADER.value: d[Role.EVADER]}


def _decided_side(rules: ScoringRules, sets: Mapping[Role, int]) -> Role | None:
    for side in (Role.PURSUER, Role.EVADER):
        if sets[side] >= rules.sets_to_win_match:
            return side
    return None


def _snapshot(
    rules: ScoringRules,
    *,
    points: Mapping[Role, int],
    games: Mapping[Role, int],
    sets: Mapping[Role, int],
    set_history: list[dict[str, Any]],
    games_played: int,
    games_voided: int,
    time_points_total: Mapping[Role, int],
    breaches: Mapping[Role, int],
    is_over: bool,
    winner: Role | None,
    end_reason: str | None,
) -> dict[str, Any]:
    """The one scoreboard layout, shared by the state machine and the event fold."""
    sets_played = len(set_history)
    return {
        "set": sets_played if is_over else sets_played + 1,
        "game": games[Role.PURSUER] + games[Role.EVADER] + (0 if is_over else 1),
        "points": _by_side(points),
        "games": _by_side(games),
        "sets": _by_side(sets),
        "set_history": [dict(s) for s in set_history],
        "games_played": games_played,
        "games_voided": games_voided,
        "time_points_total": _by_side(time_points_total),
        "breaches": _by_side(breaches),
        "decided": winner is not None or is_over,
        "is_over": is_over,
        "winner": None if winner is None else winner.value,
        "end_reason": end_reason,
        "time_points_per_game": rules.time_points_per_game,
    }


class MatchScore:
    """The match state machine. Every mutator takes the sim time of the event, returns the events it caused
    (in order), and raises :class:`MatchOverError` once :attr:`is_over`. Times must not decrease."""

    def __init__(self, rules: ScoringRules) -> None:
        if not isinstance(rules, ScoringRules):
            raise ScoringError(f"rules: expected ScoringRules, got {type(rules).__name__}")
        self.rules = rules
        self._points = _zero()
        self._games = _zero()
        self._sets = _zero()
        self._time_points_total = _zero()
        self._breaches = _zero()
        self._set_history: list[dict[str, Any]] = []
        self._games_played = 0
        self._games_voided = 0
        self._is_over = False
        self._winner: Role | None = None
        self._end_reason: str | None = None
        self._events: list[ScoreEvent] = []
        self._last_t_s = -math.inf

    # ----- read-only state -------------------------------------------------------------------------
    @property
    def set_number(self) -> int:
        """1-based number of the set in progress (of the last set played once the match is over)."""
        n = len(self._set_history)
        return n if self._is_over else n + 1

    @property
    def game_number(self) -> int:
        """1-based number of the game in progress within its set (a voided game keeps its number)."""
        return self._games[Role.PURSUER] + self._games[Role.EVADER] + (0 if self._is_over else 1)

    @property
    def games_completed(self) -> int:
        """Games finished so far, decided or voided: changes exactly when a game ends."""
        return self._games_played + self._games_voided

    @property
    def points(self) -> dict[Role, int]:
        """Time-points of each side in the game in progress."""
        return dict(self._points)

    @property
    def games(self) -> dict[Role, int]:
        """Game-points of each side in the set in progress."""
        return dict(self._games)

    @property
    def sets(self) -> dict[Role, int]:
        return dict(self._sets)

    @property
    def games_per_set(self) -> list[dict[str, Any]]:
        """Finished sets: ``{"pursuer": games, "evader": games, "winner": side}`` each."""
        return [dict(s) for s in self._set_history]

    @property
    def is_over(self) -> bool:
        return self._is_over

    @property
    def decided(self) -> bool:
        return self._winner is not None or self._is_over

    @property
    def winner(self) -> Role | None:
        """The match winner as soon as it is decided (also while playing out); None if undecided or a draw."""
        return self._winner

    @property
    def end_reason(self) -> str | None:
        return self._end_reason

    @property
    def events(self) -> list[ScoreEvent]:
        return list(self._events)

    # ----- mutators ---------------------------------------------------------------------------------
    def award_time_point(self, t_s: float, min_pursuer_distance_m: float) -> list[ScoreEvent]:
        """Score one time-point from the closest pursuer's distance to the evader (m)."""
        t = self._begin(t_s)
        d = min_pursuer_distance_m
        if isinstance(d, bool) or not isinstance(d, (int, float)) or math.isnan(d) or d < 0:
            raise ScoringError(f"min_pursuer_distance_m: expected a number >= 0, got {d!r}")
        side = Role.PURSUER if d <= self.rules.capture_radius_m else Role.EVADER
        out: list[ScoreEvent] = []
        self._add_time_points(t, side, 1, f"distance {float(d):.3f} m", out)
        return self._commit(out)

    def time_limit_reached(self, t_s: float) -> list[ScoreEvent]:
        """The evader survived the game time limit: it wins the game."""
        t = self._begin(t_s)
        out: list[ScoreEvent] = []
        self._win_game(t, Role.EVADER, "time_limit", out)
        return self._commit(out)

    def end_game(self, t_s: float, reason: str, winner: Role | str | None) -> list[ScoreEvent]:
        """End the game in progress for ``reason`` (e.g. "vehicle lost: pursuer_1"): award it to
        ``winner``, or void it (``winner=None``: not counted, replayed with the same game number)."""
        t = self._begin(t_s)
        if not isinstance(reason, str) or not reason.strip():
            raise ScoringError(f"reason: expected a non-empty string, got {reason!r}")
        out: list[ScoreEvent] = []
        if winner is None:
            self._points = _zero()
            self._games_voided += 1
            out.append(ScoreEvent(t, ScoreEventKind.GAME_VOID, None, reason))
        else:
            self._win_game(t, _as_role(winner, "winner"), reason, out)
        return self._commit(out)

    def apply_breach(self, t_s: float, vehicle_name: str, side: Role | str, depth_m: float) -> list[ScoreEvent]:
        """One excursion of ``vehicle_name`` (on ``side``) out of the volume, ``depth_m`` outside: record it
        and apply the breach rule. Call once per excursion (the Referee debounces)."""
        t = self._begin(t_s)
        if not isinstance(vehicle_name, str) or not vehicle_name:
            raise ScoringError(f"vehicle_name: expected a non-empty string, got {vehicle_name!r}")
        who = _as_role(side, "side")
        if isinstance(depth_m, bool) or not isinstance(depth_m, (int, float)) or not math.isfinite(depth_m) or depth_m < 0:
            raise ScoringError(f"depth_m: expected a finite number >= 0, got {depth_m!r}")
        action = self.breach_action(who)
        self._breaches[who] += 1
        out = [ScoreEvent(t, ScoreEventKind.BREACH, who, f"depth {float(depth_m):.3f} m: {action}", vehicle_name)]
        rule = self.rules.breach_rule
        if action == "penalised":
            if rule is BreachRule.GAME_POINT_TO_OPPONENT:
                self._win_game(t, opponent(who), f"breach by {vehicle_name}", out)
            elif rule is BreachRule.TIME_POINTS_PENALTY:
                self._add_time_points(
                    t, opponent(who), self.rules.breach_penalty_time_points, f"breach penalty: {vehicle_name}", out
                )
        return self._commit(out)

    def breach_action(self, side: Role) -> str:
        """What a breach by ``side`` does under the rules: "penalised" or "ignored (...)"."""
        if self.rules.breach_rule is BreachRule.IGNORE:
            return "ignored (rule ignore)"
        applies = self.rules.breach_applies_to
        if (applies is BreachAppliesTo.PURSUERS and side is not Role.PURSUER) or (
            applies is BreachAppliesTo.EVADER and side is not Role.EVADER
        ):
            return f"ignored (rule applies to {applies.value})"
        return "penalised"

    def end_match(self, t_s: float, reason: str) -> list[ScoreEvent]:
        """End the match early (match time limit, abort). Winner: the decided side, else more sets, else a draw."""
        t = self._begin(t_s)
        if not isinstance(reason, str) or not reason.strip():
            raise ScoringError(f"reason: expected a non-empty string, got {reason!r}")
        winner = self._winner
        if winner is None and self._sets[Role.PURSUER] != self._sets[Role.EVADER]:
            winner = max(self._sets, key=lambda s: self._sets[s])
        out: list[ScoreEvent] = []
        self._finish(t, winner, reason, out)
        return self._commit(out)

    def snapshot(self) -> dict[str, Any]:
        """JSON-ready scoreboard (the same layout :func:`scoreboard_from_events` rebuilds).

        Keys: ``set``/``game`` (1-based numbers in progress; once over, the last set and the games of the
        unfinished set), ``points`` (time-points this game), ``games`` (game-points this set), ``sets``,
        ``set_history`` (finished sets' game scores and winner), ``games_played``, ``games_voided``,
        ``time_points_total``, ``breaches`` (per side), ``decided``, ``is_over``, ``winner``, ``end_reason``,
        ``time_points_per_game``; per-side values are ``{"pursuer": n, "evader": n}``.
        """
        return _snapshot(
            self.rules,
            points=self._points,
            games=self._games,
            sets=self._sets,
            set_history=self._set_history,
            games_played=self._games_played,
            games_voided=self._games_voided,
            time_points_total=self._time_points_total,
            breaches=self._breaches,
            is_over=self._is_over,
            winner=self._winner,
            end_reason=self._end_reason,
        )

    # ----- internals --------------------------------------------------------------------------------
    def _begin(self, t_s: float) -> float:
        t = _check_time(t_s)
        if self._is_over:
            raise MatchOverError(f"the match is over ({self._end_reason}); no more scoring")
        if t < self._last_t_s - _TIME_EPS_S:
            raise ScoringError(f"t_s: {t} s is earlier than the previous score event at {self._last_t_s} s")
        return t

    def _commit(self, out: list[ScoreEvent]) -> list[ScoreEvent]:
        if out:
            self._last_t_s = max(self._last_t_s, out[-1].t_s)
        self._events.extend(out)
        return out

    def _add_time_points(self, t: float, side: Role, n: int, detail: str, out: list[ScoreEvent]) -> None:
        target = self.rules.time_points_per_game
        for _ in range(n):
            self._points[side] += 1
            self._time_points_total[side] += 1
            out.append(ScoreEvent(t, ScoreEventKind.TIME_POINT, side, detail))
            if self._points[side] >= target:
                self._win_game(t, side, f"{target} time-points", out)
                return

    def _win_game(self, t: float, side: Role, reason: str, out: list[ScoreEvent]) -> None:
        self._games[side] += 1
        self._games_played += 1
        self._points = _zero()
        out.append(ScoreEvent(t, ScoreEventKind.GAME_POINT, side, reason))
        g, lead_needed, reach = self._games, self.rules.set_win_lead, self.rules.set_win_games
        if abs(g[Role.PURSUER] - g[Role.EVADER]) >= lead_needed or g[side] >= reach:
            self._win_set(t, side, out)

    def _win_set(self, t: float, side: Role, out: list[ScoreEvent]) -> None:
        self._sets[side] += 1
        score = f"{self._games[Role.PURSUER]}-{self._games[Role.EVADER]}"
        self._set_history.append({**_by_side(self._games), "winner": side.value})
        self._games = _zero()
        out.append(ScoreEvent(t, ScoreEventKind.SET, side, f"set {len(self._set_history)} won {score}"))
        if self._winner is None:
            self._winner = _decided_side(self.rules, self._sets)
        sets_score = f"sets {self._sets[Role.PURSUER]}-{self._sets[Role.EVADER]}"
        if self._winner is not None and self.rules.after_match_decided is AfterMatchDecided.STOP:
            self._finish(t, self._winner, f"decided: {sets_score}", out)
        elif len(self._set_history) >= self.rules.sets_per_match:
            self._finish(t, self._winner, f"all sets played: {sets_score}", out)

    def _finish(self, t: float, winner: Role | None, reason: str, out: list[ScoreEvent]) -> None:
        self._is_over = True
        self._winner = winner
        self._end_reason = reason
        out.append(ScoreEvent(t, ScoreEventKind.MATCH, winner, reason))


def scoreboard_from_events(
    rules: ScoringRules, events: Iterable[ScoreEvent | Mapping[str, Any]]
) -> dict[str, Any]:
    """Fold score events (objects or their ``to_dict`` form, e.g. read back from a log) into the scoreboard
    :meth:`MatchScore.snapshot` would show. Counts only what the events state; raises
    :class:`ScoringError` on an event stream no match could produce."""
    points, games, sets = _zero(), _zero(), _zero()
    totals, breaches = _zero(), _zero()
    history: list[dict[str, Any]] = []
    played = voided = 0
    over, winner, reason = False, None, None
    for i, raw in enumerate(events):
        ev = raw if isinstance(raw, ScoreEvent) else ScoreEvent.from_dict(raw)
        if over:
            raise ScoringError(f"events[{i}]: {ev.kind.value} after the match event")
        if ev.kind is not ScoreEventKind.GAME_VOID and ev.kind is not ScoreEventKind.MATCH and ev.side is None:
            raise ScoringError(f"events[{i}]: {ev.kind.value} event without a side")
        if ev.kind is ScoreEventKind.TIME_POINT:
            points[ev.side] += 1  # type: ignore[index]
            totals[ev.side] += 1  # type: ignore[index]
        elif ev.kind is ScoreEventKind.GAME_POINT:
            games[ev.side] += 1  # type: ignore[index]
            played += 1
            points = _zero()
        elif ev.kind is ScoreEventKind.GAME_VOID:
            voided += 1
            points = _zero()
        elif ev.kind is ScoreEventKind.SET:
            sets[ev.side] += 1  # type: ignore[index]
            history.append({**_by_side(games), "winner": ev.side.value})  # type: ignore[union-attr]
            games = _zero()
        elif ev.kind is ScoreEventKind.BREACH:
            breaches[ev.side] += 1  # type: ignore[index]
        elif ev.kind is ScoreEventKind.MATCH:
            over, winner, reason = True, ev.side, ev.detail
    if not over:
        winner = _decided_side(rules, sets)
    return _snapshot(
        rules,
        points=points,
        games=games,
        sets=sets,
        set_history=history,
        games_played=played,
        games_voided=voided,
        time_points_total=totals,
        breaches=breaches,
        is_over=over,
        winner=winner,
        end_reason=reason,
    )
