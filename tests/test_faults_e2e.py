"""End to end, as a user meets them: a whole match on signed links, a match through 40 % packet loss, the
mission's [[faults]] on both fleets, Ctrl-C in each phase, SIGKILL of the orchestrator, a vehicle dying while
the others land. Real vehicle processes, real MAVSDK, generous wall-clock bounds (the machine is shared)."""

from __future__ import annotations

import json
import socket
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m

from sitl_peg.bench.faults import lossy_match, sigint_in_phase, sigkill_orchestrator
from sitl_peg.mission import MISSIONS_DIR, parse_mission
from sitl_peg.orchestrator import run_match
from sitl_peg.orchestrator.sinks import NullSink, StatusChanged
from sitl_peg.recorder.reader import FlightLog, scan

pytestmark = pytest.mark.slow

QUICK = MISSIONS_DIR / "quick_one_vs_one.toml"


def _mission(faults: list[dict[str, Any]] | None = None, **tables: Any) -> Any:
    d = tomllib.loads(QUICK.read_text())
    if faults:
        d["faults"] = faults
    d.update(tables)
    return parse_mission(d, source="test mission", base_dir=MISSIONS_DIR)


def _vehicle_exit(log_dir: Path, name: str) -> dict[str, Any]:
    for path in log_dir.glob(f"*_{name}.vehicle.log"):
        for line in reversed(path.read_text().splitlines()):
            if line.startswith("{") and '"exit"' in line:
                return json.loads(line)
    return {}


def test_a_whole_match_flies_signed_and_strangers_are_rejected(tmp_path: Path) -> None:
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    mav = m.MAVLink(None, srcSystem=42, srcComponent=190)
    sent: dict[str, int] = {}

    def meddle(loop: Any, t_s: float) -> None:
        if sent:
            return
        fleet = loop.fleet
        for name, proc in fleet.processes.processes.items():
            arm = m.MAVLink_command_long_message(0, 0, m.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
            stranger.sendto(arm, ("127.0.0.1", proc.launch.local_port))  # at the vehicle, from a stranger's port
            stranger.sendto(arm, ("127.0.0.1", fleet.relays[name].vehicle_side_port))  # at the relay, unsigned
            sent[name] = 1

    key = tmp_path / "key"
    key.write_text("a passphrase only this test knows\n")
    try:
        result = run_match(QUICK, speed_factor=4, log_dir=tmp_path, quiet=True, signing_key_file=key, tick_hook=meddle)
    finally:
        stranger.close()
    assert sent and not result.aborted, result.end_reason
    assert result.signed and result.scoreboard["is_over"]
    for name in ("pursuer", "evader"):
        relay = result.vehicles[name]["relay"]
        assert relay["uplink_datagrams"] > 50 and relay["downlink_datagrams"] > 200
        assert relay["foreign"] >= 1
        rejects = _vehicle_exit(tmp_path, name)["rejects"]
        assert rejects["foreign_sender"] >= 1 and rejects["unsigned"] == 0 and rejects["bad_signature"] == 0
    log = FlightLog(result.log_path)
    assert any("MAVLink 2 signing on every vehicle link" in x.message for _, x in log.messages("/events"))


def test_a_match_through_40_percent_packet_loss_finishes() -> None:
    r = lossy_match(0.4, speed_factor=2.0, seed=3)
    assert r["setup_ok"], r
    assert r["finished"], r
    assert r["lost_up"] > 50 and r["lost_down"] > 200


def test_mission_faults_act_at_their_time_on_the_sitl_fleet_and_scoring_follows_the_rules(tmp_path: Path) -> None:
    faults = [
        {"vehicle": "evader", "kind": "wind", "wind_ned_mps": [1.5, 0.0, 0.0], "gust_mps": 0.5},
        {"vehicle": "pursuer", "kind": "link_latency", "latency_s": 0.02, "jitter_s": 0.01},
        {"vehicle": "pursuer", "kind": "guidance_stall", "at_s": 0.0, "duration_s": 1000.0},
        {"vehicle": "evader", "kind": "process_kill", "at_s": 0.0},
    ]
    result = run_match(_mission(faults), speed_factor=4, log_dir=tmp_path, quiet=True)
    assert result.aborted and result.faults[0]["kind"] == "vehicle_lost" and result.faults[0]["vehicle"] == "evader"
    started = {(e["kind"], e["vehicle"]) for e in result.injected_faults if e["edge"] == "start"}
    assert started == {("wind", "evader"), ("link_latency", "pursuer"), ("guidance_stall", "pursuer"),
                       ("process_kill", "evader")}  # fmt: skip
    assert all(e["t_s"] >= e["scheduled_s"] for e in result.injected_faults)
    texts = [x.message for _, x in FlightLog(result.log_path).messages("/events")]
    assert any("fault process_kill on evader at 0 s: started" in t for t in texts)
    assert any("pursuer: landed and disarmed" in t for t in texts)
    assert _vehicle_exit(tmp_path, "pursuer")["faults"]["downlink"]["delayed"] > 100  # the vehicle applied its latency


def test_mission_faults_repeat_exactly_on_the_direct_fleet() -> None:
    faults = [
        {"vehicle": "evader", "kind": "wind", "wind_ned_mps": [2.0, -1.0, 0.0], "gust_mps": 1.0, "gust_time_s": 0.5},
        {"vehicle": "pursuer", "kind": "gnss_noise", "sigma_m": 0.3},
        {"vehicle": "pursuer", "kind": "motor_degradation", "motor": 3, "efficiency": 0.8},
        {"vehicle": "evader", "kind": "motor_failure", "motor": 2, "at_s": 4.0, "duration_s": 0.2},
        {"vehicle": "pursuer", "kind": "guidance_stall", "at_s": 4.5, "duration_s": 0.5},
    ]
    mission = _mission(faults)
    finals = []

    class Last(NullSink):
        def __init__(self) -> None:
            self.truth: dict[str, Any] = {}
            self.modes: list[tuple[float, str, str]] = []

        def on_truth(self, ev: Any) -> None:
            self.truth[ev.vehicle] = ev.state.position_ned_m.copy()

        def on_status(self, ev: StatusChanged) -> None:
            self.modes.append((ev.t_s, ev.vehicle, ev.health.flight_mode))

    for _ in range(2):
        sink = Last()
        r = run_match(mission, fleet="direct", speed_factor=float("inf"), record=False, quiet=True, sinks=(sink,))
        finals.append((r.scoreboard, sink.truth, sink.modes, [(e["t_s"], e["text"]) for e in r.injected_faults]))
    (s1, t1, m1, e1), (s2, t2, m2, e2) = finals
    assert s1 == s2 and m1 == m2 and e1 == e2
    for name in t1:
        assert np.array_equal(t1[name], t2[name])
    assert any("motor_failure on evader" in text and "ended" in text for _, text in e1), e1


@pytest.mark.parametrize("phase", ["start-up", "geofence", "takeoff", "landing"])
def test_ctrl_c_ends_the_run_quickly_in_every_phase(phase: str) -> None:
    r = sigint_in_phase(phase)
    assert r["reached"], r["tail"]
    assert r["exit_s"] < 15.0, r  # aim 5 s; the shared machine gets room (bench faults reports the figure)
    # 130: the run handled Ctrl-C; -SIGINT: it came while Python was still importing, before any handler existed
    assert r["rc"] == 130 or (phase == "start-up" and r["rc"] == -2), r
    assert r["left"] == 0, r
    if phase != "start-up":
        assert r["log_closed"], r


def test_sigkill_of_the_orchestrator_leaves_no_process_and_closes_its_pipe() -> None:
    r = sigkill_orchestrator()
    assert r["reached"] and r["processes"] >= 4  # two vehicles, two guidance workers
    assert r["pipe_closed_s"] is not None and r["pipe_closed_s"] < 15.0, r
    assert r["left"] == 0, r


def test_a_vehicle_dying_during_the_final_landing_is_not_waited_for(tmp_path: Path) -> None:
    fleet_ref: dict[str, Any] = {}

    class KillOnLand(NullSink):
        def on_status(self, ev: StatusChanged) -> None:
            fleet = fleet_ref.get("fleet")
            if fleet is not None and ev.vehicle == "evader" and ev.health.flight_mode == "LAND" and "killed" not in fleet_ref:
                fleet_ref["killed"] = ev.t_s
                fleet.processes.kill("evader")

    def remember(loop: Any, t_s: float) -> None:
        fleet_ref["fleet"] = loop.fleet

    result = run_match(_mission(), speed_factor=4, log_dir=tmp_path, quiet=True, tick_hook=remember, sinks=(KillOnLand(),))
    assert "killed" in fleet_ref
    assert result.wall_duration_s < 60.0  # the 60 s sim landing timeout at speed 4 is 15 s wall: never waited out
    texts = [x.message for _, x in FlightLog(result.log_path).messages("/events")]
    assert any("pursuer: landed and disarmed" in t for t in texts)
    assert not any("landing: not done" in t for t in texts)
    assert sum("MAVSDK" in t for t in texts) < 30  # repeated MAVSDK warnings are summarised, not thousands
    assert scan(result.log_path).intact
