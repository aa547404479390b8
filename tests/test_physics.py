"""Quadrotor physics against analytic mechanics (not against itself)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_peg.airframe import Airframe, load_airframe
from sitl_peg.physics import QuadrotorPhysics, RigidBodyState
from sitl_peg.physics import floatmath as fm
from sitl_peg.rotations import (
    GRAVITY_MPS2,
    attitude_from_thrust_direction,
    euler_zyx_to_quat,
    quat_multiply,
    quat_to_euler_zyx,
    quat_to_rotation_matrix,
)

MODELS = Path(__file__).resolve().parents[1] / "vehicle_models"
DT = 1.0 / 250.0


@pytest.fixture(scope="module")
def x500() -> Airframe:
    return load_airframe(MODELS / "x500.toml")


@pytest.fixture(scope="module")
def evader() -> Airframe:
    return load_airframe(MODELS / "agile_evader.toml")


def _spun_up(af: Airframe, pos: tuple[float, float, float], rotor_radps: list[float] | None = None) -> QuadrotorPhysics:
    """A vehicle in the air with rotors already at a steady speed (hover by default)."""
    ph = QuadrotorPhysics(af, pos, ground_z_ned_m=0.0)
    w = rotor_radps or [af.hover_motor_command * af.rotor_max_speed_radps] * 4
    s = ph.state
    ph.set_state(dataclasses.replace(s, rotor_speeds_radps=np.array(w)))
    return ph


def _commands_for(af: Airframe, rotor_radps: list[float]) -> np.ndarray:
    return np.array(rotor_radps) / af.rotor_max_speed_radps


@pytest.mark.parametrize("model", ["x500", "agile_evader"])
def test_hover_equilibrium_holds_position_within_a_millimetre(model: str) -> None:
    af = load_airframe(MODELS / f"{model}.toml")
    ph = _spun_up(af, (0.0, 0.0, -10.0))
    u = np.full(4, af.hover_motor_command)
    for _ in range(int(10.0 / DT)):
        ph.step(u, DT)
    s = ph.state
    assert np.linalg.norm(s.position_ned_m - [0, 0, -10]) < 1e-3
    assert np.linalg.norm(s.velocity_ned_mps) < 1e-4
    assert not ph.landed and ph.time_s == pytest.approx(10.0)


def test_free_fall_matches_gravity_and_the_drag_solution(x500: Airframe) -> None:
    ph = QuadrotorPhysics(x500, (0.0, 0.0, -100.0))
    z0 = -100.0
    m, d = x500.mass_kg, x500.linear_drag_body_n_per_mps[2]
    g = GRAVITY_MPS2
    for k in range(1, int(3.0 / DT) + 1):
        ph.step([0, 0, 0, 0], DT)
        t = k * DT
        z = ph.state.position_ned_m[2] - z0
        # exact solution of m v' = m g - d v, v(0) = 0
        tau = m / d
        z_exact = g * tau * (t - tau * (1 - math.exp(-t / tau)))
        assert z == pytest.approx(z_exact, rel=1e-6, abs=1e-9)
        if t <= 0.2:  # no drag at the start: plain g t^2 / 2
            assert z == pytest.approx(0.5 * g * t * t, rel=0.02)
    assert ph.state.velocity_ned_mps[2] == pytest.approx(g * tau * (1 - math.exp(-3.0 / tau)), rel=1e-6)


@pytest.mark.parametrize("model", ["x500", "agile_evader"])
def test_terminal_velocity_is_m_g_over_d(model: str) -> None:
    af = load_airframe(MODELS / f"{model}.toml")
    ph = QuadrotorPhysics(af, (0.0, 0.0, -1e6), ground_z_ned_m=0.0)
    tau = af.mass_kg / af.linear_drag_body_n_per_mps[2]
    for _ in range(int(12 * tau / DT)):
        ph.step([0, 0, 0, 0], DT)
    v_term = af.mass_kg * GRAVITY_MPS2 / af.linear_drag_body_n_per_mps[2]
    assert ph.state.velocity_ned_mps[2] == pytest.approx(v_term, rel=1e-4)


def test_horizontal_drag_acts_on_body_velocity(x500: Airframe) -> None:
    """Yawed 90 deg, a northward velocity is body-lateral: decays with d_v, not d_u."""
    af = dataclasses.replace(x500, linear_drag_body_n_per_mps=(0.2, 0.8, 0.5))
    ph = _spun_up(af, (0.0, 0.0, -50.0))
    s = ph.state
    ph.set_state(
        dataclasses.replace(
            s, velocity_ned_mps=np.array([4.0, 0.0, 0.0]), attitude_q_wxyz=euler_zyx_to_quat(0, 0, math.pi / 2)
        )
    )
    u = np.full(4, af.hover_motor_command)
    for _ in range(int(1.0 / DT)):
        ph.step(u, DT)
    assert ph.state.velocity_ned_mps[0] == pytest.approx(4.0 * math.exp(-0.8 / af.mass_kg * 1.0), rel=1e-4)


def test_equal_rotor_speeds_give_no_yaw_and_differential_gives_the_right_yaw(x500: Airframe) -> None:
    hover = x500.hover_motor_command * x500.rotor_max_speed_radps
    ph = _spun_up(x500, (0.0, 0.0, -20.0))
    for _ in range(250):
        ph.step(_commands_for(x500, [hover] * 4), DT)
    assert np.abs(ph.state.body_rates_radps).max() < 1e-12

    # CCW motors (1, 2) faster, CW motors (3, 4) slower by the same amount: total thrust ~ equal,
    # roll/pitch torques cancel, yaw torque c sum(s w^2) > 0 (nose right).
    w = [hover + 40.0, hover + 40.0, hover - 40.0, hover - 40.0]
    ph = _spun_up(x500, (0.0, 0.0, -20.0), w)
    ph.step(_commands_for(x500, w), DT)
    c, izz = x500.rotor_torque_coeff_nm_per_radps2, x500.inertia_diag_kgm2[2]
    tau_z = c * (w[0] ** 2 + w[1] ** 2 - w[2] ** 2 - w[3] ** 2)
    r = ph.state.body_rates_radps
    assert r[2] == pytest.approx(tau_z / izz * DT, rel=1e-3)  # drag negligible in one step
    assert abs(r[0]) < 1e-9 and abs(r[1]) < 1e-9
    # the reverse differential yaws the other way
    ph = _spun_up(x500, (0.0, 0.0, -20.0), w[::-1])
    ph.step(_commands_for(x500, w[::-1]), DT)
    assert ph.state.body_rates_radps[2] == pytest.approx(-tau_z / izz * DT, rel=1e-3)


def test_roll_and_pitch_torque_signs_follow_the_px4_layout(x500: Airframe) -> None:
    hover = x500.hover_motor_command * x500.rotor_max_speed_radps
    # right motors (1 front-right, 4 rear-right) faster -> roll left (negative roll rate)
    w = [hover + 30, hover - 30, hover - 30, hover + 30]
    ph = _spun_up(x500, (0.0, 0.0, -20.0), w)
    ph.step(_commands_for(x500, w), DT)
    k, ixx = x500.rotor_thrust_coeff_n_per_radps2, x500.inertia_diag_kgm2[0]
    y = x500.arm_length_m / math.sqrt(2)
    tau_x = -y * k * (w[0] ** 2 + w[3] ** 2 - w[1] ** 2 - w[2] ** 2)
    assert ph.state.body_rates_radps[0] == pytest.approx(tau_x / ixx * DT, rel=1e-3) and tau_x < 0
    # front motors (1, 3) faster -> nose up (positive pitch rate)
    w = [hover + 30, hover - 30, hover + 30, hover - 30]
    ph = _spun_up(x500, (0.0, 0.0, -20.0), w)
    ph.step(_commands_for(x500, w), DT)
    assert ph.state.body_rates_radps[1] > 0 and abs(ph.state.body_rates_radps[0]) < 1e-9


def test_motor_lag_is_first_order_with_saturation(x500: Airframe) -> None:
    ph = _spun_up(x500, (0.0, 0.0, -50.0), [0.0] * 4)
    tau = x500.motor_time_constant_s
    for k in range(1, 26):
        ph.step([1.0, 0.5, 2.0, -1.0], DT)  # out-of-range commands saturate to [0, 1]
        t = k * DT
        w = ph.state.rotor_speeds_radps
        wmax = x500.rotor_max_speed_radps
        assert w[0] == pytest.approx(wmax * (1 - math.exp(-t / tau)), rel=1e-9)
        assert w[1] == pytest.approx(0.5 * wmax * (1 - math.exp(-t / tau)), rel=1e-9)
        assert w[2] == pytest.approx(w[0]) and w[3] == 0.0


def test_energy_is_conserved_without_drag_or_motors(x500: Airframe) -> None:
    af = dataclasses.replace(
        x500, linear_drag_body_n_per_mps=(0.0, 0.0, 0.0), angular_drag_body_nm_per_radps=(0.0, 0.0, 0.0)
    )
    af = dataclasses.replace(af, inertia_diag_kgm2=(0.02, 0.03, 0.045))  # asymmetric: exercises w x I w
    ph = QuadrotorPhysics(af, (0.0, 0.0, -1e4))
    ph.set_state(
        RigidBodyState(
            position_ned_m=np.array([0.0, 0.0, -1e4]),
            velocity_ned_mps=np.array([3.0, -2.0, -15.0]),
            attitude_q_wxyz=euler_zyx_to_quat(0.3, -0.2, 1.0),
            body_rates_radps=np.array([2.0, 0.1, 1.5]),  # near the intermediate axis: tumbling
            rotor_speeds_radps=np.zeros(4),
        )
    )
    inertia = np.diag(af.inertia_diag_kgm2)

    def energy_and_momentum() -> tuple[float, np.ndarray]:
        s = ph.state
        w = s.body_rates_radps
        e = 0.5 * af.mass_kg * s.velocity_ned_mps @ s.velocity_ned_mps + 0.5 * w @ inertia @ w
        e -= af.mass_kg * GRAVITY_MPS2 * s.position_ned_m[2]
        h_ned = quat_to_rotation_matrix(s.attitude_q_wxyz) @ (inertia @ w)
        return float(e), h_ned

    e0, h0 = energy_and_momentum()
    max_norm_err = 0.0
    for _ in range(int(5.0 / DT)):
        ph.step([0, 0, 0, 0], DT)
        max_norm_err = max(max_norm_err, abs(np.linalg.norm(ph.state.attitude_q_wxyz) - 1.0))
    e1, h1 = energy_and_momentum()
    assert abs(e1 - e0) / abs(e0) < 1e-6
    assert np.linalg.norm(h1 - h0) / np.linalg.norm(h0) < 1e-5  # angular momentum conserved in NED
    assert max_norm_err < 1e-12


def test_constant_yaw_rate_integrates_to_the_right_heading(x500: Airframe) -> None:
    af = dataclasses.replace(x500, angular_drag_body_nm_per_radps=(0.0, 0.0, 0.0))
    ph = _spun_up(af, (0.0, 0.0, -20.0))
    ph.set_state(dataclasses.replace(ph.state, body_rates_radps=np.array([0.0, 0.0, 0.7])))
    u = np.full(4, af.hover_motor_command)
    for _ in range(250):
        ph.step(u, DT)
    _, _, yaw = quat_to_euler_zyx(ph.state.attitude_q_wxyz)
    assert yaw == pytest.approx(0.7, abs=1e-9)


def test_dropped_vehicle_rests_on_the_ground_without_bounce(evader: Airframe) -> None:
    ph = QuadrotorPhysics(evader, (1.0, 2.0, -5.0))
    ph.set_state(dataclasses.replace(ph.state, velocity_ned_mps=np.array([3.0, 0.0, 0.0])))
    touched = False
    for _ in range(int(6.0 / DT)):
        ph.step([0.2, 0.2, 0.2, 0.2], DT)  # idle thrust, well below hover
        s = ph.state
        assert np.all(np.isfinite(s.position_ned_m)) and np.all(np.isfinite(s.velocity_ned_mps))
        assert s.position_ned_m[2] <= 1e-12  # never below ground
        if ph.in_ground_contact:
            touched = True
        if touched:
            assert s.position_ned_m[2] > -1e-6  # no bounce after touchdown
    s = ph.state
    assert ph.landed and s.position_ned_m[2] == 0.0
    assert np.linalg.norm(s.velocity_ned_mps) == 0.0  # friction stopped the slide
    assert np.abs(s.body_rates_radps).max() == 0.0
    r, p, _ = quat_to_euler_zyx(s.attitude_q_wxyz)
    assert abs(r) < 1e-12 and abs(p) < 1e-12


def test_ground_friction_stops_a_slide_at_the_coulomb_rate(x500: Airframe) -> None:
    ph = QuadrotorPhysics(x500, (0.0, 0.0, 0.0))
    ph.set_state(dataclasses.replace(ph.state, velocity_ned_mps=np.array([0.0, 2.0, 0.0])))
    stop_time = 2.0 / (x500.ground_friction_coeff * GRAVITY_MPS2)
    n = 0
    while ph.state.velocity_ned_mps[1] > 0.0:
        ph.step([0, 0, 0, 0], DT)
        n += 1
    assert n * DT == pytest.approx(stop_time, abs=2 * DT)
    assert ph.landed


def test_full_throttle_lifts_off_and_low_throttle_stays_landed(x500: Airframe) -> None:
    ph = QuadrotorPhysics(x500)
    assert ph.landed
    for _ in range(250):
        ph.step(np.full(4, 0.6), DT)  # thrust 0.36 of max < hover 0.5
    assert ph.landed and ph.state.position_ned_m[2] == 0.0
    for _ in range(250):
        ph.step(np.ones(4), DT)
    assert not ph.landed and ph.state.position_ned_m[2] < -1.0


def test_external_force_hook_accelerates_the_vehicle(x500: Airframe) -> None:
    ph = _spun_up(x500, (0.0, 0.0, -20.0))
    ph.external_force_ned_n = np.array([1.0, -2.0, 0.0])
    ph.step(np.full(4, x500.hover_motor_command), DT)
    a = ph.state.velocity_ned_mps / DT
    assert a[0] == pytest.approx(1.0 / x500.mass_kg, rel=1e-3)
    assert a[1] == pytest.approx(-2.0 / x500.mass_kg, rel=1e-3)


def test_runs_are_deterministic_and_reset_restores_rest(x500: Airframe) -> None:
    rng = np.random.default_rng(7)
    cmds = rng.uniform(0.6, 0.8, size=(500, 4))

    def run(seed: int) -> RigidBodyState:
        ph = QuadrotorPhysics(x500, (0.0, 0.0, -10.0), seed=seed)
        for u in cmds:
            ph.step(u, DT)
        return ph.state

    a, b = run(3), run(3)
    for f in dataclasses.fields(RigidBodyState):
        assert np.array_equal(getattr(a, f.name), getattr(b, f.name))
    ph = QuadrotorPhysics(x500, (0.0, 0.0, -10.0))
    for u in cmds:
        ph.step(u, DT)
    ph.reset((5.0, 6.0, -2.0), yaw_rad=0.5)
    s = ph.state
    assert np.allclose(s.position_ned_m, [5, 6, -2]) and not np.any(s.velocity_ned_mps)
    assert quat_to_euler_zyx(s.attitude_q_wxyz)[2] == pytest.approx(0.5)
    assert not np.any(s.rotor_speeds_radps)


def test_bad_inputs_are_rejected_with_the_parameter_named(x500: Airframe) -> None:
    ph = QuadrotorPhysics(x500)
    with pytest.raises(ValueError, match=r"motor_commands_normalised\[2\]"):
        ph.step([0.5, 0.5, float("nan"), 0.5], DT)
    with pytest.raises(ValueError, match="4 entries"):
        ph.step([0.5, 0.5, 0.5], DT)
    with pytest.raises(ValueError, match="dt_s"):
        ph.step([0.5] * 4, 0.0)
    with pytest.raises(ValueError, match="dt_s"):
        ph.step([0.5] * 4, float("nan"))
    with pytest.raises(ValueError, match="initial_position_ned_m"):
        QuadrotorPhysics(x500, (0.0, float("inf"), 0.0))
    with pytest.raises(ValueError, match="attitude_q_wxyz"):
        ph.set_state(dataclasses.replace(ph.state, attitude_q_wxyz=np.zeros(4)))


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-2.0, 3.0, allow_nan=False), min_size=4, max_size=4),
    st.floats(-math.pi, math.pi),
    st.floats(-0.5, 0.5),
)
def test_arbitrary_commands_never_produce_nan_or_sink(cmds: list[float], yaw: float, roll: float) -> None:
    af = load_airframe(MODELS / "agile_evader.toml")
    ph = QuadrotorPhysics(af, (0.0, 0.0, -1.0))
    ph.set_state(dataclasses.replace(ph.state, attitude_q_wxyz=euler_zyx_to_quat(roll, 0.0, yaw)))
    for _ in range(200):
        ph.step(cmds, DT)
        s = ph.state
        assert s.position_ned_m[2] <= 0.0
        assert all(np.all(np.isfinite(getattr(s, f.name))) for f in dataclasses.fields(s))
        assert abs(np.linalg.norm(s.attitude_q_wxyz) - 1) < 1e-12
        assert np.all(s.rotor_speeds_radps >= 0) and np.all(s.rotor_speeds_radps <= af.rotor_max_speed_radps)


quats = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: sum(x * x for x in q) > 1e-3)
vecs = st.tuples(*[st.floats(-10, 10)] * 3)


@given(quats, quats, vecs)
def test_float_helpers_agree_with_the_shared_rotations(a: tuple, b: tuple, v: tuple) -> None:
    qa = fm.qnormalize(a)
    qb = fm.qnormalize(b)
    assert np.allclose(fm.qmul(qa, qb), quat_multiply(np.array(qa), np.array(qb)), atol=1e-12)
    R = quat_to_rotation_matrix(np.array(qa))
    assert np.allclose(fm.qrotate(qa, v), R @ np.array(v), atol=1e-9)
    assert np.allclose(fm.qrotate_inv(qa, v), R.T @ np.array(v), atol=1e-9)
    assert np.allclose(fm.body_z_ned(qa), R[:, 2], atol=1e-12)


@given(st.floats(-math.pi, math.pi), st.floats(-1, 1), st.floats(-1, 1), st.floats(0.2, 2))
def test_float_attitude_from_body_z_matches_the_shared_helper(yaw: float, fx: float, fy: float, up: float) -> None:
    thrust_dir = np.array([fx, fy, -up])
    q_ref = attitude_from_thrust_direction(thrust_dir, yaw)
    bz = tuple((-thrust_dir / np.linalg.norm(thrust_dir)).tolist())
    q = np.array(fm.attitude_from_body_z(bz, yaw))
    assert min(np.linalg.norm(q - q_ref), np.linalg.norm(q + q_ref)) < 1e-9


def test_reported_acceleration_is_kinematic_including_the_ground_reaction(x500: Airframe) -> None:
    ph = QuadrotorPhysics(x500, (0.0, 0.0, -50.0))
    ph.step([0, 0, 0, 0], DT)
    assert ph.acceleration_ned_mps2 == pytest.approx([0.0, 0.0, GRAVITY_MPS2], rel=1e-3)  # free fall
    ph = QuadrotorPhysics(x500)  # resting on the ground
    for _ in range(10):
        ph.step([0.3] * 4, DT)
    assert np.all(ph.acceleration_ned_mps2 == 0.0) and ph.landed


def test_non_numeric_commands_are_rejected(x500: Airframe) -> None:
    ph = QuadrotorPhysics(x500)
    with pytest.raises(ValueError, match=r"motor_commands_normalised\[0\]"):
        ph.step(["fast", 0.5, 0.5, 0.5], DT)  # type: ignore[list-item]
    ph.step(np.full((4, 1), 0.5), DT)  # any array shape with four entries is accepted
