"""A scripted flight of one in-process vehicle, fed through its MAVLink input path at fixed physics steps.

``fly_script(vehicle)`` arms, takes off, streams offboard setpoints of every kind (position, velocity,
acceleration, attitude, body rates) with yaw changes, switches to HOLD, lands and waits for the
auto-disarm, and returns the truth state sampled every ``SAMPLE_EVERY_STEPS`` physics steps. Input is
handled at exact step indices, so the result depends only on the vehicle's numerics.

``tests/data/trajectory_reference.npz`` holds this script's output from the vehicle as it was before
the wake-schedule and allocation work; ``python tests/trajectory_script.py --write`` regenerates it.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as m

SAMPLE_EVERY_STEPS = 10
REFERENCE = Path(__file__).resolve().parent / "data" / "trajectory_reference.npz"
# columns of a sample row
COLUMNS = (
    "step", "x", "y", "z", "vx", "vy", "vz", "qw", "qx", "qy", "qz", "wx", "wy", "wz",
    "m0", "m1", "m2", "m3", "armed", "mode",
)  # fmt: skip

_NAN = math.nan
_MODE_CODE = {"HOLD": 0, "TAKEOFF": 1, "OFFBOARD": 2, "LAND": 3, "RETURN_TO_LAUNCH": 4}


def _position(t_ms: int, x: float, y: float, z: float, yaw: float) -> Any:
    return m.MAVLink_set_position_target_local_ned_message(t_ms, 1, 1, 1, 0x9F8, x, y, z, 0, 0, 0, 0, 0, 0, yaw, 0)


def _pos_vel(t_ms: int, x: float, y: float, z: float, vx: float, vy: float, vz: float, yaw: float) -> Any:
    return m.MAVLink_set_position_target_local_ned_message(t_ms, 1, 1, 1, 0x9C0, x, y, z, vx, vy, vz, 0, 0, 0, yaw, 0)


def _velocity(t_ms: int, vx: float, vy: float, vz: float, yaw: float) -> Any:
    return m.MAVLink_set_position_target_local_ned_message(t_ms, 1, 1, 1, 0x9C7, 0, 0, 0, vx, vy, vz, 0, 0, 0, yaw, 0)


def _acceleration(t_ms: int, ax: float, ay: float, az: float) -> Any:
    return m.MAVLink_set_position_target_local_ned_message(t_ms, 1, 1, 1, 0xC3F, 0, 0, 0, 0, 0, 0, ax, ay, az, 0, 0)


def _attitude(t_ms: int, roll: float, pitch: float, yaw: float, thrust: float) -> Any:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    q = [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]
    return m.MAVLink_set_attitude_target_message(t_ms, 1, 1, 7, q, 0, 0, 0, thrust)


def _rates(t_ms: int, p: float, q: float, r: float, thrust: float) -> Any:
    return m.MAVLink_set_attitude_target_message(t_ms, 1, 1, 128, [0, 0, 0, 0], p, q, r, thrust)


def _command(cmd: int, *p: float) -> Any:
    pp = list(p) + [0.0] * (7 - len(p))
    return m.MAVLink_command_long_message(1, 1, cmd, 0, *pp)


def setpoint_at(step: int) -> Any | None:
    """The offboard setpoint the script streams at physics step ``step`` (every 5th step = 50 Hz), or None."""
    if step % 5 or step < 2000:
        return None
    t = step * 0.004
    t_ms = step * 4
    if step < 3000:  # hold a point, then a step in position with a yaw change
        return _position(t_ms, 0.0, 0.0, -2.5, 0.0) if step < 2500 else _position(t_ms, 3.0, -2.0, -4.0, 1.2)
    if step < 4000:  # circle: position + velocity feed-forward
        w = 0.8
        return _pos_vel(t_ms, 3.0 * math.cos(w * t), 3.0 * math.sin(w * t), -4.0, -3 * w * math.sin(w * t), 3 * w * math.cos(w * t), 0.0, -0.5)
    if step < 4600:  # velocity
        return _velocity(t_ms, 1.5, -1.0, 0.3 * math.sin(t), 2.5)
    if step < 5000:  # acceleration
        return _acceleration(t_ms, 0.8 * math.sin(2.0 * t), -0.5, 9.80665 - 10.2)
    if step < 5400:  # attitude + thrust
        return _attitude(t_ms, 0.15, -0.1, 0.7, 0.42)
    if step < 5600:  # body rates + thrust
        return _rates(t_ms, 0.2 * math.sin(3 * t), -0.1, 0.3, 0.41)
    if step < 6200:
        return _position(t_ms, 1.0, 1.0, -3.0, -2.0)
    return None


COMMANDS: dict[int, list[Any]] = {
    10: [_command(400, 1.0)],  # arm
    12: [_command(22, *([_NAN] * 7))],  # takeoff to MIS_TAKEOFF_ALT
    2100: [_command(176, 129, 6, 0)],  # OFFBOARD
    6250: [_command(176, 129, 4, 3)],  # HOLD
    6700: [_command(21, 0, 0, 0, _NAN)],  # LAND
}
TOTAL_STEPS = 10000


def fly_script(vehicle: Any, steps: int = TOTAL_STEPS) -> np.ndarray:
    """Run the script on ``vehicle`` (a fresh :class:`sitl_peg.vehicle.Vehicle`); rows as in ``COLUMNS``."""
    tx = m.MAVLink(None, srcSystem=245, srcComponent=190)
    ep = vehicle.link.links[0].endpoint
    rows: list[list[float]] = []
    for step in range(steps):
        msgs = list(COMMANDS.get(step, []))
        sp = setpoint_at(step)
        if sp is not None:
            msgs.append(sp)
        for msg in msgs:
            data = bytes(msg.pack(tx))
            tx.seq = (tx.seq + 1) % 256
            vehicle.link.handle_datagram(ep, data, vehicle.t_s, 0.0)
        vehicle.step(0.0)
        if (step + 1) % SAMPLE_EVERY_STEPS == 0:
            s = vehicle.physics.state
            rows.append(
                [
                    step + 1, *s.position_ned_m, *s.velocity_ned_mps, *s.attitude_q_wxyz, *s.body_rates_radps,
                    *[float(x) for x in vehicle.motors], float(vehicle.commander.armed),
                    float(_MODE_CODE.get(vehicle.commander.mode.name, -1)),
                ]
            )  # fmt: skip
    return np.array(rows, dtype=float)


def make_vehicle() -> Any:
    from sitl_peg.airframe import load_airframe
    from sitl_peg.orchestrator.processes import free_udp_ports
    from sitl_peg.vehicle import Vehicle, VehicleConfig

    model = Path(__file__).resolve().parent.parent / "vehicle_models" / "x500.toml"
    return Vehicle(VehicleConfig(load_airframe(model), api_port=free_udp_ports(1)[0], local_port=0, gcs_port=0))


if __name__ == "__main__":
    if "--write" not in sys.argv:
        raise SystemExit("usage: python tests/trajectory_script.py --write   (regenerates the reference)")
    v = make_vehicle()
    try:
        traj = fly_script(v)
    finally:
        v.close()
    REFERENCE.parent.mkdir(exist_ok=True)
    np.savez_compressed(REFERENCE, trajectory=traj, columns=np.array(COLUMNS))
    print(f"wrote {REFERENCE}: {traj.shape[0]} samples; modes seen {sorted(set(traj[:, -1]))}, final armed {traj[-1, -2]}")
