"""Simulated sensors as PX4 reports them: a GNSS receiver, the IMU (accelerometer, gyroscope, magnetometer) and
the barometer, computed from the physics' exact state plus seeded noise (deterministic per vehicle).

What they feed: GPS_RAW_INT / GPS_STATUS, HIGHRES_IMU / SCALED_IMU, SCALED_PRESSURE and the barometric
parts of ALTITUDE. The autopilot itself flies on the exact state (this vehicle has no estimator), so the
noise here is what a ground station or a script reading raw sensors sees, not what the controller sees.

Models (SI units; body frame FRD, local frame NED):

* GNSS: a 3-D fix when at least :data:`MIN_SATELLITES_3D_FIX` satellites are used (SIM_GPS_USED), a 2-D fix
  from :data:`MIN_SATELLITES_2D_FIX`, no fix below. Position error: first-order Gauss-Markov per axis
  (horizontal sigma :data:`GNSS_HORIZONTAL_SIGMA_M`, vertical :data:`GNSS_VERTICAL_SIGMA_M`, correlation time
  :data:`GNSS_CORRELATION_S`); velocity white noise :data:`GNSS_VELOCITY_SIGMA_MPS`. Reported accuracies
  (eph/epv as HDOP/VDOP, h_acc/v_acc) are those sigmas.
* IMU: specific force ``R^T (a - g e3)`` (so a vehicle at rest reads -g on z) and body rates, plus white noise;
  the magnetometer reads a fixed Earth field (:data:`EARTH_FIELD_GAUSS`, inclination
  :data:`EARTH_FIELD_INCLINATION_DEG`, declination :data:`EARTH_FIELD_DECLINATION_DEG`: roughly the field at
  PX4's default SITL home in Zurich, not a world magnetic model) rotated into the body frame.
* Barometer: International Standard Atmosphere pressure and temperature at the true altitude AMSL, plus noise.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from dataclasses import dataclass

from sitl_peg.physics.floatmath import qrotate_inv
from sitl_peg.rotations import GRAVITY_MPS2

MIN_SATELLITES_3D_FIX = 6
MIN_SATELLITES_2D_FIX = 4
GNSS_HORIZONTAL_SIGMA_M = 0.3
GNSS_VERTICAL_SIGMA_M = 0.5
GNSS_CORRELATION_S = 30.0
GNSS_VELOCITY_SIGMA_MPS = 0.05
GNSS_HDOP = 0.8
GNSS_VDOP = 1.2

ACCEL_NOISE_MPS2 = 0.02
GYRO_NOISE_RADPS = 0.002
MAG_NOISE_GAUSS = 0.002
BARO_NOISE_PA = 1.0

EARTH_FIELD_GAUSS = 0.48
EARTH_FIELD_INCLINATION_DEG = 63.5
EARTH_FIELD_DECLINATION_DEG = 3.0

ISA_SEA_LEVEL_PA = 101325.0
ISA_SEA_LEVEL_K = 288.15
ISA_LAPSE_K_PER_M = 0.0065
_ISA_EXPONENT = 5.25588

Vec3 = tuple[float, float, float]


def isa_pressure_pa(altitude_amsl_m: float) -> float:
    """International Standard Atmosphere pressure at an altitude (troposphere)."""
    return ISA_SEA_LEVEL_PA * (1.0 - ISA_LAPSE_K_PER_M * altitude_amsl_m / ISA_SEA_LEVEL_K) ** _ISA_EXPONENT


def isa_temperature_c(altitude_amsl_m: float) -> float:
    return ISA_SEA_LEVEL_K - ISA_LAPSE_K_PER_M * altitude_amsl_m - 273.15


def isa_altitude_m(pressure_pa: float) -> float:
    """Inverse of :func:`isa_pressure_pa` (pressure altitude)."""
    return ISA_SEA_LEVEL_K / ISA_LAPSE_K_PER_M * (1.0 - (pressure_pa / ISA_SEA_LEVEL_PA) ** (1.0 / _ISA_EXPONENT))


def earth_field_ned_gauss() -> Vec3:
    inc, dec = math.radians(EARTH_FIELD_INCLINATION_DEG), math.radians(EARTH_FIELD_DECLINATION_DEG)
    h = EARTH_FIELD_GAUSS * math.cos(inc)
    return (h * math.cos(dec), h * math.sin(dec), EARTH_FIELD_GAUSS * math.sin(inc))


@dataclass(frozen=True)
class GnssFix:
    """One GNSS solution: fix type per GPS_FIX_TYPE (0 no GPS, 1 no fix, 2 2-D, 3 3-D)."""

    fix_type: int
    satellites: int
    position_ned_m: Vec3  # measured (true + error)
    velocity_ned_mps: Vec3
    horizontal_accuracy_m: float
    vertical_accuracy_m: float
    speed_accuracy_mps: float
    hdop: float
    vdop: float


class GnssModel:
    """See the module docstring. ``sample`` must be called with non-decreasing sim times."""

    def __init__(self, seed: int) -> None:
        self._rng = random.Random(0x6E55 ^ seed)
        self._err = [0.0, 0.0, 0.0]
        self._last_t: float | None = None

    def sample(self, t_s: float, satellites: int, position_ned_m: Sequence[float], velocity_ned_mps: Sequence[float]) -> GnssFix:
        dt = 0.0 if self._last_t is None else max(0.0, t_s - self._last_t)
        self._last_t = t_s
        g = self._rng.gauss
        sig = (GNSS_HORIZONTAL_SIGMA_M, GNSS_HORIZONTAL_SIGMA_M, GNSS_VERTICAL_SIGMA_M)
        if dt == 0.0 and all(e == 0.0 for e in self._err):
            self._err = [g(0.0, s) for s in sig]  # start in the stationary distribution
        else:
            a = math.exp(-dt / GNSS_CORRELATION_S)
            b = math.sqrt(max(0.0, 1.0 - a * a))
            self._err = [a * e + b * g(0.0, s) for e, s in zip(self._err, sig, strict=True)]
        if satellites >= MIN_SATELLITES_3D_FIX:
            fix = 3
        elif satellites >= MIN_SATELLITES_2D_FIX:
            fix = 2
        else:
            fix = 1
        p = position_ned_m
        v = velocity_ned_mps
        e = self._err
        vs = GNSS_VELOCITY_SIGMA_MPS
        return GnssFix(
            fix_type=fix,
            satellites=satellites,
            position_ned_m=(float(p[0]) + e[0], float(p[1]) + e[1], float(p[2]) + e[2]),
            velocity_ned_mps=(float(v[0]) + g(0.0, vs), float(v[1]) + g(0.0, vs), float(v[2]) + g(0.0, vs)),
            horizontal_accuracy_m=GNSS_HORIZONTAL_SIGMA_M,
            vertical_accuracy_m=GNSS_VERTICAL_SIGMA_M,
            speed_accuracy_mps=GNSS_VELOCITY_SIGMA_MPS,
            hdop=GNSS_HDOP,
            vdop=GNSS_VDOP,
        )


@dataclass(frozen=True)
class ImuSample:
    accel_frd_mps2: Vec3
    gyro_frd_radps: Vec3
    mag_frd_gauss: Vec3
    pressure_pa: float
    temperature_c: float
    pressure_altitude_m: float


class ImuModel:
    """Accelerometer, gyroscope, magnetometer and barometer from the exact state; see the module docstring."""

    def __init__(self, seed: int) -> None:
        self._rng = random.Random(0x1A0 ^ seed)
        self._field = earth_field_ned_gauss()

    def sample(
        self,
        attitude_q_wxyz: Sequence[float],
        body_rates_frd_radps: Sequence[float],
        acceleration_ned_mps2: Sequence[float],
        altitude_amsl_m: float,
    ) -> ImuSample:
        g = self._rng.gauss
        q = (float(attitude_q_wxyz[0]), float(attitude_q_wxyz[1]), float(attitude_q_wxyz[2]), float(attitude_q_wxyz[3]))
        a = acceleration_ned_mps2
        f = qrotate_inv(q, (float(a[0]), float(a[1]), float(a[2]) - GRAVITY_MPS2))
        m = qrotate_inv(q, self._field)
        w = body_rates_frd_radps
        pressure = isa_pressure_pa(altitude_amsl_m) + g(0.0, BARO_NOISE_PA)
        return ImuSample(
            accel_frd_mps2=(f[0] + g(0.0, ACCEL_NOISE_MPS2), f[1] + g(0.0, ACCEL_NOISE_MPS2), f[2] + g(0.0, ACCEL_NOISE_MPS2)),
            gyro_frd_radps=(float(w[0]) + g(0.0, GYRO_NOISE_RADPS), float(w[1]) + g(0.0, GYRO_NOISE_RADPS),
                            float(w[2]) + g(0.0, GYRO_NOISE_RADPS)),
            mag_frd_gauss=(m[0] + g(0.0, MAG_NOISE_GAUSS), m[1] + g(0.0, MAG_NOISE_GAUSS), m[2] + g(0.0, MAG_NOISE_GAUSS)),
            pressure_pa=pressure,
            temperature_c=isa_temperature_c(altitude_amsl_m),
            pressure_altitude_m=isa_altitude_m(pressure),
        )  # fmt: skip
