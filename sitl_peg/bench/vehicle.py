"""``sitl-peg bench vehicle``: cost and timing of vehicle processes flown through MAVSDK.

Rows (one per configuration):

* ``fleet N``: N vehicle processes at speed factor 1 (250 Hz physics, default 50 Hz telemetry), each with
  its own ``Mavsdk`` instance, armed, taken off and held in OFFBOARD by 50 Hz ``set_position_ned`` calls
  (the sync native call, as the orchestrator makes it). Measured over a window after take-off:
  real-time factor (sim seconds of the vehicle's ATTITUDE_QUATERNION stamps per wall second), CPU per
  vehicle process (psutil user+sys over the window / wall; 100 % = one core) and setpoint latency.
* ``max speed``: one hovering vehicle at an unreachable speed factor (1000), commanded over pymavlink:
  the real-time factor it reaches is the largest speed factor it can sustain.
* ``in-process step``: microseconds of one 250 Hz step (commander + cascade + physics + battery + link).

Latency method: the bench encodes a sequence number in each setpoint's yaw (yaw_deg = (seq mod 3600) / 10),
notes CLOCK_MONOTONIC just before the MAVSDK call, and the vehicle (``--setpoint-log``) notes
CLOCK_MONOTONIC when its select() loop picks the datagram up; both clocks are the same kernel clock.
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


def _free_port() -> int:
    return free_udp_ports(1)[0]


def _start(instance: int, speed_factor: float, tmp: Path, extra: list[str]) -> tuple[subprocess.Popen[str], int, Path]:
    api = _free_port()
    log = tmp / f"setpoints-{instance}.jsonl"
    cmd = [
        sys.executable, "-m", "sitl_peg.cli", "vehicle", "--model", str(MODEL), "--instance", str(instance),
        "--speed-factor", repr(speed_factor), "--api-port", str(api), "--local-port", "0", "--gcs-port", "0",
        "--setpoint-log", str(log), *extra,
    ]  # fmt: skip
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
            return json.loads(line)
    return {}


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
                off._plugin.set_position_ned(sp)  # the non-blocking sync call (notes §9)
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
        wall = time.monotonic() - wall0
        cpu = [(sum(p.cpu_times()[:2]) - c0) / wall * 100.0 for p, c0 in zip(ps, cpu0)]
        stamps1 = [(await tel.attitude_quaternion()).timestamp_us for tel, _, _ in vehicles]
        rtf = [(s1 - s0) * 1e-6 / wall for s0, s1 in zip(stamps0, stamps1)]
    finally:
        for sdk in sdks:
            sdk.destroy()
        summaries = [_stop(p) for p, _, _ in procs]
    lat: list[float] = []
    for i, (_, _, log) in enumerate(procs):
        seen: set[int] = set()
        for line in log.read_text().splitlines():
            rec = json.loads(line)
            key = int(round(math.degrees(rec["yaw_rad"]) * 10.0)) % 3600
            if key in sends[i] and key not in seen:
                seen.add(key)
                d = rec["recv_monotonic_s"] - sends[i][key]
                if 0 <= d < 1.0:
                    lat.append(d)
    arr = np.array(lat) * 1e6 if lat else np.array([math.nan])
    return {
        "config": f"fleet {n}",
        "vehicles": n,
        "speed_factor": 1.0,
        "real_time_factor": float(np.mean(rtf)),
        "cpu_per_vehicle_pct": float(np.mean(cpu)),
        "cpu_max_vehicle_pct": float(np.max(cpu)),
        "setpoints": int(sum(len(s) for s in sends)),
        "latency_p50_us": float(np.percentile(arr, 50)),
        "latency_p99_us": float(np.percentile(arr, 99)),
        "overruns": int(sum(s.get("overruns", 0) for s in summaries)),
    }


def _max_speed(sim_s: float, tmp: Path) -> dict[str, Any]:
    """One hovering vehicle asked for K=1000: the factor reached is the most it sustains."""
    from pymavlink.dialects.v20 import common as m

    api = _free_port()
    cmd = [
        sys.executable, "-m", "sitl_peg.cli", "vehicle", "--model", str(MODEL), "--speed-factor", "1000",
        "--api-port", str(api), "--local-port", "0", "--gcs-port", "0", "--max-sim-time", repr(sim_s),
        "--param", "COM_DISARM_PRFLT=-1",
    ]  # fmt: skip
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", api))
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    mav = m.MAVLink(None, srcSystem=245, srcComponent=190)
    try:
        assert proc.stdout is not None
        ready = json.loads(proc.stdout.readline())
        addr = ("127.0.0.1", int(ready["api_local_port"]))
        for cmd_id, params in ((400, (1, 0, 0, 0, 0, 0, 0)), (22, (math.nan,) * 7)):
            sock.sendto(m.MAVLink_command_long_message(1, 1, cmd_id, 0, *params).pack(mav), addr)
            mav.seq += 1
        # drain telemetry while it runs so the loopback buffers do not fill
        sock.setblocking(False)
        while proc.poll() is None:
            r, _, _ = select.select([sock], [], [], 0.1)
            while r:
                try:
                    sock.recv(65535)
                except BlockingIOError:
                    break
        _, err = proc.communicate(timeout=60)
    finally:
        sock.close()
        if proc.poll() is None:
            proc.kill()
    summary = next((json.loads(x) for x in reversed(err.splitlines()) if '"exit"' in x), {})
    return {
        "config": "max speed",
        "vehicles": 1,
        "speed_factor": 1000.0,
        "real_time_factor": float(summary.get("real_time_factor", math.nan)),
        "cpu_per_vehicle_pct": 100.0 * summary.get("cpu_time_s", math.nan) / max(summary.get("wall_time_s", math.nan), 1e-9),
        "overruns": int(summary.get("overruns", 0)),
    }


def _step_cost(steps: int) -> dict[str, Any]:
    from sitl_peg.airframe import load_airframe
    from sitl_peg.vehicle import Vehicle, VehicleConfig

    v = Vehicle(VehicleConfig(load_airframe(MODEL), api_port=_free_port(), local_port=0, gcs_port=0))
    try:
        v.commander.arm(0.0)
        v.commander.takeoff(0.0, None)
        for _ in range(1500):
            v.step()
        t0 = time.perf_counter()
        for _ in range(steps):
            v.step()
        us = (time.perf_counter() - t0) / steps * 1e6
    finally:
        v.close()
    return {
        "config": "in-process step",
        "vehicles": 1,
        "step_us": us,
        "cpu_per_vehicle_pct": us * 250.0 / 1e4,  # at K = 1, stepping alone
        "real_time_factor": 1e6 / (us * 250.0),  # ceiling if nothing else ran
    }


def run(quick: bool) -> BenchResult:
    window = 4.0 if quick else 12.0
    fleet_sizes = (1, 3) if quick else (1, 3, 5)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="sitl-peg-bench-") as d:
        tmp = Path(d)
        rows.append(_step_cost(2000 if quick else 10000))
        for n in fleet_sizes:
            rows.append(asyncio.run(_fleet(n, window, tmp)))
        rows.append(_max_speed(20.0 if quick else 60.0, tmp))
    one = next(r for r in rows if r["config"] == "fleet 1")
    top = rows[-1]
    return BenchResult(
        area="vehicle",
        title="vehicle processes: real-time factor, CPU per vehicle, setpoint latency (250 Hz physics, 50 Hz telemetry/setpoints)",
        rows=rows,
        summary={
            "cpu_per_vehicle_pct_at_k1": one["cpu_per_vehicle_pct"],
            "setpoint_latency_p50_us": one["latency_p50_us"],
            "setpoint_latency_p99_us": one["latency_p99_us"],
            "max_speed_factor": top["real_time_factor"],
            "meets_5pct_per_vehicle": bool(one["cpu_per_vehicle_pct"] <= 5.0),
            "meets_10x": bool(top["real_time_factor"] >= 10.0),
        },
        notes=[
            "CPU: psutil user+sys of each vehicle process over the window / wall time (100 % = one core).",
            (
                "Latency: CLOCK_MONOTONIC before the MAVSDK set_position_ned call -> when the vehicle's loop picked the "
                "datagram up; sequence number carried in the yaw."
            ),
            f"Load on this machine during the run: {os.getloadavg()[0]:.1f} (1-min load average, {os.cpu_count()} CPUs).",
        ],
    )
