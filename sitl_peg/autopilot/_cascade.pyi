"""Compiled TrajectorySetpoint path of the cascade (``_cascade.c``): the bits of the Python stages of
:class:`sitl_peg.autopilot.control.ControlCascade`."""

from collections.abc import Sequence

def trajectory_step(
    params: tuple[float, ...],
    p: Sequence[float],
    v: Sequence[float],
    q: Sequence[float],
    w: Sequence[float],
    vel_prev: Sequence[float] | None,
    rate_prev: Sequence[float] | None,
    acc_f: list[float],
    dw_f: list[float],
    vel_int: list[float],
    rate_int: list[float],
    sat_pos: list[bool],
    sat_neg: list[bool],
    yaw_hold: float | None,
    pos_sp: Sequence[float],
    vel_ff: Sequence[float],
    acc_ff: Sequence[float],
    yaw_sp: float,
    yaw_rate: float,
    dt_s: float,
    landed: bool,
    alpha_v: float,
    alpha_w: float,
    /,
) -> tuple[list[float], float, tuple[float, float, float, float], list[float], float]: ...
