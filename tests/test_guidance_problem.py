"""The problem definition: discretisations against fine numerical integration, limits and config checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from sitl_peg.guidance.problem import (
    GRAVITY_NED_MPS2,
    GuidanceConfigError,
    MpcConfig,
    VehicleLimits,
    make_discretisation,
)


def _integrate(x0: np.ndarray, u_of_t, t_end: float) -> np.ndarray:
    """Reference: adaptive RK45 at tight tolerance on r_dot = v, v_dot = u(t) + g e3."""

    def f(t: float, x: np.ndarray) -> np.ndarray:
        return np.concatenate([x[3:], u_of_t(t) + GRAVITY_NED_MPS2])

    sol = solve_ivp(f, (0.0, t_end), x0, rtol=1e-11, atol=1e-11, max_step=t_end / 400)
    return sol.y[:, -1]


inputs_strategy = st.lists(
    st.tuples(*(st.floats(-15.0, 15.0) for _ in range(3))), min_size=6, max_size=6
).map(lambda rows: np.array(rows, dtype=float))


@settings(max_examples=15, deadline=None)
@given(inputs_strategy, st.floats(0.02, 0.5))
def test_zoh_matches_piecewise_constant_integration(U: np.ndarray, dt: float) -> None:
    disc = make_discretisation("zoh", dt)
    x0 = np.array([1.0, -2.0, -5.0, 0.5, 1.0, -0.3])
    X = disc.propagate(x0, U[:5])

    def u_of_t(t: float) -> np.ndarray:
        return U[min(int(t / dt), 4)]

    for k in (1, 3, 5):
        ref = _integrate(x0, u_of_t, k * dt)
        np.testing.assert_allclose(X[k], ref, atol=1e-6)


@pytest.mark.parametrize("kind", ["foh", "trapezoidal"])
@settings(max_examples=10, deadline=None)
@given(U=inputs_strategy, dt=st.floats(0.02, 0.5))
def test_two_node_schemes_match_piecewise_linear_integration(kind: str, U: np.ndarray, dt: float) -> None:
    disc = make_discretisation(kind, dt)
    x0 = np.array([0.0, 3.0, -4.0, -1.0, 0.2, 0.4])
    X = disc.propagate(x0, U)

    def u_of_t(t: float) -> np.ndarray:
        k = min(int(t / dt), 4)
        a = t / dt - k
        return (1 - a) * U[k] + a * U[k + 1]

    ref = _integrate(x0, u_of_t, 5 * dt)
    np.testing.assert_allclose(X[5], ref, atol=1e-6)


def test_thesis_printed_correction_sign_is_not_exact() -> None:
    """The thesis's printed ``+dt^2/12 (a1 - a0)`` correction is wrong by dt^2/6 (a1 - a0) per step; our sign is
    exact. This pins down the reading documented in problem.py."""
    dt = 0.2
    u0, u1 = np.array([3.0, 0.0, -9.8]), np.array([-3.0, 2.0, -12.0])
    x0 = np.zeros(6)
    ours = make_discretisation("trapezoidal", dt).propagate(x0, np.vstack([u0, u1]))[1]
    ref = _integrate(x0, lambda t: u0 + (t / dt) * (u1 - u0), dt)
    a0, a1 = u0 + GRAVITY_NED_MPS2, u1 + GRAVITY_NED_MPS2
    v1 = x0[3:] + dt / 2 * (a0 + a1)
    printed_r1 = x0[:3] + dt / 2 * (x0[3:] + v1) + dt**2 / 12 * (a1 - a0)
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    assert np.linalg.norm(printed_r1 - ref[:3]) > 1e-3
    np.testing.assert_allclose(printed_r1 - ref[:3], dt**2 / 6 * (a1 - a0), atol=1e-9)


def test_hover_is_an_equilibrium_of_every_scheme() -> None:
    for kind in ("zoh", "foh", "trapezoidal"):
        disc = make_discretisation(kind, 0.1)
        x0 = np.array([1.0, 2.0, -3.0, 0.0, 0.0, 0.0])
        U = np.tile(-GRAVITY_NED_MPS2, (11, 1))
        X = disc.propagate(x0, U if disc.uses_next_input else U[:10])
        np.testing.assert_allclose(X, np.tile(x0, (11, 1)), atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"horizon_steps": 1}, "horizon_steps"),
        ({"horizon_steps": 2.5}, "horizon_steps"),
        ({"dt_s": -0.1}, "dt_s"),
        ({"dt_s": float("nan")}, "dt_s"),
        ({"q_weight": 0.0}, "q_weight"),
        ({"discretisation": "euler"}, "discretisation"),
        ({"time_budget_s": "fast"}, "time_budget_s"),
    ],
)
def test_config_errors_name_the_parameter(kwargs: dict, name: str) -> None:
    with pytest.raises(GuidanceConfigError, match=name):
        MpcConfig(**kwargs)


def test_limits_reject_a_vehicle_that_cannot_hover() -> None:
    with pytest.raises(GuidanceConfigError, match="u_max_mps2"):
        VehicleLimits(u_max_mps2=9.0, u_max_vehicle_mps2=9.5)
    with pytest.raises(GuidanceConfigError, match="max_tilt_rad"):
        VehicleLimits(max_tilt_rad=math.pi)


def test_input_nodes_per_scheme() -> None:
    assert MpcConfig(horizon_steps=10, discretisation="zoh").n_input_nodes == 10
    assert MpcConfig(horizon_steps=10, discretisation="foh").n_input_nodes == 11
