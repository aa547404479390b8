"""Commander semantics against the real physics and cascade, stepped in-process in simulated time
(deterministic: every timeout below is checked to one 4 ms physics step)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from vehicle_helpers import X500, free_udp_port

from sitl_peg.airframe import load_airframe
from sitl_peg.autopilot.commander import (
    CommandResult,
    FenceCircle,
    FencePolygon,
    FlightMode,
    Geofence,
    LandedState,
)
from sitl_peg.autopilot.setpoints import TrajectorySetpoint
from sitl_peg.vehicle import Vehicle, VehicleConfig

AIRFRAME = load_airframe(X500)
STEP = 1.0 / 250.0


def make_vehicle(**params: float) -> Vehicle:
    return Vehicle(VehicleConfig(AIRFRAME, api_port=free_udp_port(), local_port=0, gcs_port=0, params=dict(params)))


@pytest.fixture
def v() -> Vehicle:
    veh = make_vehicle()
    yield veh
    veh.close()


def run(v: Vehicle, seconds: float, each: Callable[[Vehicle], None] | None = None, until: Callable[[Vehicle], bool] | None = None) -> float:
    """Step ``seconds`` of sim time (or until ``until``); returns the sim time reached."""
    end = v.t_s + seconds
    while v.t_s < end - 1e-9:
        if each is not None:
            each(v)
        v.step()
        if until is not None and until(v):
            break
    return v.t_s


def pos(v: Vehicle) -> np.ndarray:
    return v.physics.state.position_ned_m


def takeoff(v: Vehicle) -> None:
    assert v.commander.arm(v.t_s).ok
    assert v.commander.takeoff(v.t_s, None).ok
    run(v, 15.0, until=lambda x: x.commander.mode == FlightMode.HOLD)
    assert v.commander.mode == FlightMode.HOLD


def feed(sp: TrajectorySetpoint) -> Callable[[Vehicle], None]:
    return lambda x: x.commander.offboard_setpoint(sp, x.t_s)


def test_px4_custom_mode_encoding_matches_mavsdk_table() -> None:
    expected = {
        FlightMode.MANUAL: 65536, FlightMode.ALTCTL: 131072, FlightMode.POSCTL: 196608, FlightMode.TAKEOFF: 33816576,
        FlightMode.HOLD: 50593792, FlightMode.MISSION: 67371008, FlightMode.RETURN_TO_LAUNCH: 84148224,
        FlightMode.LAND: 100925440, FlightMode.OFFBOARD: 393216, FlightMode.ACRO: 327680, FlightMode.STABILIZED: 458752,
    }  # fmt: skip
    for mode, custom in expected.items():
        assert mode.custom_mode == custom
        assert FlightMode.from_main_sub((custom >> 16) & 0xFF, (custom >> 24) & 0xFF) is mode
    assert FlightMode.from_main_sub(9, 9) is None


def test_takeoff_climbs_to_mis_takeoff_alt_then_holds() -> None:
    v = make_vehicle(MIS_TAKEOFF_ALT=5.0)
    try:
        assert v.commander.landed_state == LandedState.ON_GROUND
        takeoff(v)
        run(v, 3.0)
        assert pos(v)[2] == pytest.approx(-5.0, abs=0.05)
        assert v.commander.landed_state == LandedState.IN_AIR
    finally:
        v.close()


@pytest.mark.parametrize("model", ["x500.toml", "agile_evader.toml"])
def test_takeoff_does_not_overshoot_the_takeoff_altitude(model: str) -> None:
    """The ramp is acceleration-limited with feed-forward, so the climb stops at MIS_TAKEOFF_ALT (PX4 behaviour)
    instead of overshooting by a fifth of a metre as a velocity-step ramp did."""
    v = Vehicle(VehicleConfig(load_airframe(X500.parent / model), api_port=free_udp_port(), local_port=0, gcs_port=0))
    try:
        assert v.commander.arm(v.t_s).ok and v.commander.takeoff(v.t_s, None).ok
        altitudes_m: list[float] = []
        run(v, 8.0, each=lambda x: altitudes_m.append(-float(pos(x)[2])))
        assert v.commander.mode == FlightMode.HOLD
        assert max(altitudes_m) < 2.5 + 0.05
        assert altitudes_m[-1] == pytest.approx(2.5, abs=0.03)
    finally:
        v.close()


def test_takeoff_with_an_explicit_amsl_altitude(v: Vehicle) -> None:
    home_amsl = 488.0
    assert v.commander.arm(v.t_s).ok
    assert v.commander.takeoff(v.t_s, home_amsl + 3.5, home_amsl).ok
    run(v, 15.0, until=lambda x: x.commander.mode == FlightMode.HOLD)
    run(v, 2.0)
    assert pos(v)[2] == pytest.approx(-3.5, abs=0.05)
    assert v.commander.takeoff(v.t_s, home_amsl - 10.0, home_amsl).result == CommandResult.DENIED


def test_offboard_needs_a_setpoint_stream_first(v: Vehicle) -> None:
    c = v.commander
    assert c.set_mode(FlightMode.OFFBOARD, v.t_s).result == CommandResult.DENIED
    c.offboard_setpoint(TrajectorySetpoint(position_ned_m=np.array([0.0, 0.0, -2.0])), v.t_s)
    run(v, 1.5)  # older than COM_OF_LOSS_T = 1 s: stale again
    assert c.set_mode(FlightMode.OFFBOARD, v.t_s).result == CommandResult.DENIED
    c.offboard_setpoint(TrajectorySetpoint(position_ned_m=np.array([0.0, 0.0, -2.0])), v.t_s)
    assert c.set_mode(FlightMode.OFFBOARD, v.t_s).ok
    assert c.arm(v.t_s).ok
    sp = TrajectorySetpoint(position_ned_m=np.array([1.0, 0.0, -2.0]))
    run(v, 6.0, each=feed(sp))
    assert np.linalg.norm(pos(v) - sp.position_ned_m) < 0.1


@pytest.mark.parametrize(
    ("action", "mode", "armed"),
    [(5, FlightMode.HOLD, True), (4, FlightMode.LAND, True), (3, FlightMode.RETURN_TO_LAUNCH, True),
     (0, FlightMode.HOLD, True), (7, FlightMode.HOLD, False)],
)  # fmt: skip
def test_offboard_loss_triggers_com_obl_rc_act_after_com_of_loss_t(action: int, mode: FlightMode, armed: bool) -> None:
    v = make_vehicle(COM_OBL_RC_ACT=action, COM_OF_LOSS_T=0.5)
    try:
        c = v.commander
        sp = TrajectorySetpoint(position_ned_m=np.array([0.0, 0.0, -3.0]))
        c.offboard_setpoint(sp, v.t_s)
        assert c.set_mode(FlightMode.OFFBOARD, v.t_s).ok and c.arm(v.t_s).ok
        run(v, 5.0, each=feed(sp))
        t_last = v.t_s - STEP
        assert c.mode == FlightMode.OFFBOARD
        t_switch = run(v, 2.0, until=lambda x: x.commander.mode != FlightMode.OFFBOARD or not x.commander.armed)
        # run() returns the time after the step whose update saw the loss: subtract that step
        assert (t_switch - STEP) - t_last == pytest.approx(0.5, abs=1.5 * STEP)
        assert c.mode == mode and c.armed == armed
        assert c.failsafe_active or not armed
    finally:
        v.close()


def test_preflight_auto_disarm_after_com_disarm_prflt(v: Vehicle) -> None:
    t_arm = v.t_s
    assert v.commander.arm(v.t_s).ok
    t = run(v, 15.0, until=lambda x: not x.commander.armed)
    assert t - t_arm == pytest.approx(10.0, abs=2 * STEP)


def test_land_detects_touchdown_and_auto_disarms_after_com_disarm_land(v: Vehicle) -> None:
    takeoff(v)
    assert v.commander.land(v.t_s).ok
    assert v.commander.landed_state == LandedState.LANDING
    t_land = run(v, 20.0, until=lambda x: not x.commander.in_air)
    assert abs(pos(v)[2]) < 0.02
    t_disarm = run(v, 5.0, until=lambda x: not x.commander.armed)
    assert t_disarm - t_land == pytest.approx(2.0, abs=2 * STEP)
    assert np.allclose(v.motors, 0.0)


def test_arming_checks_and_disarm_in_air(v: Vehicle) -> None:
    c = v.commander
    c.battery.consumed_mah = c.battery.capacity_mah * 0.97
    assert c.arm(v.t_s).result == CommandResult.DENIED
    assert c.arm(v.t_s, force=True).ok  # force skips the checks
    assert c.disarm(v.t_s).ok
    c.battery.consumed_mah = 0.0
    c.mode = FlightMode.LAND
    assert c.arm(v.t_s).result == CommandResult.DENIED
    c.mode = FlightMode.HOLD
    takeoff(v)
    assert c.disarm(v.t_s).result == CommandResult.DENIED
    assert c.armed
    assert c.disarm(v.t_s, force=True).ok  # falls
    run(v, 3.0)
    assert abs(pos(v)[2]) < 1e-6 and not c.in_air and v.physics.landed
    assert np.all(np.isfinite(v.physics.state.velocity_ned_mps))


def test_return_to_launch_climbs_flies_home_and_lands() -> None:
    v = make_vehicle(RTL_RETURN_ALT=6.0)
    try:
        takeoff(v)
        c = v.commander
        target = TrajectorySetpoint(position_ned_m=np.array([12.0, -6.0, -3.0]))
        c.offboard_setpoint(target, v.t_s)
        assert c.set_mode(FlightMode.OFFBOARD, v.t_s).ok
        run(v, 12.0, each=feed(target))
        assert np.linalg.norm(pos(v) - target.position_ned_m) < 0.2
        assert c.return_to_launch(v.t_s).ok
        heights: list[float] = []
        run(v, 60.0, each=lambda x: heights.append(-pos(x)[2]), until=lambda x: not x.commander.armed)
        assert not c.armed and not c.in_air
        assert max(heights) == pytest.approx(6.0, abs=0.3)
        assert np.linalg.norm(pos(v)[:2]) < 0.5  # landed at home
    finally:
        v.close()


def test_altitude_geofence_breach_applies_gf_action_land() -> None:
    v = make_vehicle(GF_MAX_VER_DIST=4.0, GF_ACTION=5)
    try:
        takeoff(v)
        c = v.commander
        up = TrajectorySetpoint(position_ned_m=np.array([0.0, 0.0, -8.0]))
        c.offboard_setpoint(up, v.t_s)
        assert c.set_mode(FlightMode.OFFBOARD, v.t_s).ok
        run(v, 10.0, each=feed(up), until=lambda x: x.commander.mode != FlightMode.OFFBOARD)
        assert c.mode == FlightMode.LAND
        assert -pos(v)[2] == pytest.approx(4.0, abs=0.3)
        assert c.fence_status.breached and c.fence_status.breach_count == 1
        assert any("Geofence breached" in text for _, _, text in c.history)
    finally:
        v.close()


def test_polygon_geofence_warning_only_keeps_flying() -> None:
    v = make_vehicle(GF_ACTION=1)
    try:
        c = v.commander
        square = FencePolygon(((-5.0, -5.0), (5.0, -5.0), (5.0, 5.0), (-5.0, 5.0)), inclusion=True)
        c.set_geofence(Geofence(polygons=(square,)))
        takeoff(v)
        out = TrajectorySetpoint(position_ned_m=np.array([8.0, 0.0, -2.5]))
        c.offboard_setpoint(out, v.t_s)
        assert c.set_mode(FlightMode.OFFBOARD, v.t_s).ok
        run(v, 10.0, each=feed(out))
        assert c.mode == FlightMode.OFFBOARD and pos(v)[0] > 7.5
        assert c.fence_status.breached
        assert [t for _, _, t in c.history if "Geofence" in t] == ["Geofence breached: outside the inclusion fence"]
    finally:
        v.close()


@settings(max_examples=200, deadline=None)
@given(
    centre=st.tuples(st.floats(-100, 100), st.floats(-100, 100)),
    radius=st.floats(1.0, 50.0),
    weights=st.lists(st.floats(0.01, 1.0), min_size=6, max_size=6),
)
def test_fence_geometry_convex_polygon_and_circle(centre: tuple[float, float], radius: float, weights: list[float]) -> None:
    # a regular hexagon around centre: any convex combination of its vertices is inside
    verts = tuple((centre[0] + radius * math.cos(k * math.pi / 3), centre[1] + radius * math.sin(k * math.pi / 3)) for k in range(6))
    poly = FencePolygon(verts, inclusion=True)
    w = np.array(weights) / sum(weights)
    inside = tuple(float(x) for x in w @ np.array(verts))
    assert poly.contains(*inside)
    assert not poly.contains(centre[0] + 1.01 * radius, centre[1])
    circle = FenceCircle(centre, radius, inclusion=False)
    assert circle.contains(*inside)
    fence = Geofence(polygons=(poly,), circles=(circle,))
    assert fence.violation(*inside) == "inside an exclusion fence"
    assert fence.violation(centre[0] + 2 * radius, centre[1]) == "outside the inclusion fence"


def test_fence_rejects_degenerate_shapes() -> None:
    with pytest.raises(ValueError, match="at least 3 vertices"):
        FencePolygon(((0.0, 0.0), (1.0, 1.0)), inclusion=True)
    with pytest.raises(ValueError, match="radius_m"):
        FenceCircle((0.0, 0.0), -1.0, inclusion=True)
    with pytest.raises(ValueError, match="finite"):
        FencePolygon(((0.0, 0.0), (1.0, float("nan")), (2.0, 0.0)), inclusion=True)


def test_battery_discharges_at_the_hover_current(v: Vehicle) -> None:
    takeoff(v)
    bat = v.commander.battery
    c0, v0 = bat.consumed_mah, bat.voltage_v
    run(v, 60.0)
    used = bat.consumed_mah - c0
    assert used == pytest.approx(AIRFRAME.battery_hover_current_a * 60.0 / 3.6, rel=0.05)
    assert bat.voltage_v < v0
    assert 0.0 < bat.remaining < 1.0


@pytest.mark.parametrize(("action", "mode"), [(1, FlightMode.HOLD), (3, FlightMode.LAND), (2, FlightMode.RETURN_TO_LAUNCH)])
def test_datalink_loss_applies_nav_dll_act_after_com_dl_loss_t(action: int, mode: FlightMode) -> None:
    v = make_vehicle(NAV_DLL_ACT=action, COM_DL_LOSS_T=5.0, COM_OF_LOSS_T=60.0)
    try:
        c = v.commander
        c.gcs_heartbeat(v.t_s)
        takeoff(v)
        sp = TrajectorySetpoint(position_ned_m=np.array([0.0, 0.0, -3.0]))
        c.offboard_setpoint(sp, v.t_s)
        assert c.set_mode(FlightMode.OFFBOARD, v.t_s).ok
        t_last = v.t_s
        c.gcs_heartbeat(t_last)
        t = run(v, 10.0, each=feed(sp), until=lambda x: x.commander.mode != FlightMode.OFFBOARD)
        assert (t - STEP) - t_last == pytest.approx(5.0, abs=1.5 * STEP)
        assert c.mode == mode and c.failsafe_active
    finally:
        v.close()


def test_datalink_loss_is_off_by_default_and_needs_a_gcs_first(v: Vehicle) -> None:
    takeoff(v)
    run(v, 12.0)  # no GCS ever seen, NAV_DLL_ACT = 0
    assert v.commander.mode == FlightMode.HOLD and not v.commander.failsafe_active
