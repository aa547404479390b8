"""The match loop: bring the fleet up, fly every game of the match through MAVSDK offboard, score it with
the :class:`~sitl_peg.game.match.Referee`, log everything, and bring the fleet down on every exit path.

Sequence: build every guidance (errors name the field) -> fork the guidance workers -> open the log ->
start the vehicle processes (or use ``connect`` URLs) -> connect one Mavsdk per vehicle -> health ->
params (COM_OBL_RC_ACT, COM_OF_LOSS_T, GF_ACTION) and geofence -> arm -> takeoff -> offboard (position
hold) -> for each game: reposition to the referee's start positions (game clock paused until all are
within tolerance) -> guidance engaged, referee ticking at the control rate -> ... -> land, disarm, stop.

Fault rule (documented, never hangs):

- *offboard lost* (telemetry flight mode left OFFBOARD during a game): the game is voided with the reason
  recorded, every vehicle holds position, and the orchestrator tries to re-enter OFFBOARD on that vehicle
  (``max_offboard_recoveries`` per match). If that fails the match is aborted.
- *vehicle lost* (its process died, MAVSDK reports it disconnected, or its position telemetry is older than
  ``telemetry_timeout_s`` of sim time): the game is voided with the reason, the match is aborted (a game
  cannot be played without that vehicle), the others land.
- *Ctrl-C / SIGTERM*: the match ends with reason "interrupted", every vehicle lands (a second signal skips
  the landing), the processes stop and the log is closed with the result.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from sitl_peg import __version__
from sitl_peg.game.match import Referee, RefereePhase, RefereeUpdate, Reposition
from sitl_peg.guidance.base import (
    Guidance,
    GuidanceDecision,
    Plan,
    PointMassState,
    Role,
)
from sitl_peg.link.geo import GeoPoint
from sitl_peg.mission import Mission, sample_initial_positions
from sitl_peg.orchestrator.agent import (
    SETPOINT_MODES,
    Agent,
    GuidanceWorker,
    LoopWatchdog,
    SimClock,
)
from sitl_peg.orchestrator.fleet import Fleet, FleetError, VehicleLaunch, free_udp_ports
from sitl_peg.orchestrator.mavsdk_vehicle import (
    MavsdkVehicle,
    VehicleError,
    route_mavsdk_log,
)
from sitl_peg.orchestrator.scoreboard import Scoreboard
from sitl_peg.orchestrator.truth import TruthReceiver, TruthSample


class MatchError(RuntimeError):
    """The match could not be set up or flown; the message says which vehicle/step."""


@dataclass
class RunOptions:
    """Knobs of one run that are not part of the mission file."""

    speed_factor: float = 1.0
    seed: int | None = None
    log_dir: Path = Path("logs")
    connect: Sequence[str] | None = None
    view: bool = False
    save_rrd: bool = False
    quiet: bool = False
    worker_mode: str = "process"
    setpoint_mode: str | None = None  # None = the mission's [rates] setpoint_mode
    reposition_tolerance_m: float = 0.6
    reposition_timeout_s: float | None = None  # sim seconds per reposition; None = the mission's limit
    telemetry_timeout_s: float = 1.5  # sim seconds without position telemetry = vehicle lost (>= 0.75 s wall)
    max_offboard_recoveries: int = 2
    loop_stall_timeout_s: float | None = None  # wall; None = max(1.0, 1 sim-second / speed factor)
    connect_timeout_s: float = 30.0  # wall
    health_timeout_s: float = 60.0  # wall
    land_timeout_s: float = 60.0  # wall, for the final landing
    output: Any = None  # stream for the scoreboard (default sys.stdout)
    fault_hook: Callable[[MatchRunner, float], None] | None = None  # tests: called every referee tick


@dataclass
class MatchResult:
    """What a run produced: the final scoreboard, why it ended, where the log is, solver statistics."""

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
    vehicles: dict[str, dict[str, Any]] = field(default_factory=dict)
    faults: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "mission": self.mission,
            "winner": self.winner,
            "end_reason": self.end_reason,
            "aborted": self.aborted,
            "scoreboard": self.scoreboard,
            "log_path": str(self.log_path) if self.log_path else None,
            "rrd_path": str(self.rrd_path) if self.rrd_path else None,
            "sim_duration_s": self.sim_duration_s,
            "wall_duration_s": self.wall_duration_s,
            "real_time_factor": self.sim_duration_s / self.wall_duration_s if self.wall_duration_s > 0 else None,
            "vehicles": self.vehicles,
            "faults": self.faults,
        }


class _BoundedClose:
    """Forwards to the live view; its ``close`` (a final network flush) may take at most ``timeout_s`` so a
    viewer that went away cannot keep the run from finishing."""

    def __init__(self, view: Any, timeout_s: float = 5.0) -> None:
        self._view = view
        self._timeout_s = timeout_s

    def __getattr__(self, name: str) -> Any:
        return getattr(self._view, name)

    def close(self, result: Any = None) -> None:
        t = threading.Thread(target=self._view.close, args=(result,), name="live-view-close", daemon=True)
        t.start()
        t.join(self._timeout_s)


class _Abort(Exception):
    """Internal: the match cannot go on (reason in args[0])."""


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else math.nan


class MatchRunner:
    """Flies one mission. ``await run()`` returns a :class:`MatchResult`; ``request_stop(reason)`` (e.g. from a
    signal handler) ends the match early with a clean landing, a second request skips the landing."""

    def __init__(
        self,
        mission: Mission,
        guidances: Mapping[str, Guidance],
        options: RunOptions,
        command_line: Sequence[str] = (),
    ) -> None:
        self.mission = mission
        self.options = options
        self.command_line = list(command_line)
        self.guidances = dict(guidances)
        if options.setpoint_mode is not None and options.setpoint_mode not in SETPOINT_MODES:
            raise MatchError(f"setpoint_mode must be one of {', '.join(SETPOINT_MODES)}, got {options.setpoint_mode!r}")
        if options.connect is not None and len(options.connect) != len(self.mission.vehicles):
            raise MatchError(
                f"--connect: got {len(options.connect)} URL(s) for {len(self.mission.vehicles)} vehicle(s) "
                f"({', '.join(v.name for v in self.mission.vehicles)}); give one per vehicle in mission order"
            )
        self.clock = SimClock(options.speed_factor)
        self.home = GeoPoint(mission.home.lat_deg, mission.home.lon_deg, mission.home.alt_m_amsl)
        self.roles: dict[str, Role] = {v.name: v.role for v in self.mission.vehicles}
        self.referee: Referee = mission.make_referee()
        self.vehicles: dict[str, MavsdkVehicle] = {}
        self.agents: dict[str, Agent] = {}
        self.workers: dict[str, GuidanceWorker] = {}
        self.truth: dict[str, TruthReceiver] = {}
        self.fleet: Fleet | None = None
        self.recorder: Any = None
        self.live_view: Any = None
        self.scoreboard = Scoreboard(self.mission.name, list(self.roles), self.roles, quiet=options.quiet, stream=options.output)
        self.faults: list[dict[str, Any]] = []
        self.end_reason = "not started"
        self.aborted = False
        self.log_path: Path | None = None
        self._executor = ThreadPoolExecutor(max_workers=max(8, 3 * len(self.roles) + 2), thread_name_prefix="mavsdk-cmd")
        self._main: asyncio.Task[None] | None = None
        self._stop_requests = 0
        self._stop_reason: str | None = None
        self._offboard_recoveries = 0
        self._last_distances: dict[str, float] = {}
        self._in_game = False
        self._cleanup_task: asyncio.Task[None] | None = None
        self._watchdog: LoopWatchdog | None = None
        self._team_tokens: dict[Role, asyncio.Lock] = {}

    # ------------------------------------------------------------------ public
    def request_stop(self, reason: str = "interrupted") -> None:
        """First call: end the match and land; second call: skip landing, stop at once."""
        self._stop_requests += 1
        if self._stop_reason is None:
            self._stop_reason = reason
        if self._main is not None and not self._main.done():
            self._main.cancel()
        elif self._stop_requests >= 2 and self._cleanup_task is not None:
            self._cleanup_task.cancel()

    async def run(self) -> MatchResult:
        wall0 = time.monotonic()
        self.clock.start_wall_s = wall0  # sim time 0 = start of the run, shared by every vehicle's speed factor
        loop = asyncio.get_running_loop()
        error: Exception | None = None

        def mavsdk_log(level: str, text: str) -> None:  # MAVSDK thread -> loop
            try:
                loop.call_soon_threadsafe(self._event, text, level, "mavsdk")
            except RuntimeError:
                pass

        try:
            self._start_workers()  # fork before MAVSDK creates any thread
            route_mavsdk_log(mavsdk_log)
            self._open_log()
            self._main = asyncio.create_task(self._fly(), name="match")
            if self._stop_requests:  # a signal arrived while setting up
                self._main.cancel()
            try:
                await self._main
            except asyncio.CancelledError:
                self.end_reason = self._stop_reason or "interrupted"
                self.aborted = True
                self._event(f"match stopped: {self.end_reason}", "warning")
                self._end_match_score(self.end_reason)
            except (_Abort, MatchError, VehicleError, FleetError) as exc:
                self.end_reason = str(exc.args[0] if isinstance(exc, _Abort) else exc)
                self.aborted = True
                self._event(f"match aborted: {self.end_reason}", "error")
                self._end_match_score(f"aborted: {self.end_reason}")
            except Exception as exc:  # a bug: still land and close the log, then re-raise
                self.end_reason = f"internal error: {type(exc).__name__}: {exc}"
                self.aborted = True
                self._event(self.end_reason, "error")
                self._end_match_score(self.end_reason)
                error = exc
            await self._cleanup_shielded()
        finally:
            self._final_close()
            route_mavsdk_log(None)
        result = self._result(time.monotonic() - wall0)
        if error is not None:
            raise error
        return result

    # ------------------------------------------------------------------ setup
    def _start_workers(self) -> None:
        for v in self.mission.vehicles:
            worker = GuidanceWorker(self.guidances[v.name], mode=self.options.worker_mode)
            worker.start()
            self.workers[v.name] = worker

    def _open_log(self) -> None:
        from sitl_peg.recorder import RunRecorder

        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        log_dir = Path(self.options.log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        path = log_dir / f"{stamp}_{self.mission.name}.mcap"
        k = 1
        while path.exists():
            path = log_dir / f"{stamp}_{self.mission.name}_{k}.mcap"
            k += 1
        self.log_path = path
        if self.options.view:
            try:
                from sitl_peg.replay.live import RerunLiveView

                pursuers = [v.name for v in self.mission.vehicles if v.role is Role.PURSUER]
                # No display (SSH, container, CI): a spawned viewer dies at once and sends would block, so
                # serve over gRPC instead and say how to connect a viewer from elsewhere.
                headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
                view = RerunLiveView(
                    [v.name for v in self.mission.vehicles], pursuers, sink="serve" if headless else "spawn"
                )
                if view.url:
                    self.scoreboard.message(f"live view: no display here; connect a viewer with: rerun --connect {view.url}", "view")
                self.live_view = _BoundedClose(view)
            except Exception as exc:
                self.scoreboard.message(f"--view unavailable: {type(exc).__name__}: {exc}", "warning")
        # the recorder forwards every recorded sample to the live view (one place decides what is shown)
        self.recorder = RunRecorder(path, live=self.live_view)
        versions = {"sitl-peg": __version__, "python": sys.version.split()[0]}
        for mod in ("mavsdk", "pymavlink", "numpy", "clarabel"):
            try:
                versions[mod] = str(__import__(mod).__version__)
            except Exception:
                pass
        self.recorder.write_run_info(
            mission_name=self.mission.name,
            mission_toml=self.mission.source_text or self.mission.to_toml(),
            airframes={v.name: Path(v.airframe_path).read_text() for v in self.mission.vehicles},
            seed=int(self.mission.seed),
            speed_factor=float(self.options.speed_factor),
            software_versions=versions,
            command_line=self.command_line or list(sys.argv),
            scoring_rules=self.mission.scoring,
        )
        self.recorder.volume(0.0, self.mission.volume)

    def _starts(self, set_index: int, game_index: int) -> dict[str, np.ndarray]:
        return sample_initial_positions(self.mission, set_index, game_index)

    def _event(self, text: str, level: str = "info", source: str = "orchestrator") -> None:
        if self.recorder is not None and not self.recorder.closed:
            try:
                self.recorder.event(self.clock.now(), text, level=level, source=source)
            except Exception:
                pass
        self.scoreboard.message(text, level)

    async def _fly(self) -> None:
        starts0 = self._starts(0, 0)
        await self._bring_up(starts0)
        await self._play(starts0)

    async def _bring_up(self, starts0: Mapping[str, np.ndarray]) -> None:
        loop = asyncio.get_running_loop()
        names = [v.name for v in self.mission.vehicles]
        if self.options.connect is None:
            truth_ports = free_udp_ports(len(names))
            for name, port in zip(names, truth_ports):
                rx = TruthReceiver(name, port, self.home, on_sample=self._on_truth)
                await rx.start()
                self.truth[name] = rx
            launches = []
            for i, v in enumerate(self.mission.vehicles):
                s = starts0[v.name]
                launches.append(
                    VehicleLaunch(
                        name=v.name,
                        airframe_path=Path(v.airframe_path),
                        instance=i,
                        home_lat_deg=self.home.latitude_deg,
                        home_lon_deg=self.home.longitude_deg,
                        home_alt_m_amsl=self.home.altitude_amsl_m,
                        speed_factor=self.options.speed_factor,
                        start_ned_m=(float(s[0]), float(s[1]), 0.0),
                        truth_port=truth_ports[i],
                    )
                )
            assert self.log_path is not None
            self.fleet = Fleet(output_dir=self.log_path.parent, python=sys.executable)
            self.fleet.start(launches, output_stem=self.log_path.stem)
            urls = [self.fleet.processes[n].launch.mavsdk_url for n in names]
            self._event("started vehicle processes: " + ", ".join(f"{n} pid {self.fleet.processes[n].pid}" for n in names))
        else:
            urls = list(self.options.connect)
            self._event("connecting to external autopilots: " + ", ".join(f"{n} {u}" for n, u in zip(names, urls)))
        for name, url in zip(names, urls):
            self.vehicles[name] = MavsdkVehicle(name, url, executor=self._executor, on_status_change=self._on_status)
        await self._all("connect", lambda v: self._connect_one(v))
        await self._all("health", lambda v: v.wait_healthy(self.options.health_timeout_s))
        await self._all("parameters", self._configure)
        await self._all("telemetry rate", self._set_telemetry_rate)
        await self._all("arm", lambda v: v.arm())
        await self._all("takeoff", lambda v: v.takeoff(max(1.0, -float(starts0[v.name][2])), timeout_s=self._wall(self.mission.limits.takeoff_timeout_s) + 10.0))
        # agents stream a hold setpoint at the current position, then offboard starts on top of that stream
        for name, vehicle in self.vehicles.items():
            vehicle.take_position_samples()  # the log's telemetry starts with the setpoint stream
            agent = self._make_agent(name, vehicle)
            agent.hold(vehicle.position_ned_m)
            self.agents[name] = agent
            agent.start()
        await self._all("offboard start", lambda v: v.start_offboard(v.position_ned_m, 0.0))
        self._event("all vehicles in OFFBOARD")
        stall = self.options.loop_stall_timeout_s or max(1.0, 1.0 / self.options.speed_factor)
        self._watchdog = LoopWatchdog(lambda age: self._on_loop_stall(age, loop), stall)
        self._watchdog.start()
        _ = loop

    def _on_loop_stall(self, age_wall_s: float, loop: asyncio.AbstractEventLoop) -> None:
        """Watchdog thread: the loop has not run for ``age_wall_s``; HOLD every vehicle now, log it later."""
        for v in list(self.vehicles.values()):
            v.hold_blocking()
        text = f"event loop stalled for {age_wall_s:.2f} s wall: every vehicle commanded to HOLD"
        try:
            loop.call_soon_threadsafe(self._event, text, "error", "watchdog")
        except RuntimeError:
            pass

    async def _connect_one(self, v: MavsdkVehicle) -> None:
        task = asyncio.create_task(v.connect(timeout_s=self.options.connect_timeout_s))
        while not task.done():
            await asyncio.wait({task}, timeout=0.25)
            if self.fleet is not None and v.name in self.fleet.processes and not self.fleet.processes[v.name].alive():
                task.cancel()
                raise MatchError(self.fleet.processes[v.name].failure_message())
        task.result()
        self._event(f"{v.name}: connected on {v.url}")

    async def _configure(self, v: MavsdkVehicle) -> None:
        # notes §6: without RC the offboard-loss action must be explicit; 5 = Hold. Loss timeout in sim s.
        await v.set_param_int("COM_OBL_RC_ACT", 5)
        await v.set_param_float("COM_OF_LOSS_T", 1.0)
        # The geofence is the vehicle's own safety net; scoring of breaches is the referee's job, so the
        # vehicle only warns (GF_ACTION 1) instead of leaving OFFBOARD.
        await v.set_param_int("GF_ACTION", 1)
        await v.upload_geofence(self.mission.volume, self.home)

    async def _set_telemetry_rate(self, v: MavsdkVehicle) -> None:
        hz = self.mission.rates.telemetry_hz
        for problem in await v.set_telemetry_rate(hz):
            self._event(f"{v.name}: telemetry rate: {problem}", "warning", source=v.name)

    async def _all(self, step: str, fn: Callable[[MavsdkVehicle], Any]) -> None:
        results = await asyncio.gather(*(fn(v) for v in self.vehicles.values()), return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        for r in errors:
            if isinstance(r, asyncio.CancelledError):
                raise r
        if errors:
            raise MatchError(f"{step}: " + "; ".join(str(e) for e in errors))
        self._event(f"{step}: done for all vehicles")

    def _wall(self, sim_s: float) -> float:
        return sim_s / self.options.speed_factor

    def _make_agent(self, name: str, vehicle: MavsdkVehicle) -> Agent:
        mode = self.options.setpoint_mode or self.mission.rates.setpoint_mode
        team = [v.name for v in self.mission.vehicles if v.role is self.roles[name]]
        return Agent(
            name,
            self.roles[name],
            vehicle,
            self.workers[name],
            self.clock,
            self._observe,
            control_hz=self.mission.rates.control_hz,
            setpoint_hz=self.mission.rates.setpoint_hz,
            setpoint_mode=mode,
            on_decision=self._on_decision,
            on_setpoint=self._on_setpoint,
            on_error=self._on_agent_error,
            control_phase=team.index(name) / len(team),
            team_token=self._team_tokens.setdefault(self.roles[name], asyncio.Lock()) if len(team) > 1 else None,
        )

    # ------------------------------------------------------------------ what each agent sees
    def _observe(self, name: str) -> tuple[PointMassState, list[PointMassState], list[Plan]]:
        me = self.vehicles[name]
        own = PointMassState(me.position_ned_m.copy(), me.velocity_ned_mps.copy())
        role = self.roles[name]
        opponents = [
            PointMassState(v.position_ned_m.copy(), v.velocity_ned_mps.copy())
            for n, v in self.vehicles.items()
            if self.roles[n] is not role
        ]
        plans = [
            a.plan for n, a in self.agents.items() if n != name and self.roles[n] is role and a.plan is not None
        ]
        return own, opponents, plans

    # ------------------------------------------------------------------ callbacks into the log
    def _on_truth(self, name: str, s: TruthSample) -> None:
        if self.recorder is not None and not self.recorder.closed:
            self.recorder.vehicle_truth(
                self.clock.now(), name, s.position_ned_m, s.velocity_ned_mps, s.attitude_q_wxyz, s.body_rates_radps
            )

    def _on_status(self, vehicle: MavsdkVehicle, key: str, value: Any) -> None:
        t = self.clock.now()
        if self.recorder is None or self.recorder.closed:
            return
        if key == "status_text":
            self.recorder.event(t, f"{vehicle.name}: {value}", level="info", source=vehicle.name)
            return
        self.recorder.vehicle_status(t, vehicle.name, vehicle.flight_mode, vehicle.armed, vehicle.in_air, vehicle.connected)

    def _on_decision(self, name: str, t_s: float, decision: GuidanceDecision, solve_s: float) -> None:
        if self.recorder is not None and not self.recorder.closed:
            self.recorder.guidance(t_s, name, decision)

    def _on_setpoint(self, name: str, t_s: float, kind: str, info: dict[str, Any]) -> None:
        """Log the setpoint, and every telemetry sample that arrived since the previous one (at its arrival
        time, so the log shows the rate the autopilot actually streamed)."""
        rec = self.recorder
        if rec is None or rec.closed:
            return
        rec.setpoint(t_s, name, kind, **info)
        v = self.vehicles[name]
        samples = v.take_position_samples()
        if samples:
            q = v.attitude_q_wxyz_tuple
            k, start = self.clock.speed_factor, self.clock.start_wall_s
            isfinite = math.isfinite
            for wall_s, n, e, d, vn, ve, vd in samples:
                if isfinite(n) and isfinite(e) and isfinite(d):
                    rec.vehicle_telemetry(min((wall_s - start) * k, t_s), name, (n, e, d), (vn, ve, vd), q)

    def _on_agent_error(self, name: str, t_s: float, exc: BaseException) -> None:
        self._event(f"{name}: {type(exc).__name__}: {exc}", "error", source=name)

    # ------------------------------------------------------------------ the match
    async def _play(self, starts0: Mapping[str, np.ndarray]) -> None:
        control_period_wall = self._wall(1.0 / self.mission.rates.control_hz)
        starts = dict(starts0)
        while True:
            pending: Reposition | None = self.referee.pending_reposition
            if pending is None:
                break
            if (pending.set_index, pending.game_index) != (0, 0):
                starts = self._starts(pending.set_index, pending.game_index)
            await self._reposition(starts, pending)
            for w in self.workers.values():
                await w.reset()
            t0 = self.clock.now()
            up = self.referee.start_game(t0)
            if up.match_over:
                self._apply(up)
                break
            self._in_game = True
            for a in self.agents.values():
                a.engage()
            self._event(f"set {pending.set_index + 1} game {pending.game_index + 1}: play")
            while True:
                await asyncio.sleep(control_period_wall)
                t = self.clock.now()
                if self.options.fault_hook is not None:
                    self.options.fault_hook(self, t)
                fault = self._check_faults(t)
                if fault is not None:
                    await self._handle_fault(t, *fault)
                    break
                up = self.referee.update(t, {n: v.position_ned_m for n, v in self.vehicles.items()})
                self._apply(up)
                if up.game_ended or up.match_over:
                    break
            self._in_game = False
            for name, a in self.agents.items():
                a.hold(self.vehicles[name].position_ned_m)
            if self.referee.score.is_over:
                break
        snap = self.referee.score.snapshot()
        self.end_reason = str(snap.get("end_reason") or "match over")

    def _apply(self, up: RefereeUpdate) -> None:
        rec = self.recorder
        self._last_distances = dict(up.distances_m) or self._last_distances
        snap = self.referee.snapshot()
        if rec is not None and not rec.closed:
            if up.distances_m:
                rec.game_state(up.t_s, snap, up.distances_m)
            rec.score_events(up.events)
            for b in up.breaches:
                rec.breach(b.t_s, b.vehicle, b.depth_m, b.action)
        for b in up.breaches:
            self.scoreboard.message(f"breach: {b.vehicle} {b.depth_m:.2f} m outside ({b.action})", "warning")
        for ev in up.events:
            if ev.kind.value in ("game_point", "set", "match", "game_void"):
                self.scoreboard.message(f"{ev.kind.value}: {ev.side.value if ev.side else '-'} {ev.detail}")
        self.scoreboard.update(up.t_s, snap, up.distances_m or self._last_distances, self._solver_health)

    def _solver_health(self) -> dict[str, dict[str, Any]]:
        out = {}
        for n, a in self.agents.items():
            st = a.stats
            out[n] = {
                "status": st.last_status,
                "solve_ms_p50": _percentile(list(st.solve_times_s)[-100:], 50) * 1e3,
                "fallbacks": st.fallbacks,
                "failures": st.failures,
                "late": st.late_plans,
            }
        return out

    async def _reposition(self, starts: Mapping[str, np.ndarray], pending: Reposition) -> None:
        self._event(f"repositioning for set {pending.set_index + 1} game {pending.game_index + 1} ({pending.kind.value})")
        for name, a in self.agents.items():
            a.hold(starts[name])
        tol = self.options.reposition_tolerance_m
        timeout_s = self.options.reposition_timeout_s or self.mission.limits.reposition_timeout_s
        deadline = self.clock.now() + timeout_s
        while True:
            await asyncio.sleep(self._wall(0.1))
            t = self.clock.now()
            fault = self._check_faults(t, in_game=False)
            if fault is not None:
                raise _Abort(f"{fault[1]} while repositioning")
            ok = all(
                float(np.linalg.norm(v.position_ned_m - starts[n])) <= tol and float(np.linalg.norm(v.velocity_ned_mps)) <= 0.5
                for n, v in self.vehicles.items()
            )
            if ok:
                return
            if t > deadline:
                far = {
                    n: round(float(np.linalg.norm(v.position_ned_m - starts[n])), 2) for n, v in self.vehicles.items()
                }
                raise _Abort(f"repositioning timed out after {timeout_s:.0f} s of sim time (distance to start: {far})")

    # ------------------------------------------------------------------ faults
    def _check_faults(self, t: float, in_game: bool = True) -> tuple[str, str, str] | None:
        """(kind, reason, vehicle) of the first fault, or None. Kinds: vehicle_lost, offboard_lost."""
        for name, v in self.vehicles.items():
            if self.fleet is not None and name in self.fleet.processes and not self.fleet.processes[name].alive():
                return "vehicle_lost", f"vehicle lost: {name} (process exited)", name
            if not v.connected:
                return "vehicle_lost", f"vehicle lost: {name} (MAVSDK connection lost)", name
            age_wall = v.telemetry_age_wall_s()
            # sim-time rule, with a wall floor: a process briefly descheduled on a busy machine is not lost
            if age_wall > max(self.options.telemetry_timeout_s / self.options.speed_factor, 0.75):
                age_sim = age_wall * self.options.speed_factor
                return "vehicle_lost", f"vehicle lost: {name} (no telemetry for {age_sim:.1f} s)", name
            if v.flight_mode != "OFFBOARD":
                return "offboard_lost", f"offboard lost: {name} (flight mode {v.flight_mode})", name
        return None

    async def _handle_fault(self, t: float, kind: str, reason: str, name: str) -> None:
        self.faults.append({"t_s": t, "kind": kind, "vehicle": name, "reason": reason})
        for n, a in self.agents.items():
            a.hold(self.vehicles[n].position_ned_m)
        self._event(reason, "error", source=name)
        up = self.referee.end_game(t, reason, None)
        self._apply(up)
        if kind == "vehicle_lost":
            raise _Abort(reason)
        if self._offboard_recoveries >= self.options.max_offboard_recoveries:
            raise _Abort(f"{reason}; no offboard recoveries left")
        self._offboard_recoveries += 1
        await asyncio.sleep(self._wall(0.2))  # let a mode change still in flight (e.g. the watchdog's HOLD) land
        lost = [v for v in self.vehicles.values() if v.flight_mode != "OFFBOARD"]
        try:
            await asyncio.gather(*(v.start_offboard(v.position_ned_m, self.agents[v.name].yaw_rad) for v in lost))
        except VehicleError as exc:
            raise _Abort(f"{reason}; recovery failed: {exc}") from None
        self._event(
            f"{', '.join(v.name for v in lost)}: OFFBOARD recovered "
            f"({self._offboard_recoveries}/{self.options.max_offboard_recoveries})"
        )

    def _end_match_score(self, reason: str) -> None:
        try:
            if not self.referee.score.is_over:
                t = max(self.clock.now(), self.referee.last_t_s)
                if self.referee.phase is RefereePhase.PLAYING:
                    self._apply(self.referee.end_game(t, reason, None))
                self._apply(self.referee.end_match(t, reason))
        except Exception as exc:
            self.scoreboard.message(f"could not close the score: {exc}", "error")

    # ------------------------------------------------------------------ teardown
    async def _cleanup_shielded(self) -> None:
        self._cleanup_task = asyncio.create_task(self._cleanup(), name="cleanup")
        try:
            await self._cleanup_task
        except asyncio.CancelledError:
            self._event("second stop request: landing skipped", "warning")

    async def _cleanup(self) -> None:
        if self._watchdog is not None:  # a stall while landing must not turn LAND into HOLD
            self._watchdog.stop()
        for a in self.agents.values():
            a.hold(a.vehicle.position_ned_m)
        lost = {f["vehicle"] for f in self.faults if f["kind"] == "vehicle_lost"}  # not answering: do not wait on it
        live = [
            v for n, v in self.vehicles.items()
            if n not in lost and v.connected and v.armed
            and (self.fleet is None or n not in self.fleet.processes or self.fleet.processes[n].alive())
        ]  # fmt: skip

        async def land(v: MavsdkVehicle) -> None:
            try:
                await v.land(timeout_s=self.options.land_timeout_s)
                self._event(f"{v.name}: landed and disarmed")
            except VehicleError as exc:
                self._event(f"{v.name}: {exc}", "warning")
                try:
                    await v.disarm()
                except VehicleError:
                    pass

        try:
            await asyncio.gather(*(land(v) for v in live))
        finally:
            for a in self.agents.values():
                await a.stop()

    def _final_close(self) -> None:
        if self._watchdog is not None:
            self._watchdog.stop()
        for a in self.agents.values():
            for t in a._tasks:
                t.cancel()
        for v in self.vehicles.values():
            v.close()
        for rx in self.truth.values():
            rx.close()
        if self.fleet is not None:
            codes = self.fleet.stop()
            self._event(f"vehicle processes stopped: {codes}")
        for w in self.workers.values():
            w.close()
        self._executor.shutdown(wait=False, cancel_futures=True)

    def _vehicle_stats(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for n, a in self.agents.items():
            st = a.stats
            sp = list(a.setpoint_ticker.periods_wall_s)
            cp = list(a.control_ticker.periods_wall_s)
            out[n] = {
                "role": self.roles[n].value,
                "decisions": st.decisions,
                "fallbacks": st.fallbacks,
                "failures": st.failures,
                "late_plans": st.late_plans,
                "solve_ms_p50": _percentile(list(st.solve_times_s), 50) * 1e3,
                "solve_ms_p99": _percentile(list(st.solve_times_s), 99) * 1e3,
                "setpoint_period_ms_p50": _percentile(sp, 50) * 1e3,
                "setpoint_period_ms_p99": _percentile(sp, 99) * 1e3,
                "control_period_ms_p50": _percentile(cp, 50) * 1e3,
                "control_period_ms_p99": _percentile(cp, 99) * 1e3,
                "setpoints_missed": a.setpoint_ticker.missed,
                "control_missed": a.control_ticker.missed,
                "setpoints_sent": self.vehicles[n].setpoints_sent,
            }
        return out

    def _result(self, wall_s: float) -> MatchResult:
        snap = self.referee.score.snapshot()
        winner = snap.get("winner")
        result = MatchResult(
            mission=self.mission.name,
            winner=winner,
            end_reason=self.end_reason,
            aborted=self.aborted,
            scoreboard=snap,
            log_path=self.log_path,
            result_path=self.log_path.with_suffix(".result.json") if self.log_path else None,
            rrd_path=None,
            sim_duration_s=self.clock.now(),
            wall_duration_s=wall_s,
            vehicles=self._vehicle_stats(),
            faults=self.faults,
        )
        data = result.to_json()
        if self.recorder is not None and not self.recorder.closed:
            try:
                self.recorder.close(data)
            except Exception as exc:
                self.scoreboard.message(f"closing the log failed: {exc}", "error")
        if result.result_path is not None:
            result.result_path.write_text(json.dumps(data, indent=2, default=_json_default))
        if self.options.save_rrd and self.log_path is not None:
            result.rrd_path = self._save_rrd(self.log_path)
        self.scoreboard.final(result)
        return result

    def _save_rrd(self, mcap: Path) -> Path | None:
        try:
            from sitl_peg.replay.convert import convert_log

            stats = convert_log(mcap, mcap.with_suffix(".rrd"))
            self.scoreboard.message(f"Rerun recording: {stats.rrd_path}  (open it with: rerun {stats.rrd_path})")
            return Path(stats.rrd_path)
        except Exception as exc:
            self.scoreboard.message(f"--save-rrd failed: {type(exc).__name__}: {exc}", "error")
            return None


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
