"""Scalar-float quaternion helpers for the hot loops (physics step, control cascade).

The same maths as :mod:`sitl_peg.rotations` (Hamilton, (w, x, y, z), body -> NED), written on plain
Python floats and tuples: at 250 Hz a tiny numpy op costs ~1 us, which would dominate the per-step
budget. Everything outside the hot loops should use :mod:`sitl_peg.rotations`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]


def qmul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a ⊗ b."""
    w0, x0, y0, z0 = a
    w1, x1, y1, z1 = b
    return (
        w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
        w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
        w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
        w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
    )


def qconj(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def qnormalize(q: Quat) -> Quat:
    """Unit quaternion; a zero or non-finite input gives identity (never NaN)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (n > 1e-12 and n < math.inf):
        return (1.0, 0.0, 0.0, 0.0)
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def qrotate(q: Quat, v: Vec3) -> Vec3:
    """R(q) v: a body vector expressed in NED."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 (q_vec x v); v' = v + w t + q_vec x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + y * tz - z * ty,
        vy + w * ty + z * tx - x * tz,
        vz + w * tz + x * ty - y * tx,
    )


def qrotate_inv(q: Quat, v: Vec3) -> Vec3:
    """R(q)^T v: an NED vector expressed in the body frame."""
    return qrotate((q[0], -q[1], -q[2], -q[3]), v)


def body_z_ned(q: Quat) -> Vec3:
    """Third column of R(q): the FRD z axis (body 'down') in NED."""
    w, x, y, z = q
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


def yaw_of(q: Sequence[float] | NDArray[np.float64]) -> float:
    """ZYX yaw of q (w, x, y, z) in radians."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_between(u: Vec3, v: Vec3) -> Quat:
    """Shortest-arc rotation taking unit vector u to unit vector v (u, v not antiparallel)."""
    cx = u[1] * v[2] - u[2] * v[1]
    cy = u[2] * v[0] - u[0] * v[2]
    cz = u[0] * v[1] - u[1] * v[0]
    d = u[0] * v[0] + u[1] * v[1] + u[2] * v[2]
    return qnormalize((1.0 + d, cx, cy, cz))


def level_with_yaw(yaw_rad: float) -> Quat:
    return (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad))


def attitude_from_body_z(body_z: Vec3, yaw_rad: float) -> Quat:
    """Attitude whose FRD z axis is the unit vector ``body_z`` (NED), with the given yaw.

    Float twin of :func:`sitl_peg.rotations.attitude_from_thrust_direction` (that takes the thrust
    direction, i.e. ``-body_z``).
    """
    zx, zy, zz = body_z
    # y_c: the yaw's y axis in the horizontal plane; body_x = y_c x body_z
    ycx, ycy = -math.sin(yaw_rad), math.cos(yaw_rad)
    bx = (ycy * zz, -ycx * zz, ycx * zy - ycy * zx)
    n = math.sqrt(bx[0] * bx[0] + bx[1] * bx[1] + bx[2] * bx[2])
    if n < 1e-9:
        bx = (ycy, -ycx, 0.0)
        n = 1.0
    bx = (bx[0] / n, bx[1] / n, bx[2] / n)
    by = (zy * bx[2] - zz * bx[1], zz * bx[0] - zx * bx[2], zx * bx[1] - zy * bx[0])
    return matrix_columns_to_quat(bx, by, body_z)


def matrix_columns_to_quat(c0: Vec3, c1: Vec3, c2: Vec3) -> Quat:
    """Quaternion (w >= 0) of the rotation matrix with columns c0, c1, c2 (Shepperd's method)."""
    r00, r10, r20 = c0
    r01, r11, r21 = c1
    r02, r12, r22 = c2
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2.0
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2.0
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2.0
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    q = qnormalize(q)
    return q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])
