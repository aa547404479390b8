"""``RunRecorder``: one MCAP file per run, protobuf only, written in-process from the orchestrator's loop.

Design:

* Foxglove schemas where one exists (``/tf`` FrameTransforms, poses, SceneUpdate lines/cubes, Log), the
  project's own ``sitl_peg.*`` messages (:mod:`sitl_peg.recorder.schemas`) for the rest, so Rerun and Foxglove
  decode the raw file natively as far as they can.
* ``log_time`` = ``wall_epoch_ns`` + sim time: sane dates in both tools, and sim time is recoverable exactly
  (``log_time - wall_epoch_ns``; the epoch is stored in the ``run_info`` metadata).
* Chunked (256 KiB) + zstd, and a chunk is also closed when it is older than ``max_chunk_age_s`` of wall time, so
  a SIGKILL loses at most about a second. The file is written unbuffered at the Python level (chunks go straight
  to the OS), so nothing beyond the open chunk sits in a process buffer.
* Serialisation runs inline on the caller's thread. A writer thread would not lower the CPU cost (protobuf
  building holds the GIL) and would add up to one GIL switch interval (5 ms) of latency to the control loop when
  the thread has a backlog; inline costs are measured by ``sitl-peg bench log``. The one spike is compressing a
  closed chunk (~1.5 ms per 256 KiB with zstd, about once a second).

Geometry is in the ``ned`` frame (x north, y east, z down); a static ``world -> ned`` transform on ``/tf`` rotates
it into Foxglove's z-up ``world`` frame so the raw file looks right there too.
"""

from __future__ import annotations

import atexit
import json
import math
import os
import re
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance.base import GuidanceDecision, Plan
from sitl_peg.recorder import narration
from sitl_peg.recorder import schemas as S
from sitl_peg.rotations import quat_to_euler_zyx

PROFILE = "sitl-peg"
NED_FRAME = "ned"
WORLD_FRAME = "world"
# Rotation taking NED coordinates to Foxglove's ENU/z-up world: x_enu = y_ned, y_enu = x_ned, z_enu = -z_ned.
NED_TO_WORLD_Q_WXYZ = (0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0)

LOG_LEVELS = {
    "debug": Log.DEBUG,
    "info": Log.INFO,
    "warning": Log.WARNING,
    "error": Log.ERROR,
    "fatal": Log.FATAL,
}
_NAME_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
_RESERVED_NAMES = frozenset({"game", "events", "tf"})

# Colours (r, g, b, a) used by the raw file's SceneUpdates; the Rerun layout has its own palette.
_PREDICTION_RGBA = (0.1, 0.6, 1.0, 1.0)
_OPPONENT_RGBA = (1.0, 0.4, 0.1, 0.8)
_ARENA_RGBA = (0.6, 0.6, 0.6, 0.15)


class RecorderError(ValueError):
    """Bad input to the recorder (the message names the parameter)."""


class _UnbufferedFile:
    """A file object with no Python-level buffer: every write goes to the OS at once.

    The MCAP writer only writes whole records (a closed chunk, its indexes, metadata), so this costs a few
    syscalls per chunk and means a killed process loses only the chunk still being built.
    """

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def _vec3(name: str, value: Any) -> tuple[float, float, float]:
    try:
        x, y, z = value
        return float(x), float(y), float(z)
    except (TypeError, ValueError):
        raise RecorderError(f"{name} must be three numbers, got {value!r}") from None


def _quat(name: str, value: Any) -> tuple[float, float, float, float]:
    try:
        w, x, y, z = value
        return float(w), float(x), float(y), float(z)
    except (TypeError, ValueError):
        raise RecorderError(
            f"{name} must be four numbers (w, x, y, z), got {value!r}"
        ) from None


def _rgba(c: tuple[float, float, float, float]) -> Color:
    return Color(r=c[0], g=c[1], b=c[2], a=c[3])


def _pose(p: tuple[float, float, float], q: tuple[float, float, float, float]) -> Pose:
    return Pose(
        position=Vector3(x=p[0], y=p[1], z=p[2]),
        orientation=Quaternion(x=q[1], y=q[2], z=q[3], w=q[0]),
    )


_LIVE: weakref.WeakSet[RunRecorder] = weakref.WeakSet()


def _nothing() -> None:
    pass


@atexit.register
def _close_all_at_exit() -> None:
    for rec in list(_LIVE):
        rec.close()


class RunRecorder:
    """Records one run to ``path`` (MCAP). Context manager; :meth:`close` is idempotent and also runs at exit.

    Vectors are NED metres / m/s / rad/s; quaternions (w, x, y, z) body->NED; ``t_s`` is sim time in seconds.
    Every method raises :class:`RecorderError` (a ``ValueError``) naming the bad parameter.

    Text lines for ``/events`` derived from status changes, score events, breaches and guidance concerns come from
    :mod:`sitl_peg.recorder.narration` (the live view says the same).
    """

    def __init__(
        self,
        path: Path,
        *,
        wall_epoch_ns: int | None = None,
        chunk_size_bytes: int = 256 * 1024,
        max_chunk_age_s: float = 1.0,
    ) -> None:
        if chunk_size_bytes < 1024:
            raise RecorderError(
                f"chunk_size_bytes must be >= 1024, got {chunk_size_bytes}"
            )
        if not (max_chunk_age_s > 0):
            raise RecorderError(f"max_chunk_age_s must be > 0, got {max_chunk_age_s}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.wall_epoch_ns = int(
            time.time_ns() if wall_epoch_ns is None else wall_epoch_ns
        )
        if self.wall_epoch_ns < 0:
            raise RecorderError(f"wall_epoch_ns must be >= 0, got {wall_epoch_ns}")
        self._max_chunk_age_s = float(max_chunk_age_s)
        self._file = _UnbufferedFile(self.path)
        self._mcap = McapWriter(
            self._file,  # type: ignore[arg-type]  # a file object without Python-level buffering (see _UnbufferedFile)
            chunk_size=chunk_size_bytes,
            compression=CompressionType.ZSTD,
        )
        self._mcap.start(profile=PROFILE, library="sitl-peg recorder")
        self._lock = threading.RLock()
        self._channels: dict[str, int] = {}
        self._sequences: dict[int, int] = {}  # channel id -> sequence of its last message (first is 1)
        self._schemas: dict[str, int] = {}
        self._names: set[str] = set()
        self._last_status: dict[str, tuple[str, bool, bool, bool]] = {}
        self._last_fallback: dict[str, str] = {}
        self._chunk_opened_at = time.monotonic()
        self._last_t_s = 0.0
        self.closed = False
        self.message_count = 0
        #: called first by :meth:`close` (also at exit): a writer that queues messages writes them then
        self.before_close: Callable[[], None] = _nothing
        _LIVE.add(self)
        # Static frames: world (Foxglove z-up) -> ned.
        self._write(
            "/tf",
            FrameTransforms(
                transforms=[
                    FrameTransform(
                        timestamp=self._stamp(0.0),
                        parent_frame_id=WORLD_FRAME,
                        child_frame_id=NED_FRAME,
                        translation=Vector3(x=0.0, y=0.0, z=0.0),
                        rotation=Quaternion(
                            x=NED_TO_WORLD_Q_WXYZ[1],
                            y=NED_TO_WORLD_Q_WXYZ[2],
                            z=NED_TO_WORLD_Q_WXYZ[3],
                            w=NED_TO_WORLD_Q_WXYZ[0],
                        ),
                    )
                ]
            ),
            0.0,
        )

    # ------------------------------------------------------------------ plumbing
    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is not None and not self.closed:
            reason = (
                "interrupted"
                if exc_type is KeyboardInterrupt
                else f"{exc_type.__name__}: {exc}"
            )
            try:
                self.event(
                    self._last_t_s,
                    f"run ended abnormally: {reason}",
                    level="error",
                    source="recorder",
                )
            except Exception:  # noqa: BLE001  (never mask the exception that ended the run)
                pass
        self.close()

    def _log_time_ns(self, t_s: float) -> int:
        try:
            t = float(t_s)
        except (TypeError, ValueError):
            raise RecorderError(
                f"t_s must be a number of sim seconds, got {t_s!r}"
            ) from None
        if not math.isfinite(t):
            raise RecorderError(f"t_s must be finite, got {t_s!r}")
        ns = self.wall_epoch_ns + round(t * 1e9)
        if ns < 0:
            raise RecorderError(f"t_s={t} is before the epoch")
        return ns

    def _stamp(self, t_s: float) -> Timestamp:
        ns = self._log_time_ns(t_s)
        return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)

    def _vehicle(self, vehicle: str) -> str:
        if isinstance(vehicle, str) and vehicle in self._names:
            return vehicle
        if not isinstance(vehicle, str) or not _NAME_RE.match(vehicle):
            raise RecorderError(
                f"vehicle must be a name of 1-64 letters, digits, '_' or '-', got {vehicle!r}"
            )
        if vehicle in _RESERVED_NAMES:
            raise RecorderError(
                f"vehicle name {vehicle!r} is reserved for the log's own topics {sorted(_RESERVED_NAMES)}"
            )
        self._names.add(vehicle)
        return vehicle

    def _channel(self, topic: str, message: Any) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        cls = type(message)
        name = cls.DESCRIPTOR.full_name
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._mcap.register_schema(
                name=name,
                encoding="protobuf",
                data=build_file_descriptor_set(cls).SerializeToString(),
            )
            self._schemas[name] = sid
        cid = self._mcap.register_channel(
            topic=topic, message_encoding="protobuf", schema_id=sid
        )
        self._channels[topic] = cid
        return cid

    def _write(
        self, topic: str, message: Any, t_s: float, log_time_ns: int | None = None
    ) -> None:
        ns = self._log_time_ns(t_s) if log_time_ns is None else log_time_ns
        data = message.SerializeToString()
        with self._lock:
            if self.closed:
                raise RecorderError(
                    f"recorder for {self.path} is closed; cannot write {topic}"
                )
            cid = self._channel(topic, message)
            seq = self._sequences.get(cid, 0) + 1
            self._sequences[cid] = seq
            self._mcap.add_message(
                channel_id=cid, log_time=ns, data=data, publish_time=ns, sequence=seq
            )
            self.message_count += 1
            self._last_t_s = float(t_s)
            now = time.monotonic()
            if now - self._chunk_opened_at > self._max_chunk_age_s:
                self._mcap.flush()  # closes the open chunk: bounds what a SIGKILL can lose
                self._chunk_opened_at = now

    # ------------------------------------------------------------------ run info
    def write_run_info(
        self,
        *,
        mission_name: str,
        mission_toml: str,
        airframes: Mapping[str, str],
        seed: int,
        speed_factor: float,
        software_versions: Mapping[str, str],
        command_line: Sequence[str],
        scoring_rules: Any = None,
        extra_info: Mapping[str, str] | None = None,
    ) -> None:
        """Everything needed to reproduce the run from the log alone: metadata ``run_info`` plus attachments
        ``mission.toml`` and ``airframes/<vehicle>.toml`` (``airframes`` maps vehicle name -> airframe TOML text).

        ``scoring_rules`` (a :class:`~sitl_peg.game.ScoringRules` or its ``to_dict()``) lets
        :func:`~sitl_peg.recorder.summary.reconstruct_scoreboard` fold the score events without re-parsing the
        mission. ``extra_info`` adds string entries (how the run was flown: fleet, clock, judge, ...)."""
        if not isinstance(mission_toml, str):
            raise RecorderError("mission_toml must be the mission file's text")
        for k, v in airframes.items():
            self._vehicle(k)
            if not isinstance(v, str):
                raise RecorderError(
                    f"airframes[{k!r}] must be the airframe TOML text, got {type(v).__name__}"
                )
        info = {
            "mission_name": str(mission_name),
            "seed": str(int(seed)),
            "speed_factor": repr(float(speed_factor)),
            "wall_epoch_ns": str(self.wall_epoch_ns),
            "vehicles": json.dumps(sorted(airframes)),
            "software_versions": json.dumps(dict(software_versions), sort_keys=True),
            "command_line": json.dumps(list(command_line)),
            "mission_toml": mission_toml,
        }
        for key, value in (extra_info or {}).items():
            if key in info or not isinstance(value, str):
                raise RecorderError(f"extra_info[{key!r}] must be a new key with a string value, got {value!r}")
            info[key] = value
        if scoring_rules is not None:
            rules = (
                scoring_rules.to_dict()
                if hasattr(scoring_rules, "to_dict")
                else dict(scoring_rules)
            )
            info["scoring_rules"] = json.dumps(
                rules, sort_keys=True, default=_json_default
            )
        ns = self.wall_epoch_ns
        with self._lock:
            if self.closed:
                raise RecorderError(f"recorder for {self.path} is closed")
            self._mcap.add_metadata("run_info", info)
            self._mcap.add_attachment(
                ns, ns, "mission.toml", "application/toml", mission_toml.encode()
            )
            for vehicle, text in airframes.items():
                self._mcap.add_attachment(
                    ns,
                    ns,
                    f"airframes/{vehicle}.toml",
                    "application/toml",
                    text.encode(),
                )

    # ------------------------------------------------------------------ geometry
    def volume(self, t_s: float, volume: EngagementVolume) -> None:
        """The engagement volume as a translucent cube on ``/game/arena`` (write at start and on change)."""
        if not isinstance(volume, EngagementVolume):
            raise RecorderError(
                f"volume must be an EngagementVolume, got {type(volume).__name__}"
            )
        c, s = volume.centre_ned_m, volume.size_m
        cube = CubePrimitive(
            pose=_pose((float(c[0]), float(c[1]), float(c[2])), (1.0, 0.0, 0.0, 0.0)),
            size=Vector3(x=float(s[0]), y=float(s[1]), z=float(s[2])),
            color=_rgba(_ARENA_RGBA),
        )
        entity = SceneEntity(
            timestamp=self._stamp(t_s),
            frame_id=NED_FRAME,
            id="arena",
            cubes=[cube],
            metadata=[],
        )
        self._write("/game/arena", SceneUpdate(entities=[entity]), t_s)

    def vehicle_truth(
        self,
        t_s: float,
        vehicle: str,
        position_ned_m: Any,
        velocity_ned_mps: Any,
        attitude_q_wxyz: Any,
        body_rates_radps: Any,
    ) -> None:
        """Simulator truth: ``/tf`` (ned -> vehicle), ``/<v>/pose`` PoseInFrame and ``/<v>/state``."""
        v = self._vehicle(vehicle)
        p = _vec3("position_ned_m", position_ned_m)
        vel = _vec3("velocity_ned_mps", velocity_ned_mps)
        q = _quat("attitude_q_wxyz", attitude_q_wxyz)
        w = _vec3("body_rates_radps", body_rates_radps)
        ns = self._log_time_ns(t_s)
        stamp = Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)
        tf = FrameTransform(
            timestamp=stamp,
            parent_frame_id=NED_FRAME,
            child_frame_id=v,
            translation=Vector3(x=p[0], y=p[1], z=p[2]),
            rotation=Quaternion(x=q[1], y=q[2], z=q[3], w=q[0]),
        )
        self._write("/tf", FrameTransforms(transforms=[tf]), t_s, ns)
        self._write(
            f"/{v}/pose",
            PoseInFrame(timestamp=stamp, frame_id=NED_FRAME, pose=_pose(p, q)),
            t_s,
            ns,
        )
        self._write(f"/{v}/state", self._state(v, p, vel, q, w, "truth"), t_s, ns)

    def vehicle_telemetry(
        self,
        t_s: float,
        vehicle: str,
        position_ned_m: Any,
        velocity_ned_mps: Any,
        attitude_q_wxyz: Any,
    ) -> None:
        """State as received through MAVSDK: ``/<v>/telemetry/pose`` and ``/<v>/telemetry/state``."""
        v = self._vehicle(vehicle)
        p = _vec3("position_ned_m", position_ned_m)
        vel = _vec3("velocity_ned_mps", velocity_ned_mps)
        q = _quat("attitude_q_wxyz", attitude_q_wxyz)
        ns = self._log_time_ns(t_s)
        stamp = Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)
        self._write(
            f"/{v}/telemetry/pose",
            PoseInFrame(timestamp=stamp, frame_id=NED_FRAME, pose=_pose(p, q)),
            t_s,
            ns,
        )
        nan3 = (math.nan, math.nan, math.nan)
        self._write(
            f"/{v}/telemetry/state",
            self._state(v, p, vel, q, nan3, "telemetry"),
            t_s,
            ns,
        )

    @staticmethod
    def _state(v: str, p: tuple, vel: tuple, q: tuple, w: tuple, source: str) -> Any:
        roll, pitch, yaw = quat_to_euler_zyx(q)
        return S.VehicleState(
            vehicle=v,
            north_m=p[0],
            east_m=p[1],
            down_m=p[2],
            vn_mps=vel[0],
            ve_mps=vel[1],
            vd_mps=vel[2],
            speed_mps=math.sqrt(vel[0] * vel[0] + vel[1] * vel[1] + vel[2] * vel[2]),
            roll_rate_radps=w[0],
            pitch_rate_radps=w[1],
            yaw_rate_radps=w[2],
            roll_rad=roll,
            pitch_rad=pitch,
            yaw_rad=yaw,
            source=source,
        )

    # ------------------------------------------------------------------ autopilot edge
    def vehicle_status(
        self,
        t_s: float,
        vehicle: str,
        flight_mode: str,
        armed: bool,
        in_air: bool,
        connected: bool,
    ) -> None:
        """``/<v>/status``, written only when something changed; arming/mode/connection changes also go to
        ``/events``. Safe to call at any rate."""
        v = self._vehicle(vehicle)
        if not isinstance(flight_mode, str):
            raise RecorderError(f"flight_mode must be a string, got {flight_mode!r}")
        new = (flight_mode, bool(armed), bool(in_air), bool(connected))
        old = self._last_status.get(v)
        if old == new:
            return
        self._last_status[v] = new
        self._write(
            f"/{v}/status",
            S.VehicleStatus(
                vehicle=v,
                flight_mode=new[0],
                armed=new[1],
                in_air=new[2],
                connected=new[3],
            ),
            t_s,
        )
        line = narration.status_change(v, old, new)
        if line is not None:
            self.event(t_s, line.text, level=line.level, source=line.source)

    def setpoint(
        self,
        t_s: float,
        vehicle: str,
        kind: str,
        position_ned_m: Any = None,
        velocity_ned_mps: Any = None,
        acceleration_ned_mps2: Any = None,
        yaw_rad: float | None = None,
        attitude_q_wxyz: Any = None,
        thrust_normalised: float | None = None,
    ) -> None:
        """``/<v>/setpoint``: what was sent through offboard; fields not sent are NaN (PX4 semantics)."""
        v = self._vehicle(vehicle)
        if not isinstance(kind, str) or not kind:
            raise RecorderError(f"kind must name the setpoint type, got {kind!r}")
        nan3 = (math.nan, math.nan, math.nan)
        p = nan3 if position_ned_m is None else _vec3("position_ned_m", position_ned_m)
        vel = (
            nan3
            if velocity_ned_mps is None
            else _vec3("velocity_ned_mps", velocity_ned_mps)
        )
        a = (
            nan3
            if acceleration_ned_mps2 is None
            else _vec3("acceleration_ned_mps2", acceleration_ned_mps2)
        )
        q = (
            (math.nan,) * 4
            if attitude_q_wxyz is None
            else _quat("attitude_q_wxyz", attitude_q_wxyz)
        )
        try:
            yaw = math.nan if yaw_rad is None else float(yaw_rad)
            thrust = math.nan if thrust_normalised is None else float(thrust_normalised)
        except (TypeError, ValueError):
            raise RecorderError(
                f"yaw_rad and thrust_normalised must be numbers, got {yaw_rad!r}, {thrust_normalised!r}"
            ) from None
        msg = S.Setpoint(
            vehicle=v,
            kind=kind,
            position_north_m=p[0],
            position_east_m=p[1],
            position_down_m=p[2],
            velocity_north_mps=vel[0],
            velocity_east_mps=vel[1],
            velocity_down_mps=vel[2],
            acceleration_north_mps2=a[0],
            acceleration_east_mps2=a[1],
            acceleration_down_mps2=a[2],
            yaw_rad=yaw,
            q_w=q[0],
            q_x=q[1],
            q_y=q[2],
            q_z=q[3],
            thrust_normalised=thrust,
        )
        self._write(f"/{v}/setpoint", msg, t_s)

    # ------------------------------------------------------------------ guidance
    @staticmethod
    def _line(plan: Plan, rgba: tuple[float, float, float, float]) -> LinePrimitive:
        pts = np.asarray(plan.positions_ned_m, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise RecorderError(
                f"plan.positions_ned_m must have shape (N+1, 3), got {pts.shape}"
            )
        return LinePrimitive(
            type=LinePrimitive.LINE_STRIP,
            pose=_pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
            thickness=0.08,
            scale_invariant=False,
            points=[Point3(x=x, y=y, z=z) for x, y, z in pts.tolist()],
            color=_rgba(rgba),
        )

    def guidance(
        self,
        t_s: float,
        vehicle: str,
        decision: GuidanceDecision,
        latency_s: float = math.nan,
        active_from_s: float = math.nan,
    ) -> None:
        """One replanning step observed at ``t_s``: ``/<v>/mpc/prediction`` (own plan, LINE_STRIP),
        ``/<v>/mpc/opponent_prediction`` (one line per predicted opponent) and ``/<v>/solver`` (SolverStats, with
        the compute latency applied and the sim time the plan took effect, NaN when not known)."""
        v = self._vehicle(vehicle)
        if not isinstance(decision, GuidanceDecision):
            raise RecorderError(
                f"decision must be a GuidanceDecision, got {type(decision).__name__}"
            )
        ns = self._log_time_ns(t_s)
        stamp = Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)
        own = SceneEntity(
            timestamp=stamp,
            frame_id=NED_FRAME,
            id=f"{v}/prediction",
            lines=[self._line(decision.plan, _PREDICTION_RGBA)],
        )
        self._write(f"/{v}/mpc/prediction", SceneUpdate(entities=[own]), t_s, ns)
        opp = SceneEntity(
            timestamp=stamp,
            frame_id=NED_FRAME,
            id=f"{v}/opponent_prediction",
            lines=[self._line(p, _OPPONENT_RGBA) for p in decision.predicted_opponents],
        )
        self._write(
            f"/{v}/mpc/opponent_prediction", SceneUpdate(entities=[opp]), t_s, ns
        )
        st = decision.stats
        fallback = st.fallback or ""
        self._write(
            f"/{v}/solver",
            S.SolverStats(
                vehicle=v,
                status=str(st.status),
                iterations=max(0, int(st.iterations)),
                solve_time_ms=float(st.solve_time_s) * 1e3,
                fallback=fallback,
                fallback_used=bool(fallback),
                level_k=max(0, int(st.level_k)),
                keepout_iterations=max(0, int(st.keepout_iterations)),
                relaxation_gap_mps2=float(st.relaxation_gap_mps2),
                solves=max(0, int(st.solves)),
                horizon_steps=decision.plan.horizon_steps,
                plan_dt_s=float(decision.plan.dt_s),
                thrust_normalised=float(decision.thrust_normalised),
                latency_ms=float(latency_s) * 1e3,
                active_from_s=float(active_from_s),
            ),
            t_s,
            ns,
        )
        concern, line = narration.guidance_concern_change(v, self._last_fallback.get(v, ""), st.status, st.fallback)
        self._last_fallback[v] = concern
        if line is not None:
            self.event(t_s, line.text, line.level, line.source)

    # ------------------------------------------------------------------ game
    def game_state(
        self, t_s: float, snapshot: Mapping[str, Any], distances_m: Mapping[str, float]
    ) -> None:
        """``/game/state``: pursuer->evader distances plus the scoreboard snapshot (``Referee.snapshot()``).

        ``distances_m`` maps a pursuer name (or ``"pursuer->evader"``) to its distance to the evader."""
        if not isinstance(snapshot, Mapping):
            raise RecorderError(
                f"snapshot must be a dict (MatchScore.snapshot()), got {type(snapshot).__name__}"
            )
        dists = []
        for key, d in distances_m.items():
            pursuer, _, evader = str(key).partition("->")
            try:
                dv = float(d)
            except (TypeError, ValueError):
                raise RecorderError(
                    f"distances_m[{key!r}] must be a number, got {d!r}"
                ) from None
            dists.append(S.Distance(pursuer=pursuer, evader=evader, distance_m=dv))
        try:
            snapshot_json = json.dumps(snapshot, sort_keys=True, default=_json_default)
        except (TypeError, ValueError) as e:
            raise RecorderError(f"snapshot is not JSON-serialisable: {e}") from None
        fields = scoreboard_fields(snapshot)
        msg = S.GameState(
            min_distance_m=min((d.distance_m for d in dists), default=math.nan),
            distances=dists,
            snapshot_json=snapshot_json,
            **fields,
        )
        self._write("/game/state", msg, t_s)

    def score_event(
        self, t_s: float, kind: Any, side: Any, detail: str, vehicle: str | None = None
    ) -> None:
        """``/game/score_events`` (folded back by :func:`~sitl_peg.recorder.summary.reconstruct_scoreboard`);
        everything but time-points also appears on ``/events``. ``kind``/``side`` may be strings or the game
        layer's enums (``ScoreEventKind``, ``Role``)."""
        kind_s = getattr(kind, "value", kind)
        side_s = getattr(side, "value", side)
        if not isinstance(kind_s, str) or not kind_s:
            raise RecorderError(f"kind must be a non-empty string, got {kind!r}")
        if side_s is not None and not isinstance(side_s, str):
            raise RecorderError(f"side must be a string or None, got {side!r}")
        if vehicle is not None:
            self._vehicle(vehicle)
        self._write(
            "/game/score_events",
            S.ScoreEvent(
                kind=kind_s,
                side=side_s or "",
                detail=str(detail),
                t_s=float(t_s),
                vehicle=vehicle or "",
            ),
            t_s,
        )
        line = narration.score_event(kind_s, side_s, str(detail))
        if line is not None:
            self.event(t_s, line.text, line.level, line.source)

    def score_events(self, events: Iterable[Any]) -> None:
        """Record a batch of the game layer's ``ScoreEvent`` objects (as returned by ``MatchScore``/``Referee``)."""
        for ev in events:
            self.score_event(
                ev.t_s, ev.kind, ev.side, ev.detail, getattr(ev, "vehicle", None)
            )

    def breach(self, t_s: float, vehicle: str, depth_m: float, action: str) -> None:
        """``/game/breaches`` and a warning on ``/events``."""
        v = self._vehicle(vehicle)
        try:
            depth = float(depth_m)
        except (TypeError, ValueError):
            raise RecorderError(f"depth_m must be a number, got {depth_m!r}") from None
        self._write(
            "/game/breaches",
            S.Breach(vehicle=v, depth_m=depth, action=str(action)),
            t_s,
        )
        line = narration.breach(v, depth, str(action))
        self.event(t_s, line.text, line.level, line.source)

    def event(
        self, t_s: float, text: str, level: str = "info", source: str = "orchestrator"
    ) -> None:
        """A human-readable line on ``/events`` (foxglove.Log: Rerun shows it as a TextLog)."""
        lv = LOG_LEVELS.get(level)
        if lv is None:
            raise RecorderError(
                f"level must be one of {sorted(LOG_LEVELS)}, got {level!r}"
            )
        self._write(
            "/events",
            Log(
                timestamp=self._stamp(t_s),
                level=lv,
                message=str(text),
                name=str(source),
            ),
            t_s,
        )

    # ------------------------------------------------------------------ lifecycle
    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS (a kill after this loses nothing)."""
        with self._lock:
            if not self.closed:
                self._mcap.flush()
                self._chunk_opened_at = time.monotonic()

    def close(self, result: Mapping[str, Any] | None = None) -> None:
        """Write the final ``result`` (metadata ``result`` + attachment ``result.json``), the summary and footer.
        Idempotent; also called at interpreter exit for recorders still open."""
        with self._lock:
            if self.closed:
                return
            failure: Exception | None = None
            try:
                self.before_close()
            except Exception as exc:  # noqa: BLE001 - the file is finished first, then the error is raised
                failure = exc
            self.closed = True
            try:
                if result is not None:
                    text = json.dumps(result, sort_keys=True, default=_json_default)
                    self._mcap.add_metadata("result", {"result_json": text})
                    ns = self._log_time_ns(self._last_t_s)
                    self._mcap.add_attachment(
                        ns, ns, "result.json", "application/json", text.encode()
                    )
                self._mcap.finish()
                self._file.fsync()
            finally:
                self._file.close()
                _LIVE.discard(self)
            if failure is not None:
                raise failure


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if hasattr(o, "value") and isinstance(o.value, (str, int)):  # enums
        return o.value
    raise TypeError(f"{type(o).__name__} is not JSON-serialisable")


def scoreboard_fields(snapshot: Mapping[str, Any]) -> dict[str, Any]:
    """The flat, plottable GameState fields of a ``MatchScore.snapshot()`` (layout of ``sitl_peg.game.scoring``);
    keys the snapshot lacks stay at their zero value, and the whole snapshot is kept as JSON anyway."""

    def side_counts(key: str) -> tuple[int, int]:
        d = snapshot.get(key) or {}
        if not isinstance(d, Mapping):
            raise RecorderError(f"snapshot[{key!r}] must map side -> count, got {d!r}")
        return int(d.get("pursuer", 0)), int(d.get("evader", 0))

    points, games, sets = (
        side_counts("points"),
        side_counts("games"),
        side_counts("sets"),
    )
    winner = snapshot.get("winner")
    return {
        "set_number": int(snapshot.get("set", 0) or 0),
        "game_number": int(snapshot.get("game", 0) or 0),
        "pursuer_time_points": points[0],
        "evader_time_points": points[1],
        "pursuer_game_points": games[0],
        "evader_game_points": games[1],
        "pursuer_sets": sets[0],
        "evader_sets": sets[1],
        "is_over": bool(snapshot.get("is_over", False)),
        "winner": "" if winner is None else str(getattr(winner, "value", winner)),
    }
