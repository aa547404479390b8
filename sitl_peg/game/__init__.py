"""The game layer, pure logic: engagement volume, scoring (thesis sec. 4.1) and the match referee.

No I/O, no asyncio, no MAVLink: the orchestrator, the tests and in-process Monte Carlo runs share it.
``volume`` is imported first on purpose: guidance modules import it while this package initialises.
"""

from sitl_peg.game.volume import EngagementVolume  # noqa: I001  (import order matters, see above)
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

from sitl_peg.game.match import (  # noqa: E402
    BreachReport,
    Referee,
    RefereePhase,
    RefereeUpdate,
    Reposition,
    RepositionKind,
)

__all__ += ["BreachReport", "Referee", "RefereePhase", "RefereeUpdate", "Reposition", "RepositionKind"]
