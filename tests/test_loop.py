"""The match loop over fleets: every fault rule with a scripted in-memory fleet, and the in-process fleet's
lockstep determinism at several speed factors."""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field

import numpy as np
import pytest

from sitl_peg.guidance.base import GuidanceDecision, Plan, SolverStats
from sitl_peg.mission import MISSIONS_DIR, load_mission, sample_initial_positions
from sitl_peg.orchestrator import run_match
from sitl_peg.orchestrator.agent import GuidanceWorker
from sitl_peg.orchestrator.fleet import (
    ClockMode,
    FleetCommandError,
    JudgeSource,
    ObservedState,
    PositionSetpoint,
    PositionVelocityAccelerationSetpoint,
    TruthState,
    VehicleHealth,
)
from sitl_peg.orchestrator.loop import FaultKind, LoopSettings, MatchAborted, MatchLoop
from sitl_peg.orchestrator.run import make_agents
from sitl_peg.orchestrator.sinks import CollectingSink, DecisionMade, RefereeUpdated
from sitl_peg.vocabulary import Role

QUICK = MISSIONS_DIR / "quick_one_vs_one.toml"


class _Chase:
    """Guidance: a straight two-point plan to the opponent (pursuer) or away from it (evader)."""

    def __init__(self, role: Role) -> None:
        self.role = role

    def decide(self, t_s, own, opponents, teammate_plans):
        d = opponents[0].position_ned_m - own.position_ned_m
        d = d if self.role is Role.PURSUER else -d
        target = own.position_ned_m + 0.3 * d / max(float(np.linalg.norm(d)), 1e-6)
        pos = np.stack([own.position_ned_m, target])
        plan = Plan(t_s, 0.1, pos, np.zeros((2, 3)), np.array([[0.0, 0.0, -9.80665]]))
        return GuidanceDecision(np.zeros(3), np.array([1.0, 0, 0, 0]), 0.5, plan, SolverStats("solved"))


@dataclass
class _Vehicle:
    position: np.ndarray
    mode: str = "OFFBOARD"
    alive: bool = True
    connected: bool = True
    telemetry_t: float = 0.0
    frozen: bool = False  # alive but its telemetry stops
    stuck: bool = False  # in OFFBOARD but it does not move
    log: list[object] = field(default_factory=list)


class ScriptedFleet:
    """An in-memory fleet: each vehicle jumps to its newest position setpoint; faults are set by the test."""

    kind = "scripted"
    clock_mode = ClockMode.LOCKSTEP
    judge = JudgeSource.TRUTH
    tick_s = 0.02

    def __init__(self, positions: dict[str, np.ndarray]) -> None:
        self.names = tuple(positions)
        self.v = {n: _Vehicle(np.array(p, dtype=float)) for n, p in positions.items()}
        self.t = 0.0
        self.restarts: list[str] = []
        self.refuse_restart = False

    def now_s(self) -> float:
        return self.t

    def observe(self, name: str) -> ObservedState:
        v = self.v[name]
        return ObservedState(v.telemetry_t, v.position.copy(), np.zeros(3), np.array([1.0, 0, 0, 0]))

    def truth(self, name: str) -> TruthState:
        v = self.v[name]
        return TruthState(self.t, v.position.copy(), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))

    def health(self, name: str) -> VehicleHealth:
        v = self.v[name]
        return VehicleHealth(v.alive, v.connected, v.mode, True, True, self.t - v.telemetry_t)

    def send(self, name: str, command) -> None:
        v = self.v[name]
        v.log.append(command)
        if isinstance(command, (PositionSetpoint, PositionVelocityAccelerationSetpoint)) and v.mode == "OFFBOARD" and not v.stuck:
            v.position = np.array(command.position_ned_m, dtype=float)

    async def advance_to(self, t_s: float) -> None:
        self.t = t_s
        for v in self.v.values():
            if not v.frozen:
                v.telemetry_t = t_s

    async def restart_offboard(self, name: str, position_ned_m, yaw_rad: float) -> None:
        if self.refuse_restart:
            raise FleetCommandError(f"vehicle {name!r}: offboard start refused")
        self.restarts.append(name)
        self.v[name].mode = "OFFBOARD"


def _loop(hook=None, **settings) -> tuple[MatchLoop, ScriptedFleet, CollectingSink]:
    mission = load_mission(QUICK)
    starts = sample_initial_positions(mission, 0, 0)
    fleet = ScriptedFleet({n: p for n, p in starts.items()})
    workers = {v.name: GuidanceWorker(_Chase(v.role), mode="inline") for v in mission.vehicles}
    agents = make_agents(mission, workers, "position_velocity_acceleration", 5)
    sink = CollectingSink()
    s = LoopSettings(control_hz=10.0, compute_latency_s=0.02, **settings)
    loop = MatchLoop(fleet, agents, mission.make_referee(), lambda r: sample_initial_positions(mission, r.set_index, r.game_index), s, sink)
    loop.tick_hook = hook
    return loop, fleet, sink


def _after(seconds: float, action):
    """A tick hook that runs ``action(loop, fleet)`` once, ``seconds`` into the first game."""
    done: list[bool] = []

    def hook(loop: MatchLoop, t: float) -> None:
        start = loop.referee.game_start_s
        if start is not None and t - start >= seconds and not done:
            done.append(True)
            action(loop, loop.fleet)

    return hook


def test_a_match_on_a_healthy_fleet_is_decided_and_plans_take_effect_after_the_latency():
    loop, _, sink = _loop()
    asyncio.run(loop.run())
    assert loop.referee.score.is_over and not loop.faults
    decisions = sink.of(DecisionMade)
    assert decisions and all(math.isclose(d.active_from_s - d.t_s, 0.02, abs_tol=1e-9) for d in decisions)
    assert all(not d.late for d in decisions)
    assert sink.of(RefereeUpdated)[-1].update.match_over
    summary = loop.schedule_summary()
    assert summary["off_schedule"] is False and summary["vehicles"]["pursuer"]["decisions"] == len(
        [d for d in decisions if d.vehicle == "pursuer"]
    )


@pytest.mark.parametrize(
    "break_it, kind, words",
    [
        (lambda f: setattr(f.v["evader"], "alive", False), FaultKind.VEHICLE_LOST, "vehicle lost: evader (process exited)"),
        (lambda f: (setattr(f.v["evader"], "connected", False), setattr(f.v["evader"], "frozen", True)),
         FaultKind.VEHICLE_LOST, "vehicle lost: evader (no telemetry"),
        (lambda f: setattr(f.v["evader"], "frozen", True), FaultKind.VEHICLE_LOST, "vehicle lost: evader (no telemetry"),
    ],
)
def test_a_lost_vehicle_voids_the_game_and_aborts_the_match(break_it, kind, words):
    loop, fleet, _ = _loop(_after(0.3, lambda loop, f: break_it(f)))
    with pytest.raises(MatchAborted, match="vehicle lost: evader"):
        asyncio.run(loop.run())
    assert loop.faults[0].kind is kind and loop.faults[0].reason.startswith(words)
    assert loop.referee.score.snapshot()["games_voided"] == 1
    # every agent holds where it is (the fleet's teardown then lands them)
    assert all(not a.guidance_enabled and isinstance(a.command(fleet.t), PositionSetpoint) for a in loop.agents.values())


def test_a_link_that_reports_disconnected_while_telemetry_arrives_loses_no_vehicle():
    loop, _, _ = _loop(_after(0.3, lambda loop, f: setattr(f.v["evader"], "connected", False)))
    asyncio.run(loop.run())
    assert loop.referee.score.is_over and not loop.faults


def test_an_offboard_loss_voids_the_game_recovers_the_vehicle_and_the_match_goes_on():
    loop, fleet, sink = _loop(_after(0.3, lambda loop, f: setattr(f.v["pursuer"], "mode", "HOLD")))
    asyncio.run(loop.run())
    assert [f.kind for f in loop.faults] == [FaultKind.OFFBOARD_LOST]
    assert fleet.restarts == ["pursuer"]
    snap = loop.referee.score.snapshot()
    assert snap["games_voided"] == 1 and snap["is_over"]
    assert any("OFFBOARD recovered (1/2)" in e.text for e in sink.events if hasattr(e, "text"))


def test_offboard_losses_beyond_the_recovery_budget_abort_the_match():
    def lose_every_game(loop: MatchLoop, t: float) -> None:
        if loop.referee.game_start_s is not None and t - loop.referee.game_start_s > 0.2:
            loop.fleet.v["evader"].mode = "POSCTL"

    loop, _, _ = _loop(lose_every_game, max_offboard_recoveries=1)
    with pytest.raises(MatchAborted, match="no offboard recoveries left"):
        asyncio.run(loop.run())
    assert [f.kind for f in loop.faults] == [FaultKind.OFFBOARD_LOST] * 2


def test_a_failed_offboard_recovery_aborts_the_match():
    def refuse(loop, f):
        f.refuse_restart = True
        f.v["pursuer"].mode = "HOLD"

    loop, _, _ = _loop(_after(0.3, refuse))
    with pytest.raises(MatchAborted, match="recovery failed: vehicle 'pursuer': offboard start refused"):
        asyncio.run(loop.run())


def test_a_vehicle_that_never_reaches_its_start_times_the_repositioning_out():
    loop, fleet, _ = _loop(reposition_timeout_s=1.0)
    fleet.v["evader"].stuck = True  # in OFFBOARD, but it does not move
    fleet.v["evader"].position += 5.0
    with pytest.raises(MatchAborted, match="repositioning timed out after 1 s of sim time"):
        asyncio.run(loop.run())
    assert not loop.faults


def test_a_guidance_that_raises_is_counted_and_the_match_goes_on():
    class Broken(_Chase):
        def decide(self, *a):
            raise RuntimeError("solver exploded")

    loop, _, sink = _loop()
    loop.agents["evader"].worker = GuidanceWorker(Broken(Role.EVADER), mode="inline")
    asyncio.run(loop.run())
    assert loop.referee.score.is_over
    assert loop.agents["evader"].stats.failures > 0 and loop.agents["evader"].stats.decisions == 0
    assert any("guidance failed: RuntimeError: solver exploded" in getattr(e, "text", "") for e in sink.events)


def _direct(speed_factor: float, worker_mode: str = "inline", sinks=()):
    mission = load_mission(QUICK).with_overrides(
        values={"rates.compute_latency_s": 0.02, "scoring.time_points_per_game": 6, "limits.game_time_limit_s": 2.0,
                "limits.match_time_limit_s": 40.0}
    )
    return run_match(mission, fleet="direct", speed_factor=speed_factor, quiet=True, record=False,
                     worker_mode=worker_mode, handle_signals=False, sinks=sinks)  # fmt: skip


def test_the_direct_fleet_gives_the_same_match_bit_for_bit_at_any_speed_factor():
    runs = [_direct(math.inf), _direct(3.0), _direct(math.inf, worker_mode="process")]
    first = runs[0]
    assert first.scoreboard["is_over"] and not first.aborted
    for r in runs[1:]:
        assert r.scoreboard == first.scoreboard
        assert r.sim_duration_s == first.sim_duration_s
        for name in ("pursuer", "evader"):
            assert r.vehicles[name]["decisions"] == first.vehicles[name]["decisions"]
            assert r.vehicles[name]["statuses"] == first.vehicles[name]["statuses"]
    assert first.clock == "lockstep" and first.fleet == "direct" and first.judge == "truth"


class _IdleCounting(CollectingSink):
    """Counts the loop's idle calls and the decisions made between two of them."""

    def __init__(self) -> None:
        super().__init__()
        self.idles = 0
        self.decisions_since_idle = 0
        self.most_decisions_between_idles = 0

    def on_decision(self, e: DecisionMade) -> None:
        super().on_decision(e)
        self.decisions_since_idle += 1
        self.most_decisions_between_idles = max(self.most_decisions_between_idles, self.decisions_since_idle)

    def idle(self) -> None:
        self.idles += 1
        self.decisions_since_idle = 0


def test_sinks_do_their_deferred_work_while_the_loop_waits_for_the_guidance_workers():
    sink = _IdleCounting()
    result = _direct(math.inf, worker_mode="process", sinks=(sink,))
    assert result.scoreboard["is_over"]
    decisions = len(sink.of(DecisionMade))
    assert decisions > 20
    # every control tick's decisions compute in the workers while the loop steps a tick, then it waits for them
    assert sink.idles >= decisions // 2
    assert sink.most_decisions_between_idles <= 2


def test_the_pacer_keeps_sim_time_at_the_speed_factor_and_max_never_waits():
    from sitl_peg.orchestrator.fleet import SPEED_MAX, Pacer

    async def run(k: float) -> float:
        pacer = Pacer(k)
        pacer.start(0.0)
        t0 = time.monotonic()
        for i in range(1, 26):
            await pacer.wait_for(i * 0.02)
        return time.monotonic() - t0

    assert asyncio.run(run(2.0)) >= 0.25 * 0.98  # 0.5 s of sim at 2x: at least 0.25 s of wall time
    assert asyncio.run(run(SPEED_MAX)) < 0.25


class WallScriptedFleet(ScriptedFleet):
    """The scripted fleet on the wall clock: sim time is wall time since the start."""

    clock_mode = ClockMode.WALL

    def __init__(self, positions: dict[str, np.ndarray]) -> None:
        super().__init__(positions)
        self.t0 = time.monotonic()

    def now_s(self) -> float:
        return time.monotonic() - self.t0

    async def advance_to(self, t_s: float) -> None:
        delay = t_s - self.now_s()
        if delay > 0:
            await asyncio.sleep(delay)
        for v in self.v.values():
            if not v.frozen:
                v.telemetry_t = self.now_s()

    def health(self, name: str) -> VehicleHealth:
        v = self.v[name]
        return VehicleHealth(v.alive, v.connected, v.mode, True, True, 0.0)


class _SlowChase(_Chase):
    """Thinks for longer than the control period (0.1 s), like a heavy solver on a slow onboard computer."""

    def decide(self, *a):
        time.sleep(0.15)
        return super().decide(*a)


def test_on_the_wall_clock_late_plans_are_counted_and_the_run_says_it_was_off_schedule():
    from sitl_peg.orchestrator.sinks import ScheduleWarning

    mission = load_mission(QUICK).with_overrides(values={"scoring.time_points_per_game": 5, "limits.game_time_limit_s": 1.5})
    starts = sample_initial_positions(mission, 0, 0)
    fleet = WallScriptedFleet(dict(starts))
    workers = {v.name: GuidanceWorker(_SlowChase(v.role), mode="thread") for v in mission.vehicles}
    for w in workers.values():
        w.start()
    agents = make_agents(mission, workers, "position_velocity_acceleration", 5)
    sink = CollectingSink()
    loop = MatchLoop(fleet, agents, mission.make_referee(), lambda r: starts, LoopSettings(control_hz=10.0), sink)
    try:
        asyncio.run(loop.run())
    finally:
        for w in workers.values():
            w.close()
    summary = loop.schedule_summary()
    assert summary["off_schedule"] is True
    pursuer = summary["vehicles"]["pursuer"]
    assert pursuer["late_plans"] >= 1 and pursuer["late_share"] > 0.05
    assert pursuer["skipped_decisions"] >= 1  # the next decision came due while the last one was still thinking
    warnings = sink.of(ScheduleWarning)
    assert {w.vehicle for w in warnings} >= {"pursuer", "evader"}
    late = [d for d in sink.of(DecisionMade) if d.late]
    assert late and all(d.active_from_s - d.t_s > 0.1 for d in late)


@pytest.mark.parametrize(("late", "skipped", "off"), [(0, 1, False), (2, 3, False), (3, 3, True), (0, 6, True)])
def test_off_schedule_counts_late_and_skipped_plans_against_one_limit(late: int, skipped: int, off: bool) -> None:
    from sitl_peg.orchestrator.agent import Agent
    from sitl_peg.orchestrator.fleet import ClockMode
    from sitl_peg.orchestrator.loop import ScheduleAccount

    agent = Agent("pursuer", Role.PURSUER, GuidanceWorker(_Chase(Role.PURSUER), mode="inline"))
    agent.stats.decisions, agent.stats.late_plans, agent.stats.skipped = 100, late, skipped
    summary = ScheduleAccount(ticks=1000).summary({"pursuer": agent}, ClockMode.WALL, 0.05)
    assert summary["off_schedule"] is off  # 5 % of the 100 + skipped plans due
    assert summary["vehicles"]["pursuer"]["skipped_decisions"] == skipped  # shown whether or not it flags the run
    if off:
        assert "pursuer" in summary["reasons"][0] and f"{late} of 100 plans late" in summary["reasons"][0]
