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
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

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


_WORKER_CALLS: dict[str, Callable[..., Any]] = {"decide": _worker_decide, "reset": _worker_reset, "ping": os.getpid}
_STOP = "stop"


def _serve(conn: Connection, parent_end: Connection, guidance: Guidance, parent_pid: int) -> None:
    """The guidance process: (call name, args) in, (True, result) or (False, error) out, one at a time, until
    ``stop`` or the orchestrator's end of the pipe closes (the fork's copy of that end is closed first; a worker
    forked later holds a copy too, hence the explicit ``stop``)."""
    parent_end.close()
    _worker_init(guidance, parent_pid)
    while True:
        try:
            name, args = conn.recv()
        except (EOFError, OSError):
            return
        if name == _STOP:
            return
        try:
            reply: tuple[bool, Any] = (True, _WORKER_CALLS[name](*args))
        except Exception as exc:  # noqa: BLE001 - sent back to the caller, who decides
            reply = (False, exc)
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return
        except Exception as exc:  # noqa: BLE001 - an unpicklable result or error: say what it was
            conn.send((False, RuntimeError(f"guidance worker: cannot send the {name} result back: {exc!r}")))


class _ProcessHost:
    """One forked guidance process and the orchestrator's end of its pipe. A call is pickled and written by the
    caller's thread and its reply read by the event loop when the pipe is readable: no executor feeder or
    management thread contends for the GIL with the loop (each submit to a process pool cost the loop up to a GIL
    switch interval). Replies come in call order."""

    def __init__(self, guidance: Guidance) -> None:
        ctx = multiprocessing.get_context("fork")
        self.conn, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(target=_serve, args=(child, self.conn, guidance, os.getpid()), name="guidance", daemon=True)
        self.process.start()
        child.close()
        self._waiting: deque[asyncio.Future[Any]] = deque()
        self._reader_loop: asyncio.AbstractEventLoop | None = None

    def call_blocking(self, name: str, timeout_s: float) -> Any:
        """A call outside any event loop (start-up)."""
        self.conn.send((name, ()))
        if not self.conn.poll(timeout_s):
            raise TimeoutError(f"guidance worker did not answer {name} within {timeout_s:.0f} s ({self._exit_text()})")
        ok, value = self.conn.recv()
        if not ok:
            raise value
        return value

    def call(self, name: str, *args: Any) -> asyncio.Future[Any]:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()
        if self._reader_loop is not loop:
            self._detach()
            loop.add_reader(self.conn.fileno(), self._readable)
            self._reader_loop = loop
        try:
            self.conn.send((name, args))
        except (BrokenPipeError, EOFError, OSError) as exc:
            fut.set_exception(RuntimeError(f"guidance worker process gone ({self._exit_text()}): {exc}"))
            return fut
        self._waiting.append(fut)
        return fut

    def _readable(self) -> None:
        try:
            ok, value = self.conn.recv()
        except (EOFError, OSError):
            self._detach()
            err = RuntimeError(f"guidance worker process gone ({self._exit_text()})")
            while self._waiting:
                fut = self._waiting.popleft()
                if not fut.done():
                    fut.set_exception(err)
            return
        if not self._waiting:
            return
        fut = self._waiting.popleft()
        if fut.done():  # cancelled by the caller: the reply is dropped
            return
        if ok:
            fut.set_result(value)
        else:
            fut.set_exception(value)

    def _exit_text(self) -> str:
        self.process.join(timeout=0.5)  # its end of the pipe closed: it is exiting
        code = self.process.exitcode
        return "still running" if code is None else f"exit code {code}"

    def _detach(self) -> None:
        loop, self._reader_loop = self._reader_loop, None
        if loop is not None and not loop.is_closed() and not self.conn.closed:
            loop.remove_reader(self.conn.fileno())

    def close(self, join_s: float) -> None:
        self._detach()
        if not self.conn.closed:
            try:
                self.conn.send((_STOP, ()))  # queued behind a decision still computing, which then ends
            except (BrokenPipeError, EOFError, OSError):
                pass
            self.conn.close()
        self.process.join(timeout=join_s)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout=join_s)
        while self._waiting:
            fut = self._waiting.popleft()
            if not fut.done():
                fut.cancel()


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
        self._pool: ThreadPoolExecutor | None = None
        self._host: _ProcessHost | None = None
        self.pid: int | None = None

    def start(self) -> None:
        """Create the worker now (before MAVSDK starts its threads: fork is not thread-safe)."""
        if self.mode == "inline" or self._pool is not None or self._host is not None:
            self.pid = self.pid or os.getpid()
            return
        if self.mode == "process":
            host = _ProcessHost(self.guidance)
            try:
                self.pid = int(host.call_blocking("ping", timeout_s=60.0))
            except BaseException:
                host.close(join_s=2.0)
                raise
            self._host = host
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
        if self._host is not None:
            return self._host.call("decide", self.clock, t_s, own, tuple(opponents), tuple(teammate_plans))
        assert self._pool is not None, "GuidanceWorker.start() first"
        fut = self._pool.submit(_timed_decide, self.guidance, self.clock, t_s, own, tuple(opponents), tuple(teammate_plans))
        return asyncio.wrap_future(fut, loop=loop)

    async def decide(
        self, t_s: float, own: PointMassState, opponents: Sequence[PointMassState], teammate_plans: Sequence[Plan]
    ) -> tuple[GuidanceDecision, float]:
        """(decision, solve seconds on the budget clock, measured where it ran)."""
        return await self.submit(t_s, own, opponents, teammate_plans)

    async def reset(self) -> None:
        """Forget the guidance's memory between games, if the guidance offers ``reset()``."""
        if self._host is not None:
            await self._host.call("reset")
        else:
            _reset(self.guidance)

    def close(self) -> None:
        host, self._host = self._host, None
        if host is not None:
            host.close(join_s=2.0)
        pool, self._pool = self._pool, None
        if pool is not None:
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

    @property
    def plans_due(self) -> int:
        """Plans that should have come: the decisions made and those skipped (the previous one still computing)."""
        return self.decisions + self.skipped

    @property
    def late_or_skipped(self) -> int:
        """Plans due that came more than a control period late or not at all."""
        return self.late_plans + self.skipped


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
