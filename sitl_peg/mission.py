"""Mission files (TOML): schema, validation, overrides, and the random start positions of every set.

A mission declares the engagement volume around a home location, the vehicles (airframe, role, guidance),
the scoring rules (:class:`sitl_peg.game.ScoringRules`), rates, time limits, the start-position
distribution and the breach rule. :func:`load_mission` validates everything before anything starts; every
problem raises :class:`MissionError` naming the file, the field path (``vehicles[1].guidance.level_k``)
and the reason.

Schema (``*`` = required; the rest defaults as shown)::

    [mission]             name*, description = "", seed* (int >= 0)
    [home]                lat_deg*, lon_deg*, alt_m_amsl*
    [volume]              min_ned_m*, max_ned_m* (3 numbers each; the box must lie at or above home: max z <= 0)
    [scoring]             time_point_period_s*, capture_radius_m*, time_points_per_game*, set_win_lead = 2,
                          set_win_games = 3, sets_per_match = 5, sets_to_win_match = 3,
                          after_match_decided = "stop" | "play_out"
    [rates]               control_hz = 10, setpoint_hz = 50 (>= control_hz), telemetry_hz = 50 (requested from
                          the autopilot per stream, like PX4's SET_MESSAGE_INTERVAL),
                          setpoint_mode = "position_velocity_acceleration" | "acceleration" | "attitude",
                          compute_latency_s = "measured" | seconds (when a plan takes effect after its observation)
    [limits]              game_time_limit_s, match_time_limit_s (absent = no limit), takeoff_timeout_s = 30,
                          reposition_timeout_s = 30
    [initial_conditions]  margin_m = 1.0, min_separation_m = 1.0, min_pursuer_evader_distance_m = 0,
                          resample = "per_set" | "per_game", max_attempts = 10000
    [breach]              rule = "game_point_to_opponent" | "time_points_penalty" | "ignore",
                          penalty_time_points = 0, applies_to = "all" | "pursuers" | "evader",
                          tolerance_m = 0, rearm_margin_m = 0.1
    [[vehicles]]          name*, role* ("pursuer" | "evader"), airframe* (file name, see below)
    [vehicles.guidance]   kind*, then the guidance's own parameters (checked by the guidance factory)
    [[faults]]            vehicle*, kind*, at_s, duration_s, then the kind's parameters (:mod:`sitl_peg.faults`)
    [security]            signing = false (MAVLink 2 signing of every link, with a fresh key per run),
                          signing_key_file (a key file instead: 64 hex digits or a passphrase; relative to the mission)

Airframe paths are tried relative to the mission file's folder, then the repository's ``vehicle_models/``,
then the repository root. Exactly one evader, at least one pursuer, unique names.

Start positions (thesis 4.1: random at the start of every set, inside the PEG hall): uniform in the volume
shrunk by ``margin_m``, every pair at least ``min_separation_m`` apart and every pursuer at least
``min_pursuer_evader_distance_m`` from the evader, by rejection sampling. Seeded from ``(seed, set_index)``
(``resample = "per_set"``: every game of a set restarts from the set's positions) or
``(seed, set_index, game_index)`` (``"per_game"``). A mission only loads if every set of the match can be
placed within ``max_attempts``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from dataclasses import fields as dataclass_fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sitl_peg import settings as S
from sitl_peg.faults import FaultError, FaultSpec, parse_faults
from sitl_peg.game.match import Referee
from sitl_peg.game.scoring import ScoringRules
from sitl_peg.game.volume import EngagementVolume
from sitl_peg.settings import FileError, Settings, SettingsError, TableReader, read_toml_file, setting
from sitl_peg.vocabulary import Role

FloatArray = NDArray[np.float64]

REPO_ROOT = Path(__file__).resolve().parent.parent
VEHICLE_MODELS_DIR = REPO_ROOT / "vehicle_models"
MISSIONS_DIR = REPO_ROOT / "missions"

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")  # used in file names and log topics
_KEY_RE = re.compile(r"[A-Za-z0-9_-]+")


class MissionError(FileError):
    """A wrong mission: ``source`` (file), ``field`` (path such as ``vehicles[1].guidance.level_k``), ``reason``."""


# ----- the mission ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Home(Settings):
    """Geodetic origin of the local NED frame (the vehicles' home)."""

    lat_deg: float = setting(unit="deg", lo=-90.0, hi=90.0, doc="latitude")
    lon_deg: float = setting(unit="deg", lo=-180.0, hi=180.0, doc="longitude")
    alt_m_amsl: float = setting(unit="m", lo=-500.0, hi=9000.0, doc="altitude above mean sea level")


# The offboard setpoint types the orchestrator can stream (MAVSDK offboard.set_position_velocity_acceleration_ned,
# set_acceleration_ned, set_attitude); the first is the default.
SETPOINT_MODES: tuple[str, ...] = ("position_velocity_acceleration", "acceleration", "attitude")


@dataclass(frozen=True)
class Rates(Settings):
    """Sim-time rates of a run."""

    control_hz: float = setting(10.0, unit="Hz", lo=0.0, lo_open=True, hi=1000.0, doc="replanning rate of every guidance agent")
    setpoint_hz: float = setting(50.0, unit="Hz", lo=0.0, lo_open=True, hi=1000.0, doc="offboard setpoint stream")
    telemetry_hz: float = setting(50.0, unit="Hz", lo=0.0, lo_open=True, hi=1000.0,
                                  doc="position/velocity and attitude telemetry requested from each autopilot")  # fmt: skip
    setpoint_mode: str = setting(SETPOINT_MODES[0], choices=SETPOINT_MODES, doc="the offboard setpoint type flown")
    compute_latency_s: float | None = setting(None, unit="s", lo=0.0, hi=10.0,
        doc='sim time from a decision\'s observation until its plan may take effect (a target onboard computer); '
            '"measured" (absent): the solve time measured on this machine')  # fmt: skip

    def check(self, label: Callable[[str], str]) -> None:
        if self.setpoint_hz < self.control_hz:
            raise SettingsError(label("setpoint_hz"), f"{self.setpoint_hz} Hz must be >= control_hz ({self.control_hz} Hz)")


@dataclass(frozen=True)
class Limits(Settings):
    """Set-up time limits (sim seconds); the game and match limits are the scoring rules'."""

    takeoff_timeout_s: float = setting(30.0, unit="s", lo=0.0, lo_open=True, doc="takeoff must reach its altitude within this")
    reposition_timeout_s: float = setting(30.0, unit="s", lo=0.0, lo_open=True, doc="vehicles must reach their starts within this")


@dataclass(frozen=True)
class InitialConditions(Settings):
    """Random start positions: uniform in the volume shrunk by ``margin_m``, by rejection sampling."""

    margin_m: float = setting(1.0, unit="m", lo=0.0, doc="distance of every start from the walls")
    min_separation_m: float = setting(1.0, unit="m", lo=0.0, doc="between any two vehicles")
    min_pursuer_evader_distance_m: float = setting(0.0, unit="m", lo=0.0, doc="between every pursuer and the evader")
    resample: str = setting("per_set", choices=("per_set", "per_game"), doc="new starts every set, or every game")
    max_attempts: int = setting(10000, lo=1, doc="rejection-sampling attempts before the mission is refused")


@dataclass(frozen=True)
class Security(Settings):
    """Link security of a run (the orchestrator's signing relay in front of MAVSDK, signing vehicles)."""

    signing: bool = setting(False, doc="MAVLink 2 signing on every vehicle link (a fresh random key per run)")
    signing_key_file: str | None = setting(None, doc="key file (64 hex digits, or a passphrase) instead of a fresh key; "
                                           "relative to the mission file; implies signing")  # fmt: skip

    @property
    def enabled(self) -> bool:
        return self.signing or self.signing_key_file is not None


class FrozenParams(Mapping[str, Any]):
    """A read-only, hashable, picklable mapping (missions travel to worker processes and Dask workers).
    Nested tables are FrozenParams too and arrays are tuples."""

    __slots__ = ("_data",)

    def __init__(self, data: Mapping[str, Any] | None = None) -> None:
        self._data: dict[str, Any] = {k: _freeze(v) for k, v in (data or {}).items()}

    def __getitem__(self, key: str) -> Any:
        return self._data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __hash__(self) -> int:
        return hash(tuple(self._data.items()))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Mapping) and dict(self._data) == dict(other)

    def __repr__(self) -> str:
        return f"FrozenParams({self._data!r})"

    def __reduce__(self) -> tuple[Any, ...]:
        return (FrozenParams, (self._data,))


@dataclass(frozen=True)
class GuidanceSpec:
    """Which guidance law flies the vehicle and its parameters, as written (the factory validates them)."""

    kind: str
    params: Mapping[str, Any] = field(default_factory=FrozenParams)

    def params_dict(self) -> dict[str, Any]:
        """The parameters as plain (mutable) dicts and lists, as the TOML file had them: pass this to the factory."""
        return _thaw(self.params)


@dataclass(frozen=True)
class VehicleSpec:
    name: str
    role: Role
    airframe_file: str  # as written in the mission
    airframe_path: Path  # resolved
    guidance: GuidanceSpec
    airframe: Any = field(default=None, compare=False, repr=False)  # sitl_peg.airframe.Airframe


@dataclass(frozen=True)
class Mission:
    name: str
    description: str
    seed: int
    home: Home
    volume: EngagementVolume
    scoring: ScoringRules
    rates: Rates
    limits: Limits
    initial_conditions: InitialConditions
    vehicles: tuple[VehicleSpec, ...]
    faults: tuple[FaultSpec, ...] = ()
    security: Security = field(default_factory=Security)
    source: str = field(default="<mapping>", compare=False)
    base_dir: Path = field(default=MISSIONS_DIR, compare=False)
    source_text: str | None = field(default=None, compare=False, repr=False)  # the file as read

    @property
    def roles(self) -> dict[str, Role]:
        """Vehicle name -> role, in mission order."""
        return {v.name: v.role for v in self.vehicles}

    @property
    def evader(self) -> VehicleSpec:
        return next(v for v in self.vehicles if v.role is Role.EVADER)

    @property
    def pursuers(self) -> tuple[VehicleSpec, ...]:
        return tuple(v for v in self.vehicles if v.role is Role.PURSUER)

    def vehicle(self, name: str) -> VehicleSpec:
        for v in self.vehicles:
            if v.name == name:
                return v
        raise KeyError(f"no vehicle {name!r} in mission {self.name!r}; vehicles: {[v.name for v in self.vehicles]}")

    def make_referee(self) -> Referee:
        """A fresh :class:`~sitl_peg.game.match.Referee` for this mission's rules, volume and roles."""
        return Referee(self.scoring, self.volume, self.roles)

    def to_dict(self) -> dict[str, Any]:
        """The mission as a TOML-shaped dict with every default written out (absent = no limit)."""
        rates = S.write(self.rates)
        rates["compute_latency_s"] = "measured" if self.rates.compute_latency_s is None else self.rates.compute_latency_s
        rules = S.write(self.scoring)  # {"scoring": ..., "limits": ..., "breach": ...}
        d: dict[str, Any] = {
            "mission": {"name": self.name, "description": self.description, "seed": self.seed},
            "home": S.write(self.home),
            "volume": {
                "min_ned_m": [float(x) for x in self.volume.min_ned_m],
                "max_ned_m": [float(x) for x in self.volume.max_ned_m],
            },
            "scoring": rules["scoring"],
            "rates": rates,
            "limits": {**rules.get("limits", {}), **S.write(self.limits)},
            "initial_conditions": S.write(self.initial_conditions),
            "breach": rules["breach"],
            "vehicles": [
                {
                    "name": v.name,
                    "role": v.role.value,
                    "airframe": v.airframe_file,
                    "guidance": {"kind": v.guidance.kind, **_thaw(v.guidance.params)},
                }
                for v in self.vehicles
            ],
        }
        if self.faults:
            d["faults"] = [f.to_dict() for f in self.faults]
        if self.security.enabled:
            d["security"] = S.write(self.security)
        return d

    def signing_key_path(self) -> Path | None:
        """The mission's signing key file, resolved against the mission's folder (None: none given)."""
        f = self.security.signing_key_file
        if f is None:
            return None
        p = Path(f)
        return p if p.is_absolute() else self.base_dir / p

    def to_toml(self) -> str:
        """TOML text that loads back to an equal mission (for logs: a run is reproducible from it)."""
        header = f"# sitl-peg mission {self.name!r} (resolved from {self.source})\n"
        return header + dumps_toml(self.to_dict())

    def with_overrides(self, seed: int | None = None, values: Mapping[str, Any] | None = None) -> Mission:
        """A re-validated copy with ``seed`` and/or field paths replaced, e.g.
        ``{"scoring.time_points_per_game": 10, "vehicles[0].guidance.level_k": 2}``."""
        d = self.to_dict()
        changes: dict[str, Any] = dict(values or {})
        if seed is not None:
            changes["mission.seed"] = seed
        for path, value in changes.items():
            _set_path(d, path, value, self.source)
        return parse_mission(d, source=f"{self.source} (overridden: {', '.join(changes)})", base_dir=self.base_dir)


#: keys a mission file must give although the scoring rules have (the thesis's) defaults
REQUIRED_SCORING = ("scoring.time_point_period_s", "scoring.capture_radius_m", "scoring.time_points_per_game")
_SETTINGS_TABLES = ("home", "scoring", "rates", "limits", "initial_conditions", "breach")


def _thaw(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _thaw(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [_thaw(v) for v in value]
    return value


def _freeze(value: Any) -> Any:
    if isinstance(value, FrozenParams):
        return value
    if isinstance(value, Mapping):
        return FrozenParams(value)
    if isinstance(value, (list, tuple)):
        return tuple(_freeze(v) for v in value)
    return value


# ----- reading -----------------------------------------------------------------------------------------
class _Table(TableReader):
    """One mission table being read (errors are MissionError)."""

    error = MissionError

    def vec3(self, key: str) -> tuple[float, float, float]:
        v = self.raw(key)
        if not isinstance(v, list) or len(v) != 3:
            raise self.fail(key, f"must be a list of 3 numbers, got {v!r}")
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise self.fail(f"{key}[{i}]", f"must be a finite number, got {x!r}")
        return (float(v[0]), float(v[1]), float(v[2]))


def load_mission(path: str | Path, *, check_guidance: bool = True) -> Mission:
    """Read and validate a mission file. ``check_guidance`` also builds every vehicle's guidance through
    ``sitl_peg.guidance.build_guidance`` (when available) so that bad guidance parameters are reported here.

    A variant mission names its base with ``[mission] based_on = "file.toml"`` (relative to the variant's folder)
    and holds only its own ``[mission]`` keys (name, description, seed replace the base's) and an ``[overrides]``
    table of field paths, as :meth:`Mission.with_overrides` takes them (``"vehicles[1].airframe" = "..."``).
    Such a mission keeps no ``source_text``: logs store the whole resolved mission."""
    p = Path(path)
    data, base_dir, text = _read_mission_data(p, ())
    return parse_mission(data, source=str(p), base_dir=base_dir, check_guidance=check_guidance, source_text=text)


def _read_mission_data(p: Path, chain: tuple[Path, ...]) -> tuple[dict[str, Any], Path, str | None]:
    """(TOML data with every ``based_on`` resolved, the folder its paths are relative to, the file's text if it
    stands alone)."""
    source = str(p)
    data, text = read_toml_file(p, MissionError, "mission file")
    head = data.get("mission")
    based_on = head.get("based_on") if isinstance(head, dict) else None
    if based_on is None:
        return data, p.resolve().parent, text
    assert isinstance(head, dict)
    if not isinstance(based_on, str) or not based_on:
        raise MissionError(source, "mission.based_on", f"must be a mission file name, got {based_on!r}")
    extra = sorted(set(data) - {"mission", "overrides"})
    if extra:
        raise MissionError(source, extra[0], "a mission based_on another holds only [mission] and [overrides]")
    base_path = (p.resolve().parent / based_on).resolve()
    if base_path in chain or base_path == p.resolve():
        raise MissionError(source, "mission.based_on", f"{based_on!r} leads back to itself")
    try:
        base, base_dir, _ = _read_mission_data(base_path, (*chain, p.resolve()))
    except MissionError as exc:
        raise MissionError(source, "mission.based_on", f"{based_on!r}: {exc}") from None
    merged = dict(base)
    merged["mission"] = {**base.get("mission", {}), **{k: v for k, v in head.items() if k != "based_on"}}
    overrides = data.get("overrides", {})
    if not isinstance(overrides, dict):
        raise MissionError(source, "overrides", "must be a table of field paths")
    for field_path, value in overrides.items():
        if field_path.split(".")[0].split("[")[0] == "mission":
            raise MissionError(source, f"overrides.{field_path}", "set [mission] keys in the [mission] table")
        _set_path(merged, field_path, value, source)
    return merged, base_dir, None


def parse_mission(
    data: Mapping[str, Any],
    *,
    source: str = "<mapping>",
    base_dir: str | Path | None = None,
    check_guidance: bool = True,
    source_text: str | None = None,
) -> Mission:
    """Validate a TOML-shaped mapping (e.g. written by a test or a Monte Carlo campaign) into a Mission."""
    base = Path(base_dir) if base_dir is not None else MISSIONS_DIR
    top = _Table(data, "", source)

    m = top.table("mission")
    name = m.string("name")
    if not _NAME_RE.fullmatch(name):
        raise m.fail("name", f"must be letters, digits, '_', '-' or '.' (it names log files), got {name!r}")
    description = m.string("description", "")
    seed = m.integer("seed", lo=0)
    m.done()

    if "home" not in data:
        raise MissionError(source, "home", "is missing")
    home = _settings(Home, data["home"], "home", source)
    vt = top.table("volume")
    lo_ned, hi_ned = vt.vec3("min_ned_m"), vt.vec3("max_ned_m")
    vt.done()
    for axis, (a, b) in enumerate(zip(lo_ned, hi_ned, strict=True)):
        if b <= a:
            raise vt.fail("max_ned_m", f"axis {'NED'[axis]}: max {b} must exceed min {a}")
    if hi_ned[2] > 0.0:
        raise vt.fail("max_ned_m", f"z max {hi_ned[2]} is below home (NED z is down): the box must have max z <= 0")
    volume = EngagementVolume(lo_ned, hi_ned)

    for key in REQUIRED_SCORING:
        if not S._lookup(data, key)[0]:
            raise MissionError(source, key, "is missing")
    scoring, used_rules = _read(ScoringRules, data, "", source)
    rates = _settings(Rates, _measured_as_absent(data.get("rates", {})), "rates", source)
    limits = _settings(Limits, data.get("limits", {}), "limits", source, also_used={
        k.split(".", 1)[1] for k in used_rules if k.startswith("limits.")})  # fmt: skip
    for table in ("scoring", "breach"):
        _no_unknown(data.get(table, {}), {k.split(".", 1)[1] for k in used_rules if k.startswith(table + ".")}, table, source)
    for table in _SETTINGS_TABLES:
        top.seen.add(table)
    half_min_side = float(np.min(volume.size_m)) / 2.0
    if scoring.breach_rearm_margin_m >= half_min_side:
        raise MissionError(source, "breach.rearm_margin_m", f"{scoring.breach_rearm_margin_m} m leaves no room inside "
                           f"the volume (half its smallest side is {half_min_side} m)")  # fmt: skip

    ic = _settings(InitialConditions, data.get("initial_conditions", {}), "initial_conditions", source)
    if ic.margin_m >= half_min_side:
        raise MissionError(source, "initial_conditions.margin_m",
            f"{ic.margin_m} m leaves no room inside the volume (half its smallest side is {half_min_side} m)")  # fmt: skip
    inner_diag = float(np.linalg.norm(volume.size_m - 2.0 * ic.margin_m))
    for key in ("min_pursuer_evader_distance_m", "min_separation_m"):
        if getattr(ic, key) > inner_diag:
            raise MissionError(source, f"initial_conditions.{key}",
                f"{getattr(ic, key)} m exceeds the longest distance inside the start box ({inner_diag:.2f} m)")  # fmt: skip

    raw_vehicles = top.raw("vehicles")
    if not isinstance(raw_vehicles, list) or not raw_vehicles:
        raise MissionError(source, "vehicles", "must be a non-empty array of tables ([[vehicles]])")
    vehicles = tuple(_parse_vehicle(raw, i, source, base) for i, raw in enumerate(raw_vehicles))
    names = [v.name for v in vehicles]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise MissionError(source, f"vehicles[{i}].name", f"duplicate vehicle name {n!r}")
    evaders = [i for i, v in enumerate(vehicles) if v.role is Role.EVADER]
    if len(evaders) != 1:
        raise MissionError(source, "vehicles", f"needs exactly one evader, found {len(evaders)}")
    if len(evaders) == len(vehicles):
        raise MissionError(source, "vehicles", "needs at least one pursuer, found none")
    faults: tuple[FaultSpec, ...] = ()
    if "faults" in data:
        top.seen.add("faults")
        try:
            faults = parse_faults(data["faults"], names)
        except FaultError as exc:
            raise MissionError(source, exc.field, exc.reason) from None
    security = _settings(Security, data.get("security", {}), "security", source)
    top.seen.add("security")
    top.done()

    mission = Mission(
        name=name, description=description, seed=seed, home=home, volume=volume, scoring=scoring, rates=rates,
        limits=limits, initial_conditions=ic, vehicles=vehicles, faults=faults, security=security, source=source,
        base_dir=base, source_text=source_text,
    )
    key_path = mission.signing_key_path()
    if key_path is not None and not key_path.is_file():
        raise MissionError(source, "security.signing_key_file", f"file {str(key_path)!r} not found")
    # Every set of the match must be placeable at this seed (and the first games in "per_game" mode).
    games = 1 if ic.resample == "per_set" else scoring.set_win_games * 2 - 1
    for set_index in range(scoring.sets_per_match):
        for game_index in range(games):
            sample_initial_positions(mission, set_index, game_index)
    if check_guidance:
        _check_guidance(mission)
    return mission


def _read(cls: type[Any], data: Any, table: str, source: str) -> tuple[Any, set[str]]:
    """A settings class from ``data`` (the table ``table``, or the root); errors as MissionError."""
    if not isinstance(data, Mapping):
        raise MissionError(source, table, f"must be a table, got {type(data).__name__}")
    try:
        return S.read(cls, data, prefix=f"{table}." if table else "")
    except SettingsError as exc:
        raise MissionError(source, exc.field, exc.reason) from None


def _no_unknown(data: Any, used: set[str], table: str, source: str) -> None:
    if not isinstance(data, Mapping):
        raise MissionError(source, table, f"must be a table, got {type(data).__name__}")
    unknown = S.unknown_keys(data, used)
    if unknown:
        raise MissionError(source, f"{table}.{unknown[0]}", f"unknown key (known here: {', '.join(sorted(used)) or 'none'})")


def _settings(cls: type[Any], data: Any, table: str, source: str, also_used: set[str] = frozenset()) -> Any:  # type: ignore[assignment]
    """Read one settings table, refusing keys nobody knows."""
    obj, used = _read(cls, data, table, source)
    _no_unknown(data, used | set(also_used) | {S.file_key(f) for f in dataclass_fields(cls)}, table, source)
    return obj


def _measured_as_absent(rates: Any) -> Any:
    """``compute_latency_s = "measured"`` is the absent (measured) latency."""
    if isinstance(rates, Mapping) and rates.get("compute_latency_s") == "measured":
        return {k: v for k, v in rates.items() if k != "compute_latency_s"}
    return rates


def _parse_vehicle(raw: Any, i: int, source: str, base: Path) -> VehicleSpec:
    t = _Table(raw, f"vehicles[{i}]", source)
    name = t.string("name")
    if not _NAME_RE.fullmatch(name):
        raise t.fail("name", f"must be letters, digits, '_', '-' or '.' (it names log topics), got {name!r}")
    role = Role(t.string("role", choices=tuple(r.value for r in Role)))
    airframe_file = t.string("airframe")
    gt = t.table("guidance")
    kind = gt.string("kind")
    if not kind:
        raise gt.fail("kind", "must not be empty")
    params: dict[str, Any] = {}
    for key, value in gt.data.items():
        if key == "kind":
            continue
        gt.seen.add(key)
        _check_param(value, f"{gt.path}.{key}", source)
        params[key] = value
    gt.done()
    t.done()
    path = _resolve_airframe(airframe_file, base)
    if path is None:
        tried = ", ".join(str(p) for p in _airframe_candidates(airframe_file, base))
        raise MissionError(source, f"vehicles[{i}].airframe", f"file {airframe_file!r} not found (tried {tried})")
    airframe = _load_airframe(path, source, f"vehicles[{i}].airframe")
    return VehicleSpec(name, role, airframe_file, path, GuidanceSpec(kind, _freeze(params)), airframe)


def _check_param(value: Any, path: str, source: str) -> None:
    """Guidance parameters are TOML scalars, arrays of them or tables; no NaN/inf numbers."""
    if isinstance(value, float) and not math.isfinite(value):
        raise MissionError(source, path, f"must be finite, got {value!r}")
    if isinstance(value, list):
        for j, v in enumerate(value):
            _check_param(v, f"{path}[{j}]", source)
    elif isinstance(value, Mapping):
        for k, v in value.items():
            _check_param(v, f"{path}.{k}", source)
    elif not isinstance(value, (bool, int, float, str)):
        raise MissionError(source, path, f"unsupported value {value!r} ({type(value).__name__})")


def _airframe_candidates(name: str, base: Path) -> list[Path]:
    p = Path(name)
    if p.is_absolute():
        return [p]
    return [base / p, VEHICLE_MODELS_DIR / p, REPO_ROOT / p]


def _resolve_airframe(name: str, base: Path) -> Path | None:
    for candidate in _airframe_candidates(name, base):
        if candidate.is_file():
            return candidate.resolve()
    return None


def _load_airframe(path: Path, source: str, field_path: str) -> Any:
    from sitl_peg.airframe import AirframeError, load_airframe

    try:
        return load_airframe(path)
    except AirframeError as exc:
        raise MissionError(source, field_path, str(exc)) from None


def _check_guidance(mission: Mission) -> None:
    """Build each guidance once (cheap) so bad parameters fail at load time, naming the parameter."""
    try:
        from sitl_peg.guidance import build_guidance  # type: ignore[attr-defined]
    except ImportError:
        return  # guidance factory not available in this build: the orchestrator will build and report
    for i, v in enumerate(mission.vehicles):
        try:
            build_guidance(
                v.guidance.kind, v.role, v.guidance.params_dict(), v.airframe, mission.volume, name=v.name,
                opponent_airframes=[o.airframe for o in mission.vehicles if o.role is not v.role],
            )
        except (ValueError, TypeError, KeyError) as exc:
            msg = str(exc)
            if isinstance(exc, SettingsError):  # GuidanceConfigError: the key as the guidance table names it
                head, reason = exc.field, exc.reason
            else:
                head = msg.split(":", 1)[0].strip()
                reason = msg.split(":", 1)[1].strip() if ":" in msg else msg
            key = head.rsplit(".", 1)[-1]
            if key == "kind" or key in v.guidance.params:
                raise MissionError(mission.source, f"vehicles[{i}].guidance.{key}", reason) from None
            raise MissionError(mission.source, f"vehicles[{i}].guidance", msg) from None


# ----- start positions ---------------------------------------------------------------------------------
def sample_initial_positions(
    mission: Mission,
    set_index: int,
    game_index: int = 0,
    *,
    seed: int | None = None,
    rng: np.random.Generator | None = None,
) -> dict[str, FloatArray]:
    """Random start positions (NED m) for every vehicle, deterministic in ``(seed or mission.seed, set_index)``
    (and ``game_index`` when ``resample = "per_game"``). Passing ``rng`` uses that generator instead."""
    ic = mission.initial_conditions
    if isinstance(set_index, bool) or not isinstance(set_index, (int, np.integer)) or set_index < 0:
        raise ValueError(f"set_index: expected an integer >= 0, got {set_index!r}")
    if isinstance(game_index, bool) or not isinstance(game_index, (int, np.integer)) or game_index < 0:
        raise ValueError(f"game_index: expected an integer >= 0, got {game_index!r}")
    if rng is None:
        base = mission.seed if seed is None else seed
        if isinstance(base, bool) or not isinstance(base, (int, np.integer)) or base < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {base!r}")
        entropy = [int(base), int(set_index)] + ([int(game_index)] if ic.resample == "per_game" else [])
        rng = np.random.default_rng(np.random.SeedSequence(entropy))
    names = [v.name for v in mission.vehicles]
    n = len(names)
    lo = mission.volume.lower + ic.margin_m
    hi = mission.volume.upper - ic.margin_m
    is_pursuer = np.array([v.role is Role.PURSUER for v in mission.vehicles])
    is_evader = ~is_pursuer
    # pair (i, j) constraint: separation for every pair, the larger pursuer-evader distance for mixed pairs
    pair_min = np.full((n, n), ic.min_separation_m)
    mixed = np.outer(is_pursuer, is_evader) | np.outer(is_evader, is_pursuer)
    pair_min[mixed] = max(ic.min_separation_m, ic.min_pursuer_evader_distance_m)
    iu = np.triu_indices(n, k=1)
    need = pair_min[iu]
    batch = 256
    tried = 0
    while tried < ic.max_attempts:
        b = min(batch, ic.max_attempts - tried)
        pts = lo + (hi - lo) * rng.random((b, n, 3))
        diff = pts[:, :, None, :] - pts[:, None, :, :]
        dist = np.sqrt(np.einsum("bijk,bijk->bij", diff, diff))[:, iu[0], iu[1]]
        ok = np.all(dist >= need, axis=1)
        if np.any(ok):
            first = int(np.argmax(ok))
            return {name: pts[first, k].copy() for k, name in enumerate(names)}
        tried += b
    raise MissionError(
        mission.source,
        "initial_conditions",
        f"could not place {n} vehicles in {ic.max_attempts} attempts (set {set_index}): margin {ic.margin_m} m, "
        f"min separation {ic.min_separation_m} m, min pursuer-evader distance {ic.min_pursuer_evader_distance_m} m "
        "are too demanding for the volume (or raise max_attempts)",
    )


# ----- small TOML writer (tomllib only reads) ----------------------------------------------------------
def _toml_str(text: str) -> str:
    """A TOML basic string: backslash, quote and control characters escaped, everything else literal."""
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(key: str) -> str:
    return key if _KEY_RE.fullmatch(key) else _toml_str(key)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
        text = repr(value)
        return text if any(c in text for c in ".eE") else text + ".0"
    if isinstance(value, str):
        return _toml_str(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} {value!r} as TOML")


def dumps_toml(data: Mapping[str, Any]) -> str:
    """Serialise nested dicts / arrays of tables / scalars as TOML (enough for mission files)."""
    lines: list[str] = []

    def is_table_array(v: Any) -> bool:
        return isinstance(v, (list, tuple)) and bool(v) and all(isinstance(x, Mapping) for x in v)

    def emit(table: Mapping[str, Any], prefix: str) -> None:
        for k, v in table.items():
            if not isinstance(v, Mapping) and not is_table_array(v):
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in table.items():
            name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
            if isinstance(v, Mapping):
                lines.extend(["", f"[{name}]"])
                emit(v, name)
            elif is_table_array(v):
                for item in v:
                    lines.extend(["", f"[[{name}]]"])
                    emit(item, name)

    emit(data, "")
    return "\n".join(lines).lstrip("\n") + "\n"


_PATH_PART = re.compile(r"([A-Za-z0-9_-]+)(?:\[(\d+)\])?")


def _set_path(d: dict[str, Any], path: str, value: Any, source: str) -> None:
    """Set ``a.b[2].c`` in a nested dict/list structure (creating missing tables, never list items)."""
    parts = path.split(".")
    node: Any = d
    for depth, part in enumerate(parts):
        m = _PATH_PART.fullmatch(part)
        if not m:
            raise MissionError(source, path, f"override path part {part!r} is not 'key' or 'key[index]'")
        key, index = m.group(1), m.group(2)
        last = depth == len(parts) - 1
        if index is None:
            if last:
                node[key] = value
                return
            node = node.setdefault(key, {})
        else:
            seq = node.get(key)
            if not isinstance(seq, list) or int(index) >= len(seq):
                raise MissionError(source, path, f"override index {index} out of range for {key}")
            if last:
                seq[int(index)] = value
                return
            node = seq[int(index)]
        if not isinstance(node, dict):
            raise MissionError(source, path, f"override path goes through a non-table at {part!r}")

