"""One agent per vehicle: its guidance law (in a worker), the plan it flies, and the setpoint it streams.

The match loop decides *when* an agent replans and when a plan takes effect; the agent holds the state: the
active plan (what it flies and what teammates receive as its broadcast), plans computed but not yet in effect
(a compute latency in sim time), a position hold between games, and its statistics.

Workers: a decision is CPU-bound (Python assembly + Clarabel + level-k loops). ``"process"`` (default for
``run``): the guidance object lives in its own forked process and keeps its memory (warm start, previous plan)
across decisions, so agents solve in parallel and a long solve never holds the orchestrator's GIL while the
setpoint stream must go out. ``"thread"``: for guidance objects that cannot be forked. ``"inline"``: decide in
the calling thread (lockstep runs where nothing else waits, e.g. campaigns running many matches at once).
A process worker dies with the orchestrator (parent-death signal) and ignores Ctrl-C, which the orchestrator
handles.
"""

from __future__ import annotations

import asyncio
import ctypes
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from sitl_peg.guidance import budget
from sitl_peg.guidance.base import Guidance, GuidanceDecision, Plan, PointMassState
from sitl_peg.guidance.budget import BudgetClock, budget_clock
from sitl_peg.mission import SETPOINT_MODES
from sitl_peg.orchestrator.fleet import (
    AccelerationSetpoint,
    AttitudeSetpoint,
    OffboardCommand,
    PositionSetpoint,
    PositionVelocityAccelerationSetpoint,
)
from sitl_peg.orchestrator.processes import shutdown_process_pool
from sitl_peg.rotations import quat_to_euler_zyx
from sitl_peg.vocabulary import Role

WORKER_MODES: tuple[str, ...] = ("process", "thread", "inline")


# --------------------------------------------------------------------------- worker side
_WORKER_GUIDANCE: Guidance | None = None


def _worker_init(guidance: Guidance, parent_pid: int | None = None) -> None:
    global _WORKER_GUIDANCE
    _WORKER_GUIDANCE = guidance
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the orchestrator owns Ctrl-C and closes the worker
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
        except OSError:
            pass
    if parent_pid is not None:
        if os.getppid() != parent_pid:  # the orchestrator died before the parent-death signal was armed
            os._exit(1)
        threading.Thread(target=_watch_parent, args=(parent_pid,), name="parent-watch", daemon=True).start()


def _watch_parent(parent_pid: int) -> None:
    """Exit as soon as the orchestrator is gone, whatever killed it (where no parent-death signal exists, or it was
    missed): the worker holds the orchestrator's stdout, and ``| tee`` only ends when every holder is gone."""
    while True:
        time.sleep(0.5)
        if os.getppid() != parent_pid:
            os._exit(1)


def _worker_ping() -> int:
    return os.getpid()


def _timed_decide(
    guidance: Guidance,
    clock: BudgetClock,
    t_s: float,
    own: PointMassState,
    opponents: Sequence[PointMassState],
    plans: Sequence[Plan],
) -> tuple[GuidanceDecision, float]:
    """``guidance.decide`` with its time budget on ``clock``: (decision, seconds it took on that clock)."""
    with budget_clock(clock):
        t0 = budget.now_s()
        decision = guidance.decide(t_s, own, opponents, plans)
        return decision, budget.now_s() - t0


def _worker_decide(
    clock: BudgetClock, t_s: float, own: PointMassState, opponents: Sequence[PointMassState], teammate_plans: Sequence[Plan]
) -> tuple[GuidanceDecision, float]:
    assert _WORKER_GUIDANCE is not None, "guidance worker not initialised"
    return _timed_decide(_WORKER_GUIDANCE, clock, t_s, own, opponents, teammate_plans)


def _reset(guidance: Guidance | None) -> None:
    reset = getattr(guidance, "reset", None)
    if callable(reset):
        reset()


def _worker_reset() -> None:
    _reset(_WORKER_GUIDANCE)


class GuidanceWorker:
    """Hosts one Guidance object in its own process, a thread, or inline, and runs ``decide`` there, with the
    decision's time budget on ``clock`` (:mod:`sitl_peg.guidance.budget`: wall time when the vehicles fly in real
    time, the deciding thread's CPU time when the simulation waits for the decision)."""

    def __init__(self, guidance: Guidance, mode: str = "process", clock: BudgetClock = BudgetClock.WALL) -> None:
        if mode not in WORKER_MODES:
            raise ValueError(f"worker mode must be one of {', '.join(WORKER_MODES)}, got {mode!r}")
        self.mode = mode
        self.clock = clock
        self.guidance = guidance
        self._pool: Executor | None = None
        self.pid: int | None = None

    def start(self) -> None:
        """Create the worker now (before MAVSDK starts its threads: fork is not thread-safe)."""
        if self._pool is not None or self.mode == "inline":
            self.pid = os.getpid()
            return
        if self.mode == "process":
            pool = ProcessPoolExecutor(
                max_workers=1,
                mp_context=multiprocessing.get_context("fork"),
                initializer=_worker_init,
                initargs=(self.guidance, os.getpid()),
            )
            self.pid = pool.submit(_worker_ping).result(timeout=60)
            self._pool = pool
        else:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="guidance")
            self.pid = os.getpid()

    def submit(
        self, t_s: float, own: PointMassState, opponents: Sequence[PointMassState], teammate_plans: Sequence[Plan]
    ) -> asyncio.Future[tuple[GuidanceDecision, float]]:
        """Start a decision now and return its future: (decision, solve seconds on the budget clock, measured where
        it ran). A process or thread worker computes while the caller goes on (the match loop steps the fleet
        meanwhile); ``"inline"`` computes here and returns a finished future (a raised error is in the future)."""
        loop = asyncio.get_running_loop()
        if self.mode == "inline":
            done: asyncio.Future[tuple[GuidanceDecision, float]] = loop.create_future()
            try:
                done.set_result(_timed_decide(self.guidance, self.clock, t_s, own, tuple(opponents), tuple(teammate_plans)))
            except Exception as exc:  # noqa: BLE001 - the caller sees it when it awaits the future
                done.set_exception(exc)
            return done
        assert self._pool is not None, "GuidanceWorker.start() first"
        if self.mode == "process":
            fut = self._pool.submit(_worker_decide, self.clock, t_s, own, tuple(opponents), tuple(teammate_plans))
        else:
            fut = self._pool.submit(_timed_decide, self.guidance, self.clock, t_s, own, tuple(opponents), tuple(teammate_plans))
        return asyncio.wrap_future(fut, loop=loop)

    async def decide(
        self, t_s: float, own: PointMassState, opponents: Sequence[PointMassState], teammate_plans: Sequence[Plan]
    ) -> tuple[GuidanceDecision, float]:
        """(decision, solve seconds on the budget clock, measured where it ran)."""
        return await self.submit(t_s, own, opponents, teammate_plans)

    async def reset(self) -> None:
        """Forget the guidance's memory between games, if the guidance offers ``reset()``."""
        if self.mode == "process" and self._pool is not None:
            await asyncio.wrap_future(self._pool.submit(_worker_reset))
        else:
            _reset(self.guidance)

    def close(self) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        if isinstance(pool, ProcessPoolExecutor):
            shutdown_process_pool(pool, join_s=2.0)
        else:
            pool.shutdown(wait=False, cancel_futures=True)


# --------------------------------------------------------------------------- agent
@dataclass
class AgentStats:
    """Per-agent decision accounting (shown on the scoreboard, in the result and the log)."""

    decisions: int = 0
    failures: int = 0  # decide() raised, or returned a non-finite plan
    fallbacks: int = 0
    late_plans: int = 0  # came into effect more than one control period after their observation
    skipped: int = 0  # control ticks with no new decision because the previous one was still being computed
    stalled: int = 0  # control periods without a decision because of an injected guidance stall
    over_budget: int = 0  # measured solve time above the fixed compute latency the run assumed
    solve_s_total: float = 0.0  # seconds of every decision's computation on the budget clock (CPU in lockstep)
    solve_times_s: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    latencies_s: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    statuses: dict[str, int] = field(default_factory=dict)
    last_status: str = "-"
    last_error: str = ""


@dataclass(frozen=True)
class PendingPlan:
    decision: GuidanceDecision
    observed_s: float
    active_from_s: float


class Agent:
    """Guidance state of one vehicle. ``phase_ticks``: which tick of each control period it replans on
    (teammates are staggered, so each plan accounts for the teammates' newest plans)."""

    def __init__(
        self,
        name: str,
        role: Role,
        worker: GuidanceWorker,
        *,
        setpoint_mode: str = SETPOINT_MODES[0],
        phase_ticks: int = 0,
    ) -> None:
        if setpoint_mode not in SETPOINT_MODES:
            raise ValueError(f"setpoint_mode must be one of {SETPOINT_MODES}, got {setpoint_mode!r}")
        self.name = name
        self.role = role
        self.worker = worker
        self.setpoint_mode = setpoint_mode
        self.phase_ticks = phase_ticks
        self.plan: Plan | None = None  # active: flown and broadcast to teammates
        self.decision: GuidanceDecision | None = None
        self.pending: deque[PendingPlan] = deque()
        self.in_flight: asyncio.Future[tuple[GuidanceDecision, float]] | None = None  # a decision computing
        self.in_flight_observed_s = math.nan
        self.yaw_rad = 0.0
        self.hold_position_ned_m: tuple[float, float, float] | None = None
        self.guidance_enabled = False
        self.last_period = -1  # control period index of the newest decision started
        self.stalled_until_s = -math.inf  # fault injection: no decisions before this sim time
        self.stats = AgentStats()

    # -- modes ------------------------------------------------------------
    def hold(self, position_ned_m: Sequence[float] | np.ndarray) -> None:
        """Stream a fixed position setpoint (repositioning, after a fault); guidance paused, plans dropped."""
        self.guidance_enabled = False
        self.pending.clear()
        p = np.asarray(position_ned_m, dtype=float)
        self.hold_position_ned_m = (float(p[0]), float(p[1]), float(p[2]))

    def engage(self) -> None:
        """Start flying the guidance: the hold stays until the first plan takes effect."""
        self.plan = None
        self.decision = None
        self.pending.clear()
        self.last_period = -1
        self.guidance_enabled = True

    # -- decisions ----------------------------------------------------------
    def accept(self, decision: GuidanceDecision, solve_s: float, observed_s: float, active_from_s: float,
               control_period_s: float, budget_s: float | None) -> bool:  # fmt: skip
        """Account for a finished decision and queue it to take effect at ``active_from_s``; False (counted as a
        failure) for a plan with non-finite values."""
        st = self.stats
        plan = decision.plan
        if not (np.all(np.isfinite(plan.positions_ned_m)) and np.all(np.isfinite(plan.velocities_ned_mps))):
            st.failures += 1
            st.last_error = "plan with non-finite values rejected"
            return False
        st.decisions += 1
        st.solve_times_s.append(solve_s)
        st.solve_s_total += solve_s
        st.latencies_s.append(active_from_s - observed_s)
        status = decision.stats.status
        st.last_status = status
        st.statuses[status] = st.statuses.get(status, 0) + 1
        if decision.stats.fallback:
            st.fallbacks += 1
        if active_from_s - observed_s > control_period_s + 1e-9:
            st.late_plans += 1
        if budget_s is not None and solve_s > budget_s:
            st.over_budget += 1
        self.pending.append(PendingPlan(decision, observed_s, active_from_s))
        return True

    def failed(self, exc: BaseException) -> None:
        self.stats.failures += 1
        self.stats.last_error = f"{type(exc).__name__}: {exc}"

    def activate_due(self, t_s: float) -> PendingPlan | None:
        """Put every queued plan due at ``t_s`` into effect (the newest wins); the one now active, if any changed."""
        done: PendingPlan | None = None
        while self.pending and self.pending[0].active_from_s <= t_s + 1e-9:
            done = self.pending.popleft()
        if done is not None and self.guidance_enabled:
            self.decision = done.decision
            self.plan = done.decision.plan
            _, _, self.yaw_rad = quat_to_euler_zyx(done.decision.attitude_q_wxyz)
            return done
        return None

    # -- the setpoint -----------------------------------------------------
    def command(self, t_s: float) -> OffboardCommand | None:
        """The offboard setpoint for sim time ``t_s``: the active plan sampled there, or the hold."""
        if self.plan is None or not self.guidance_enabled:
            if self.hold_position_ned_m is None:
                return None
            return PositionSetpoint(self.hold_position_ned_m, self.yaw_rad)
        if self.setpoint_mode == "position_velocity_acceleration":
            pos, vel, acc = self.plan.sample(t_s)
            return PositionVelocityAccelerationSetpoint(
                (float(pos[0]), float(pos[1]), float(pos[2])),
                (float(vel[0]), float(vel[1]), float(vel[2])),
                (float(acc[0]), float(acc[1]), float(acc[2])),
                self.yaw_rad,
            )
        if self.setpoint_mode == "acceleration":
            _, _, acc = self.plan.sample(t_s)
            return AccelerationSetpoint((float(acc[0]), float(acc[1]), float(acc[2])))
        assert self.decision is not None
        roll, pitch, yaw = quat_to_euler_zyx(self.decision.attitude_q_wxyz)
        return AttitudeSetpoint(roll, pitch, yaw, float(self.decision.thrust_normalised))
