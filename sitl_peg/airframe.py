"""Airframe parameters of a simulated quadrotor, loaded from ``vehicle_models/*.toml`` and validated.

One place for everything physical about a vehicle: mass properties, rotors, drag, the flight envelope
the autopilot and guidance respect, the battery, and the rotor geometry of PX4's quad X layout.

Rotor layout (PX4 ``quad_x``, FRD body frame, seen from above):

====  ===========  =====  ===========================================
 #    position     spin   yaw reaction torque on the body (FRD z)
====  ===========  =====  ===========================================
 1    front-right  CCW    +c w^2  (a CCW rotor pushes the body clockwise)
 2    rear-left    CCW    +c w^2
 3    front-left   CW     -c w^2
 4    rear-right   CW     -c w^2
====  ===========  =====  ===========================================

Motor model: a normalised motor command u in [0, 1] asks the ESC for rotor speed ``u * rotor_max_speed``;
thrust is ``k w^2`` and the drag torque ``c w^2`` (so thrust is quadratic in the command, as in PX4's
Gazebo/jMAVSim motor models).

The TOML file is grouped in tables (``[mass]``, ``[rotor]``, ...); each key carries its unit in its name.
Angles in the file are degrees (``_deg``) because people write them that way; the dataclass holds radians.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from sitl_peg.rotations import GRAVITY_MPS2

# Rotor geometry of PX4's quad X, in motor order 1..4: (sign of x forward, sign of y right, spin).
# spin = +1 for CCW seen from above (body yaw reaction +c w^2), -1 for CW.
ROTOR_LAYOUT_X: tuple[tuple[float, float, float], ...] = (
    (1.0, 1.0, 1.0),  # 1 front-right CCW
    (-1.0, -1.0, 1.0),  # 2 rear-left CCW
    (1.0, -1.0, -1.0),  # 3 front-left CW
    (-1.0, 1.0, -1.0),  # 4 rear-right CW
)

MIN_THRUST_TO_WEIGHT = 1.2


class AirframeError(ValueError):
    """An airframe file or value is wrong; the message names the file (if any) and the field."""


@dataclass(frozen=True)
class Airframe:
    """Physical and envelope parameters of one quadrotor (SI units, radians).

    Constructing one validates it (types, finiteness, ranges, physical sanity), so an ``Airframe`` in
    hand is always flyable; ``dataclasses.replace`` re-validates.
    """

    name: str
    mass_kg: float
    inertia_diag_kgm2: tuple[float, float, float]
    arm_length_m: float  # centre to rotor axis
    rotor_thrust_coeff_n_per_radps2: float  # k: thrust = k w^2
    rotor_torque_coeff_nm_per_radps2: float  # c: drag torque = c w^2
    rotor_max_speed_radps: float
    motor_time_constant_s: float  # first-order lag of rotor speed
    linear_drag_body_n_per_mps: tuple[float, float, float]  # (d_u, d_v, d_w) on FRD body velocity
    angular_drag_body_nm_per_radps: tuple[float, float, float]  # (d_p, d_q, d_r)
    max_tilt_rad: float
    max_horizontal_speed_mps: float
    max_climb_speed_mps: float
    max_descent_speed_mps: float
    max_horizontal_accel_mps2: float  # seeds MPC_ACC_HOR (flight modes' trajectory shaping)
    max_yaw_rate_radps: float
    min_specific_thrust_mps2: float  # guidance's u_min > 0 (keeps the rotors loaded)
    battery_cells: int
    battery_capacity_mah: float
    battery_cell_full_v: float
    battery_cell_empty_v: float
    battery_idle_current_a: float  # armed, rotors idle: avionics draw
    battery_hover_current_a: float  # total draw in hover
    ground_friction_coeff: float = 0.8  # Coulomb friction of the landing gear on the ground

    def __post_init__(self) -> None:
        _validate(self, source=None)

    # ---- derived quantities -------------------------------------------------------------------
    @property
    def weight_n(self) -> float:
        return self.mass_kg * GRAVITY_MPS2

    @property
    def max_rotor_thrust_n(self) -> float:
        return self.rotor_thrust_coeff_n_per_radps2 * self.rotor_max_speed_radps**2

    @property
    def max_total_thrust_n(self) -> float:
        return 4.0 * self.max_rotor_thrust_n

    @property
    def max_specific_thrust_mps2(self) -> float:
        """Largest thrust per unit mass, the guidance's u_max."""
        return self.max_total_thrust_n / self.mass_kg

    @property
    def thrust_to_weight(self) -> float:
        return self.max_total_thrust_n / self.weight_n

    @property
    def hover_thrust_normalised(self) -> float:
        """Collective thrust (fraction of maximum, linear in force) that balances gravity."""
        return self.weight_n / self.max_total_thrust_n

    @property
    def hover_motor_command(self) -> float:
        """Motor command that holds hover with all four rotors equal (thrust is quadratic in it)."""
        return math.sqrt(self.hover_thrust_normalised)

    @property
    def yaw_moment_arm_m(self) -> float:
        """c / k: yaw torque per newton of rotor thrust."""
        return self.rotor_torque_coeff_nm_per_radps2 / self.rotor_thrust_coeff_n_per_radps2

    @property
    def rotor_positions_frd_m(self) -> tuple[tuple[float, float, float], ...]:
        """Rotor hub positions in the body frame, PX4 motor order (see module docstring)."""
        a = self.arm_length_m / math.sqrt(2.0)
        return tuple((sx * a, sy * a, 0.0) for sx, sy, _ in ROTOR_LAYOUT_X)

    @property
    def rotor_spin_directions(self) -> tuple[float, float, float, float]:
        """+1 CCW (positive body yaw reaction), -1 CW, PX4 motor order."""
        return tuple(s for _, _, s in ROTOR_LAYOUT_X)  # type: ignore[return-value]

    @property
    def battery_full_v(self) -> float:
        return self.battery_cells * self.battery_cell_full_v

    @property
    def battery_empty_v(self) -> float:
        return self.battery_cells * self.battery_cell_empty_v


# ---- schema -----------------------------------------------------------------------------------
# (toml table, toml key, dataclass field, kind, min, max, min_inclusive)
# kind: "str", "float", "int", "vec3", "deg" (float degrees -> radians), "degps" (deg/s -> rad/s)
_SCHEMA: tuple[tuple[str, str, str, str, float, float, bool], ...] = (
    ("vehicle", "name", "name", "str", 0, 0, True),
    ("mass", "mass_kg", "mass_kg", "float", 0.05, 100.0, True),
    ("mass", "inertia_diag_kgm2", "inertia_diag_kgm2", "vec3", 1e-6, 10.0, True),
    ("rotor", "arm_length_m", "arm_length_m", "float", 0.02, 2.0, True),
    ("rotor", "thrust_coeff_n_per_radps2", "rotor_thrust_coeff_n_per_radps2", "float", 1e-9, 1e-2, True),
    ("rotor", "torque_coeff_nm_per_radps2", "rotor_torque_coeff_nm_per_radps2", "float", 1e-12, 1e-3, True),
    ("rotor", "max_speed_radps", "rotor_max_speed_radps", "float", 10.0, 10000.0, True),
    ("rotor", "motor_time_constant_s", "motor_time_constant_s", "float", 1e-3, 0.5, True),
    ("drag", "linear_body_n_per_mps", "linear_drag_body_n_per_mps", "vec3", 0.0, 100.0, True),
    ("drag", "angular_body_nm_per_radps", "angular_drag_body_nm_per_radps", "vec3", 0.0, 10.0, True),
    ("limits", "max_tilt_deg", "max_tilt_rad", "deg", 5.0, 80.0, True),
    ("limits", "max_horizontal_speed_mps", "max_horizontal_speed_mps", "float", 0.5, 100.0, True),
    ("limits", "max_climb_speed_mps", "max_climb_speed_mps", "float", 0.2, 50.0, True),
    ("limits", "max_descent_speed_mps", "max_descent_speed_mps", "float", 0.2, 50.0, True),
    ("limits", "max_horizontal_accel_mps2", "max_horizontal_accel_mps2", "float", 0.5, 50.0, True),
    ("limits", "max_yaw_rate_degps", "max_yaw_rate_radps", "degps", 5.0, 1800.0, True),
    ("limits", "min_specific_thrust_mps2", "min_specific_thrust_mps2", "float", 0.0, GRAVITY_MPS2, False),
    ("battery", "cells", "battery_cells", "int", 1, 14, True),
    ("battery", "capacity_mah", "battery_capacity_mah", "float", 10.0, 1e6, True),
    ("battery", "cell_full_v", "battery_cell_full_v", "float", 2.0, 5.0, True),
    ("battery", "cell_empty_v", "battery_cell_empty_v", "float", 2.0, 5.0, True),
    ("battery", "idle_current_a", "battery_idle_current_a", "float", 0.0, 500.0, True),
    ("battery", "hover_current_a", "battery_hover_current_a", "float", 0.01, 1000.0, True),
    ("ground", "friction_coeff", "ground_friction_coeff", "float", 0.0, 5.0, True),
)
_OPTIONAL_KEYS = {("ground", "friction_coeff")}
_TOML_NAME = {f: f"{t}.{k}" for t, k, f, *_ in _SCHEMA}


def _fail(source: str | None, field_name: str, problem: str) -> AirframeError:
    where = f"{source}: " if source else ""
    return AirframeError(f"{where}field '{field_name}' {problem}")


def _check_number(value: Any, source: str | None, fname: str, lo: float, hi: float, lo_incl: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(source, fname, f"must be a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise _fail(source, fname, f"must be finite, got {v}")
    if (v < lo if lo_incl else v <= lo) or v > hi:
        bracket = "[" if lo_incl else "("
        raise _fail(source, fname, f"= {v} is out of range {bracket}{lo}, {hi}]")
    return v


def _validate(af: Airframe, source: str | None) -> None:
    """Field-level then physical checks; raise AirframeError naming the offending field."""
    for _, _, fname, kind, lo, hi, lo_incl in _SCHEMA:
        label = _TOML_NAME[fname] if source else fname
        value = getattr(af, fname)
        if kind == "str":
            if not isinstance(value, str) or not value.strip():
                raise _fail(source, label, f"must be a non-empty string, got {value!r}")
        elif kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise _fail(source, label, f"must be an integer, got {type(value).__name__} {value!r}")
            if not lo <= value <= hi:
                raise _fail(source, label, f"= {value} is out of range [{int(lo)}, {int(hi)}]")
        elif kind == "vec3":
            if not isinstance(value, tuple) or len(value) != 3:
                raise _fail(source, label, f"must be a list of 3 numbers, got {value!r}")
            for v in value:
                _check_number(v, source, label, lo, hi, lo_incl)
        else:
            lo_v, hi_v = (math.radians(lo), math.radians(hi)) if kind in ("deg", "degps") else (lo, hi)
            _check_number(value, source, label, lo_v, hi_v, lo_incl)

    def name(f: str) -> str:
        return _TOML_NAME[f] if source else f

    ixx, iyy, izz = af.inertia_diag_kgm2
    if ixx + iyy < izz or iyy + izz < ixx or izz + ixx < iyy:
        raise _fail(source, name("inertia_diag_kgm2"), "violates the triangle inequality of principal inertias")
    tw = af.thrust_to_weight
    if tw <= MIN_THRUST_TO_WEIGHT:
        raise _fail(
            source,
            name("rotor_max_speed_radps"),
            f"gives thrust-to-weight {tw:.2f} (4 k w_max^2 / m g); must exceed {MIN_THRUST_TO_WEIGHT}",
        )
    if tw * math.cos(af.max_tilt_rad) <= 1.0:
        raise _fail(
            source,
            name("max_tilt_rad"),
            f"is too large: at full tilt the vehicle cannot hold altitude (T/W cos(tilt) = "
            f"{tw * math.cos(af.max_tilt_rad):.2f} <= 1)",
        )
    if af.min_specific_thrust_mps2 >= 0.9 * GRAVITY_MPS2:
        raise _fail(source, name("min_specific_thrust_mps2"), "must be well below g (the vehicle must be able to descend)")
    if af.yaw_moment_arm_m >= af.arm_length_m:
        raise _fail(
            source,
            name("rotor_torque_coeff_nm_per_radps2"),
            "is implausible: c/k (rotor drag torque per newton of thrust) must be far below the arm length",
        )
    if af.battery_cell_empty_v >= af.battery_cell_full_v:
        raise _fail(source, name("battery_cell_empty_v"), "must be below the full-cell voltage")
    if af.battery_idle_current_a >= af.battery_hover_current_a:
        raise _fail(source, name("battery_idle_current_a"), "must be below the hover current")


def load_airframe(path: str | Path) -> Airframe:
    """Read and validate an airframe TOML file; any problem raises AirframeError naming file and field."""
    p = Path(path)
    source = str(p)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise AirframeError(f"{source}: airframe file not found") from None
    except OSError as exc:
        raise AirframeError(f"{source}: cannot read airframe file ({exc})") from None
    return parse_airframe(raw, source)


def parse_airframe(toml_bytes: bytes, source: str) -> Airframe:
    """Validate airframe TOML given as bytes (e.g. the copy attached to a flight log); ``source`` names it in
    every AirframeError."""
    try:
        data = tomllib.loads(toml_bytes.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise AirframeError(f"{source}: not valid TOML ({exc})") from None

    known_tables: dict[str, set[str]] = {}
    for table, key, *_ in _SCHEMA:
        known_tables.setdefault(table, set()).add(key)
    for table, content in data.items():
        if table not in known_tables:
            raise _fail(source, table, f"is an unknown table (expected one of {sorted(known_tables)})")
        if not isinstance(content, dict):
            raise _fail(source, table, "must be a table ([" + table + "])")
        for key in content:
            if key not in known_tables[table]:
                raise _fail(source, f"{table}.{key}", "is an unknown field")

    kwargs: dict[str, Any] = {}
    for table, key, fname, kind, lo, hi, lo_incl in _SCHEMA:
        label = f"{table}.{key}"
        if table not in data or key not in data[table]:
            if (table, key) in _OPTIONAL_KEYS:
                continue
            raise _fail(source, label, "is missing")
        raw = data[table][key]
        if kind == "vec3":
            if not isinstance(raw, list) or len(raw) != 3:
                raise _fail(source, label, f"must be a list of 3 numbers, got {raw!r}")
            kwargs[fname] = tuple(_check_number(v, source, label, lo, hi, lo_incl) for v in raw)
        elif kind in ("deg", "degps"):
            kwargs[fname] = math.radians(_check_number(raw, source, label, lo, hi, lo_incl))
        elif kind == "float":
            kwargs[fname] = _check_number(raw, source, label, lo, hi, lo_incl)
        else:
            kwargs[fname] = raw  # str / int: type-checked by validation below
    # Build without __post_init__ so that validation reports the TOML names (table.key) of the fields.
    af = object.__new__(Airframe)
    for f in fields(Airframe):
        object.__setattr__(af, f.name, kwargs.get(f.name, f.default))
    _validate(af, source=source)
    return af
