"""The asyncio orchestrator: vehicle processes, one MAVSDK client and one guidance agent per vehicle, the
match loop (referee, breach rule, faults), the live scoreboard and the MCAP log.

Public API for mission scripts (see :mod:`sitl_peg.orchestrator.api`)::

    from sitl_peg.orchestrator import run_match
    result = run_match("missions/quick_one_vs_one.toml", speed_factor=4, guidance_overrides={...})
"""

from sitl_peg.orchestrator.api import (
    MatchResult,
    MissionLoadError,
    RunOptions,
    prepare,
    run_match,
    run_match_async,
)

__all__ = ["MatchResult", "MissionLoadError", "RunOptions", "prepare", "run_match", "run_match_async"]
