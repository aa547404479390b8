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
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

from sitl_peg.rotations import GRAVITY_MPS2
from sitl_peg.settings import Settings, SettingsError, file_key, setting
from sitl_peg.settings import read as read_settings

# Rotor geometry of PX4's quad X, in motor order 1..4: (sign of x forward, sign of y right, spin).
# spin = +1 for CCW seen from above (body yaw reaction +c w^2), -1 for CW.
ROTOR_LAYOUT_X: tuple[tuple[float, float, float], ...] = (
    (1.0, 1.0, 1.0),  # 1 front-right CCW
    (-1.0, -1.0, 1.0),  # 2 rear-left CCW
    (1.0, -1.0, -1.0),  # 3 front-left CW
    (-1.0, 1.0, -1.0),  # 4 rear-right CW
)

MIN_THRUST_TO_WEIGHT = 1.2


class AirframeError(SettingsError):
    """An airframe file or value is wrong; the message names the file (if any) and the field."""

    def __init__(self, field: str, reason: str = "", source: str | None = None) -> None:
        SettingsError.__init__(self, field, reason)
        self.source = source
        where = f"{source}: " if source else ""
        self.args = (f"{where}field '{field}' {reason}" if field else f"{where}{reason}",)

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass(frozen=True)
class Airframe(Settings):
    """Physical and envelope parameters of one quadrotor (SI units, radians).

    Constructing one validates it (types, finiteness, ranges, physical sanity), so an ``Airframe`` in
    hand is always flyable; ``dataclasses.replace`` re-validates. File keys are the airframe TOML's
    (``[mass] mass_kg``, ...); ranges are in the file's units.
    """

    error = AirframeError

    name: str = setting(key="vehicle.name", nonempty=True, doc="airframe name")
    mass_kg: float = setting(key="mass.mass_kg", unit="kg", lo=0.05, hi=100.0, doc="take-off mass")
    inertia_diag_kgm2: tuple[float, float, float] = setting(key="mass.inertia_diag_kgm2", unit="kg m^2", lo=1e-6, hi=10.0,
                                                            doc="Ixx, Iyy, Izz about the FRD body axes")  # fmt: skip
    arm_length_m: float = setting(key="rotor.arm_length_m", unit="m", lo=0.02, hi=2.0, doc="centre to rotor axis")
    rotor_thrust_coeff_n_per_radps2: float = setting(key="rotor.thrust_coeff_n_per_radps2", unit="N/(rad/s)^2",
                                                     lo=1e-9, hi=1e-2, doc="k: thrust = k w^2")  # fmt: skip
    rotor_torque_coeff_nm_per_radps2: float = setting(key="rotor.torque_coeff_nm_per_radps2", unit="N m/(rad/s)^2",
                                                      lo=1e-12, hi=1e-3, doc="c: drag torque = c w^2")  # fmt: skip
    rotor_max_speed_radps: float = setting(key="rotor.max_speed_radps", unit="rad/s", lo=10.0, hi=10000.0,
                                           doc="rotor speed at motor command 1")  # fmt: skip
    motor_time_constant_s: float = setting(key="rotor.motor_time_constant_s", unit="s", lo=1e-3, hi=0.5,
                                           doc="first-order lag of rotor speed")  # fmt: skip
    linear_drag_body_n_per_mps: tuple[float, float, float] = setting(key="drag.linear_body_n_per_mps", unit="N/(m/s)",
        lo=0.0, hi=100.0, doc="(d_u, d_v, d_w) on the FRD body velocity")  # fmt: skip
    angular_drag_body_nm_per_radps: tuple[float, float, float] = setting(key="drag.angular_body_nm_per_radps",
        unit="N m/(rad/s)", lo=0.0, hi=10.0, doc="(d_p, d_q, d_r)")  # fmt: skip
    max_tilt_rad: float = setting(key="limits.max_tilt_deg", unit="rad", file_unit="deg", lo=5.0, hi=80.0,
                                  doc="MPC_TILTMAX_AIR")  # fmt: skip
    max_horizontal_speed_mps: float = setting(key="limits.max_horizontal_speed_mps", unit="m/s", lo=0.5, hi=100.0,
                                              doc="MPC_XY_VEL_MAX")  # fmt: skip
    max_climb_speed_mps: float = setting(key="limits.max_climb_speed_mps", unit="m/s", lo=0.2, hi=50.0, doc="MPC_Z_VEL_MAX_UP")
    max_descent_speed_mps: float = setting(key="limits.max_descent_speed_mps", unit="m/s", lo=0.2, hi=50.0, doc="MPC_Z_VEL_MAX_DN")
    max_horizontal_accel_mps2: float = setting(key="limits.max_horizontal_accel_mps2", unit="m/s^2", lo=0.5, hi=50.0,
                                               doc="MPC_ACC_HOR: the flight modes' trajectory shaping")  # fmt: skip
    max_yaw_rate_radps: float = setting(key="limits.max_yaw_rate_degps", unit="rad/s", file_unit="deg/s", lo=5.0,
                                        hi=1800.0, doc="MC_YAWRATE_MAX")  # fmt: skip
    min_specific_thrust_mps2: float = setting(key="limits.min_specific_thrust_mps2", unit="m/s^2", lo=0.0, lo_open=True,
                                              hi=GRAVITY_MPS2, doc="guidance's u_min > 0 (keeps the rotors loaded)")  # fmt: skip
    battery_cells: int = setting(key="battery.cells", lo=1, hi=14, doc="series cells")
    battery_capacity_mah: float = setting(key="battery.capacity_mah", unit="mAh", lo=10.0, hi=1e6, doc="capacity")
    battery_cell_full_v: float = setting(key="battery.cell_full_v", unit="V", lo=2.0, hi=5.0, doc="full cell voltage")
    battery_cell_empty_v: float = setting(key="battery.cell_empty_v", unit="V", lo=2.0, hi=5.0, doc="empty cell voltage")
    battery_idle_current_a: float = setting(key="battery.idle_current_a", unit="A", lo=0.0, hi=500.0,
                                            doc="armed, rotors idle: avionics draw")  # fmt: skip
    battery_hover_current_a: float = setting(key="battery.hover_current_a", unit="A", lo=0.01, hi=1000.0,
                                             doc="total draw in hover")  # fmt: skip
    ground_friction_coeff: float = setting(0.8, key="ground.friction_coeff", lo=0.0, hi=5.0,
                                           doc="Coulomb friction of the landing gear on the ground")  # fmt: skip

    def check(self, label: Callable[[str], str]) -> None:
        """The physical checks (after every field is in range)."""
        ixx, iyy, izz = self.inertia_diag_kgm2
        if ixx + iyy < izz or iyy + izz < ixx or izz + ixx < iyy:
            raise SettingsError(label("inertia_diag_kgm2"), "violates the triangle inequality of principal inertias")
        tw = self.thrust_to_weight
        if tw <= MIN_THRUST_TO_WEIGHT:
            raise SettingsError(label("rotor_max_speed_radps"),
                f"gives thrust-to-weight {tw:.2f} (4 k w_max^2 / m g); must exceed {MIN_THRUST_TO_WEIGHT}")  # fmt: skip
        if tw * math.cos(self.max_tilt_rad) <= 1.0:
            raise SettingsError(label("max_tilt_rad"),
                f"is too large: at full tilt the vehicle cannot hold altitude (T/W cos(tilt) = "
                f"{tw * math.cos(self.max_tilt_rad):.2f} <= 1)")  # fmt: skip
        if self.min_specific_thrust_mps2 >= 0.9 * GRAVITY_MPS2:
            raise SettingsError(label("min_specific_thrust_mps2"), "must be well below g (the vehicle must be able to descend)")
        if self.yaw_moment_arm_m >= self.arm_length_m:
            raise SettingsError(label("rotor_torque_coeff_nm_per_radps2"),
                "is implausible: c/k (rotor drag torque per newton of thrust) must be far below the arm length")  # fmt: skip
        if self.battery_cell_empty_v >= self.battery_cell_full_v:
            raise SettingsError(label("battery_cell_empty_v"), "must be below the full-cell voltage")
        if self.battery_idle_current_a >= self.battery_hover_current_a:
            raise SettingsError(label("battery_idle_current_a"), "must be below the hover current")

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


# ---- files --------------------------------------------------------------------------------------
def _tables() -> dict[str, set[str]]:
    known: dict[str, set[str]] = {}
    for f in fields(Airframe):
        table, key = file_key(f).split(".")
        known.setdefault(table, set()).add(key)
    return known


def parse_airframe(toml_bytes: bytes, source: str) -> Airframe:
    """Validate airframe TOML given as bytes (e.g. the copy attached to a flight log); ``source`` names it in
    every AirframeError."""
    try:
        data = tomllib.loads(toml_bytes.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise AirframeError("", f"not valid TOML ({exc})", source) from None
    known = _tables()
    for table, content in data.items():
        if table not in known:
            raise AirframeError(table, f"is an unknown table (expected one of {sorted(known)})", source)
        if not isinstance(content, dict):
            raise AirframeError(table, "must be a table ([" + table + "])", source)
        for key in content:
            if key not in known[table]:
                raise AirframeError(f"{table}.{key}", "is an unknown field", source)
    try:
        af, _ = read_settings(Airframe, data)
    except SettingsError as exc:
        raise AirframeError(exc.field, exc.reason, source) from None
    return af


def load_airframe(path: str | Path) -> Airframe:
    """Read and validate an airframe TOML file; any problem raises AirframeError naming file and field."""
    p = Path(path)
    source = str(p)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise AirframeError("", "airframe file not found", source) from None
    except OSError as exc:
        raise AirframeError("", f"cannot read airframe file ({exc})", source) from None
    return parse_airframe(raw, source)
