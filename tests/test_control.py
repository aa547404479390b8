"""The control cascade flying the physics in closed loop, and the parameter table it reads live."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from sitl_peg.airframe import Airframe, load_airframe
from sitl_peg.autopilot.control import ControlCascade
from sitl_peg.autopilot.params import ParamSpec, ParamTable, ParamType
from sitl_peg.autopilot.setpoints import AttitudeSetpoint, TrajectorySetpoint
from sitl_peg.physics import QuadrotorPhysics, RigidBodyState
from sitl_peg.rotations import (
    GRAVITY_MPS2,
    euler_zyx_to_quat,
    quat_to_euler_zyx,
    quat_to_rotation_matrix,
)

MODELS = Path(__file__).resolve().parents[1] / "vehicle_models"
DT = 1.0 / 250.0
NAN3 = np.full(3, np.nan)


def _airframe(model: str) -> Airframe:
    return load_airframe(MODELS / f"{model}.toml")


def _tilt_rad(q: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2))))


@dataclasses.dataclass
class Flight:
    t_s: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    q: np.ndarray
    rates: np.ndarray
    motors: np.ndarray

    @property
    def max_tilt_rad(self) -> float:
        return max(_tilt_rad(q) for q in self.q)

    def at(self, t_s: float) -> int:
        return int(np.searchsorted(self.t_s, t_s))


def fly(
    model: str,
    setpoint: Callable[[float], TrajectorySetpoint | AttitudeSetpoint],
    duration_s: float,
    start_ned_m: tuple[float, float, float] = (0.0, 0.0, -10.0),
    params: dict[str, float] | None = None,
    table: ParamTable | None = None,
    on_step: Callable[[float, ParamTable], None] | None = None,
) -> Flight:
    """Closed loop: cascade -> physics at 250 Hz, starting in hover at ``start_ned_m``."""
    af = _airframe(model)
    pt = table or ParamTable.for_airframe(af)
    for k, v in (params or {}).items():
        pt.set(k, v)
    ph = QuadrotorPhysics(af, start_ned_m)
    ph.set_state(
        dataclasses.replace(ph.state, rotor_speeds_radps=np.full(4, af.hover_motor_command * af.rotor_max_speed_radps))
    )
    cc = ControlCascade(af, pt)
    n = int(round(duration_s / DT))
    rec: dict[str, list] = {k: [] for k in ("t", "pos", "vel", "q", "rates", "motors")}
    for k in range(n):
        t = k * DT
        if on_step:
            on_step(t, pt)
        u = cc.update(ph.state, setpoint(t), DT, landed=ph.landed)
        assert u.shape == (4,) and np.all(np.isfinite(u)) and np.all((u >= 0) & (u <= 1))
        ph.step(u, DT)
        s = ph.state
        rec["t"].append(t + DT)
        rec["pos"].append(s.position_ned_m)
        rec["vel"].append(s.velocity_ned_mps)
        rec["q"].append(s.attitude_q_wxyz)
        rec["rates"].append(s.body_rates_radps)
        rec["motors"].append(u)
    return Flight(*(np.array(rec[k]) for k in ("t", "pos", "vel", "q", "rates", "motors")))


# ---- position / velocity / acceleration ---------------------------------------------------------


@pytest.mark.parametrize("model", ["x500", "agile_evader"])
def test_position_step_settles_and_respects_the_tilt_limit(model: str) -> None:
    target = np.array([12.0, -6.0, -14.0])
    sp = TrajectorySetpoint(position_ned_m=target, yaw_rad=1.0)
    f = fly(model, lambda t: sp, 16.0)
    af = _airframe(model)
    assert np.linalg.norm(f.pos[-1] - target) < 0.1
    assert np.linalg.norm(f.vel[-1]) < 0.05
    assert f.max_tilt_rad <= af.max_tilt_rad + math.radians(2.0)
    assert quat_to_euler_zyx(f.q[-1])[2] == pytest.approx(1.0, abs=0.01)
    # vertical speed limits (climb 3 / 4 m/s up) are respected with a small transient margin
    assert -f.vel[:, 2].min() <= af.max_climb_speed_mps * 1.1


@pytest.mark.parametrize("model", ["x500", "agile_evader"])
def test_long_dash_flies_at_the_tilt_limit_but_not_beyond(model: str) -> None:
    sp = TrajectorySetpoint(position_ned_m=np.array([80.0, 0.0, -10.0]))
    f = fly(model, lambda t: sp, 4.0)
    limit = _airframe(model).max_tilt_rad
    assert limit - math.radians(2.0) <= f.max_tilt_rad <= limit + math.radians(1.0)
    assert np.abs(f.pos[:, 2] + 10.0).max() < 0.5  # altitude kept while tilted (vertical priority)


def test_velocity_setpoint_is_tracked_and_heading_held() -> None:
    v_sp = np.array([5.0, -3.0, -1.0])
    f = fly("x500", lambda t: TrajectorySetpoint(velocity_ned_mps=v_sp), 12.0)
    late = f.at(8.0)
    assert np.abs(f.vel[late:] - v_sp).max() < 0.15
    assert abs(quat_to_euler_zyx(f.q[-1])[2]) < math.radians(1.0)  # NaN yaw: heading held


def test_velocity_setpoint_is_clamped_to_the_speed_limits() -> None:
    f = fly("x500", lambda t: TrajectorySetpoint(velocity_ned_mps=np.array([30.0, 0.0, 10.0])), 10.0, (0, 0, -60))
    af = _airframe("x500")
    assert f.vel[-1, 0] == pytest.approx(af.max_horizontal_speed_mps, abs=0.3)
    assert f.vel[-1, 2] == pytest.approx(af.max_descent_speed_mps, abs=0.1)


def test_acceleration_setpoint_is_tracked_against_the_drag_model() -> None:
    """Acceleration control is open loop on the specific force: the vehicle accelerates as
    a_cmd - (d/m) v_body, which we check from the logged velocities."""
    a_cmd = np.array([2.0, -1.0, -0.5])
    f = fly("x500", lambda t: TrajectorySetpoint(acceleration_ned_mps2=a_cmd), 3.0)
    af = _airframe("x500")
    drag = np.array(af.linear_drag_body_n_per_mps) / af.mass_kg
    i0, i1 = f.at(1.0), f.at(2.5)
    a_meas = (f.vel[i1] - f.vel[i0]) / (f.t_s[i1] - f.t_s[i0])
    v_mid = 0.5 * (f.vel[i0] + f.vel[i1])
    # heading stays north and tilt is small: body velocity ~ NED velocity rotated by the tilt
    a_expected = a_cmd - drag * v_mid
    assert np.abs(a_meas - a_expected).max() < 0.08


def test_position_with_velocity_feedforward_follows_a_moving_target() -> None:
    def sp(t: float) -> TrajectorySetpoint:
        return TrajectorySetpoint(
            position_ned_m=np.array([2.0 * t, 0.0, -10.0]),
            velocity_ned_mps=np.array([2.0, 0.0, 0.0]),
            acceleration_ned_mps2=np.zeros(3),
        )

    f = fly("x500", sp, 10.0)
    late = f.at(6.0)
    err = f.pos[late:, 0] - 2.0 * f.t_s[late:]
    assert np.abs(err).max() < 0.1 and np.abs(f.pos[late:, 2] + 10).max() < 0.05


def test_mixed_axes_position_xy_with_velocity_z() -> None:
    sp = TrajectorySetpoint(position_ned_m=np.array([3.0, 3.0, np.nan]), velocity_ned_mps=np.array([np.nan, np.nan, -1.0]))
    f = fly("x500", lambda t: sp, 10.0)
    assert np.linalg.norm(f.pos[-1, :2] - [3, 3]) < 0.1
    assert f.vel[-1, 2] == pytest.approx(-1.0, abs=0.05)


# ---- attitude / rates --------------------------------------------------------------------------


def test_attitude_setpoint_is_held() -> None:
    q_sp = euler_zyx_to_quat(0.25, -0.15, 0.8)
    thrust = 0.55
    f = fly("x500", lambda t: AttitudeSetpoint(thrust_normalised=thrust, attitude_q_wxyz=q_sp), 5.0)
    z_sp = quat_to_rotation_matrix(q_sp)[:, 2]
    # the thrust axis (tilt) converges first and fast ...
    for i in range(f.at(1.0), len(f.t_s)):
        z = quat_to_rotation_matrix(f.q[i])[:, 2]
        assert math.degrees(math.acos(min(1.0, float(z @ z_sp)))) < 0.3
    # ... the heading follows, and then the full attitude is held
    for i in range(f.at(3.5), len(f.t_s)):
        r, p, y = quat_to_euler_zyx(f.q[i])
        assert abs(r - 0.25) < math.radians(0.5) and abs(p + 0.15) < math.radians(0.5)
        assert abs(y - 0.8) < math.radians(0.5)
    # collective thrust is what was asked: the mean of the squared motor commands
    assert np.mean(f.motors[-1] ** 2) == pytest.approx(thrust, rel=1e-3)


def test_body_rate_setpoint_is_tracked() -> None:
    f = fly("agile_evader", lambda t: AttitudeSetpoint(thrust_normalised=0.4, body_rates_radps=np.array([0, 0, 1.5])), 6.0)
    assert np.abs(f.rates[f.at(0.5) :, 2] - 1.5).max() < 0.1
    assert np.abs(f.rates[f.at(5.0) :, 2] - 1.5).max() < 0.015  # the integrator removes the drag error
    assert np.abs(f.rates[:, :2]).max() < 1e-3


def test_tilt_has_priority_over_yaw() -> None:
    """A large yaw error must neither slow nor distort the tilt response: the reduced attitude
    (MC_YAW_WEIGHT) keeps the tilt path straight and the mixer gives yaw only the headroom left."""

    def roll_response(yaw_sp: float) -> tuple[float, float]:
        q_sp = euler_zyx_to_quat(0.5, 0.0, yaw_sp)
        f = fly("x500", lambda t: AttitudeSetpoint(thrust_normalised=0.55, attitude_q_wxyz=q_sp), 1.5)
        tilts = np.array([_tilt_rad(q) for q in f.q])
        return float(f.t_s[np.argmax(tilts >= 0.9 * 0.5)]), float(tilts.max())

    pure_rise, pure_peak = roll_response(0.0)
    rise, peak = roll_response(math.radians(170.0))
    assert rise <= pure_rise * 1.05 + DT  # yaw given priority in the mixer: ~1.16x slower
    assert peak <= 0.5 + math.radians(3.0)  # full-attitude control (MC_YAW_WEIGHT=1): peak tilt ~53 deg
    assert pure_peak <= 0.5 + math.radians(1.0)


# ---- parameters change behaviour -----------------------------------------------------------------


def test_mpc_xy_vel_max_limits_the_achieved_speed() -> None:
    sp = TrajectorySetpoint(position_ned_m=np.array([40.0, 0.0, -10.0]))
    fast = fly("x500", lambda t: sp, 8.0)
    slow = fly("x500", lambda t: sp, 8.0, params={"MPC_XY_VEL_MAX": 3.0})
    assert np.linalg.norm(fast.vel[:, :2], axis=1).max() > 8.0
    assert np.linalg.norm(slow.vel[:, :2], axis=1).max() < 3.3


def test_velocity_integrator_anti_windup_bounds_the_speed_overshoot() -> None:
    """A long tilt-saturated dash with a strong velocity I gain: the tracking anti-windup keeps the
    integrator from charging while saturated, so the speed stays near MPC_XY_VEL_MAX (without it the
    x500 overshoots to ~18 m/s here)."""
    sp = TrajectorySetpoint(position_ned_m=np.array([60.0, 0.0, -10.0]))
    f = fly("x500", lambda t: sp, 16.0, params={"MPC_XY_VEL_I_ACC": 2.0})
    assert np.abs(f.vel[:, 0]).max() < 1.2 * _airframe("x500").max_horizontal_speed_mps
    assert abs(f.pos[-1, 0] - 60.0) < 0.1


def test_mpc_tiltmax_air_set_in_flight_takes_effect_at_the_next_update() -> None:
    sp = TrajectorySetpoint(position_ned_m=np.array([60.0, 0.0, -10.0]))

    def lower_tilt(t: float, pt: ParamTable) -> None:
        if abs(t - 2.0) < DT / 2:
            pt.set("MPC_TILTMAX_AIR", 20.0)

    f = fly("x500", lambda t: sp, 6.0, on_step=lower_tilt)
    before = max(_tilt_rad(q) for q in f.q[: f.at(2.0)])
    after = max(_tilt_rad(q) for q in f.q[f.at(2.6) :])
    assert before > math.radians(35)
    assert after < math.radians(22)


def test_hover_thrust_param_and_thrust_mapping() -> None:
    af = _airframe("x500")
    pt = ParamTable.for_airframe(af)
    cc = ControlCascade(af, pt)
    assert cc.hover_thrust_normalised == pytest.approx(af.hover_thrust_normalised, rel=1e-6)
    assert cc.thrust_normalised(GRAVITY_MPS2) == pytest.approx(af.hover_thrust_normalised, rel=1e-6)
    assert cc.specific_thrust_mps2(cc.thrust_normalised(7.0)) == pytest.approx(7.0, rel=1e-6)
    # attitude setpoint at the mapped hover thrust, level: altitude holds
    thr = cc.thrust_normalised(GRAVITY_MPS2)
    f = fly("x500", lambda t: AttitudeSetpoint(thrust_normalised=thr, attitude_q_wxyz=np.array([1.0, 0, 0, 0])), 3.0)
    assert abs(f.pos[-1, 2] + 10.0) < 0.01


# ---- robustness ------------------------------------------------------------------------------------


def test_bad_setpoints_raise_clear_errors() -> None:
    af = _airframe("x500")
    cc = ControlCascade(af, ParamTable.for_airframe(af))
    s = RigidBodyState(position_ned_m=np.array([0.0, 0, -5]))
    with pytest.raises(ValueError, match="thrust_normalised"):
        cc.update(s, AttitudeSetpoint(thrust_normalised=float("nan"), attitude_q_wxyz=np.array([1.0, 0, 0, 0])), DT)
    with pytest.raises(ValueError, match="thrust_normalised"):
        cc.update(s, AttitudeSetpoint(thrust_normalised=1.5, attitude_q_wxyz=np.array([1.0, 0, 0, 0])), DT)
    with pytest.raises(ValueError, match="non-zero norm"):
        cc.update(s, AttitudeSetpoint(thrust_normalised=0.5, attitude_q_wxyz=np.zeros(4)), DT)
    with pytest.raises(ValueError, match="attitude_q_wxyz or body_rates_radps"):
        cc.update(s, AttitudeSetpoint(thrust_normalised=0.5), DT)
    with pytest.raises(ValueError, match="position_ned_m"):
        cc.update(s, TrajectorySetpoint(position_ned_m=np.array([np.inf, 0, 0])), DT)
    with pytest.raises(ValueError, match="dt_s"):
        cc.update(s, TrajectorySetpoint(), 0.0)
    with pytest.raises(ValueError, match="state"):
        cc.update(RigidBodyState(position_ned_m=np.array([np.nan, 0, 0])), TrajectorySetpoint(), DT)


finite_or_nan = st.one_of(st.just(float("nan")), st.floats(-1e4, 1e4))
vec_or_nan = st.tuples(finite_or_nan, finite_or_nan, finite_or_nan).map(np.array)
unit_quat = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: sum(x * x for x in q) > 1e-2).map(
    lambda q: np.array(q) / np.linalg.norm(q)
)
traj_sp = st.builds(
    TrajectorySetpoint,
    position_ned_m=vec_or_nan,
    velocity_ned_mps=vec_or_nan,
    acceleration_ned_mps2=vec_or_nan,
    yaw_rad=finite_or_nan,
    yaw_rate_radps=finite_or_nan,
)
att_sp = st.builds(
    AttitudeSetpoint,
    thrust_normalised=st.floats(0, 1),
    attitude_q_wxyz=st.one_of(st.none(), unit_quat),
    body_rates_radps=st.one_of(
        st.none(), st.tuples(*[st.floats(-100, 100)] * 3).map(np.array)
    ),
).filter(lambda s: s.attitude_q_wxyz is not None or s.body_rates_radps is not None)
states = st.builds(
    RigidBodyState,
    position_ned_m=st.tuples(*[st.floats(-1e3, 1e3)] * 3).map(np.array),
    velocity_ned_mps=st.tuples(*[st.floats(-50, 50)] * 3).map(np.array),
    attitude_q_wxyz=unit_quat,
    body_rates_radps=st.tuples(*[st.floats(-30, 30)] * 3).map(np.array),
)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(["x500", "agile_evader"]), states, st.lists(st.one_of(traj_sp, att_sp), min_size=1, max_size=5),
       st.booleans())
def test_random_setpoints_and_states_give_valid_motor_commands(
    model: str, state: RigidBodyState, setpoints: list, landed: bool
) -> None:
    af = _airframe(model)
    cc = ControlCascade(af, ParamTable.for_airframe(af))
    for sp in setpoints:
        u = cc.update(state, sp, DT, landed=landed)
        assert u.shape == (4,) and np.all(np.isfinite(u)) and np.all(u >= 0.0) and np.all(u <= 1.0)


# ---- parameter table ------------------------------------------------------------------------------


def test_param_table_has_the_px4_names_types_and_defaults() -> None:
    pt = ParamTable()
    expected = {
        "MPC_XY_P": 0.95, "MPC_Z_P": 1.0, "MPC_XY_VEL_P_ACC": 1.8, "MPC_XY_VEL_I_ACC": 0.4,
        "MPC_XY_VEL_D_ACC": 0.2, "MPC_Z_VEL_P_ACC": 4.0, "MPC_Z_VEL_I_ACC": 2.0, "MPC_TILTMAX_AIR": 45.0,
        "MC_ROLL_P": 6.5, "MC_PITCH_P": 6.5, "MC_YAW_P": 2.8, "MC_ROLLRATE_P": 0.15, "MC_YAWRATE_P": 0.2,
        "MPC_THR_MIN": 0.12, "MPC_THR_MAX": 1.0, "COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 5,
        "COM_DISARM_LAND": 2.0, "COM_DISARM_PRFLT": 10.0, "MIS_TAKEOFF_ALT": 2.5, "GF_ACTION": 1,
        "GF_MAX_HOR_DIST": 0.0, "GF_MAX_VER_DIST": 0.0, "NAV_DLL_ACT": 0, "COM_DL_LOSS_T": 10.0,
    }
    for name, value in expected.items():
        assert pt.get(name) == pytest.approx(value, rel=1e-6), name
    assert pt.spec("COM_OBL_RC_ACT").type is ParamType.INT32
    assert pt.spec("MPC_XY_P").type is ParamType.FLOAT
    for name in ("MAV_SYS_ID", "BAT_N_CELLS", "BAT_CAPACITY", "BAT_LOW_THR", "BAT_CRIT_THR", "SIM_SPEED_FACTOR"):
        assert name in pt
    assert all(len(n) <= 16 for n in pt.names())
    assert [pt.index_of(n) for n in pt.names()] == list(range(pt.count))
    assert pt.name_at(pt.index_of("MPC_Z_P")) == "MPC_Z_P"


def test_param_table_for_airframe_seeds_the_envelope() -> None:
    af = _airframe("agile_evader")
    pt = ParamTable.for_airframe(af)
    assert pt.get("MPC_XY_VEL_MAX") == pytest.approx(af.max_horizontal_speed_mps)
    assert pt.get("MPC_TILTMAX_AIR") == pytest.approx(math.degrees(af.max_tilt_rad), rel=1e-6)
    assert pt.get("MPC_THR_HOVER") == pytest.approx(af.hover_thrust_normalised, rel=1e-6)
    assert pt.get("BAT_N_CELLS") == af.battery_cells
    assert pt.spec("MPC_XY_VEL_MAX").default == pt.get("MPC_XY_VEL_MAX")


def test_param_set_validates_stores_float32_and_notifies() -> None:
    pt = ParamTable()
    seen: list[tuple[str, float]] = []
    pt.add_listener(lambda n, v: seen.append((n, v)))
    stored = pt.set("MPC_XY_P", 0.3)
    assert stored == np.float32(0.3) and pt.get("MPC_XY_P") == stored
    assert pt.set("COM_OBL_RC_ACT", 4.0) == 4 and isinstance(pt.get("COM_OBL_RC_ACT"), int)
    assert seen == [("MPC_XY_P", stored), ("COM_OBL_RC_ACT", 4)]
    v0 = pt.version
    pt.set("COM_OBL_RC_ACT", 4)  # no change: no notification
    assert pt.version == v0 and len(seen) == 2
    with pytest.raises(KeyError, match="NOPE"):
        pt.set("NOPE", 1)
    with pytest.raises(KeyError, match="NOPE"):
        pt.get("NOPE")
    with pytest.raises(ValueError, match="MPC_XY_P.*outside"):
        pt.set("MPC_XY_P", 7.0)
    with pytest.raises(ValueError, match="finite"):
        pt.set("MPC_XY_P", float("nan"))
    with pytest.raises(ValueError, match="integer"):
        pt.set("GF_ACTION", 1.5)
    with pytest.raises(ValueError, match="number"):
        pt.set("GF_ACTION", "1")
    assert pt.get("MPC_XY_P") == stored  # failed sets changed nothing


def test_param_table_can_be_extended() -> None:
    pt = ParamTable()
    n = pt.count
    pt.add(ParamSpec("SIM_TEST_PARAM", ParamType.INT32, 3, 0, 9, "test"))
    assert pt.count == n + 1 and pt.index_of("SIM_TEST_PARAM") == n and pt.get("SIM_TEST_PARAM") == 3
    with pytest.raises(ValueError, match="already defined"):
        pt.add(ParamSpec("SIM_TEST_PARAM", ParamType.INT32, 3, 0, 9, "test"))
    with pytest.raises(ValueError, match="16"):
        ParamSpec("A_VERY_LONG_PARAM_NAME", ParamType.FLOAT, 0.0, 0.0, 1.0, "too long")
    with pytest.raises(ValueError, match="default"):
        ParamSpec("X", ParamType.FLOAT, 2.0, 0.0, 1.0, "default out of range")


@given(st.sampled_from(ParamTable().names()), st.floats(allow_nan=True, allow_infinity=True))
def test_param_set_either_stores_an_in_range_value_or_refuses(name: str, value: float) -> None:
    pt = ParamTable()
    spec = pt.spec(name)
    before = pt.get(name)
    try:
        stored = pt.set(name, value)
    except ValueError:
        assert pt.get(name) == before
        return
    assert spec.min <= stored <= spec.max or math.isclose(stored, spec.min, rel_tol=1e-6) or math.isclose(
        stored, spec.max, rel_tol=1e-6
    )
    assert pt.get(name) == stored


# ---- closed-loop properties ---------------------------------------------------------------------


@settings(max_examples=12, deadline=None, phases=[Phase.explicit, Phase.reuse, Phase.generate])  # no slow shrinking
@given(
    st.sampled_from(["x500", "agile_evader"]),
    st.tuples(st.floats(-25, 25), st.floats(-25, 25), st.floats(-20, -3)),
    st.floats(-math.pi, math.pi),
)
def test_any_reachable_position_setpoint_is_reached_within_the_envelope(
    model: str, target: tuple[float, float, float], yaw: float
) -> None:
    sp = TrajectorySetpoint(position_ned_m=np.array(target), yaw_rad=yaw)
    f = fly(model, lambda t: sp, 20.0)
    af = _airframe(model)
    assert np.linalg.norm(f.pos[-1] - target) < 0.15
    # the tilt *setpoint* is limited; yawing up to 180 deg while tilted adds a few degrees of tracking error
    assert f.max_tilt_rad <= af.max_tilt_rad + math.radians(5.0)
    assert np.linalg.norm(f.vel[:, :2], axis=1).max() <= af.max_horizontal_speed_mps * 1.1
    yaw_err = (quat_to_euler_zyx(f.q[-1])[2] - yaw + math.pi) % (2 * math.pi) - math.pi
    assert abs(yaw_err) < math.radians(1.0)


def test_yaw_setpoint_across_pi_takes_the_short_way() -> None:
    start_yaw = math.radians(170.0)

    def sp(t: float) -> TrajectorySetpoint:
        return TrajectorySetpoint(position_ned_m=np.array([0.0, 0.0, -10.0]), yaw_rad=start_yaw if t < 3 else math.radians(-170.0))

    f = fly("x500", sp, 6.0)
    yaws = np.array([quat_to_euler_zyx(q)[2] for q in f.q])
    after = yaws[f.at(3.0) :]
    # the short way is through +-180 deg: |yaw| stays above 160 deg the whole time
    assert np.abs(after).min() > math.radians(160.0)
    assert abs(after[-1] - math.radians(-170.0)) < math.radians(1.0)


def test_takeoff_from_the_ground_and_landing_without_windup() -> None:
    """Sitting on the ground with a setpoint below it must not wind up the integrators (landed flag),
    so a later climb command lifts off promptly and does not overshoot wildly."""
    af = _airframe("x500")
    pt = ParamTable.for_airframe(af)
    ph = QuadrotorPhysics(af, (0.0, 0.0, 0.0))
    cc = ControlCascade(af, pt)
    below = TrajectorySetpoint(position_ned_m=np.array([0.0, 0.0, 1.0]))
    up = TrajectorySetpoint(position_ned_m=np.array([0.0, 0.0, -3.0]))
    for _ in range(int(5.0 / DT)):
        ph.step(cc.update(ph.state, below, DT, landed=ph.landed), DT)
        assert ph.landed
    z_min, t_liftoff = 0.0, None
    for k in range(int(8.0 / DT)):
        ph.step(cc.update(ph.state, up, DT, landed=ph.landed), DT)
        z_min = min(z_min, ph.state.position_ned_m[2])
        if t_liftoff is None and ph.state.position_ned_m[2] < -0.05:
            t_liftoff = k * DT
    assert t_liftoff is not None and t_liftoff < 0.5
    assert z_min > -3.0 - 0.3 and abs(ph.state.position_ned_m[2] + 3.0) < 0.05
    # and back down onto the ground: rests there, landed, level
    for _ in range(int(6.0 / DT)):
        ph.step(cc.update(ph.state, below, DT, landed=ph.landed), DT)
    assert ph.landed and ph.state.position_ned_m[2] == 0.0


@settings(max_examples=200, deadline=None)
@given(
    name=st.sampled_from(["MPC_XY_VEL_MAX", "MPC_TILTMAX_AIR", "MIS_TAKEOFF_ALT", "GF_ACTION", "COM_DISARM_LAND"]),
    value=st.floats(min_value=-1e9, max_value=1e9, allow_nan=False),
)
def test_property_any_value_is_stored_as_px4_does_and_flown_inside_its_range(name: str, value: float) -> None:
    table = ParamTable()
    spec = table.spec(name)
    if spec.type is ParamType.INT32:
        value = float(round(value))
    seen: list[object] = []
    table.add_listener(lambda n, v: seen.append(v))
    stored, flown = table.set_any(name, value)
    assert table.stored(name) == stored and table.get(name) == flown
    assert seen in ([], [flown])  # listeners (the autopilot) hear the flown value
    assert spec.min <= flown <= spec.max
    assert stored == spec.coerce(value, check_range=False)  # as sent (float32 / int32), range or not
    if spec.min <= value <= spec.max:
        assert stored == flown
    table.set(name, spec.default)  # an in-range set forgets the out-of-range value
    assert table.stored(name) == table.get(name) == spec.coerce(spec.default)
