"""Thin MAVSDK 4 adapter: one ``Mavsdk`` instance per vehicle, one ``udpin`` connection each.

Design:

- Telemetry: the native binding's callbacks run on MAVSDK's callback thread. They only store the newest
  value as a plain tuple (atomic under the GIL; numpy arrays are built on the loop when read) and append
  it to a bounded deque the recorder drains, so there is no per-message hop into the event loop and no
  unbounded queue (the asyncio wrapper's subscription queues are unbounded). Only status *changes* (mode, armed, in_air, connection) are handed to the
  loop, to be logged and acted on.
- Telemetry rate: requested after connecting with ``telemetry.set_rate_*`` (MAVLink SET_MESSAGE_INTERVAL),
  as real PX4 gets it; an autopilot that refuses keeps its default rate (reported, not fatal).
- Setpoints: the sync ``set_*`` of the native plugin is non-blocking (10-60 µs), so it is called straight
  from the event loop; the asyncio wrapper's executor hop (~0.1 ms per call) is avoided.
- Commands (arm, takeoff, offboard start/stop, land, params, geofence) block for up to 2-3 s under loss,
  so they run in a thread pool, with an explicit retry and overall-timeout policy. A TIMEOUT does not
  mean "not executed" (the ack may be the part that got lost), so every command used here is idempotent at
  the vehicle.
- Flight mode is read from telemetry (the heartbeat), never from ``offboard.is_active`` (which only says that
  MAVSDK is streaming setpoints).
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from typing import Any

import numpy as np
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, System
from mavsdk.plugins.action import Action
from mavsdk.plugins.failure import Failure, FailureType, FailureUnit
from mavsdk.plugins.geofence import FenceType, Geofence, GeofenceData, Point, Polygon
from mavsdk.plugins.offboard import (
    AccelerationNed,
    Attitude,
    Offboard,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.plugins.param import Param
from mavsdk.plugins.telemetry import FlightMode, Telemetry
from numpy.typing import NDArray

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.link import offboard_wire as wire
from sitl_peg.link.geo import GeoPoint, ned_to_global
from sitl_peg.orchestrator.fleet import FleetCommandError
from sitl_peg.physics.floatmath import qrotate

FloatArray = NDArray[np.float64]
Vector = FloatArray | Sequence[float]  # three NED components

# Telemetry streams whose rate the mission sets (MAVSDK set_rate_<name>): what the orchestrator subscribes to.
TELEMETRY_RATE_STREAMS = ("position_velocity_ned", "attitude_quaternion")
# The kinematic streams this adapter does not read (wall clock: it reads the two above; lockstep: odometry only) are
# slowed to IDLE_STREAM_RATE_HZ on its link: neither the vehicle nor MAVSDK then encodes and parses them at the
# control rate, and they stay on for anything else MAVSDK serves. Other links (a ground station) keep their rates.
UNREAD_STREAMS = {False: ("odometry", "attitude_euler"), True: ("position_velocity_ned", "attitude_quaternion", "attitude_euler")}
IDLE_STREAM_RATE_HZ = 1.0

# A position/velocity sample as the callback stores it: (arrival time.monotonic(), n, e, d, vn, ve, vd).
PositionVelocitySample = tuple[float, float, float, float, float, float, float]
_NO_POSITION: PositionVelocitySample = (-math.inf, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan)

# Results worth retrying: the command may simply have been lost or the vehicle was not ready yet.
#: wall seconds the geofence may take to upload and verify (repeated transfers under heavy loss)
GEOFENCE_BUDGET_S = 60.0

_RETRYABLE = {"TIMEOUT", "BUSY", "COMMAND_DENIED", "CONNECTION_ERROR", "NO_SYSTEM", "UNKNOWN", "FAILED", "NO_SETPOINT_SET"}


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


class DaemonThreadExecutor(Executor):
    """Runs each blocking MAVSDK call in a daemon thread of its own. A call stuck inside MAVSDK (its link gone, or
    MAVSDK destroyed under it) then never keeps the process from exiting; the threads of a ThreadPoolExecutor are
    joined when the interpreter exits, which kept a stopped run alive for a minute."""

    def __init__(self, name: str = "mavsdk-cmd") -> None:
        self.name = name
        self._shutdown = False

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        if self._shutdown:
            raise RuntimeError("executor is shut down")
        fut: Future[Any] = Future()

        def run() -> None:
            if not fut.set_running_or_notify_cancel():
                return
            try:
                fut.set_result(fn(*args, **kwargs))
            except BaseException as exc:  # noqa: BLE001 - handed to the awaiting coroutine
                fut.set_exception(exc)

        threading.Thread(target=run, name=self.name, daemon=True).start()
        return fut

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._shutdown = True


class VehicleError(FleetCommandError):
    """A vehicle did not do what was asked in time; the message names the vehicle and the step."""


@dataclass(frozen=True)
class CommandPolicy:
    """Retry policy for blocking MAVSDK commands (wall seconds: this is where a network waits)."""

    attempts: int = 4
    timeout_s: float = 15.0  # overall budget for one command, including retries
    backoff_s: float = 0.3


@dataclass(frozen=True)
class TelemetrySnapshot:
    """The newest telemetry of one vehicle as MAVSDK delivered it, with its arrival time (wall)."""

    position_ned_m: FloatArray
    velocity_ned_mps: FloatArray
    attitude_q_wxyz: FloatArray
    position_wall_s: float  # time.monotonic() when the position arrived; -inf if never
    vehicle_time_s: float  # the vehicle's own clock from ATTITUDE_QUATERNION (sim time since its boot)
    flight_mode: str
    armed: bool
    in_air: bool
    connected: bool


class MavsdkVehicle:
    """One vehicle seen through MAVSDK. Create, ``await connect()``, use, ``close()``."""

    def __init__(
        self,
        name: str,
        url: str,
        executor: Executor | None = None,
        policy: CommandPolicy = CommandPolicy(),
        on_status_change: Callable[[MavsdkVehicle, str, Any], None] | None = None,
        lockstep: bool = False,
    ) -> None:
        self.name = name
        #: the vehicle runs on a lockstep clock: position, velocity, attitude and the vehicle's time come from one
        #: ODOMETRY message instead of LOCAL_POSITION_NED and ATTITUDE_QUATERNION (every sample stamped with the
        #: sim time it describes, whatever order MAVSDK delivers streams in), and every setpoint handed to MAVSDK
        #: keeps its wire key for the next grant (:meth:`take_setpoint_key`)
        self.lockstep = lockstep
        self.url = url
        self.policy = policy
        self._executor = executor
        self._on_status_change = on_status_change
        self._loop: asyncio.AbstractEventLoop | None = None
        self._mavsdk: Mavsdk | None = None
        self._system: System | None = None
        self._telemetry: Telemetry | None = None
        self._action: Action | None = None
        self._offboard: Offboard | None = None
        self._param: Param | None = None
        self._geofence: Geofence | None = None
        self._failure: Failure | None = None
        self._subs: list[tuple[Any, str, Any]] = []
        # latest-value holders (written on MAVSDK's callback thread as tuples; arrays made on read)
        self._pv: PositionVelocitySample = _NO_POSITION
        self._pv_read: PositionVelocitySample | None = None  # the sample _pos/_vel were built from
        self._pos = np.full(3, np.nan)
        self._vel = np.full(3, np.nan)
        self._q_raw: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
        self._q_read: tuple[float, float, float, float] | None = None
        self._q = np.array(self._q_raw)
        self._vehicle_time_s = math.nan
        # (sim time, future) of a coroutine in wait_vehicle_time; the telemetry callback resolves it
        self._time_waiter: tuple[float, asyncio.Future[None]] | None = None
        # every position/velocity sample since the last take_position_samples() (for the log), bounded
        self._pv_log: deque[PositionVelocitySample] = deque(maxlen=1024)
        self.flight_mode = "UNKNOWN"
        self.armed = False
        self.in_air = False
        self.connected = False
        self.health_ok = False
        self.armable = False
        self.status_texts: list[str] = []
        self.setpoints_sent = 0
        #: offboard_wire.setpoint_key of the setpoint handed to MAVSDK since the last take_setpoint_key() (0: none)
        self._setpoint_key = 0
        self.retries = 0  # blocking commands re-sent after a retryable failure (TIMEOUT under loss, ...)
        self.params_set: dict[str, float] = {}  # parameters this adapter set (and the vehicle confirmed)
        #: why the vehicle cannot answer any more ("" while it can); the fleet sets it (e.g. its process exited)
        self.gone: Callable[[], str] = lambda: ""

    # ------------------------------------------------------------------ connection
    async def connect(self, timeout_s: float = 20.0) -> None:
        """Open the connection and wait for the autopilot's heartbeat (VehicleError on timeout)."""
        self._loop = asyncio.get_running_loop()
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        self._mavsdk = Mavsdk(config)
        await self._mavsdk.add_any_connection(self.url)
        system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            raise VehicleError(f"vehicle {self.name!r}: no autopilot heartbeat on {self.url} within {timeout_s:.0f} s")
        self._system = system
        raw = system._system
        self._telemetry = Telemetry(raw)
        self._action = Action(raw)
        self._offboard = Offboard(raw)
        self._param = Param(raw)
        self._geofence = Geofence(raw)
        self._failure = Failure(raw)
        self.connected = True
        self._subscribe()

    def _subscribe(self) -> None:
        tel = self._telemetry
        assert tel is not None

        log = self._pv_log
        monotonic = time.monotonic

        def pos_vel(data: Any, _ud: Any = None) -> None:
            p, v = data.position, data.velocity
            sample = (monotonic(), p.north_m, p.east_m, p.down_m, v.north_m_s, v.east_m_s, v.down_m_s)
            self._pv = sample
            log.append(sample)

        def quat(data: Any, _ud: Any = None) -> None:
            self._q_raw = (data.w, data.x, data.y, data.z)
            self._vehicle_time_s = data.timestamp_us * 1e-6
            if self._time_waiter is not None:
                self._wake_time_waiter()

        def mode(data: Any, _ud: Any = None) -> None:
            self._set_status("flight_mode", FlightMode(data).name)

        def armed(data: Any, _ud: Any = None) -> None:
            self._set_status("armed", bool(data))

        def in_air(data: Any, _ud: Any = None) -> None:
            self._set_status("in_air", bool(data))

        def health(data: Any, _ud: Any = None) -> None:
            self.armable = bool(data.is_armable)
            self.health_ok = bool(
                data.is_gyrometer_calibration_ok and data.is_accelerometer_calibration_ok
                and data.is_magnetometer_calibration_ok and data.is_local_position_ok
                and data.is_global_position_ok and data.is_home_position_ok
            )  # fmt: skip

        def status_text(data: Any, _ud: Any = None) -> None:
            text = f"{getattr(data.type, 'name', data.type)}: {data.text}"
            self.status_texts.append(text)
            self._notify("status_text", text)

        def odometry(data: Any, _ud: Any = None) -> None:
            p, q, vb = data.position_body, data.q, data.velocity_body
            quat = (q.w, q.x, q.y, q.z)
            vn, ve, vd = qrotate(quat, (vb.x_m_s, vb.y_m_s, vb.z_m_s))  # ODOMETRY's velocity is in the body frame
            sample = (monotonic(), p.x_m, p.y_m, p.z_m, vn, ve, vd)
            self._pv = sample
            self._q_raw = quat
            log.append(sample)
            self._vehicle_time_s = data.time_usec * 1e-6  # last: a reader that sees this time sees the sample
            if self._time_waiter is not None:
                self._wake_time_waiter()

        kinematics = (("odometry", odometry),) if self.lockstep else (
            ("position_velocity_ned", pos_vel), ("attitude_quaternion", quat))
        for attr, cb in (
            *kinematics,
            ("flight_mode", mode),
            ("armed", armed),
            ("in_air", in_air),
            ("health", health),
            ("status_text", status_text),
        ):
            handle = getattr(tel, f"subscribe_{attr}")(cb)
            self._subs.append((tel, attr, handle))

        def conn(connected: bool, _ud: Any = None) -> None:
            self._set_status("connected", bool(connected))

        assert self._system is not None
        handle = self._system._system.subscribe_is_connected(conn)
        self._subs.append((self._system._system, "is_connected", handle))

    def _set_status(self, key: str, value: Any) -> None:
        if getattr(self, key) == value:
            return
        setattr(self, key, value)
        self._notify(key, value)

    def _notify(self, key: str, value: Any) -> None:
        if self._on_status_change is not None and self._loop is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(self._on_status_change, self, key, value)
            except RuntimeError:  # loop closed while shutting down
                pass

    async def set_telemetry_rate(self, rate_hz: float, streams: Iterable[str] | None = None) -> list[str]:
        """Ask the autopilot to stream each of ``streams`` (MAVSDK telemetry names) at ``rate_hz`` (PX4: SET_MESSAGE_
        INTERVAL; this vehicle counts it in sim time). By default: the streams this adapter reads
        (``TELEMETRY_RATE_STREAMS`` on the wall clock, ``odometry`` in lockstep) at ``rate_hz``, the kinematic
        streams it does not read (``UNREAD_STREAMS``) at ``IDLE_STREAM_RATE_HZ``. Returns one problem text per
        stream that was refused or timed out (UNSUPPORTED, TIMEOUT, ...): that stream keeps the autopilot's
        default rate."""
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"vehicle {self.name!r}: telemetry rate must be a positive number of Hz, got {rate_hz!r}")
        requests: list[tuple[str, float]]
        if streams is None:
            read = ("odometry",) if self.lockstep else TELEMETRY_RATE_STREAMS
            requests = [(s, float(rate_hz)) for s in read]
            requests += [(s, min(float(rate_hz), IDLE_STREAM_RATE_HZ)) for s in UNREAD_STREAMS[self.lockstep]]
        else:
            requests = [(s, float(rate_hz)) for s in streams]
        tel = self._telemetry
        assert tel is not None
        problems: list[str] = []
        policy = CommandPolicy(attempts=2, timeout_s=min(self.policy.timeout_s, 6.0), backoff_s=self.policy.backoff_s)
        for stream, hz in requests:
            setter = getattr(tel, f"set_rate_{stream}", None)
            if setter is None:
                raise ValueError(f"vehicle {self.name!r}: MAVSDK telemetry has no stream {stream!r}")
            def request(set_rate: Callable[[float], Any] = setter, hz: float = hz) -> Any:
                return set_rate(hz)

            try:
                await self._run(f"telemetry rate {stream} {hz:g} Hz", request, policy)
            except VehicleError as exc:
                problems.append(f"{stream} at {hz:g} Hz not applied, default rate kept ({exc})")
        return problems

    # ------------------------------------------------------------------ telemetry
    def _arrays(self) -> None:
        pv = self._pv
        if pv is not self._pv_read:
            self._pos = np.array(pv[1:4])
            self._vel = np.array(pv[4:7])
            self._pv_read = pv

    def take_position_samples(self) -> list[PositionVelocitySample]:
        """Every position/velocity sample that arrived since the last call (oldest first; at most the last
        1024), for the log. Call from one place only: samples are handed out once."""
        log = self._pv_log
        out = []
        while log:  # popleft is atomic against the callback thread's append
            out.append(log.popleft())
        return out

    @property
    def _pos_wall_s(self) -> float:
        return self._pv[0]

    def snapshot(self) -> TelemetrySnapshot:
        return TelemetrySnapshot(
            position_ned_m=self.position_ned_m,
            velocity_ned_mps=self.velocity_ned_mps,
            attitude_q_wxyz=self.attitude_q_wxyz,
            position_wall_s=self._pos_wall_s,
            vehicle_time_s=self._vehicle_time_s,
            flight_mode=self.flight_mode,
            armed=self.armed,
            in_air=self.in_air,
            connected=self.connected,
        )

    @property
    def position_ned_m(self) -> FloatArray:
        """Newest telemetry position (NaN before the first sample). Treat as read-only: it is shared."""
        self._arrays()
        return self._pos

    @property
    def velocity_ned_mps(self) -> FloatArray:
        self._arrays()
        return self._vel

    @property
    def attitude_q_wxyz(self) -> FloatArray:
        q = self._q_raw
        if q is not self._q_read:
            self._q = np.array(q)
            self._q_read = q
        return self._q

    @property
    def attitude_q_wxyz_tuple(self) -> tuple[float, float, float, float]:
        return self._q_raw

    @property
    def vehicle_time_s(self) -> float:
        """The vehicle's own clock at its newest attitude (or odometry) sample (sim seconds since its boot; NaN
        before one)."""
        return self._vehicle_time_s

    async def wait_vehicle_time(self, t_s: float, timeout_s: float) -> bool:
        """Until :attr:`vehicle_time_s` reaches ``t_s`` (True) or ``timeout_s`` of wall time passed (False). Woken by
        the telemetry callback itself (no polling): what a lockstep tick waits for MAVSDK to deliver."""
        if self._vehicle_time_s >= t_s:
            return True
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[None] = loop.create_future()
        self._time_waiter = (t_s, fut)
        try:
            if self._vehicle_time_s >= t_s:  # the sample came while the waiter was being set up
                return True
            done, _ = await asyncio.wait((fut,), timeout=timeout_s)
            return bool(done) or self._vehicle_time_s >= t_s
        finally:
            self._time_waiter = None

    def _wake_time_waiter(self) -> None:
        """Telemetry thread: resolve the waiter once the vehicle's time has reached what it waits for."""
        waiter = self._time_waiter
        loop = self._loop
        if waiter is None or loop is None or self._vehicle_time_s < waiter[0]:
            return
        self._time_waiter = None
        try:
            loop.call_soon_threadsafe(_resolve, waiter[1])
        except RuntimeError:  # loop closed while shutting down
            pass

    def telemetry_age_wall_s(self) -> float:
        return time.monotonic() - self._pos_wall_s

    # ------------------------------------------------------------------ blocking commands
    async def _run(self, what: str, fn: Callable[[], Any], policy: CommandPolicy | None = None,
                   done: Callable[[], bool] | None = None) -> Any:  # fmt: skip
        """Run a blocking MAVSDK call in the pool with retries; VehicleError names vehicle and command. ``done``
        (telemetry) says the command took effect although its answer was lost (a TIMEOUT does not mean "not
        executed"): then no retry is sent and the call counts as done. Gives up at once when :attr:`gone`."""
        pol = policy or self.policy
        loop = asyncio.get_running_loop()
        deadline = time.monotonic() + pol.timeout_s
        last: BaseException | None = None
        for attempt in range(1, pol.attempts + 1):
            remaining = deadline - time.monotonic()
            gone = self.gone()
            if gone:
                raise VehicleError(f"vehicle {self.name!r}: {what}: {gone}")
            if remaining <= 0:
                break
            try:
                return await asyncio.wait_for(loop.run_in_executor(self._executor, fn), timeout=remaining)
            except TimeoutError as exc:
                last = exc
                break
            except Exception as exc:  # noqa: BLE001 - MAVSDK raises its own *Error types with a .result
                last = exc
                result = getattr(getattr(exc, "result", None), "name", "")
                if result not in _RETRYABLE:
                    break
                self.retries += 1
                await asyncio.sleep(pol.backoff_s * attempt)
                if done is not None and done():
                    return None
        if done is not None and done():
            return None
        raise VehicleError(f"vehicle {self.name!r}: {what} failed after retries: {last!r}")

    async def wait_until(self, what: str, predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.05) -> None:
        """Poll ``predicate`` until true; VehicleError after ``timeout_s`` (wall), or at once when :attr:`gone`
        says the vehicle cannot answer any more."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            gone = self.gone()
            if gone:
                raise VehicleError(f"vehicle {self.name!r}: {gone} while waiting for {what}")
            if time.monotonic() > deadline:
                raise VehicleError(f"vehicle {self.name!r}: timed out after {timeout_s:.0f} s waiting for {what}")
            await asyncio.sleep(poll_s)

    async def wait_healthy(self, timeout_s: float = 30.0) -> None:
        """Wait for health_all_ok and is_armable (real PX4 SITL needs 10-20 s after boot)."""
        await self.wait_until("health (health_all_ok and is_armable)", lambda: self.health_ok and self.armable, timeout_s)

    async def set_param_int(self, name: str, value: int) -> None:
        param = self._param
        assert param is not None
        await self._run(f"set parameter {name}={value}", lambda: param.set_param_int(name, int(value)))
        self.params_set[name] = int(value)

    async def set_param_float(self, name: str, value: float) -> None:
        param = self._param
        assert param is not None
        await self._run(f"set parameter {name}={value}", lambda: param.set_param_float(name, float(value)))
        self.params_set[name] = float(value)

    async def get_param_float(self, name: str) -> float:
        param = self._param
        assert param is not None
        return float(await self._run(f"get parameter {name}", lambda: param.get_param_float(name)))

    async def get_param_int(self, name: str) -> int:
        param = self._param
        assert param is not None
        return int(await self._run(f"get parameter {name}", lambda: param.get_param_int(name)))

    async def upload_geofence(self, volume: EngagementVolume, home: GeoPoint) -> None:
        """The volume's horizontal rectangle as an inclusion polygon; its ceiling as GF_MAX_VER_DIST."""
        geofence = self._geofence
        assert geofence is not None
        lo, hi = volume.lower, volume.upper
        corners = [(lo[0], lo[1]), (lo[0], hi[1]), (hi[0], hi[1]), (hi[0], lo[1])]
        points = []
        for n, e in corners:
            lat, lon, _ = ned_to_global(home, float(n), float(e), 0.0)
            points.append(Point(latitude_deg=lat, longitude_deg=lon))
        data = GeofenceData(polygons=[Polygon(points=points, fence_type=FenceType.INCLUSION)], circles=[])
        want = [(p.latitude_deg, p.longitude_deg) for p in points]
        deadline = time.monotonic() + GEOFENCE_BUDGET_S
        problem = ""
        while True:
            # upload, then download it back and compare: the upload's final ACK may be lost although the fence was
            # applied (MAVSDK then reports TIMEOUT), and a repeated upload is harmless (it replaces the fence)
            try:
                await self._run("geofence upload", lambda: geofence.upload_geofence(data),
                                CommandPolicy(attempts=1, timeout_s=max(1.0, deadline - time.monotonic())))  # fmt: skip
            except VehicleError as exc:
                problem = str(exc)
            verified = False
            for _ in range(2):  # a lost download is retried before the upload is
                try:
                    got = await self._run("geofence download", geofence.download_geofence,
                                          CommandPolicy(attempts=1, timeout_s=max(1.0, deadline - time.monotonic())))  # fmt: skip
                except VehicleError as exc:
                    problem = problem or str(exc)
                    continue
                verified = _same_fence(got, want)
                if not verified:
                    problem = f"vehicle {self.name!r}: the geofence downloaded back differs from the one uploaded"
                break
            if verified:
                break
            self.retries += 1
            if time.monotonic() > deadline or self.gone():
                raise VehicleError(f"{problem} (geofence not verified within {GEOFENCE_BUDGET_S:.0f} s)")
        await self.set_param_float("GF_MAX_VER_DIST", float(-lo[2]))

    async def inject_failure(self, unit: str, failure_type: str, instance: int) -> None:
        """MAV_CMD_INJECT_FAILURE through MAVSDK's failure plugin (``unit``/``failure_type``: FailureUnit/FailureType
        member names, e.g. SYSTEM_MOTOR, OFF); PX4 takes it only with SYS_FAILURE_EN = 1, which is set first."""
        failure = self._failure
        assert failure is not None
        await self.set_param_int("SYS_FAILURE_EN", 1)
        u, t = FailureUnit[unit], FailureType[failure_type]
        await self._run(f"inject failure {unit} {failure_type} {instance}", lambda: failure.inject(u, t, int(instance)))

    async def arm(self, timeout_s: float = 10.0) -> None:
        assert self._action is not None
        if not self.armed:
            await self._run("arm", self._action.arm, done=lambda: self.armed)
        await self.wait_until("armed telemetry", lambda: self.armed, timeout_s)

    async def takeoff(self, altitude_m: float, timeout_s: float = 30.0, tolerance_m: float = 0.5, wait: bool = True) -> None:
        """Take off (vehicle climbs to MIS_TAKEOFF_ALT, set here) and, if ``wait``, wait until the altitude is
        reached (:meth:`reached_altitude`)."""
        assert self._action is not None
        if self.params_set.get("MIS_TAKEOFF_ALT") != float(altitude_m):
            await self.set_param_float("MIS_TAKEOFF_ALT", float(altitude_m))
        if not self.armed and not self.in_air:  # disarmed meanwhile (PX4's pre-flight auto-disarm): arm again first
            await self.arm()
        await self._run("takeoff", self._action.takeoff, done=lambda: self.flight_mode == "TAKEOFF" or self.in_air)
        if wait:
            await self.wait_until(
                f"takeoff to {altitude_m:.1f} m", lambda: self.reached_altitude(altitude_m, tolerance_m), timeout_s
            )

    def reached_altitude(self, altitude_m: float, tolerance_m: float = 0.5) -> bool:
        """Within ``tolerance_m`` below ``altitude_m`` above home, by the 50 Hz position telemetry (the 1 Hz
        landed state would make the answer depend on that stream's phase)."""
        return -float(self._pv[3]) > altitude_m - tolerance_m

    async def start_offboard(self, position_ned_m: Iterable[float], yaw_rad: float = 0.0, timeout_s: float = 10.0) -> None:
        """Stream a position setpoint first (PX4 needs the stream before the switch), then start offboard
        and wait until telemetry reports OFFBOARD."""
        offboard = self._offboard
        assert offboard is not None
        p = [float(x) for x in position_ned_m]
        self.send_position(p, yaw_rad)
        await asyncio.sleep(0.3)

        def start() -> Any:
            # MAVSDK forgets the setpoint when a heartbeat shows the vehicle out of OFFBOARD more than 3 s after its
            # last start (start() then fails with NO_SETPOINT_SET): set it again right before every attempt
            self.send_position(p, yaw_rad)
            return offboard.start()

        await self._run("offboard start", start, done=lambda: self.flight_mode == "OFFBOARD")
        await self.wait_until("flight mode OFFBOARD", lambda: self.flight_mode == "OFFBOARD", timeout_s)

    async def stop_offboard(self) -> None:
        assert self._offboard is not None
        await self._run("offboard stop", self._offboard.stop, CommandPolicy(attempts=2, timeout_s=5.0))

    async def hold(self) -> None:
        assert self._action is not None
        await self._run("hold", self._action.hold, CommandPolicy(attempts=2, timeout_s=5.0))

    def hold_blocking(self) -> None:
        """Switch to HOLD from any thread (the loop watchdog's emergency path); errors are swallowed."""
        action = self._action
        if action is not None:
            try:
                action.hold()
            except Exception:  # noqa: BLE001 - the watchdog's emergency HOLD: best effort from any thread
                pass

    async def land(self, timeout_s: float = 60.0, wait: bool = True) -> None:
        """Land and (if ``wait``) wait until the vehicle reports on ground and disarmed (PX4 auto-disarm)."""
        assert self._action is not None
        await self._run("land", self._action.land, CommandPolicy(attempts=3, timeout_s=8.0),
                        done=lambda: self.flight_mode == "LAND" or not self.armed)  # fmt: skip
        if wait:
            await self.wait_until("landing and auto-disarm", lambda: not self.in_air and not self.armed, timeout_s)

    async def disarm(self) -> None:
        assert self._action is not None
        await self._run("disarm", self._action.disarm, CommandPolicy(attempts=2, timeout_s=5.0))

    # ------------------------------------------------------------------ setpoints (non-blocking, on the loop)
    def send_position(self, position_ned_m: Iterable[float], yaw_rad: float = 0.0) -> None:
        assert self._offboard is not None
        n, e, d = (float(x) for x in position_ned_m)
        self._offboard.set_position_ned(PositionNedYaw(n, e, d, math.degrees(yaw_rad)))
        if self.lockstep:
            self._setpoint_key = wire.setpoint_key(wire.position((n, e, d), yaw_rad))
        self.setpoints_sent += 1

    def send_position_velocity_acceleration(
        self, position_ned_m: Vector, velocity_ned_mps: Vector, acceleration_ned_mps2: Vector, yaw_rad: float
    ) -> None:
        assert self._offboard is not None
        yaw_deg = math.degrees(yaw_rad)
        p, v, a = position_ned_m, velocity_ned_mps, acceleration_ned_mps2
        self._offboard.set_position_velocity_acceleration_ned(
            PositionNedYaw(float(p[0]), float(p[1]), float(p[2]), yaw_deg),
            VelocityNedYaw(float(v[0]), float(v[1]), float(v[2]), yaw_deg),
            AccelerationNed(float(a[0]), float(a[1]), float(a[2])),
        )
        if self.lockstep:
            self._setpoint_key = wire.setpoint_key(wire.position_velocity_acceleration(
                (float(p[0]), float(p[1]), float(p[2])), (float(v[0]), float(v[1]), float(v[2])),
                (float(a[0]), float(a[1]), float(a[2])), yaw_rad,
            ))
        self.setpoints_sent += 1

    def send_acceleration(self, acceleration_ned_mps2: Vector) -> None:
        assert self._offboard is not None
        a = acceleration_ned_mps2
        self._offboard.set_acceleration_ned(AccelerationNed(float(a[0]), float(a[1]), float(a[2])))
        if self.lockstep:
            self._setpoint_key = wire.setpoint_key(wire.acceleration((float(a[0]), float(a[1]), float(a[2]))))
        self.setpoints_sent += 1

    def send_attitude(self, roll_rad: float, pitch_rad: float, yaw_rad: float, thrust_normalised: float) -> None:
        assert self._offboard is not None
        self._offboard.set_attitude(
            Attitude(math.degrees(roll_rad), math.degrees(pitch_rad), math.degrees(yaw_rad), float(thrust_normalised))
        )
        if self.lockstep:
            self._setpoint_key = wire.setpoint_key(wire.attitude(roll_rad, pitch_rad, yaw_rad, float(thrust_normalised)))
        self.setpoints_sent += 1

    def take_setpoint_key(self) -> int:
        """The key of the newest setpoint handed to MAVSDK since the last call (0: none since), for a lockstep
        grant to wait for."""
        key, self._setpoint_key = self._setpoint_key, 0
        return key

    # ------------------------------------------------------------------ teardown
    def close(self, timeout_s: float = 3.0) -> None:
        """Unsubscribe and destroy the Mavsdk instance (stops MAVSDK's setpoint re-sending). Idempotent. Runs in a
        daemon thread given ``timeout_s`` wall seconds: a MAVSDK stuck inside a call never holds the exit."""
        done = threading.Event()

        def run() -> None:
            try:
                self._close_now()
            finally:
                done.set()

        threading.Thread(target=run, name=f"mavsdk-close-{self.name}", daemon=True).start()
        done.wait(timeout_s)
        self.connected = False

    def _close_now(self) -> None:
        self._on_status_change = None
        for obj, attr, handle in self._subs:
            try:
                getattr(obj, f"unsubscribe_{attr}")(handle)
            except Exception:  # noqa: BLE001 - teardown: a subscription already gone is fine
                pass
        self._subs.clear()
        for plugin in (self._offboard, self._action, self._telemetry, self._param, self._geofence, self._failure):
            if plugin is not None:
                try:
                    plugin.destroy()
                except Exception:  # noqa: BLE001 - teardown: a plugin already gone is fine
                    pass
        self._offboard = self._action = self._telemetry = self._param = self._geofence = self._failure = None
        if self._mavsdk is not None:
            try:
                self._mavsdk.destroy()
            except Exception:  # noqa: BLE001 - teardown: MAVSDK already gone is fine
                pass
            self._mavsdk = None
        self.connected = False


def _same_fence(got: Any, want: Sequence[tuple[float, float]], tol_deg: float = 2e-7) -> bool:
    """Whether a downloaded GeofenceData is one inclusion polygon with the corners ``want`` (lat, lon degrees; the
    mission protocol carries 1e-7 degrees)."""
    polys = list(getattr(got, "polygons", []) or [])
    if len(polys) != 1 or list(getattr(got, "circles", []) or []):
        return False
    pts = [(p.latitude_deg, p.longitude_deg) for p in polys[0].points]
    return len(pts) == len(want) and all(abs(a - c) <= tol_deg and abs(b - d) <= tol_deg for (a, b), (c, d) in zip(pts, want))


def route_mavsdk_log(handler: Callable[[str, str], None] | None) -> None:
    """Send MAVSDK's own log lines (warnings and errors) to ``handler(level, text)`` instead of the console,
    and drop its debug/info chatter; ``None`` restores MAVSDK's default console logging. The handler runs
    on MAVSDK's thread."""
    from mavsdk import logging as mavsdk_logging

    if handler is None:
        mavsdk_logging.log_unsubscribe()
        return

    def on_log(level: Any, message: str, _file: str | None, _line: int) -> bool:
        if level >= mavsdk_logging.LogLevel.WARN:
            try:
                handler("warning" if level == mavsdk_logging.LogLevel.WARN else "error", f"MAVSDK: {message}")
            except Exception:  # noqa: BLE001 - a log handler must never raise into MAVSDK's thread
                pass
        return True

    mavsdk_logging.log_subscribe(on_log)
