"""Reusable helpers for tests that run real ``sitl-peg vehicle`` processes and real MAVSDK clients.

    handle = start_vehicle("vehicle_models/x500.toml", instance=0, speed_factor=4.0)
    ... MAVSDK: udpin://127.0.0.1:{handle.api_port} ...
    handle.stop()

Every port is picked free at run time (other test suites run vehicles concurrently on this machine).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import select
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sitl_peg.orchestrator.processes import free_udp_ports

REPO = Path(__file__).resolve().parent.parent
X500 = REPO / "vehicle_models" / "x500.toml"
EVADER = REPO / "vehicle_models" / "agile_evader.toml"


def free_udp_port() -> int:
    """A UDP port that was free a moment ago."""
    return free_udp_ports(1)[0]


@dataclass
class VehicleHandle:
    """A running vehicle process and the ports it uses."""

    proc: subprocess.Popen[str]
    instance: int
    api_port: int
    gcs_port: int | None
    truth_port: int | None
    api_local_port: int
    speed_factor: float
    stderr_path: Path
    ready: dict[str, Any] = field(default_factory=dict)  # the vehicle's "ready" line (ports it bound)
    _stopped: bool = field(default=False, repr=False)

    @property
    def system_id(self) -> int:
        return self.instance + 1

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://127.0.0.1:{self.api_port}"

    @property
    def gcs_url(self) -> str:
        assert self.gcs_port is not None, "vehicle started without a GCS link"
        return f"udpin://127.0.0.1:{self.gcs_port}"

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """SIGTERM, wait, and return the exit summary the vehicle printed on stderr (empty if none)."""
        if not self._stopped:
            self._stopped = True
            if self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout=timeout_s)
        return self.exit_summary()

    def stderr_text(self) -> str:
        try:
            return self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""

    def exit_summary(self) -> dict[str, Any]:
        for line in reversed(self.stderr_text().splitlines()):
            if line.startswith("{") and '"event": "exit"' in line:
                return json.loads(line)
        return {}


def start_vehicle(
    model: str | Path = X500,
    instance: int = 0,
    speed_factor: float = 1.0,
    *,
    api_port: int | None = None,
    gcs: bool = False,
    truth: bool = False,
    params: dict[str, float] | None = None,
    start_ned: Sequence[float] | None = None,
    lockstep_port: int | None = None,
    extra_args: Sequence[str] = (),
    tmp_dir: Path | None = None,
    ready_timeout_s: float = 30.0,
) -> VehicleHandle:
    """Start ``python -m sitl_peg.cli vehicle`` on free ports and wait until it reports ready."""
    api_port = api_port or free_udp_port()
    gcs_port = free_udp_port() if gcs else None
    truth_port = free_udp_port() if truth else None
    cmd = [
        sys.executable, "-m", "sitl_peg.cli", "vehicle", "--model", str(model), "--instance", str(instance),
        "--speed-factor", repr(float(speed_factor)), "--api-port", str(api_port), "--local-port", "0",
        "--gcs-port", str(gcs_port or 0), "--gcs-local-port", "0",
    ]  # fmt: skip
    if truth_port is not None:
        cmd += ["--truth-port", str(truth_port)]
    if lockstep_port is not None:
        cmd += ["--lockstep-port", str(lockstep_port)]
    if start_ned is not None:
        cmd.append("--start-ned=" + ",".join(repr(float(v)) for v in start_ned))
    for name, value in (params or {}).items():
        cmd += ["--param", f"{name}={value!r}"]
    cmd += list(extra_args)
    tmp = Path(tmp_dir) if tmp_dir is not None else Path(os.environ.get("TMPDIR", "/tmp"))
    stderr_path = tmp / f"vehicle-{instance}-{api_port}-{time.monotonic_ns()}.stderr"
    err = stderr_path.open("w")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=err, text=True)
    err.close()
    assert proc.stdout is not None
    deadline = time.monotonic() + ready_timeout_s
    line = ""
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r:
            line = proc.stdout.readline()
            break
        if proc.poll() is not None:
            break
    if not line.startswith("{"):
        proc.kill()
        proc.wait()
        raise RuntimeError(f"vehicle did not start: rc={proc.returncode} stderr:\n{stderr_path.read_text()}")
    ready = json.loads(line)
    return VehicleHandle(
        proc=proc, instance=instance, api_port=api_port, gcs_port=gcs_port, truth_port=truth_port,
        api_local_port=int(ready["api_local_port"]), speed_factor=float(speed_factor), stderr_path=stderr_path,
        ready=ready,
    )  # fmt: skip


# ------------------------------------------------------------------------------------ MAVSDK client
class MavsdkClient:
    """One ``mavsdk.asyncio.Mavsdk`` per vehicle with the plugins the tests use."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.mavsdk: Any = None
        self.system: Any = None

    async def connect(self, timeout_s: float = 30.0) -> MavsdkClient:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.geofence import GeofenceAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self.mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await self.mavsdk.add_any_connection(self.url)
        self.system = await self.mavsdk.first_autopilot(timeout_s=timeout_s)
        if self.system is None:
            raise TimeoutError(f"no autopilot on {self.url} within {timeout_s} s")
        self.telemetry = TelemetryAsync(self.system)
        self.action = ActionAsync(self.system)
        self.offboard = OffboardAsync(self.system)
        self.param = ParamAsync(self.system)
        self.geofence = GeofenceAsync(self.system)
        return self

    async def close(self) -> None:
        if self.mavsdk is not None:
            for plugin in ("telemetry", "action", "offboard", "param", "geofence"):
                p = getattr(self, plugin, None)
                if p is not None and hasattr(p, "destroy"):
                    p.destroy()
            self.mavsdk.destroy()
            self.mavsdk = None

    async def wait_for(self, subscription: str, predicate: Any, timeout_s: float) -> Any:
        """First value of ``telemetry.subscribe_<subscription>()`` satisfying ``predicate`` (TimeoutError otherwise)."""

        async def _wait() -> Any:
            async for value in getattr(self.telemetry, f"subscribe_{subscription}")():
                if predicate(value):
                    return value

        return await asyncio.wait_for(_wait(), timeout_s)

    async def position_ned(self) -> tuple[float, float, float]:
        pv = await self.telemetry.position_velocity_ned()
        return (pv.position.north_m, pv.position.east_m, pv.position.down_m)

    async def velocity_ned(self) -> tuple[float, float, float]:
        pv = await self.telemetry.position_velocity_ned()
        return (pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s)

    async def flight_mode_name(self) -> str:
        from mavsdk.plugins.telemetry import FlightMode

        return FlightMode(await self.telemetry.flight_mode()).name


def distance(a: Sequence[float], b: Sequence[float]) -> float:
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b)))


# ---------------------------------------------------------------------------------- pymavlink client
class MavlinkClient:
    """A bare pymavlink peer on the vehicle's API port (what MAVSDK would be), for protocol-level tests."""

    def __init__(self, handle: VehicleHandle, system_id: int = 245, component_id: int = 190) -> None:
        from pymavlink.dialects.v20 import common as mavlink2

        self.m = mavlink2
        self.handle = handle
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", handle.api_port))
        self.vehicle_addr = ("127.0.0.1", handle.api_local_port)
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: Any) -> None:
        self.sock.sendto(msg.pack(self.mav), self.vehicle_addr)
        self.mav.seq = (self.mav.seq + 1) % 256

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.vehicle_addr)

    def recv(self, timeout_s: float) -> list[Any]:
        """Messages received within ``timeout_s`` (wall)."""
        out: list[Any] = []
        deadline = time.monotonic() + timeout_s
        while True:
            left = max(0.0, deadline - time.monotonic())
            r, _, _ = select.select([self.sock], [], [], left)
            if not r:
                return out
            data, _ = self.sock.recvfrom(65535)
            out.extend(m for m in (self.rx.parse_buffer(data) or []) if m.get_type() != "BAD_DATA")

    def wait_for(self, kind: str, timeout_s: float, predicate: Any = None) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for msg in self.recv(min(0.1, max(0.0, deadline - time.monotonic()))):
                if msg.get_type() == kind and (predicate is None or predicate(msg)):
                    return msg
        raise TimeoutError(f"no {kind} within {timeout_s} s")

    def command(self, command: int, *params: float, target_system: int | None = None, timeout_s: float = 5.0) -> Any:
        """COMMAND_LONG to the vehicle; returns its COMMAND_ACK."""
        p = list(params) + [0.0] * (7 - len(params))
        ts = self.handle.system_id if target_system is None else target_system
        self.send(self.m.MAVLink_command_long_message(ts, 1, command, 0, *p))
        return self.wait_for("COMMAND_ACK", timeout_s, lambda a: a.command == command)


class TruthListener:
    """Binds a vehicle's truth port; ``collect`` returns (wall receive time, sim time, HIL_STATE_QUATERNION)."""

    def __init__(self, port: int) -> None:
        from pymavlink.dialects.v20 import common as mavlink2

        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))

    def close(self) -> None:
        self.sock.close()

    def collect(self, duration_s: float) -> list[tuple[float, float, Any]]:
        out: list[tuple[float, float, Any]] = []
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.sock], [], [], 0.05)
            if not r:
                continue
            data, _ = self.sock.recvfrom(65535)
            now = time.monotonic()
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() == "HIL_STATE_QUATERNION":
                    out.append((now, m.time_usec * 1e-6, m))
        return out


class ClockPeer:
    """The orchestrator's side of the lockstep clock channel, for tests: a UDP socket on 127.0.0.1."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = int(self.sock.getsockname()[1])
        self.vehicle_addr: tuple[str, int] | None = None
        self.seq = 0

    def close(self) -> None:
        self.sock.close()

    def _recv(self, timeout_s: float) -> Any:
        from sitl_peg.link.clock import decode

        r, _, _ = select.select([self.sock], [], [], timeout_s)
        if not r:
            return None
        data, addr = self.sock.recvfrom(4096)
        self.vehicle_addr = (addr[0], int(addr[1]))
        return decode(data)

    def wait_hello(self, timeout_s: float = 30.0) -> Any:
        from sitl_peg.link.clock import Hello

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self._recv(max(0.0, deadline - time.monotonic()))
            if isinstance(msg, Hello):
                return msg
        raise TimeoutError(f"no HELLO within {timeout_s} s")

    def send_grant(self, until_us: int, seq: int | None = None, sysid: int = 0) -> int:
        from sitl_peg.link.clock import Grant, encode_grant

        assert self.vehicle_addr is not None, "wait for the HELLO first"
        if seq is None:
            self.seq += 1
            seq = self.seq
        self.sock.sendto(encode_grant(Grant(seq=seq, until_us=until_us, sysid=sysid)), self.vehicle_addr)
        return seq

    def wait_reached(self, seq: int, timeout_s: float = 60.0) -> Any:
        """The REACHED answering grant ``seq`` (HELLOs and older answers are skipped)."""
        from sitl_peg.link.clock import Reached

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self._recv(max(0.0, deadline - time.monotonic()))
            if isinstance(msg, Reached) and msg.seq == seq:
                return msg
        raise TimeoutError(f"no REACHED for grant {seq} within {timeout_s} s")

    def grant(self, until_us: int, timeout_s: float = 60.0) -> Any:
        """Grant up to ``until_us`` and wait for the answer."""
        return self.wait_reached(self.send_grant(until_us), timeout_s)
