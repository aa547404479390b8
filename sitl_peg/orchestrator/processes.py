"""Vehicle processes: start one ``sitl-peg vehicle`` per mission vehicle on free UDP ports, watch them,
and stop them cleanly (SIGTERM, then SIGKILL for stragglers) on every exit path.

Why processes are started the way they are:

- ``start_new_session=True``: a terminal Ctrl-C goes to the foreground process group; the vehicles must
  not die with it, because the orchestrator still has to land them.
- ``PR_SET_PDEATHSIG`` (Linux): if the orchestrator itself is SIGKILLed, the kernel sends SIGTERM to
  each vehicle, so no simulator is left running in the background.
- Every port (MAVSDK API link, the vehicle's own bind port, the GCS link and the truth stream) is
  chosen free at start, so several runs and test suites can share one machine.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO


class FleetError(RuntimeError):
    """A vehicle process could not be started or died; the message names the vehicle."""


def free_udp_ports(count: int, host: str = "127.0.0.1") -> list[int]:
    """``count`` distinct UDP ports that were free a moment ago (all held open together, then released)."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    socks: list[socket.socket] = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((host, 0))
            socks.append(s)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass(frozen=True)
class VehicleLaunch:
    """Everything needed to start one vehicle process (PX4 multi-instance SITL conventions)."""

    name: str
    airframe_path: Path
    instance: int  # sysid = instance + 1
    home_lat_deg: float
    home_lon_deg: float
    home_alt_m_amsl: float
    speed_factor: float
    start_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    params: tuple[tuple[str, float], ...] = ()
    api_port: int = 0  # where MAVSDK listens (udpin) and the vehicle sends to; 0 = pick a free one
    local_port: int = 0
    gcs_port: int | None = 0  # where the GCS link sends (QGC: 14550); 0 = pick a free one; None = no GCS link
    gcs_local_port: int = 0
    gcs_host: str = "127.0.0.1"  # the ground station's host
    truth_port: int | None = 0  # None = no truth stream; 0 = pick a free one
    lockstep_port: int | None = None  # the orchestrator's clock socket port (lockstep); None = paced by speed_factor
    extra_args: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.instance < 0 or self.instance > 253:
            raise ValueError(f"vehicle {self.name!r}: instance must be in 0..253, got {self.instance}")
        if not (self.speed_factor > 0):
            raise ValueError(f"vehicle {self.name!r}: speed_factor must be > 0, got {self.speed_factor}")

    def with_free_ports(self) -> VehicleLaunch:
        want = [self.api_port, self.local_port, -1 if self.gcs_port is None else self.gcs_port, self.gcs_local_port]
        if self.truth_port is not None:
            want.append(self.truth_port)
        fresh = iter(free_udp_ports(sum(1 for p in want if p == 0)))
        chosen = [p if p != 0 else next(fresh) for p in want]
        return VehicleLaunch(
            **{
                **self.__dict__,
                "api_port": chosen[0],
                "local_port": chosen[1],
                "gcs_port": chosen[2] if self.gcs_port is not None else None,
                "gcs_local_port": chosen[3],
                "truth_port": chosen[4] if self.truth_port is not None else None,
            }
        )

    def command(self, python: str = sys.executable) -> list[str]:
        """The ``sitl-peg vehicle`` command line for this launch (ports must be chosen already)."""
        if 0 in (self.api_port, self.local_port, self.gcs_port, self.gcs_local_port) or self.truth_port == 0:
            raise ValueError(f"vehicle {self.name!r}: choose ports first (with_free_ports)")
        x, y, z = self.start_ned_m
        cmd = [
            python, "-m", "sitl_peg.cli", "vehicle",
            "--model", str(self.airframe_path),
            "--instance", str(self.instance),
            "--speed-factor", repr(float(self.speed_factor)),
            "--home-lat", repr(float(self.home_lat_deg)),
            "--home-lon", repr(float(self.home_lon_deg)),
            "--home-alt", repr(float(self.home_alt_m_amsl)),
            "--bind", "127.0.0.1",
            "--api-port", str(self.api_port),
            "--local-port", str(self.local_port),
            "--gcs-port", str(0 if self.gcs_port is None else self.gcs_port),
            "--gcs-local-port", str(self.gcs_local_port),
            "--gcs-host", self.gcs_host,
            f"--start-ned={x!r},{y!r},{z!r}",
        ]  # fmt: skip
        if self.truth_port is not None:
            cmd += ["--truth-port", str(self.truth_port)]
        if self.lockstep_port is not None:
            cmd += ["--lockstep-port", str(self.lockstep_port)]
        for name, value in self.params:
            cmd += ["--param", f"{name}={value!r}"]
        cmd += list(self.extra_args)
        return cmd

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://127.0.0.1:{self.api_port}"


def _parent_death_signal(parent_pid: int) -> Callable[[], None]:
    """The child's code between fork and exec: die with the orchestrator (Linux only, else no-op), also when the
    orchestrator died before the signal was armed."""

    def arm() -> None:
        try:
            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
        except OSError:
            pass
        if os.getppid() != parent_pid:
            os._exit(1)

    return arm


@dataclass
class VehicleProcess:
    """A started vehicle process and where its output goes."""

    launch: VehicleLaunch
    popen: subprocess.Popen[bytes]
    output_path: Path | None
    _output: IO[bytes] | None = field(default=None, repr=False)

    @property
    def pid(self) -> int:
        return int(self.popen.pid)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def output_tail(self, max_chars: int = 2000) -> str:
        if self.output_path is None or not self.output_path.exists():
            return ""
        data = self.output_path.read_bytes()[-max_chars:]
        return data.decode("utf-8", "replace")

    def failure_message(self) -> str:
        code = self.popen.poll()
        tail = self.output_tail()
        return (
            f"vehicle {self.launch.name!r} (pid {self.pid}) exited with code {code}"
            + (f"; last output:\n{tail}" if tail else "")
        )


class VehicleProcesses:
    """The vehicle processes of one run. Use as a context manager; ``stop()`` is idempotent."""

    def __init__(self, output_dir: Path | None = None, python: str = sys.executable) -> None:
        self.output_dir = output_dir
        self.python = python
        self.processes: dict[str, VehicleProcess] = {}

    def start(self, launches: Sequence[VehicleLaunch], output_stem: str = "vehicle") -> dict[str, VehicleProcess]:
        """Start every vehicle (ports picked now). Raises FleetError naming a vehicle that exits at once."""
        for launch in launches:
            if launch.name in self.processes:
                raise FleetError(f"vehicle {launch.name!r} started twice")
            chosen = launch.with_free_ports()
            out_path: Path | None = None
            out: IO[bytes] | None = None
            if self.output_dir is not None:
                self.output_dir.mkdir(parents=True, exist_ok=True)
                out_path = self.output_dir / f"{output_stem}_{launch.name}.vehicle.log"
                out = open(out_path, "wb")
            popen = subprocess.Popen(
                chosen.command(self.python),
                stdin=subprocess.DEVNULL,
                stdout=out if out is not None else subprocess.DEVNULL,
                stderr=subprocess.STDOUT if out is not None else subprocess.DEVNULL,
                start_new_session=True,
                preexec_fn=_parent_death_signal(os.getpid()) if sys.platform.startswith("linux") else None,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
            self.processes[launch.name] = VehicleProcess(chosen, popen, out_path, out)
        return dict(self.processes)

    def check_alive(self) -> None:
        """Raise FleetError for the first vehicle process that has exited."""
        for proc in self.processes.values():
            if not proc.alive():
                raise FleetError(proc.failure_message())

    def dead(self) -> list[str]:
        return [name for name, p in self.processes.items() if not p.alive()]

    def kill(self, name: str) -> None:
        """SIGKILL one vehicle (fault injection in tests; the orchestrator must cope)."""
        self.processes[name].popen.kill()

    def stop(self, timeout_s: float = 3.0) -> dict[str, int | None]:
        """SIGTERM all, wait up to ``timeout_s`` wall seconds, SIGKILL stragglers. Returns exit codes."""
        for proc in self.processes.values():
            if proc.alive():
                try:
                    proc.popen.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + timeout_s
        for proc in self.processes.values():
            remaining = max(0.0, deadline - time.monotonic())
            try:
                proc.popen.wait(timeout=remaining)
            except subprocess.TimeoutExpired:
                proc.popen.kill()
                proc.popen.wait(timeout=5.0)
        for proc in self.processes.values():
            if proc._output is not None and not proc._output.closed:
                proc._output.close()
        return {name: p.popen.returncode for name, p in self.processes.items()}

    def __enter__(self) -> VehicleProcesses:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def shutdown_process_pool(pool: ProcessPoolExecutor, join_s: float) -> None:
    """Shut ``pool`` down without waiting for queued work, then give each worker process ``join_s`` to exit
    before killing it: a worker stuck in a solve never holds the caller's exit."""
    procs = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        p.join(timeout=join_s)
        if p.is_alive():
            p.kill()
            p.join(timeout=join_s)
