"""Mission mode, Return phases, Goto, speed changes, Orbit, takeoff to a position and the joystick-driven
Position/Altitude modes, against the real physics and cascade stepped in-process in simulated time."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from vehicle_helpers import X500, free_udp_port

from sitl_peg.airframe import load_airframe
from sitl_peg.autopilot.commander import CommandResult, FlightMode, LandedState
from sitl_peg.autopilot.mission import (
    DO_CHANGE_SPEED,
    DO_JUMP,
    NAV_DELAY,
    NAV_LAND,
    NAV_LOITER_UNLIM,
    NAV_RETURN_TO_LAUNCH,
    NAV_TAKEOFF,
    NAV_WAYPOINT,
    AltRef,
    MissionCheckError,
    MissionState,
    NavItem,
    check_mission,
)
from sitl_peg.autopilot.navigator import OrbitRequest
from sitl_peg.vehicle import Vehicle, VehicleConfig

AIRFRAME = load_airframe(X500)


def make_vehicle(**params: float) -> Vehicle:
    return Vehicle(VehicleConfig(AIRFRAME, api_port=free_udp_port(), local_port=0, gcs_port=0, params=dict(params)))


@pytest.fixture
def v() -> Vehicle:
    veh = make_vehicle()
    yield veh
    veh.close()


def run(v: Vehicle, seconds: float, each: Callable[[Vehicle], None] | None = None, until: Callable[[Vehicle], bool] | None = None) -> float:
    end = v.t_s + seconds
    while v.t_s < end - 1e-9:
        if each is not None:
            each(v)
        v.step()
        if until is not None and until(v):
            break
    return v.t_s


def pos(v: Vehicle) -> np.ndarray:
    return np.asarray(v.physics.state.position_ned_m, dtype=float)


def speed_xy(v: Vehicle) -> float:
    vel = v.physics.state.velocity_ned_mps
    return math.hypot(float(vel[0]), float(vel[1]))


def yaw(v: Vehicle) -> float:
    return v.commander.last_yaw_rad


def takeoff(v: Vehicle, height_m: float | None = None) -> None:
    c = v.commander
    assert c.arm(v.t_s).ok
    assert c.takeoff(v.t_s, None if height_m is None else 488.0 + height_m, 488.0).ok
    run(v, 20.0, until=lambda x: x.commander.mode == FlightMode.HOLD)
    assert c.mode == FlightMode.HOLD


def wp(seq: int, n: float, e: float, h: float, hold_s: float = 0.0, acc_m: float = 1.0, yaw_deg: float = math.nan) -> NavItem:
    return NavItem(seq, NAV_WAYPOINT, n, e, AltRef.HOME, h, param1=hold_s, param2=acc_m, param4=yaw_deg)


def reached_log(v: Vehicle) -> list[int]:
    out: list[int] = []

    def each(x: Vehicle) -> None:
        out.extend(x.commander.mission.drain_reached())

    v._reached_each = each  # type: ignore[attr-defined]
    return out


# ------------------------------------------------------------------------------------------------ mission
def test_mission_takeoff_waypoints_speed_jump_and_land() -> None:
    v = make_vehicle(MPC_XY_CRUISE=5.0)
    try:
        c = v.commander
        items = [
            NavItem(0, NAV_TAKEOFF, alt_ref=AltRef.HOME, alt_value_m=4.0),
            wp(1, 30.0, 0.0, 4.0, acc_m=1.0),
            wp(2, 30.0, 40.0, 6.0, hold_s=1.0, acc_m=1.0),
            NavItem(3, DO_CHANGE_SPEED, param1=1.0, param2=8.0),
            wp(4, 0.0, 40.0, 6.0, acc_m=1.0),
            NavItem(5, DO_JUMP, param1=1.0, param2=1.0),
            NavItem(6, NAV_LAND, 0.0, 0.0),
        ]
        check_mission(items)
        c.mission.load(items)
        assert c.set_mode(FlightMode.MISSION, v.t_s).ok  # accepted on the ground; starts on arming
        assert c.arm(v.t_s).ok
        reached: list[int] = []
        samples: list[tuple[int, float, float]] = []  # (current item, horizontal speed, height)

        def each(x: Vehicle) -> None:
            reached.extend(x.commander.mission.drain_reached())
            samples.append((x.commander.mission.current_seq, speed_xy(x), -float(pos(x)[2])))

        run(v, 200.0, each=each, until=lambda x: not x.commander.armed)
        assert not c.armed and not c.in_air
        # 0 takeoff, 1, 2, (3 speed), 4, 5 jump (back to 1 once), 1, 2, 3, 4, 5 (no jump), 6 land
        assert reached == [0, 1, 2, 3, 4, 5, 1, 2, 3, 4, 5, 6]
        assert c.mission.state == MissionState.COMPLETE
        np.testing.assert_allclose(pos(v)[:2], [0.0, 0.0], atol=0.5)
        first_leg = [s for i, s, h in samples[: len(samples) // 3] if i == 1]
        assert max(first_leg) == pytest.approx(5.0, abs=0.3)  # MPC_XY_CRUISE
        fast_leg = [s for i, s, _ in samples if i == 4]
        assert max(fast_leg) == pytest.approx(8.0, abs=0.4)  # DO_CHANGE_SPEED 8 m/s
        climb = [h for i, _, h in samples if i == 0]
        assert max(climb) < 4.0 + 0.3
    finally:
        v.close()


def test_mission_hold_time_heading_and_acceptance_radius() -> None:
    v = make_vehicle(MIS_YAW_TMT=0.0)  # 0: the heading must be reached before the hold starts
    try:
        c = v.commander
        takeoff(v, 3.0)
        c.mission.load([wp(0, 10.0, 0.0, 3.0, hold_s=2.0, acc_m=0.5, yaw_deg=90.0), wp(1, 10.0, 10.0, 3.0, acc_m=0.5)])
        assert c.set_mode(FlightMode.MISSION, v.t_s).ok
        t_reached: dict[int, float] = {}
        arrived: list[float] = []
        yaw_at_done: list[float] = []

        def each(x: Vehicle) -> None:
            if not arrived and np.hypot(*(pos(x)[:2] - [10.0, 0.0])) <= 0.5:
                arrived.append(x.t_s)
            for seq in x.commander.mission.drain_reached():
                t_reached[seq] = x.t_s
                yaw_at_done.append(yaw(x))

        run(v, 40.0, each=each, until=lambda x: x.commander.mission.state == MissionState.COMPLETE)
        each(v)
        assert set(t_reached) == {0, 1}
        run(v, 3.0)
        np.testing.assert_allclose(pos(v), [10.0, 10.0, -3.0], atol=0.3)  # holds the last waypoint
        assert c.mode == FlightMode.MISSION and c.in_air
        assert t_reached[0] - arrived[0] >= 2.0  # param1 hold time, counted once the heading was reached
        assert math.degrees(yaw_at_done[0]) == pytest.approx(90.0, abs=3.0)  # param4 heading
    finally:
        v.close()


def test_mission_pause_in_hold_and_resume() -> None:
    v = make_vehicle()
    try:
        c = v.commander
        takeoff(v, 3.0)
        c.mission.load([wp(0, 30.0, 0.0, 3.0), wp(1, 30.0, 5.0, 3.0)])
        assert c.set_mode(FlightMode.MISSION, v.t_s).ok
        run(v, 4.0)
        assert 2.0 < pos(v)[0] < 25.0
        assert c.set_mode(FlightMode.HOLD, v.t_s).ok
        assert c.mission.state == MissionState.PAUSED
        run(v, 4.0)
        paused_at = pos(v).copy()
        run(v, 2.0)
        assert np.linalg.norm(pos(v) - paused_at) < 0.15 and speed_xy(v) < 0.2
        assert c.set_mode(FlightMode.MISSION, v.t_s).ok
        assert c.mission.state == MissionState.ACTIVE and c.mission.current_seq == 0
        run(v, 30.0, until=lambda x: x.commander.mission.state == MissionState.COMPLETE)
        run(v, 3.0)
        np.testing.assert_allclose(pos(v), [30.0, 5.0, -3.0], atol=0.3)
    finally:
        v.close()


def test_mission_on_the_ground_takes_off_first_and_rtl_item_returns(v: Vehicle) -> None:
    c = v.commander
    v.params.set("RTL_RETURN_ALT", 8.0)
    v.params.set("RTL_DESCEND_ALT", 4.0)
    c.mission.load([wp(0, 15.0, 0.0, 6.0, acc_m=1.0), NavItem(1, NAV_RETURN_TO_LAUNCH)])
    assert c.set_mode(FlightMode.MISSION, v.t_s).ok and c.arm(v.t_s).ok
    heights: list[float] = []
    run(v, 10.0, each=lambda x: heights.append(-float(pos(x)[2])))
    assert max(heights) > 2.0  # climbed before flying (MIS_TAKEOFF_ALT 2.5, item at 6 m)
    run(v, 60.0, until=lambda x: x.commander.mode == FlightMode.RETURN_TO_LAUNCH)
    assert c.mode == FlightMode.RETURN_TO_LAUNCH and c.mission.state == MissionState.COMPLETE
    run(v, 90.0, until=lambda x: not x.commander.armed)
    assert not c.armed
    np.testing.assert_allclose(pos(v)[:2], [0.0, 0.0], atol=0.5)


def test_mission_loiter_unlimited_and_set_current(v: Vehicle) -> None:
    c = v.commander
    takeoff(v, 3.0)
    c.mission.load([NavItem(0, NAV_LOITER_UNLIM, 8.0, 0.0, AltRef.HOME, 3.0), NavItem(1, NAV_DELAY, param1=1.0), wp(2, 0.0, 8.0, 3.0)])
    assert c.set_mode(FlightMode.MISSION, v.t_s).ok
    run(v, 15.0)
    assert c.mission.current_seq == 0 and c.mission.state == MissionState.ACTIVE  # loiters there for ever
    np.testing.assert_allclose(pos(v), [8.0, 0.0, -3.0], atol=0.3)
    assert c.set_mission_current(2).ok
    run(v, 20.0, until=lambda x: x.commander.mission.state == MissionState.COMPLETE)
    run(v, 3.0)
    np.testing.assert_allclose(pos(v), [0.0, 8.0, -3.0], atol=0.3)


def test_mission_checks() -> None:
    with pytest.raises(MissionCheckError) as e:
        check_mission([NavItem(0, 82, 1.0, 1.0)])  # NAV_SPLINE_WAYPOINT
    assert e.value.result == 3
    with pytest.raises(MissionCheckError):
        check_mission([wp(0, 1.0, 1.0, 2.0), NavItem(1, DO_JUMP, param1=7.0, param2=1.0)])
    with pytest.raises(MissionCheckError):
        check_mission([NavItem(0, NAV_WAYPOINT)])  # no position
    check_mission([NavItem(0, 2000), NavItem(1, NAV_LAND)])  # camera item accepted, land here


def test_mission_mode_needs_a_mission(v: Vehicle) -> None:
    assert v.commander.set_mode(FlightMode.MISSION, v.t_s).result == CommandResult.DENIED
    v.params.set("COM_ARM_MIS_REQ", 1)
    assert v.commander.arm(v.t_s).result == CommandResult.DENIED


# ------------------------------------------------------------------------------------------------ return
def test_return_phases_climb_return_descend_loiter_land() -> None:
    v = make_vehicle(RTL_RETURN_ALT=12.0, RTL_DESCEND_ALT=6.0, RTL_LAND_DELAY=3.0, MPC_XY_CRUISE=6.0)
    try:
        c = v.commander
        takeoff(v, 4.0)
        assert c.goto(v.t_s, (30.0, 0.0, -4.0), math.nan, None).ok
        run(v, 20.0, until=lambda x: np.linalg.norm(pos(x) - [30.0, 0.0, -4.0]) < 0.3)
        assert c.return_to_launch(v.t_s).ok
        phases: list[tuple[str, float, float, float]] = []  # phase, t, height, distance from home

        def each(x: Vehicle) -> None:
            p = pos(x)
            phases.append((x.commander.rtl.phase, x.t_s, -float(p[2]), float(np.hypot(p[0], p[1]))))

        run(v, 120.0, each=each, until=lambda x: not x.commander.armed)
        order = [p for i, (p, *_) in enumerate(phases) if i == 0 or phases[i - 1][0] != p]
        assert order == ["climb", "return", "descend", "loiter", "land"]
        ret = [h for p, _, h, _ in phases if p == "return"]
        assert min(ret) == pytest.approx(12.0, abs=0.4) and max(ret) < 12.4
        loiter = [(t, h, d) for p, t, h, d in phases if p == "loiter"]
        assert loiter[-1][0] - loiter[0][0] == pytest.approx(3.0, abs=0.05)  # RTL_LAND_DELAY
        assert all(abs(h - 6.0) < 0.4 and d < 0.6 for _, h, d in loiter)
        assert not c.in_air and np.hypot(*pos(v)[:2]) < 0.5
    finally:
        v.close()


def test_return_cone_and_loiter_forever() -> None:
    v = make_vehicle(RTL_RETURN_ALT=30.0, RTL_DESCEND_ALT=5.0, RTL_MIN_DIST=10.0, RTL_CONE_ANG=45, RTL_LAND_DELAY=-1.0)
    try:
        c = v.commander
        takeoff(v, 3.0)
        assert c.goto(v.t_s, (8.0, 0.0, -3.0), math.nan, None).ok
        run(v, 15.0, until=lambda x: np.linalg.norm(pos(x) - [8.0, 0.0, -3.0]) < 0.3)
        # 8 m from home, inside RTL_MIN_DIST: the 45 deg cone gives 8 m, above RTL_DESCEND_ALT 5 m
        assert c.rtl.return_height_m(8.0, 3.0) == pytest.approx(8.0)
        assert c.rtl.return_height_m(30.0, 3.0) == pytest.approx(30.0)
        assert c.rtl.return_height_m(2.0, 3.0) == pytest.approx(5.0)
        assert c.return_to_launch(v.t_s).ok
        run(v, 60.0, until=lambda x: x.commander.rtl.phase == "loiter")
        run(v, 20.0)
        assert c.rtl.phase == "loiter" and c.in_air and c.armed  # -1: never lands
        np.testing.assert_allclose(pos(v), [0.0, 0.0, -5.0], atol=0.3)
        assert c.landed_state == LandedState.IN_AIR
    finally:
        v.close()


# ------------------------------------------------------------------------------------------ goto, speed, orbit
def test_goto_then_change_speed_retimes_the_leg(v: Vehicle) -> None:
    c = v.commander
    takeoff(v, 3.0)
    assert c.goto(v.t_s, (40.0, 0.0, -5.0), math.radians(45.0), None).ok
    assert c.mode == FlightMode.HOLD
    run(v, 6.0)
    assert speed_xy(v) == pytest.approx(5.0, abs=0.3)  # MPC_XY_CRUISE
    assert c.change_speed(v.t_s, 1.0, 2.0).ok
    run(v, 3.0)
    assert speed_xy(v) == pytest.approx(2.0, abs=0.2)
    run(v, 40.0, until=lambda x: np.linalg.norm(pos(x) - [40.0, 0.0, -5.0]) < 0.2)
    run(v, 2.0)
    np.testing.assert_allclose(pos(v), [40.0, 0.0, -5.0], atol=0.2)
    assert math.degrees(yaw(v)) == pytest.approx(45.0, abs=3.0)
    assert c.goto(v.t_s, (0.0, 0.0, -5.0), math.nan, 3.0).ok  # a ground speed given with the command wins
    run(v, 6.0)
    assert speed_xy(v) == pytest.approx(3.0, abs=0.2)


def test_goto_denied_on_the_ground(v: Vehicle) -> None:
    assert v.commander.goto(v.t_s, (5.0, 0.0, -3.0), math.nan, None).result == CommandResult.DENIED


def test_orbit_circles_clockwise_facing_the_centre(v: Vehicle) -> None:
    c = v.commander
    takeoff(v, 3.0)
    assert c.start_orbit(v.t_s, OrbitRequest((10.0, 0.0), 5.0, 2.0, 0, -4.0)).ok
    assert c.mode == FlightMode.ORBIT and c.mode.custom_mode == (3 << 16) | (1 << 24)
    run(v, 25.0)
    bearings: list[float] = []
    radii: list[float] = []
    speeds: list[float] = []
    facing: list[float] = []

    def each(x: Vehicle) -> None:
        p = pos(x)
        b = math.atan2(p[1] - 0.0, p[0] - 10.0)
        bearings.append(b)
        radii.append(math.hypot(p[0] - 10.0, p[1]))
        speeds.append(speed_xy(x))
        to_centre = math.atan2(-p[1], 10.0 - p[0])
        facing.append(abs((yaw(x) - to_centre + math.pi) % (2 * math.pi) - math.pi))

    run(v, 8.0, each=each)
    assert max(abs(r - 5.0) for r in radii) < 0.4
    assert np.mean(speeds) == pytest.approx(2.0, abs=0.15)
    assert max(facing) < math.radians(10.0)
    turned = np.unwrap(bearings)
    assert turned[-1] - turned[0] == pytest.approx(2.0 * 8.0 / 5.0, rel=0.1)  # clockwise = increasing bearing
    assert abs(float(pos(v)[2]) + 4.0) < 0.2
    assert c.start_orbit(v.t_s, OrbitRequest((10.0, 0.0), 0.5, 2.0, 0, -4.0)).result == CommandResult.DENIED


def test_takeoff_to_a_position(v: Vehicle) -> None:
    c = v.commander
    assert c.arm(v.t_s).ok
    assert c.takeoff(v.t_s, 488.0 + 4.0, 488.0, target_ne_m=(8.0, -6.0)).ok
    heights_before_moving: list[float] = []

    def each(x: Vehicle) -> None:
        if np.hypot(*pos(x)[:2]) < 0.2:
            heights_before_moving.append(-float(pos(x)[2]))

    run(v, 30.0, each=each)
    assert c.mode == FlightMode.HOLD
    np.testing.assert_allclose(pos(v), [8.0, -6.0, -4.0], atol=0.2)
    assert max(heights_before_moving) > 3.5  # climbed first, then flew there


# ------------------------------------------------------------------------------------------------ manual
def test_position_mode_from_a_virtual_joystick(v: Vehicle) -> None:
    c = v.commander
    assert c.set_mode(FlightMode.POSCTL, v.t_s).result == CommandResult.DENIED  # no manual control yet

    def sticks(x: float = 0.0, y: float = 0.0, z: float = 0.5, r: float = 0.0) -> Callable[[Vehicle], None]:
        return lambda veh: veh.commander.manual_input(veh.t_s, x, y, z, r)

    run(v, 0.2, each=sticks())
    assert c.set_mode(FlightMode.POSCTL, v.t_s).ok and c.arm(v.t_s).ok
    run(v, 1.0, each=sticks(z=0.5))
    assert not c.in_air  # centred throttle on the ground: idle
    run(v, 3.0, each=sticks(z=1.0))
    assert c.in_air and -pos(v)[2] > 2.0
    climb_rate = -float(v.physics.state.velocity_ned_mps[2])
    assert climb_rate == pytest.approx(v.params.get("MPC_Z_VEL_MAX_UP"), abs=0.3)
    run(v, 3.0, each=sticks(z=0.5))
    h = -float(pos(v)[2])
    run(v, 2.0, each=sticks(z=0.5))
    assert -float(pos(v)[2]) == pytest.approx(h, abs=0.15)  # centred throttle holds the altitude
    run(v, 6.0, each=sticks(x=0.5))  # half stick forward, heading north: 0.5 of the range past the deadzone
    expected = (0.5 - 0.1) / 0.9 * v.params.get("MPC_VEL_MANUAL")
    assert float(v.physics.state.velocity_ned_mps[0]) == pytest.approx(expected, abs=0.3)
    run(v, 4.0, each=sticks())
    stopped = pos(v).copy()
    run(v, 3.0, each=sticks())
    assert np.linalg.norm(pos(v) - stopped) < 0.2  # centred sticks hold the position
    run(v, 2.0, each=sticks(r=1.0))
    rate = float(v.physics.state.body_rates_radps[2])
    assert math.degrees(rate) == pytest.approx(v.params.get("MPC_MAN_Y_MAX"), rel=0.15)
    # joystick gone: manual control loss -> NAV_RCL_ACT (2: Return)
    t_last = v.t_s
    run(v, 3.0, until=lambda x: x.commander.mode != FlightMode.POSCTL)
    assert c.mode == FlightMode.RETURN_TO_LAUNCH and c.failsafe_active
    assert v.t_s - t_last == pytest.approx(v.params.get("COM_RC_LOSS_T"), abs=0.02)


def test_altitude_mode_tilts_with_the_stick_and_rc_in_mode_0_ignores_the_joystick(v: Vehicle) -> None:
    c = v.commander
    takeoff(v, 3.0)
    run(v, 0.1, each=lambda x: x.commander.manual_input(x.t_s, 0.0, 0.0, 0.5, 0.0))
    assert c.set_mode(FlightMode.ALTCTL, v.t_s).ok
    run(v, 3.0, each=lambda x: x.commander.manual_input(x.t_s, 0.0, 1.0, 0.5, 0.0))  # full right
    vel = v.physics.state.velocity_ned_mps
    assert float(vel[1]) > 5.0 and abs(float(vel[0])) < 1.0  # accelerating east
    assert abs(float(pos(v)[2]) + 3.0) < 0.3  # altitude held
    v.params.set("COM_RC_IN_MODE", 0)
    assert not c.manual_input(v.t_s, 0.0, 0.0, 0.5, 0.0)


def test_critical_battery_lands_with_com_low_bat_act_2() -> None:
    v = make_vehicle(COM_LOW_BAT_ACT=2)
    try:
        takeoff(v, 3.0)
        v.commander.battery.consumed_mah = v.commander.battery.capacity_mah * (1.0 - 0.069)
        run(v, 0.1)
        assert v.commander.mode == FlightMode.LAND and v.commander.failsafe_active
    finally:
        v.close()
