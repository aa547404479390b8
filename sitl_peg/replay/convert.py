"""MCAP flight log -> Rerun recording (.rrd) with the built-in blueprint.

Own reading (the salvage reader, so a truncated log converts too) plus column-wise ``send_columns``, rather than
Rerun's McapReader + lenses: every archetype is produced explicitly (no reflected structs, no jq selectors), the
result is easy to verify, and it is fast (numpy columns, one call per entity).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

from sitl_peg.recorder.reader import FlightLog
from sitl_peg.replay import layout as L

APPLICATION_ID = "sitl_peg"


@dataclass(frozen=True)
class ConvertStats:
    rrd_path: Path
    messages: int
    sim_duration_s: float
    t0_s: float  # sim time of the first message
    seconds: float  # wall time of the conversion
    vehicles: tuple[str, ...]
    intact_source: bool


def roles_from_log(log: FlightLog) -> tuple[list[str], list[str]]:
    """(pursuers, evaders): from the distances in ``/game/state`` (pursuer->evader), else by name."""
    pursuers: list[str] = []
    evaders: list[str] = []
    for _, gs in log.messages("/game/state")[:1]:
        for d in gs.distances:
            if d.pursuer not in pursuers:
                pursuers.append(d.pursuer)
            if d.evader and d.evader not in evaders:
                evaders.append(d.evader)
    vehicles = log.vehicles()
    if not pursuers:
        pursuers = [v for v in vehicles if "evader" not in v]
    return sorted(pursuers), [v for v in vehicles if v not in pursuers]


def send_log(log: FlightLog, rec: rr.RecordingStream) -> int:
    """Send everything of ``log`` into ``rec`` in the shared layout; returns the number of messages used."""
    vehicles = log.vehicles()
    pursuers, _ = roles_from_log(log)
    L.log_static(rec, vehicles, pursuers)
    used = 0
    for t, m in log.messages("/game/arena"):
        for ent in m.entities:
            for c in ent.cubes:
                centre = np.array(
                    [c.pose.position.x, c.pose.position.y, c.pose.position.z]
                )
                half = 0.5 * np.array([c.size.x, c.size.y, c.size.z])
                L.send_arena(rec, t, centre - half, centre + half)
                used += 1
    for v in vehicles:
        poses = log.messages(f"/{v}/pose") or log.messages(
            f"/{v}/telemetry/pose"
        )  # truth, else telemetry
        if poses:
            times = np.array([p[0] for p in poses])
            pos = np.array(
                [
                    [m.pose.position.x, m.pose.position.y, m.pose.position.z]
                    for _, m in poses
                ]
            )
            q = np.array(
                [
                    [
                        m.pose.orientation.w,
                        m.pose.orientation.x,
                        m.pose.orientation.y,
                        m.pose.orientation.z,
                    ]
                    for _, m in poses
                ]
            )
            L.send_poses(rec, v, times, pos, q)
            rows, strips = L.trail_strips(times, pos)
            L.send_strips(rec, f"world/trails/{v}", rows, [[s] for s in strips])
            used += len(poses)
        states = log.messages(f"/{v}/state") or log.messages(f"/{v}/telemetry/state")
        if states:
            L.send_scalars(
                rec,
                f"plots/speed/{v}",
                np.array([s[0] for s in states]),
                np.array([m.speed_mps for _, m in states]),
            )
            used += len(states)
        for topic, entity in (
            (f"/{v}/mpc/prediction", f"world/predictions/{v}"),
            (f"/{v}/mpc/opponent_prediction", f"world/predictions/{v}/opponents"),
        ):
            preds = log.messages(topic)
            if preds:
                L.send_strips(rec, entity, np.array([p[0] for p in preds]), [_strips(m) for _, m in preds])
                used += len(preds)
        solver = log.messages(f"/{v}/solver")
        if solver:
            L.send_scalars(
                rec,
                f"plots/solver/{v}",
                np.array([s[0] for s in solver]),
                np.array([m.solve_time_ms for _, m in solver]),
            )
            used += len(solver)
    states = log.messages("/game/state")
    if states:
        distances = {
            p: np.array(
                [
                    next((x.distance_m for x in m.distances if x.pursuer == p), np.nan)
                    for _, m in states
                ]
            )
            for p in pursuers
        }
        score = {
            f: np.array([getattr(m, f) for _, m in states]) for f in L.SCORE_SERIES
        }
        L.send_game(rec, np.array([s[0] for s in states]), distances, score)
        used += len(states)
    _send_markers(log, rec, pursuers)
    events = log.messages("/events")
    L.send_text(
        rec,
        np.array([e[0] for e in events]),
        [m.message for _, m in events],
        [L.TEXT_LEVELS.get(int(m.level), "INFO") for _, m in events],
    )
    used += len(events)
    return used


def _strips(scene_update: object) -> list[np.ndarray]:
    out = []
    for ent in scene_update.entities:  # type: ignore[attr-defined]
        for line in ent.lines:
            out.append(
                np.array(
                    [[p.x, p.y, p.z] for p in line.points], dtype=np.float32
                ).reshape(-1, 3)
            )
    return out


def _position_at(log: FlightLog, v: str, t_s: float) -> np.ndarray | None:
    poses = log.messages(f"/{v}/pose") or log.messages(f"/{v}/telemetry/pose")
    if not poses:
        return None
    times = np.array([p[0] for p in poses])
    i = int(np.clip(np.searchsorted(times, t_s, side="right") - 1, 0, len(poses) - 1))
    p = poses[i][1].pose.position
    return np.array([p.x, p.y, p.z])


def _send_markers(log: FlightLog, rec: rr.RecordingStream, pursuers: list[str]) -> None:
    """Captures (pursuer game-points, at the evader's position) and breaches (at the breaching vehicle)."""
    evaders = [v for v in log.vehicles() if v not in pursuers]
    ct, cp, cl = [], [], []
    for t, ev in log.messages("/game/score_events"):
        if ev.kind == "game_point" and ev.side == "pursuer" and evaders:
            p = _position_at(log, evaders[0], t)
            if p is not None:
                ct.append(t)
                cp.append(p)
                cl.append(f"capture {t:.1f} s")
    L.send_points_accumulated(
        rec, "world/captures", np.array(ct), np.array(cp).reshape(-1, 3), cl
    )
    bt, bp, bl = [], [], []
    for t, b in log.messages("/game/breaches"):
        p = _position_at(log, b.vehicle, t)
        if p is not None:
            bt.append(t)
            bp.append(p)
            bl.append(f"breach {b.vehicle} {b.depth_m:.1f} m")
    L.send_points_accumulated(
        rec, "world/breaches", np.array(bt), np.array(bp).reshape(-1, 3), bl
    )


def convert_log(
    mcap_path: str | Path,
    rrd_path: str | Path | None = None,
    *,
    application_id: str = APPLICATION_ID,
) -> ConvertStats:
    """Convert ``mcap_path`` to ``rrd_path`` (default: next to it, ``.rrd``) with the blueprint embedded."""
    t0 = time.perf_counter()
    src = Path(mcap_path)
    out = Path(rrd_path) if rrd_path is not None else src.with_suffix(".rrd")
    log = FlightLog(src)
    vehicles = log.vehicles()
    rec = rr.RecordingStream(application_id, recording_id=f"{src.stem}")
    rec.save(out, default_blueprint=L.blueprint(vehicles))
    name = log.run_info.get("mission_name")
    rec.send_recording_name(f"{name or 'run'}: {src.name}")
    used = send_log(log, rec)
    rec.flush()
    rec.disconnect()
    msgs = log.scan.messages
    duration = (
        log.t_s(msgs[-1].log_time_ns) - log.t_s(msgs[0].log_time_ns) if msgs else 0.0
    )
    return ConvertStats(
        rrd_path=out,
        messages=used,
        sim_duration_s=duration,
        t0_s=log.t_s(msgs[0].log_time_ns) if msgs else 0.0,
        seconds=time.perf_counter() - t0,
        vehicles=tuple(vehicles),
        intact_source=log.scan.intact,
    )
