"""A ground station sees every vehicle of a match (``sitl-peg run --gcs``), and ``sitl-peg fleet`` starts standalone
vehicles on PX4's multi-instance ports that MAVSDK flies, and stops them on Ctrl-C."""

from __future__ import annotations

import asyncio
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest
from pymavlink.dialects.v20 import common as m
from vehicle_helpers import REPO, X500, MavsdkClient

from sitl_peg.autopilot.commander import FlightMode
from sitl_peg.fleet_launcher import parse_gcs
from sitl_peg.mission import MISSIONS_DIR

pytestmark = pytest.mark.slow

QUICK = MISSIONS_DIR / "quick_one_vs_one.toml"


class GcsListener:
    """A UDP socket where vehicles' GCS links send (what QGroundControl on 14550 would be): HEARTBEATs by sysid."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = int(self.sock.getsockname()[1])
        self.modes: dict[int, set[int]] = {}
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        rx = m.MAVLink(None)
        rx.robust_parsing = True
        while not self._stop:
            r, _, _ = select.select([self.sock], [], [], 0.1)
            if not r:
                continue
            data, _ = self.sock.recvfrom(65535)
            for msg in rx.parse_buffer(data) or []:
                if msg.get_type() == "HEARTBEAT" and msg.autopilot == m.MAV_AUTOPILOT_PX4:
                    self.modes.setdefault(msg.get_srcSystem(), set()).add(msg.custom_mode)

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2.0)
        self.sock.close()


def test_parse_gcs() -> None:
    assert parse_gcs("127.0.0.1:14550") == ("127.0.0.1", 14550)
    assert parse_gcs("none") is None
    for bad in ("14550", "host:", "host:70000", "host:x"):
        with pytest.raises(ValueError, match="--gcs"):
            parse_gcs(bad)


def test_a_ground_station_sees_every_vehicle_of_a_match(tmp_path: Path) -> None:
    gcs = GcsListener()
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "sitl_peg.cli", "run", str(QUICK), "--fleet", "sitl", "--speed-factor", "3",
             "--quiet", "--log-dir", str(tmp_path), "--gcs", f"127.0.0.1:{gcs.port}"],
            cwd=REPO, capture_output=True, text=True, timeout=240,
        )  # fmt: skip
    finally:
        gcs.close()
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert sorted(gcs.modes) == [1, 2]  # pursuer and evader, both on the one ground-station port
    for sysid, modes in gcs.modes.items():
        assert FlightMode.OFFBOARD.custom_mode in modes, f"sysid {sysid} never seen in OFFBOARD during the match"


def _free_base(count: int) -> int:
    """A port base with ``count`` consecutive free UDP ports."""
    for _ in range(200):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            base = int(s.getsockname()[1])
        if base + count >= 65000:
            continue
        socks = []
        try:
            for p in range(base, base + count):
                t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(t)
                t.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise RuntimeError("no run of free UDP ports")


def test_fleet_starts_n_vehicles_on_multi_instance_ports_and_stops_them(tmp_path: Path) -> None:
    api, local, gcs_local = _free_base(2), _free_base(2), _free_base(2)
    gcs = GcsListener()
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl_peg.cli", "fleet", "2", "--model", str(X500), "--speed-factor", "4",
         "--api-port-base", str(api), "--local-port-base", str(local), "--gcs-local-port-base", str(gcs_local),
         "--gcs", f"127.0.0.1:{gcs.port}", "--log-dir", str(tmp_path)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    lines: list[str] = []
    assert proc.stdout is not None
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)  # type: ignore[union-attr]
    reader.start()
    try:
        deadline = time.monotonic() + 60
        while len([x for x in lines if "MAVSDK udpin://" in x]) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
            assert proc.poll() is None, "".join(lines)
        urls = re.findall(r"udpin://0\.0\.0\.0:(\d+)", "".join(lines))
        pids = [int(x) for x in re.findall(r"pid (\d+)", "".join(lines))]
        assert urls == [str(api), str(api + 1)] and len(pids) == 2

        async def fly() -> list[int]:
            sysids = []
            for port in urls:
                c = await MavsdkClient(f"udpin://127.0.0.1:{port}").connect()
                try:
                    sysids.append(await c.system.get_system_id())
                    await c.wait_for("health_all_ok", bool, 20.0)
                    await c.action.arm()
                    await c.action.takeoff()
                    await c.wait_for("in_air", bool, 30.0)
                finally:
                    await c.close()
            return sysids

        assert asyncio.run(asyncio.wait_for(fly(), 120.0)) == [1, 2]
        t0 = time.monotonic()
        while sorted(gcs.modes) != [1, 2] and time.monotonic() - t0 < 10:
            time.sleep(0.1)
        assert sorted(gcs.modes) == [1, 2]
    finally:
        gcs.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # Ctrl-C
        proc.wait(timeout=60)
        reader.join(timeout=5)
    text = "".join(lines)
    assert proc.returncode == 0, text[-2000:]
    assert "sitl-peg fleet: stopped" in text
    for pid in pids:
        assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE


def test_fleet_refuses_bad_options() -> None:
    for args in (["0", "--model", str(X500)], ["2", "--model", "nope.toml"], ["2", "--model", str(X500), "--gcs", "x"]):
        proc = subprocess.run([sys.executable, "-m", "sitl_peg.cli", "fleet", *args], cwd=REPO, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and "sitl-peg fleet:" in proc.stderr
