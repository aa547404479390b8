"""The telemetry PX4 streams beyond the control-rate ones: GNSS, IMU, barometer, altitude, HUD, the controller's
targets, actuator outputs, estimator status, system time, wind, ground truth, and mission/orbit status.

:class:`Px4Telemetry` builds each message from the vehicle's state (kinematics as float tuples: position NED m,
velocity NED m/s, attitude quaternion wxyz, body rates FRD rad/s) and the simulated sensors
(:mod:`sitl_peg.autopilot.sensors`). Every message is also available on request (MAV_CMD_REQUEST_MESSAGE)
and at any rate (MAV_CMD_SET_MESSAGE_INTERVAL).

Default rates (Hz of sim time). PX4 streams these in its "onboard" mode (the API link, 14540+i) and "normal"
mode (the GCS link, 14550); here the API link caps each of them at 5 Hz to keep the vehicle's cost in its
50 Hz control-rate streams, and streams at a low rate the few that PX4 sends only on request but MAVSDK
subscriptions read (marked *):

=========================== =========== ======== =========== ======
message                     PX4 onboard API link PX4 normal  GCS
=========================== =========== ======== =========== ======
GPS_RAW_INT                 per fix     5        1           1
GPS_STATUS *                -           1        -           0
HIGHRES_IMU                 50          5        -           0
SCALED_IMU *                -           2        -           0
SCALED_PRESSURE *           -           2        -           0
ALTITUDE                    10          5        1           1
VFR_HUD                     10          5        4           4
ATTITUDE_TARGET             10          5        2           2
POSITION_TARGET_LOCAL_NED   10          5        1.5         1.5
POSITION_TARGET_GLOBAL_INT  10          2        1           1
SERVO_OUTPUT_RAW            10          2        1           1
ACTUATOR_OUTPUT_STATUS *    -           2        -           0
ESTIMATOR_STATUS            1           1        0.5         0.5
SYSTEM_TIME                 1           1        -           0
WIND_COV                    10          1        0.5         0.5
HIL_STATE_QUATERNION *      -           2        -           0
MISSION_CURRENT             (on change) 1        (on change) 1
ORBIT_EXECUTION_STATUS      5           2        2           2
=========================== =========== ======== =========== ======

Messages are sent only when they describe something: targets while a setpoint is tracked, orbit status in
Orbit mode. SYSTEM_TIME's Unix time is the wall-clock time at the vehicle's start plus the sim time since.
There is no wind in the simulator (WIND_COV is zero with a small variance).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

from pymavlink.dialects.v20 import common as M

from sitl_peg.autopilot.commander import Commander, FlightMode
from sitl_peg.autopilot.params import ParamReader
from sitl_peg.autopilot.sensors import GnssFix, GnssModel, ImuModel, ImuSample
from sitl_peg.autopilot.setpoints import TrajectorySetpoint
from sitl_peg.link.fastpack import Frame, FramePacker
from sitl_peg.link.geo import GeoPoint, ned_to_global
from sitl_peg.physics.floatmath import qrotate_inv, yaw_of
from sitl_peg.rotations import GRAVITY_MPS2

Kinematics = tuple[Sequence[float], Sequence[float], Sequence[float], Sequence[float]]

GPS_RAW_INT = M.MAVLINK_MSG_ID_GPS_RAW_INT
GPS_STATUS = M.MAVLINK_MSG_ID_GPS_STATUS
HIGHRES_IMU = M.MAVLINK_MSG_ID_HIGHRES_IMU
SCALED_IMU = M.MAVLINK_MSG_ID_SCALED_IMU
SCALED_PRESSURE = M.MAVLINK_MSG_ID_SCALED_PRESSURE
ALTITUDE = M.MAVLINK_MSG_ID_ALTITUDE
VFR_HUD = M.MAVLINK_MSG_ID_VFR_HUD
ATTITUDE_TARGET = M.MAVLINK_MSG_ID_ATTITUDE_TARGET
POSITION_TARGET_LOCAL_NED = M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
POSITION_TARGET_GLOBAL_INT = M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT
SERVO_OUTPUT_RAW = M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
ACTUATOR_OUTPUT_STATUS = M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
ESTIMATOR_STATUS = M.MAVLINK_MSG_ID_ESTIMATOR_STATUS
SYSTEM_TIME = M.MAVLINK_MSG_ID_SYSTEM_TIME
WIND_COV = M.MAVLINK_MSG_ID_WIND_COV
HIL_STATE_QUATERNION = M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
MISSION_CURRENT = M.MAVLINK_MSG_ID_MISSION_CURRENT
ORBIT_EXECUTION_STATUS = M.MAVLINK_MSG_ID_ORBIT_EXECUTION_STATUS

API_EXTRA_HZ: dict[int, float] = {
    GPS_RAW_INT: 5.0, GPS_STATUS: 1.0, HIGHRES_IMU: 5.0, SCALED_IMU: 2.0, SCALED_PRESSURE: 2.0, ALTITUDE: 5.0,
    VFR_HUD: 5.0, ATTITUDE_TARGET: 5.0, POSITION_TARGET_LOCAL_NED: 5.0, POSITION_TARGET_GLOBAL_INT: 2.0,
    SERVO_OUTPUT_RAW: 2.0, ACTUATOR_OUTPUT_STATUS: 2.0, ESTIMATOR_STATUS: 1.0, SYSTEM_TIME: 1.0, WIND_COV: 1.0,
    HIL_STATE_QUATERNION: 2.0, MISSION_CURRENT: 1.0, ORBIT_EXECUTION_STATUS: 2.0,
}  # fmt: skip
GCS_EXTRA_HZ: dict[int, float] = {
    GPS_RAW_INT: 1.0, GPS_STATUS: 0.0, HIGHRES_IMU: 0.0, SCALED_IMU: 0.0, SCALED_PRESSURE: 0.0, ALTITUDE: 1.0,
    VFR_HUD: 4.0, ATTITUDE_TARGET: 2.0, POSITION_TARGET_LOCAL_NED: 1.5, POSITION_TARGET_GLOBAL_INT: 1.0,
    SERVO_OUTPUT_RAW: 1.0, ACTUATOR_OUTPUT_STATUS: 0.0, ESTIMATOR_STATUS: 0.5, SYSTEM_TIME: 0.0, WIND_COV: 0.5,
    HIL_STATE_QUATERNION: 0.0, MISSION_CURRENT: 1.0, ORBIT_EXECUTION_STATUS: 2.0,
}  # fmt: skip

# ESTIMATOR_STATUS flags: attitude, horizontal/vertical velocity, relative/absolute horizontal position, absolute
# vertical position, predicted relative/absolute horizontal position (what PX4's EKF reports with a GNSS fix)
ESTIMATOR_FLAGS_GOOD = 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512
# POSITION_TARGET_TYPEMASK bits per ignored field
_IGNORE_BITS = ((1, 2, 4), (8, 16, 32), (64, 128, 256))
IGNORE_YAW, IGNORE_YAW_RATE = 1024, 2048
PWM_DISARMED_US, PWM_MIN_US, PWM_MAX_US = 900, 1000, 2000
UINT16_UNKNOWN = 65535


# precompiled packers (sitl_peg.link.fastpack): the messages above are encoded without pymavlink objects
_P_ACTUATOR_OUTPUT_STATUS = FramePacker(M.MAVLink_actuator_output_status_message)
_P_ALTITUDE = FramePacker(M.MAVLink_altitude_message)
_P_ATTITUDE_TARGET = FramePacker(M.MAVLink_attitude_target_message)
_P_ESTIMATOR_STATUS = FramePacker(M.MAVLink_estimator_status_message)
_P_GPS_RAW_INT = FramePacker(M.MAVLink_gps_raw_int_message)
_P_GPS_STATUS = FramePacker(M.MAVLink_gps_status_message)
_P_HIGHRES_IMU = FramePacker(M.MAVLink_highres_imu_message)
_P_HIL_STATE_QUATERNION = FramePacker(M.MAVLink_hil_state_quaternion_message)
_P_ORBIT_EXECUTION_STATUS = FramePacker(M.MAVLink_orbit_execution_status_message)
_P_POSITION_TARGET_GLOBAL_INT = FramePacker(M.MAVLink_position_target_global_int_message)
_P_POSITION_TARGET_LOCAL_NED = FramePacker(M.MAVLink_position_target_local_ned_message)
_P_SCALED_IMU = FramePacker(M.MAVLink_scaled_imu_message)
_P_SCALED_PRESSURE = FramePacker(M.MAVLink_scaled_pressure_message)
_P_SERVO_OUTPUT_RAW = FramePacker(M.MAVLink_servo_output_raw_message)
_P_SYSTEM_TIME = FramePacker(M.MAVLink_system_time_message)
_P_VFR_HUD = FramePacker(M.MAVLink_vfr_hud_message)
_P_WIND_COV = FramePacker(M.MAVLink_wind_cov_message)


def _frame(packer: FramePacker, *values: Any) -> Frame:
    return Frame(packer, values)


def _f(v: float) -> float:
    return 0.0 if math.isnan(v) else v  # NaN (not controlled) goes on the wire as 0 with its ignore bit set


class Px4Telemetry:
    """Builds the messages of the module docstring; ``build`` returns None when a message has nothing to say."""

    def __init__(
        self,
        *,
        commander: Commander,
        params: ParamReader,
        home: GeoPoint,
        system_id: int,
        accel_fn: Callable[[], Sequence[float] | Any],
        motors_fn: Callable[[], Sequence[float]],
        cascade: Any = None,
        boot_unix_time_us: int | None = None,
    ) -> None:
        self.commander = commander
        self.params = params
        self.home = home
        self._accel_fn = accel_fn
        self._motors_fn = motors_fn
        self.cascade = cascade
        self.boot_unix_time_us = int(time.time() * 1e6) if boot_unix_time_us is None else boot_unix_time_us
        self.gnss = GnssModel(system_id)
        self.imu = ImuModel(system_id)
        self._fix: tuple[int, GnssFix] | None = None
        self._imu_sample: tuple[int, ImuSample] | None = None
        self.mission_current_fn: Callable[[], Any] | None = None  # set by the link (the mission protocol's)

    # ---------------------------------------------------------------------------------- sensors
    def gnss_fix(self, kin: Kinematics, t_us: int) -> GnssFix:
        if self._fix is None or self._fix[0] != t_us:
            sats = int(self.params.get("SIM_GPS_USED"))
            self._fix = (t_us, self.gnss.sample(t_us * 1e-6, sats, kin[0], kin[1]))
        return self._fix[1]

    def imu_sample(self, kin: Kinematics, t_us: int) -> ImuSample:
        if self._imu_sample is None or self._imu_sample[0] != t_us:
            alt = self.home.altitude_amsl_m - float(kin[0][2])
            self._imu_sample = (t_us, self.imu.sample(kin[2], kin[3], self._accel_fn(), alt))
        return self._imu_sample[1]

    # ----------------------------------------------------------------------------------- build
    def build(self, msgid: int, kin: Kinematics, t_us: int) -> Any | None:
        builder = self._builders.get(msgid)
        return None if builder is None else builder(self, kin, t_us)

    @staticmethod
    def boot_ms(t_us: int) -> int:
        return (t_us // 1000) & 0xFFFFFFFF

    def _gps_raw_int(self, kin: Kinematics, t_us: int) -> Any:
        fix = self.gnss_fix(kin, t_us)
        p, v = fix.position_ned_m, fix.velocity_ned_mps
        lat, lon, alt = ned_to_global(self.home, p[0], p[1], p[2])
        ground = math.hypot(v[0], v[1])
        cog = round(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100) % 36000 if ground > 0.2 else UINT16_UNKNOWN
        ok = fix.fix_type >= 2
        return _frame(_P_GPS_RAW_INT,
            t_us, fix.fix_type, round(lat * 1e7) if ok else 0, round(lon * 1e7) if ok else 0,
            round(alt * 1000) if ok else 0, round(fix.hdop * 100), round(fix.vdop * 100),
            min(UINT16_UNKNOWN - 1, round(ground * 100)), cog, fix.satellites,
            round(alt * 1000) if ok else 0, round(fix.horizontal_accuracy_m * 1000),
            round(fix.vertical_accuracy_m * 1000), round(fix.speed_accuracy_mps * 1000), 0, 0,
        )  # fmt: skip

    def _gps_status(self, kin: Kinematics, t_us: int) -> Any:
        n = min(20, int(self.params.get("SIM_GPS_USED")))
        prn = [i + 1 for i in range(n)] + [0] * (20 - n)
        used = [1] * n + [0] * (20 - n)
        elev = [(20 + 7 * i) % 90 for i in range(n)] + [0] * (20 - n)
        azim = [(i * 360 // max(1, n)) * 255 // 360 for i in range(n)] + [0] * (20 - n)
        snr = [40] * n + [0] * (20 - n)
        return _frame(_P_GPS_STATUS, n, prn, used, elev, azim, snr)

    def _highres_imu(self, kin: Kinematics, t_us: int) -> Any:
        s = self.imu_sample(kin, t_us)
        a, w, m = s.accel_frd_mps2, s.gyro_frd_radps, s.mag_frd_gauss
        return _frame(_P_HIGHRES_IMU,
            t_us, a[0], a[1], a[2], w[0], w[1], w[2], m[0], m[1], m[2], s.pressure_pa / 100.0, 0.0,
            s.pressure_altitude_m, s.temperature_c, 0x1FFF, 0,
        )  # fmt: skip

    def _scaled_imu(self, kin: Kinematics, t_us: int) -> Any:
        s = self.imu_sample(kin, t_us)
        a, w, m = s.accel_frd_mps2, s.gyro_frd_radps, s.mag_frd_gauss
        mg = 1000.0 / GRAVITY_MPS2

        def i16(x: float) -> int:
            return max(-32767, min(32767, round(x)))

        return _frame(_P_SCALED_IMU,
            self.boot_ms(t_us), i16(a[0] * mg), i16(a[1] * mg), i16(a[2] * mg), i16(w[0] * 1000), i16(w[1] * 1000),
            i16(w[2] * 1000), i16(m[0] * 1000), i16(m[1] * 1000), i16(m[2] * 1000), i16(s.temperature_c * 100),
        )  # fmt: skip

    def _scaled_pressure(self, kin: Kinematics, t_us: int) -> Any:
        s = self.imu_sample(kin, t_us)
        return _frame(_P_SCALED_PRESSURE, self.boot_ms(t_us), s.pressure_pa / 100.0, 0.0, round(s.temperature_c * 100), 0)

    def _altitude(self, kin: Kinematics, t_us: int) -> Any:
        z = float(kin[0][2])
        amsl = self.home.altitude_amsl_m - z
        home_z = float(self.commander.home_position_ned_m[2])
        ground_z = home_z  # flat ground at the height of home
        return _frame(_P_ALTITUDE,
            t_us, self.imu_sample(kin, t_us).pressure_altitude_m, amsl, -z, home_z - z,
            self.home.altitude_amsl_m - ground_z, ground_z - z,
        )  # fmt: skip

    def _vfr_hud(self, kin: Kinematics, t_us: int) -> Any:
        v = kin[1]
        ground = math.hypot(float(v[0]), float(v[1]))
        hdg = round(math.degrees(yaw_of(kin[2]))) % 360
        thrust = float(getattr(self.cascade, "last_thrust_normalised", 0.0)) if self.commander.armed else 0.0
        alt = self.home.altitude_amsl_m - float(kin[0][2])
        return _frame(_P_VFR_HUD, ground, ground, hdg, max(0, min(100, round(thrust * 100))), alt, -float(v[2]))

    def _attitude_target(self, kin: Kinematics, t_us: int) -> Any | None:
        c = self.cascade
        if c is None or self.commander.last_setpoint is None:
            return None
        q = [float(x) for x in c.last_attitude_setpoint_q_wxyz]
        r = [float(x) for x in c.last_rate_setpoint_radps]
        return _frame(_P_ATTITUDE_TARGET, self.boot_ms(t_us), 0, q, r[0], r[1], r[2], float(c.last_thrust_normalised))

    def _trajectory(self) -> TrajectorySetpoint | None:
        sp = self.commander.last_setpoint
        return sp if isinstance(sp, TrajectorySetpoint) else None

    def _type_mask(self, sp: TrajectorySetpoint) -> int:
        mask = 0
        for vec, bits in zip((sp.position_ned_m, sp.velocity_ned_mps, sp.acceleration_ned_mps2), _IGNORE_BITS, strict=True):
            for x, bit in zip(vec, bits, strict=True):
                if math.isnan(x):
                    mask |= bit
        if math.isnan(sp.yaw_rad):
            mask |= IGNORE_YAW
        if math.isnan(sp.yaw_rate_radps):
            mask |= IGNORE_YAW_RATE
        return mask

    def _position_target_local(self, kin: Kinematics, t_us: int) -> Any | None:
        sp = self._trajectory()
        if sp is None:
            return None
        p, v, a = sp.position_ned_m, sp.velocity_ned_mps, sp.acceleration_ned_mps2
        return _frame(_P_POSITION_TARGET_LOCAL_NED,
            self.boot_ms(t_us), M.MAV_FRAME_LOCAL_NED, self._type_mask(sp), _f(p[0]), _f(p[1]), _f(p[2]), _f(v[0]),
            _f(v[1]), _f(v[2]), _f(a[0]), _f(a[1]), _f(a[2]), _f(sp.yaw_rad), _f(sp.yaw_rate_radps),
        )  # fmt: skip

    def _position_target_global(self, kin: Kinematics, t_us: int) -> Any | None:
        sp = self._trajectory()
        if sp is None:
            return None
        p, v, a = sp.position_ned_m, sp.velocity_ned_mps, sp.acceleration_ned_mps2
        here = kin[0]
        n = float(here[0]) if math.isnan(p[0]) else float(p[0])
        e = float(here[1]) if math.isnan(p[1]) else float(p[1])
        d = float(here[2]) if math.isnan(p[2]) else float(p[2])
        lat, lon, alt = ned_to_global(self.home, n, e, d)
        return _frame(_P_POSITION_TARGET_GLOBAL_INT,
            self.boot_ms(t_us), M.MAV_FRAME_GLOBAL_INT, self._type_mask(sp), round(lat * 1e7), round(lon * 1e7), alt,
            _f(v[0]), _f(v[1]), _f(v[2]), _f(a[0]), _f(a[1]), _f(a[2]), _f(sp.yaw_rad), _f(sp.yaw_rate_radps),
        )  # fmt: skip

    def _servo_output_raw(self, kin: Kinematics, t_us: int) -> Any:
        motors = [float(x) for x in self._motors_fn()]
        armed = self.commander.armed
        pwm = [round(PWM_MIN_US + (PWM_MAX_US - PWM_MIN_US) * m) if armed else PWM_DISARMED_US for m in motors[:8]]
        pwm += [0] * (16 - len(pwm))
        return _frame(_P_SERVO_OUTPUT_RAW, t_us & 0xFFFFFFFF, 0, *pwm)

    def _actuator_output_status(self, kin: Kinematics, t_us: int) -> Any:
        motors = [float(x) for x in self._motors_fn()][:32]
        return _frame(_P_ACTUATOR_OUTPUT_STATUS, t_us, len(motors), motors + [0.0] * (32 - len(motors)))

    def _estimator_status(self, kin: Kinematics, t_us: int) -> Any:
        return _frame(_P_ESTIMATOR_STATUS, t_us, ESTIMATOR_FLAGS_GOOD, 0.05, 0.05, 0.05, 0.05, 0.0, 0.0, 0.05, 0.05)

    def _system_time(self, kin: Kinematics, t_us: int) -> Any:
        return _frame(_P_SYSTEM_TIME, self.boot_unix_time_us + t_us, self.boot_ms(t_us))

    def _wind_cov(self, kin: Kinematics, t_us: int) -> Any:
        alt = self.home.altitude_amsl_m - float(kin[0][2])
        return _frame(_P_WIND_COV, t_us, 0.0, 0.0, 0.0, 0.01, 0.01, alt, 0.1, 0.1)

    def _hil_state_quaternion(self, kin: Kinematics, t_us: int) -> Any:
        p, v, q, w = kin
        lat, lon, alt = ned_to_global(self.home, float(p[0]), float(p[1]), float(p[2]))
        a = self._accel_fn()
        qq = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        f = qrotate_inv(qq, (float(a[0]), float(a[1]), float(a[2]) - GRAVITY_MPS2))
        mg = 1000.0 / GRAVITY_MPS2

        def i16(x: float) -> int:
            return max(-32767, min(32767, round(x)))

        speed_cm = min(65535, round(math.sqrt(sum(float(x) ** 2 for x in v)) * 100))
        return _frame(_P_HIL_STATE_QUATERNION,
            t_us, list(qq), float(w[0]), float(w[1]), float(w[2]), round(lat * 1e7), round(lon * 1e7),
            round(alt * 1000), i16(float(v[0]) * 100), i16(float(v[1]) * 100), i16(float(v[2]) * 100),
            speed_cm, speed_cm, i16(f[0] * mg), i16(f[1] * mg), i16(f[2] * mg),
        )  # fmt: skip

    def _mission_current(self, kin: Kinematics, t_us: int) -> Any | None:
        return None if self.mission_current_fn is None else self.mission_current_fn()

    def _orbit_execution_status(self, kin: Kinematics, t_us: int) -> Any | None:
        c = self.commander
        if c.mode != FlightMode.ORBIT:
            return None
        req = c.orbit.req
        lat, lon, alt = ned_to_global(self.home, req.centre_ne_m[0], req.centre_ne_m[1], req.z_ned_m)
        return _frame(_P_ORBIT_EXECUTION_STATUS, t_us, req.radius_m, M.MAV_FRAME_GLOBAL, round(lat * 1e7), round(lon * 1e7), alt)

    _builders: ClassVar[dict[int, Callable[[Px4Telemetry, Kinematics, int], Any | None]]] = {
        GPS_RAW_INT: _gps_raw_int, GPS_STATUS: _gps_status, HIGHRES_IMU: _highres_imu, SCALED_IMU: _scaled_imu,
        SCALED_PRESSURE: _scaled_pressure, ALTITUDE: _altitude, VFR_HUD: _vfr_hud, ATTITUDE_TARGET: _attitude_target,
        POSITION_TARGET_LOCAL_NED: _position_target_local, POSITION_TARGET_GLOBAL_INT: _position_target_global,
        SERVO_OUTPUT_RAW: _servo_output_raw, ACTUATOR_OUTPUT_STATUS: _actuator_output_status,
        ESTIMATOR_STATUS: _estimator_status, SYSTEM_TIME: _system_time, WIND_COV: _wind_cov,
        HIL_STATE_QUATERNION: _hil_state_quaternion, MISSION_CURRENT: _mission_current,
        ORBIT_EXECUTION_STATUS: _orbit_execution_status,
    }  # fmt: skip
