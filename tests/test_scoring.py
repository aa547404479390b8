"""Scoring state machine (thesis sec. 4.1): unit cases for every rule and hypothesis invariants."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_peg.game import (
    MatchOverError,
    MatchScore,
    ScoreEvent,
    ScoreEventKind,
    ScoringError,
    ScoringRules,
    ScoringRulesError,
    scoreboard_from_events,
)
from sitl_peg.guidance.base import Role

P, E = Role.PURSUER, Role.EVADER
CLOSE, FAR = 0.5, 5.0


def kinds(events: list[ScoreEvent]) -> list[str]:
    return [e.kind.value for e in events]


def win_game(m: MatchScore, side: Role, t: float) -> list[ScoreEvent]:
    """Award time-points to ``side`` until it wins the game; return all events."""
    out: list[ScoreEvent] = []
    d = CLOSE if side is P else FAR
    while True:
        ev = m.award_time_point(t, d)
        out += ev
        if any(e.kind is ScoreEventKind.GAME_POINT for e in ev):
            return out


def small_rules(**kw: object) -> ScoringRules:
    base: dict[str, object] = {"time_points_per_game": 3}
    base.update(kw)
    return ScoringRules(**base)  # type: ignore[arg-type]


def test_defaults_are_the_thesis_rules() -> None:
    r = ScoringRules()
    assert (r.time_points_per_game, r.set_win_lead, r.set_win_games, r.sets_per_match, r.sets_to_win_match) == (
        100, 2, 3, 5, 3,
    )
    assert r.capture_radius_m == 1.0
    assert r.after_match_decided.value == "stop"


def test_time_point_goes_to_pursuer_within_capture_radius_boundary_included() -> None:
    m = MatchScore(ScoringRules(capture_radius_m=1.0))
    assert m.award_time_point(0.1, 0.999)[0].side is P
    assert m.award_time_point(0.2, 1.0)[0].side is P  # D == radius: "within"
    assert m.award_time_point(0.3, 1.0 + 1e-9)[0].side is E
    assert m.award_time_point(0.4, math.inf)[0].side is E
    assert m.points == {P: 2, E: 2}


def test_game_ends_exactly_when_a_side_reaches_the_count() -> None:
    m = MatchScore(small_rules(time_points_per_game=4))
    for i, d in enumerate([CLOSE, FAR, CLOSE, FAR, CLOSE, FAR]):
        ev = m.award_time_point(0.1 * i, d)
        assert kinds(ev) == ["time_point"]
    assert m.points == {P: 3, E: 3}
    ev = m.award_time_point(1.0, FAR)
    assert kinds(ev) == ["time_point", "game_point"]
    assert ev[1].side is E
    assert m.points == {P: 0, E: 0} and m.games == {P: 0, E: 1} and m.game_number == 2


@pytest.mark.parametrize(
    "sequence, set_winner, final_games",
    [
        ("PP", P, (2, 0)),  # two-game lead
        ("EPEE", E, (1, 3)),  # 1-1, 1-2, 1-3: reaching three (lead 2 too)
        ("PEPEP", P, (3, 2)),  # 2-2 then three games
        ("EPPEE", E, (2, 3)),
    ],
)
def test_set_won_by_two_game_lead_or_reaching_three(sequence: str, set_winner: Role, final_games: tuple[int, int]) -> None:
    m = MatchScore(small_rules())
    t = 0.0
    for i, c in enumerate(sequence):
        t += 1.0
        ev = win_game(m, P if c == "P" else E, t)
        if i < len(sequence) - 1:
            assert "set" not in kinds(ev), f"set ended early after {sequence[: i + 1]}"
        else:
            sets = [e for e in ev if e.kind is ScoreEventKind.SET]
            assert len(sets) == 1 and sets[0].side is set_winner
    assert m.games_per_set == [{"pursuer": final_games[0], "evader": final_games[1], "winner": set_winner.value}]
    assert m.set_number == 2 and m.games == {P: 0, E: 0}


def win_set(m: MatchScore, side: Role, t: float) -> list[ScoreEvent]:
    out: list[ScoreEvent] = []
    while True:
        out += win_game(m, side, t)
        if any(e.kind is ScoreEventKind.SET for e in out):
            return out


def test_match_stops_when_decided_by_default() -> None:
    m = MatchScore(small_rules())
    for i, side in enumerate([P, E, P]):
        assert not m.is_over
        win_set(m, side, float(i))
    assert not m.is_over
    ev = win_set(m, P, 10.0)
    assert ev[-1].kind is ScoreEventKind.MATCH and ev[-1].side is P
    assert m.is_over and m.winner is P and m.sets == {P: 3, E: 1}
    with pytest.raises(MatchOverError, match="over"):
        m.award_time_point(11.0, CLOSE)


def test_play_out_keeps_playing_remaining_sets_with_winner_fixed_at_decision() -> None:
    m = MatchScore(small_rules(after_match_decided="play_out"))
    for i in range(3):
        win_set(m, E, float(i))
    assert m.winner is E and m.decided and not m.is_over
    win_set(m, P, 5.0)
    assert not m.is_over
    ev = win_set(m, P, 6.0)
    assert m.is_over and m.winner is E and m.sets == {P: 2, E: 3}
    assert ev[-1].kind is ScoreEventKind.MATCH and ev[-1].side is E
    assert len(m.games_per_set) == 5


def test_all_sets_played_without_reaching_the_target_is_a_draw() -> None:
    m = MatchScore(small_rules(sets_per_match=5, sets_to_win_match=4))
    for i, side in enumerate([P, E, P, E, P]):
        win_set(m, side, float(i))
    assert m.is_over and m.winner is None and m.sets == {P: 3, E: 2}
    assert m.snapshot()["winner"] is None


def test_evader_wins_game_on_time_limit() -> None:
    m = MatchScore(small_rules(game_time_limit_s=0.4))
    m.award_time_point(0.1, CLOSE)
    ev = m.time_limit_reached(0.4)
    assert ev[0].kind is ScoreEventKind.GAME_POINT and ev[0].side is E and ev[0].detail == "time_limit"


def test_fault_ends_game_void_or_awarded_with_reason() -> None:
    m = MatchScore(small_rules())
    m.award_time_point(0.1, CLOSE)
    m.award_time_point(0.2, CLOSE)
    ev = m.end_game(0.3, "vehicle lost: pursuer", None)
    assert kinds(ev) == ["game_void"] and ev[0].detail == "vehicle lost: pursuer" and ev[0].side is None
    assert m.points == {P: 0, E: 0} and m.game_number == 1 and m.snapshot()["games_voided"] == 1
    ev = m.end_game(0.4, "offboard lost: evader", "pursuer")
    assert kinds(ev) == ["game_point"] and ev[0].side is P and "offboard lost" in ev[0].detail
    with pytest.raises(ScoringError, match="reason"):
        m.end_game(0.5, "  ", None)
    with pytest.raises(ScoringError, match="winner"):
        m.end_game(0.5, "x", "referee")


def test_breach_game_point_to_opponent() -> None:
    m = MatchScore(small_rules(breach_rule="game_point_to_opponent"))
    ev = m.apply_breach(1.0, "evader", "evader", 0.4)
    assert kinds(ev) == ["breach", "game_point"]
    assert ev[0].vehicle == "evader" and ev[0].side is E and "penalised" in ev[0].detail
    assert ev[1].side is P and "breach by evader" in ev[1].detail
    assert m.snapshot()["breaches"] == {"pursuer": 0, "evader": 1}


def test_breach_time_points_penalty_capped_at_game_end() -> None:
    m = MatchScore(small_rules(time_points_per_game=5, breach_rule="time_points_penalty", breach_penalty_time_points=3))
    ev = m.apply_breach(1.0, "p1", P, 0.1)
    assert kinds(ev) == ["breach"] + ["time_point"] * 3 and m.points == {P: 0, E: 3}
    ev = m.apply_breach(2.0, "p1", P, 0.1)
    # two points finish the game; the third is discarded, not carried into the next game
    assert kinds(ev) == ["breach", "time_point", "time_point", "game_point"]
    assert m.points == {P: 0, E: 0} and m.games[E] == 1


def test_breach_ignore_and_applies_to() -> None:
    m = MatchScore(small_rules(breach_rule="ignore"))
    ev = m.apply_breach(1.0, "evader", E, 2.0)
    assert kinds(ev) == ["breach"] and "ignored" in ev[0].detail
    m = MatchScore(small_rules(breach_applies_to="evader"))
    assert kinds(m.apply_breach(1.0, "pursuer", P, 2.0)) == ["breach"]
    assert kinds(m.apply_breach(1.0, "evader", E, 2.0)) == ["breach", "game_point"]
    with pytest.raises(ScoringError, match="depth_m"):
        m.apply_breach(2.0, "evader", E, -1.0)
    with pytest.raises(ScoringError, match="vehicle_name"):
        m.apply_breach(2.0, "", E, 1.0)


def test_end_match_winner_by_sets_or_draw() -> None:
    m = MatchScore(small_rules())
    win_set(m, E, 0.0)
    ev = m.end_match(1.0, "match_time_limit")
    assert ev[-1].kind is ScoreEventKind.MATCH and ev[-1].side is E and m.end_reason == "match_time_limit"
    m = MatchScore(small_rules())
    m.end_match(1.0, "aborted")
    assert m.is_over and m.winner is None


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"time_point_period_s": 0.0}, "time_point_period_s"),
        ({"time_point_period_s": float("nan")}, "time_point_period_s"),
        ({"capture_radius_m": -1.0}, "capture_radius_m"),
        ({"time_points_per_game": 0}, "time_points_per_game"),
        ({"time_points_per_game": 2.5}, "time_points_per_game"),
        ({"time_points_per_game": True}, "time_points_per_game"),
        ({"sets_to_win_match": 6}, "sets_to_win_match"),
        ({"sets_to_win_match": 2}, "sets_to_win_match"),
        ({"after_match_decided": "forever"}, "after_match_decided"),
        ({"breach_rule": "shoot"}, "breach_rule"),
        ({"breach_rule": "time_points_penalty"}, "breach_penalty_time_points"),
        ({"breach_applies_to": "nobody"}, "breach_applies_to"),
        ({"game_time_limit_s": 0.05}, "game_time_limit_s"),
        ({"match_time_limit_s": "long"}, "match_time_limit_s"),
    ],
)
def test_invalid_rules_name_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ScoringRulesError) as info:
        ScoringRules(**kwargs)  # type: ignore[arg-type]
    assert info.value.field == field and field in str(info.value)


def test_bad_inputs_are_named() -> None:
    m = MatchScore(small_rules())
    with pytest.raises(ScoringError, match="min_pursuer_distance_m"):
        m.award_time_point(0.1, float("nan"))
    with pytest.raises(ScoringError, match="t_s"):
        m.award_time_point(float("inf"), 1.0)
    m.award_time_point(1.0, 1.0)
    with pytest.raises(ScoringError, match="earlier"):
        m.award_time_point(0.5, 1.0)


def test_snapshot_is_json_ready_and_events_round_trip() -> None:
    m = MatchScore(small_rules())
    win_set(m, P, 1.0)
    m.apply_breach(2.0, "evader", E, 0.3)
    snap = json.loads(json.dumps(m.snapshot()))
    assert snap == m.snapshot()
    dicts = json.loads(json.dumps([e.to_dict() for e in m.events]))
    assert [ScoreEvent.from_dict(d) for d in dicts] == m.events
    assert scoreboard_from_events(m.rules, dicts) == m.snapshot()


def test_fold_rejects_impossible_streams() -> None:
    r = small_rules()
    with pytest.raises(ScoringError, match="after the match"):
        scoreboard_from_events(
            r, [{"t_s": 0, "kind": "match", "side": "pursuer"}, {"t_s": 1, "kind": "time_point", "side": "evader"}]
        )
    with pytest.raises(ScoringError, match="kind"):
        scoreboard_from_events(r, [{"t_s": 0, "kind": "goal", "side": "pursuer"}])
    with pytest.raises(ScoringError, match="without a side"):
        scoreboard_from_events(r, [{"t_s": 0, "kind": "set", "side": None}])


# ----- property tests -------------------------------------------------------------------------------
rules_strategy = st.builds(
    lambda n, lead, reach, spm, after, breach_rule: ScoringRules(
        time_points_per_game=n,
        set_win_lead=lead,
        set_win_games=reach,
        sets_per_match=spm,
        sets_to_win_match=spm // 2 + 1,
        after_match_decided=after,
        breach_rule=breach_rule,
        breach_penalty_time_points=2 if breach_rule == "time_points_penalty" else 0,
        game_time_limit_s=None if n == 1 else (2 * n - 1) * 0.1 - 0.05,
    ),
    st.integers(1, 6),
    st.integers(1, 3),
    st.integers(1, 4),
    st.sampled_from([1, 3, 5]),
    st.sampled_from(["stop", "play_out"]),
    st.sampled_from(["game_point_to_opponent", "time_points_penalty", "ignore"]),
)

op_strategy = st.one_of(
    st.tuples(st.just("tp"), st.floats(0.0, 3.0)),  # distance around the 1 m capture radius
    st.tuples(st.just("limit"), st.none()),
    st.tuples(st.just("void"), st.none()),
    st.tuples(st.just("fault_win"), st.sampled_from([P, E])),
    st.tuples(st.just("breach"), st.sampled_from([P, E])),
)


@settings(max_examples=150, deadline=None)
@given(rules=rules_strategy, ops=st.lists(op_strategy, min_size=0, max_size=400))
def test_invariants_over_random_sequences(rules: ScoringRules, ops: list[tuple[str, object]]) -> None:
    m = MatchScore(rules)
    n = rules.time_points_per_game
    t = 0.0
    for op, arg in ops:
        if m.is_over:
            with pytest.raises(MatchOverError):
                m.award_time_point(t, 1.0)
            break
        t += 0.1
        before_points, before_games = m.points, m.games
        if op == "tp":
            ev = m.award_time_point(t, float(arg))  # type: ignore[arg-type]
            side = P if float(arg) <= rules.capture_radius_m else E  # type: ignore[arg-type]
            assert ev[0].kind is ScoreEventKind.TIME_POINT and ev[0].side is side
            reached = before_points[side] + 1 == n
            # a game ends exactly when a side reaches the count
            assert (len(ev) > 1 and ev[1].kind is ScoreEventKind.GAME_POINT) == reached
        elif op == "limit":
            ev = m.time_limit_reached(t)
            assert ev[0].side is E
        elif op == "void":
            ev = m.end_game(t, "vehicle lost", None)
            assert m.points == {P: 0, E: 0} and m.games == before_games
        elif op == "fault_win":
            ev = m.end_game(t, "offboard lost", arg)  # type: ignore[arg-type]
        else:
            ev = m.apply_breach(t, f"{arg.value}_1", arg, 0.5)  # type: ignore[union-attr]
        # points never exceed the per-game count, games never exceed the set rules
        assert all(0 <= v < n for v in m.points.values())
        g = m.games
        assert abs(g[P] - g[E]) < rules.set_win_lead and max(g.values()) < rules.set_win_games
        assert all(e.t_s == t for e in ev)

    snap = m.snapshot()
    events = m.events
    count = {k: sum(1 for e in events if e.kind is k) for k in ScoreEventKind}
    # totals add up
    assert sum(snap["time_points_total"].values()) == count[ScoreEventKind.TIME_POINT]
    assert snap["games_played"] == count[ScoreEventKind.GAME_POINT]
    assert snap["games_played"] == sum(s["pursuer"] + s["evader"] for s in snap["set_history"]) + sum(snap["games"].values())
    assert sum(snap["sets"].values()) == len(snap["set_history"]) == count[ScoreEventKind.SET]
    # every finished set is consistent with the rules: decided on its last game, not before
    for s in snap["set_history"]:
        won, lost = (s["pursuer"], s["evader"]) if s["winner"] == "pursuer" else (s["evader"], s["pursuer"])
        assert won > lost
        assert won - lost >= rules.set_win_lead or won >= rules.set_win_games
        assert abs((won - 1) - lost) < rules.set_win_lead and won - 1 < rules.set_win_games and lost < rules.set_win_games
    # match end: "stop" ends exactly when a side reaches sets_to_win_match, "play_out" after all sets
    reached = [side for side, k in snap["sets"].items() if k >= rules.sets_to_win_match]
    if rules.after_match_decided.value == "stop":
        assert m.is_over == bool(reached)
    else:
        assert m.is_over == (len(snap["set_history"]) == rules.sets_per_match)
    assert (snap["winner"] == reached[0]) if reached else snap["winner"] is None
    assert count[ScoreEventKind.MATCH] == int(m.is_over)
    # replaying the event list reconstructs the snapshot
    assert scoreboard_from_events(rules, [e.to_dict() for e in events]) == snap
