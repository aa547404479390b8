"""The compiled per-step kernels give the bits of their Python references: a physics step from random states and
inputs (wind, external force and torque, failed motors, ground contact), and the whole scripted flight of a vehicle
(every setpoint kind, takeoff, HOLD, LAND) with the compiled kernels against the references."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from trajectory_script import fly_script, make_vehicle

from sitl_peg.airframe import load_airframe
from sitl_peg.autopilot.control import ControlCascade
from sitl_peg.physics import QuadrotorPhysics, RigidBodyState

MODELS = Path(__file__).resolve().parents[1] / "vehicle_models"
X500 = load_airframe(MODELS / "x500.toml")

_f = st.floats(-30.0, 30.0, allow_nan=False)
_vec3 = st.tuples(_f, _f, _f)
_unit = st.floats(0.0, 1.0)


@pytest.fixture
def python_reference() -> Iterator[None]:
    """Run the Python references instead of the compiled kernels for the test's duration."""
    QuadrotorPhysics.reference_python = True
    ControlCascade.reference_python = True
    try:
        yield
    finally:
        QuadrotorPhysics.reference_python = False
        ControlCascade.reference_python = False


def _physics_pair(state: RigidBodyState) -> tuple[QuadrotorPhysics, QuadrotorPhysics]:
    pair = []
    for _ in range(2):
        ph = QuadrotorPhysics(X500, (0.0, 0.0, -5.0), ground_z_ned_m=0.0)
        ph.set_state(state)
        pair.append(ph)
    return pair[0], pair[1]


def _snapshot(ph: QuadrotorPhysics) -> tuple[object, ...]:
    s = ph.state
    return (
        *s.position_ned_m, *s.velocity_ned_mps, *s.attitude_q_wxyz, *s.body_rates_radps, *s.rotor_speeds_radps,
        *ph.acceleration_ned_mps2, ph.total_thrust_n, ph.in_ground_contact, ph.landed,
    )  # fmt: skip


@settings(max_examples=300)
@given(
    pos=st.tuples(_f, _f, st.floats(-3.0, 0.05)),
    vel=_vec3,
    q=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
        lambda q: sum(x * x for x in q) > 0.01
    ),
    rates=_vec3,
    rotor=st.tuples(_unit, _unit, _unit, _unit),
    u=st.tuples(_unit, _unit, _unit, _unit),
    wind=_vec3,
    force=_vec3,
    torque=st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-2, 2)),
    eff=st.tuples(_unit, _unit, _unit, _unit),
    steps=st.integers(1, 5),
)
def test_a_compiled_physics_step_gives_the_python_reference_bits(
    pos: tuple[float, ...], vel: tuple[float, ...], q: tuple[float, ...], rates: tuple[float, ...],
    rotor: tuple[float, ...], u: tuple[float, ...], wind: tuple[float, float, float], force: tuple[float, ...],
    torque: tuple[float, ...], eff: tuple[float, ...], steps: int,
) -> None:  # fmt: skip
    state = RigidBodyState(
        position_ned_m=np.array(pos), velocity_ned_mps=np.array(vel), attitude_q_wxyz=np.array(q),
        body_rates_radps=np.array(rates), rotor_speeds_radps=np.array(rotor) * X500.rotor_max_speed_radps,
    )  # fmt: skip
    native, reference = _physics_pair(state)
    reference.reference_python = True
    for ph in (native, reference):
        ph.wind_ned_mps = wind
        ph.external_force_ned_n = np.array(force)
        ph.external_torque_body_nm = np.array(torque)
        ph.motor_efficiency = list(eff)
        for _ in range(steps):
            ph.step(u, 0.004)
    assert _snapshot(native) == _snapshot(reference)


def test_resting_on_the_ground_with_friction_gives_the_python_reference_bits() -> None:
    sliding = RigidBodyState(position_ned_m=np.array([0.0, 0.0, 0.0]), velocity_ned_mps=np.array([1.3, -0.7, 0.2]))
    native, reference = _physics_pair(sliding)
    reference.reference_python = True
    for _ in range(200):
        for ph in (native, reference):
            ph.step([0.1, 0.1, 0.1, 0.1], 0.004)
        assert _snapshot(native) == _snapshot(reference)
    assert native.landed and native.state.velocity_ned_mps[0] == 0.0


def test_the_scripted_flight_is_bit_identical_with_the_compiled_kernels(python_reference: None) -> None:
    v = make_vehicle()
    try:
        expected = fly_script(v)
    finally:
        v.close()
    QuadrotorPhysics.reference_python = False
    ControlCascade.reference_python = False
    v = make_vehicle()
    try:
        got = fly_script(v)
    finally:
        v.close()
    np.testing.assert_array_equal(got, expected)


def test_set_state_rejects_what_the_kernel_could_not_step() -> None:
    ph = QuadrotorPhysics(X500, (0.0, 0.0, -5.0))
    with pytest.raises(ValueError, match="attitude_q_wxyz"):
        ph.set_state(dataclasses.replace(ph.state, attitude_q_wxyz=np.zeros(4)))


_maybe = st.one_of(st.just(float("nan")), st.floats(-40.0, 40.0))
_state = st.tuples(
    st.tuples(_f, _f, _f),  # position NED m
    st.tuples(st.floats(-12, 12), st.floats(-12, 12), st.floats(-12, 12)),  # velocity NED m/s
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
        lambda q: sum(x * x for x in q) > 0.01
    ),
    st.tuples(st.floats(-6, 6), st.floats(-6, 6), st.floats(-6, 6)),  # body rates rad/s
)


def _cascade_snapshot(c: ControlCascade) -> tuple[object, ...]:
    return (
        tuple(c._vel_int), tuple(c._rate_int), tuple(c._acc_f), tuple(c._dw_f), c._yaw_hold, tuple(c._sat_pos),
        tuple(c._sat_neg), c.last_thrust_normalised, tuple(c._last_q_sp), tuple(c._last_rate_sp),
    )  # fmt: skip


@settings(max_examples=300)
@given(
    pos=st.tuples(_maybe, _maybe, _maybe),
    vel=st.tuples(_maybe, _maybe, _maybe),
    acc=st.tuples(_maybe, _maybe, _maybe),
    yaw=st.one_of(st.just(float("nan")), st.floats(-4.0, 4.0)),
    yaw_rate=st.one_of(st.just(float("nan")), st.floats(-3.0, 3.0)),
    states=st.lists(_state, min_size=1, max_size=6),
    landed=st.booleans(),
)
def test_a_compiled_cascade_step_gives_the_python_reference_bits(
    pos: tuple[float, ...], vel: tuple[float, ...], acc: tuple[float, ...], yaw: float, yaw_rate: float,
    states: list[tuple[tuple[float, ...], ...]], landed: bool,
) -> None:  # fmt: skip
    from sitl_peg.autopilot.params import ParamTable
    from sitl_peg.autopilot.setpoints import TrajectorySetpoint

    sp = TrajectorySetpoint(np.array(pos), np.array(vel), np.array(acc), yaw, yaw_rate)
    native = ControlCascade(X500, ParamTable.for_airframe(X500))
    reference = ControlCascade(X500, ParamTable.for_airframe(X500))
    reference.reference_python = True
    for p, v, q, w in states:
        got = native.update_floats(p, v, q, w, sp, 0.004, landed)
        expected = reference.update_floats(p, v, q, w, sp, 0.004, landed)
        assert got == expected
        assert _cascade_snapshot(native) == _cascade_snapshot(reference)
