"""The game layer, pure logic: engagement volume, scoring (thesis sec. 4.1) and the match referee.

No I/O, no asyncio, no MAVLink: the orchestrator, the tests and in-process Monte Carlo runs share it. It imports
nothing from guidance (the shared vocabulary, such as ``Role``, lives in :mod:`sitl_peg.vocabulary`).
"""

from sitl_peg.game.match import (
    BreachReport,
    Referee,
    RefereePhase,
    RefereeUpdate,
    Reposition,
    RepositionKind,
)
from sitl_peg.game.scoring import (
    AfterMatchDecided,
    BreachAppliesTo,
    BreachRule,
    MatchOverError,
    MatchScore,
    ScoreEvent,
    ScoreEventKind,
    ScoringError,
    ScoringRules,
    ScoringRulesError,
    opponent,
    scoreboard_from_events,
)
from sitl_peg.game.volume import EngagementVolume

__all__ = [
    "AfterMatchDecided",
    "BreachAppliesTo",
    "BreachRule",
    "EngagementVolume",
    "MatchOverError",
    "MatchScore",
    "ScoreEvent",
    "ScoreEventKind",
    "ScoringError",
    "ScoringRules",
    "ScoringRulesError",
    "opponent",
    "scoreboard_from_events",
]


__all__ += ["BreachReport", "Referee", "RefereePhase", "RefereeUpdate", "Reposition", "RepositionKind"]
