"""``sitl-peg bench faults``: robustness figures, measured as a user would meet the faults.

Rows (one table; ``area`` names the measurement):

* ``loss``: the quick mission flown through ``--connect`` against vehicle processes behind a lossy relay
  (:class:`sitl_peg.link.relay.MavlinkRelay`, random loss both ways, or added latency with jitter): whether set-up
  succeeded (parameters, verified geofence, arm, takeoff, offboard), the match outcome, command retries, wall time.
* ``flood``: one vehicle at speed factor 1 with a partner socket on its API port; for each flood (junk from a
  stranger, junk from the partner's own address, 65 kB datagrams of PARAM_REQUEST_LIST, PING floods) the longest
  gap between HEARTBEATs the partner received and the sim rate the vehicle kept, plus what it counted.
* ``sigint``: ``sitl-peg run`` interrupted in each phase (start-up, connect, geofence upload, takeoff, game,
  landing): wall seconds from SIGINT to the process's exit, its exit code, processes left behind.
* ``sigkill``: the orchestrator SIGKILLed mid-game, its stdout a pipe: seconds until the pipe closes (``| tee``
  ends) and processes left after that.
* ``fuzz``: random and mutated MAVLink datagrams into an in-process vehicle: count and crashes.

Aims: a match at 40 % loss finishes; no heartbeat gap over 1.5 s under any flood; exit within 5 s of SIGINT; no
orphan; 10^5 fuzzed datagrams, 0 crashes. The machine is shared: the load during the run is reported.
"""

from __future__ import annotations

import asyncio
import io
import itertools
import os
import random
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import psutil

from sitl_peg.bench import BenchResult
from sitl_peg.orchestrator.processes import free_udp_ports

REPO = Path(__file__).resolve().parents[2]
QUICK = REPO / "missions" / "quick_one_vs_one.toml"
MODEL = REPO / "vehicle_models" / "x500.toml"

#: ``sitl-peg run`` output lines that mark each phase (SIGINT is sent shortly after the line appears)
PHASES: dict[str, str | None] = {
    "start-up": None,
    "connect": "started vehicle processes",
    "geofence": "telemetry rate: done",
    "takeoff": "arm: done",
    "game": "game 1: play",
    "landing": "match:",
}


# ----------------------------------------------------------------------------------------------- processes
def _descendants(pid: int) -> list[int]:
    try:
        return [p.pid for p in psutil.Process(pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def _alive(pids: list[int]) -> list[int]:
    out = []
    for pid in pids:
        try:
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                out.append(pid)
        except psutil.NoSuchProcess:
            pass
    return out


def _run_cmd(mission: Path, log_dir: Path, speed_factor: float = 2.0) -> list[str]:
    return [sys.executable, "-m", "sitl_peg.cli", "run", str(mission), "--speed-factor", repr(speed_factor),
            "--log-dir", str(log_dir)]  # fmt: skip


def _wait_for_line(proc: subprocess.Popen[bytes], marker: str | None, timeout_s: float, lines: list[str]) -> bool:
    """Read the process's output until a line holds ``marker`` (None: wait 0.3 s); False on timeout or EOF."""
    if marker is None:
        time.sleep(0.3)
        return True
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    deadline = time.monotonic() + timeout_s
    buf = b""
    while time.monotonic() < deadline:
        r, _, _ = select.select([fd], [], [], 0.2)
        if not r:
            continue
        chunk = os.read(fd, 65536)
        if not chunk:
            return False
        buf += chunk
        *done, buf = buf.replace(b"\r", b"\n").split(b"\n")
        for raw in done:
            line = raw.decode("utf-8", "replace")
            lines.append(line)
            if marker in line:
                return True
    return False


def _drain(proc: subprocess.Popen[bytes], lines: list[str]) -> threading.Thread:
    """Keep reading the pipe in a thread so a full pipe never blocks the child."""

    def run() -> None:
        assert proc.stdout is not None
        for raw in iter(proc.stdout.readline, b""):
            lines.append(raw.decode("utf-8", "replace").rstrip())

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def sigint_in_phase(phase: str, mission: Path = QUICK, timeout_s: float = 180.0) -> dict[str, Any]:
    """Start ``sitl-peg run``, SIGINT it in ``phase`` (see PHASES); seconds to exit, exit code, processes left."""
    marker = PHASES[phase]
    with tempfile.TemporaryDirectory(prefix="sitl-peg-bench-") as tmp:
        proc = subprocess.Popen(_run_cmd(mission, Path(tmp)), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=REPO)
        lines: list[str] = []
        seen = _wait_for_line(proc, marker, timeout_s, lines)
        time.sleep(0.2)
        family = _descendants(proc.pid)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _drain(proc, lines)
        try:
            rc: int | None = proc.wait(timeout=60.0)
        except subprocess.TimeoutExpired:
            rc = None
        exit_s = time.monotonic() - t0
        if rc is None:
            proc.kill()
            proc.wait()
        time.sleep(0.5)
        left = _reap(family)
        logs = list(Path(tmp).glob("*.mcap"))
        intact = None
        if logs:
            from sitl_peg.recorder.reader import scan

            intact = scan(logs[0]).intact
        return {"phase": phase, "reached": seen, "exit_s": exit_s, "rc": rc, "left": len(left), "log_closed": intact,
                "tail": lines[-5:]}  # fmt: skip


def _reap(family: list[int]) -> list[int]:
    """The processes of ``family`` still alive (the orphans counted), each then killed so the bench leaves none."""
    left = _alive(family)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return left


def sigkill_orchestrator(mission: Path = QUICK, timeout_s: float = 180.0) -> dict[str, Any]:
    """SIGKILL ``sitl-peg run`` mid-game with its stdout a pipe: seconds until the pipe closes (every writer gone,
    so ``| tee`` ends) and the processes left after that."""
    with tempfile.TemporaryDirectory(prefix="sitl-peg-bench-") as tmp:
        proc = subprocess.Popen(_run_cmd(mission, Path(tmp)), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=REPO)
        lines: list[str] = []
        seen = _wait_for_line(proc, PHASES["game"], timeout_s, lines)
        family = _descendants(proc.pid)
        t0 = time.monotonic()
        proc.kill()
        assert proc.stdout is not None
        fd = proc.stdout.fileno()
        closed_s = None
        while time.monotonic() - t0 < 30.0:
            r, _, _ = select.select([fd], [], [], 0.5)
            if r and not os.read(fd, 65536):
                closed_s = time.monotonic() - t0
                break
        proc.wait()
        time.sleep(1.0)
        left = _reap(family)
        return {"reached": seen, "processes": len(family), "pipe_closed_s": closed_s, "left": len(left)}


# ----------------------------------------------------------------------------------------------- loss
async def _lossy_match(loss: float, latency_s: float, speed_factor: float, seed: int) -> dict[str, Any]:
    from sitl_peg.faults import parse_cli_fault
    from sitl_peg.link.relay import MavlinkRelay
    from sitl_peg.mission import load_mission
    from sitl_peg.orchestrator.api import run_match_async
    from sitl_peg.orchestrator.processes import VehicleLaunch, VehicleProcesses

    m = load_mission(QUICK)
    faults = []
    if loss > 0:
        faults.append(parse_cli_fault(f"link_loss:loss={loss}"))
    if latency_s > 0:
        faults.append(parse_cli_fault(f"link_latency:latency_s={latency_s},jitter_s={latency_s / 2}"))
    relays = [await MavlinkRelay(free_udp_ports(1)[0], faults=faults, seed=[seed, i]).start() for i in range(len(m.vehicles))]
    launches = [
        VehicleLaunch(v.name, v.airframe_path, i, m.home.lat_deg, m.home.lon_deg, m.home.alt_m_amsl, speed_factor,
                      start_ned_m=(3.0 * i, -2.0, 0.0), truth_port=None, api_port=relays[i].vehicle_side_port)
        for i, v in enumerate(m.vehicles)
    ]  # fmt: skip
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="sitl-peg-bench-") as tmp, VehicleProcesses(output_dir=Path(tmp)) as procs:
        procs.start(launches)
        for i, v in enumerate(m.vehicles):
            relays[i].vehicle_addr = ("127.0.0.1", procs.processes[v.name].launch.local_port)
        try:
            r = await run_match_async(m, connect=[x.mavsdk_url for x in relays], speed_factor=speed_factor, log_dir=tmp,
                                      quiet=True, handle_signals=False, connect_timeout_s=60.0,
                                      output=io.StringIO())  # fmt: skip
        finally:
            for x in relays:
                x.close()
    setup_ok = bool(r.vehicles)  # per-vehicle statistics exist once the match loop has started
    return {
        "setup_ok": setup_ok,
        "finished": bool(r.scoreboard.get("is_over")) and not r.aborted,
        "end": r.end_reason[:60],
        "retries": sum(int(v.get("command_retries", 0)) for v in r.vehicles.values()),
        "wall_s": time.monotonic() - t0,
        "lost_up": sum(x.stats.uplink_lost for x in relays),
        "lost_down": sum(x.stats.downlink_lost for x in relays),
    }


def lossy_match(loss: float, latency_s: float = 0.0, speed_factor: float = 2.0, seed: int = 1) -> dict[str, Any]:
    return asyncio.run(_lossy_match(loss, latency_s, speed_factor, seed))


# ----------------------------------------------------------------------------------------------- floods
def flood(kind: str, duration_s: float = 5.0, rate_hz: float = 10000.0) -> dict[str, Any]:
    """One vehicle (speed factor 1) under a flood of ``kind``; the partner socket counts heartbeats."""
    import json

    from pymavlink.dialects.v20 import common as m

    api = free_udp_ports(1)[0]
    with tempfile.TemporaryDirectory(prefix="sitl-peg-bench-") as tmp:
        err = open(Path(tmp) / "vehicle.err", "w")
        cmd = [sys.executable, "-m", "sitl_peg.cli", "vehicle", "--model", str(MODEL), "--api-port", str(api),
               "--local-port", "0", "--gcs-port", "0"]  # fmt: skip
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, cwd=REPO)
        try:
            assert proc.stdout is not None
            ready = json.loads(proc.stdout.readline())
            target = ("127.0.0.1", int(ready["api_local_port"]))
            partner = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            partner.bind(("127.0.0.1", api))
            partner.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            stranger.bind(("127.0.0.1", 0))
            mav = m.MAVLink(None, srcSystem=245, srcComponent=190)
            rng = random.Random(7)
            junk = [rng.randbytes(rng.randint(20, 280)) for _ in range(64)]
            payload = {
                "none": (None, []),
                "junk (stranger)": (stranger, junk),
                "junk (partner)": (partner, junk),
                "param list 65 kB (partner)": (partner, [m.MAVLink_param_request_list_message(1, 1).pack(mav) * 4600]),
                "ping (partner)": (partner, [m.MAVLink_ping_message(1, 1, 0, 0).pack(mav) * 20]),
            }[kind]
            sender, datagrams = payload
            rx = m.MAVLink(None)
            rx.robust_parsing = True
            beats: list[tuple[float, int]] = []  # (wall, time_boot_ms of the newest telemetry)
            last_ms = 0
            t0 = time.monotonic()
            next_send = t0
            sent = 0
            period = 1.0 / rate_hz if "65 kB" not in kind else 1.0 / 50.0
            while time.monotonic() - t0 < duration_s:
                now = time.monotonic()
                while sender is not None and next_send <= now and sent < rate_hz * duration_s:
                    try:
                        sender.sendto(datagrams[sent % len(datagrams)], target)
                    except OSError:
                        pass
                    sent += 1
                    next_send += period
                r, _, _ = select.select([partner], [], [], 0.0005)
                while r:
                    try:
                        data = partner.recv(65535)
                    except BlockingIOError:
                        break
                    for msg in rx.parse_buffer(data) or []:
                        t = msg.get_type()
                        if t == "HEARTBEAT":
                            beats.append((time.monotonic(), last_ms))
                        elif t == "LOCAL_POSITION_NED":
                            last_ms = msg.time_boot_ms
                    r, _, _ = select.select([partner], [], [], 0)
            wall = time.monotonic() - t0
            gaps = [b[0] - a[0] for a, b in itertools.pairwise(beats)]
            edges = [beats[0][0] - t0] if beats else [wall]
            if beats:
                edges.append(t0 + wall - beats[-1][0])
            sim_rate = (beats[-1][1] - beats[0][1]) / 1000.0 / (beats[-1][0] - beats[0][0]) if len(beats) > 1 else float("nan")
            partner.close()
            stranger.close()
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            err.close()
        summary: dict[str, Any] = {}
        for line in reversed((Path(tmp) / "vehicle.err").read_text().splitlines()):
            if line.startswith("{") and '"exit"' in line:
                summary = json.loads(line)
                break
    rej = summary.get("rejects", {})
    return {
        "flood": kind,
        "sent": sent,
        "heartbeats": len(beats),
        "max_gap_s": max(gaps + edges) if beats else float("nan"),
        "sim_rate": sim_rate,
        "dropped": sum(int(rej.get(k, 0)) for k in ("foreign_sender", "flood_dropped", "bad_data", "replies_dropped")),
        "warning_lines": summary.get("warning_lines"),
    }


# ----------------------------------------------------------------------------------------------- fuzz
def fuzz(count: int, seed: int = 11) -> dict[str, Any]:
    """``count`` datagrams (random bytes, mutated valid frames) into an in-process vehicle; crashes counted."""
    from pymavlink.dialects.v20 import common as m

    from sitl_peg.airframe import load_airframe
    from sitl_peg.vehicle import Vehicle, VehicleConfig

    v = Vehicle(VehicleConfig(load_airframe(MODEL), api_port=free_udp_ports(1)[0], local_port=0, gcs_port=0))
    ep = v.link.links[0].endpoint
    tx = m.MAVLink(None, srcSystem=245, srcComponent=190)
    rng = random.Random(seed)
    valid = [
        m.MAVLink_command_long_message(1, 1, c, 0, *[rng.uniform(-1e3, 1e3) for _ in range(7)]).pack(tx)
        for c in (400, 22, 21, 176, 511, 179, 420, 246)
    ] + [
        m.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0, *[rng.uniform(-50, 50) for _ in range(11)]).pack(tx),
        m.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 3.0, 9).pack(tx),
        m.MAVLink_mission_count_message(1, 1, 4, 1).pack(tx),
        m.MAVLink_param_request_list_message(1, 1).pack(tx),
    ]
    crashes = 0
    t0 = time.monotonic()
    try:
        for i in range(count):
            if i % 2:
                data = rng.randbytes(rng.randint(1, 300))
            else:
                raw = bytearray(rng.choice(valid))
                for _ in range(rng.randint(0, 4)):
                    raw[rng.randrange(len(raw))] = rng.randrange(256)
                data = bytes(raw[: rng.randint(1, len(raw))])
            try:
                v.link.handle_datagram(ep, data, v.t_s, time.monotonic())
                if i % 50 == 0:
                    v.step(time.monotonic())
            except Exception:  # noqa: BLE001 - counted: the figure is how many got through
                crashes += 1
    finally:
        v.close()
    return {"datagrams": count, "crashes": crashes, "wall_s": time.monotonic() - t0, "rejects": v.counters.total()}


# ----------------------------------------------------------------------------------------------- the table
def _load() -> float:
    return os.getloadavg()[0]


def run(quick: bool = False) -> BenchResult:
    rows: list[dict[str, Any]] = []
    load0 = _load()
    losses = [(0.0, 0.0), (0.2, 0.0), (0.4, 0.0), (0.0, 0.05)]
    for loss, lat in losses:
        r = lossy_match(loss, lat)
        rows.append({"area": "loss", "case": f"loss {loss:.0%}" + (f" latency {lat * 1e3:.0f}±{lat * 500:.0f} ms" if lat else ""),
                     "ok": r["finished"], "value": r["wall_s"], "unit": "s wall",
                     "detail": f"set-up {'ok' if r['setup_ok'] else 'FAILED'}; {r['end']}; retries {r['retries']}; "
                               f"lost up/down {r['lost_up']}/{r['lost_down']}"})  # fmt: skip
    for kind in ("none", "junk (stranger)", "junk (partner)", "param list 65 kB (partner)", "ping (partner)"):
        f = flood(kind, duration_s=3.0 if quick else 6.0)
        rows.append({"area": "flood", "case": kind, "ok": f["max_gap_s"] <= 1.5, "value": f["max_gap_s"],
                     "unit": "s max heartbeat gap",
                     "detail": f"sent {f['sent']}, sim rate {f['sim_rate']:.2f}x, dropped {f['dropped']}, "
                               f"warning lines {f['warning_lines']}"})  # fmt: skip
    phases = ("start-up", "geofence", "game") if quick else tuple(PHASES)
    for phase in phases:
        s = sigint_in_phase(phase)
        rows.append({"area": "sigint", "case": phase, "ok": s["exit_s"] <= 5.0 and s["left"] == 0 and s["reached"],
                     "value": s["exit_s"], "unit": "s to exit",
                     "detail": f"rc {s['rc']}, processes left {s['left']}, log closed {s['log_closed']}"})  # fmt: skip
    k = sigkill_orchestrator()
    rows.append({"area": "sigkill", "case": "orchestrator mid-game", "ok": k["left"] == 0 and k["pipe_closed_s"] is not None,
                 "value": k["pipe_closed_s"] if k["pipe_closed_s"] is not None else float("nan"), "unit": "s until the pipe closes",
                 "detail": f"{k['processes']} child processes, {k['left']} left"})  # fmt: skip
    n = 10_000 if quick else 100_000
    z = fuzz(n)
    rows.append({"area": "fuzz", "case": f"{n} datagrams", "ok": z["crashes"] == 0, "value": float(z["crashes"]),
                 "unit": "crashes", "detail": f"{z['rejects']} rejects counted, {z['wall_s']:.1f} s"})  # fmt: skip
    return BenchResult(
        area="faults",
        title="faults: loss, floods, exits, orphans, fuzzing (measured, shared machine)",
        rows=rows,
        summary={"all_aims_met": all(r["ok"] for r in rows), "load_1min_start": load0, "load_1min_end": _load(),
                 "cpus": os.cpu_count()},  # fmt: skip
        notes=["exit and gap figures are wall seconds on a shared machine: compare with the load figures"],
    )
