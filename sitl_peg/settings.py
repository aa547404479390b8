"""Declarative settings: each setting is one dataclass field that carries its default, unit, range, choices, the
key it has in a TOML file and its documentation; one validator checks them, one reader builds them from TOML
tables, one writer writes them back.

    @dataclass(frozen=True)
    class Rates(Settings):
        control_hz: float = setting(10.0, unit="Hz", lo=0.0, lo_open=True, hi=1000.0, doc="replanning rate")

``Settings.__post_init__`` validates every field (type, finiteness, range, choices) and then calls the class's
``check()`` for rules between fields; every problem raises :class:`SettingsError` naming the field (by its file key
when the object was read from a file) and the reason. Types understood: ``float``, ``int``, ``bool``, ``str``,
``tuple[float, ...]`` of fixed length, enums (their values in files), and ``X | None`` (None: the key is absent).
A field whose file holds degrees (``file_unit="deg"`` or ``"deg/s"``) keeps radians in the object; ranges are
written in the file's unit, as a user writes them.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import tomllib
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, dataclass, fields
from pathlib import Path
from typing import Any, ClassVar, TypeVar

_T = TypeVar("_T", bound="Settings")

_FILE_UNITS: dict[str, float] = {"deg": math.pi / 180.0, "deg/s": math.pi / 180.0}


class SettingsError(ValueError):
    """A setting is missing, unknown, of the wrong type or out of range: ``field`` (a key path) and ``reason``."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}" if field else reason)
        self.field = field
        self.reason = reason


@dataclass(frozen=True)
class Spec:
    """What a field declares about itself (see :func:`setting`)."""

    doc: str
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[Any, ...] | None = None
    key: str | None = None  # key path in a file ("mass.mass_kg"); None: the field's own name
    file_unit: str | None = None  # "deg" | "deg/s": the file holds degrees, the object radians
    nonempty: bool = False  # strings and tuples may not be empty


def setting(
    default: Any = MISSING,
    *,
    doc: str,
    unit: str = "",
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    choices: tuple[Any, ...] | None = None,
    key: str | None = None,
    file_unit: str | None = None,
    nonempty: bool = False,
    compare: bool = True,
) -> Any:
    """A dataclass field with its :class:`Spec` (no default: the setting is required)."""
    if file_unit is not None and file_unit not in _FILE_UNITS:
        raise ValueError(f"file_unit must be one of {sorted(_FILE_UNITS)}, got {file_unit!r}")
    spec = Spec(doc, unit, lo, hi, lo_open, hi_open, choices, key, file_unit, nonempty)
    return dataclasses.field(default=default, metadata={"setting": spec}, compare=compare)


def spec_of(f: dataclasses.Field[Any]) -> Spec | None:
    return f.metadata.get("setting")


def file_key(f: dataclasses.Field[Any]) -> str:
    spec = spec_of(f)
    return spec.key if spec is not None and spec.key else f.name


# ----------------------------------------------------------------------------------------------- types
_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    h = _HINTS.get(cls)
    if h is None:
        h = _HINTS[cls] = typing.get_type_hints(cls)
    return h


def _optional(tp: Any) -> tuple[Any, bool]:
    """(the type without None, whether None is allowed)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        none_ok = len(args) < len(typing.get_args(tp))
        return (args[0] if len(args) == 1 else typing.Union[tuple(args)]), none_ok  # noqa: UP007
    return tp, False


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _coerce(tp: Any, value: Any, label: str, spec: Spec | None) -> Any:
    """``value`` as type ``tp`` (int -> float, str -> enum, list -> tuple) or SettingsError."""
    tp, none_ok = _optional(tp)
    if value is None:
        if none_ok:
            return None
        raise SettingsError(label, "is missing")
    origin = typing.get_origin(tp)
    if tp is float:
        if not _number(value):
            raise SettingsError(label, f"must be a number, got {value!r}")
        if not math.isfinite(value):
            raise SettingsError(label, f"must be finite, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SettingsError(label, f"must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise SettingsError(label, f"must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise SettingsError(label, f"must be a string, got {value!r}")
        if spec is not None and spec.nonempty and not value.strip():
            raise SettingsError(label, "must be a non-empty string")
        return value
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value.value if isinstance(value, enum.Enum) else value)
        except ValueError:
            allowed = ", ".join(repr(m.value) for m in tp)
            raise SettingsError(label, f"must be one of {allowed}, got {value!r}") from None
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise SettingsError(label, f"must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            item_types = [args[0]] * len(value)
        else:
            item_types = list(args)
            if len(value) != len(args):
                what = "numbers" if all(a is float for a in args) else "values"
                raise SettingsError(label, f"must be a list of {len(args)} {what}, got {value!r}")
        return tuple(_coerce(t, v, label, None) for t, v in zip(item_types, value, strict=True))
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise SettingsError(label, f"must be one of {', '.join(map(repr, typing.get_args(tp)))}, got {value!r}")
        return value
    return value  # any other declared type: the class's check() validates it


def _to_file_unit(spec: Spec | None, value: float) -> float:
    if spec is not None and spec.file_unit:
        return value / _FILE_UNITS[spec.file_unit]
    return value


def _check_range(spec: Spec, value: Any, label: str) -> None:
    numbers = value if isinstance(value, tuple) else (value,)
    for v in numbers:
        if not _number(v):
            continue
        x = _to_file_unit(spec, float(v))
        unit = f" {spec.file_unit or spec.unit}".rstrip()
        low = spec.lo is not None and (x < spec.lo or (spec.lo_open and x == spec.lo))
        high = spec.hi is not None and (x > spec.hi or (spec.hi_open and x == spec.hi))
        if low or high:
            bounds = []
            if spec.lo is not None:
                bounds.append(f"{'>' if spec.lo_open else '>='} {spec.lo:g}")
            if spec.hi is not None:
                bounds.append(f"{'<' if spec.hi_open else '<='} {spec.hi:g}")
            raise SettingsError(label, f"must be {' and '.join(bounds)}{unit}, got {_fmt(x)} (out of range)")
    if spec.choices is not None and value not in spec.choices:
        raise SettingsError(label, f"must be one of {', '.join(map(repr, spec.choices))}, got {value!r}")
    if spec.nonempty and isinstance(value, tuple) and not value:
        raise SettingsError(label, "must not be empty")


def _fmt(x: float) -> str:
    return f"{x:g}" if abs(x - round(x)) > 1e-9 or abs(x) >= 1e15 else str(int(round(x)))


# ----------------------------------------------------------------------------------------------- the base
class Settings:
    """Base of declarative settings dataclasses: validation on construction, ``check()`` for cross-field rules."""

    #: the SettingsError subclass this kind of settings raises (a layer's own error type)
    error: ClassVar[type[SettingsError]] = SettingsError

    def __post_init__(self) -> None:
        validate(self)

    def check(self, label: Callable[[str], str]) -> None:
        """Rules between fields; raise SettingsError(label(field_name), reason). ``label`` names a field the way
        the user wrote it."""

    def replace(self: _T, **changes: Any) -> _T:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


def validate(obj: Settings, label: Callable[[dataclasses.Field[Any]], str] | None = None) -> None:
    """Check (and normalise in place: int -> float, str -> enum, list -> tuple) every setting of ``obj``."""
    cls = type(obj)
    hints = _hints(cls)
    name_of = label or (lambda f: f.name)
    by_name = {f.name: f for f in fields(cls)}  # type: ignore[arg-type]
    try:
        for f in by_name.values():
            spec = spec_of(f)
            lab = name_of(f)
            value = _coerce(hints[f.name], getattr(obj, f.name), lab, spec)
            if spec is not None and value is not None:
                _check_range(spec, value, lab)
            object.__setattr__(obj, f.name, value)
        obj.check(lambda name: name_of(by_name[name]))
    except SettingsError as exc:
        if type(exc) is SettingsError and cls.error is not SettingsError:
            raise cls.error(exc.field, exc.reason) from None
        raise


# ----------------------------------------------------------------------------------------------- files
def _lookup(data: Mapping[str, Any], path: str) -> tuple[bool, Any]:
    node: Any = data
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False, None
        node = node[part]
    return True, node


def read(cls: type[_T], data: Mapping[str, Any], prefix: str = "", base: _T | None = None) -> tuple[_T, set[str]]:
    """Build ``cls`` from a TOML mapping (keys per :func:`file_key`, relative to ``data``); errors (``cls.error``)
    name the key as ``prefix + key``. A key that is absent takes the field's value in ``base`` when one is given,
    else the field's default. Returns the object and the key paths it used (for the caller's unknown-key check)."""
    try:
        return _read(cls, data, prefix, base)
    except SettingsError as exc:
        if type(exc) is SettingsError and cls.error is not SettingsError:
            raise cls.error(exc.field, exc.reason) from None
        raise


def _read(cls: type[_T], data: Mapping[str, Any], prefix: str, base: _T | None) -> tuple[_T, set[str]]:
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    used: set[str] = set()
    for f in fields(cls):  # type: ignore[arg-type]
        spec = spec_of(f)
        if spec is None:
            continue
        key = file_key(f)
        found, raw = _lookup(data, key)
        label = prefix + key
        if not found:
            if base is not None:
                kwargs[f.name] = getattr(base, f.name)
                continue
            if f.default is MISSING and f.default_factory is MISSING:
                if _optional(hints[f.name])[1]:
                    kwargs[f.name] = None
                    continue
                raise SettingsError(label, "is missing")
            continue
        used.add(key)
        if isinstance(raw, Mapping):
            raise SettingsError(label, f"must be a value, not a table ({raw!r})")
        value = raw
        if spec.file_unit and value is not None:
            conv = _FILE_UNITS[spec.file_unit]
            if _number(value):
                value = float(value) * conv
            elif isinstance(value, list) and all(_number(v) for v in value):
                value = [float(v) * conv for v in value]
        kwargs[f.name] = value
    obj = object.__new__(cls)
    for f in fields(cls):  # type: ignore[arg-type]
        if f.name in kwargs:
            v = kwargs[f.name]
        elif f.default is not MISSING:
            v = f.default
        elif f.default_factory is not MISSING:
            v = f.default_factory()
        else:
            v = None
        object.__setattr__(obj, f.name, v)
    validate(obj, label=lambda f: prefix + file_key(f))
    return obj, used


def unknown_keys(data: Mapping[str, Any], used: set[str], tables: set[str] | None = None) -> list[str]:
    """Key paths in ``data`` (recursing into the ``tables`` given, or every sub-table) that nobody used."""
    out = []
    for k, v in data.items():
        if isinstance(v, Mapping) and (tables is None or k in tables):
            sub = {u.split(".", 1)[1] for u in used if u.startswith(k + ".")}
            out += [f"{k}.{x}" for x in unknown_keys(v, sub, None)]
        elif k not in used:
            out.append(k)
    return out


def write(obj: Settings, skip_none: bool = True) -> dict[str, Any]:
    """The settings of ``obj`` as a nested TOML mapping (file keys, file units, enums as their values)."""
    out: dict[str, Any] = {}
    for f in fields(obj):  # type: ignore[arg-type]
        spec = spec_of(f)
        if spec is None:
            continue
        v = getattr(obj, f.name)
        if v is None and skip_none:
            continue
        if isinstance(v, enum.Enum):
            v = v.value
        if spec.file_unit and v is not None:
            v = [_to_file_unit(spec, x) for x in v] if isinstance(v, tuple) else _to_file_unit(spec, v)
        elif isinstance(v, tuple):
            v = list(v)
        node = out
        *tables, last = file_key(f).split(".")
        for t in tables:
            node = node.setdefault(t, {})
        node[last] = v
    return out


def describe(cls: type[Settings]) -> list[dict[str, Any]]:
    """One row per setting: key, type, default, unit, range, choices, doc (for documentation tables)."""
    rows = []
    hints = _hints(cls)
    for f in fields(cls):  # type: ignore[arg-type]
        spec = spec_of(f)
        if spec is None:
            continue
        lo = "" if spec.lo is None else ("(" if spec.lo_open else "[") + f"{spec.lo:g}"
        hi = "" if spec.hi is None else f"{spec.hi:g}" + (")" if spec.hi_open else "]")
        default = "required" if f.default is MISSING and f.default_factory is MISSING else f.default
        if isinstance(default, enum.Enum):
            default = default.value
        if spec.file_unit and _number(default):
            default = _to_file_unit(spec, float(default))
        rows.append({
            "key": file_key(f), "type": getattr(hints[f.name], "__name__", str(hints[f.name])), "default": default,
            "unit": spec.file_unit or spec.unit, "range": f"{lo}, {hi}" if (lo or hi) else "",
            "choices": ", ".join(repr(c) for c in spec.choices) if spec.choices is not None else "", "doc": spec.doc,
        })  # fmt: skip
    return rows


# ----------------------------------------------------------------------------------------------- structure
REQUIRED: Any = object()  # the default of a key that must be given


class FileError(ValueError):
    """A wrong file: ``source`` (the file), ``field`` (a key path such as ``vehicles[1].guidance.level_k``),
    ``reason``. Each kind of file has its own subclass (missions, campaigns)."""

    def __init__(self, source: str, field: str, reason: str) -> None:
        super().__init__(f"{source}: {field}: {reason}" if field else f"{source}: {reason}")
        self.source = source
        self.field = field
        self.reason = reason


def read_toml_file(path: str | Path, error: type[FileError], what: str) -> tuple[dict[str, Any], str]:
    """(data, text) of a TOML file, or ``error`` naming the file: missing, unreadable or not TOML (``what``: the
    kind of file, e.g. "mission file")."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(source, "", f"{what} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(source, "", f"cannot read {what} ({exc})") from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise error(source, "", f"not valid TOML ({exc})") from None


class TableReader:
    """One TOML table of a structured file (the parts that are not flat settings: names, lists of tables): typed
    getters that name the key path, and a check for keys nobody read. ``error`` is the file kind's FileError."""

    error: ClassVar[type[FileError]] = FileError

    def __init__(self, data: Any, path: str, source: str) -> None:
        if not isinstance(data, Mapping):
            raise self.error(source, path, f"must be a table, got {type(data).__name__}")
        self.data, self.path, self.source = data, path, source
        self.seen: set[str] = set()

    def key_path(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def fail(self, key: str, reason: str) -> FileError:
        return self.error(self.source, self.key_path(key), reason)

    def raw(self, key: str, default: Any = REQUIRED) -> Any:
        self.seen.add(key)
        if key not in self.data:
            if default is REQUIRED:
                raise self.fail(key, "is missing")
            return default
        return self.data[key]

    def integer(self, key: str, default: Any = REQUIRED, *, lo: int | None = None) -> Any:
        v = self.raw(key, default)
        if v is default and key not in self.data:
            return v
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(key, f"must be an integer, got {v!r}")
        if lo is not None and v < lo:
            raise self.fail(key, f"must be >= {lo}, got {v!r}")
        return v

    def string(self, key: str, default: Any = REQUIRED, *, choices: Sequence[str] | None = None) -> Any:
        v = self.raw(key, default)
        if not isinstance(v, str):
            raise self.fail(key, f"must be a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.fail(key, f"must be one of {', '.join(map(repr, choices))}, got {v!r}")
        return v

    def table(self, key: str, default: Any = REQUIRED) -> Any:
        """The sub-table ``key`` as a reader of the same kind."""
        return type(self)(self.raw(key, default), self.key_path(key), self.source)

    def done(self) -> None:
        unknown = sorted(str(k) for k in set(self.data) - self.seen)
        if unknown:
            raise self.fail(unknown[0], f"unknown key (known here: {', '.join(sorted(self.seen))})")
