"""``sitl-peg bench vehicle``: cost and timing of vehicle processes, paced and lockstep.

Rows (one per configuration, all measured in one run so the ratios compare):

* ``fleet N``: N vehicle processes at speed factor 1 (250 Hz physics, every telemetry stream at its default
  rate), each with its own ``Mavsdk`` instance, armed, taken off and held in OFFBOARD by 50 Hz
  ``set_position_ned`` calls (the sync native call, as the orchestrator makes it). Measured over a window
  after take-off: real-time factor (sim seconds of the vehicle's ATTITUDE_QUATERNION stamps per wall second),
  CPU per vehicle process (psutil user+sys over the window / wall; 100 % = one core), setpoint latency.
* ``components K=1``: one vehicle at speed factor 1 flown over pymavlink (OFFBOARD, 50 Hz setpoints, every
  stream at its rate) with ``--profile-components``: CPU milliseconds per simulated second for physics,
  cascade, commander, link input, streams (encode + send) and the loop (the rest of the process CPU:
  select/sleep, wake-ups, pacing). The accounting itself adds about 2 us per step.
* ``max speed``: one hovering vehicle at an unreachable speed factor (1000): the real-time factor it reaches
  is the largest speed factor it sustains alone, and its CPU per simulated second. ``sim_s_per_cpu_s`` is the
  real-time factor it would reach with a core to itself (on a shared machine the wall-clock figure is lower).
* ``lockstep G``: one hovering vehicle in lockstep, granted G physics steps at a time as fast as the bench's
  clock loop can (no pacing): simulated seconds per wall second and CPU per simulated second, with the
  component split.
* ``in-process``: the step loop without any process, socket wait or other load: microseconds per step and CPU
  per simulated second per component (warm caches; the floor of what the process rows can reach).
  ``in-process, Python reference`` is the same loop with the physics step and the cascade in their Python
  references instead of the compiled kernels (the same trajectory, bit for bit).

Latency method: the bench encodes a sequence number in each setpoint's yaw (yaw_deg = (seq mod 3600) / 10),
notes CLOCK_MONOTONIC just before the MAVSDK call, and the vehicle (``--setpoint-log``) notes the kernel's
arrival time of the datagram (same clock) and when its loop acted on it; the setpoint acts at the physics step
due at its arrival.

CPU is process CPU time, not wall time, because the machine is shared: the load during the run is reported.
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
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil

from sitl_peg.bench import BenchResult
from sitl_peg.orchestrator.processes import free_udp_ports

REPO = Path(__file__).resolve().parents[2]
MODEL = REPO / "vehicle_models" / "x500.toml"
COMPONENTS = ("physics_s", "cascade_s", "commander_s", "link_input_s", "streams_s")
STEP_US = 4000


def _free_port() -> int:
    return free_udp_ports(1)[0]


def _busy_fraction() -> tuple[int, int]:
    """(busy, total) jiffies of all CPUs so far, from /proc/stat (0, 0 where unavailable)."""
    try:
        with open("/proc/stat") as fh:
            parts = [int(x) for x in fh.readline().split()[1:]]
    except OSError:
        return 0, 0
    idle = parts[3] + (parts[4] if len(parts) > 4 else 0)
    return sum(parts) - idle, sum(parts)


def _vehicle_cmd(api: int, speed_factor: float, extra: list[str]) -> list[str]:
    return [
        sys.executable, "-m", "sitl_peg.cli", "vehicle", "--model", str(MODEL), "--speed-factor", repr(speed_factor),
        "--api-port", str(api), "--local-port", "0", "--gcs-port", "0", *extra,
    ]  # fmt: skip


def _start(instance: int, speed_factor: float, tmp: Path, extra: list[str]) -> tuple[subprocess.Popen[str], int, Path]:
    api = _free_port()
    log = tmp / f"setpoints-{instance}.jsonl"
    cmd = _vehicle_cmd(api, speed_factor, ["--instance", str(instance), "--setpoint-log", str(log), *extra])
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    r, _, _ = select.select([proc.stdout], [], [], 30.0)
    line = proc.stdout.readline() if r else ""
    if not line.startswith("{"):
        proc.kill()
        raise RuntimeError(f"vehicle {instance} did not start: {proc.stderr.read() if proc.stderr else ''}")
    return proc, api, log


def _stop(proc: subprocess.Popen[str]) -> dict[str, Any]:
    proc.terminate()
    try:
        _, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    for line in reversed((err or "").splitlines()):
        if line.startswith("{") and '"exit"' in line:
            return dict(json.loads(line))
    return {}


def _component_row(summary: dict[str, Any], cpu_s: float, sim_s: float) -> dict[str, float]:
    """CPU ms per simulated second per component; 'loop' is the rest of the process CPU."""
    comp = summary.get("components_cpu_s") or {}
    if not comp or sim_s <= 0:
        return {}
    out = {f"{k[:-2]}_ms_per_sim_s": 1e3 * float(comp.get(k, 0.0)) / sim_s for k in COMPONENTS}
    out["loop_ms_per_sim_s"] = 1e3 * max(0.0, cpu_s - sum(float(comp.get(k, 0.0)) for k in COMPONENTS)) / sim_s
    return out


async def _fleet(n: int, window_s: float, tmp: Path) -> dict[str, Any]:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import PositionNedYaw

    procs = [_start(i, 1.0, tmp, []) for i in range(n)]
    sdks: list[Any] = []
    try:
        vehicles = []
        for i, (_, api, _) in enumerate(procs):
            sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
            sdks.append(sdk)
            await sdk.add_any_connection(f"udpin://127.0.0.1:{api}")
            system = await sdk.first_autopilot(timeout_s=30.0)
            if system is None:
                raise RuntimeError(f"vehicle {i}: no heartbeat")
            vehicles.append((TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)))
        for tel, act, off in vehicles:
            async for ok in tel.subscribe_health_all_ok():
                if ok:
                    break
            await act.arm()
            await off.set_position_ned(PositionNedYaw(0.0, 0.0, -2.0, 0.0))
            await off.start()
        await asyncio.sleep(3.0)  # take-off transient
        sends: list[dict[int, float]] = [{} for _ in range(n)]
        ps = [psutil.Process(p.pid) for p, _, _ in procs]
        cpu0 = [sum(p.cpu_times()[:2]) for p in ps]
        stamps0 = [(await tel.attitude_quaternion()).timestamp_us for tel, _, _ in vehicles]
        wall0 = time.monotonic()
        seq = 0
        period = 1.0 / 50.0
        next_t = wall0
        while time.monotonic() - wall0 < window_s:
            seq += 1
            yaw_deg = (seq % 3600) / 10.0
            for i, (_, _, off) in enumerate(vehicles):
                sp = PositionNedYaw(0.0, 0.0, -2.0, yaw_deg)
                sends[i][seq % 3600] = time.monotonic()
                off._plugin.set_position_ned(sp)  # the non-blocking sync call
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
        wall = time.monotonic() - wall0
        cpu = [(sum(p.cpu_times()[:2]) - c0) / wall * 100.0 for p, c0 in zip(ps, cpu0, strict=True)]
        stamps1 = [(await tel.attitude_quaternion()).timestamp_us for tel, _, _ in vehicles]
        rtf = [(s1 - s0) * 1e-6 / wall for s0, s1 in zip(stamps0, stamps1, strict=True)]
    finally:
        for sdk in sdks:
            sdk.destroy()
        summaries = [_stop(p) for p, _, _ in procs]
    arrive: list[float] = []
    acted: list[float] = []
    for i, (_, _, log) in enumerate(procs):
        seen: set[int] = set()
        for line in log.read_text().splitlines():
            rec = json.loads(line)
            key = int(round(math.degrees(rec["yaw_rad"]) * 10.0)) % 3600
            if key in sends[i] and key not in seen:
                seen.add(key)
                d = rec["recv_monotonic_s"] - sends[i][key]
                if 0 <= d < 1.0:
                    arrive.append(d)
                    acted.append(rec.get("acted_monotonic_s", rec["recv_monotonic_s"]) - sends[i][key])
    arr = np.array(arrive) * 1e6 if arrive else np.array([math.nan])
    act = np.array(acted) * 1e6 if acted else np.array([math.nan])
    wakes = [s.get("wakes", 0) / max(s.get("wall_time_s", math.nan), 1e-9) for s in summaries]
    return {
        "config": f"fleet {n}",
        "vehicles": n,
        "speed_factor": 1.0,
        "real_time_factor": float(np.mean(rtf)),
        "cpu_per_vehicle_pct": float(np.mean(cpu)),
        "cpu_max_vehicle_pct": float(np.max(cpu)),
        "wakes_per_wall_s": float(np.mean(wakes)),
        "setpoints": int(sum(len(s) for s in sends)),
        "latency_p50_us": float(np.percentile(arr, 50)),
        "latency_p99_us": float(np.percentile(arr, 99)),
        "acted_p50_us": float(np.percentile(act, 50)),
        "overruns": int(sum(s.get("overruns", 0) for s in summaries)),
    }


class _PymavlinkPeer:
    """A minimal GCS on the vehicle's API port (what MAVSDK would be), cheap enough not to disturb a bench."""

    def __init__(self, api_port: int) -> None:
        from pymavlink.dialects.v20 import common as m

        self.m = m
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(("127.0.0.1", api_port))
        self.sock.setblocking(False)
        self.mav = m.MAVLink(None, srcSystem=245, srcComponent=190)
        self.addr: tuple[str, int] | None = None

    def send(self, msg: Any) -> None:
        assert self.addr is not None
        self.sock.sendto(msg.pack(self.mav), self.addr)
        self.mav.seq = (self.mav.seq + 1) % 256

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.m.MAVLink_command_long_message(1, 1, cmd, 0, *p))

    def setpoint(self) -> None:
        self.send(self.m.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0x9F8, 0, 0, -2.5, 0, 0, 0, 0, 0, 0, 0, 0))

    def drain(self) -> int:
        n = 0
        while True:
            try:
                self.sock.recv(65535)
                n += 1
            except BlockingIOError:
                return n

    def close(self) -> None:
        self.sock.close()


def _paced_pymavlink(speed_factor: float, window_s: float, setpoint_hz: float, config: str, extra: list[str]) -> dict[str, Any]:
    """One vehicle flown over pymavlink: arm, take off, OFFBOARD on a setpoint stream; measured over a window."""
    api = _free_port()
    peer = _PymavlinkPeer(api)
    cmd = _vehicle_cmd(api, speed_factor, ["--param", "COM_DISARM_PRFLT=-1", *extra])
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        ready = json.loads(proc.stdout.readline())
        peer.addr = ("127.0.0.1", int(ready["api_local_port"]))
        peer.command(400, 1.0)
        peer.command(22, *([math.nan] * 7))
        ps = psutil.Process(proc.pid)
        period = 1.0 / setpoint_hz
        t0 = time.monotonic()
        next_sp = t0
        offboard_at = t0 + min(3.0, window_s / 4)
        measure_at = offboard_at + 1.0
        cpu0 = wall0 = 0.0
        measuring = offboard_sent = False
        while time.monotonic() < measure_at + window_s:
            now = time.monotonic()
            if now >= next_sp:
                peer.setpoint()
                next_sp += period
            if not offboard_sent and now >= offboard_at:
                peer.command(176, 129, 6, 0)
                offboard_sent = True
            if not measuring and now >= measure_at:
                cpu0 = sum(ps.cpu_times()[:2])
                wall0 = now
                measuring = True
            select.select([peer.sock], [], [], max(0.0, min(next_sp, measure_at + window_s) - time.monotonic()))
            peer.drain()
        wall = time.monotonic() - wall0
        cpu = sum(ps.cpu_times()[:2]) - cpu0
    finally:
        summary = _stop(proc)
        peer.close()
    sim_s = float(summary.get("sim_time_s", math.nan))
    total_wall = float(summary.get("wall_time_s", math.nan))
    row: dict[str, Any] = {
        "config": config,
        "vehicles": 1,
        "speed_factor": speed_factor,
        "real_time_factor": float(summary.get("real_time_factor", math.nan)),
        "cpu_per_vehicle_pct": 100.0 * cpu / wall,
        "cpu_ms_per_sim_s": 1e3 * float(summary.get("cpu_time_s", math.nan)) / sim_s,
        "sim_s_per_cpu_s": sim_s / float(summary.get("cpu_time_s", math.nan)),
        "wakes_per_wall_s": float(summary.get("wakes", 0)) / total_wall,
        "overruns": int(summary.get("overruns", 0)),
    }
    row.update(_component_row(summary, float(summary.get("cpu_time_s", math.nan)), sim_s))
    return row


def _lockstep(grant_steps: int, window_s: float, profile: bool) -> dict[str, Any]:
    """One hovering vehicle granted ``grant_steps`` at a time, as fast as this loop can."""
    from sitl_peg.link.clock import Grant, Hello, Reached, decode, encode_grant

    api = _free_port()
    peer = _PymavlinkPeer(api)
    clock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    clock.bind(("127.0.0.1", 0))
    extra = ["--lockstep-port", str(clock.getsockname()[1]), "--param", "COM_DISARM_PRFLT=-1"]
    if profile:
        extra.append("--profile-components")
    proc = subprocess.Popen(_vehicle_cmd(api, 1.0, extra), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seq = 0
    try:
        assert proc.stdout is not None
        ready = json.loads(proc.stdout.readline())
        peer.addr = ("127.0.0.1", int(ready["api_local_port"]))
        r, _, _ = select.select([clock], [], [], 30.0)
        data, vaddr = clock.recvfrom(4096)
        if not r or not isinstance(decode(data), Hello):
            raise RuntimeError("lockstep vehicle sent no HELLO")
        t_us = 0

        def grant(until_us: int) -> Reached:
            nonlocal seq
            seq += 1
            clock.sendto(encode_grant(Grant(seq=seq, until_us=until_us)), vaddr)
            while True:
                rr, _, _ = select.select([clock], [], [], 30.0)
                if not rr:
                    raise RuntimeError(f"no REACHED for grant {seq}")
                msg = decode(clock.recvfrom(4096)[0])
                if isinstance(msg, Reached) and msg.seq == seq:
                    return msg

        peer.command(400, 1.0)
        peer.command(22, *([math.nan] * 7))
        time.sleep(0.05)  # the commands are served while sim time waits
        while t_us < 4_000_000:  # take off: 4 s of sim time
            t_us += 25 * STEP_US
            grant(t_us)
            peer.drain()
        ps = psutil.Process(proc.pid)
        cpu0 = sum(ps.cpu_times()[:2])
        wall0 = time.monotonic()
        t0_us = t_us
        grants = 0
        while time.monotonic() - wall0 < window_s:
            t_us += grant_steps * STEP_US
            grant(t_us)
            grants += 1
            if grants % 8 == 0:
                peer.drain()
        wall = time.monotonic() - wall0
        cpu = sum(ps.cpu_times()[:2]) - cpu0
        sim_s = (t_us - t0_us) * 1e-6
    finally:
        summary = _stop(proc)
        clock.close()
        peer.close()
    row: dict[str, Any] = {
        "config": f"lockstep {grant_steps}" + (" profiled" if profile else ""),
        "vehicles": 1,
        "real_time_factor": sim_s / wall,
        "cpu_per_vehicle_pct": 100.0 * cpu / wall,
        "cpu_ms_per_sim_s": 1e3 * cpu / sim_s,
        "sim_s_per_cpu_s": sim_s / cpu,
        "grants_per_wall_s": grants / wall,
    }
    total_sim = float(summary.get("sim_time_s", math.nan))
    row.update(_component_row(summary, float(summary.get("cpu_time_s", math.nan)), total_sim))
    return row


def _in_process(steps: int, python_reference: bool = False) -> dict[str, Any]:
    """The step loop alone (warm): microseconds per step and CPU ms per sim second per component; with
    ``python_reference`` the physics step and the cascade run their Python references."""
    from sitl_peg.airframe import load_airframe
    from sitl_peg.autopilot.control import ControlCascade
    from sitl_peg.physics import QuadrotorPhysics
    from sitl_peg.vehicle import Vehicle, VehicleConfig

    QuadrotorPhysics.reference_python = ControlCascade.reference_python = python_reference

    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    api = int(peer.getsockname()[1])
    v = Vehicle(VehicleConfig(load_airframe(MODEL), api_port=api, local_port=0, gcs_port=0), profile_components=True)
    try:
        v.commander.arm(0.0)
        v.commander.takeoff(0.0, None)
        for _ in range(1500):
            v.step()
        comp = v.stats.components
        assert comp is not None
        for k in COMPONENTS:
            setattr(comp, k, 0.0)
        c0 = time.thread_time()
        t0 = time.perf_counter()
        done = 0
        while done < steps:
            v._run_steps(5, 0.0)  # the 50 Hz streams' batch
            done += 5
            peer.setblocking(False)
            try:
                while True:
                    peer.recv(65535)
            except BlockingIOError:
                pass
        cpu = time.thread_time() - c0
        wall = time.perf_counter() - t0
        us = wall / done * 1e6
        sim_s = done * STEP_US * 1e-6
        summary = {"components_cpu_s": comp.as_dict()}
    finally:
        QuadrotorPhysics.reference_python = ControlCascade.reference_python = False
        v.close()
        peer.close()
    row: dict[str, Any] = {
        "config": "in-process, Python reference" if python_reference else "in-process",
        "vehicles": 1,
        "step_us": us,
        "cpu_per_vehicle_pct": 100.0 * cpu / sim_s,  # at K = 1 if nothing else ran
        "real_time_factor": sim_s / wall,
        "cpu_ms_per_sim_s": 1e3 * cpu / sim_s,
    }
    row.update(_component_row(summary, cpu, sim_s))
    return row


def run(quick: bool) -> BenchResult:
    window = 4.0 if quick else 12.0
    fleet_sizes = (1, 3) if quick else (1, 3, 5)
    rows: list[dict[str, Any]] = []
    load0 = os.getloadavg()
    busy0 = _busy_fraction()
    with tempfile.TemporaryDirectory(prefix="sitl-peg-bench-") as d:
        tmp = Path(d)
        # process rows without MAVSDK first: the MAVSDK instances of the fleet rows keep threads in this process
        rows.append(_in_process(2000 if quick else 10000))
        rows.append(_in_process(2000 if quick else 10000, python_reference=True))
        rows.append(_paced_pymavlink(1000.0, window, 50.0, "max speed", []))
        rows.append(_lockstep(5, window / 2 if quick else window, profile=False))
        rows.append(_lockstep(25, window / 2 if quick else window, profile=False))
        rows.append(_lockstep(25, window / 2 if quick else window, profile=True))
        rows.append(_paced_pymavlink(1.0, window, 50.0, "components K=1", ["--profile-components"]))
        for n in fleet_sizes:
            rows.append(asyncio.run(_fleet(n, window, tmp)))
    busy1 = _busy_fraction()
    load1 = os.getloadavg()
    busy = (busy1[0] - busy0[0]) / max(1, busy1[1] - busy0[1])
    one = next(r for r in rows if r["config"] == "fleet 1")
    top = next(r for r in rows if r["config"] == "max speed")
    ls5 = next(r for r in rows if r["config"] == "lockstep 5")
    ls25 = next(r for r in rows if r["config"] == "lockstep 25")
    compiled = next(r for r in rows if r["config"] == "in-process")
    reference = next(r for r in rows if r["config"] == "in-process, Python reference")
    return BenchResult(
        area="vehicle",
        title="vehicle processes: CPU per vehicle, real-time factors, lockstep rate, CPU per sim second per component",
        rows=rows,
        summary={
            "cpu_per_vehicle_pct_at_k1": one["cpu_per_vehicle_pct"],
            "max_speed_factor_alone": top["real_time_factor"],
            "max_speed_factor_per_core": top["sim_s_per_cpu_s"],
            "lockstep_sim_s_per_wall_s_5_step_grants": ls5["real_time_factor"],
            "lockstep_sim_s_per_wall_s_25_step_grants": ls25["real_time_factor"],
            "lockstep_cpu_ms_per_sim_s_25_step_grants": ls25["cpu_ms_per_sim_s"],
            "in_process_step_us": compiled["step_us"],
            "in_process_step_us_python_reference": reference["step_us"],
            "in_process_speedup_of_compiled_kernels": reference["step_us"] / compiled["step_us"],
            "setpoint_latency_p50_us": one["latency_p50_us"],
            "setpoint_latency_p99_us": one["latency_p99_us"],
            "meets_3pct_per_vehicle_at_k1": bool(one["cpu_per_vehicle_pct"] <= 3.0),
            "meets_50x_alone": bool(top["real_time_factor"] >= 50.0),
            "meets_50x_per_core": bool(top["sim_s_per_cpu_s"] >= 50.0),
            "machine_busy_fraction": busy,
        },
        notes=[
            (
                "CPU: psutil user+sys of each vehicle process over the window / wall time (100 % = one core); "
                "ms_per_sim_s: process CPU per simulated second (loop = process CPU not in a component)."
            ),
            (
                "Latency: CLOCK_MONOTONIC before the set_position_ned call -> the kernel's arrival time at the vehicle's "
                "socket (latency_*) and -> the loop acting on it at the step due then (acted_p50_us)."
            ),
            (
                f"Load on this machine: 1-min load average {load0[0]:.1f} before, {load1[0]:.1f} after; all CPUs "
                f"{100 * busy:.0f} % busy during the run (this bench included), {os.cpu_count()} CPUs."
            ),
        ],
    )
