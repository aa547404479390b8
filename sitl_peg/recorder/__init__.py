"""Flight logs: one MCAP per run (:class:`RunRecorder`), salvage-capable reading, ``sitl-peg log check|summary``.

Topics (NED geometry in frame ``ned``; ``world -> ned`` static transform for z-up viewers):
``/tf`` foxglove.FrameTransforms, ``/<v>/pose`` foxglove.PoseInFrame (truth), ``/<v>/state`` sitl_peg.VehicleState
(truth), ``/<v>/telemetry/pose`` and ``/<v>/telemetry/state`` (as received through MAVSDK), ``/<v>/setpoint``
sitl_peg.Setpoint, ``/<v>/status`` sitl_peg.VehicleStatus, ``/<v>/mpc/prediction`` and
``/<v>/mpc/opponent_prediction`` foxglove.SceneUpdate LINE_STRIPs, ``/<v>/solver`` sitl_peg.SolverStats,
``/game/arena`` foxglove.SceneUpdate cube, ``/game/state`` sitl_peg.GameState, ``/game/score_events``
sitl_peg.ScoreEvent, ``/game/breaches`` sitl_peg.Breach, ``/events`` foxglove.Log. Metadata ``run_info`` and
``result``; attachments ``mission.toml``, ``airframes/<v>.toml``, ``result.json``.

Export (:mod:`sitl_peg.recorder.export`): :func:`read_tables` gives a log as pandas DataFrames; ``sitl-peg log
export`` writes CSV/Parquet tables or one ULog per vehicle for PX4 tools.
"""

from typing import Any

from sitl_peg.recorder.writer import RecorderError, RunRecorder

__all__ = ["RecorderError", "RunRecorder", "read_table", "read_tables"]


def __getattr__(name: str) -> Any:
    """``read_tables``/``read_table`` (pandas DataFrames of a log) import pandas only when first used."""
    if name in ("read_tables", "read_table"):
        from sitl_peg.recorder.export import tables

        return getattr(tables, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
