"""``sitl-peg bench match``: real-time factor, CPU and control-loop jitter of whole matches flown through
MAVSDK (vehicle processes + orchestrator + guidance workers), for 1-vs-1, 2-vs-1 and 3-vs-1, at speed
factor 1 and at the highest tried speed factor that keeps every agent on schedule.

Method: each run flies the shipped mission with a short match time limit. Measurement starts at the first
referee tick (after takeoff and positioning) and ends at the last one. CPU = user+sys time (psutil) of the
orchestrator and all its child processes (vehicles, guidance workers) over that window / wall time
(100 % = one core). Jitter = percentiles of the achieved wall period of every agent's setpoint tick and
replanning tick, reported in sim milliseconds (wall x speed factor) so rows compare with the nominal
20 ms / 100 ms. "On schedule": setpoint p99 <= 1.5x nominal, replanning p99 <= 1.5x nominal, < 2 % of
setpoint ticks missed and < 5 % of plans later than one control period.
"""

from __future__ import annotations

import io
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil

from sitl_peg.bench import BenchResult
from sitl_peg.mission import MISSIONS_DIR, load_mission

SCENARIOS = {"1v1": "one_vs_one.toml", "2v1": "two_vs_one.toml", "3v1": "three_vs_one.toml"}


def _cpu_s(procs: dict[int, psutil.Process]) -> float:
    total = 0.0
    for p in list(procs.values()):
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
    return total


def _tree() -> dict[int, psutil.Process]:
    me = psutil.Process(os.getpid())
    out = {me.pid: me}
    for c in me.children(recursive=True):
        out[c.pid] = c
    return out


def run_once(scenario: str, speed_factor: float, match_sim_s: float, log_dir: Path) -> dict[str, Any]:
    """Fly one short match and measure it (see module docstring)."""
    from sitl_peg.orchestrator.api import run_match

    mission = load_mission(MISSIONS_DIR / SCENARIOS[scenario]).with_overrides(
        values={"limits.match_time_limit_s": match_sim_s}
    )
    marks: dict[str, Any] = {}

    def hook(runner: Any, t_s: float) -> None:
        if "t0_wall" not in marks:
            procs = _tree()
            marks.update(t0_wall=time.monotonic(), t0_sim=t_s, procs=procs)
            marks["cpu_base"] = {pid: _cpu_s({pid: p}) for pid, p in procs.items()}
            marks["cpu0"] = sum(marks["cpu_base"].values())
            cmds = {}
            for pid, p in procs.items():
                try:
                    cmds[pid] = " ".join(p.cmdline())
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    cmds[pid] = ""
            marks["cmds"] = cmds
            for a in runner.agents.values():
                a.setpoint_ticker.reset_history()
                a.control_ticker.reset_history()
                a.stats.late_plans = 0
                a.stats.decisions = 0
        marks.update(t1_wall=time.monotonic(), t1_sim=t_s)
        marks["cpu_end"] = {pid: _cpu_s({pid: p}) for pid, p in marks["procs"].items()}
        marks["cpu1"] = sum(marks["cpu_end"].values())

    result = run_match(
        mission, speed_factor=speed_factor, log_dir=log_dir, quiet=True, fault_hook=hook, handle_signals=False,
        output=io.StringIO(),
    )  # fmt: skip
    split = {"orchestrator": 0.0, "workers": 0.0, "vehicles": 0.0}
    for pid, proc in marks.get("procs", {}).items():
        try:
            cmd = " ".join(proc.cmdline())
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            cmd = marks.get("cmds", {}).get(pid, "")
        kind = "orchestrator" if pid == os.getpid() else ("vehicles" if "vehicle" in cmd else "workers")
        split[kind] += marks.get("cpu_end", {}).get(pid, 0.0) - marks["cpu_base"].get(pid, 0.0)
    k = speed_factor
    wall = marks.get("t1_wall", 0.0) - marks.get("t0_wall", 0.0)
    sim = marks.get("t1_sim", 0.0) - marks.get("t0_sim", 0.0)
    missed, ticks, late, decisions = 0, 0, 0, 0
    runner_stats = result.vehicles
    for v in runner_stats.values():
        late += v["late_plans"]
        decisions += v["decisions"]
        missed += v["setpoints_missed"]
        ticks += max(1, v["setpoints_sent"])
    # the runner reports per-vehicle percentiles; recompute the worst across vehicles in sim ms
    sp_p50 = max(v["setpoint_period_ms_p50"] for v in runner_stats.values()) * k
    sp_p99 = max(v["setpoint_period_ms_p99"] for v in runner_stats.values()) * k
    cp_p50 = max(v["control_period_ms_p50"] for v in runner_stats.values()) * k
    cp_p99 = max(v["control_period_ms_p99"] for v in runner_stats.values()) * k
    solve_p50 = float(np.nanmax([v["solve_ms_p50"] for v in runner_stats.values()]))
    nominal_sp = 1000.0 / mission.rates.setpoint_hz
    nominal_cp = 1000.0 / mission.rates.control_hz
    late_frac = late / decisions if decisions else math.nan
    on_schedule = bool(
        wall > 0
        and sp_p99 <= 1.5 * nominal_sp
        and cp_p99 <= 1.5 * nominal_cp
        and missed / ticks < 0.02
        and (late_frac < 0.05 if decisions else False)
    )
    return {
        "scenario": scenario,
        "speed_factor": k,
        "real_time_factor": sim / wall if wall > 0 else math.nan,
        "cpu_pct": 100.0 * (marks.get("cpu1", 0.0) - marks.get("cpu0", 0.0)) / wall if wall > 0 else math.nan,
        "cpu_orch_pct": 100.0 * split["orchestrator"] / wall if wall > 0 else math.nan,
        "cpu_workers_pct": 100.0 * split["workers"] / wall if wall > 0 else math.nan,
        "cpu_vehicles_pct": 100.0 * split["vehicles"] / wall if wall > 0 else math.nan,
        "load_avg_1min": os.getloadavg()[0],
        "setpoint_ms_p50": sp_p50,
        "setpoint_ms_p99": sp_p99,
        "replan_ms_p50": cp_p50,
        "replan_ms_p99": cp_p99,
        "solve_ms_p50": solve_p50,
        "late_plans_pct": 100.0 * late_frac if decisions else math.nan,
        "on_schedule": on_schedule,
        "aborted": result.aborted,
    }


def run(quick: bool) -> BenchResult:
    match_sim_s = 8.0 if quick else 20.0
    factors = {"1v1": [1.0, 5.0] if quick else [1.0, 3.0, 5.0, 8.0], "2v1": [1.0] if quick else [1.0, 2.0, 4.0],
               "3v1": [1.0] if quick else [1.0, 2.0, 3.0]}  # fmt: skip
    rows: list[dict[str, Any]] = []
    summary: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="sitl_peg_bench_match_") as tmp:
        for scenario, ks in factors.items():
            best = math.nan
            for k in ks:
                row = run_once(scenario, k, match_sim_s * (1 if k == 1 else min(k, 3)), Path(tmp))
                rows.append(row)
                if row["on_schedule"]:
                    best = k
                elif k > 1:
                    break  # higher factors will not do better
            summary[f"{scenario}_max_speed_factor_on_schedule"] = best
    summary["aim_3v1_k1_on_schedule_under_one_core"] = any(
        r["scenario"] == "3v1" and r["speed_factor"] == 1.0 and r["on_schedule"] and r["cpu_pct"] < 100 for r in rows
    )
    summary["aim_1v1_k5_on_schedule"] = any(
        r["scenario"] == "1v1" and r["speed_factor"] >= 5 and r["on_schedule"] for r in rows
    )
    return BenchResult(
        area="match",
        title="Matches through MAVSDK: real-time factor, CPU (orchestrator+workers+vehicles), setpoint/replan jitter",
        rows=rows,
        summary=summary,
        notes=[
            "jitter columns are sim milliseconds (wall x speed factor); nominal 20 ms setpoints, 100 ms replanning",
            "cpu_pct: 100 = one core, all processes of the run (split: orchestrator, guidance workers, vehicles)",
            "load_avg_1min: the machine is shared with other jobs; solve times and jitter include their contention",
        ],
    )
