"""Pure parts of fault injection and link security: fault specs (mission file and CLI), the loss/burst/latency
decisions, the wind model, the signing relay over loopback, the held-back-lines summary."""

from __future__ import annotations

import asyncio
import random
import socket
import statistics
import tomllib
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as m

from sitl_peg.faults import LinkDirection, VehicleFaults, make_rng, parse_cli_fault, parse_fault
from sitl_peg.link import signing as sg
from sitl_peg.link.relay import MavlinkRelay
from sitl_peg.mission import MISSIONS_DIR, MissionError, parse_mission
from sitl_peg.orchestrator.sitl_fleet import RepeatLimiter
from sitl_peg.physics.disturbances import WindModel


def _quick(**tables: Any) -> dict[str, Any]:
    d = tomllib.loads((MISSIONS_DIR / "quick_one_vs_one.toml").read_text())
    d.update(tables)
    return d


@pytest.mark.parametrize(
    ("fault", "field", "words"),
    [
        ({"vehicle": "ghost", "kind": "wind", "gust_mps": 1.0}, "faults[0].vehicle", "no vehicle 'ghost'"),
        ({"vehicle": "evader", "kind": "wind", "loss": 0.2}, "faults[0].loss", "not a parameter of kind 'wind'"),
        ({"vehicle": "evader", "kind": "link_loss", "loss": 1.5}, "faults[0].loss", "out of range"),
        ({"vehicle": "evader", "kind": "process_kill", "duration_s": 2.0}, "faults[0].duration_s", "does not come back"),
        ({"vehicle": "evader", "kind": "link_latency", "direction": "sideways", "latency_s": 0.1}, "faults[0].direction", "must be one of"),
        ({"vehicle": "evader", "kind": "motor_failure", "motor": 5}, "faults[0].motor", "out of range"),
    ],
)
def test_a_wrong_fault_names_file_field_and_reason(fault: dict[str, Any], field: str, words: str) -> None:
    with pytest.raises(MissionError) as err:
        parse_mission(_quick(faults=[fault]), source="m.toml", base_dir=MISSIONS_DIR)
    assert err.value.source == "m.toml" and err.value.field == field and words in err.value.reason


def test_faults_and_security_round_trip_through_the_mission_file() -> None:
    faults = [{"vehicle": "evader", "kind": "wind", "wind_ned_mps": [1, 2, 0], "gust_mps": 0.5},
              {"vehicle": "pursuer", "kind": "link_loss", "loss": 0.2, "at_s": 3.0, "duration_s": 2.0}]  # fmt: skip
    mission = parse_mission(_quick(faults=faults, security={"signing": True}), source="m", base_dir=MISSIONS_DIR)
    again = parse_mission(tomllib.loads(mission.to_toml()), source="again", base_dir=MISSIONS_DIR)
    assert again.faults == mission.faults and again.security.enabled
    for f in mission.faults:
        assert parse_cli_fault(f.to_cli(), vehicle=f.vehicle) == f
    with pytest.raises(MissionError, match="security.signing_key_file"):
        parse_mission(_quick(security={"signing_key_file": "no/such/key"}), source="m", base_dir=MISSIONS_DIR)


def test_loss_bursts_and_latency_have_the_asked_statistics() -> None:
    loss = LinkDirection([parse_fault({"vehicle": "v", "kind": "link_loss", "loss": 0.3})], make_rng([1]))
    outcomes = [loss.decide(1.0) for _ in range(20000)]
    assert abs(sum(o is None for o in outcomes) / 20000 - 0.3) < 0.02
    bursty = LinkDirection([parse_fault({"vehicle": "v", "kind": "link_loss", "burst_rate": 0.01, "burst_length": 8})],
                           make_rng([2]))  # fmt: skip
    runs, run = [], 0
    for _ in range(50000):
        if bursty.decide(1.0) is None:
            run += 1
        elif run:
            runs.append(run)
            run = 0
    assert 6.0 < statistics.mean(runs) < 10.5
    lat = LinkDirection([parse_fault({"vehicle": "v", "kind": "link_latency", "latency_s": 0.1, "jitter_s": 0.05,
                                      "at_s": 2.0, "duration_s": 1.0})], make_rng([3]))  # fmt: skip
    assert lat.decide(1.0) == 0.0 and lat.decide(3.5) == 0.0
    delays = [lat.decide(2.5) for _ in range(2000)]
    assert all(d is not None and 0.1 <= d <= 0.15 for d in delays)
    outage = LinkDirection([parse_fault({"vehicle": "v", "kind": "link_outage", "at_s": 1.0, "duration_s": 1.0})], make_rng([4]))
    assert outage.decide(0.5) == 0.0 and outage.decide(1.5) is None and outage.decide(2.0) == 0.0


def test_same_seed_same_draws_and_directions_are_separate() -> None:
    spec = parse_fault({"vehicle": "v", "kind": "link_loss", "loss": 0.5, "direction": "uplink"})
    a, b = VehicleFaults([spec], [7, 0]), VehicleFaults([spec], [7, 0])
    assert [a.uplink.decide(1.0) for _ in range(200)] == [b.uplink.decide(1.0) for _ in range(200)]
    assert all(a.downlink.decide(1.0) == 0.0 for _ in range(100))


def test_wind_gusts_have_the_asked_spread_and_correlation_time() -> None:
    w = WindModel((3.0, 0.0, 0.0), gust_mps=1.0, gust_time_s=0.5, rng=random.Random(5))
    xs = [w.step(0.004)[0] for _ in range(200000)]
    assert abs(statistics.mean(xs) - 3.0) < 0.1
    assert 0.85 < statistics.pstdev(xs) < 1.15
    lag = 125  # 0.5 s: correlation exp(-1)
    mu = statistics.mean(xs)
    num = sum((xs[i] - mu) * (xs[i + lag] - mu) for i in range(0, len(xs) - lag, 7))
    den = sum((xs[i] - mu) ** 2 for i in range(0, len(xs) - lag, 7))
    assert 0.25 < num / den < 0.5
    assert WindModel((1.0, 2.0, 3.0), 0.0, 1.0, random.Random(1)).step(0.004) == (1.0, 2.0, 3.0)


def test_relay_signs_for_the_client_and_checks_and_strips_for_the_vehicle() -> None:
    key = bytes(range(32))

    async def main() -> None:
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.bind(("127.0.0.1", 0))
        client.setblocking(False)
        vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        vehicle.bind(("127.0.0.1", 0))
        vehicle.setblocking(False)
        relay = await MavlinkRelay(client.getsockname()[1], key=key, vehicle_addr=vehicle.getsockname()).start()
        loop = asyncio.get_running_loop()
        mav = m.MAVLink(None, srcSystem=245, srcComponent=190)
        try:
            hb = m.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav)
            client.sendto(hb, ("127.0.0.1", relay.client_side_port))
            data = await asyncio.wait_for(loop.sock_recv(vehicle, 65535), 5.0)
            frames, _ = sg.split_frames(data)
            assert len(frames) == 1 and sg.Verifier(key).check(frames[0])  # signed on the way to the vehicle
            vmav = m.MAVLink(None, srcSystem=1, srcComponent=1)
            signed = sg.Signer(key).sign(m.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(vmav))
            assert signed is not None
            vehicle.sendto(signed + hb, ("127.0.0.1", relay.vehicle_side_port))  # one signed frame, one unsigned
            data = await asyncio.wait_for(loop.sock_recv(client, 65535), 5.0)
            msgs = m.MAVLink(None).parse_buffer(data)
            assert [x.get_type() for x in msgs] == ["HEARTBEAT"] and msgs[0].get_srcSystem() == 1
            assert not sg.split_frames(data)[0][0].signed  # stripped for MAVSDK
            assert relay.stats.rejected_frames == 1
            stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            stranger.sendto(hb, ("127.0.0.1", relay.client_side_port))
            stranger.close()
            await asyncio.sleep(0.05)
            assert relay.stats.foreign == 1
        finally:
            relay.close()
            client.close()
            vehicle.close()

    asyncio.run(main())


def test_repeated_lines_are_summarised_once_at_the_end() -> None:
    r = RepeatLimiter(burst=3)
    admitted = [r.admit("MAVSDK: Sending message failed") for _ in range(5200)]
    assert sum(a is not None for a in admitted) == 3
    assert r.summary().startswith("5197 repeated MAVSDK lines were held back: 5197 x 'MAVSDK: Sending message failed'")
    assert RepeatLimiter().summary() == ""


def test_run_refuses_an_unreadable_signing_key_at_the_door(tmp_path: Any, capsys: Any) -> None:
    from sitl_peg.orchestrator.cli import main

    empty = tmp_path / "empty.key"
    empty.write_text("")
    for key, words in ((tmp_path / "missing.key", "cannot read"), (empty, "the file is empty")):
        rc = main([str(MISSIONS_DIR / "quick_one_vs_one.toml"), "--signing-key", str(key), "--log-dir", str(tmp_path / "logs")])
        err = capsys.readouterr().err
        assert rc == 2 and words in err and "Traceback" not in err
    assert not (tmp_path / "logs").exists()
