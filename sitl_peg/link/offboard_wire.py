"""The MAVLink message each MAVSDK offboard call puts on the wire, without a wire.

MAVSDK 4 sends ``offboard.set_position_ned`` / ``set_position_velocity_acceleration_ned`` /
``set_acceleration_ned`` as SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED, type masks 0x9F8 / 0x800 / 0xC3F),
and ``set_attitude`` as SET_ATTITUDE_TARGET (type mask 7: body rates ignored, quaternion from the Euler ZYX
angles). Angles cross its API in degrees and every field is a float32. The in-process fleet builds the same
message fields here and hands them to the vehicle's own decoder (:mod:`sitl_peg.link.setpoint_decode`), so a
setpoint reaches the commander identically in both fleets.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from sitl_peg.rotations import euler_zyx_to_quat

MASK_POSITION = 0x9F8
MASK_POSITION_VELOCITY_ACCELERATION = 0x800
MASK_ACCELERATION = 0xC3F
MASK_ATTITUDE = 7
FRAME_LOCAL_NED = 1
_DEG_TO_RAD_F32 = np.float32(math.pi / 180.0)


def f32(x: float) -> float:
    """``x`` rounded to the nearest float32 (the width of every MAVLink setpoint field)."""
    return float(np.float32(x))


def _angle_via_degrees(rad: float) -> float:
    """An angle as MAVSDK carries it: degrees as float32 at the API, then converted in float32 arithmetic
    (``deg * float(pi / 180)``, one rounding of the product) to the radians on the wire."""
    return float(np.float32(np.float32(math.degrees(rad)) * _DEG_TO_RAD_F32))


@dataclass(frozen=True, slots=True)
class PositionTargetLocalNed:
    """The fields of SET_POSITION_TARGET_LOCAL_NED the vehicle reads (pymavlink names)."""

    type_mask: int
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    afx: float = 0.0
    afy: float = 0.0
    afz: float = 0.0
    yaw: float = 0.0
    yaw_rate: float = 0.0
    coordinate_frame: int = FRAME_LOCAL_NED


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """The fields of SET_ATTITUDE_TARGET the vehicle reads (pymavlink names)."""

    type_mask: int
    q: tuple[float, float, float, float]
    thrust: float
    body_roll_rate: float = 0.0
    body_pitch_rate: float = 0.0
    body_yaw_rate: float = 0.0


def position(position_ned_m: tuple[float, float, float], yaw_rad: float) -> PositionTargetLocalNed:
    x, y, z = position_ned_m
    return PositionTargetLocalNed(MASK_POSITION, x=f32(x), y=f32(y), z=f32(z), yaw=_angle_via_degrees(yaw_rad))


def position_velocity_acceleration(
    position_ned_m: tuple[float, float, float],
    velocity_ned_mps: tuple[float, float, float],
    acceleration_ned_mps2: tuple[float, float, float],
    yaw_rad: float,
) -> PositionTargetLocalNed:
    (x, y, z), (vx, vy, vz), (ax, ay, az) = position_ned_m, velocity_ned_mps, acceleration_ned_mps2
    return PositionTargetLocalNed(
        MASK_POSITION_VELOCITY_ACCELERATION, x=f32(x), y=f32(y), z=f32(z), vx=f32(vx), vy=f32(vy), vz=f32(vz),
        afx=f32(ax), afy=f32(ay), afz=f32(az), yaw=_angle_via_degrees(yaw_rad),
    )  # fmt: skip


def acceleration(acceleration_ned_mps2: tuple[float, float, float]) -> PositionTargetLocalNed:
    ax, ay, az = acceleration_ned_mps2
    return PositionTargetLocalNed(MASK_ACCELERATION, afx=f32(ax), afy=f32(ay), afz=f32(az))


def attitude(roll_rad: float, pitch_rad: float, yaw_rad: float, thrust_normalised: float) -> AttitudeTarget:
    q = euler_zyx_to_quat(_angle_via_degrees(roll_rad), _angle_via_degrees(pitch_rad), _angle_via_degrees(yaw_rad))
    return AttitudeTarget(MASK_ATTITUDE, q=(f32(q[0]), f32(q[1]), f32(q[2]), f32(q[3])), thrust=f32(thrust_normalised))


_F32 = struct.Struct("<f")


def _key(kind: int, type_mask: int, values: tuple[float, ...]) -> int:
    crc = zlib.crc32(struct.pack("<BH", kind, type_mask & 0xFFFF))
    for v in values:
        crc = zlib.crc32(_F32.pack(v), crc)
    return crc or 1  # 0 means "no setpoint" on the clock channel


def _position_target_values(type_mask: int, t: Any) -> tuple[float, ...]:
    """The fields the type mask does not ignore (ignored ones may hold anything on the wire)."""
    groups = (((0, 1, 2), (t.x, t.y, t.z)), ((3, 4, 5), (t.vx, t.vy, t.vz)), ((6, 7, 8), (t.afx, t.afy, t.afz)),
              ((10,), (t.yaw,)), ((11,), (t.yaw_rate,)))  # fmt: skip
    out: list[float] = []
    for bits, values in groups:
        out += [float(v) for b, v in zip(bits, values, strict=True) if not type_mask & (1 << b)]
    return tuple(out)


def setpoint_key(target: PositionTargetLocalNed | AttitudeTarget) -> int:
    """A 32-bit key of the setpoint as it crosses the wire (never 0): the orchestrator puts the key of the setpoint
    it last handed MAVSDK in a lockstep grant, and the vehicle steps only once the setpoint with that key is in
    (MAVSDK sends from its own thread, so a grant could otherwise overtake it)."""
    if isinstance(target, AttitudeTarget):
        return _key(2, target.type_mask, (*target.q, target.thrust))
    return _key(1, target.type_mask, _position_target_values(target.type_mask, target))


def message_key(msg: Any) -> int:
    """:func:`setpoint_key` of a received SET_POSITION_TARGET_LOCAL_NED or SET_ATTITUDE_TARGET (pymavlink); 0 for
    any other message."""
    kind = msg.get_type()
    if kind == "SET_ATTITUDE_TARGET":
        return _key(2, msg.type_mask, (*(float(x) for x in msg.q), float(msg.thrust)))
    if kind == "SET_POSITION_TARGET_LOCAL_NED":
        return _key(1, msg.type_mask, _position_target_values(msg.type_mask, msg))
    return 0
