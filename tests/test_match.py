"""Referee: time-points on the sim-time grid at any call rate, time limits, debounced breaches,
repositioning, and a whole in-process kinematic match whose score matches the distances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_peg.game import (
    EngagementVolume,
    Referee,
    RefereePhase,
    RepositionKind,
    ScoreEventKind,
    ScoringError,
    ScoringRules,
    scoreboard_from_events,
)
from sitl_peg.guidance.base import Role

VOL = EngagementVolume((-10.0, -10.0, -12.0), (10.0, 10.0, -2.0))
ROLES = {"pursuer": "pursuer", "evader": "evader"}
CENTRE = np.array([0.0, 0.0, -7.0])


def at(d_m: float, evader: np.ndarray = CENTRE) -> dict[str, np.ndarray]:
    """Positions with the pursuer ``d_m`` north of the evader."""
    return {"pursuer": evader + np.array([d_m, 0.0, 0.0]), "evader": evader.copy()}


def tp_events(events: tuple) -> list:
    return [e for e in events if e.kind is ScoreEventKind.TIME_POINT]


def test_starts_awaiting_first_set_and_ignores_scoring_until_started() -> None:
    ref = Referee(ScoringRules(), VOL, ROLES)
    assert ref.phase is RefereePhase.AWAITING_START
    assert ref.pending_reposition is not None and ref.pending_reposition.kind is RepositionKind.NEW_SET
    u = ref.update(5.0, at(0.1))
    assert u.events == () and u.phase is RefereePhase.AWAITING_START and u.min_distance_m == pytest.approx(0.1)
    ref.start_game(5.0)
    with pytest.raises(ScoringError, match="not awaiting"):
        ref.start_game(5.0)


@settings(max_examples=60, deadline=None)
@given(
    t0=st.floats(0.0, 1000.0),
    steps=st.lists(st.floats(0.001, 0.7), min_size=1, max_size=200),
    period=st.sampled_from([0.05, 0.1, 0.2, 0.25]),
)
def test_time_points_exactly_every_period_of_sim_time_whatever_the_call_rate(
    t0: float, steps: list[float], period: float
) -> None:
    rules = ScoringRules(time_point_period_s=period, time_points_per_game=100_000)
    ref = Referee(rules, VOL, ROLES)
    ref.start_game(t0)
    t = t0
    times: list[float] = []
    for dt in steps:
        t += dt
        times += [e.t_s for e in tp_events(ref.update(t, at(5.0)).events)]
    expected = math.floor((t - t0) / period + 1e-9)
    assert len(times) == expected
    assert times == [t0 + k * period for k in range(1, expected + 1)]


def test_ticks_between_updates_use_the_earlier_sample() -> None:
    ref = Referee(ScoringRules(time_point_period_s=0.1, time_points_per_game=50), VOL, ROLES)
    ref.start_game(0.0)
    assert ref.update(0.05, at(5.0)).events == ()
    u = ref.update(0.25, at(0.2))  # ticks at 0.1, 0.2 happened while the last knowledge was "far"
    assert [e.side for e in tp_events(u.events)] == [Role.EVADER, Role.EVADER]
    u = ref.update(0.3, at(0.2))  # tick exactly at the update time uses the current sample
    assert [e.side for e in tp_events(u.events)] == [Role.PURSUER]


def test_game_ends_at_count_and_requests_reposition_for_same_set() -> None:
    ref = Referee(ScoringRules(time_point_period_s=0.1, time_points_per_game=5), VOL, ROLES)
    ref.start_game(0.0)
    u = ref.update(10.0, at(0.5))  # a long gap: only 5 points are scored, the game then stops
    assert len(tp_events(u.events)) == 5 and u.events[-1].kind is ScoreEventKind.GAME_POINT
    assert u.events[-1].t_s == pytest.approx(0.5)
    assert u.game_ended and u.phase is RefereePhase.AWAITING_START
    assert u.reposition is not None and u.reposition.kind is RepositionKind.NEW_GAME
    assert (u.reposition.set_index, u.reposition.game_index) == (0, 1)
    assert ref.update(11.0, at(0.5)).events == ()  # clock paused while repositioning
    ref.start_game(20.0)
    u = ref.update(20.1, at(0.5))
    assert [e.t_s for e in u.events] == [pytest.approx(20.1)]


def test_evader_survives_time_limit_ticks_at_the_limit_first() -> None:
    rules = ScoringRules(time_point_period_s=0.5, time_points_per_game=100, game_time_limit_s=2.0)
    ref = Referee(rules, VOL, ROLES)
    ref.start_game(1.0)
    u = ref.update(7.0, at(0.5))
    assert [e.kind.value for e in u.events] == ["time_point"] * 4 + ["game_point"]
    assert u.events[-1].side is Role.EVADER and u.events[-1].detail == "time_limit"
    assert u.events[-1].t_s == pytest.approx(3.0)
    assert u.events[3].t_s == pytest.approx(3.0)


def test_closest_pursuer_decides_with_several_pursuers() -> None:
    roles = {"p1": Role.PURSUER, "p2": Role.PURSUER, "e": Role.EVADER}
    ref = Referee(ScoringRules(time_point_period_s=0.1, time_points_per_game=50), VOL, roles)
    ref.start_game(0.0)
    pos = {"p1": CENTRE + [6.0, 0, 0], "p2": CENTRE + [0, 0.8, 0], "e": CENTRE}
    u = ref.update(0.1, pos)
    assert u.distances_m == {"p1": pytest.approx(6.0), "p2": pytest.approx(0.8)}
    assert u.min_distance_m == pytest.approx(0.8) and tp_events(u.events)[0].side is Role.PURSUER


def test_breach_counted_once_per_excursion_with_rearm_hysteresis() -> None:
    rules = ScoringRules(
        time_point_period_s=1.0, time_points_per_game=1000, breach_rule="time_points_penalty",
        breach_penalty_time_points=1, breach_tolerance_m=0.1, breach_rearm_margin_m=0.5,
    )
    ref = Referee(rules, VOL, ROLES)
    ref.start_game(0.0)
    t = 0.0
    counted = []
    # evader hovers around the north wall (x = 10): 10.05 is within tolerance, 10.3 is out, 9.8 is not
    # back inside by the rearm margin, 9.4 is.
    for x in [9.0, 10.05, 10.3, 10.4, 9.8, 10.3, 9.8, 10.2, 9.4, 10.3, 10.5, 9.0]:
        t += 0.01
        u = ref.update(t, {"pursuer": CENTRE + [-5, 0, 0], "evader": np.array([x, 0.0, -7.0])})
        counted += [b for b in u.breaches]
    assert len(counted) == 2
    assert all(b.vehicle == "evader" and b.side is Role.EVADER and b.action == "penalised" for b in counted)
    assert counted[0].depth_m == pytest.approx(0.3)
    assert ref.score.points[Role.PURSUER] == 2  # one penalty time-point per excursion


def test_breach_game_point_to_opponent_ends_game_and_excursion_resets_next_game() -> None:
    ref = Referee(ScoringRules(time_point_period_s=0.1, time_points_per_game=100), VOL, ROLES)
    ref.start_game(0.0)
    outside = {"pursuer": np.array([0.0, 0.0, -1.0]), "evader": CENTRE}  # pursuer 1 m below the floor z=-2
    u = ref.update(0.05, outside)
    assert [e.kind.value for e in u.events] == ["breach", "game_point"]
    assert u.events[1].side is Role.EVADER and u.game_ended and u.breaches[0].depth_m == pytest.approx(1.0)
    ref.start_game(1.0)
    u = ref.update(1.05, outside)  # still outside at the new game's start: counted once in this game
    assert u.breaches and [e.kind.value for e in u.events] == ["breach", "game_point", "set"]
    assert ref.score.sets[Role.EVADER] == 1  # 2-0 in games: the two-game lead wins the set


def test_simultaneous_breaches_after_game_end_are_reported_not_scored() -> None:
    ref = Referee(ScoringRules(time_points_per_game=100), VOL, ROLES)
    ref.start_game(0.0)
    u = ref.update(0.01, {"pursuer": np.array([20.0, 0, -5]), "evader": np.array([-20.0, 0, -5])})
    assert [b.action for b in u.breaches] == ["penalised", "not scored (game already ended)"]
    assert sum(1 for e in u.events if e.kind is ScoreEventKind.GAME_POINT) == 1


def test_set_change_requests_new_set_and_match_end_is_over() -> None:
    rules = ScoringRules(time_point_period_s=0.1, time_points_per_game=1, set_win_lead=1, set_win_games=1,
                         sets_per_match=3, sets_to_win_match=2)
    ref = Referee(rules, VOL, ROLES)
    ref.start_game(0.0)
    u = ref.update(0.1, at(0.1))
    assert u.reposition is not None and u.reposition.kind is RepositionKind.NEW_SET and u.reposition.set_index == 1
    ref.start_game(1.0)
    u = ref.update(1.1, at(0.1))
    assert u.match_over and u.phase is RefereePhase.OVER and u.reposition is None
    assert ref.score.winner is Role.PURSUER and ref.snapshot()["phase"] == "over"
    with pytest.raises(ScoringError):
        ref.start_game(2.0)


def test_fault_void_replays_same_game_index() -> None:
    ref = Referee(ScoringRules(time_points_per_game=100), VOL, ROLES)
    ref.start_game(0.0)
    ref.update(1.0, at(5.0))
    u = ref.end_game(1.5, "vehicle lost: evader", None)
    assert u.events[0].kind is ScoreEventKind.GAME_VOID and u.reposition is not None
    assert (u.reposition.kind, u.reposition.set_index, u.reposition.game_index) == (RepositionKind.NEW_SET, 0, 0)
    with pytest.raises(ScoringError, match="no game in progress"):
        ref.end_game(1.6, "again", None)


def test_match_time_limit_ends_match_also_while_repositioning() -> None:
    rules = ScoringRules(time_point_period_s=0.1, time_points_per_game=3, match_time_limit_s=10.0)
    ref = Referee(rules, VOL, ROLES)
    ref.start_game(0.0)
    ref.update(0.3, at(5.0))  # evader wins game 1
    assert ref.phase is RefereePhase.AWAITING_START
    u = ref.update(10.0, at(5.0))
    assert u.match_over and u.events[-1].kind is ScoreEventKind.MATCH and u.events[-1].detail == "match_time_limit"
    assert ref.score.winner is None  # no set finished: a draw


@pytest.mark.parametrize(
    "roles, match",
    [
        ({"a": "pursuer", "b": "pursuer"}, "exactly one evader"),
        ({"a": "evader", "b": "evader", "c": "pursuer"}, "exactly one evader"),
        ({"a": "evader"}, "at least one pursuer"),
        ({"a": "evader", "b": "chaser"}, "roles"),
    ],
)
def test_bad_roles_rejected(roles: dict[str, str], match: str) -> None:
    with pytest.raises(ScoringError, match=match):
        Referee(ScoringRules(), VOL, roles)


def test_bad_positions_and_times_rejected_naming_them() -> None:
    ref = Referee(ScoringRules(), VOL, ROLES)
    ref.start_game(1.0)
    with pytest.raises(ScoringError, match="missing vehicle"):
        ref.update(1.1, {"pursuer": CENTRE})
    with pytest.raises(ScoringError, match="unknown vehicle"):
        ref.update(1.1, {**at(1.0), "ghost": CENTRE})
    with pytest.raises(ScoringError, match=r"positions_ned_m\['evader'\]"):
        ref.update(1.1, {"pursuer": CENTRE, "evader": [np.nan, 0, 0]})
    with pytest.raises(ScoringError, match=r"positions_ned_m\['pursuer'\]"):
        ref.update(1.1, {"pursuer": [1.0, 2.0], "evader": CENTRE})
    ref.update(2.0, at(3.0))
    with pytest.raises(ScoringError, match="earlier"):
        ref.update(1.5, at(3.0))


def _kinematic_match(rules: ScoringRules, seed: int, pursuer_speed_mps: float) -> tuple[Referee, list[tuple[float, float]]]:
    """A whole match in-process: a pure-pursuit pursuer against an evader circling at 3 m/s, 50 Hz."""
    rng = np.random.default_rng(seed)
    ref = Referee(rules, VOL, ROLES)
    dt = 0.02
    t = 0.0
    samples: list[tuple[float, float]] = []
    while ref.phase is not RefereePhase.OVER:
        assert ref.phase is RefereePhase.AWAITING_START
        p = rng.uniform(VOL.lower + 1.5, VOL.upper - 1.5)
        c = VOL.centre_ned_m
        phase0 = rng.uniform(0, 2 * math.pi)
        ref.start_game(t)
        t_game = 0.0
        while ref.phase is RefereePhase.PLAYING:
            t += dt
            t_game += dt
            e = c + 6.0 * np.array([math.cos(phase0 + 0.5 * t_game), math.sin(phase0 + 0.5 * t_game), 0.0])
            r = e - p
            dist = float(np.linalg.norm(r))
            if dist > 1e-6:
                p = p + pursuer_speed_mps * dt * r / dist
            samples.append((t, float(np.linalg.norm(e - p))))
            ref.update(t, {"pursuer": p, "evader": e})
        t += 5.0  # repositioning time
    return ref, samples


@pytest.mark.parametrize("speed, expected", [(4.0, Role.PURSUER), (1.0, Role.EVADER)])
def test_whole_in_process_match_score_consistent_with_distances(speed: float, expected: Role) -> None:
    rules = ScoringRules(time_point_period_s=0.1, time_points_per_game=20)
    ref, samples = _kinematic_match(rules, seed=3, pursuer_speed_mps=speed)
    assert ref.score.is_over and ref.score.winner is expected
    times = np.array([s[0] for s in samples])
    dists = np.array([s[1] for s in samples])
    tps = [e for e in ref.score.events if e.kind is ScoreEventKind.TIME_POINT]
    assert tps
    for ev in tps:  # ticks fall on the 50 Hz update times: each must agree with the distance logged there
        k = int(np.argmin(np.abs(times - ev.t_s)))
        assert abs(times[k] - ev.t_s) < 1e-6
        assert ev.side is (Role.PURSUER if dists[k] <= rules.capture_radius_m else Role.EVADER)
    assert scoreboard_from_events(rules, [e.to_dict() for e in ref.score.events]) == ref.score.snapshot()


@settings(max_examples=60, deadline=None)
@given(
    steps=st.lists(
        st.tuples(
            st.floats(0.001, 0.35),  # time to the next update
            st.floats(-12.0, 12.0),  # evader x (the volume spans -10..10): excursions through the walls
            st.floats(0.0, 3.0),  # pursuer distance north of the evader (capture radius 1 m)
        ),
        min_size=1,
        max_size=120,
    )
)
def test_random_walk_scoring_matches_sample_and_hold_and_excursions(steps: list[tuple[float, float, float]]) -> None:
    rules = ScoringRules(time_point_period_s=0.1, time_points_per_game=10_000, breach_rule="ignore",
                         breach_tolerance_m=0.05, breach_rearm_margin_m=0.3)
    ref = Referee(rules, VOL, ROLES)
    ref.start_game(0.0)
    t = 0.0
    calls: list[tuple[float, float]] = []  # (t, min distance)
    expected_breaches = 0
    out = False
    for dt, ex, d in steps:
        t += dt
        e = np.array([ex, 0.0, -7.0])
        p = e + np.array([d, 0.0, 0.0])
        ref.update(t, {"pursuer": p, "evader": e})
        calls.append((t, d))
        # independent excursion bookkeeping for the evader (the pursuer is d m further north)
        depth_e = max(0.0, -10.0 - ex, ex - 10.0)
        if not out and depth_e > rules.breach_tolerance_m:
            out, expected_breaches = True, expected_breaches + 1
        elif out and -10.0 + 0.3 <= ex <= 10.0 - 0.3:
            out = False
    events = ref.score.events
    tps = [ev for ev in events if ev.kind is ScoreEventKind.TIME_POINT]
    assert len(tps) == math.floor(t / 0.1 + 1e-9)
    call_t = np.array([c[0] for c in calls])
    for ev in tps:
        j = int(np.searchsorted(call_t, ev.t_s - 1e-9))  # the update that scored this tick
        src = j if abs(call_t[j] - ev.t_s) <= 1e-9 or j == 0 else j - 1
        assert ev.side is (Role.PURSUER if calls[src][1] <= 1.0 else Role.EVADER)
    evader_breaches = [ev for ev in events if ev.kind is ScoreEventKind.BREACH and ev.vehicle == "evader"]
    assert len(evader_breaches) == expected_breaches
    assert scoreboard_from_events(rules, [ev.to_dict() for ev in events]) == ref.score.snapshot()


def test_referee_pickles_mid_game_and_continues_identically() -> None:
    import pickle

    ref = Referee(ScoringRules(time_point_period_s=0.1, time_points_per_game=30), VOL, ROLES)
    ref.start_game(0.0)
    ref.update(0.55, at(0.5))
    twin = pickle.loads(pickle.dumps(ref))
    for r in (ref, twin):
        r.update(1.0, at(3.0))
        r.update(4.0, at(0.2))
    assert twin.snapshot() == ref.snapshot() and twin.score.events == ref.score.events
