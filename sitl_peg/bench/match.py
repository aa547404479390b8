"""``sitl-peg bench match``: whole matches of the shipped missions, on every fleet and clock, and where the time
goes per simulated second.

Rows: the thesis ``one_vs_one``, ``two_vs_one`` and ``three_vs_one`` as shipped (halls, airframes, guidance, rates,
the fixed 20 ms compute latency), each flown with a short match time limit on

- the in-process fleet (``direct``, lockstep) at ``--speed-factor max``;
- the SITL fleet in lockstep (vehicle processes + MAVSDK, the orchestrator granting sim time) at ``max``;
- the SITL fleet on the wall clock at speed factor 1 (and a higher one for 1-vs-1), where lateness is possible.

Measured from the start of the first game to the end of the run's last control tick. Columns: real-time factor
(sim s / wall s), late plans (took effect more than one control period after their observation), setpoint ticks
missed (wall clock), ``cpu_bound_rtf`` (the machine's cores over the CPU seconds per simulated second: no overlap
of the parts can run faster), and CPU seconds per simulated second by component: ``guidance`` (decisions, wherever they
ran), ``physics`` (vehicle physics + autopilot: the vehicle processes, or the in-process stepping), ``logging`` (the
MCAP sink), ``scoreboard`` (the live scoreboard sink), ``orchestrator`` (everything else in the orchestrator
process), split into ``loop`` (its main thread: the match loop, the referee and the telemetry handling) and ``mavsdk`` (its other threads: MAVSDK's
receive, send and timer threads). CPU is
psutil user+sys time; 1.0 per sim s at real time is one core.
"""

from __future__ import annotations

import io
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import psutil

from sitl_peg.bench import BenchResult
from sitl_peg.mission import MISSIONS_DIR, load_mission
from sitl_peg.orchestrator.sinks import TimedSink

SCENARIOS = {"1v1": "one_vs_one.toml", "2v1": "two_vs_one.toml", "3v1": "three_vs_one.toml"}


class ProcessTree:
    """CPU seconds of this process and the children it had at the first :meth:`cpu` call, by kind. The process list
    and each one's kind are read once (a scan of ``/proc`` and every command line per control tick cost the bench's
    own orchestrator bucket ~1 ms a tick); after that one ``/proc/<pid>/stat`` read per process."""

    def __init__(self) -> None:
        self._procs: list[tuple[psutil.Process, str]] | None = None

    def cpu(self) -> dict[int, tuple[str, float]]:
        """pid -> (kind, CPU seconds)."""
        if self._procs is None:
            me = psutil.Process(os.getpid())
            procs = []
            for p in [me, *me.children(recursive=True)]:
                try:
                    cmd = " ".join(p.cmdline())
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    continue
                kind = "orchestrator" if p.pid == me.pid else ("vehicle" if " vehicle " in f" {cmd} " else "worker")
                procs.append((p, kind))
            self._procs = procs
        out = {}
        for p, kind in self._procs:
            try:
                t = p.cpu_times()
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            out[p.pid] = (kind, t.user + t.system)
        return out


def run_once(scenario: str, fleet: str, clock: str, speed_factor: float, match_sim_s: float, log_dir: Path) -> dict[str, Any]:
    from sitl_peg.orchestrator.api import run_match
    from sitl_peg.recorder.sink import McapSink

    mission = load_mission(MISSIONS_DIR / SCENARIOS[scenario]).with_overrides(values={"limits.match_time_limit_s": match_sim_s})
    marks: dict[str, Any] = {}
    tree = ProcessTree()
    mcap = McapSink(log_dir / f"{scenario}_{fleet}_{clock}_{speed_factor:g}.mcap")

    def sink_cpu(loop: Any) -> dict[str, float]:
        return {s.sink_label: s.cpu_s for s in getattr(loop.sink, "sinks", ()) if isinstance(s, TimedSink)}

    def hook(loop: Any, t_s: float) -> None:  # runs on the main thread: thread_time is its CPU
        if loop.referee.game_start_s is None:
            return
        snap = {
            "wall": time.monotonic(), "sim": t_s, "cpu": tree.cpu(), "main": time.thread_time(), "sinks": sink_cpu(loop),
            "physics": getattr(loop.fleet, "physics_cpu_s", 0.0),
            "solve": sum(a.stats.solve_s_total for a in loop.agents.values()),
            "late": sum(a.stats.late_plans for a in loop.agents.values()),
            "decisions": sum(a.stats.decisions for a in loop.agents.values()),
            "missed": loop.schedule.missed_ticks, "ticks": loop.schedule.ticks,
        }  # fmt: skip
        marks.setdefault("first", snap)
        marks["last"] = snap

    result = run_match(
        mission, fleet=fleet, clock=clock, speed_factor=speed_factor, record=False, sinks=(mcap,), quiet=False,
        tick_hook=hook, handle_signals=False, output=io.StringIO(), worker_mode="process", time_sinks=True,
    )  # fmt: skip
    a, b = marks.get("first"), marks.get("last")
    row: dict[str, Any] = {"scenario": scenario, "fleet": fleet, "clock": clock,
                           "speed_factor": "max" if math.isinf(speed_factor) else speed_factor}  # fmt: skip
    if a is None or b is None or b["sim"] <= a["sim"]:
        return {**row, "error": result.end_reason}
    sim = b["sim"] - a["sim"]
    wall = b["wall"] - a["wall"]
    by_kind = {"orchestrator": 0.0, "vehicle": 0.0, "worker": 0.0}
    for pid, (kind, cpu1) in b["cpu"].items():
        cpu0 = a["cpu"].get(pid, (kind, 0.0))[1]
        by_kind[kind] += cpu1 - cpu0

    def sink_s(label: str) -> float:
        return float(b["sinks"].get(label, 0.0) - a["sinks"].get(label, 0.0))

    logging = sink_s("McapSink")
    scoreboard = sink_s("ScoreboardSink")
    physics_inproc = b["physics"] - a["physics"]
    guidance = by_kind["worker"]  # process workers
    decisions = b["decisions"] - a["decisions"]
    late = b["late"] - a["late"]
    cpu_s = sum(by_kind.values())
    return {
        **row,
        "sim_s": sim,
        "real_time_factor": sim / wall,
        "late_plans_pct": 100.0 * late / decisions if decisions else math.nan,
        "missed_ticks": b["missed"] - a["missed"],
        "cpu_per_sim_s": cpu_s / sim,
        # the highest real-time factor this CPU cost allows with every core busy, whatever the overlap
        "cpu_bound_rtf": (os.cpu_count() or 1) * sim / cpu_s if cpu_s > 0 else math.inf,
        "guidance_per_sim_s": guidance / sim,
        "physics_per_sim_s": (by_kind["vehicle"] + physics_inproc) / sim,
        "logging_per_sim_s": logging / sim,
        "scoreboard_per_sim_s": scoreboard / sim,
        "orchestrator_per_sim_s": max(0.0, by_kind["orchestrator"] - logging - scoreboard - physics_inproc) / sim,
        "loop_per_sim_s": max(0.0, b["main"] - a["main"] - logging - scoreboard - physics_inproc) / sim,
        "mavsdk_per_sim_s": max(0.0, by_kind["orchestrator"] - (b["main"] - a["main"])) / sim,
        "solve_wall_per_sim_s": (b["solve"] - a["solve"]) / sim,
        "load_1min": os.getloadavg()[0],
        "off_schedule": result.off_schedule,
    }


def _row(rows: list[dict[str, Any]], scenario: str, fleet: str, clock: str, speed_factor: float | str) -> dict[str, Any] | None:
    for r in rows:
        if (r["scenario"], r["fleet"], r["clock"], r["speed_factor"]) == (scenario, fleet, clock, speed_factor):
            return r
    return None


def run(quick: bool) -> BenchResult:
    sim_s = 15.0 if quick else 40.0
    inf = math.inf
    cases = [("1v1", "direct", "lockstep", inf), ("1v1", "sitl", "lockstep", inf), ("1v1", "sitl", "wall", 1.0)]
    if not quick:
        cases += [("1v1", "sitl", "wall", 3.0), ("2v1", "direct", "lockstep", inf), ("2v1", "sitl", "lockstep", inf)]
    cases += [("3v1", "direct", "lockstep", inf), ("3v1", "sitl", "lockstep", inf), ("3v1", "sitl", "wall", 1.0)]
    rows = []
    with tempfile.TemporaryDirectory(prefix="sitl_peg_bench_match_") as tmp:
        for scenario, fleet, clock, k in cases:
            rows.append(run_once(scenario, fleet, clock, k, sim_s, Path(tmp)))

    def rtf(scenario: str, fleet: str, clock: str) -> float:
        r = _row(rows, scenario, fleet, clock, "max")
        return float(r.get("real_time_factor", math.nan)) if r is not None else math.nan

    summary = {
        "1v1_sitl_lockstep_max_rtf": rtf("1v1", "sitl", "lockstep"),
        "aim_1v1_sitl_lockstep_at_least_5x": rtf("1v1", "sitl", "lockstep") >= 5.0,
        "3v1_sitl_lockstep_max_rtf": rtf("3v1", "sitl", "lockstep"),
        "aim_3v1_sitl_lockstep_at_least_2x": rtf("3v1", "sitl", "lockstep") >= 2.0,
        "1v1_direct_max_rtf": rtf("1v1", "direct", "lockstep"),
        "aim_1v1_direct_at_least_20x": rtf("1v1", "direct", "lockstep") >= 20.0,
        # 20x on this machine needs at most cores / 20 CPU s per sim s in all (with perfect overlap)
        "1v1_direct_cpu_per_sim_s_allowed_for_20x": (os.cpu_count() or 1) / 20.0,
        "1v1_direct_cpu_per_sim_s": float((_row(rows, "1v1", "direct", "lockstep", "max") or {}).get("cpu_per_sim_s", math.nan)),
        "aim_1v1_sitl_lockstep_at_least_10x": rtf("1v1", "sitl", "lockstep") >= 10.0,
        "lockstep_late_plans": sum(1 for r in rows if r["clock"] == "lockstep" and r.get("late_plans_pct", 0) > 0),
    }
    wall3 = _row(rows, "3v1", "sitl", "wall", 1.0)
    if wall3 is not None and "cpu_per_sim_s" in wall3:
        summary["3v1_sitl_k1_cpu_cores"] = wall3["cpu_per_sim_s"]
        summary["aim_3v1_sitl_k1_on_schedule_under_one_core"] = bool(not wall3["off_schedule"] and wall3["cpu_per_sim_s"] < 1.0)
    for scenario, n in (("1v1", 2), ("3v1", 4)):
        row = _row(rows, scenario, "sitl", "wall", 1.0)
        if row is not None and "orchestrator_per_sim_s" in row:
            pct = 100.0 * row["orchestrator_per_sim_s"] / n
            summary[f"{scenario}_sitl_k1_orchestrator_pct_per_vehicle"] = pct
            summary[f"aim_{scenario}_orchestrator_at_most_4pct_per_vehicle_at_k1"] = bool(pct <= 4.0)
    return BenchResult(
        area="match",
        title="Whole matches of the shipped missions: real-time factor and CPU per simulated second by component",
        rows=rows,
        summary=summary,
        notes=[
            "CPU columns: seconds per simulated second (1.0 = one core busy at real time); guidance = worker processes",
            "orchestrator = loop + mavsdk: loop = the orchestrator's main thread without the sinks timed apart (match loop, referee, telemetry handling); mavsdk = its other threads",
            "logging = the MCAP sink, scoreboard = the live scoreboard sink (printing into a buffer, as to a pipe)",
            "physics = vehicle processes (sitl) or the in-process stepping (direct); logging = the MCAP sink",
            "late plans in lockstep come only from a compute latency above the control period; the shipped missions fix it at 20 ms",
            "load_1min: the machine is shared with other jobs; compare rows of one run",
        ],
    )
