"""Compiled physics step (``_rigid_body.c``): the bits of :meth:`QuadrotorPhysics._step_python`."""

from collections.abc import Sequence

def step(
    consts: tuple[float, ...],
    u: Sequence[float],
    rotor: list[float],
    eff: Sequence[float],
    p: Sequence[float],
    v: Sequence[float],
    q: Sequence[float],
    w: Sequence[float],
    ext_force_ned_n: Sequence[float],
    ext_torque_body_nm: Sequence[float],
    wind_ned_mps: Sequence[float],
    dt_s: float,
    lag: tuple[float, float, float],
    ground_z_ned_m: float,
    /,
) -> tuple[
    tuple[float, float, float],
    tuple[float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float],
    tuple[float, float, float],
    float,
    bool,
    bool,
]: ...
