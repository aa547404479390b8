"""A driven point-mass match that emits a realistic run's events to the run sinks (the MCAP log, and any others
such as the live view), without MAVLink.

Used by the recorder/replay tests and ``sitl-peg bench log`` as a workload with the orchestrator's rates and
shapes: truth, telemetry (one step late) and setpoints at ``setpoint_hz``, guidance decisions with an
N-step plan and predicted opponents at ``control_hz``, scoring by the real game layer (:class:`MatchScore`).
Pursuers fly pure pursuit with lead, the evader flees the closest pursuer and is pushed back from the walls;
both are acceleration- and speed-limited. Solver statistics are drawn from a seeded log-normal, with
occasional fallbacks. It is a workload generator, not a guidance law.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitl_peg.game.match import BreachReport, RefereePhase, RefereeUpdate
from sitl_peg.game.scoring import MatchScore, ScoringRules
from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance.base import GuidanceDecision, Plan, Role, SolverStats
from sitl_peg.orchestrator.fleet import ObservedState, PositionVelocityAccelerationSetpoint, TruthState, VehicleHealth
from sitl_peg.orchestrator.sinks import (
    DecisionMade,
    FanoutSink,
    RefereeUpdated,
    RunFinished,
    RunSink,
    RunStarted,
    SetpointSent,
    StatusChanged,
    TelemetrySampled,
    TextLogged,
    TruthSampled,
)
from sitl_peg.recorder.sink import McapSink
from sitl_peg.rotations import GRAVITY_MPS2, attitude_from_thrust_direction

DEFAULT_VOLUME = EngagementVolume((-10.0, -10.0, -12.0), (10.0, 10.0, -2.0))
DEFAULT_RULES = ScoringRules(
    time_point_period_s=0.1,
    capture_radius_m=3.0,
    time_points_per_game=20,
    set_win_lead=2,
    set_win_games=3,
    sets_per_match=5,
    sets_to_win_match=3,
)
MISSION_TOML = """[mission]
name = "synthetic"
description = "point-mass workload written by sitl_peg.recorder.synthetic"
"""


@dataclass(frozen=True)
class SyntheticResult:
    path: Path
    duration_s: float
    vehicle_steps: int  # setpoint ticks x vehicles
    write_time_s: float  # wall time spent inside the sinks
    write_cpu_s: float  # CPU time of this thread inside the sinks (insensitive to other processes)
    snapshot: dict[str, Any]  # the scoreboard the "run" would print
    score_events: int


def _timed(acc: list[float], fn: Callable[..., None], *args: Any, **kw: Any) -> None:
    t0, c0 = time.perf_counter(), time.thread_time()
    fn(*args, **kw)
    acc[0] += time.perf_counter() - t0
    acc[1] += time.thread_time() - c0


def run_synthetic_match(
    path: Path,
    *,
    pursuers: int = 1,
    duration_s: float = 20.0,
    setpoint_hz: float = 50.0,
    control_hz: float = 10.0,
    horizon_steps: int = 20,
    seed: int = 1,
    rules: ScoringRules = DEFAULT_RULES,
    volume: EngagementVolume = DEFAULT_VOLUME,
    breach_at_s: float | None = None,
    close: bool = True,
    sinks: tuple[RunSink, ...] = (),
) -> SyntheticResult:
    """Simulate a match and emit its events to an MCAP log at ``path`` and to ``sinks``; ``breach_at_s`` pushes
    the evader out of the volume once at that time. With ``close=False`` the sinks are left open (crash tests)."""
    if pursuers < 1:
        raise ValueError(f"pursuers must be >= 1, got {pursuers}")
    rng = np.random.default_rng(seed)
    names = [f"pursuer_{i}" for i in range(pursuers)] + ["evader"]
    roles = {n: (Role.EVADER if n == "evader" else Role.PURSUER) for n in names}
    a_max = {n: (8.0 if roles[n] is Role.PURSUER else 5.0) for n in names}
    v_max = {n: (7.0 if roles[n] is Role.PURSUER else 5.0) for n in names}
    out = FanoutSink([McapSink(Path(path)), *sinks])
    acc = [0.0, 0.0]
    score = MatchScore(rules)

    def starts() -> dict[str, np.ndarray]:
        lo, hi = volume.lower + 2.0, volume.upper - 2.0
        return {n: rng.uniform(lo, hi) for n in names}

    pos = starts()
    vel = {n: np.zeros(3) for n in names}
    prev = {n: (pos[n].copy(), vel[n].copy()) for n in names}
    dt = 1.0 / setpoint_hz
    steps_per_plan = max(1, round(setpoint_hz / control_hz))
    steps_per_point = max(1, round(rules.time_point_period_s / dt))
    plan_dt = 1.0 / control_hz
    plans: dict[str, Plan] = {}
    rates = {n: np.zeros(3) for n in names}

    _timed(
        acc,
        out.on_run_started,
        RunStarted(
            mission_name="synthetic", mission_toml=MISSION_TOML,
            airframes_toml={n: f'name = "{"x500" if roles[n] is Role.PURSUER else "agile"}"\n' for n in names},
            seed=seed, speed_factor=1.0, fleet="synthetic", clock="lockstep", judge="truth",
            software_versions={"sitl_peg": "synthetic"}, command_line=["synthetic", str(path)], scoring_rules=rules,
            volume=volume, roles={n: r.value for n, r in roles.items()},
        ),
    )  # fmt: skip
    for n in names:
        _timed(acc, out.on_status, StatusChanged(0.0, n, VehicleHealth(True, True, "OFFBOARD", True, True, 0.0)))
    _timed(acc, out.on_text, TextLogged(0.0, "match started", "info", "synthetic"))

    def referee(t: float, events: Any, breaches: Any = (), distances: Any = None) -> None:
        up = RefereeUpdate(t, RefereePhase.PLAYING, tuple(events), tuple(breaches), distances or {})
        _timed(acc, out.on_referee, RefereeUpdated(up, score.snapshot()))

    def command(n: str) -> np.ndarray:
        """Kinematic acceleration command (NED)."""
        e = pos["evader"]
        if roles[n] is Role.PURSUER:
            rel, rv = e - pos[n], vel["evader"] - vel[n]
            t_go = min(
                2.0,
                float(np.linalg.norm(rel)) / max(1.0, float(np.linalg.norm(rv)) + 1.0),
            )
            a = 2.0 * (rel + rv * t_go) - 1.0 * vel[n]
        else:
            closest = min(
                (p for p in names if roles[p] is Role.PURSUER),
                key=lambda p: np.linalg.norm(pos[p] - e),
            )
            away = e - pos[closest]
            a = 4.0 * away / max(0.5, float(np.linalg.norm(away))) - 0.5 * vel[n]
            a += 3.0 * np.maximum(0.0, volume.lower + 2.5 - e) - 3.0 * np.maximum(
                0.0, e - (volume.upper - 2.5)
            )
        nrm = float(np.linalg.norm(a))
        return a if nrm <= a_max[n] else a * (a_max[n] / nrm)

    def rollout(n: str, a: np.ndarray, t0: float) -> Plan:
        p, v = pos[n].copy(), vel[n].copy()
        ps, vs = [p.copy()], [v.copy()]
        for _ in range(horizon_steps):
            v = v + a * plan_dt
            sp = float(np.linalg.norm(v))
            if sp > v_max[n]:
                v *= v_max[n] / sp
            p = p + v * plan_dt
            ps.append(p.copy())
            vs.append(v.copy())
        u = np.tile(a - np.array([0.0, 0.0, GRAVITY_MPS2]), (horizon_steps, 1))
        return Plan(t0, plan_dt, np.array(ps), np.array(vs), u)

    n_steps = round(duration_s * setpoint_hz)
    breached = False
    cmd = {n: np.zeros(3) for n in names}
    for k in range(n_steps + 1):
        t = k * dt
        if k % steps_per_plan == 0:  # replanning
            for n in names:
                cmd[n] = command(n)
                plans[n] = rollout(n, cmd[n], t)
            for n in names:
                opp = tuple(plans[o] for o in names if roles[o] is not roles[n])
                u = plans[n].specific_thrust_ned_mps2[0]
                fallback = "shifted_plan" if rng.random() < 0.02 else None
                stats = SolverStats(
                    status="fallback" if fallback else "solved",
                    iterations=int(rng.integers(8, 25)),
                    solve_time_s=float(rng.lognormal(math.log(0.006), 0.35)),
                    fallback=fallback,
                    level_k=1 if roles[n] is Role.PURSUER else 0,
                    solves=2,
                )
                dec = GuidanceDecision(
                    acceleration_ned_mps2=cmd[n],
                    attitude_q_wxyz=attitude_from_thrust_direction(-u, 0.0),
                    thrust_normalised=float(np.linalg.norm(u)) / 30.0,
                    plan=plans[n],
                    stats=stats,
                    predicted_opponents=opp,
                )
                _timed(acc, out.on_decision, DecisionMade(t, n, dec, stats.solve_time_s, dt, t + dt, False))
        for n in names:  # integrate and log at the setpoint rate
            u = cmd[n] - np.array([0.0, 0.0, GRAVITY_MPS2])
            q = attitude_from_thrust_direction(-u, 0.0)
            prev[n] = (pos[n].copy(), vel[n].copy())
            vel[n] = vel[n] + cmd[n] * dt
            sp = float(np.linalg.norm(vel[n]))
            if sp > v_max[n]:
                vel[n] *= v_max[n] / sp
            pos[n] = pos[n] + vel[n] * dt
            rates[n] = 0.9 * rates[n] + 0.1 * rng.normal(0.0, 0.2, 3)
            _timed(acc, out.on_truth, TruthSampled(n, TruthState(t, pos[n], vel[n], q, rates[n])))
            _timed(acc, out.on_telemetry, TelemetrySampled(n, ObservedState(t, prev[n][0], prev[n][1], q)))
            p_sp, v_sp, a_sp = plans[n].sample(t + dt)
            cmd_sp = PositionVelocityAccelerationSetpoint(tuple(p_sp), tuple(v_sp), tuple(a_sp), 0.0)  # type: ignore[arg-type]
            _timed(acc, out.on_setpoint, SetpointSent(t, n, cmd_sp))
        if breach_at_s is not None and not breached and t >= breach_at_s:
            breached = True
            pos["evader"] = volume.upper + np.array([0.0, 0.0, 0.8])
            depth = volume.breach_depth_m(pos["evader"])
            action = score.breach_action(Role.EVADER)
            evs = score.apply_breach(t, "evader", Role.EVADER, depth)
            referee(t, evs, (BreachReport(t, "evader", Role.EVADER, depth, action),))
            pos = starts()
            vel = {n: np.zeros(3) for n in names}
        if k % steps_per_point == 0 and k > 0 and not score.is_over:
            dists = {
                p: float(np.linalg.norm(pos[p] - pos["evader"]))
                for p in names
                if roles[p] is Role.PURSUER
            }
            evs = score.award_time_point(t, min(dists.values()))
            referee(t, evs, (), dists)
            if any(e.kind.value in ("game_point", "set") for e in evs):  # new game: reposition
                pos = starts()
                vel = {n: np.zeros(3) for n in names}
                _timed(acc, out.on_text, TextLogged(t, "repositioning for the next game", "info", "synthetic"))
    snap = score.snapshot()
    if close:
        _timed(acc, out.on_run_finished, RunFinished({"scoreboard": snap, "reason": "synthetic run finished"}))
        _timed(acc, out.close)
    return SyntheticResult(
        path=Path(path),
        duration_s=n_steps * dt,
        vehicle_steps=(n_steps + 1) * len(names),
        write_time_s=acc[0],
        write_cpu_s=acc[1],
        snapshot=snap,
        score_events=len(score.events),
    )
