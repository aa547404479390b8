"""The clock that decision time budgets run on.

A decision's ``time_budget_s`` (:class:`~sitl_peg.guidance.problem.MpcConfig`) is a guard: when it runs out, the
highest completed level (or a fallback) is flown and the decision says so. Which clock the guard reads depends on
how the vehicles fly:

- ``BudgetClock.WALL`` (``time.perf_counter``): the vehicles fly in real time, so a late decision is a late
  setpoint. The default, and what an onboard computer has.
- ``BudgetClock.CPU`` (``time.thread_time``, the deciding thread's CPU seconds): the simulation waits for each
  decision (lockstep and direct fleets). A busy machine then slows the run down but cannot cut a level short, so
  the same seed flies the same match beside any load; a decision that needs more CPU than its budget is still cut
  and counted.

The clock is chosen per thread with :func:`budget_clock` around ``decide``; this module holds no other state.
Clarabel's own time limit is always wall time, so under the CPU clock a solve's wall guard is
:data:`CPU_CLOCK_SOLVER_GUARD` times the CPU time left (at least :data:`CPU_CLOCK_SOLVER_FLOOR_S`): it stops a
runaway solve only, and the budget is judged between solves on the CPU clock.
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

CPU_CLOCK_SOLVER_GUARD = 20.0
CPU_CLOCK_SOLVER_FLOOR_S = 0.5


class BudgetClock(enum.Enum):
    WALL = "wall"
    CPU = "cpu"


_CLOCKS: dict[BudgetClock, Callable[[], float]] = {BudgetClock.WALL: time.perf_counter, BudgetClock.CPU: time.thread_time}
_local = threading.local()


def current_clock() -> BudgetClock:
    """The clock this thread's budgets run on."""
    clock: BudgetClock = getattr(_local, "clock", BudgetClock.WALL)
    return clock


def now_s() -> float:
    """Seconds on this thread's budget clock (only differences are meaningful)."""
    return _CLOCKS[current_clock()]()


def solver_time_limit_s(remaining_s: float) -> float:
    """Clarabel's (wall) time limit for a solve with ``remaining_s`` left on the budget clock."""
    if current_clock() is BudgetClock.CPU:
        return max(CPU_CLOCK_SOLVER_FLOOR_S, CPU_CLOCK_SOLVER_GUARD * remaining_s)
    return remaining_s


@contextmanager
def budget_clock(clock: BudgetClock) -> Iterator[None]:
    """Run the enclosed decisions (this thread) with their budgets on ``clock``."""
    previous = current_clock()
    _local.clock = clock
    try:
        yield
    finally:
        _local.clock = previous
