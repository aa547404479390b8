"""Faults the vehicle applies to itself (``sitl-peg vehicle --fault``, a mission's [[faults]]): wind and gusts,
motor degradation and MAV_CMD_INJECT_FAILURE (PX4 semantics, SYS_FAILURE_EN), GNSS noise and dropouts, link loss,
latency and outages per direction; deterministic per seed."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m
from test_link_security import Rig
from vehicle_helpers import X500, free_udp_port

from sitl_peg.airframe import load_airframe
from sitl_peg.autopilot.commander import FlightMode
from sitl_peg.autopilot.params import ParamType
from sitl_peg.faults import FaultError, parse_cli_fault
from sitl_peg.link.autopilot_link import param_to_wire
from sitl_peg.vehicle import Vehicle, VehicleConfig

AIRFRAME = load_airframe(X500)


def _hover(faults: tuple[Any, ...] = (), seed: int = 0, sim_s: float = 8.0) -> Vehicle:
    v = Vehicle(VehicleConfig(AIRFRAME, api_port=free_udp_port(), local_port=0, gcs_port=0, faults=faults, fault_seed=seed))
    v.commander.arm(0.0)
    v.commander.takeoff(0.0, None, 80.0)
    for _ in range(round(sim_s / v.dt_s)):
        v._advance()
    return v


def test_wind_and_gusts_push_the_vehicle_and_repeat_per_seed() -> None:
    wind = (parse_cli_fault("wind:wind_ned_mps=6.0/0.0/0.0,gust_mps=1.5,gust_time_s=1.0"),)
    calm = _hover()
    a, b, c = _hover(wind, seed=1), _hover(wind, seed=1), _hover(wind, seed=2)
    try:
        p0, pa, pb, pc = (np.array(v.physics.kinematics()[0]) for v in (calm, a, b, c))
        assert np.allclose(p0[:2], 0.0, atol=1e-9)
        assert np.linalg.norm(pa[:2]) > 0.05  # the hold fights the wind with a lag
        assert np.array_equal(pa, pb)  # same seed, same gusts, same flight
        assert not np.array_equal(pa, pc)
    finally:
        for v in (calm, a, b, c):
            v.close()


def test_a_degraded_motor_makes_the_vehicle_work_harder() -> None:
    v = _hover((parse_cli_fault("motor_degradation:motor=1,efficiency=0.7,at_s=4.0"),), sim_s=8.0)
    try:
        assert v.physics.motor_efficiency == [0.7, 1.0, 1.0, 1.0]
        assert v.motors[0] > max(v.motors[1:]) + 0.05  # the mixer asks more of the weak motor
        assert v.commander.in_air
    finally:
        v.close()


def test_inject_failure_needs_sys_failure_en_and_a_failed_motor_brings_it_down() -> None:
    r = Rig()
    try:
        r.c.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        r.c.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_NAV_TAKEOFF, 0, *[float("nan")] * 7))
        time.sleep(0.005)
        r.pump(5.0)
        z0 = r.v.physics.kinematics()[0][2]
        assert z0 < -2.0
        inject = m.MAVLink_command_long_message(1, 1, m.MAV_CMD_INJECT_FAILURE, 0, 101, 1, 2, 0, 0, 0, 0)
        r.c.send(inject)
        time.sleep(0.005)
        acks = [x for x in r.pump(0.05) if x.get_type() == "COMMAND_ACK" and x.command == m.MAV_CMD_INJECT_FAILURE]
        assert acks and acks[0].result == m.MAV_RESULT_DENIED  # SYS_FAILURE_EN = 0, as on PX4
        r.c.send(m.MAVLink_param_set_message(1, 1, b"SYS_FAILURE_EN", param_to_wire(1, ParamType.INT32), m.MAV_PARAM_TYPE_INT32))
        r.c.send(inject)
        time.sleep(0.005)
        acks = [x for x in r.pump(0.05) if x.get_type() == "COMMAND_ACK" and x.command == m.MAV_CMD_INJECT_FAILURE]
        assert acks and acks[0].result == m.MAV_RESULT_ACCEPTED
        assert r.v.physics.motor_efficiency[1] == 0.0
        r.pump(2.0)
        assert r.v.physics.kinematics()[0][2] > z0 + 1.0  # a quad with a dead motor cannot hold its altitude
    finally:
        r.close()


def test_gnss_noise_and_dropout_in_the_telemetry_only() -> None:
    r = Rig(faults=(parse_cli_fault("gnss_noise:sigma_m=0.5"), parse_cli_fault("gnss_dropout:at_s=2.0,duration_s=1.0")))
    try:
        got = r.pump(1.5)
        lp = [x for x in got if x.get_type() == "LOCAL_POSITION_NED"]
        spread = np.std([x.x for x in lp])
        assert 0.3 < spread < 0.8  # noisy reports of a vehicle sitting still on the ground
        assert r.v.physics.kinematics()[0][0] == 0.0  # the truth is untouched
        r.pump(2.0 - r.v.t_s)
        during = [x for x in r.pump(0.98) if x.get_type() in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ODOMETRY")]
        assert during == []
        after = [x for x in r.pump(0.6) if x.get_type() == "LOCAL_POSITION_NED"]
        assert len(after) >= 25
        assert any(x.get_type() == "ATTITUDE_QUATERNION" for x in got)
    finally:
        r.close()


def test_uplink_loss_and_downlink_latency_in_sim_time() -> None:
    r = Rig(faults=(parse_cli_fault("link_latency:latency_s=0.2,direction=downlink"),
                    parse_cli_fault("link_outage:at_s=1.0,duration_s=1.0,direction=uplink")))  # fmt: skip
    try:
        r.pump(0.3)
        r.c.send(m.MAVLink_ping_message(1, 7, 0, 0))
        time.sleep(0.005)
        t_sent = r.v.t_s
        t_echo = None
        for _ in range(100):
            if any(x.get_type() == "PING" for x in r.pump(0.02)):
                t_echo = r.v.t_s
                break
        assert t_echo is not None and 0.18 <= t_echo - t_sent <= 0.26
        while r.v.t_s < 1.1:
            r.pump(0.02)
        r.c.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        time.sleep(0.005)
        r.pump(0.5)
        assert not r.v.commander.armed  # lost in the outage
        assert r.v.faults is not None and r.v.faults.uplink.lost >= 1
        while r.v.t_s < 2.1:
            r.pump(0.02)
        r.c.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        time.sleep(0.005)
        r.pump(0.1)
        assert r.v.commander.armed and r.v.commander.mode is FlightMode.HOLD
    finally:
        r.close()


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("boom:at_s=1", "must be one of"),
        ("link_loss:loss=1.5", "loss: must be >= 0 and <= 1"),
        ("wind:loss=0.2", "not a parameter of kind 'wind'"),
        ("link_loss", "needs loss > 0"),
        ("link_loss:loss", "is not key=value"),
    ],
)
def test_bad_fault_options_name_the_problem(text: str, words: str) -> None:
    with pytest.raises(FaultError, match=words):
        parse_cli_fault(text)


def test_vehicle_cli_refuses_orchestrator_faults_and_bad_keys(capsys: Any) -> None:
    from sitl_peg.vehicle import main

    base = ["--model", str(X500), "--api-port", str(free_udp_port()), "--local-port", "0", "--gcs-port", "0"]
    assert main([*base, "--fault", "process_kill:at_s=3"]) == 2
    assert "not applied by the vehicle" in capsys.readouterr().err
    assert main([*base, "--signing-key", "/no/such/key"]) == 2
    assert "cannot read" in capsys.readouterr().err
