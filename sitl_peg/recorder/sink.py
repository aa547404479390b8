"""``McapSink``: a run's events written to its MCAP log through :class:`~sitl_peg.recorder.writer.RunRecorder`.

Truth and telemetry samples, setpoints, decisions (plans, opponent predictions, solver statistics, applied
compute latency), referee state (every update), score events,
breaches and text lines. The result goes in when the run finishes; :meth:`McapSink.close` closes the file
(idempotent), so a run that fails half-way still leaves a readable log.

Events are queued as they come and written, in the order they came, when the emitter goes idle (it waits for
the guidance workers or the vehicles: serialising ~400 messages per sim second then costs the run no time), when
``max_pending`` are queued, and before the file closes (also at interpreter exit). A SIGKILL loses the queued
events besides the recorder's open chunk: at most ``max_pending``, in a run the events since the last wait (a
tick in SITL lockstep and on the wall clock, a control period on the direct fleet).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sitl_peg.orchestrator.fleet import (
    AccelerationSetpoint,
    AttitudeSetpoint,
    OffboardCommand,
    PositionSetpoint,
    PositionVelocityAccelerationSetpoint,
)
from sitl_peg.orchestrator.sinks import (
    DecisionMade,
    NullSink,
    RefereeUpdated,
    RunFinished,
    RunStarted,
    ScheduleWarning,
    SetpointSent,
    StatusChanged,
    TelemetrySampled,
    TextLogged,
    TruthSampled,
)
from sitl_peg.recorder.writer import RunRecorder
from sitl_peg.rotations import euler_zyx_to_quat


def setpoint_fields(command: OffboardCommand) -> tuple[str, dict[str, Any]]:
    """The recorder's setpoint kind and fields for an offboard command (fields not sent stay NaN)."""
    match command:
        case PositionVelocityAccelerationSetpoint():
            return "position_velocity_acceleration", {
                "position_ned_m": command.position_ned_m,
                "velocity_ned_mps": command.velocity_ned_mps,
                "acceleration_ned_mps2": command.acceleration_ned_mps2,
                "yaw_rad": command.yaw_rad,
            }
        case PositionSetpoint():
            return "position", {"position_ned_m": command.position_ned_m, "yaw_rad": command.yaw_rad}
        case AccelerationSetpoint():
            return "acceleration", {"acceleration_ned_mps2": command.acceleration_ned_mps2}
        case AttitudeSetpoint():
            q = euler_zyx_to_quat(command.roll_rad, command.pitch_rad, command.yaw_rad)
            return "attitude", {"attitude_q_wxyz": q, "thrust_normalised": command.thrust_normalised}
    raise TypeError(f"not an offboard command: {command!r}")


class McapSink(NullSink):
    """Writes every event to ``path`` (see the module docstring); every referee update with distances goes to
    ``/game/state``."""

    #: events queued before they are written whether or not the emitter went idle (about a control period's worth)
    max_pending = 512

    def __init__(self, path: Path) -> None:
        self.recorder = RunRecorder(Path(path))
        self.path = self.recorder.path
        self._pending: list[tuple[Callable[[Any], None], Any]] = []
        self.recorder.before_close = self.idle

    @property
    def closed(self) -> bool:
        return self.recorder.closed

    def _defer(self, write: Callable[[Any], None], e: Any) -> None:
        self._pending.append((write, e))
        if len(self._pending) >= self.max_pending:
            self.idle()

    def idle(self) -> None:
        """Write what is queued, in order."""
        pending, self._pending = self._pending, []
        for write, e in pending:
            write(e)

    def on_run_started(self, e: RunStarted) -> None:
        self.idle()
        self.recorder.write_run_info(
            mission_name=e.mission_name,
            mission_toml=e.mission_toml,
            airframes=dict(e.airframes_toml),
            seed=e.seed,
            speed_factor=e.speed_factor,
            software_versions=e.software_versions,
            command_line=e.command_line,
            scoring_rules=e.scoring_rules,
            extra_info={"fleet": e.fleet, "clock": e.clock, "judge": e.judge, "roles": json.dumps(dict(e.roles))},
        )
        self.recorder.volume(0.0, e.volume)

    def on_truth(self, e: TruthSampled) -> None:
        self._defer(self._truth, e)

    def on_telemetry(self, e: TelemetrySampled) -> None:
        self._defer(self._telemetry, e)

    def on_status(self, e: StatusChanged) -> None:
        self._defer(self._status, e)

    def on_setpoint(self, e: SetpointSent) -> None:
        self._defer(self._setpoint, e)

    def on_decision(self, e: DecisionMade) -> None:
        self._defer(self._decision, e)

    def on_referee(self, e: RefereeUpdated) -> None:
        self._defer(self._referee, e)

    def on_text(self, e: TextLogged) -> None:
        self._defer(self._text, e)

    def on_schedule_warning(self, e: ScheduleWarning) -> None:
        self._defer(self._schedule_warning, e)

    def on_run_finished(self, e: RunFinished) -> None:
        self.recorder.close(dict(e.result))  # writes what is queued first (before_close)

    def close(self) -> None:
        self.recorder.close()

    # ------------------------------------------------------------------ the writes
    def _truth(self, e: TruthSampled) -> None:
        s = e.state
        self.recorder.vehicle_truth(s.t_s, e.vehicle, s.position_ned_m, s.velocity_ned_mps, s.attitude_q_wxyz, s.body_rates_frd_radps)

    def _telemetry(self, e: TelemetrySampled) -> None:
        s = e.state
        self.recorder.vehicle_telemetry(s.t_s, e.vehicle, s.position_ned_m, s.velocity_ned_mps, s.attitude_q_wxyz)

    def _status(self, e: StatusChanged) -> None:
        h = e.health
        self.recorder.vehicle_status(e.t_s, e.vehicle, h.flight_mode, h.armed, h.in_air, h.connected)

    def _setpoint(self, e: SetpointSent) -> None:
        kind, fields = setpoint_fields(e.command)
        self.recorder.setpoint(e.t_s, e.vehicle, kind, **fields)

    def _decision(self, e: DecisionMade) -> None:
        self.recorder.guidance(e.t_s, e.vehicle, e.decision, latency_s=e.latency_s, active_from_s=e.active_from_s)

    def _referee(self, e: RefereeUpdated) -> None:
        up = e.update
        rec = self.recorder
        if up.distances_m:
            rec.game_state(up.t_s, e.snapshot, up.distances_m)
        rec.score_events(up.events)
        for b in up.breaches:
            rec.breach(b.t_s, b.vehicle, b.depth_m, b.action)

    def _text(self, e: TextLogged) -> None:
        self.recorder.event(e.t_s, e.text, level=e.level, source=e.source)

    def _schedule_warning(self, e: ScheduleWarning) -> None:
        self.recorder.event(e.t_s, f"OFF SCHEDULE: {e.vehicle}: {e.what}", level="warning", source="schedule")
