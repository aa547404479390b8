"""The clock decision budgets run on: wall time on the wall clock, the deciding thread's CPU time in lockstep."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np

from sitl_peg.guidance import budget
from sitl_peg.guidance.base import GuidanceDecision, PointMassState
from sitl_peg.guidance.budget import BudgetClock, budget_clock
from sitl_peg.mission import MISSIONS_DIR
from sitl_peg.orchestrator.agent import GuidanceWorker
from sitl_peg.orchestrator.api import prepare
from sitl_peg.orchestrator.run import RunOptions

QUICK = MISSIONS_DIR / "quick_one_vs_one.toml"


def test_waiting_costs_wall_time_but_no_cpu_time():
    with budget_clock(BudgetClock.CPU):
        t0 = budget.now_s()
        time.sleep(0.2)
        cpu = budget.now_s() - t0
    t0 = budget.now_s()
    time.sleep(0.2)
    wall = budget.now_s() - t0
    assert cpu < 0.05 and wall >= 0.19


def test_the_clock_is_chosen_per_thread_and_restored():
    seen: list[BudgetClock] = []
    with budget_clock(BudgetClock.CPU):
        t = threading.Thread(target=lambda: seen.append(budget.current_clock()))
        t.start()
        t.join()
        assert budget.current_clock() is BudgetClock.CPU
    assert seen == [BudgetClock.WALL] and budget.current_clock() is BudgetClock.WALL


def test_under_the_cpu_clock_clarabel_keeps_only_a_runaway_guard():
    assert budget.solver_time_limit_s(0.01) == 0.01
    with budget_clock(BudgetClock.CPU):
        assert budget.solver_time_limit_s(0.01) >= budget.CPU_CLOCK_SOLVER_FLOOR_S
        assert budget.solver_time_limit_s(1.0) == budget.CPU_CLOCK_SOLVER_GUARD


class _WaitingGuidance:
    """The quick mission's pursuer guidance, after a wait (a machine busy with something else)."""

    def __init__(self) -> None:
        _, guidances = prepare(QUICK)
        self.inner = guidances["pursuer"]
        self.role = self.inner.role

    def decide(self, t_s, own, opponents, teammate_plans=()) -> GuidanceDecision:
        time.sleep(0.15)
        return self.inner.decide(t_s, own, opponents, teammate_plans)


def _solve_s(clock: BudgetClock, mode: str) -> float:
    worker = GuidanceWorker(_WaitingGuidance(), mode=mode, clock=clock)  # type: ignore[arg-type]
    worker.start()
    try:
        own = PointMassState(np.array([0.0, 0.0, -5.0]), np.zeros(3))
        evader = PointMassState(np.array([4.0, 0.0, -5.0]), np.zeros(3))
        decision, solve_s = asyncio.run(worker.decide(0.0, own, (evader,), ()))
        assert decision.plan.positions_ned_m.shape[1] == 3
    finally:
        worker.close()
    return solve_s


def test_a_worker_times_decisions_on_its_budget_clock():
    for mode in ("inline", "thread"):
        assert _solve_s(BudgetClock.WALL, mode) >= 0.14
        assert _solve_s(BudgetClock.CPU, mode) < 0.05


def test_lockstep_runs_budget_on_cpu_time_and_wall_clock_runs_on_wall_time():
    assert RunOptions().budget_clock_mode() is BudgetClock.CPU
    assert RunOptions(clock="wall").budget_clock_mode() is BudgetClock.WALL
    assert RunOptions(budget_clock="wall").budget_clock_mode() is BudgetClock.WALL
