"""Properties of the shared quaternion helpers."""

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from sitl_peg.rotations import (
    attitude_from_thrust_direction,
    euler_zyx_to_quat,
    quat_to_euler_zyx,
    quat_to_rotation_matrix,
    rotation_matrix_to_quat,
)

angles = st.floats(-math.pi + 1e-3, math.pi - 1e-3)
pitches = st.floats(-math.pi / 2 + 1e-2, math.pi / 2 - 1e-2)


@given(angles, pitches, angles)
def test_euler_roundtrip(roll: float, pitch: float, yaw: float) -> None:
    q = euler_zyx_to_quat(roll, pitch, yaw)
    assert abs(np.linalg.norm(q) - 1) < 1e-12
    r2, p2, y2 = quat_to_euler_zyx(q)
    q2 = euler_zyx_to_quat(r2, p2, y2)
    assert min(np.linalg.norm(q - q2), np.linalg.norm(q + q2)) < 1e-9


@given(angles, pitches, angles)
def test_matrix_roundtrip_is_orthonormal(roll: float, pitch: float, yaw: float) -> None:
    q = euler_zyx_to_quat(roll, pitch, yaw)
    R = quat_to_rotation_matrix(q)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1) < 1e-12
    q2 = rotation_matrix_to_quat(R)
    assert min(np.linalg.norm(q - q2), np.linalg.norm(q + q2)) < 1e-9


def test_yaw_rotates_north_to_east() -> None:
    R = quat_to_rotation_matrix(euler_zyx_to_quat(0.0, 0.0, math.pi / 2))
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@given(
    st.floats(-8, 8), st.floats(-8, 8), st.floats(-30, -1), angles
)
def test_thrust_direction_attitude_points_body_up_along_thrust(fx: float, fy: float, fz: float, yaw: float) -> None:
    f = np.array([fx, fy, fz])
    q = attitude_from_thrust_direction(f, yaw)
    R = quat_to_rotation_matrix(q)
    thrust_axis_ned = R @ np.array([0.0, 0.0, -1.0])
    assert np.allclose(thrust_axis_ned, f / np.linalg.norm(f), atol=1e-9)
    # heading of body x projected on the horizontal plane matches the requested yaw
    bx = R[:, 0]
    assert abs(math.remainder(math.atan2(bx[1], bx[0]) - yaw, 2 * math.pi)) < 1e-6


def test_hover_thrust_gives_level_attitude() -> None:
    q = attitude_from_thrust_direction(np.array([0.0, 0.0, -9.8]), 0.3)
    roll, pitch, yaw = quat_to_euler_zyx(q)
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12 and abs(yaw - 0.3) < 1e-12
