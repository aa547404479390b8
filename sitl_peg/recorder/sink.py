"""``McapSink``: a run's events written to its MCAP log through :class:`~sitl_peg.recorder.writer.RunRecorder`.

Truth and telemetry samples, setpoints, decisions (plans, opponent predictions, solver statistics, applied
compute latency), referee state (every update), score events,
breaches and text lines. The result goes in when the run finishes; :meth:`McapSink.close` closes the file
(idempotent), so a run that fails half-way still leaves a readable log.
"""

from __future__ import annotations

import json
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

    def __init__(self, path: Path) -> None:
        self.recorder = RunRecorder(Path(path))
        self.path = self.recorder.path

    @property
    def closed(self) -> bool:
        return self.recorder.closed

    def on_run_started(self, e: RunStarted) -> None:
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
        s = e.state
        self.recorder.vehicle_truth(s.t_s, e.vehicle, s.position_ned_m, s.velocity_ned_mps, s.attitude_q_wxyz, s.body_rates_frd_radps)

    def on_telemetry(self, e: TelemetrySampled) -> None:
        s = e.state
        self.recorder.vehicle_telemetry(s.t_s, e.vehicle, s.position_ned_m, s.velocity_ned_mps, s.attitude_q_wxyz)

    def on_status(self, e: StatusChanged) -> None:
        h = e.health
        self.recorder.vehicle_status(e.t_s, e.vehicle, h.flight_mode, h.armed, h.in_air, h.connected)

    def on_setpoint(self, e: SetpointSent) -> None:
        kind, fields = setpoint_fields(e.command)
        self.recorder.setpoint(e.t_s, e.vehicle, kind, **fields)

    def on_decision(self, e: DecisionMade) -> None:
        self.recorder.guidance(e.t_s, e.vehicle, e.decision, latency_s=e.latency_s, active_from_s=e.active_from_s)

    def on_referee(self, e: RefereeUpdated) -> None:
        up = e.update
        rec = self.recorder
        if up.distances_m:
            rec.game_state(up.t_s, e.snapshot, up.distances_m)
        rec.score_events(up.events)
        for b in up.breaches:
            rec.breach(b.t_s, b.vehicle, b.depth_m, b.action)

    def on_text(self, e: TextLogged) -> None:
        self.recorder.event(e.t_s, e.text, level=e.level, source=e.source)

    def on_schedule_warning(self, e: ScheduleWarning) -> None:
        self.recorder.event(e.t_s, f"OFF SCHEDULE: {e.vehicle}: {e.what}", level="warning", source="schedule")

    def on_run_finished(self, e: RunFinished) -> None:
        self.recorder.close(dict(e.result))

    def close(self) -> None:
        self.recorder.close()
