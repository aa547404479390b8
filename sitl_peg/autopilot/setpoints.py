"""Setpoints the autopilot's control cascade consumes: the contract between the MAVLink edge and the
firmware logic.

They mirror PX4's ``trajectory_setpoint`` and ``vehicle_attitude_setpoint`` uORB topics: a field that is
NaN is not controlled (PX4 semantics), so one type covers every SET_POSITION_TARGET_LOCAL_NED type mask.
All vectors are NED in SI units.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def _nan3() -> FloatArray:
    return np.full(3, np.nan)


@dataclass
class TrajectorySetpoint:
    """Position / velocity / acceleration setpoint in local NED; NaN components are free."""

    position_ned_m: FloatArray = field(default_factory=_nan3)
    velocity_ned_mps: FloatArray = field(default_factory=_nan3)
    acceleration_ned_mps2: FloatArray = field(default_factory=_nan3)
    yaw_rad: float = float("nan")
    yaw_rate_radps: float = float("nan")


@dataclass
class AttitudeSetpoint:
    """Attitude (or body-rate) plus collective thrust setpoint.

    ``attitude_q_wxyz`` is None when only body rates are commanded (MAVSDK set_attitude_rate sends
    q = 0); ``body_rates_radps`` is None when only the attitude is commanded. ``thrust_normalised`` is
    the collective thrust in [0, 1] of the maximum, as PX4 interprets SET_ATTITUDE_TARGET thrust.
    """

    thrust_normalised: float
    attitude_q_wxyz: FloatArray | None = None
    body_rates_radps: FloatArray | None = None


Setpoint = TrajectorySetpoint | AttitudeSetpoint
