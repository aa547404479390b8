"""One run of a mission: the sinks, the guidance workers, a fleet session around the match loop, the result.

Sequence: guidance workers (forked before MAVSDK starts any thread) -> sinks (MCAP log, scoreboard, live view)
-> the fleet brought up (:mod:`sitl_peg.orchestrator.session`) -> :class:`~sitl_peg.orchestrator.loop.MatchLoop`
plays the match -> the fleet brought down -> result JSON, ``.rrd`` on request, the final table.

Ctrl-C / SIGTERM (:meth:`Run.request_stop`): the first ends the match with reason "interrupted" and lands every
vehicle, a second skips the landing. Every exit path closes the log with the result written so far.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractAsyncContextManager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from sitl_peg import __version__
from sitl_peg.game.match import RefereePhase, Reposition
from sitl_peg.guidance.base import Guidance
from sitl_peg.guidance.budget import BudgetClock
from sitl_peg.link.geo import GeoPoint
from sitl_peg.mission import SETPOINT_MODES, Mission, sample_initial_positions
from sitl_peg.orchestrator.agent import WORKER_MODES, Agent, GuidanceWorker
from sitl_peg.orchestrator.fault_schedule import FaultSchedule
from sitl_peg.orchestrator.fleet import ClockMode, Fleet, FleetCommandError
from sitl_peg.orchestrator.loop import LoopSettings, MatchAborted, MatchLoop
from sitl_peg.orchestrator.processes import FleetError
from sitl_peg.orchestrator.scoreboard import Scoreboard, ScoreboardSink
from sitl_peg.orchestrator.sinks import (
    FanoutSink,
    RefereeUpdated,
    RunFinished,
    RunSink,
    RunStarted,
    TextLogged,
    TimedSink,
)
from sitl_peg.vocabulary import Role

FLEET_KINDS: tuple[str, ...] = ("sitl", "direct")


class MatchError(RuntimeError):
    """The run's options are inconsistent; the message names the option."""


@dataclass(frozen=True)
class RunOptions:
    """How one mission is flown (everything that is not in the mission file)."""

    fleet: str = "sitl"  # "sitl": vehicle processes through MAVSDK; "direct": in-process physics + autopilot
    clock: str | None = None  # "lockstep" | "wall"; None: lockstep, or wall with ``connect``
    speed_factor: float = 1.0  # sim seconds per wall second; math.inf = "max" (lockstep only)
    seed: int | None = None
    log_dir: Path = Path("logs")
    record: bool = True  # write the MCAP log (and the result JSON beside it)
    connect: Sequence[str] | None = None
    view: bool = False
    save_rrd: bool = False
    quiet: bool = False
    worker_mode: str = "process"
    #: the clock guidance time budgets run on: "cpu" (the deciding thread's CPU time: a loaded machine cannot change
    #: a decision) or "wall"; None: cpu in lockstep, wall on the wall clock (sitl_peg.guidance.budget)
    budget_clock: str | None = None
    setpoint_mode: str | None = None  # None = the mission's [rates] setpoint_mode
    reposition_tolerance_m: float = 0.6
    reposition_timeout_s: float | None = None  # sim seconds per reposition; None = the mission's limit
    telemetry_timeout_s: float = 1.5  # sim seconds without position telemetry = vehicle lost
    max_offboard_recoveries: int = 2
    loop_stall_timeout_s: float | None = None  # wall clock mode; None = max(1.0, 1 sim-second / speed factor)
    connect_timeout_s: float = 30.0  # wall
    health_timeout_s: float = 60.0  # wall
    land_timeout_s: float = 60.0  # sim, for the final landing
    output: Any = None  # stream for the scoreboard (default sys.stdout)
    #: called on every control tick with the match loop and the sim time (fault rehearsals, tests)
    tick_hook: Callable[[MatchLoop, float], None] | None = None
    #: MAVLink 2 signing key file for every vehicle link (else the mission's [security]); SITL fleet only
    signing_key_file: Path | None = None
    sinks: tuple[RunSink, ...] = ()  # further sinks (a campaign's collector, ...)
    time_sinks: bool = False  # each sink's CPU time accounted (sinks.TimedSink; ``sitl-peg bench match``)
    #: where every vehicle's GCS link sends (``sitl-peg run``: 127.0.0.1:14550, as PX4's multi-instance SITL, so one
    #: QGC sees the whole match); None: no GCS link (the Python API's default: scripts and campaigns running many
    #: matches at once would all talk to the same ground station with the same system ids)
    gcs: tuple[str, int] | None = None

    def check(self, mission: Mission) -> None:
        """Raise MatchError naming the first inconsistent option."""
        if self.fleet not in FLEET_KINDS:
            raise MatchError(f"fleet must be one of {', '.join(FLEET_KINDS)}, got {self.fleet!r}")
        if self.clock is not None and self.clock not in (c.value for c in ClockMode):
            raise MatchError(f"clock must be lockstep or wall, got {self.clock!r}")
        if not (self.speed_factor > 0) or math.isnan(self.speed_factor):
            raise MatchError(f"speed factor must be > 0 (or max), got {self.speed_factor!r}")
        if self.worker_mode not in WORKER_MODES:
            raise MatchError(f"worker mode must be one of {', '.join(WORKER_MODES)}, got {self.worker_mode!r}")
        if self.budget_clock is not None and self.budget_clock not in (c.value for c in BudgetClock):
            raise MatchError(f"budget clock must be one of {', '.join(c.value for c in BudgetClock)}, got {self.budget_clock!r}")
        if self.setpoint_mode is not None and self.setpoint_mode not in SETPOINT_MODES:
            raise MatchError(f"setpoint_mode must be one of {', '.join(SETPOINT_MODES)}, got {self.setpoint_mode!r}")
        if self.connect is not None:
            if self.fleet != "sitl":
                raise MatchError("--connect flies external autopilots: it needs --fleet sitl")
            if len(self.connect) != len(mission.vehicles):
                raise MatchError(
                    f"--connect: got {len(self.connect)} URL(s) for {len(mission.vehicles)} vehicle(s) "
                    f"({', '.join(v.name for v in mission.vehicles)}); give one per vehicle in mission order"
                )
        clock = self.clock_mode()
        if clock is ClockMode.WALL and math.isinf(self.speed_factor):
            raise MatchError("--speed-factor max needs the lockstep clock (in wall-clock mode sim time follows wall time)")
        if self.fleet == "direct" and clock is ClockMode.WALL:
            raise MatchError("the direct fleet always runs in lockstep (--clock wall needs --fleet sitl)")
        if self.connect is not None and clock is ClockMode.LOCKSTEP:
            raise MatchError("--connect needs --clock wall: external autopilots keep their own time")

    def clock_mode(self) -> ClockMode:
        if self.clock is not None:
            return ClockMode(self.clock)
        return ClockMode.WALL if self.connect is not None else ClockMode.LOCKSTEP

    def budget_clock_mode(self) -> BudgetClock:
        if self.budget_clock is not None:
            return BudgetClock(self.budget_clock)
        return BudgetClock.CPU if self.clock_mode() is ClockMode.LOCKSTEP else BudgetClock.WALL


@dataclass
class MatchResult:
    """What a run produced: the final scoreboard, why it ended, how it was flown, whether it kept its schedule,
    where the log is, per-vehicle statistics."""

    mission: str
    winner: str | None
    end_reason: str
    aborted: bool
    scoreboard: dict[str, Any]
    log_path: Path | None
    result_path: Path | None
    rrd_path: Path | None
    sim_duration_s: float
    wall_duration_s: float
    fleet: str = "sitl"
    clock: str = "lockstep"
    budget_clock: str = "cpu"  # the clock guidance time budgets ran on
    judge: str = "truth"
    speed_factor: float = 1.0
    seed: int = 0
    off_schedule: bool = False
    schedule: dict[str, Any] = field(default_factory=dict)
    vehicles: dict[str, dict[str, Any]] = field(default_factory=dict)
    faults: list[dict[str, Any]] = field(default_factory=list)
    injected_faults: list[dict[str, Any]] = field(default_factory=list)  # the mission's [[faults]] as they happened
    signed: bool = False

    def to_json(self) -> dict[str, Any]:
        return {
            "mission": self.mission,
            "seed": self.seed,
            "winner": self.winner,
            "end_reason": self.end_reason,
            "aborted": self.aborted,
            "fleet": self.fleet,
            "clock": self.clock,
            "budget_clock": self.budget_clock,
            "judge": self.judge,
            "speed_factor": "max" if math.isinf(self.speed_factor) else self.speed_factor,
            "off_schedule": self.off_schedule,
            "schedule": self.schedule,
            "scoreboard": self.scoreboard,
            "log_path": str(self.log_path) if self.log_path else None,
            "rrd_path": str(self.rrd_path) if self.rrd_path else None,
            "sim_duration_s": self.sim_duration_s,
            "wall_duration_s": self.wall_duration_s,
            "real_time_factor": self.sim_duration_s / self.wall_duration_s if self.wall_duration_s > 0 else None,
            "vehicles": self.vehicles,
            "faults": self.faults,
            "injected_faults": self.injected_faults,
            "signed": self.signed,
        }


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else math.nan


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "value"):
        return o.value
    return str(o)


def software_versions() -> dict[str, str]:
    versions = {"sitl-peg": __version__, "python": sys.version.split()[0]}
    for mod in ("mavsdk", "pymavlink", "numpy", "clarabel"):
        try:
            versions[mod] = str(__import__(mod).__version__)
        except Exception:  # noqa: BLE001 - a version we cannot read is simply not listed
            pass
    return versions


def new_log_path(log_dir: Path, mission_name: str) -> Path:
    """``<log_dir>/<UTC stamp>_<mission>.mcap``, never an existing file."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    log_dir.mkdir(parents=True, exist_ok=True)
    path = log_dir / f"{stamp}_{mission_name}.mcap"
    k = 1
    while path.exists():
        path = log_dir / f"{stamp}_{mission_name}_{k}.mcap"
        k += 1
    return path


def loop_settings(mission: Mission, options: RunOptions) -> LoopSettings:
    return LoopSettings(
        control_hz=mission.rates.control_hz,
        compute_latency_s=mission.rates.compute_latency_s,
        telemetry_timeout_s=options.telemetry_timeout_s,
        max_offboard_recoveries=options.max_offboard_recoveries,
        reposition_tolerance_m=options.reposition_tolerance_m,
        reposition_timeout_s=options.reposition_timeout_s or mission.limits.reposition_timeout_s,
    )


def make_agents(
    mission: Mission, workers: Mapping[str, GuidanceWorker], setpoint_mode: str, ticks_per_control: int
) -> dict[str, Agent]:
    """One agent per vehicle; teammates replan on staggered ticks of the control period."""
    agents = {}
    for v in mission.vehicles:
        team = [u.name for u in mission.vehicles if u.role is v.role]
        phase = (team.index(v.name) * ticks_per_control) // len(team)
        agents[v.name] = Agent(v.name, v.role, workers[v.name], setpoint_mode=setpoint_mode, phase_ticks=phase)
    return agents


class Run:
    """Flies one mission (see the module docstring). ``await run()`` returns a :class:`MatchResult`."""

    def __init__(self, mission: Mission, guidances: Mapping[str, Guidance], options: RunOptions,
                 command_line: Sequence[str] = ()) -> None:  # fmt: skip
        options.check(mission)
        self.mission = mission
        self.guidances = dict(guidances)
        self.options = options
        self.command_line = list(command_line) or list(sys.argv)
        self.clock = options.clock_mode()
        self.budget_clock = options.budget_clock_mode()
        if options.record:
            try:
                Path(options.log_dir).mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise MatchError(f"--log-dir: cannot create {str(options.log_dir)!r}: {exc.strerror or exc}") from None
        self.signing_key = self._signing_key(mission, options)
        self.referee = mission.make_referee()
        self.fault_schedule: FaultSchedule | None = None
        self.workers: dict[str, GuidanceWorker] = {}
        self.log_path: Path | None = None
        self.scoreboard = Scoreboard(mission.name, [v.name for v in mission.vehicles], mission.roles,
                                     quiet=options.quiet, stream=options.output)  # fmt: skip
        self.sink = FanoutSink([])
        self.loop: MatchLoop | None = None
        self.fleet: Fleet | None = None
        self.end_reason = "not started"
        self.aborted = False
        self._main: asyncio.Task[None] | None = None
        self._stop_requests = 0
        self._stop_reason: str | None = None

    @staticmethod
    def _signing_key(mission: Mission, options: RunOptions) -> bytes | None:
        """The run's signing key: the option's file, the mission's key file, a fresh one ([security] signing), or
        None (no signing)."""
        import os

        from sitl_peg.link.signing import SigningKeyError, load_key

        path = options.signing_key_file or mission.signing_key_path()
        if path is None:
            return os.urandom(32) if mission.security.signing else None
        try:
            return load_key(path)
        except SigningKeyError as exc:
            raise MatchError(f"--signing-key: {exc}") from None

    # ------------------------------------------------------------------ public
    def request_stop(self, reason: str = "interrupted") -> None:
        """First call: end the match and land; second call: skip the landing, stop at once."""
        self._stop_requests += 1
        if self._stop_reason is None:
            self._stop_reason = reason
        if self._main is not None and not self._main.done():
            self._main.cancel()

    async def run(self) -> MatchResult:
        wall0 = time.monotonic()
        error: BaseException | None = None
        try:
            self._start_workers()
            self._open_sinks()
            self._main = asyncio.create_task(self._fly(), name="match")
            if self._stop_requests:
                self._main.cancel()
            try:
                await asyncio.shield(self._main)
            except asyncio.CancelledError:
                if not self._main.done():  # our caller was cancelled: stop the match as a Ctrl-C would
                    self.request_stop("cancelled")
                    with contextlib.suppress(asyncio.CancelledError):
                        await self._main
        except BaseException as exc:  # noqa: BLE001 - close the log on every exit, then re-raise
            error = exc
        finally:
            for w in self.workers.values():
                w.close()
        if self._main is not None and self._main.done() and not self._main.cancelled():
            failure = self._main.exception()
            if failure is not None and error is None:
                error = failure
        result = self._result(time.monotonic() - wall0)
        if error is not None:
            raise error
        return result

    # ------------------------------------------------------------------ set-up
    def _start_workers(self) -> None:
        for v in self.mission.vehicles:
            worker = GuidanceWorker(self.guidances[v.name], mode=self.options.worker_mode, clock=self.budget_clock)
            worker.start()
            self.workers[v.name] = worker

    def _open_sinks(self) -> None:
        o = self.options
        sinks: list[RunSink] = [ScoreboardSink(self.scoreboard)]
        if o.record:
            from sitl_peg.recorder.sink import McapSink

            self.log_path = new_log_path(Path(o.log_dir), self.mission.name)
            sinks.append(McapSink(self.log_path))
        if o.view:
            sinks.extend(self._live_view())
        sinks.extend(o.sinks)
        if o.time_sinks:
            sinks = [TimedSink(s) for s in sinks]
        self.sink = FanoutSink(sinks)
        m = self.mission
        self.sink.on_run_started(
            RunStarted(
                mission_name=m.name,
                mission_toml=m.source_text or m.to_toml(),
                airframes_toml={v.name: Path(v.airframe_path).read_text() for v in m.vehicles},
                seed=int(m.seed),
                speed_factor=float(o.speed_factor),
                fleet=o.fleet,
                clock=self.clock.value,
                judge="telemetry" if o.connect else "truth",
                software_versions=software_versions(),
                command_line=self.command_line,
                scoring_rules=m.scoring,
                volume=m.volume,
                roles={v.name: v.role.value for v in m.vehicles},
            )
        )

    def _live_view(self) -> list[RunSink]:
        import os

        try:
            from sitl_peg.replay.live import RerunLiveSink, RerunLiveView

            pursuers = [v.name for v in self.mission.vehicles if v.role is Role.PURSUER]
            # No display (SSH, container, CI): a spawned viewer dies at once and sends would block, so serve over
            # gRPC instead and say how to connect a viewer from elsewhere.
            headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
            view = RerunLiveView([v.name for v in self.mission.vehicles], pursuers, sink="serve" if headless else "spawn")
            if view.url:
                self.scoreboard.message(f"live view: no display here; connect a viewer with: rerun --connect {view.url}", "view")
            return [RerunLiveSink(view)]
        except Exception as exc:  # noqa: BLE001 - the run goes on without a viewer
            self.scoreboard.message(f"--view unavailable: {type(exc).__name__}: {exc}", "warning")
            return []

    def _text(self, text: str, level: str = "info") -> None:
        t = self.fleet.now_s() if self.fleet is not None else 0.0
        self.sink.on_text(TextLogged(t, text, level, "orchestrator"))

    def _starts(self, pending: Reposition) -> dict[str, np.ndarray]:
        return sample_initial_positions(self.mission, pending.set_index, pending.game_index)

    def _session(self, starts0: Mapping[str, np.ndarray]) -> AbstractAsyncContextManager[Any]:
        m, o = self.mission, self.options
        home = GeoPoint(m.home.lat_deg, m.home.lon_deg, m.home.alt_m_amsl)
        if o.fleet == "direct":
            from sitl_peg.orchestrator.direct_fleet import DirectFleet, DirectVehicleSpec

            specs = [
                DirectVehicleSpec(v.name, v.airframe, (float(starts0[v.name][0]), float(starts0[v.name][1]), 0.0), i + 1)
                for i, v in enumerate(m.vehicles)
            ]
            fs = self.fault_schedule
            return DirectFleet.session(
                specs, volume=m.volume, home=home, starts_ned_m=starts0, telemetry_hz=m.rates.telemetry_hz,
                setpoint_hz=m.rates.setpoint_hz, speed_factor=o.speed_factor,
                takeoff_timeout_s=m.limits.takeoff_timeout_s, land_timeout_s=o.land_timeout_s,
                log=lambda text, level="info": self.sink.on_text(TextLogged(0.0, text, level)), sink=self.sink,
                vehicle_faults={v.name: (fs.vehicle_faults(v.name), fs.fault_entropy(v.name)) for v in m.vehicles}
                if fs is not None else None,
            )  # fmt: skip
        from sitl_peg.orchestrator.sitl_fleet import SitlFleet, SitlOptions

        sitl = SitlOptions(
            clock=self.clock, speed_factor=o.speed_factor, connect=o.connect,
            output_dir=self.log_path.parent if self.log_path else None,
            output_stem=self.log_path.stem if self.log_path else "vehicle",
            connect_timeout_s=o.connect_timeout_s, health_timeout_s=o.health_timeout_s,
            telemetry_hz=m.rates.telemetry_hz, telemetry_timeout_s=o.telemetry_timeout_s,
            loop_stall_timeout_s=o.loop_stall_timeout_s, gcs=o.gcs, signing_key=self.signing_key,
            vehicle_args={v.name: self.fault_schedule.launch_args(v.name) for v in m.vehicles}
            if self.fault_schedule is not None and o.connect is None else {},
            no_catch_up=self.fault_schedule.downlink_faulted() if self.fault_schedule is not None else frozenset(),
            no_setpoint_sync=self.fault_schedule.uplink_faulted() if self.fault_schedule is not None else frozenset(),
        )  # fmt: skip
        return SitlFleet.session(m, starts0, sitl, self.sink, o.land_timeout_s)

    # ------------------------------------------------------------------ the match
    async def _fly(self) -> None:
        starts0 = sample_initial_positions(self.mission, 0, 0)
        m, o = self.mission, self.options
        if m.faults:
            self.fault_schedule = FaultSchedule(m.faults, [v.name for v in m.vehicles], o.fleet, int(m.seed), self.sink,
                                                external=o.connect is not None)  # fmt: skip
        if self.signing_key is not None:
            self._text("MAVLink 2 signing on every vehicle link" if o.fleet == "sitl" else
                       "signing requested: the in-process fleet has no MAVLink link to sign")  # fmt: skip
        try:
            async with self._session(starts0) as fleet:
                self.fleet = fleet
                mode = self.options.setpoint_mode or self.mission.rates.setpoint_mode
                settings = loop_settings(self.mission, self.options)
                ticks_per_control = max(1, round(1.0 / (settings.control_hz * fleet.tick_s)))
                agents = make_agents(self.mission, self.workers, mode, ticks_per_control)
                self.loop = MatchLoop(fleet, agents, self.referee, self._starts, settings, self.sink)
                if self.options.tick_hook is not None:
                    self.loop.tick_hook = self.options.tick_hook
                if self.fault_schedule is not None:
                    self.loop.fault_hook = self.fault_schedule.on_tick
                try:
                    await self.loop.run()
                    self.end_reason = str(self.referee.score.snapshot().get("end_reason") or "match over")
                except asyncio.CancelledError:
                    self._stopped(self._stop_reason or "interrupted", "warning")
                    if self._stop_requests >= 2:
                        raise
                    # the session lands every vehicle; a second stop request cancels that too
                except MatchAborted as exc:
                    self._stopped(str(exc), "error", aborted=True)
        except asyncio.CancelledError:
            self._stopped(self._stop_reason or "interrupted", "warning")
            if self._stop_requests >= 2:
                self._text("second stop request: landing skipped", "warning")
        except (FleetCommandError, FleetError, MatchAborted) as exc:
            self._stopped(str(exc), "error", aborted=True)
        except Exception as exc:
            self._stopped(f"internal error: {type(exc).__name__}: {exc}", "error", aborted=True)
            raise

    def _stopped(self, reason: str, level: str, aborted: bool = True) -> None:
        if self.aborted:  # the first reason stands
            return
        self.end_reason = reason
        self.aborted = aborted
        self._text(f"match {'stopped' if level == 'warning' else 'aborted'}: {reason}", level)
        self._end_match_score(reason if level == "warning" else f"aborted: {reason}")

    def _end_match_score(self, reason: str) -> None:
        try:
            if not self.referee.score.is_over:
                t = max(self.fleet.now_s() if self.fleet is not None else 0.0, self.referee.last_t_s)
                if self.referee.phase is RefereePhase.PLAYING:
                    up = self.referee.end_game(t, reason, None)
                    self.sink.on_referee(RefereeUpdated(up, self.referee.snapshot()))
                up = self.referee.end_match(t, reason)
                self.sink.on_referee(RefereeUpdated(up, self.referee.snapshot()))
        except Exception as exc:  # noqa: BLE001
            self.scoreboard.message(f"could not close the score: {exc}", "error")

    # ------------------------------------------------------------------ result
    def _vehicle_stats(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        loop = self.loop
        if loop is None:
            return out
        fleet_stats: dict[str, dict[str, Any]] = getattr(self.fleet, "stats", dict)()
        for n, a in loop.agents.items():
            st = a.stats
            out[n] = {
                "role": a.role.value,
                "decisions": st.decisions,
                "fallbacks": st.fallbacks,
                "failures": st.failures,
                "late_plans": st.late_plans,
                "skipped_decisions": st.skipped,
                "stalled_decisions": st.stalled,
                "over_budget": st.over_budget,
                "statuses": dict(st.statuses),
                "solve_ms_p50": _percentile(list(st.solve_times_s), 50) * 1e3,
                "solve_ms_p99": _percentile(list(st.solve_times_s), 99) * 1e3,
                "solve_s_total": st.solve_s_total,
                "latency_ms_p50": _percentile(list(st.latencies_s), 50) * 1e3,
                "latency_ms_p99": _percentile(list(st.latencies_s), 99) * 1e3,
                **fleet_stats.get(n, {}),
            }
        return out

    def _result(self, wall_s: float) -> MatchResult:
        snap = self.referee.score.snapshot()
        schedule = self.loop.schedule_summary() if self.loop is not None else {"off_schedule": False, "reasons": []}
        o = self.options
        result = MatchResult(
            mission=self.mission.name,
            winner=snap.get("winner"),
            end_reason=self.end_reason,
            aborted=self.aborted,
            scoreboard=snap,
            log_path=self.log_path,
            result_path=self.log_path.with_suffix(".result.json") if self.log_path else None,
            rrd_path=None,
            sim_duration_s=self.fleet.now_s() if self.fleet is not None else 0.0,
            wall_duration_s=wall_s,
            fleet=o.fleet,
            clock=self.clock.value,
            budget_clock=self.budget_clock.value,
            judge="telemetry" if o.connect else "truth",
            speed_factor=o.speed_factor,
            seed=int(self.mission.seed),
            off_schedule=bool(schedule.get("off_schedule")),
            schedule=schedule,
            vehicles=self._vehicle_stats(),
            faults=[f.to_dict() for f in self.loop.faults] if self.loop is not None else [],
            injected_faults=list(self.fault_schedule.events) if self.fault_schedule is not None else [],
            signed=self.signing_key is not None and o.fleet == "sitl",
        )
        data = result.to_json()
        self.sink.on_run_finished(RunFinished(json.loads(json.dumps(data, default=_json_default))))
        self.sink.close()
        if result.result_path is not None:
            result.result_path.write_text(json.dumps(data, indent=2, default=_json_default))
        if o.save_rrd and self.log_path is not None:
            result.rrd_path = self._save_rrd(self.log_path)
        self.scoreboard.final(result)
        return result

    def _save_rrd(self, mcap: Path) -> Path | None:
        try:
            from sitl_peg.replay.convert import convert_log

            stats = convert_log(mcap, mcap.with_suffix(".rrd"))
            self.scoreboard.message(f"Rerun recording: {stats.rrd_path}  (open it with: rerun {stats.rrd_path})")
            return Path(stats.rrd_path)
        except Exception as exc:  # noqa: BLE001 - the run's result stands without its .rrd
            self.scoreboard.message(f"--save-rrd failed: {type(exc).__name__}: {exc}", "error")
            return None
