"""Airframe files: the shipped models load and make physical sense; broken files are rejected by name."""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sitl_peg.airframe import Airframe, AirframeError, load_airframe
from sitl_peg.rotations import GRAVITY_MPS2

MODELS = Path(__file__).resolve().parents[1] / "vehicle_models"
X500 = MODELS / "x500.toml"
EVADER = MODELS / "agile_evader.toml"


def _fields_of(path: Path) -> list[tuple[str, str]]:
    data = tomllib.loads(path.read_text())
    return [(t, k) for t, tbl in data.items() for k in tbl]


def _replace_line(text: str, table: str, key: str, new_value: str | None) -> str:
    """Rewrite (or delete, if new_value is None) ``key = ...`` inside ``[table]``."""
    out, current = [], None
    for line in text.splitlines():
        m = re.match(r"^\[(\w+)\]", line)
        if m:
            current = m.group(1)
        if current == table and re.match(rf"^{key}\s*=", line):
            if new_value is not None:
                out.append(f"{key} = {new_value}")
            continue
        out.append(line)
    return "\n".join(out) + "\n"


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "mutated.toml"
    p.write_text(text)
    return p


def test_shipped_airframes_load_with_the_intended_character() -> None:
    pursuer, evader = load_airframe(X500), load_airframe(EVADER)
    assert pursuer.name == "x500" and evader.name == "agile_evader"
    assert 1.8 <= pursuer.mass_kg <= 2.5  # x500 class
    assert pursuer.thrust_to_weight == pytest.approx(2.0, rel=0.05)
    assert evader.thrust_to_weight == pytest.approx(3.0, rel=0.05)
    assert evader.mass_kg < pursuer.mass_kg
    assert evader.max_tilt_rad > pursuer.max_tilt_rad
    for af in (pursuer, evader):
        # hover thrust balances weight; hover motor command follows the quadratic rotor model
        assert af.hover_thrust_normalised * af.max_total_thrust_n == pytest.approx(af.mass_kg * GRAVITY_MPS2)
        w_hover = af.hover_motor_command * af.rotor_max_speed_radps
        assert 4 * af.rotor_thrust_coeff_n_per_radps2 * w_hover**2 == pytest.approx(af.weight_n)
        assert af.max_specific_thrust_mps2 == pytest.approx(af.thrust_to_weight * GRAVITY_MPS2)
        assert 0 < af.min_specific_thrust_mps2 < GRAVITY_MPS2
        assert af.battery_full_v > af.battery_empty_v


def test_rotor_geometry_is_px4_quad_x() -> None:
    af = load_airframe(X500)
    pos = af.rotor_positions_frd_m
    # 1 front-right, 2 rear-left, 3 front-left, 4 rear-right (FRD: x forward, y right)
    signs = [(math.copysign(1, x), math.copysign(1, y)) for x, y, _ in pos]
    assert signs == [(1, 1), (-1, -1), (1, -1), (-1, 1)]
    for x, y, z in pos:
        assert math.hypot(x, y) == pytest.approx(af.arm_length_m) and z == 0.0
    assert af.rotor_spin_directions == (1.0, 1.0, -1.0, -1.0)  # 1,2 CCW; 3,4 CW


def test_angles_are_converted_from_degrees() -> None:
    text = X500.read_text()
    deg = tomllib.loads(text)["limits"]["max_tilt_deg"]
    assert load_airframe(X500).max_tilt_rad == pytest.approx(math.radians(deg))


@pytest.mark.parametrize("table,key", _fields_of(X500))
def test_missing_required_field_is_named(tmp_path: Path, table: str, key: str) -> None:
    if (table, key) == ("ground", "friction_coeff"):
        af = load_airframe(_write(tmp_path, _replace_line(X500.read_text(), table, key, None)))
        assert af.ground_friction_coeff == Airframe.__dataclass_fields__["ground_friction_coeff"].default
        return
    path = _write(tmp_path, _replace_line(X500.read_text(), table, key, None))
    with pytest.raises(AirframeError, match=re.escape(f"'{table}.{key}' is missing")) as exc:
        load_airframe(path)
    assert str(path) in str(exc.value)


@pytest.mark.parametrize(
    "table,key,value,problem",
    [
        ("mass", "mass_kg", '"heavy"', "must be a number"),
        ("mass", "mass_kg", "nan", "must be finite"),
        ("mass", "mass_kg", "inf", "must be finite"),
        ("mass", "mass_kg", "-2.0", "out of range"),
        ("mass", "mass_kg", "true", "must be a number"),
        ("mass", "inertia_diag_kgm2", "[0.02, 0.02]", "list of 3 numbers"),
        ("mass", "inertia_diag_kgm2", "[0.02, 0.02, nan]", "must be finite"),
        ("mass", "inertia_diag_kgm2", "[0.01, 0.01, 0.05]", "triangle inequality"),
        ("rotor", "max_speed_radps", "700.0", "thrust-to-weight"),
        ("rotor", "torque_coeff_nm_per_radps2", "5e-6", "implausible"),
        ("drag", "linear_body_n_per_mps", "[0.3, -0.3, 0.5]", "out of range"),
        ("limits", "max_tilt_deg", "95.0", "out of range"),
        ("limits", "max_tilt_deg", "70.0", "cannot hold altitude"),
        ("limits", "min_specific_thrust_mps2", "0.0", "out of range"),
        ("battery", "cells", "4.5", "must be an integer"),
        ("battery", "cells", "0", "out of range"),
        ("battery", "cell_empty_v", "4.3", "below the full-cell voltage"),
        ("vehicle", "name", '""', "non-empty string"),
    ],
)
def test_bad_values_are_rejected_naming_the_field(
    tmp_path: Path, table: str, key: str, value: str, problem: str
) -> None:
    path = _write(tmp_path, _replace_line(X500.read_text(), table, key, value))
    with pytest.raises(AirframeError) as exc:
        load_airframe(path)
    msg = str(exc.value)
    assert problem in msg
    # the named field is the mutated one, except for physical checks that blame a related field
    assert f"'{table}." in msg


def test_unknown_field_and_table_are_rejected(tmp_path: Path) -> None:
    text = X500.read_text().replace("[mass]\n", "[mass]\nmass_lb = 4.4\n")
    with pytest.raises(AirframeError, match=r"'mass\.mass_lb' is an unknown field"):
        load_airframe(_write(tmp_path, text))
    with pytest.raises(AirframeError, match=r"'propellers' is an unknown table"):
        load_airframe(_write(tmp_path, X500.read_text() + "\n[propellers]\ncount = 4\n"))


def test_unreadable_files_give_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(AirframeError, match="not found"):
        load_airframe(tmp_path / "nope.toml")
    with pytest.raises(AirframeError, match="not valid TOML"):
        load_airframe(_write(tmp_path, "[mass\nmass_kg = 1"))


def test_constructing_or_replacing_validates() -> None:
    af = load_airframe(X500)
    with pytest.raises(AirframeError, match="'mass_kg'"):
        dataclasses.replace(af, mass_kg=float("nan"))
    with pytest.raises(AirframeError, match="thrust-to-weight"):
        dataclasses.replace(af, mass_kg=4.0)  # T/W 1.0: cannot fly
    # zero drag is a legal idealisation (used by the energy test)
    assert dataclasses.replace(af, linear_drag_body_n_per_mps=(0.0, 0.0, 0.0)).linear_drag_body_n_per_mps == (0, 0, 0)


_NUMERIC_FIELDS = [
    (t, k) for t, k in _fields_of(X500) if isinstance(tomllib.loads(X500.read_text())[t][k], (int, float))
]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    field=st.sampled_from(_NUMERIC_FIELDS),
    bad=st.sampled_from(['"x"', "nan", "-inf", "inf", "-1e9", "1e12", "[1, 2, 3]", "{a = 1}", "false"]),
)
def test_any_numeric_field_mutated_to_garbage_is_named(tmp_path: Path, field: tuple[str, str], bad: str) -> None:
    table, key = field
    path = _write(tmp_path, _replace_line(X500.read_text(), table, key, bad))
    with pytest.raises(AirframeError) as exc:
        load_airframe(path)
    msg = str(exc.value)
    assert str(path) in msg
    # garbage in a single field is reported against that field (range/type errors come first)
    assert f"'{table}.{key}'" in msg, msg
