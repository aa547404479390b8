"""One agent per vehicle: its guidance replans at the control rate in a worker, and its setpoint stream
samples the newest plan at the setpoint rate, both on a shared sim clock.

Clock: ``SimClock`` is wall time (``time.monotonic``) times the run's speed factor since one common start.
Every vehicle process is started with the same speed factor, so it is the vehicles' sim time up to their
boot offsets; guidance, the referee and the log all use it. (Vehicle telemetry timestamps are ms-quantised,
arrive at 50 Hz and differ per vehicle, so they are recorded, not used as the clock.)

Workers: a guidance decision is CPU-bound (Python assembly + Clarabel + level-k loops). Measured here:
Clarabel releases the GIL (two threads solving gave 1.89x on 2 cores), but the Python parts of a level-k
step hold it, and a 5-20 ms GIL hold would delay every other vehicle's 20 ms setpoint tick. So the default
is one worker *process* per agent (``ProcessPoolExecutor(max_workers=1)``, fork start): the guidance object
lives in that process and keeps its memory (warm start, previous plan) across decisions. The worker is
forked before any MAVSDK thread exists (``GuidanceWorker.start``). ``mode="thread"`` is kept for guidance
objects that cannot live in another process and for the benchmark comparison.
"""

from __future__ import annotations

import asyncio
import math
import multiprocessing
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sitl_peg.guidance.base import (
    Guidance,
    GuidanceDecision,
    Plan,
    PointMassState,
    Role,
)
from sitl_peg.mission import (
    SETPOINT_MODES,  # the offboard setpoint types (one place: the mission schema)
)
from sitl_peg.rotations import quat_to_euler_zyx


class SimClock:
    """Sim seconds = (wall monotonic - start) x speed factor."""

    def __init__(self, speed_factor: float, start_wall_s: float | None = None) -> None:
        if not (speed_factor > 0 and math.isfinite(speed_factor)):
            raise ValueError(f"speed_factor must be a positive finite number, got {speed_factor!r}")
        self.speed_factor = float(speed_factor)
        self.start_wall_s = time.monotonic() if start_wall_s is None else float(start_wall_s)

    def now(self) -> float:
        return (time.monotonic() - self.start_wall_s) * self.speed_factor

    def wall_period(self, sim_period_s: float) -> float:
        return sim_period_s / self.speed_factor


class Ticker:
    """Fixed-rate schedule on absolute deadlines; records achieved periods (wall) for jitter statistics.

    If a tick is more than one period late the schedule re-anchors (the missed ticks are counted, not
    replayed in a burst)."""

    def __init__(self, period_wall_s: float, history: int = 20000, phase_wall_s: float = 0.0) -> None:
        if not (period_wall_s > 0):
            raise ValueError(f"period must be > 0, got {period_wall_s}")
        if not (0.0 <= phase_wall_s < period_wall_s):
            raise ValueError(f"phase must be in [0, period), got {phase_wall_s}")
        self.period_wall_s = period_wall_s
        self.phase_wall_s = phase_wall_s
        self._next: float | None = None
        self._last: float | None = None
        self.periods_wall_s: deque[float] = deque(maxlen=history)
        self.missed = 0
        self.ticks = 0

    async def wait(self) -> None:
        now = time.monotonic()
        if self._next is None:
            self._next = now + self.phase_wall_s
        delay = self._next - now
        if delay > 0:
            await asyncio.sleep(delay)
        else:
            await asyncio.sleep(0)
        now = time.monotonic()
        if self._last is not None:
            self.periods_wall_s.append(now - self._last)
        self._last = now
        self.ticks += 1
        self._next += self.period_wall_s
        if now - self._next > self.period_wall_s:
            self.missed += int((now - self._next) / self.period_wall_s)
            self._next = now + self.period_wall_s

    def reset_history(self) -> None:
        self.periods_wall_s.clear()
        self._last = None
        self.missed = 0


class LoopWatchdog:
    """A thread that notices when the event loop stops running (a blocking call, a hang) and calls
    ``on_stall(age_wall_s)`` once per stall. Needed because MAVSDK re-sends the last setpoint by itself, so
    a frozen orchestrator is never seen as offboard loss by the vehicle (notes §5, §8.1); the runner's
    ``on_stall`` puts every vehicle into HOLD from this thread."""

    def __init__(self, on_stall: Callable[[float], None], stall_wall_s: float, beat_wall_s: float = 0.05) -> None:
        if not (stall_wall_s > beat_wall_s > 0):
            raise ValueError(f"need stall_wall_s > beat_wall_s > 0, got {stall_wall_s}, {beat_wall_s}")
        self.on_stall = on_stall
        self.stall_wall_s = stall_wall_s
        self.beat_wall_s = beat_wall_s
        self.stalls = 0
        self._beat = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._task: asyncio.Task[None] | None = None

    async def _heartbeat(self) -> None:
        while True:
            self._beat = time.monotonic()
            await asyncio.sleep(self.beat_wall_s)

    def _watch(self) -> None:
        fired = False
        while not self._stop.wait(self.beat_wall_s):
            age = time.monotonic() - self._beat
            if age > self.stall_wall_s and not fired:
                fired = True
                self.stalls += 1
                try:
                    self.on_stall(age)
                except Exception:
                    pass
            elif age <= self.stall_wall_s:
                fired = False

    def start(self) -> None:
        self._beat = time.monotonic()
        self._task = asyncio.create_task(self._heartbeat(), name="watchdog-heartbeat")
        self._thread = threading.Thread(target=self._watch, name="loop-watchdog", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._task is not None:
            self._task.cancel()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


# --------------------------------------------------------------------------- worker side
_WORKER_GUIDANCE: Guidance | None = None


def _worker_init(guidance: Guidance) -> None:
    global _WORKER_GUIDANCE
    _WORKER_GUIDANCE = guidance


def _worker_ping() -> int:
    return os.getpid()


def _worker_decide(
    t_s: float, own: PointMassState, opponents: Sequence[PointMassState], teammate_plans: Sequence[Plan]
) -> tuple[GuidanceDecision, float]:
    assert _WORKER_GUIDANCE is not None, "guidance worker not initialised"
    t0 = time.perf_counter()
    decision = _WORKER_GUIDANCE.decide(t_s, own, opponents, teammate_plans)
    return decision, time.perf_counter() - t0


def _worker_reset() -> None:
    reset = getattr(_WORKER_GUIDANCE, "reset", None)
    if callable(reset):
        reset()


class GuidanceWorker:
    """Hosts one Guidance object in its own process (default) or thread and runs ``decide`` there."""

    def __init__(self, guidance: Guidance, mode: str = "process") -> None:
        if mode not in ("process", "thread"):
            raise ValueError(f"worker mode must be 'process' or 'thread', got {mode!r}")
        self.mode = mode
        self.guidance = guidance
        self._pool: Executor | None = None
        self.pid: int | None = None

    def start(self) -> None:
        """Create the worker now (must run before MAVSDK starts its threads: fork is not thread-safe)."""
        if self._pool is not None:
            return
        if self.mode == "process":
            pool = ProcessPoolExecutor(
                max_workers=1,
                mp_context=multiprocessing.get_context("fork"),
                initializer=_worker_init,
                initargs=(self.guidance,),
            )
            self.pid = pool.submit(_worker_ping).result(timeout=60)
            self._pool = pool
        else:
            pool_t = ThreadPoolExecutor(max_workers=1, thread_name_prefix="guidance")
            self._pool = pool_t
            self.pid = os.getpid()

    async def decide(
        self, t_s: float, own: PointMassState, opponents: Sequence[PointMassState], teammate_plans: Sequence[Plan]
    ) -> tuple[GuidanceDecision, float]:
        assert self._pool is not None, "GuidanceWorker.start() first"
        loop = asyncio.get_running_loop()
        if self.mode == "process":
            fut = self._pool.submit(_worker_decide, t_s, own, tuple(opponents), tuple(teammate_plans))
            return await asyncio.wrap_future(fut, loop=loop)

        def run() -> tuple[GuidanceDecision, float]:
            t0 = time.perf_counter()
            d = self.guidance.decide(t_s, own, tuple(opponents), tuple(teammate_plans))
            return d, time.perf_counter() - t0

        return await loop.run_in_executor(self._pool, run)

    async def reset(self) -> None:
        """Forget the guidance's memory between games, if the guidance offers ``reset()``."""
        if self._pool is None:
            return
        if self.mode == "process":
            await asyncio.wrap_future(self._pool.submit(_worker_reset))
        else:
            reset = getattr(self.guidance, "reset", None)
            if callable(reset):
                reset()

    def close(self) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        if isinstance(pool, ProcessPoolExecutor):
            procs = list(getattr(pool, "_processes", {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                p.join(timeout=2.0)
                if p.is_alive():
                    p.kill()
                    p.join(timeout=2.0)
        else:
            pool.shutdown(wait=False, cancel_futures=True)


# --------------------------------------------------------------------------- agent
@dataclass
class AgentStats:
    decisions: int = 0
    failures: int = 0  # decide() raised
    fallbacks: int = 0
    late_plans: int = 0  # decisions that took longer than one control period (sim)
    solve_times_s: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    last_status: str = "-"
    last_error: str = ""


class Agent:
    """Guidance + setpoint stream of one vehicle.

    ``observe`` returns (own state, opponents' states, teammates' plans) as the vehicle could know them
    onboard: its own MAVSDK telemetry, the opponents' telemetry ("sensor"), teammates' broadcast plans."""

    def __init__(
        self,
        name: str,
        role: Role,
        vehicle: Any,  # MavsdkVehicle-like: send_* methods
        worker: GuidanceWorker,
        clock: SimClock,
        observe: Callable[[str], tuple[PointMassState, list[PointMassState], list[Plan]]],
        control_hz: float = 10.0,
        setpoint_hz: float = 50.0,
        setpoint_mode: str = "position_velocity_acceleration",
        on_decision: Callable[[str, float, GuidanceDecision, float], None] | None = None,
        on_setpoint: Callable[[str, float, str, dict[str, Any]], None] | None = None,
        on_error: Callable[[str, float, BaseException], None] | None = None,
        control_phase: float = 0.0,
        team_token: asyncio.Lock | None = None,
    ) -> None:
        if setpoint_mode not in SETPOINT_MODES:
            raise ValueError(f"setpoint_mode must be one of {SETPOINT_MODES}, got {setpoint_mode!r}")
        if not (control_hz > 0 and setpoint_hz > 0):
            raise ValueError(f"control_hz and setpoint_hz must be > 0, got {control_hz}, {setpoint_hz}")
        self.name = name
        self.role = role
        self.vehicle = vehicle
        self.worker = worker
        self.clock = clock
        self.observe = observe
        self.control_hz = control_hz
        self.setpoint_hz = setpoint_hz
        self.setpoint_mode = setpoint_mode
        self.on_decision = on_decision
        self.on_setpoint = on_setpoint
        self.on_error = on_error
        self.plan: Plan | None = None  # broadcast to teammates
        self.decision: GuidanceDecision | None = None
        self.yaw_rad = 0.0
        self.hold_position_ned_m: np.ndarray | None = None  # when set, stream this position instead of the plan
        self.guidance_enabled = False
        self.stats = AgentStats()
        if not (0.0 <= control_phase < 1.0):
            raise ValueError(f"control_phase must be a fraction of the period in [0, 1), got {control_phase}")
        # Teammates replan staggered (phase = index / team size): each plan then accounts for the newest plan
        # of every teammate, instead of all of them deciding at once against each other's older plans.
        period_wall_s = clock.wall_period(1.0 / control_hz)
        self.control_ticker = Ticker(period_wall_s, phase_wall_s=control_phase * period_wall_s)
        # Teammates also replan in turn (one team token, like a TDMA broadcast slot): a decision observes the
        # teammates' plans only once no teammate is mid-solve, so the newest plan always accounts for every
        # teammate's current plan and the keep-out holds between the plans actually being flown.
        self.team_token = team_token
        self.setpoint_ticker = Ticker(clock.wall_period(1.0 / setpoint_hz))
        self._tasks: list[asyncio.Task[None]] = []

    # -- modes ------------------------------------------------------------
    def hold(self, position_ned_m: Sequence[float] | np.ndarray) -> None:
        """Stream a fixed position setpoint (repositioning, holding after a fault); guidance paused."""
        self.guidance_enabled = False
        self.hold_position_ned_m = np.asarray(position_ned_m, dtype=float).copy()

    def engage(self) -> None:
        """Start flying the guidance: the first plan arrives at the next control tick."""
        self.plan = None
        self.decision = None
        self.guidance_enabled = True

    # -- loops ------------------------------------------------------------
    def start(self) -> None:
        self._tasks = [
            asyncio.create_task(self._control_loop(), name=f"{self.name}-control"),
            asyncio.create_task(self._setpoint_loop(), name=f"{self.name}-setpoints"),
        ]

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks = []

    async def _control_loop(self) -> None:
        period_sim_s = 1.0 / self.control_hz
        while True:
            await self.control_ticker.wait()
            if not self.guidance_enabled:
                continue
            if self.team_token is None:
                await self._decide_once(period_sim_s)
            else:
                async with self.team_token:
                    await self._decide_once(period_sim_s)

    async def _decide_once(self, period_sim_s: float) -> None:
        t_s = self.clock.now()
        own, opponents, plans = self.observe(self.name)
        try:
            decision, solve_s = await self.worker.decide(t_s, own, opponents, plans)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a broken guidance must not take the match down silently
            self.stats.failures += 1
            self.stats.last_error = f"{type(exc).__name__}: {exc}"
            if self.on_error is not None:
                self.on_error(self.name, t_s, exc)
            return
        if self.guidance_enabled:  # not paused while solving
            self._accept(t_s, decision, solve_s, period_sim_s)

    def _accept(self, t_s: float, decision: GuidanceDecision, solve_s: float, period_sim_s: float) -> None:
        st = self.stats
        st.decisions += 1
        st.solve_times_s.append(solve_s)
        st.last_status = decision.stats.status
        if decision.stats.fallback:
            st.fallbacks += 1
        if (self.clock.now() - t_s) > period_sim_s:
            st.late_plans += 1
        plan = decision.plan
        if not (np.all(np.isfinite(plan.positions_ned_m)) and np.all(np.isfinite(plan.velocities_ned_mps))):
            st.failures += 1
            st.last_error = "plan with non-finite values rejected"
            return
        self.decision = decision
        self.plan = plan
        _, _, self.yaw_rad = quat_to_euler_zyx(decision.attitude_q_wxyz)
        if self.on_decision is not None:
            self.on_decision(self.name, t_s, decision, solve_s)

    async def _setpoint_loop(self) -> None:
        while True:
            await self.setpoint_ticker.wait()
            t_s = self.clock.now()
            try:
                self._send(t_s)
            except Exception as exc:  # MAVSDK raised (vehicle gone): report, keep the loop alive
                if self.on_error is not None:
                    self.on_error(self.name, t_s, exc)

    def _send(self, t_s: float) -> None:
        if self.hold_position_ned_m is not None and (not self.guidance_enabled or self.plan is None):
            self.vehicle.send_position(self.hold_position_ned_m, self.yaw_rad)
            if self.on_setpoint is not None:
                self.on_setpoint(self.name, t_s, "position", {"position_ned_m": self.hold_position_ned_m, "yaw_rad": self.yaw_rad})
            return
        if self.plan is None:
            return
        pos, vel, acc = self.plan.sample(t_s)
        if self.setpoint_mode == "position_velocity_acceleration":
            self.vehicle.send_position_velocity_acceleration(pos, vel, acc, self.yaw_rad)
            info = {"position_ned_m": pos, "velocity_ned_mps": vel, "acceleration_ned_mps2": acc, "yaw_rad": self.yaw_rad}
        elif self.setpoint_mode == "acceleration":
            self.vehicle.send_acceleration(acc)
            info = {"acceleration_ned_mps2": acc}
        else:
            assert self.decision is not None
            q = self.decision.attitude_q_wxyz
            roll, pitch, yaw = quat_to_euler_zyx(q)
            self.vehicle.send_attitude(roll, pitch, yaw, self.decision.thrust_normalised)
            info = {"attitude_q_wxyz": q, "thrust_normalised": self.decision.thrust_normalised}
        if self.on_setpoint is not None:
            self.on_setpoint(self.name, t_s, self.setpoint_mode, info)
