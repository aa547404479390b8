"""Shared settings of the tests that play one seeded game of a shipped mission in process."""

from __future__ import annotations

from typing import Any

#: mission overrides for one game: one set of one game, the campaigns' fixed 20 ms compute latency
ONE_GAME: dict[str, Any] = {
    "scoring.sets_per_match": 1,
    "scoring.sets_to_win_match": 1,
    "scoring.set_win_games": 1,
    "scoring.set_win_lead": 1,
    "rates.compute_latency_s": 0.02,
}
