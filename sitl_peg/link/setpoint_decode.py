"""SET_POSITION_TARGET_LOCAL_NED / SET_ATTITUDE_TARGET -> the cascade's setpoints, with validation.

Pure functions: a message-like object in, a :class:`TrajectorySetpoint` / :class:`AttitudeSetpoint` out, or
:class:`SetpointRejected` naming the field and the problem. PX4 semantics: an ignored field becomes NaN
(not controlled). Every field the type mask says is used must be finite and physically plausible.

Frames (``coordinate_frame``): 1 LOCAL_NED; 7 LOCAL_OFFSET_NED (position relative to the current one);
8 BODY_NED (velocity/acceleration in the yaw-aligned body frame, position relative to the current one, as
MAVSDK's ``set_velocity_body`` uses it); 9 BODY_OFFSET_NED (same as 8). Yaw is absolute in every frame.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sitl_peg.autopilot.setpoints import AttitudeSetpoint, TrajectorySetpoint

# SET_POSITION_TARGET_* type_mask bits (POSITION_TARGET_TYPEMASK)
IGNORE_PX, IGNORE_PY, IGNORE_PZ = 1, 2, 4
IGNORE_VX, IGNORE_VY, IGNORE_VZ = 8, 16, 32
IGNORE_AX, IGNORE_AY, IGNORE_AZ = 64, 128, 256
FORCE_SET = 512
IGNORE_YAW, IGNORE_YAW_RATE = 1024, 2048
_ALL_MOTION = 0x1FF  # every position, velocity and acceleration bit

# SET_ATTITUDE_TARGET type_mask bits (ATTITUDE_TARGET_TYPEMASK)
ATT_IGNORE_ROLL_RATE, ATT_IGNORE_PITCH_RATE, ATT_IGNORE_YAW_RATE = 1, 2, 4
ATT_THRUST_BODY_SET = 32
ATT_IGNORE_THROTTLE = 64
ATT_IGNORE_ATTITUDE = 128

FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = 1, 7, 8, 9
SUPPORTED_FRAMES = (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)

# Plausibility limits: anything beyond is a corrupted or hostile message, not a flight command.
MAX_ABS_POSITION_M = 1.0e5
MAX_ABS_VELOCITY_MPS = 100.0
MAX_ABS_ACCELERATION_MPS2 = 100.0
MAX_ABS_YAW_RAD = 4.0 * math.pi
MAX_ABS_RATE_RADPS = 50.0


class SetpointRejected(ValueError):
    """A setpoint message that must be ignored; ``unsupported`` distinguishes 'cannot' from 'invalid'."""

    def __init__(self, message: str, unsupported: bool = False) -> None:
        super().__init__(message)
        self.unsupported = unsupported


def _checked(name: str, value: float, limit: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise SetpointRejected(f"{name} is not finite ({v!r})")
    if abs(v) > limit:
        raise SetpointRejected(f"{name}={v:g} exceeds the plausible limit {limit:g}")
    return v


def _group(msg: Any, names: tuple[str, str, str], bits: tuple[int, int, int], mask: int, limit: float) -> list[float]:
    nan = math.nan
    return [nan if mask & bit else _checked(name, getattr(msg, name), limit) for name, bit in zip(names, bits, strict=True)]


def decode_position_target_local_ned(
    msg: Any, current_position_ned_m: np.ndarray, current_yaw_rad: float
) -> TrajectorySetpoint:
    """Decode SET_POSITION_TARGET_LOCAL_NED (fields as in pymavlink) into a trajectory setpoint."""
    mask = int(msg.type_mask)
    frame = int(msg.coordinate_frame)
    if frame not in SUPPORTED_FRAMES:
        raise SetpointRejected(f"coordinate_frame {frame} not supported (use {SUPPORTED_FRAMES})", unsupported=True)
    if mask & FORCE_SET:
        raise SetpointRejected("type_mask FORCE_SET (force setpoint) not supported", unsupported=True)
    pos = _group(msg, ("x", "y", "z"), (IGNORE_PX, IGNORE_PY, IGNORE_PZ), mask, MAX_ABS_POSITION_M)
    vel = _group(msg, ("vx", "vy", "vz"), (IGNORE_VX, IGNORE_VY, IGNORE_VZ), mask, MAX_ABS_VELOCITY_MPS)
    acc = _group(msg, ("afx", "afy", "afz"), (IGNORE_AX, IGNORE_AY, IGNORE_AZ), mask, MAX_ABS_ACCELERATION_MPS2)
    yaw = float("nan") if mask & IGNORE_YAW else _checked("yaw", msg.yaw, MAX_ABS_YAW_RAD)
    yaw_rate = float("nan") if mask & IGNORE_YAW_RATE else _checked("yaw_rate", msg.yaw_rate, MAX_ABS_RATE_RADPS)
    if (mask & _ALL_MOTION) == _ALL_MOTION:
        raise SetpointRejected(f"type_mask 0x{mask:X} ignores position, velocity and acceleration")
    if frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
        c, s = math.cos(current_yaw_rad), math.sin(current_yaw_rad)

        def rotate(v: list[float]) -> list[float]:
            # NaN components stay NaN only if both horizontal components are free; mixing is meaningless
            if math.isnan(v[0]) != math.isnan(v[1]):
                raise SetpointRejected("body-frame setpoint must give both horizontal components or neither")
            return [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]

        pos, vel, acc = rotate(pos), rotate(vel), rotate(acc)
    position = np.array(pos)
    if frame != FRAME_LOCAL_NED:
        position = position + np.asarray(current_position_ned_m, dtype=float)
    return TrajectorySetpoint(
        position_ned_m=position, velocity_ned_mps=np.array(vel), acceleration_ned_mps2=np.array(acc), yaw_rad=yaw,
        yaw_rate_radps=yaw_rate,
    )  # fmt: skip


def decode_attitude_target(msg: Any) -> AttitudeSetpoint:
    """Decode SET_ATTITUDE_TARGET: attitude + thrust (mask 7) or body rates + thrust (mask 128, q = 0)."""
    mask = int(msg.type_mask)
    if mask & ATT_IGNORE_THROTTLE:
        raise SetpointRejected("SET_ATTITUDE_TARGET without thrust (IGNORE_THROTTLE) not supported", unsupported=True)
    if mask & ATT_THRUST_BODY_SET:
        raise SetpointRejected("SET_ATTITUDE_TARGET thrust_body not supported", unsupported=True)
    thrust = float(msg.thrust)
    if not math.isfinite(thrust) or not 0.0 <= thrust <= 1.0:
        raise SetpointRejected(f"thrust={thrust!r} outside [0, 1]")
    q_wxyz: np.ndarray | None = None
    if not mask & ATT_IGNORE_ATTITUDE:
        q = np.array([float(v) for v in msg.q])
        if not np.all(np.isfinite(q)):
            raise SetpointRejected(f"q={q.tolist()} is not finite")
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > 0.1:
            raise SetpointRejected(f"q={q.tolist()} is not a unit quaternion (norm {n:.3g})")
        q_wxyz = q / n
    rate_bits = (ATT_IGNORE_ROLL_RATE, ATT_IGNORE_PITCH_RATE, ATT_IGNORE_YAW_RATE)
    rates: np.ndarray | None = None
    if (mask & 7) != 7:
        rates = np.zeros(3)
        for i, (name, bit) in enumerate(zip(("body_roll_rate", "body_pitch_rate", "body_yaw_rate"), rate_bits)):
            if not mask & bit:
                rates[i] = _checked(name, getattr(msg, name), MAX_ABS_RATE_RADPS)
    if q_wxyz is None and rates is None:
        raise SetpointRejected(f"type_mask 0x{mask:X} ignores both attitude and body rates")
    return AttitudeSetpoint(thrust_normalised=thrust, attitude_q_wxyz=q_wxyz, body_rates_radps=rates)
