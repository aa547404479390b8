"""Run sinks: everything a run produces, as typed events, to whoever wants it.

The match loop and the fleets emit events; sinks consume them: the MCAP recorder
(:class:`sitl_peg.recorder.sink.McapSink`), the Rerun live view (:class:`sitl_peg.replay.live.RerunLiveSink`), the
terminal scoreboard (:class:`sitl_peg.orchestrator.scoreboard.ScoreboardSink`), a campaign's result collector.
:class:`NullSink` (every method a no-op) is the base of every sink and stands in where nobody listens, so
emitters never test for ``None``. :class:`FanoutSink` hands each event to several sinks; a sink that raises is
switched off with a warning to the others, so a viewer that went away never stops a run or its log.

A sink may defer its work: :meth:`RunSink.idle` says the emitter is about to wait for something outside this
thread (the guidance workers' decisions, the vehicle processes' lockstep answers, the wall clock), so deferred
work done then costs the run no time; :meth:`RunSink.close` and ``on_run_finished`` get everything deferred done
first.

Times are sim seconds since the start of the run; frames and units as in :mod:`sitl_peg.orchestrator.fleet`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from sitl_peg.game.match import RefereeUpdate
from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance.base import GuidanceDecision
from sitl_peg.orchestrator.fleet import ObservedState, OffboardCommand, TruthState, VehicleHealth


# ----------------------------------------------------------------------------------------------- events
@dataclass(frozen=True, slots=True)
class RunStarted:
    """What reproduces the run: the mission as flown, airframes, seed, how it was run, versions."""

    mission_name: str
    mission_toml: str
    airframes_toml: Mapping[str, str]  # vehicle name -> airframe file text
    seed: int
    speed_factor: float  # math.inf for "max"
    fleet: str  # "sitl" | "direct"
    clock: str  # "lockstep" | "wall"
    judge: str  # "truth" | "telemetry"
    software_versions: Mapping[str, str]
    command_line: Sequence[str]
    scoring_rules: Any
    volume: EngagementVolume
    roles: Mapping[str, str]  # vehicle name -> "pursuer" | "evader"


@dataclass(frozen=True, slots=True)
class TruthSampled:
    vehicle: str
    state: TruthState


@dataclass(frozen=True, slots=True)
class TelemetrySampled:
    vehicle: str
    state: ObservedState


@dataclass(frozen=True, slots=True)
class StatusChanged:
    """Flight mode, arming, air/ground or link state of a vehicle changed (sent only on change)."""

    t_s: float
    vehicle: str
    health: VehicleHealth


@dataclass(frozen=True, slots=True)
class SetpointSent:
    t_s: float
    vehicle: str
    command: OffboardCommand


@dataclass(frozen=True, slots=True)
class DecisionMade:
    """One guidance decision: observed at ``t_s``, computed in ``solve_s`` (wall seconds on this machine), flown
    from ``active_from_s`` (sim) after the compute latency ``latency_s`` (sim) that was applied; ``late`` when it
    came into effect more than one control period after its observation."""

    t_s: float
    vehicle: str
    decision: GuidanceDecision
    solve_s: float
    latency_s: float
    active_from_s: float
    late: bool


@dataclass(frozen=True, slots=True)
class RefereeUpdated:
    """A referee step (or a game/match end) with the scoreboard snapshot after it."""

    update: RefereeUpdate
    snapshot: Mapping[str, Any]


@dataclass(frozen=True, slots=True)
class TextLogged:
    t_s: float
    text: str
    level: str = "info"  # debug | info | warning | error
    source: str = "orchestrator"


@dataclass(frozen=True, slots=True)
class ScheduleWarning:
    """The run fell behind its schedule (wall clock): what and by how much, said once per kind and vehicle."""

    t_s: float
    vehicle: str
    what: str


@dataclass(frozen=True, slots=True)
class RunFinished:
    result: Mapping[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------- sinks
class RunSink(Protocol):
    """What a sink receives. Sinks derive from :class:`NullSink` and override what they use."""

    def on_run_started(self, e: RunStarted) -> None: ...
    def on_truth(self, e: TruthSampled) -> None: ...
    def on_telemetry(self, e: TelemetrySampled) -> None: ...
    def on_status(self, e: StatusChanged) -> None: ...
    def on_setpoint(self, e: SetpointSent) -> None: ...
    def on_decision(self, e: DecisionMade) -> None: ...
    def on_referee(self, e: RefereeUpdated) -> None: ...
    def on_text(self, e: TextLogged) -> None: ...
    def on_schedule_warning(self, e: ScheduleWarning) -> None: ...
    def on_run_finished(self, e: RunFinished) -> None: ...
    def idle(self) -> None:
        """The emitter is about to wait (see the module docstring): do deferred work now."""
    def close(self) -> None: ...


class NullSink:
    """Receives everything and does nothing."""

    def on_run_started(self, e: RunStarted) -> None:
        pass

    def on_truth(self, e: TruthSampled) -> None:
        pass

    def on_telemetry(self, e: TelemetrySampled) -> None:
        pass

    def on_status(self, e: StatusChanged) -> None:
        pass

    def on_setpoint(self, e: SetpointSent) -> None:
        pass

    def on_decision(self, e: DecisionMade) -> None:
        pass

    def on_referee(self, e: RefereeUpdated) -> None:
        pass

    def on_text(self, e: TextLogged) -> None:
        pass

    def on_schedule_warning(self, e: ScheduleWarning) -> None:
        pass

    def on_run_finished(self, e: RunFinished) -> None:
        pass

    def idle(self) -> None:
        pass

    def close(self) -> None:
        pass


class CollectingSink(NullSink):
    """Keeps every event in :attr:`events` (tests, small scripts)."""

    def __init__(self) -> None:
        self.events: list[Any] = []

    def of(self, kind: type) -> list[Any]:
        return [e for e in self.events if isinstance(e, kind)]

    def on_run_started(self, e: RunStarted) -> None:
        self.events.append(e)

    def on_truth(self, e: TruthSampled) -> None:
        self.events.append(e)

    def on_telemetry(self, e: TelemetrySampled) -> None:
        self.events.append(e)

    def on_status(self, e: StatusChanged) -> None:
        self.events.append(e)

    def on_setpoint(self, e: SetpointSent) -> None:
        self.events.append(e)

    def on_decision(self, e: DecisionMade) -> None:
        self.events.append(e)

    def on_referee(self, e: RefereeUpdated) -> None:
        self.events.append(e)

    def on_text(self, e: TextLogged) -> None:
        self.events.append(e)

    def on_schedule_warning(self, e: ScheduleWarning) -> None:
        self.events.append(e)

    def on_run_finished(self, e: RunFinished) -> None:
        self.events.append(e)


def sink_label(sink: RunSink) -> str:
    """The name a sink is reported by (a :class:`TimedSink` by the sink it times)."""
    return str(getattr(sink, "sink_label", None) or type(sink).__name__)


class FanoutSink(NullSink):
    """Every event to each sink in order. A sink that raises is dropped, and the others get a warning naming it."""

    def __init__(self, sinks: Sequence[RunSink]) -> None:
        self.sinks: list[RunSink] = list(sinks)
        self.failed: dict[str, str] = {}
        self._last_t_s = 0.0  # the sim time of the latest timed event: when a deferred write fails, it is "now"

    def _failed(self, sink: RunSink, exc: BaseException, t_s: float) -> None:
        if sink not in self.sinks:
            return
        self.sinks.remove(sink)
        name = sink_label(sink)
        self.failed[name] = f"{type(exc).__name__}: {exc}"
        warning = TextLogged(float(t_s), f"{name} stopped: {type(exc).__name__}: {exc}", "error", "sinks")
        for s in list(self.sinks):
            try:
                s.on_text(warning)
            except Exception:  # noqa: BLE001 - a second failure is reported by that sink's own next event
                pass

    def _each(self, deliver: Callable[[RunSink], None], t_s: float) -> None:
        self._last_t_s = t_s or self._last_t_s
        for s in list(self.sinks):
            try:
                deliver(s)
            except Exception as exc:  # noqa: BLE001 - one sink must not stop the run or the others
                self._failed(s, exc, t_s)

    def on_run_started(self, e: RunStarted) -> None:
        self._each(lambda s: s.on_run_started(e), 0.0)

    def on_truth(self, e: TruthSampled) -> None:
        self._each(lambda s: s.on_truth(e), e.state.t_s)

    def on_telemetry(self, e: TelemetrySampled) -> None:
        self._each(lambda s: s.on_telemetry(e), e.state.t_s)

    def on_status(self, e: StatusChanged) -> None:
        self._each(lambda s: s.on_status(e), e.t_s)

    def on_setpoint(self, e: SetpointSent) -> None:
        self._each(lambda s: s.on_setpoint(e), e.t_s)

    def on_decision(self, e: DecisionMade) -> None:
        self._each(lambda s: s.on_decision(e), e.t_s)

    def on_referee(self, e: RefereeUpdated) -> None:
        self._each(lambda s: s.on_referee(e), e.update.t_s)

    def on_text(self, e: TextLogged) -> None:
        self._each(lambda s: s.on_text(e), e.t_s)

    def on_schedule_warning(self, e: ScheduleWarning) -> None:
        self._each(lambda s: s.on_schedule_warning(e), e.t_s)

    def on_run_finished(self, e: RunFinished) -> None:
        self._each(lambda s: s.on_run_finished(e), 0.0)

    def idle(self) -> None:
        self._each(lambda s: s.idle(), self._last_t_s)

    def close(self) -> None:
        for s in list(self.sinks):
            try:
                s.close()
            except Exception as exc:  # noqa: BLE001
                self.failed[sink_label(s)] = f"close: {type(exc).__name__}: {exc}"


class TimedSink(FanoutSink):
    """Forwards every event to ``inner`` and adds up this thread's CPU time spent inside it (``cpu_s``); a raised
    error passes through, so a fan-out reports and drops it by the inner sink's name."""

    def __init__(self, inner: RunSink) -> None:
        super().__init__([inner])
        self.inner = inner
        self.sink_label = sink_label(inner)
        self.cpu_s = 0.0

    def _each(self, deliver: Callable[[RunSink], None], t_s: float) -> None:
        c0 = time.thread_time()
        try:
            deliver(self.inner)
        finally:
            self.cpu_s += time.thread_time() - c0

    def close(self) -> None:
        self.inner.close()
