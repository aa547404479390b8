"""One campaign match, as a worker runs it: the mission at the match's seed, flown in process, rows out.

:func:`run_task` never raises for a match that fails: the record then carries ``status = "error"`` and the error,
so one broken match is a row of the table and the campaign goes on. The rows depend only on the task (mission,
variant, seed, fleet), not on the worker or executor; timing columns (wall, CPU, solve times) are measured.
"""

from __future__ import annotations

import io
import json
import math
import resource
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitl_peg.campaign.collect import CampaignCollector
from sitl_peg.campaign.spec import MatchKey
from sitl_peg.mission import Mission, sample_initial_positions
from sitl_peg.vocabulary import Role


@dataclass(frozen=True)
class MatchTask:
    """Everything a worker needs for one match (picklable: missions travel to worker processes and Dask)."""

    campaign: str
    key: MatchKey
    seed_set: str  # "report" | "held_back"
    mission: Mission  # the variant applied; the seed is set here from ``key.seed``
    fleet: str = "direct"
    speed_factor: float = math.inf
    log_dir: str | None = None  # write the MCAP log here (None: results only)
    #: rehearsing failure handling (tests): raise this instead of flying
    inject_error: str | None = None


class CpuTimedGuidance:
    """Wraps a guidance and records the CPU seconds (``time.process_time``) of every ``decide`` into ``cpu_s`` keyed
    by (vehicle, t_s): with inline workers the process does nothing else meanwhile, so this is the decision's solver
    CPU whatever else loads the machine (the wall time of ``decide`` grows with the load, this does not)."""

    def __init__(self, inner: Any, name: str, cpu_s: dict[tuple[str, float], float]) -> None:
        self.inner = inner
        self.role = inner.role
        self.name = name
        self.cpu_s = cpu_s

    def decide(self, t_s: float, own: Any, opponents: Any, teammate_plans: Any = ()) -> Any:
        c0 = time.process_time()
        decision = self.inner.decide(t_s, own, opponents, teammate_plans)
        self.cpu_s[(self.name, float(t_s))] = time.process_time() - c0
        return decision

    def reset(self) -> None:
        reset = getattr(self.inner, "reset", None)
        if callable(reset):
            reset()


def _cpu_s() -> float:
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def _starts(mission: Mission, set_index: int, game_index: int) -> tuple[str, float]:
    pos = sample_initial_positions(mission, set_index, game_index)
    evader = pos[mission.evader.name]
    d = min(float(np.linalg.norm(pos[p.name] - evader)) for p in mission.pursuers)
    return json.dumps({n: [round(float(x), 4) for x in p] for n, p in pos.items()}), d


def base_row(task: MatchTask) -> dict[str, Any]:
    k = task.key
    return {
        "campaign": task.campaign,
        "match_id": k.id,
        "mission": k.mission,
        "variant": k.variant,
        "seed": k.seed,
        "seed_set": task.seed_set,
        "fleet": task.fleet,
        "pursuers": len(task.mission.pursuers),
        "compute_latency_s": task.mission.rates.compute_latency_s if task.mission.rates.compute_latency_s is not None else math.nan,
    }


def run_task(task: MatchTask) -> dict[str, Any]:
    """Fly one match; the record ``{"match_id", "match": row, "games": [rows], "error": str | None}``."""
    row = base_row(task)
    wall0, cpu0 = time.monotonic(), _cpu_s()
    cpu_by_decision: dict[tuple[str, float], float] = {}
    collector = CampaignCollector(cpu_by_decision)
    try:
        if task.inject_error is not None:
            raise RuntimeError(task.inject_error)
        mission = task.mission.with_overrides(seed=task.key.seed)
        from sitl_peg.orchestrator.api import prepare, run_match

        inline = task.fleet == "direct"
        overrides = None
        if inline:  # the decisions run in this process: time their CPU
            mission, guidances = prepare(mission)
            overrides = {n: CpuTimedGuidance(g, n, cpu_by_decision) for n, g in guidances.items()}
        record = task.log_dir is not None
        result = run_match(
            mission, guidance_overrides=overrides, fleet=task.fleet, speed_factor=task.speed_factor, quiet=True, output=io.StringIO(),
            record=record, log_dir=task.log_dir or "logs", worker_mode="inline" if inline else "process",
            handle_signals=False, sinks=(collector,), command_line=["sitl-peg", "campaign", task.campaign, task.key.id],
        )  # fmt: skip
    except Exception as exc:  # noqa: BLE001 - a failing match is a row with its error, never the campaign's end
        tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
        row.update(status="error", error=f"{type(exc).__name__}: {exc}", traceback="".join(tb[-6:]),
                   wall_duration_s=time.monotonic() - wall0, cpu_s=_cpu_s() - cpu0)  # fmt: skip
        return {"match_id": task.key.id, "match": row, "games": [], "error": row["error"]}
    snap = result.scoreboard
    sets = snap.get("sets", {})
    row.update(
        status="aborted" if result.aborted else "ok",
        error="",
        winner=result.winner or "draw",
        end_reason=result.end_reason,
        sets_pursuer=int(sets.get("pursuer", 0)),
        sets_evader=int(sets.get("evader", 0)),
        **collector.match_summary(),
        over_budget_pursuer=sum(v.get("over_budget", 0) for v in result.vehicles.values() if v.get("role") == Role.PURSUER.value),
        over_budget_evader=sum(v.get("over_budget", 0) for v in result.vehicles.values() if v.get("role") == Role.EVADER.value),
        off_schedule=bool(result.off_schedule),
        sim_duration_s=float(result.sim_duration_s),
        wall_duration_s=time.monotonic() - wall0,
        cpu_s=_cpu_s() - cpu0,
        log_path=str(result.log_path) if result.log_path else "",
    )
    games = []
    for g in collector.game_rows():
        starts, d0 = _starts(mission, g["set_index"], g["game_index"])
        games.append({**base_row(task), **g, "start_distance_m": d0, "starts_ned_m": starts})
    if games:
        row["start_distance_m"] = games[0]["start_distance_m"]
    return {"match_id": task.key.id, "match": row, "games": games, "error": None}


def write_log_dir(root: Path, key: MatchKey) -> str:
    d = root / "logs" / key.id
    d.mkdir(parents=True, exist_ok=True)
    return str(d)
