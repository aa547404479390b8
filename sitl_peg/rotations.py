"""Quaternion and rotation helpers shared by physics, autopilot and guidance.

Quaternions are (w, x, y, z), Hamilton convention, rotating FRD body vectors into NED:
``v_ned = R(q) @ v_body``. Euler angles are ZYX (yaw, pitch, roll) and appear only at the edges
(MAVLink ATTITUDE, user input), never inside the dynamics.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

GRAVITY_MPS2 = 9.80665
E3_DOWN = np.array([0.0, 0.0, 1.0])


def quat_multiply(q: FloatArray, r: FloatArray) -> FloatArray:
    """Hamilton product q ⊗ r."""
    w0, x0, y0, z0 = q
    w1, x1, y1, z1 = r
    return np.array(
        [
            w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
            w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
            w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
        ]
    )


def quat_conjugate(q: FloatArray) -> FloatArray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_normalize(q: FloatArray) -> FloatArray:
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return q / n


def quat_to_rotation_matrix(q: FloatArray) -> FloatArray:
    """Rotation matrix R with v_ned = R @ v_body."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_matrix_to_quat(R: FloatArray) -> FloatArray:
    """Inverse of :func:`quat_to_rotation_matrix` (Shepperd's method, w >= 0)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q = quat_normalize(q)
    return q if q[0] >= 0 else -q


def euler_zyx_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler_zyx(q: FloatArray | Sequence[float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def attitude_from_thrust_direction(specific_thrust_ned_mps2: FloatArray, yaw_rad: float) -> FloatArray:
    """Attitude whose body -z axis (FRD 'up') points along the commanded thrust, with the given yaw.

    This is PX4's ``bodyzToAttitude``: the thrust vector fixes two degrees of freedom and the yaw
    fixes the third. A zero or non-finite thrust gives level attitude at that yaw. Computed on floats by
    :func:`sitl_peg.physics.floatmath.attitude_from_body_z` (the control cascade's version).
    """
    from sitl_peg.physics.floatmath import attitude_from_body_z

    fx, fy, fz = (float(c) for c in specific_thrust_ned_mps2)
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    if not math.isfinite(n) or n < 1e-9:
        return euler_zyx_to_quat(0.0, 0.0, yaw_rad)
    return np.array(attitude_from_body_z((-fx / n, -fy / n, -fz / n), yaw_rad))
