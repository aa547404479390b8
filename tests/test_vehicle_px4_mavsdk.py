"""A PX4 user's MAVSDK scripts against real ``sitl-peg vehicle`` processes, checked against the motion and the
answers: missions (``mission``, ``mission_raw`` with a QGroundControl ``.plan``), Goto / speed / Orbit / Return,
the telemetry subscriptions, parameters (PX4 names, refusals, a QGC ``.params`` file), the virtual joystick,
and the services that answer at once (log files, FTP, shell, calibration)."""

from __future__ import annotations

import asyncio
import math
import time
from pathlib import Path
from typing import Any

import pytest
from test_vehicle_mavsdk import _mode_is, arm_and_takeoff, connected, run, sim_sleep, until
from vehicle_helpers import REPO, MavsdkClient, distance

from sitl_peg.link.geo import DEFAULT_HOME, ned_to_global

pytestmark = pytest.mark.slow

K = 8.0  # speed factor: these scripts fly tens of seconds of sim time
DATA = REPO / "tests" / "data"


def latlon(north_m: float, east_m: float) -> tuple[float, float]:
    lat, lon, _ = ned_to_global(DEFAULT_HOME, north_m, east_m, 0.0)
    return lat, lon


async def track(c: MavsdkClient, sim_s: float) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """(position, velocity) NED samples over ``sim_s`` of the vehicle's clock."""
    out = []
    t0 = (await c.telemetry.attitude_quaternion()).timestamp_us
    deadline = time.monotonic() + 20.0 + 4.0 * sim_s
    while time.monotonic() < deadline:
        pv = await c.telemetry.position_velocity_ned()
        p, v = pv.position, pv.velocity
        out.append(((p.north_m, p.east_m, p.down_m), (v.north_m_s, v.east_m_s, v.down_m_s)))
        if (await c.telemetry.attitude_quaternion()).timestamp_us - t0 >= sim_s * 1e6:
            return out
        await asyncio.sleep(0.01)
    raise AssertionError(f"vehicle time did not advance {sim_s} s")


async def track_until(c: MavsdkClient, cond: Any, timeout_s: float, what: str) -> list[tuple[tuple[float, ...], tuple[float, ...], str]]:
    """(position, velocity, flight mode) samples until ``await cond()`` is true."""
    out = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pv = await c.telemetry.position_velocity_ned()
        p, v = pv.position, pv.velocity
        out.append(((p.north_m, p.east_m, p.down_m), (v.north_m_s, v.east_m_s, v.down_m_s), await c.flight_mode_name()))
        if await cond():
            return out
        await asyncio.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _speed_xy(v: tuple[float, ...]) -> float:
    return math.hypot(v[0], v[1])


# ------------------------------------------------------------------------------------------------ missions
def test_mission_plan_flies_with_progress_pause_resume_and_rtl_after(vehicle: Any) -> None:
    h = vehicle(params={"RTL_RETURN_ALT": 8.0, "RTL_DESCEND_ALT": 5.0})

    async def scenario() -> None:
        from mavsdk.asyncio.plugins.mission import MissionAsync
        from mavsdk.plugins.mission import MissionItem, MissionPlan

        c = await connected(h)
        mission = MissionAsync(c.system)
        progress: list[tuple[int, int]] = []

        async def collect() -> None:
            async for p in mission.subscribe_mission_progress():
                progress.append((p.current, p.total))

        task = asyncio.create_task(collect())
        try:
            def item(n: float, e: float, alt: float, **kw: Any) -> MissionItem:
                lat, lon = latlon(n, e)
                return MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=alt, **kw)

            plan = MissionPlan([
                item(0.0, 0.0, 4.0, vehicle_action=MissionItem.VehicleAction.TAKEOFF),
                item(30.0, 0.0, 4.0, speed_m_s=6.0, is_fly_through=True, acceptance_radius_m=2.0),
                item(30.0, 30.0, 6.0, is_fly_through=False, acceptance_radius_m=1.0, yaw_deg=90.0),
                item(0.0, 30.0, 5.0, loiter_time_s=1.0, acceptance_radius_m=1.0),
            ])  # fmt: skip
            await mission.set_return_to_launch_after_mission(True)
            await mission.upload_mission(plan)
            down = await mission.download_mission()
            assert len(down.mission_items) == 4
            await c.action.arm()
            await mission.start_mission()
            await until(lambda: _mode_is(c, "MISSION"), 10.0, "MISSION mode")

            async def at_item(i: int) -> bool:
                return bool(progress) and progress[-1][0] >= i

            samples = await track_until(c, lambda: at_item(2), 60.0, "mission item 2")
            assert max(_speed_xy(v) for _, v, _ in samples) == pytest.approx(5.0, abs=0.4)  # MPC_XY_CRUISE
            await mission.pause_mission()
            await until(lambda: _mode_is(c, "HOLD"), 10.0, "pause -> HOLD")
            await sim_sleep(c, 4.0)
            assert _speed_xy(await c.velocity_ned()) < 0.3  # stopped
            await mission.start_mission()  # resume at the current item
            samples = await track_until(c, lambda: _mode_is(c, "RETURN_TO_LAUNCH"), 60.0, "RTL after the mission")
            assert 5.6 < max(_speed_xy(v) for _, v, _ in samples) < 7.0  # item 1's 6 m/s, after it (+ tracking overshoot)
            for target in ((30.0, 30.0, -6.0), (0.0, 30.0, -5.0)):
                assert min(distance(p, target) for p, _, _ in samples) < 1.2
            await until(mission.is_mission_finished, 10.0, "MAVSDK to report the mission finished")
            samples = await track_until(c, lambda: _disarmed(c), 90.0, "landing at home after RTL")
            assert max(-p[2] for p, _, m in samples if m == "RETURN_TO_LAUNCH") == pytest.approx(8.0, abs=0.5)
            assert math.hypot(*(await c.position_ned())[:2]) < 0.7
            currents = [cur for cur, _ in progress]
            assert currents == sorted(currents) and progress[-1] == (4, 4)
        finally:
            task.cancel()
            mission.destroy() if hasattr(mission, "destroy") else None
            await c.close()

    run(scenario(), timeout_s=240.0)


async def _disarmed(c: MavsdkClient) -> bool:
    return not await c.telemetry.armed()


def test_qgc_plan_through_mission_raw(vehicle: Any) -> None:
    h = vehicle()

    async def scenario() -> None:
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync

        c = await connected(h)
        raw = MissionRawAsync(c.system)
        reached: list[int] = []

        async def collect() -> None:
            async for p in raw.subscribe_mission_progress():
                reached.append(p.current)

        task = asyncio.create_task(collect())
        try:
            imported = await raw.import_qgroundcontrol_mission(str(DATA / "small_mission.plan"))
            items = imported.mission_items
            assert [it.command for it in items] == [22, 178, 16, 16, 20]
            await raw.upload_mission(items)
            back = await raw.download_mission()
            assert [(b.command, b.x, b.y, b.z) for b in back] == [(i.command, i.x, i.y, i.z) for i in items]
            await c.action.arm()
            await raw.start_mission()
            samples = await track_until(c, lambda: _mode_is(c, "RETURN_TO_LAUNCH"), 90.0, "the plan's RTL item")
            assert 7.5 < max(_speed_xy(v) for _, v, _ in samples) < 9.2  # its DO_CHANGE_SPEED 8 m/s (+ tracking overshoot)
            assert min(distance(p, (50.0, 50.0, -7.0)) for p, _, _ in samples) < 1.0  # hold 2 s: flown to the point
            await track_until(c, lambda: _disarmed(c), 120.0, "landing after the plan")
            assert math.hypot(*(await c.position_ned())[:2]) < 0.7
            assert reached and max(reached) >= 4
        finally:
            task.cancel()
            await c.close()

    run(scenario(), timeout_s=240.0)


# ------------------------------------------------------------------------------------------------ actions
def test_goto_speed_orbit_and_return_phases(vehicle: Any) -> None:
    h = vehicle(params={"RTL_RETURN_ALT": 10.0, "RTL_DESCEND_ALT": 4.0, "RTL_LAND_DELAY": 2.0})

    async def scenario() -> None:
        from mavsdk.plugins.action import OrbitYawBehavior

        c = await connected(h)
        try:
            await arm_and_takeoff(c, 2.5)
            lat, lon = latlon(20.0, 0.0)
            await c.action.goto_location(lat, lon, DEFAULT_HOME.altitude_amsl_m + 5.0, 0.0)
            await until(lambda: _mode_is(c, "HOLD"), 10.0, "HOLD")

            async def at(target: tuple[float, float, float]) -> bool:
                return distance(await c.position_ned(), target) < 0.4

            await until(lambda: at((20.0, 0.0, -5.0)), 40.0, "goto (20, 0, -5)")
            lat, lon = latlon(-20.0, 0.0)
            await c.action.goto_location(lat, lon, DEFAULT_HOME.altitude_amsl_m + 5.0, 0.0)
            await sim_sleep(c, 2.0)
            await c.action.set_current_speed(2.0)
            fast = await track(c, 4.0)
            assert _speed_xy(fast[-1][1]) == pytest.approx(2.0, abs=0.25)
            lat, lon = latlon(0.0, 0.0)
            await c.action.do_orbit(6.0, 3.0, OrbitYawBehavior.HOLD_FRONT_TO_CIRCLE_CENTER, lat, lon, DEFAULT_HOME.altitude_amsl_m + 5.0)
            await until(lambda: _mode_is(c, "POSCTL"), 10.0, "POSCTL")  # PX4 reports Orbit as POSCTL

            async def on_circle() -> bool:
                p = await c.position_ned()
                return abs(math.hypot(p[0], p[1]) - 6.0) < 0.3 and _speed_xy(await c.velocity_ned()) > 2.7

            await until(on_circle, 40.0, "orbit radius 6 m at 3 m/s")
            await sim_sleep(c, 3.0)
            circle = await track(c, 4.0)
            assert max(abs(math.hypot(p[0], p[1]) - 6.0) for p, _ in circle) < 0.8
            assert sum(_speed_xy(v) for _, v in circle) / len(circle) == pytest.approx(3.0, abs=0.3)
            await c.action.return_to_launch()
            rtl = await track_until(c, lambda: _disarmed(c), 120.0, "return, descend, loiter, land")
            heights = [(-p[2], math.hypot(p[0], p[1])) for p, _, _ in rtl]
            # 6 m from home, inside RTL_MIN_DIST (10 m): the RTL_CONE_ANG 45 deg cone gives 6 m, not RTL_RETURN_ALT 10 m
            assert max(h_ for h_, _ in heights) == pytest.approx(6.0, abs=0.4)
            loiter = [h_ for h_, d in heights if d < 0.5 and abs(h_ - 4.0) < 0.3]
            assert len(loiter) > 5  # held at RTL_DESCEND_ALT above home before landing
            assert math.hypot(*(await c.position_ned())[:2]) < 0.7
        finally:
            await c.close()

    run(scenario(), timeout_s=240.0)


# ------------------------------------------------------------------------------------------------ telemetry
def test_every_telemetry_subscription_delivers(vehicle: Any) -> None:
    h = vehicle(speed_factor=2.0)

    async def scenario() -> None:
        from mavsdk.plugins.telemetry import FixType

        c = await connected(h)
        t = c.telemetry
        home_lat = DEFAULT_HOME.latitude_deg
        checks: dict[str, Any] = {
            "gps_info": lambda g: g.fix_type == FixType.FIX_3D and g.num_satellites == 10,
            "raw_gps": lambda g: abs(g.latitude_deg - home_lat) < 1e-4 and g.hdop > 0,
            "imu": lambda i: abs(i.acceleration_frd.down_m_s2 + 9.81) < 0.2,
            "scaled_imu": lambda i: abs(i.acceleration_frd.down_m_s2 + 9.81) < 0.3,
            "altitude": lambda a: abs(a.altitude_amsl_m - DEFAULT_HOME.altitude_amsl_m) < 0.1,
            "scaled_pressure": lambda p: 900.0 < p.absolute_pressure_hpa < 1000.0,
            "unix_epoch_time": lambda u: u > 1_600_000_000_000_000,
            "wind": lambda w: abs(w.wind_x_ned_m_s) < 1e-6,
            "ground_truth": lambda g: abs(g.latitude_deg - home_lat) < 1e-5,
            "actuator_output_status": lambda a: a.active == 4,
            "fixedwing_metrics": lambda f: f.groundspeed_m_s < 0.1,
            "attitude_quaternion": lambda q: abs(q.w) > 0.9,
            "heading": lambda hd: 0.0 <= hd.heading_deg < 360.0,
        }

        async def first(name: str, ok: Any) -> str:
            async for value in getattr(t, f"subscribe_{name}")():
                if ok(value):
                    return name
            return ""

        try:
            got = await asyncio.wait_for(asyncio.gather(*(first(n, ok) for n, ok in checks.items())), 30.0)
            assert sorted(got) == sorted(checks)
        finally:
            await c.close()

    run(scenario(), timeout_s=90.0)


# ------------------------------------------------------------------------------------------------ params
def test_params_px4_names_refusals_and_a_qgc_params_file(vehicle: Any) -> None:
    h = vehicle(extra_args=["--params", str(DATA / "x500_custom.params")])

    async def scenario() -> None:
        from mavsdk.plugins.param import ParamError, ParamResult

        c = await connected(h)
        p = c.param
        try:
            assert await p.get_param_float("MPC_XY_CRUISE") == pytest.approx(7.0)  # from the file
            assert await p.get_param_float("NAV_ACC_RAD") == pytest.approx(3.0)
            assert await p.get_param_int("COM_RC_IN_MODE") == 1
            assert await p.get_param_int("MAV_SYS_ID") == 1  # the file's 7 is not taken: sysid is the instance's
            assert await p.get_param_float("RTL_DESCEND_ALT") == pytest.approx(8.0)
            await p.set_param_float("RTL_LAND_DELAY", 3.0)
            assert await p.get_param_float("RTL_LAND_DELAY") == pytest.approx(3.0)
            t0 = time.monotonic()
            await p.set_param_float("MPC_XY_CRUISE", 50.0)  # outside its range: stored as PX4 does
            assert await p.get_param_float("MPC_XY_CRUISE") == pytest.approx(50.0)
            with pytest.raises(ParamError) as e:
                await p.get_param_float("NO_SUCH_PARAM")
            assert e.value.result == ParamResult.DOES_NOT_EXIST
            assert time.monotonic() - t0 < 2.0  # answered, not timed out (MAVSDK's timeout is 3 s per request)
            await p.set_param_float("MPC_XY_CRUISE", 7.0)
            assert await p.get_param_float("MPC_XY_CRUISE") == pytest.approx(7.0)
            every = await p.get_all_params()
            assert len(every.float_params) + len(every.int_params) > 140
        finally:
            await c.close()

    run(scenario())


# ------------------------------------------------------------------------------------------------ joystick
def test_manual_control_position_and_altitude_mode(vehicle: Any) -> None:
    h = vehicle(speed_factor=4.0)

    async def scenario() -> None:
        from mavsdk.asyncio.plugins.manual_control import ManualControlAsync

        c = await connected(h)
        mc = ManualControlAsync(c.system)
        sticks = {"x": 0.0, "y": 0.0, "z": 0.5, "r": 0.0, "on": True}

        async def joystick() -> None:
            while sticks["on"]:
                await mc.set_manual_control_input(sticks["x"], sticks["y"], sticks["z"], sticks["r"])
                await asyncio.sleep(0.02)

        # the joystick streams from this test's event loop: a 3 s (sim) loss timeout instead of PX4's 0.5 s lets it
        # stall for 0.75 s of wall time on a busy machine before the vehicle reads it as lost
        await c.param.set_param_float("COM_RC_LOSS_T", 3.0)
        task = asyncio.create_task(joystick())
        try:
            await asyncio.sleep(0.3)
            await mc.start_position_control()
            await until(lambda: _mode_is(c, "POSCTL"), 10.0, "POSCTL")  # the telemetry's mode follows the ack
            await c.action.arm()
            sticks["z"] = 0.9  # climb
            await until(lambda: _height_above(c, 3.0), 30.0, "climb on the throttle")
            sticks["z"] = 0.5
            await sim_sleep(c, 2.0)
            h0 = -(await c.position_ned())[2]
            sticks["x"] = 0.6  # forward (north)
            await sim_sleep(c, 4.0)
            v = await c.velocity_ned()
            assert v[0] == pytest.approx((0.6 - 0.1) / 0.9 * 10.0, abs=0.5) and abs(v[1]) < 0.5
            assert -(await c.position_ned())[2] == pytest.approx(h0, abs=0.4)
            sticks["x"] = 0.0
            await sim_sleep(c, 4.0)
            here = await c.position_ned()
            await sim_sleep(c, 2.0)
            assert distance(await c.position_ned(), here) < 0.3  # centred sticks hold the position
            await mc.start_altitude_control()
            await until(lambda: _mode_is(c, "ALTCTL"), 10.0, "ALTCTL")
            sticks["y"] = 0.5  # tilt right: accelerate east
            await sim_sleep(c, 2.0)
            assert (await c.velocity_ned())[1] > 1.0
            sticks["y"] = 0.0
            sticks["on"] = False  # joystick lost: NAV_RCL_ACT 2 = Return
            await until(lambda: _mode_is(c, "RETURN_TO_LAUNCH"), 20.0, "manual control loss -> RTL")
        finally:
            sticks["on"] = False
            task.cancel()
            await c.close()

    run(scenario(), timeout_s=150.0)


async def _height_above(c: MavsdkClient, h: float) -> bool:
    return -(await c.position_ned())[2] > h


# ------------------------------------------------------------------------------------------------ services
def test_services_answer_at_once_log_files_ftp_shell_calibration(vehicle: Any, tmp_path: Path) -> None:
    h = vehicle(speed_factor=4.0)

    async def scenario() -> None:
        from mavsdk.asyncio.plugins.calibration import CalibrationAsync
        from mavsdk.asyncio.plugins.ftp import FtpAsync
        from mavsdk.asyncio.plugins.log_files import LogFilesAsync
        from mavsdk.asyncio.plugins.shell import ShellAsync
        from mavsdk.plugins.calibration import CalibrationError, CalibrationResult
        from mavsdk.plugins.ftp import FtpError, FtpResult
        from mavsdk.plugins.shell import Device
        from pyulog import ULog

        c = await connected(h)
        logs, ftp, shell, cal = LogFilesAsync(c.system), FtpAsync(c.system), ShellAsync(c.system), CalibrationAsync(c.system)
        try:
            await arm_and_takeoff(c, 2.5)
            await c.action.land()
            await c.wait_for("armed", lambda a: not a, 60.0)
            t0 = time.monotonic()
            entries = await logs.get_entries()
            assert len(entries) == 1 and entries[0].size_bytes > 1000
            path = tmp_path / "flight.ulg"
            async for _result, _progress in logs.download_log_file(entries[0], str(path)):
                pass
            ulog = ULog(str(path))
            z = ulog.get_dataset("vehicle_local_position").data["z"]
            assert min(z) < -2.0 and max(z) > -0.1  # the takeoff and the landing
            with pytest.raises(FtpError) as e:
                await ftp.list_directory("/")
            assert e.value.result == FtpResult.UNSUPPORTED
            out: list[str] = []

            async def read() -> None:
                async for r in shell.subscribe_receive():
                    out.append(r.data)

            reader = asyncio.create_task(read())
            await shell.send("ver all", Device.SHELL)
            await until(lambda: _contains(out, "PX4_SITL"), 10.0, "shell answer")
            reader.cancel()
            results = [result async for result, _data in cal.calibrate_gyro()]
            assert results[-1] == CalibrationResult.SUCCESS
            with pytest.raises(CalibrationError) as ce:
                async for _r, _d in cal.calibrate_accelerometer():
                    pass
            assert ce.value.result == CalibrationResult.FAILED  # at once, with PX4's "[cal] calibration failed" text
            assert time.monotonic() - t0 < 30.0
        finally:
            await c.close()

    run(scenario(), timeout_s=150.0)


async def _contains(out: list[str], text: str) -> bool:
    return text in "".join(out)
