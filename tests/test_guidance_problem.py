"""The problem definition: discretisations against fine numerical integration, limits and config checks."""

from __future__ import annotations

import dataclasses
import math
import pickle
import typing
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from sitl_peg.guidance.baselines import BaselineOptions, ReactiveConfig
from sitl_peg.guidance.levelk import LevelKConfig
from sitl_peg.guidance.nmpc import SlsqpOptions
from sitl_peg.guidance.problem import (
    GRAVITY_NED_MPS2,
    GuidanceConfigError,
    MpcConfig,
    VehicleLimits,
    make_discretisation,
)
from sitl_peg.settings import SettingsError, Spec, describe, spec_of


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


# ------------------------------------------------------------------ the configs on the settings pattern
@pytest.mark.parametrize(
    "cls, kwargs, name",
    [
        (MpcConfig, {"horizon_steps": 401}, "horizon_steps"),
        (MpcConfig, {"dt_s": 2.5}, "dt_s"),
        (MpcConfig, {"r_weight": -0.05}, "r_weight"),
        (MpcConfig, {"gamma_weight": -1e-3}, "gamma_weight"),
        (MpcConfig, {"volume_slack_weight": 0.0}, "volume_slack_weight"),
        (MpcConfig, {"time_budget_s": 0.0}, "time_budget_s"),
        (MpcConfig, {"max_solver_iterations": 4}, "max_solver_iterations"),
        (MpcConfig, {"wall_braking_fraction": 1.5}, "wall_braking_fraction"),
        (MpcConfig, {"wall_braking_every_step": 1}, "wall_braking_every_step"),
        (MpcConfig, {"solver_tolerance": 1e-2}, "solver_tolerance"),
        (MpcConfig, {"volume_margin_m": float("inf")}, "volume_margin_m"),
        (VehicleLimits, {"u_min_mps2": 10.0}, "u_min_mps2"),
        (VehicleLimits, {"u_min_mps2": 0.0}, "u_min_mps2"),
        (VehicleLimits, {"max_climb_speed_mps": -1.0}, "max_climb_speed_mps"),
        (VehicleLimits, {"u_max_mps2": 19.0, "u_max_vehicle_mps2": 18.0}, "u_max_mps2"),
        (VehicleLimits, {"max_tilt_rad": "35"}, "max_tilt_rad"),
    ],
)
def test_wrong_values_raise_a_settings_error_that_starts_with_the_field(cls: type, kwargs: dict, name: str) -> None:
    with pytest.raises(GuidanceConfigError) as info:
        cls(**kwargs)
    assert isinstance(info.value, SettingsError) and isinstance(info.value, ValueError)
    assert info.value.field == name and str(info.value).startswith(f"{name}: ")


def test_guidance_config_error_keeps_field_and_reason_through_pickle() -> None:
    exc = pickle.loads(pickle.dumps(GuidanceConfigError("dt_s", "must be > 0 s")))
    assert (type(exc), exc.field, exc.reason, str(exc)) == (GuidanceConfigError, "dt_s", "must be > 0 s", "dt_s: must be > 0 s")


_UNIT_OF_SUFFIX = {"_s": "s", "_m": "m", "_mps": "m/s", "_mps2": "m/s^2", "_rad": "rad", "_per_s": "1/s"}


def test_describe_lists_every_mpc_field_with_unit_and_doc() -> None:
    rows = {r["key"]: r for r in describe(MpcConfig)}
    assert list(rows) == [f.name for f in dataclasses.fields(MpcConfig)]
    for key, row in rows.items():
        assert row["doc"], key
        suffix = max((s for s in _UNIT_OF_SUFFIX if key.endswith(s)), key=len, default=None)
        if suffix is not None:
            assert row["unit"] == _UNIT_OF_SUFFIX[suffix], key
        if key.endswith("_weight") and key not in ("terminal_weight", "slack_quadratic_weight"):
            assert row["unit"], key  # cost per unit of what the weight penalises
    assert rows["discretisation"]["choices"] == "'zoh', 'foh', 'trapezoidal'"
    assert rows["time_budget_s"]["range"] == "(0, " and rows["horizon_steps"]["range"] == "[2, 400]"
    assert {r["key"] for r in describe(VehicleLimits)} == {f.name for f in dataclasses.fields(VehicleLimits)}


def _ranged(cls: type) -> list[tuple[str, Spec, type]]:
    """(field, spec, type) of every numeric field of ``cls`` that declares a bound."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        spec = spec_of(f)
        if spec is not None and hints[f.name] in (int, float) and (spec.lo is not None or spec.hi is not None):
            out.append((f.name, spec, hints[f.name]))
    return out


def _inside(spec: Spec, tp: type) -> st.SearchStrategy[Any]:
    if tp is int:
        lo = int(spec.lo) + int(spec.lo_open) if spec.lo is not None else -1000
        return st.integers(lo, int(spec.hi) - int(spec.hi_open) if spec.hi is not None else lo + 1000)
    lo = spec.lo if spec.lo is not None else -1e6
    return st.floats(lo, spec.hi if spec.hi is not None else lo + 1e6, exclude_min=spec.lo_open and spec.lo is not None,
                     exclude_max=spec.hi_open and spec.hi is not None)  # fmt: skip


def _outside(spec: Spec, tp: type) -> st.SearchStrategy[Any]:
    sides = []
    step = 1 if tp is int else 1e-9
    if spec.lo is not None:
        edge = spec.lo if spec.lo_open else spec.lo - step * max(1.0, abs(spec.lo))
        sides.append(st.floats(edge - 1e6, edge) if tp is float else st.integers(int(edge) - 1000, int(edge)))
    if spec.hi is not None:
        edge = spec.hi if spec.hi_open else spec.hi + step * max(1.0, abs(spec.hi))
        sides.append(st.floats(edge, edge + 1e6) if tp is float else st.integers(int(edge), int(edge) + 1000))
    return st.one_of(*sides)


CONFIGS_WITHOUT_CROSS_FIELD_RULES = [MpcConfig, LevelKConfig, ReactiveConfig, BaselineOptions, SlsqpOptions]


@pytest.mark.parametrize("cls", CONFIGS_WITHOUT_CROSS_FIELD_RULES, ids=lambda c: c.__name__)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_in_range_values_construct_and_an_out_of_range_one_is_named(cls: type, data: st.DataObject) -> None:
    ranged = _ranged(cls)
    values = {name: data.draw(_inside(spec, tp), label=name) for name, spec, tp in ranged}
    cfg = cls(**values)
    assert all(getattr(cfg, k) == v for k, v in values.items())
    name, spec, tp = data.draw(st.sampled_from(ranged), label="wrong field")
    wrong = data.draw(_outside(spec, tp), label="wrong value")
    with pytest.raises(GuidanceConfigError) as info:
        cls(**{**values, name: wrong})
    assert info.value.field == name and str(info.value).startswith(f"{name}: ")
