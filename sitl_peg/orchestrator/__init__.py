"""The asyncio orchestrator: a match loop (referee, agents, fault rules) over a fleet of vehicles, either vehicle
processes driven through MAVSDK (:mod:`~sitl_peg.orchestrator.sitl_fleet`) or the same physics and autopilot in
process (:mod:`~sitl_peg.orchestrator.direct_fleet`), with run sinks for the MCAP log, the scoreboard and the live
view.

Public API for mission scripts (see :mod:`sitl_peg.orchestrator.api`)::

    from sitl_peg.orchestrator import run_match
    result = run_match("missions/quick_one_vs_one.toml", speed_factor=4, guidance_overrides={...})
"""

from __future__ import annotations

from typing import Any

__all__ = ["MatchResult", "MissionLoadError", "RunOptions", "prepare", "run_match", "run_match_async"]


def __getattr__(name: str) -> Any:
    # imported on first use, so that sitl_peg.orchestrator.fleet and .sinks load without the whole orchestrator
    if name in __all__:
        from sitl_peg.orchestrator import api

        return getattr(api, name)
    raise AttributeError(f"module 'sitl_peg.orchestrator' has no attribute {name!r}")
