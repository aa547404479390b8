"""``RerunLiveView``: the match streamed live to a Rerun viewer, in the replay's layout, batched.

Row-by-row ``rr.log`` costs ~0.8 ms per vehicle-step, too much for a 50 Hz loop; here calls only append
to Python lists (a few µs) and every ``batch_period_s`` of wall time the buffers go out as one ``send_columns``
per entity. The MCAP log stays the durable record: a batch not yet sent is lost on a crash.

Wrapped in :class:`RerunLiveSink` it receives a run's events beside the MCAP log and shows the same text lines
(mode/arming changes, score and breach lines). Method names and arguments are the recorder's; used on its own,
``score_event``/``breach`` only place markers, text goes through ``event``.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import rerun as rr

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance.base import GuidanceDecision
from sitl_peg.orchestrator.sinks import NullSink
from sitl_peg.recorder.writer import LOG_LEVELS, scoreboard_fields
from sitl_peg.replay import layout as L
from sitl_peg.replay.convert import APPLICATION_ID


class RerunLiveView:
    """Live view of one match. ``sink``: ``"spawn"`` (start a local viewer), ``"serve"`` (gRPC server that a
    viewer connects to; :attr:`url`), ``"connect:<url>"`` (an already running viewer), or a ready
    ``rr.RecordingStream`` (e.g. one saving to a file, used by the tests)."""

    def __init__(
        self,
        vehicles: Sequence[str],
        pursuers: Sequence[str],
        *,
        sink: str | rr.RecordingStream = "spawn",
        batch_period_s: float = 1.0,
        application_id: str = APPLICATION_ID,
        spawn_port: int = 9876,
    ) -> None:
        if not vehicles:
            raise ValueError("vehicles must name at least one vehicle")
        unknown = [p for p in pursuers if p not in vehicles]
        if unknown:
            raise ValueError(f"pursuers {unknown} are not in vehicles {list(vehicles)}")
        if not batch_period_s > 0:
            raise ValueError(f"batch_period_s must be > 0, got {batch_period_s}")
        self.vehicles, self.pursuers = list(vehicles), list(pursuers)
        self.evaders = [v for v in self.vehicles if v not in self.pursuers]
        self.batch_period_s = float(batch_period_s)
        self.url: str | None = None
        bp = L.blueprint(self.vehicles)
        if isinstance(sink, rr.RecordingStream):
            self.rec = sink
            self.rec.send_blueprint(bp)
        else:
            self.rec = rr.RecordingStream(application_id)
            if sink == "spawn":
                from sitl_peg.replay.screenshot import rerun_executable

                rr.spawn(
                    port=spawn_port,
                    executable_path=rerun_executable(),
                    default_blueprint=bp,
                    recording=self.rec,
                )
            elif sink == "serve":
                # rerun-sdk 0.47 renamed serve_grpc to serve_relay (the old name warns)
                serve = getattr(self.rec, "serve_relay", None) or self.rec.serve_grpc
                self.url = serve(default_blueprint=bp)
            elif sink.startswith("connect:"):
                self.rec.connect_grpc(sink.split(":", 1)[1], default_blueprint=bp)
            else:
                raise ValueError(
                    f"sink must be 'spawn', 'serve', 'connect:<url>' or a RecordingStream, got {sink!r}"
                )
        L.log_static(self.rec, self.vehicles, self.pursuers)
        self._reset()
        self._trail: dict[str, deque[tuple[float, np.ndarray]]] = {
            v: deque() for v in self.vehicles
        }
        self._next_trail_t = {v: 0.0 for v in self.vehicles}
        self._last_pos: dict[str, np.ndarray] = {}
        self._has_truth: set[str] = set()
        self._captures: list[tuple[np.ndarray, str]] = []
        self._breaches: list[tuple[np.ndarray, str]] = []
        self._last_send = time.monotonic()
        self.closed = False

    def _reset(self) -> None:
        self._poses: dict[str, list[tuple[float, Any, Any]]] = {
            v: [] for v in self.vehicles
        }
        self._speed: dict[str, list[tuple[float, float]]] = {
            v: [] for v in self.vehicles
        }
        self._trails: dict[str, list[tuple[float, np.ndarray]]] = {
            v: [] for v in self.vehicles
        }
        self._pred: dict[str, list[tuple[float, list[np.ndarray]]]] = {
            v: [] for v in self.vehicles
        }
        self._opp: dict[str, list[tuple[float, list[np.ndarray]]]] = {
            v: [] for v in self.vehicles
        }
        self._solver: dict[str, list[tuple[float, float]]] = {
            v: [] for v in self.vehicles
        }
        self._game: list[
            tuple[float, dict[str, float], dict[str, Any]]
        ] = []  # t, distances, score fields
        self._text: list[tuple[float, str, str]] = []
        self._marker_times: dict[str, list[float]] = {
            "world/captures": [],
            "world/breaches": [],
        }

    # ---------------------------------------------------------------- recorder-shaped inputs
    def volume(self, t_s: float, volume: EngagementVolume) -> None:
        L.send_arena(self.rec, t_s, volume.lower, volume.upper)

    def _vehicle(self, vehicle: str) -> str:
        if vehicle not in self._trail:
            raise ValueError(f"vehicle {vehicle!r} is not one of {self.vehicles}")
        return vehicle

    def vehicle_truth(
        self,
        t_s: float,
        vehicle: str,
        position_ned_m: Any,
        velocity_ned_mps: Any,
        attitude_q_wxyz: Any,
        body_rates_radps: Any = None,
    ) -> None:
        self._has_truth.add(self._vehicle(vehicle))
        self._add_pose(t_s, vehicle, position_ned_m, velocity_ned_mps, attitude_q_wxyz)

    def _add_pose(
        self,
        t_s: float,
        vehicle: str,
        position_ned_m: Any,
        velocity_ned_mps: Any,
        attitude_q_wxyz: Any,
    ) -> None:
        p = np.asarray(position_ned_m, dtype=float)
        self._poses[vehicle].append((t_s, p, attitude_q_wxyz))
        self._speed[vehicle].append((t_s, float(np.linalg.norm(velocity_ned_mps))))
        self._last_pos[vehicle] = p
        trail = self._trail[vehicle]
        trail.append((t_s, p))
        while trail and trail[0][0] < t_s - L.TRAIL_S:
            trail.popleft()
        if t_s >= self._next_trail_t[vehicle]:
            self._next_trail_t[vehicle] = t_s + 1.0 / L.TRAIL_HZ
            pts = np.array([q for _, q in trail])
            step = max(1, len(pts) // 60)
            self._trails[vehicle].append((t_s, np.vstack([pts[::step], pts[-1:]])))
        self._maybe_send()

    def vehicle_telemetry(
        self,
        t_s: float,
        vehicle: str,
        position_ned_m: Any,
        velocity_ned_mps: Any,
        attitude_q_wxyz: Any,
    ) -> None:
        """Shown only for vehicles without a truth stream (``--connect`` runs)."""
        if self._vehicle(vehicle) not in self._has_truth:
            self._add_pose(
                t_s, vehicle, position_ned_m, velocity_ned_mps, attitude_q_wxyz
            )

    def guidance(self, t_s: float, vehicle: str, decision: GuidanceDecision) -> None:
        self._vehicle(vehicle)
        self._pred[vehicle].append(
            (t_s, [np.asarray(decision.plan.positions_ned_m, dtype=np.float32)])
        )
        self._opp[vehicle].append(
            (
                t_s,
                [
                    np.asarray(p.positions_ned_m, dtype=np.float32)
                    for p in decision.predicted_opponents
                ],
            )
        )
        self._solver[vehicle].append((t_s, float(decision.stats.solve_time_s) * 1e3))
        self._maybe_send()

    def game_state(
        self, t_s: float, snapshot: Mapping[str, Any], distances_m: Mapping[str, float]
    ) -> None:
        d = {str(k).partition("->")[0]: float(v) for k, v in distances_m.items()}
        self._game.append((t_s, d, scoreboard_fields(snapshot)))
        self._maybe_send()

    def score_event(
        self, t_s: float, kind: Any, side: Any, detail: str, vehicle: str | None = None
    ) -> None:
        kind_s, side_s = getattr(kind, "value", kind), getattr(side, "value", side)
        if (
            kind_s == "game_point"
            and side_s == "pursuer"
            and self.evaders
            and self.evaders[0] in self._last_pos
        ):
            self._captures.append(
                (self._last_pos[self.evaders[0]], f"capture {t_s:.1f} s")
            )
            self._marker_times["world/captures"].append(t_s)

    def breach(self, t_s: float, vehicle: str, depth_m: float, action: str) -> None:
        if vehicle in self._last_pos:
            self._breaches.append(
                (self._last_pos[vehicle], f"breach {vehicle} {depth_m:.1f} m")
            )
            self._marker_times["world/breaches"].append(t_s)

    def event(
        self, t_s: float, text: str, level: str = "info", source: str = "orchestrator"
    ) -> None:
        self._text.append(
            (t_s, str(text), L.TEXT_LEVELS[LOG_LEVELS.get(level, LOG_LEVELS["info"])])
        )
        self._maybe_send()

    # ---------------------------------------------------------------- batching
    def _maybe_send(self) -> None:
        if time.monotonic() - self._last_send >= self.batch_period_s:
            self.flush()

    def flush(self) -> None:
        """Send everything buffered now (one send_columns per entity)."""
        self._last_send = time.monotonic()
        rec = self.rec
        for v in self.vehicles:
            poses = self._poses[v]
            if poses:
                L.send_poses(
                    rec,
                    v,
                    np.array([p[0] for p in poses]),
                    np.array([p[1] for p in poses]),
                    np.array([np.asarray(p[2], dtype=float) for p in poses]),
                )
            sp = self._speed[v]
            L.send_scalars(
                rec,
                f"plots/speed/{v}",
                np.array([s[0] for s in sp]),
                np.array([s[1] for s in sp]),
            )
            tr = self._trails[v]
            L.send_strips(
                rec,
                f"world/trails/{v}",
                np.array([t for t, _ in tr]),
                [[s] for _, s in tr],
            )
            pr = self._pred[v]
            L.send_strips(
                rec,
                f"world/predictions/{v}",
                np.array([t for t, _ in pr]),
                [s for _, s in pr],
            )
            op = self._opp[v]
            L.send_strips(
                rec,
                f"world/predictions/{v}/opponents",
                np.array([t for t, _ in op]),
                [s for _, s in op],
            )
            so = self._solver[v]
            L.send_scalars(
                rec,
                f"plots/solver/{v}",
                np.array([s[0] for s in so]),
                np.array([s[1] for s in so]),
            )
        if self._game:
            t = np.array([g[0] for g in self._game])
            distances = {
                p: np.array([g[1].get(p, np.nan) for g in self._game])
                for p in self.pursuers
            }
            score = {f: np.array([g[2][f] for g in self._game]) for f in L.SCORE_SERIES}
            L.send_game(rec, t, distances, score)
        for entity, markers in (
            ("world/captures", self._captures),
            ("world/breaches", self._breaches),
        ):
            new_times = self._marker_times[entity]
            L.send_points_accumulated(
                rec,
                entity,
                np.array(new_times),
                np.array([m for m, _ in markers]),
                [lab for _, lab in markers],
                n_before=len(markers) - len(new_times),
            )
        if self._text:
            L.send_text(
                rec,
                np.array([x[0] for x in self._text]),
                [x[1] for x in self._text],
                [x[2] for x in self._text],
            )
        self._reset()

    def close(self, result: Mapping[str, Any] | None = None) -> None:
        """Send what is left and detach from the viewer (the viewer keeps showing the match). Idempotent."""
        if self.closed:
            return
        self.flush()
        self.closed = True
        self.rec.flush()
        self.rec.disconnect()


class RerunLiveSink(NullSink):
    """A run's events shown live in a :class:`RerunLiveView` (a run sink; see
    :mod:`sitl_peg.orchestrator.sinks`). Text lines are the log's (:mod:`sitl_peg.recorder.narration`); poses come
    from the simulator truth where there is one, else from telemetry. Closing it (at most ``close_timeout_s``
    of wall time: a final network flush to a viewer that went away must not hold the run) detaches the view."""

    def __init__(self, view: RerunLiveView, close_timeout_s: float = 5.0) -> None:
        from sitl_peg.recorder import narration

        self.view = view
        self._narration = narration
        self._status: dict[str, tuple[str, bool, bool, bool]] = {}
        self._concern: dict[str, str] = {}
        self._close_timeout_s = close_timeout_s
        self._result: Mapping[str, Any] | None = None

    def _line(self, t_s: float, line: Any) -> None:
        if line is not None:
            self.view.event(t_s, line.text, line.level, line.source)

    def on_run_started(self, e: Any) -> None:
        self.view.volume(0.0, e.volume)

    def on_truth(self, e: Any) -> None:
        s = e.state
        self.view.vehicle_truth(s.t_s, e.vehicle, s.position_ned_m, s.velocity_ned_mps, s.attitude_q_wxyz, s.body_rates_frd_radps)

    def on_telemetry(self, e: Any) -> None:
        s = e.state
        self.view.vehicle_telemetry(s.t_s, e.vehicle, s.position_ned_m, s.velocity_ned_mps, s.attitude_q_wxyz)

    def on_status(self, e: Any) -> None:
        h = e.health
        new = (h.flight_mode, bool(h.armed), bool(h.in_air), bool(h.connected))
        self._line(e.t_s, self._narration.status_change(e.vehicle, self._status.get(e.vehicle), new))
        self._status[e.vehicle] = new

    def on_decision(self, e: Any) -> None:
        self.view.guidance(e.t_s, e.vehicle, e.decision)
        st = e.decision.stats
        concern, line = self._narration.guidance_concern_change(e.vehicle, self._concern.get(e.vehicle, ""), st.status, st.fallback)
        self._concern[e.vehicle] = concern
        self._line(e.t_s, line)

    def on_referee(self, e: Any) -> None:
        up = e.update
        if up.distances_m:
            self.view.game_state(up.t_s, e.snapshot, up.distances_m)
        for ev in up.events:
            kind, side = getattr(ev.kind, "value", ev.kind), getattr(ev.side, "value", ev.side)
            self.view.score_event(ev.t_s, kind, side, ev.detail, getattr(ev, "vehicle", None))
            self._line(ev.t_s, self._narration.score_event(kind, side, ev.detail))
        for b in up.breaches:
            self.view.breach(b.t_s, b.vehicle, b.depth_m, b.action)
            self._line(b.t_s, self._narration.breach(b.vehicle, b.depth_m, b.action))

    def on_text(self, e: Any) -> None:
        self.view.event(e.t_s, e.text, e.level, e.source)

    def on_schedule_warning(self, e: Any) -> None:
        self.view.event(e.t_s, f"OFF SCHEDULE: {e.vehicle}: {e.what}", "warning", "schedule")

    def on_run_finished(self, e: Any) -> None:
        self._result = e.result
        self.close()

    def close(self) -> None:
        import threading

        t = threading.Thread(target=self.view.close, args=(self._result,), name="live-view-close", daemon=True)
        t.start()
        t.join(self._close_timeout_s)
