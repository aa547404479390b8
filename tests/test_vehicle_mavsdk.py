"""End-to-end: real ``sitl-peg vehicle`` processes flown by a real MAVSDK 4 client (``mavsdk.asyncio``).

Each test starts its own vehicle(s) on free ports, mostly at a speed factor > 1 to keep the suite fast;
MAVSDK's own timeouts are wall-clock, the vehicle's are sim time, so this also exercises the split.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Awaitable, Callable
from typing import Any

import pytest
from vehicle_helpers import (
    EVADER,
    X500,
    MavsdkClient,
    VehicleHandle,
    distance,
)

from sitl_peg.airframe import load_airframe

pytestmark = pytest.mark.slow

K = 4.0  # speed factor for tests where wall time does not matter


def run(coro: Awaitable[Any], timeout_s: float = 120.0) -> Any:
    return asyncio.run(asyncio.wait_for(coro, timeout_s))  # type: ignore[arg-type]


async def until(cond: Callable[[], Awaitable[bool]], timeout_s: float, what: str, period_s: float = 0.05) -> None:
    """Poll an async condition (wall clock) and fail with ``what`` on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if await cond():
            return
        await asyncio.sleep(period_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


async def sim_sleep(c: MavsdkClient, sim_s: float) -> None:
    """Wait ``sim_s`` of the vehicle's own clock (ATTITUDE_QUATERNION stamps), robust to a loaded machine
    running the vehicle slower than its speed factor."""
    t0 = (await c.telemetry.attitude_quaternion()).timestamp_us

    async def elapsed() -> bool:
        return (await c.telemetry.attitude_quaternion()).timestamp_us - t0 >= sim_s * 1e6

    await until(elapsed, 10.0 + 4.0 * sim_s, f"{sim_s} s of vehicle time", period_s=0.01)


async def connected(handle: VehicleHandle) -> MavsdkClient:
    client = await MavsdkClient(handle.mavsdk_url).connect()
    await client.wait_for("health_all_ok", bool, 20.0)
    return client


async def arm_and_takeoff(c: MavsdkClient, altitude_m: float = 2.5) -> None:
    await c.action.arm()
    await c.action.takeoff()

    async def at_alt() -> bool:
        return abs((await c.position_ned())[2] + altitude_m) < 0.15 and await c.flight_mode_name() == "HOLD"

    await until(at_alt, 30.0, f"takeoff to {altitude_m} m and HOLD")


def test_discovery_health_arm_takeoff_land_autodisarm(vehicle: Any) -> None:
    h = vehicle()

    async def scenario() -> None:
        c = await connected(h)
        try:
            from mavsdk.asyncio import Autopilot

            assert await c.system.autopilot_type() == Autopilot.PX4
            assert await c.system.get_system_id() == 1
            health = await c.telemetry.health()
            assert health.is_armable and health.is_home_position_ok and health.is_local_position_ok
            assert not await c.telemetry.in_air()
            assert await c.action.get_takeoff_altitude() == pytest.approx(2.5)
            await arm_and_takeoff(c, 2.5)
            assert await c.telemetry.armed() and await c.telemetry.in_air()
            pos = await c.telemetry.position()
            assert pos.relative_altitude_m == pytest.approx(2.5, abs=0.15)
            # a disarm in the air is refused (PX4: not landed)
            from mavsdk.plugins.action import ActionError

            with pytest.raises(ActionError):
                await c.action.disarm()
            await c.action.land()
            await c.wait_for("landed_state", lambda s: s.name == "ON_GROUND", 30.0)
            t_landed_us = (await c.telemetry.attitude_quaternion()).timestamp_us
            await c.wait_for("armed", lambda a: not a, 30.0)
            waited_sim_s = ((await c.telemetry.attitude_quaternion()).timestamp_us - t_landed_us) * 1e-6
            # COM_DISARM_LAND = 2 s of vehicle time; landed_state and armed both arrive at 1 Hz of sim time
            assert waited_sim_s == pytest.approx(2.0, abs=1.1)
            assert abs((await c.position_ned())[2]) < 0.05
        finally:
            await c.close()

    run(scenario())


def test_param_get_set_changes_takeoff_altitude(vehicle: Any) -> None:
    h = vehicle()

    async def scenario() -> None:
        c = await connected(h)
        try:
            await c.param.set_param_float("MIS_TAKEOFF_ALT", 4.0)
            assert await c.param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(4.0)
            # INT32 params use PX4's bytewise encoding; MAVSDK decodes it for PX4 autopilots
            await c.param.set_param_int("COM_OBL_RC_ACT", 4)
            assert await c.param.get_param_int("COM_OBL_RC_ACT") == 4
            assert await c.param.get_param_int("MAV_SYS_ID") == 1
            all_params = await c.param.get_all_params()
            names = {p.name for p in all_params.float_params} | {p.name for p in all_params.int_params}
            assert {"MPC_XY_VEL_MAX", "COM_OF_LOSS_T", "GF_ACTION", "MIS_TAKEOFF_ALT"} <= names
            await arm_and_takeoff(c, 4.0)
        finally:
            await c.close()

    run(scenario())


def test_offboard_every_setpoint_type_moves_the_vehicle(vehicle: Any) -> None:
    h = vehicle()

    async def scenario() -> None:
        from mavsdk.plugins.offboard import (
            AccelerationNed,
            Attitude,
            AttitudeRate,
            OffboardError,
            PositionNedYaw,
            VelocityBodyYawspeed,
            VelocityNedYaw,
        )

        c = await connected(h)
        off = c.offboard
        try:
            # PX4: offboard needs the setpoint stream first
            with pytest.raises(OffboardError):
                await off.start()
            await arm_and_takeoff(c, 2.5)

            # position (type mask 0x9F8)
            await off.set_position_ned(PositionNedYaw(3.0, -2.0, -4.0, 90.0))
            await off.start()
            await until(lambda: _mode_is(c, "OFFBOARD"), 10.0, "OFFBOARD mode")

            async def at_target() -> bool:
                return distance(await c.position_ned(), (3.0, -2.0, -4.0)) < 0.25

            await until(at_target, 30.0, "position setpoint reached")
            yaw = (await c.telemetry.attitude_euler()).yaw_deg
            assert yaw == pytest.approx(90.0, abs=5.0)

            # velocity NED (0x9C7): 1.5 m/s north, level
            await off.set_velocity_ned(VelocityNedYaw(1.5, 0.0, 0.0, 90.0))
            await sim_sleep(c, 4.0)
            v = await c.velocity_ned()
            assert v[0] == pytest.approx(1.5, abs=0.2) and abs(v[1]) < 0.2 and abs(v[2]) < 0.2

            # velocity body (0x5C7, frame BODY_NED): nose east (yaw 90), forward 1 m/s = east 1 m/s
            await off.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))
            await sim_sleep(c, 4.0)
            v = await c.velocity_ned()
            assert v[1] == pytest.approx(1.0, abs=0.2) and abs(v[0]) < 0.25

            # acceleration (0xC3F): 1 m/s^2 south from rest -> speed grows ~1 m/s per s
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 90.0))
            await sim_sleep(c, 3.0)
            await off.set_acceleration_ned(AccelerationNed(-1.0, 0.0, 0.0))
            v0 = await c.velocity_ned()
            await sim_sleep(c, 1.5)
            v1 = await c.velocity_ned()
            assert v1[0] < v0[0] - 0.6 and abs(v1[2]) < 0.5

            # position + velocity feed-forward (0x9C0)
            await off.set_position_velocity_ned(PositionNedYaw(0.0, 0.0, -3.0, 0.0), VelocityNedYaw(0.0, 0.0, 0.0, 0.0))

            async def home_ish() -> bool:
                return distance(await c.position_ned(), (0.0, 0.0, -3.0)) < 0.3

            await until(home_ish, 40.0, "position+velocity setpoint reached")

            # attitude + thrust (SET_ATTITUDE_TARGET mask 7): 8 deg roll held
            hover = load_airframe(X500).hover_thrust_normalised  # PX4 thrust mapping: hover thrust holds altitude
            await off.set_attitude(Attitude(8.0, 0.0, 0.0, hover))
            await sim_sleep(c, 1.0)
            att = await c.telemetry.attitude_euler()
            assert att.roll_deg == pytest.approx(8.0, abs=1.5) and abs(att.pitch_deg) < 1.5

            # body rates + thrust (mask 128, q = 0): yaw at 30 deg/s
            await off.set_attitude_rate(AttitudeRate(0.0, 0.0, 30.0, hover))
            await sim_sleep(c, 1.0)
            rates = await c.telemetry.attitude_angular_velocity_body()
            assert math.degrees(rates.yaw_rad_s) == pytest.approx(30.0, abs=5.0)

            await off.set_position_ned(PositionNedYaw(0.0, 0.0, -3.0, 0.0))
            await until(home_ish, 40.0, "back to a position hold")
            await off.stop()
            await until(lambda: _mode_is(c, "HOLD"), 10.0, "offboard.stop -> HOLD")
        finally:
            await c.close()

    run(scenario(), timeout_s=180.0)


async def _mode_is(c: MavsdkClient, name: str) -> bool:
    return await c.flight_mode_name() == name


def test_offboard_loss_failsafe_switches_to_com_obl_rc_act_mode(vehicle: Any) -> None:
    """The controlling client disappears; a second client on the GCS link sees the failsafe mode."""
    h = vehicle(gcs=True, params={"COM_OBL_RC_ACT": 4})  # 4 = Land

    async def scenario() -> None:
        from mavsdk.plugins.offboard import PositionNedYaw

        observer = await MavsdkClient(h.gcs_url).connect()
        c = await connected(h)
        try:
            await arm_and_takeoff(c, 2.5)
            await c.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -3.0, 0.0))
            await c.offboard.start()
            await until(lambda: _mode_is(observer, "OFFBOARD"), 10.0, "OFFBOARD seen on the GCS link")
        finally:
            await c.close()  # MAVSDK stops re-sending the last setpoint only when destroyed
        t_lost = time.monotonic()
        await until(lambda: _mode_is(observer, "LAND"), 15.0, "offboard-loss failsafe to LAND")
        assert (time.monotonic() - t_lost) * h.speed_factor >= 0.9  # COM_OF_LOSS_T = 1 s sim

        async def landed() -> bool:
            return not await observer.telemetry.in_air()

        await until(landed, 60.0, "landing after the failsafe")
        await observer.close()

    run(scenario())


def test_geofence_upload_download_and_breach(vehicle: Any) -> None:
    h = vehicle(params={"GF_ACTION": 2})  # 2 = Hold on breach

    async def scenario() -> None:
        from mavsdk.plugins.geofence import FenceType, GeofenceData, Point, Polygon
        from mavsdk.plugins.offboard import PositionNedYaw, VelocityNedYaw

        from sitl_peg.link.geo import DEFAULT_HOME, ned_to_global

        c = await connected(h)
        texts: list[str] = []

        async def collect() -> None:
            async for st in c.telemetry.subscribe_status_text():
                texts.append(st.text)

        collector = asyncio.create_task(collect())
        try:
            corners = [(-6.0, -6.0), (6.0, -6.0), (6.0, 6.0), (-6.0, 6.0)]
            pts = [Point(*ned_to_global(DEFAULT_HOME, n, e, 0.0)[:2]) for n, e in corners]
            await c.geofence.upload_geofence(GeofenceData([Polygon(pts, FenceType.INCLUSION)], []))
            down = await c.geofence.download_geofence()
            assert len(down.polygons) == 1 and len(down.polygons[0].points) == 4
            assert down.polygons[0].points[1].latitude_deg == pytest.approx(pts[1].latitude_deg, abs=1e-7)
            await arm_and_takeoff(c, 2.5)
            await c.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -2.5, 0.0))
            await c.offboard.start()
            await c.offboard.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))  # fly north out of the fence
            await until(lambda: _mode_is(c, "HOLD"), 30.0, "geofence breach -> HOLD (GF_ACTION 2)")
            north = (await c.position_ned())[0]
            assert north > 5.9
            assert any("Geofence breached" in t for t in texts), texts
            await c.geofence.clear_geofence()
            down = await c.geofence.download_geofence()
            assert len(down.polygons) == 0
        finally:
            collector.cancel()
            await c.close()

    run(scenario())


def test_three_vehicles_commanded_independently(vehicle: Any) -> None:
    handles = [
        vehicle(instance=0, model=X500, params={"MIS_TAKEOFF_ALT": 2.0}),
        vehicle(instance=1, model=EVADER),
        vehicle(instance=2, model=X500, params={"MIS_TAKEOFF_ALT": 4.0}, start_ned=(5.0, 0.0, 0.0)),
    ]

    async def scenario() -> None:
        clients = [await connected(h) for h in handles]
        try:
            assert [await c.system.get_system_id() for c in clients] == [1, 2, 3]
            await asyncio.gather(arm_and_takeoff(clients[0], 2.0), arm_and_takeoff(clients[2], 4.0))
            assert not await clients[1].telemetry.armed()
            assert abs((await clients[1].position_ned())[2]) < 0.01
            p2 = await clients[2].position_ned()
            assert p2[0] == pytest.approx(5.0, abs=0.1)  # shared NED frame: started 5 m north of home
            await clients[0].action.land()
            await clients[0].wait_for("in_air", lambda a: not a, 30.0)
            assert await clients[2].telemetry.in_air()
            assert (await clients[2].position_ned())[2] == pytest.approx(-4.0, abs=0.15)
        finally:
            for c in clients:
                await c.close()

    run(scenario(), timeout_s=150.0)
