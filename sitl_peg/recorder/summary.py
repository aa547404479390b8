"""``sitl-peg log summary``: the match result and main statistics, from the log alone."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from sitl_peg.recorder.reader import FlightLog, LogReadError, json_or_none


def _scoring_rules(log: FlightLog) -> Any:
    from sitl_peg.game.scoring import ScoringRules

    raw = log.run_info.get("scoring_rules")
    if raw is None:
        raise LogReadError(
            f"{log.path}: run_info has no scoring_rules (recorded by RunRecorder.write_run_info(scoring_rules=...)),"
            " so the score events cannot be folded"
        )
    rules = json_or_none(raw)
    if not isinstance(rules, dict):
        raise LogReadError(f"{log.path}: run_info scoring_rules is damaged (not a JSON object), so the score events cannot be folded")
    try:
        return ScoringRules(**rules)
    except (TypeError, ValueError) as exc:
        raise LogReadError(f"{log.path}: run_info scoring_rules cannot be read: {exc}") from None


def score_events(log: FlightLog) -> list[dict[str, Any]]:
    """The logged score events in the game layer's ``ScoreEvent.to_dict`` form."""
    return [
        {
            "t_s": m.t_s,
            "kind": m.kind,
            "side": m.side or None,
            "detail": m.detail,
            "vehicle": m.vehicle or None,
        }
        for _, m in log.messages("/game/score_events")
    ]


def reconstruct_scoreboard(path: str | Path | FlightLog) -> dict[str, Any]:
    """Fold the logged score events into the scoreboard ``MatchScore.snapshot()`` showed (pure: reads the log,
    uses the game layer's own fold ``scoreboard_from_events`` with the rules recorded in ``run_info``)."""
    from sitl_peg.game.scoring import scoreboard_from_events

    log = path if isinstance(path, FlightLog) else FlightLog(path)
    return scoreboard_from_events(_scoring_rules(log), score_events(log))


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def summarize_log(path: str | Path) -> dict[str, Any]:
    """Result, scoreboard and per-vehicle statistics (solve time p50/p99, fallbacks, statuses, closest approach,
    breaches) as a JSON-ready dict."""
    log = FlightLog(path)
    info = log.run_info
    if not log.scan.messages and not info:
        raise LogReadError(f"{log.path}: nothing readable (no messages, no run information"
                           f"{': ' + log.scan.error if log.scan.error else ''})")  # fmt: skip
    span = (
        (
            log.t_s(log.scan.messages[0].log_time_ns),
            log.t_s(log.scan.messages[-1].log_time_ns),
        )
        if log.scan.messages
        else (0.0, 0.0)
    )
    out: dict[str, Any] = {
        "path": str(log.path),
        "intact": log.scan.intact,
        "mission": info.get("mission_name"),
        "seed": int(info["seed"]) if "seed" in info else None,
        "speed_factor": float(info["speed_factor"]) if "speed_factor" in info else None,
        "software_versions": json_or_none(info.get("software_versions", "{}")),
        "sim_time_s": span,
        "fleet": info.get("fleet"),
        "clock": info.get("clock"),
        "judge": info.get("judge"),
        "result": log.result,
    }
    result = log.result if isinstance(log.result, dict) else {}
    # whether the run kept its schedule: only the run's own result knows (a killed run has none)
    out["off_schedule"] = result.get("off_schedule")
    out["schedule"] = result.get("schedule")
    try:
        out["scoreboard"] = reconstruct_scoreboard(log)
        out["scoreboard_source"] = "score events"
    except LogReadError:
        states = log.messages("/game/state")
        out["scoreboard"] = json_or_none(states[-1][1].snapshot_json) if states else None
        out["scoreboard_source"] = "last /game/state" if states else None

    min_dist: dict[str, tuple[float, float]] = {}
    for t, gs in log.messages("/game/state"):
        for d in gs.distances:
            if (
                d.distance_m == d.distance_m
                and d.distance_m < min_dist.get(d.pursuer, (math.inf, 0.0))[0]
            ):
                min_dist[d.pursuer] = (d.distance_m, t)
    breaches = Counter(m.vehicle for _, m in log.messages("/game/breaches"))
    vehicles: dict[str, Any] = {}
    counts = log.topics()
    for v in log.vehicles():
        solver = [m for _, m in log.messages(f"/{v}/solver")]
        times = [m.solve_time_ms for m in solver]
        truth = log.messages(f"/{v}/state")
        row: dict[str, Any] = {
            "decisions": len(solver),
            "solve_ms_p50": _percentile(times, 50),
            "solve_ms_p99": _percentile(times, 99),
            "solve_ms_max": max(times) if times else math.nan,
            "latency_ms_p50": _percentile([m.latency_ms for m in solver if m.latency_ms == m.latency_ms], 50),
            "fallbacks": sum(1 for m in solver if m.fallback_used),
            "statuses": dict(Counter(m.status for m in solver)),
            "setpoints": counts.get(f"/{v}/setpoint", 0),
            "truth_samples": len(truth),
            "max_speed_mps": max((m.speed_mps for _, m in truth), default=math.nan),
            "breaches": breaches.get(v, 0),
        }
        if v in min_dist:
            row["min_distance_m"], row["min_distance_t_s"] = min_dist[v]
        vehicles[v] = row
    out["vehicles"] = vehicles
    levels: Counter[int] = Counter()
    errors: list[str] = []
    for t, m in log.messages("/events"):
        levels[m.level] += 1
        if m.level >= 4:  # foxglove.Log ERROR / FATAL
            errors.append(f"{t:.2f} s {m.name}: {m.message}")
    out["events"] = {"count": sum(levels.values()), "errors": errors}
    return out


def format_summary(s: dict[str, Any]) -> str:
    """Human-readable form of :func:`summarize_log`."""
    lines = [
        f"{s['path']}"
        + (
            ""
            if s["intact"]
            else "  (DAMAGED log: statistics cover what could be read)"
        )
    ]
    a, b = s["sim_time_s"]
    lines.append(
        f"mission {s['mission'] or '?'}  seed {s['seed']}  speed "
        f"{'?' if s['speed_factor'] is None else 'max' if s['speed_factor'] == math.inf else 'x' + format(s['speed_factor'], 'g')}  sim time {a:.1f}..{b:.1f} s"
        + (f"  fleet {s['fleet']}, clock {s['clock']}, judged from {s['judge']}" if s.get("fleet") else "")
    )
    if s.get("off_schedule"):
        reasons = (s.get("schedule") or {}).get("reasons", [])
        lines.append("OFF SCHEDULE: " + ("; ".join(reasons) if reasons else "see the result's schedule"))
    elif s.get("off_schedule") is None and s.get("fleet"):
        lines.append("schedule: unknown (the log has no result: the run did not finish)")
    sb = s.get("scoreboard")
    if sb:
        winner = sb.get("winner") or ("draw" if sb.get("is_over") else "undecided")
        lines.append(
            f"result: {winner}  sets P {sb['sets']['pursuer']} - E {sb['sets']['evader']}  "
            f"(games this set P {sb['games']['pursuer']} - E {sb['games']['evader']}, points P {sb['points']['pursuer']}"
            f" - E {sb['points']['evader']}); games played {sb['games_played']}, voided {sb['games_voided']}, "
            f"breaches P {sb['breaches']['pursuer']} E {sb['breaches']['evader']}"
            + (f"; ended: {sb['end_reason']}" if sb.get("end_reason") else "")
            + f"  [from {s['scoreboard_source']}]"
        )
    else:
        lines.append("result: no score recorded")
    hdr = f"{'vehicle':<10} {'decisions':>9} {'p50 ms':>8} {'p99 ms':>8} {'fallbacks':>9} {'min dist m':>10} {'breaches':>8}  statuses"
    lines.append(hdr)
    for v, r in s["vehicles"].items():
        md = r.get("min_distance_m")
        lines.append(
            f"{v:<10} {r['decisions']:>9} {r['solve_ms_p50']:>8.2f} {r['solve_ms_p99']:>8.2f} {r['fallbacks']:>9} "
            f"{'-' if md is None else f'{md:.2f}':>10} {r['breaches']:>8}  "
            + ", ".join(f"{k} {n}" for k, n in sorted(r["statuses"].items()))
        )
    ev = s["events"]
    lines.append(f"events: {ev['count']} ({len(ev['errors'])} errors)")
    lines.extend(f"  {e}" for e in ev["errors"][:20])
    return "\n".join(lines)
