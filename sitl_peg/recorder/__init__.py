"""Flight logs: one MCAP per run (:class:`RunRecorder`), salvage-capable reading, ``sitl-peg log check|summary``.

Topics (NED geometry in frame ``ned``; ``world -> ned`` static transform for z-up viewers):
``/tf`` foxglove.FrameTransforms, ``/<v>/pose`` foxglove.PoseInFrame (truth), ``/<v>/state`` sitl_peg.VehicleState
(truth), ``/<v>/telemetry/pose`` and ``/<v>/telemetry/state`` (as received through MAVSDK), ``/<v>/setpoint``
sitl_peg.Setpoint, ``/<v>/status`` sitl_peg.VehicleStatus, ``/<v>/mpc/prediction`` and
``/<v>/mpc/opponent_prediction`` foxglove.SceneUpdate LINE_STRIPs, ``/<v>/solver`` sitl_peg.SolverStats,
``/game/arena`` foxglove.SceneUpdate cube, ``/game/state`` sitl_peg.GameState, ``/game/score_events``
sitl_peg.ScoreEvent, ``/game/breaches`` sitl_peg.Breach, ``/events`` foxglove.Log. Metadata ``run_info`` and
``result``; attachments ``mission.toml``, ``airframes/<v>.toml``, ``result.json``.
"""

from sitl_peg.recorder.writer import RecorderError, RunRecorder

__all__ = ["RecorderError", "RunRecorder"]
