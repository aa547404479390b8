"""The match loop: the referee, the agents and the fault rules over any :class:`~sitl_peg.orchestrator.fleet.Fleet`.

One tick per setpoint period (sim time ``k * tick_s``)::

    plans due take effect -> (every control period from the game's start) the referee scores the judged
    positions -> (control ticks) fault rules, then the agents due replan -> every agent's setpoint goes out ->
    sim time advances one tick

Lockstep: an agent's decision takes effect after a compute latency in sim time (the mission's fixed
``compute_latency_s`` for a target onboard computer, or the measured solve time), at the first tick at or after
it, as a setpoint stream sampling the newest plan would; sim time never passes that tick before the decision is
in (it computes in its worker while the fleet steps to the next tick, and is awaited there). Nothing is ever late in sim
time because the machine is busy; a plan is late only when its latency exceeds the control period. Wall clock:
decisions run while the vehicles fly on; a decision still running when the next is due skips that tick, a plan
takes effect at the first tick after it arrives, and ticks that come more than a period late are counted.

Fault rules (checked on control ticks, first match wins):

- *vehicle lost* (process gone, link down, or no position telemetry for ``telemetry_timeout_s`` of sim time):
  the game is voided and the match aborted; the others land.
- *offboard lost* (the vehicle's flight mode left OFFBOARD): the game is voided, every vehicle holds, and the
  lost vehicle is put back into OFFBOARD (at most ``max_offboard_recoveries`` per match, else abort).

Set-up and teardown (processes, MAVSDK, parameters, geofence, arming, takeoff, landing) are the fleet's session,
not the loop's.
"""

from __future__ import annotations

import asyncio
import enum
import math
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sitl_peg.game.match import Referee, RefereeUpdate, Reposition
from sitl_peg.guidance.base import Plan, PointMassState
from sitl_peg.orchestrator.agent import Agent
from sitl_peg.orchestrator.fleet import ClockMode, Fleet, FleetCommandError, JudgeSource, VehicleHealth
from sitl_peg.orchestrator.sinks import (
    DecisionMade,
    NullSink,
    RefereeUpdated,
    RunSink,
    ScheduleWarning,
    SetpointSent,
    TextLogged,
)
from sitl_peg.vocabulary import Role

FloatArray = np.ndarray


class FaultKind(str, enum.Enum):
    VEHICLE_LOST = "vehicle_lost"
    OFFBOARD_LOST = "offboard_lost"


class GameExit(enum.Enum):
    GAME_ENDED = "game_ended"
    MATCH_OVER = "match_over"
    FAULT = "fault"


@dataclass(frozen=True)
class Fault:
    t_s: float
    kind: FaultKind
    vehicle: str
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return {"t_s": self.t_s, "kind": self.kind.value, "vehicle": self.vehicle, "reason": self.reason}


class MatchAborted(RuntimeError):
    """The match cannot go on; the message says why (a vehicle lost, repositioning timed out, ...)."""


@dataclass(frozen=True)
class LoopSettings:
    """The loop's rules and rates (sim seconds unless named otherwise)."""

    control_hz: float = 10.0
    #: fixed compute latency of a decision (a target onboard computer); None = the measured solve time
    compute_latency_s: float | None = None
    telemetry_timeout_s: float = 1.5
    max_offboard_recoveries: int = 2
    reposition_tolerance_m: float = 0.6
    reposition_speed_mps: float = 0.5
    reposition_timeout_s: float = 30.0
    #: wall clock: off schedule when more than this share of the plans due is late or skipped
    late_share_limit: float = 0.05


@dataclass
class ScheduleAccount:
    """Whether the run kept its schedule, with the figures (the result JSON's ``schedule``)."""

    ticks: int = 0
    missed_ticks: int = 0  # wall clock: ticks more than one period late (their setpoints went out late)
    max_tick_lag_s: float = 0.0
    telemetry_age_max_s: dict[str, float] = field(default_factory=dict)

    def summary(self, agents: Mapping[str, Agent], clock: ClockMode, late_share_limit: float) -> dict[str, Any]:
        per = {}
        reasons = []
        for n, a in agents.items():
            st = a.stats
            # a skipped decision is a plan that came more than a period late: both count against the one limit
            due = st.plans_due
            share = st.late_or_skipped / due if due else 0.0
            per[n] = {
                "decisions": st.decisions,
                "late_plans": st.late_plans,
                "late_share": share,
                "skipped_decisions": st.skipped,
                "over_budget": st.over_budget,
                "telemetry_age_max_s": self.telemetry_age_max_s.get(n, math.nan),
            }
            if share > late_share_limit:
                skipped = f", {st.skipped} skipped (previous one still computing)" if st.skipped else ""
                reasons.append(f"{n}: {st.late_plans} of {st.decisions} plans late{skipped} ({share:.0%} of {due} due)")
        if clock is ClockMode.WALL and self.missed_ticks:
            reasons.append(f"{self.missed_ticks} of {self.ticks} setpoint ticks more than one period late")
        return {
            "off_schedule": bool(reasons),
            "reasons": reasons,
            "ticks": self.ticks,
            "missed_ticks": self.missed_ticks,
            "max_tick_lag_s": self.max_tick_lag_s,
            "vehicles": per,
        }


# ----------------------------------------------------------------------------------------------- fault rules
def _vehicle_lost(name: str, h: VehicleHealth, s: LoopSettings) -> tuple[FaultKind, str] | None:
    """A vehicle is lost when it cannot answer (process gone) or its telemetry stopped. A link that only reports
    disconnected (MAVSDK: no HEARTBEAT for 3 s) while telemetry still arrives is not lost: on a lossy link the 1 Hz
    heartbeats go missing long before the 50 Hz telemetry does."""
    if not h.alive:
        return FaultKind.VEHICLE_LOST, f"vehicle lost: {name} ({h.problem or 'process exited'})"
    if h.telemetry_age_s > max(s.telemetry_timeout_s, h.telemetry_age_floor_s):
        link = f"; {h.problem or 'link lost'}" if not h.connected else ""
        return FaultKind.VEHICLE_LOST, f"vehicle lost: {name} (no telemetry for {h.telemetry_age_s:.1f} s{link})"
    return None


def _offboard_lost(name: str, h: VehicleHealth, s: LoopSettings) -> tuple[FaultKind, str] | None:
    if h.flight_mode != "OFFBOARD":
        return FaultKind.OFFBOARD_LOST, f"offboard lost: {name} (flight mode {h.flight_mode})"
    return None


FAULT_RULES: tuple[Callable[[str, VehicleHealth, LoopSettings], tuple[FaultKind, str] | None], ...] = (
    _vehicle_lost,
    _offboard_lost,
)


def first_fault(fleet: Fleet, t_s: float, settings: LoopSettings) -> Fault | None:
    """The first fault of any vehicle by :data:`FAULT_RULES`, or None."""
    for name in fleet.names:
        h = fleet.health(name)
        for rule in FAULT_RULES:
            hit = rule(name, h, settings)
            if hit is not None:
                return Fault(t_s, hit[0], name, hit[1])
    return None


def _game_exit(up: RefereeUpdate) -> GameExit | None:
    if up.match_over:
        return GameExit.MATCH_OVER
    if up.game_ended:
        return GameExit.GAME_ENDED
    return None


# ----------------------------------------------------------------------------------------------- the loop
class MatchLoop:
    """Plays every game of a match on a fleet that is up (airborne, in OFFBOARD). ``starts(reposition)`` gives the
    start positions (NED m) of a game. ``await run()`` returns when the referee says the match is over; raises
    :class:`MatchAborted` when it cannot go on."""

    def __init__(
        self,
        fleet: Fleet,
        agents: Mapping[str, Agent],
        referee: Referee,
        starts: Callable[[Reposition], Mapping[str, FloatArray]],
        settings: LoopSettings,
        sink: RunSink | None = None,
    ) -> None:
        if set(agents) != set(fleet.names):
            raise ValueError(f"agents {sorted(agents)} and fleet vehicles {sorted(fleet.names)} differ")
        self.fleet = fleet
        self.agents = dict(agents)
        self.referee = referee
        self.starts = starts
        self.settings = settings
        self.sink: RunSink = sink if sink is not None else NullSink()
        self.faults: list[Fault] = []
        self.schedule = ScheduleAccount()
        self.tick_s = fleet.tick_s
        self.ticks_per_control = max(1, round(1.0 / (settings.control_hz * self.tick_s)))
        self.control_period_s = self.ticks_per_control * self.tick_s
        self._k = round(fleet.now_s() / self.tick_s)
        self._recoveries = 0
        self._roles = {n: a.role for n, a in self.agents.items()}
        self._warned: set[tuple[str, str]] = set()
        self.lockstep = fleet.clock_mode is ClockMode.LOCKSTEP
        #: called on every control tick with the loop and the sim time (fault rehearsals, tests)
        self.tick_hook: Callable[[MatchLoop, float], None] | None = None
        #: called on every control tick, in games and while repositioning, before the fault rules (a fault schedule);
        #: an awaitable it returns is awaited before the tick goes on
        self.fault_hook: Callable[[MatchLoop, float], Awaitable[None] | None] | None = None

    # ------------------------------------------------------------------ the match
    async def run(self) -> None:
        while (pending := self.referee.pending_reposition) is not None:
            starts = self.starts(pending)
            await self._reposition(starts, pending)
            for a in self.agents.values():
                await a.worker.reset()
            up = self.referee.start_game(self._t())
            self._referee(up)
            if up.match_over:
                break
            for a in self.agents.values():
                a.engage()
            self._text(f"set {pending.set_index + 1} game {pending.game_index + 1}: play")
            exit_ = await self._play_game()
            await self._hold_all()
            if exit_ is GameExit.MATCH_OVER:
                break

    async def _play_game(self) -> GameExit:
        k0 = self._k  # the referee scores on the control ticks counted from the game's start
        while True:
            t = self._t()
            if self.lockstep:
                await self._collect_lockstep()
            self._activate(t)
            if (self._k - k0) % self.ticks_per_control == 0:
                up = self.referee.update(t, self._judged_positions())
                self._referee(up)
                exit_ = _game_exit(up)
                if exit_ is not None:
                    return exit_
            if self._k % self.ticks_per_control == 0:
                if self.fault_hook is not None and (w := self.fault_hook(self, t)) is not None:
                    await w
                if self.tick_hook is not None:
                    self.tick_hook(self, t)
                fault = self._check(t)
                if fault is not None:
                    await self._handle_fault(fault)
                    return GameExit.FAULT
            await self._decide(t)
            self._send(t)
            await self._advance()

    async def _reposition(self, starts: Mapping[str, FloatArray], pending: Reposition) -> None:
        self._text(f"repositioning for set {pending.set_index + 1} game {pending.game_index + 1} ({pending.kind.value})")
        for name, a in self.agents.items():
            a.hold(starts[name])
        s = self.settings
        deadline = self._t() + s.reposition_timeout_s
        while True:
            t = self._t()
            if self._k % self.ticks_per_control == 0:
                if self.fault_hook is not None and (w := self.fault_hook(self, t)) is not None:
                    await w
                fault = self._check(t)
                if fault is not None:
                    self._record_fault(fault)
                    raise MatchAborted(f"{fault.reason} while repositioning")
                if all(self._at(name, starts[name]) for name in self.fleet.names):
                    return
                if t > deadline:
                    far = {n: round(float(np.linalg.norm(self.fleet.observe(n).position_ned_m - starts[n])), 2)
                           for n in self.fleet.names}  # fmt: skip
                    raise MatchAborted(
                        f"repositioning timed out after {s.reposition_timeout_s:.0f} s of sim time (distance to start: {far})"
                    )
            self._send(t)
            await self._advance()

    def _at(self, name: str, start: FloatArray) -> bool:
        obs = self.fleet.observe(name)
        s = self.settings
        return bool(
            np.linalg.norm(obs.position_ned_m - start) <= s.reposition_tolerance_m
            and np.linalg.norm(obs.velocity_ned_mps) <= s.reposition_speed_mps
        )

    # ------------------------------------------------------------------ one tick
    def _t(self) -> float:
        return self._k * self.tick_s if self.lockstep else self.fleet.now_s()

    async def _advance(self) -> None:
        target_k = self._k + 1
        await self.fleet.advance_to(target_k * self.tick_s)
        self.schedule.ticks += 1
        if self.lockstep:
            self._k = target_k
            return
        now_k = math.floor(self.fleet.now_s() / self.tick_s + 1e-9)
        lag = self.fleet.now_s() - target_k * self.tick_s
        self.schedule.max_tick_lag_s = max(self.schedule.max_tick_lag_s, lag)
        if now_k > target_k:  # more than one period late: skip ahead, count what was missed
            self.schedule.missed_ticks += now_k - target_k
            self._warn("fleet", "setpoint ticks", f"setpoint ticks more than one period late (lag {lag * 1e3:.0f} ms)")
        self._k = max(target_k, now_k)

    def _send(self, t: float) -> None:
        for name, a in self.agents.items():
            cmd = a.command(t)
            if cmd is not None:
                self.fleet.send(name, cmd)
                self.sink.on_setpoint(SetpointSent(t, name, cmd))

    def _judged_positions(self) -> dict[str, FloatArray]:
        if self.fleet.judge is JudgeSource.TRUTH:
            out = {}
            for n in self.fleet.names:
                tr = self.fleet.truth(n)
                out[n] = tr.position_ned_m if tr is not None else self.fleet.observe(n).position_ned_m
            return out
        return {n: self.fleet.observe(n).position_ned_m for n in self.fleet.names}

    # ------------------------------------------------------------------ decisions
    def _due(self) -> list[Agent]:
        due = []
        t = self._t()
        for a in self.agents.values():
            if not a.guidance_enabled:
                continue
            period = (self._k - a.phase_ticks) // self.ticks_per_control
            if period > a.last_period and (self._k - a.phase_ticks) >= 0:
                if t < a.stalled_until_s:  # an injected guidance stall: no new decision, the last plan flies on
                    a.stats.stalled += 1
                    a.last_period = period
                    continue
                due.append(a)
        return due

    def _observe_for(self, a: Agent) -> tuple[PointMassState, list[PointMassState], list[Plan]]:
        me = self.fleet.observe(a.name)
        own = PointMassState(me.position_ned_m.copy(), me.velocity_ned_mps.copy())
        opponents = []
        plans = []
        for n, other in self.agents.items():
            if n == a.name:
                continue
            if self._roles[n] is not a.role:
                o = self.fleet.observe(n)
                opponents.append(PointMassState(o.position_ned_m.copy(), o.velocity_ned_mps.copy()))
            elif other.plan is not None:
                plans.append(other.plan)
        return own, opponents, plans

    async def _decide(self, t: float) -> None:
        due = self._due()
        if self.lockstep:
            await self._decide_lockstep(t, due)
        else:
            self._decide_wall(t, due)

    async def _decide_lockstep(self, t: float, due: Sequence[Agent]) -> None:
        """Every due agent's decision starts from the state at ``t``. With a compute latency (fixed above zero, or
        the measured solve time) no plan can take effect before the next tick, so the decisions compute while the
        fleet steps to it (:meth:`_collect_lockstep` awaits them there, before anything of that tick happens): the
        same inputs, the same plans, the same ticks as waiting here, with the guidance workers and the simulation
        busy at once. With a zero latency each plan takes effect at ``t``: teammates due at the same tick decide in
        turn (each sees the plans its teammates put into effect), the two sides at once, while sim time waits."""
        if not due:
            return
        for a in due:
            a.last_period = (self._k - a.phase_ticks) // self.ticks_per_control
        if self.settings.compute_latency_s != 0.0:
            for a in due:
                own, opps, plans = self._observe_for(a)
                a.in_flight = a.worker.submit(t, own, opps, plans)
                a.in_flight_observed_s = t
            return
        by_role: dict[Role, list[Agent]] = {}
        for a in due:
            by_role.setdefault(a.role, []).append(a)

        async def side(agents: list[Agent]) -> None:
            for a in agents:
                own, opps, plans = self._observe_for(a)
                try:
                    decision, solve_s = await a.worker.decide(t, own, opps, plans)
                except asyncio.CancelledError:
                    raise
                except Exception as exc:  # noqa: BLE001 - a broken guidance must not take the match down silently
                    self._decision_failed(a, t, exc)
                    continue
                self._accepted(a, t, decision, solve_s, 0.0, t)
                self._activate_agent(a, t)

        await asyncio.gather(*(side(group) for group in by_role.values()))

    async def _collect_lockstep(self) -> None:
        """Await the decisions :meth:`_decide_lockstep` left computing and queue each at the first tick at or after
        its observation + compute latency (never before the tick after its observation)."""
        for a in self.agents.values():
            fut = a.in_flight
            if fut is None:
                continue
            observed = a.in_flight_observed_s
            if not fut.done():
                self.sink.idle()  # the sinks' deferred work, while the workers compute
            try:
                decision, solve_s = await fut
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - a broken guidance must not take the match down silently
                a.in_flight = None
                self._decision_failed(a, observed, exc)
                continue
            a.in_flight = None
            latency = self.settings.compute_latency_s
            applied = solve_s if latency is None else latency
            active_from = self._first_tick_at_or_after(observed + max(applied, self.tick_s))
            self._accepted(a, observed, decision, solve_s, applied, active_from)

    def _decide_wall(self, t: float, due: Sequence[Agent]) -> None:
        busy_roles = {a.role for a in self.agents.values() if a.in_flight is not None}
        for a in due:
            period = (self._k - a.phase_ticks) // self.ticks_per_control
            if a.in_flight is not None:
                a.stats.skipped += 1
                a.last_period = period
                self._warn_if_late(a)
                continue
            if a.role in busy_roles and sum(1 for b in self.agents.values() if b.role is a.role) > 1:
                continue  # a teammate is mid-solve: decide next tick, against its new plan
            a.last_period = period
            own, opps, plans = self._observe_for(a)
            a.in_flight = a.worker.submit(t, own, opps, plans)
            a.in_flight_observed_s = t
            busy_roles.add(a.role)

    def _collect_wall(self, t: float) -> None:
        for a in self.agents.values():
            task = a.in_flight
            if task is None or not task.done():
                continue
            a.in_flight = None
            observed = a.in_flight_observed_s
            if task.cancelled():
                continue
            exc = task.exception()
            if exc is not None:
                self._decision_failed(a, observed, exc)
                continue
            decision, solve_s = task.result()
            self._accepted(a, observed, decision, solve_s, t - observed, t)

    def _first_tick_at_or_after(self, t_s: float) -> float:
        return math.ceil(t_s / self.tick_s - 1e-9) * self.tick_s

    def _accepted(self, a: Agent, observed: float, decision: Any, solve_s: float, latency_s: float, active_from: float) -> None:
        budget = self.settings.compute_latency_s if self.lockstep else None
        if not a.accept(decision, solve_s, observed, active_from, self.control_period_s, budget):
            self._text(f"{a.name}: {a.stats.last_error}", "error", a.name)
            return
        late = active_from - observed > self.control_period_s + 1e-9
        self.sink.on_decision(DecisionMade(observed, a.name, decision, solve_s, latency_s, active_from, late))
        self._warn_if_late(a)

    def _warn_if_late(self, a: Agent) -> None:
        """Say so (once per vehicle) when the share of ``a``'s plans due that came late or were skipped is past the
        limit; before 20 plans are due, of 20 (one late first plan is not yet a trend)."""
        st = a.stats
        if st.late_or_skipped > self.settings.late_share_limit * max(st.plans_due, 20):
            skipped = f", {st.skipped} skipped (previous one still computing)" if st.skipped else ""
            self._warn(a.name, "late", f"{st.late_plans} of {st.decisions} plans late{skipped}")

    def _decision_failed(self, a: Agent, t: float, exc: BaseException) -> None:
        a.failed(exc)
        self._text(f"{a.name}: guidance failed: {type(exc).__name__}: {exc}", "error", a.name)

    def _activate(self, t: float) -> None:
        if not self.lockstep:
            self._collect_wall(t)
        for a in self.agents.values():
            self._activate_agent(a, t)

    def _activate_agent(self, a: Agent, t: float) -> None:
        a.activate_due(t)

    # ------------------------------------------------------------------ faults
    def _check(self, t: float) -> Fault | None:
        """Telemetry ages into the schedule account, then the first fault by :data:`FAULT_RULES`."""
        acc = self.schedule.telemetry_age_max_s
        for name in self.fleet.names:
            age = self.fleet.health(name).telemetry_age_s
            if math.isfinite(age) and age >= acc.get(name, 0.0):
                acc[name] = age
        return first_fault(self.fleet, t, self.settings)

    def _record_fault(self, fault: Fault) -> None:
        self.faults.append(fault)
        self._text(fault.reason, "error", fault.vehicle)

    async def _handle_fault(self, fault: Fault) -> None:
        self._record_fault(fault)
        await self._hold_all()
        self._referee(self.referee.end_game(fault.t_s, fault.reason, None))
        if fault.kind is FaultKind.VEHICLE_LOST:
            raise MatchAborted(fault.reason)
        if self._recoveries >= self.settings.max_offboard_recoveries:
            raise MatchAborted(f"{fault.reason}; no offboard recoveries left")
        self._recoveries += 1
        lost = [n for n in self.fleet.names if self.fleet.health(n).flight_mode != "OFFBOARD"]
        try:
            await asyncio.gather(
                *(self.fleet.restart_offboard(n, self.fleet.observe(n).position_ned_m, self.agents[n].yaw_rad) for n in lost)
            )
        except FleetCommandError as exc:
            raise MatchAborted(f"{fault.reason}; recovery failed: {exc}") from None
        self._text(f"{', '.join(lost)}: OFFBOARD recovered ({self._recoveries}/{self.settings.max_offboard_recoveries})")

    async def _hold_all(self) -> None:
        for name, a in self.agents.items():
            if a.in_flight is not None:
                a.in_flight.cancel()
                a.in_flight = None
            a.hold(self.fleet.observe(name).position_ned_m)

    # ------------------------------------------------------------------ output
    def _referee(self, up: RefereeUpdate) -> None:
        self.sink.on_referee(RefereeUpdated(up, self.referee.snapshot()))

    def _text(self, text: str, level: str = "info", source: str = "orchestrator") -> None:
        self.sink.on_text(TextLogged(self._t(), text, level, source))

    def _warn(self, vehicle: str, kind: str, what: str) -> None:
        if (vehicle, kind) in self._warned:
            return
        self._warned.add((vehicle, kind))
        self.sink.on_schedule_warning(ScheduleWarning(self._t(), vehicle, what))

    def schedule_summary(self) -> dict[str, Any]:
        return self.schedule.summary(self.agents, self.fleet.clock_mode, self.settings.late_share_limit)
