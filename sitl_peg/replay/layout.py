"""The Rerun entity layout and blueprint, shared by the offline converter and the live view.

Entities (timeline ``sim_time``, a duration in sim seconds; 3-D in NED with ``world`` marked FRD = x north,
y east, z down):

* ``world/arena`` Boxes3D (the engagement volume, wireframe)
* ``world/vehicles/<v>`` Transform3D (truth pose) with a static body box + label under ``.../body``
* ``world/trails/<v>`` LineStrips3D (last :data:`TRAIL_S` seconds of truth, updated at :data:`TRAIL_HZ`)
* ``world/predictions/<v>`` LineStrips3D (the plan of the latest replanning step)
* ``world/predictions/<v>/opponents`` LineStrips3D (the opponents as that vehicle predicted them)
* ``world/captures`` / ``world/breaches`` Points3D (where every pursuer game-point / breach happened so far)
* ``plots/distance/<pursuer>``, ``plots/points/<side>``, ``plots/score/<series>``, ``plots/solver/<v>``, ``plots/speed/<v>`` Scalars
* ``events`` TextLog
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

TIMELINE = "sim_time"
TRAIL_S = 6.0
TRAIL_HZ = 5.0
BODY_HALF_SIZE_M = (0.35, 0.35, 0.08)

_PURSUER_COLORS = [(30, 144, 255), (0, 200, 120), (160, 90, 255), (0, 200, 220)]
_EVADER_COLOR = (255, 80, 40)
TEXT_LEVELS = {
    0: "TRACE",
    1: "DEBUG",
    2: "INFO",
    3: "WARN",
    4: "ERROR",
    5: "CRITICAL",
}  # foxglove.Log.Level


def vehicle_color(name: str, pursuers: Sequence[str]) -> tuple[int, int, int]:
    if name in pursuers:
        return _PURSUER_COLORS[list(pursuers).index(name) % len(_PURSUER_COLORS)]
    return _EVADER_COLOR


def times(t_s: np.ndarray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn(TIMELINE, duration=np.asarray(t_s, dtype=float))]


def blueprint(vehicles: Sequence[str]) -> rrb.Blueprint:
    """3-D NED scene on the left; distances, score, solver time and the event log on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="Engagement volume (NED)", origin="world"),
            rrb.Vertical(
                rrb.TimeSeriesView(
                    name="Pursuer-evader distance [m]", origin="plots/distance"
                ),
                rrb.TimeSeriesView(
                    name="Time-points in the current game", origin="plots/points"
                ),
                rrb.TimeSeriesView(
                    name="Games in set / sets won", origin="plots/score"
                ),
                rrb.TimeSeriesView(name="Solve time [ms]", origin="plots/solver"),
                rrb.TextLogView(name="Events", origin="events"),
                row_shares=[2, 1, 1, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=True,
    )


def log_static(
    rec: rr.RecordingStream, vehicles: Sequence[str], pursuers: Sequence[str]
) -> None:
    """Frame convention and per-vehicle bodies (static: they do not change during a run)."""
    rec.log("world", rr.ViewCoordinates.FRD, static=True)
    for v in vehicles:
        c = vehicle_color(v, pursuers)
        rec.log(
            f"world/vehicles/{v}/body",
            rr.Boxes3D(
                half_sizes=[BODY_HALF_SIZE_M], colors=[c], labels=[v], fill_mode="solid"
            ),
            static=True,
        )
        rec.log(
            f"world/vehicles/{v}/body/heading",
            rr.Arrows3D(vectors=[[0.8, 0.0, 0.0]], colors=[c]),
            static=True,
        )
        rec.log(
            f"world/trails/{v}",
            rr.LineStrips3D.from_fields(colors=[c], radii=[0.03]),
            static=True,
        )
        rec.log(
            f"world/predictions/{v}",
            rr.LineStrips3D.from_fields(colors=[c], radii=[0.05]),
            static=True,
        )
        rec.log(
            f"world/predictions/{v}/opponents",
            rr.LineStrips3D.from_fields(
                colors=[(c[0], c[1], c[2], 110)], radii=[0.025]
            ),
            static=True,
        )
        rec.log(
            f"plots/solver/{v}",
            rr.SeriesLines.from_fields(colors=[c], names=[v]),
            static=True,
        )
        rec.log(
            f"plots/speed/{v}",
            rr.SeriesLines.from_fields(colors=[c], names=[v]),
            static=True,
        )
        if v in pursuers:
            rec.log(
                f"plots/distance/{v}",
                rr.SeriesLines.from_fields(colors=[c], names=[v]),
                static=True,
            )
    for side, c in (("pursuer", _PURSUER_COLORS[0]), ("evader", _EVADER_COLOR)):
        rec.log(
            f"plots/points/{side}",
            rr.SeriesLines.from_fields(colors=[c], names=[side]),
            static=True,
        )
        rec.log(
            f"plots/score/{side}_games",
            rr.SeriesLines.from_fields(colors=[c], names=[f"{side} games"]),
            static=True,
        )
        rec.log(
            f"plots/score/{side}_sets",
            rr.SeriesLines.from_fields(
                colors=[c], names=[f"{side} sets"], widths=[3.0]
            ),
            static=True,
        )
    rec.log(
        "world/captures",
        rr.Points3D.from_fields(colors=[(255, 215, 0)], radii=[0.25]),
        static=True,
    )
    rec.log(
        "world/breaches",
        rr.Points3D.from_fields(colors=[(255, 0, 0)], radii=[0.3]),
        static=True,
    )


def send_arena(
    rec: rr.RecordingStream, t_s: float, lower: np.ndarray, upper: np.ndarray
) -> None:
    rec.set_time(TIMELINE, duration=float(t_s))
    rec.log(
        "world/arena",
        rr.Boxes3D(
            centers=[0.5 * (lower + upper)],
            half_sizes=[0.5 * (upper - lower)],
            colors=[(180, 180, 180)],
            labels=["engagement volume"],
            radii=[0.02],
        ),
    )


def send_poses(
    rec: rr.RecordingStream,
    v: str,
    t_s: np.ndarray,
    pos_ned_m: np.ndarray,
    q_wxyz: np.ndarray,
) -> None:
    if len(t_s) == 0:
        return
    quat_xyzw = np.asarray(q_wxyz, dtype=float)[:, [1, 2, 3, 0]]
    rec.send_columns(
        f"world/vehicles/{v}",
        times(t_s),
        rr.Transform3D.columns(translation=pos_ned_m, quaternion=quat_xyzw),
    )


def trail_strips(
    t_s: np.ndarray, pos_ned_m: np.ndarray, t_end_s: float | None = None
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Trail rows at :data:`TRAIL_HZ`: for each row time, the truth positions of the last :data:`TRAIL_S`."""
    if len(t_s) < 2:
        return np.zeros(0), []
    t_last = float(t_s[-1] if t_end_s is None else t_end_s)
    rows = np.arange(float(t_s[0]) + 1.0 / TRAIL_HZ, t_last + 1e-9, 1.0 / TRAIL_HZ)
    strips = []
    for tr in rows:
        lo, hi = (
            np.searchsorted(t_s, tr - TRAIL_S),
            np.searchsorted(t_s, tr, side="right"),
        )
        seg = pos_ned_m[lo:hi]
        step = max(1, len(seg) // 60)  # ~60 vertices per trail is plenty to draw
        strips.append(
            np.vstack([seg[::step], seg[-1:]]) if len(seg) else pos_ned_m[lo : lo + 1]
        )
    return rows, strips


def send_strips(
    rec: rr.RecordingStream,
    entity: str,
    t_s: np.ndarray,
    strips_per_row: Sequence[Sequence[np.ndarray]],
) -> None:
    """One row per time; each row holds any number of strips (0 clears the entity at that time)."""
    if len(t_s) == 0:
        return
    flat = [s for row in strips_per_row for s in row]
    lengths = [len(row) for row in strips_per_row]
    rec.send_columns(
        entity,
        times(t_s),
        rr.LineStrips3D.columns(strips=flat).partition(lengths=lengths),
    )


def send_points_accumulated(
    rec: rr.RecordingStream,
    entity: str,
    t_s: np.ndarray,
    points: np.ndarray,
    labels: Sequence[str],
    n_before: int = 0,
) -> None:
    """Markers that stay once they happened: ``points``/``labels`` hold every marker so far, the last
    ``len(t_s)`` of them new (at ``t_s``); row i shows markers ``0 .. n_before + i``."""
    n = len(t_s)
    if n == 0:
        return
    if len(points) != n_before + n or len(labels) != n_before + n:
        raise ValueError(
            f"{entity}: expected {n_before + n} markers, got {len(points)} points, {len(labels)} labels"
        )
    idx = np.concatenate([np.arange(n_before + i + 1) for i in range(n)])
    rec.send_columns(
        entity,
        times(t_s),
        rr.Points3D.columns(
            positions=np.asarray(points, dtype=float).reshape(-1, 3)[idx],
            labels=[labels[i] for i in idx],
        ).partition(lengths=[n_before + i + 1 for i in range(n)]),
    )


# GameState field (== writer.scoreboard_fields key) -> the plot entity that shows it
SCORE_SERIES = {
    "pursuer_time_points": "plots/points/pursuer",
    "evader_time_points": "plots/points/evader",
    "pursuer_game_points": "plots/score/pursuer_games",
    "evader_game_points": "plots/score/evader_games",
    "pursuer_sets": "plots/score/pursuer_sets",
    "evader_sets": "plots/score/evader_sets",
}


def send_game(
    rec: rr.RecordingStream,
    t_s: np.ndarray,
    distances_m: Mapping[str, np.ndarray],
    score: Mapping[str, np.ndarray],
) -> None:
    """Distance per pursuer and the score series (keys of :data:`SCORE_SERIES`), one value per time."""
    for pursuer, d in distances_m.items():
        send_scalars(rec, f"plots/distance/{pursuer}", t_s, d)
    for field, entity in SCORE_SERIES.items():
        send_scalars(rec, entity, t_s, score[field])


def send_scalars(
    rec: rr.RecordingStream, entity: str, t_s: np.ndarray, values: np.ndarray
) -> None:
    if len(t_s) == 0:
        return
    rec.send_columns(
        entity, times(t_s), rr.Scalars.columns(scalars=np.asarray(values, dtype=float))
    )


def send_text(
    rec: rr.RecordingStream,
    t_s: np.ndarray,
    texts: Sequence[str],
    levels: Sequence[str],
) -> None:
    if len(t_s) == 0:
        return
    rec.send_columns(
        "events", times(t_s), rr.TextLog.columns(text=list(texts), level=list(levels))
    )
