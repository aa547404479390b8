"""Flight-log tables for pandas: one DataFrame per topic, plus one per repeated field, with units in the names.

Rules (the same for every schema, so a table's columns follow from its schema alone):

* Every topic table starts with ``t_s`` (sim time in seconds, :meth:`FlightLog.t_s`), ``log_time_ns`` (the MCAP
  log time, ns since the Unix epoch), ``sequence`` (the MCAP per-channel counter; 0 in logs written before the
  recorder set it) and ``message_index`` (0-based position of the message on its topic, in time order).
* Scalar fields keep their names: the project's own messages already carry their units (``north_m``,
  ``solve_time_ms``). Nested messages are flattened with ``_`` (``pose_orientation_w``).
* Foxglove fields carry no unit in their names; :data:`FOXGLOVE_UNITS` supplies it, and it follows the name of
  the field it belongs to: ``pose_position_m_x``, ``translation_m_x``, ``size_m_x``. The elements of a repeated
  field that has a unit carry it after each component: a line's ``points`` become ``x_m``, ``y_m``, ``z_m``.
* A field named like a key column gets the prefix ``msg_`` (a score event's own ``t_s`` is ``msg_t_s``).
* ``google.protobuf.Timestamp`` and ``Duration`` fields become one integer column ``<name>_ns``; enums their value
  names (``"INFO"``, ``"LINE_STRIP"``); bytes a hex string.
* A repeated field becomes its own table named ``<topic>.<field path>`` (``/game/state.distances``,
  ``/tf.transforms``, ``/evader/mpc/prediction.entities.lines.points``), one row per element, keyed by the
  parent's ``t_s``, ``log_time_ns`` and ``message_index`` plus a ``<field>_index`` column per repeated level.
  Such a table exists only if some message has an element in that field.
"""

from __future__ import annotations

import fnmatch
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from operator import attrgetter
from pathlib import Path
from typing import Any

import pandas as pd
from google.protobuf.descriptor import Descriptor, FieldDescriptor

from sitl_peg.recorder.reader import FlightLog

# Units of the Foxglove fields the recorder writes (from the Foxglove schema reference): (message, field) -> unit.
FOXGLOVE_UNITS: dict[tuple[str, str], str] = {
    ("foxglove.Pose", "position"): "m",
    ("foxglove.FrameTransform", "translation"): "m",
    ("foxglove.CubePrimitive", "size"): "m",
    ("foxglove.SpherePrimitive", "size"): "m",
    ("foxglove.CylinderPrimitive", "size"): "m",
    ("foxglove.LinePrimitive", "points"): "m",
    ("foxglove.TriangleListPrimitive", "points"): "m",
    ("foxglove.ArrowPrimitive", "shaft_length"): "m",
    ("foxglove.ArrowPrimitive", "shaft_diameter"): "m",
    ("foxglove.ArrowPrimitive", "head_length"): "m",
    ("foxglove.ArrowPrimitive", "head_diameter"): "m",
}
_TIME_TYPES = frozenset({"google.protobuf.Timestamp", "google.protobuf.Duration"})
TOPIC_KEY_COLUMNS = ("t_s", "log_time_ns", "sequence", "message_index")


class ExportError(ValueError):
    """A log, or a selection of it, that cannot be exported; the message names the file and the problem."""


def _is_repeated(f: FieldDescriptor) -> bool:
    flag = getattr(f, "is_repeated", None)  # protobuf >= 6 ; older versions only have the label
    return bool(flag) if flag is not None else f.label == FieldDescriptor.LABEL_REPEATED


def _scalar_converter(f: FieldDescriptor) -> Callable[[Any], Any] | None:
    if f.type == FieldDescriptor.TYPE_ENUM:
        names = {v.number: v.name for v in f.enum_type.values}
        return lambda v: names.get(v, str(v))
    if f.type == FieldDescriptor.TYPE_BYTES:
        return lambda v: bytes(v).hex()
    return None


def _time_ns(v: Any) -> int:
    return int(v.seconds) * 1_000_000_000 + int(v.nanos)


@dataclass
class _Plan:
    """How one message type becomes one table's columns: scalar leaves and the repeated fields below it."""

    # (column name, getter of the value from the table's message, converter or None)
    columns: list[tuple[str, Callable[[Any], Any], Callable[[Any], Any] | None]] = field(default_factory=list)
    # (field path, getter of the repeated container, field, unit)
    children: list[tuple[str, Callable[[Any], Any], FieldDescriptor, str | None]] = field(default_factory=list)


def _compile(desc: Descriptor, leaf_unit: str | None = None) -> _Plan:
    plan = _Plan()

    def walk(d: Descriptor, prefix: str, path: tuple[str, ...]) -> None:
        for f in d.fields:
            unit = FOXGLOVE_UNITS.get((d.full_name, f.name))
            p = (*path, f.name)
            if _is_repeated(f):
                plan.children.append((".".join(p), attrgetter(".".join(p)), f, unit))
            elif f.type == FieldDescriptor.TYPE_MESSAGE and f.message_type.full_name in _TIME_TYPES:
                plan.columns.append((f"{prefix}{f.name}_ns", attrgetter(".".join(p)), _time_ns))
            elif f.type == FieldDescriptor.TYPE_MESSAGE:
                walk(f.message_type, f"{prefix}{f.name}_{unit}_" if unit else f"{prefix}{f.name}_", p)
            else:
                name = f"{prefix}{f.name}" + (f"_{unit}" if unit else "") + (f"_{leaf_unit}" if leaf_unit else "")
                plan.columns.append((name, attrgetter(".".join(p)), _scalar_converter(f)))

    walk(desc, "", ())
    return plan


class _TableBuilder:
    """Columns of one table, filled row by row."""

    def __init__(self, key_columns: Sequence[str], plan: _Plan | None, scalar_name: str | None = None) -> None:
        self.plan = plan
        names = list(key_columns)
        for field_name in [c[0] for c in plan.columns] if plan else [scalar_name or "value"]:
            # a field named like a key column gets a prefix (ScoreEvent.t_s -> msg_t_s)
            name = f"msg_{field_name}" if field_name in key_columns else field_name
            unique, n = name, 2
            while unique in names:
                unique, n = f"{name}_{n}", n + 1
            names.append(unique)
        self.data: dict[str, list[Any]] = {n: [] for n in names}
        lists = list(self.data.values())
        self._keys = lists[: len(key_columns)]
        self._values = (
            [(get, conv, col) for (_, get, conv), col in zip(plan.columns, lists[len(key_columns) :], strict=True)]
            if plan
            else []
        )
        self._scalar = None if plan else lists[-1]

    def add(self, keys: Sequence[Any], value: Any) -> None:
        for k, col in zip(keys, self._keys, strict=True):
            col.append(k)
        if self._scalar is not None:
            self._scalar.append(value)
        for get, conv, col in self._values:
            v = get(value)
            col.append(conv(v) if conv else v)

    def frame(self) -> pd.DataFrame:
        return pd.DataFrame(self.data)


class _TopicTables:
    """The topic's table and, lazily, one table per repeated field reached from it."""

    def __init__(self, topic: str, desc: Descriptor) -> None:
        self.topic = topic
        self.tables: dict[str, _TableBuilder] = {}
        self._top = _compile(desc)
        self.tables[topic] = _TableBuilder(TOPIC_KEY_COLUMNS, self._top)

    def add(self, t_s: float, log_time_ns: int, sequence: int, index: int, msg: Any) -> None:
        self.tables[self.topic].add((t_s, log_time_ns, sequence, index), msg)
        self._children(self.topic, self._top, (t_s, log_time_ns, index), (), msg)

    def _children(
        self, name: str, plan: _Plan, keys: tuple[Any, ...], index_cols: tuple[str, ...], msg: Any
    ) -> None:
        for child, get, f, unit in plan.children:
            items = get(msg)
            if not items:
                continue
            cname = f"{name}.{child}"
            ccols = (*index_cols, f"{f.name}_index")
            builder = self.tables.get(cname)
            if builder is None:
                key_cols = ("t_s", "log_time_ns", "message_index", *ccols)
                if f.type == FieldDescriptor.TYPE_MESSAGE:
                    cplan = _compile(f.message_type, leaf_unit=unit)
                    builder = _TableBuilder(key_cols, cplan)
                else:
                    builder = _TableBuilder(key_cols, None, f.name + (f"_{unit}" if unit else ""))
                self.tables[cname] = builder
            conv = _scalar_converter(f) if f.type != FieldDescriptor.TYPE_MESSAGE else None
            for i, item in enumerate(items):
                ckeys = (*keys, i)
                builder.add(ckeys, conv(item) if conv else item)
                if builder.plan is not None and builder.plan.children:
                    self._children(cname, builder.plan, ckeys, ccols, item)


@dataclass(frozen=True)
class TableInfo:
    """One exported table: where it came from."""

    table: str
    topic: str
    schema: str
    rows: int
    columns: int


def require_vehicle(log: FlightLog, vehicle: str) -> None:
    """:class:`ExportError` naming the log's vehicles unless ``vehicle`` is one of them."""
    vehicles = log.vehicles()
    if vehicle not in vehicles:
        raise ExportError(
            f"{log.path}: no vehicle {vehicle!r} in this log (vehicles: {', '.join(vehicles) or 'none'})"
        )


def select_topics(log: FlightLog, vehicle: str | None = None, topics: str | None = None) -> list[str]:
    """The log's topics kept by ``vehicle`` (its own ``/<vehicle>/...`` topics and the shared ones; other
    vehicles' topics are dropped) and ``topics`` (comma-separated shell globs over topic names)."""
    names = list(log.topics())
    if vehicle is not None:
        require_vehicle(log, vehicle)
        others = set(log.vehicles()) - {vehicle}
        names = [t for t in names if t.lstrip("/").split("/")[0] not in others]
    if topics:
        globs = [g.strip() for g in topics.split(",") if g.strip()]
        names = [t for t in names if any(fnmatch.fnmatchcase(t, g) for g in globs)]
        if not names:
            raise ExportError(
                f"{log.path}: no topic matches {topics!r} (topics: {', '.join(log.topics())})"
            )
    return names


def _open(log: str | Path | FlightLog) -> FlightLog:
    return log if isinstance(log, FlightLog) else FlightLog(log)


def _topic_tables(log: FlightLog, topic: str) -> _TopicTables | None:
    tt = None
    for i, (raw, msg) in enumerate(log.iter_records(topic)):
        if tt is None:
            tt = _TopicTables(topic, msg.DESCRIPTOR)
        tt.add(log.t_s(raw.log_time_ns), raw.log_time_ns, raw.sequence, i, msg)
    return tt


def iter_tables(
    log: str | Path | FlightLog, *, vehicle: str | None = None, topics: str | None = None
) -> Iterator[tuple[TableInfo, pd.DataFrame]]:
    """The tables of :func:`read_tables` one topic at a time (what ``log export`` writes, without holding the
    whole log as DataFrames)."""
    fl = _open(log)
    for topic in select_topics(fl, vehicle, topics):
        tt = _topic_tables(fl, topic)
        if tt is None:
            continue
        schema = fl.schema_name(topic)
        for name, builder in tt.tables.items():
            df = builder.frame()
            yield TableInfo(name, topic, schema, len(df), len(df.columns)), df


def read_tables(
    log: str | Path | FlightLog, *, vehicle: str | None = None, topics: str | None = None
) -> dict[str, pd.DataFrame]:
    """Every table of the log (see the module docstring for names and columns): ``{table name: DataFrame}``,
    topic tables under their topic (``"/evader/state"``), repeated fields under ``"<topic>.<field path>"``.
    ``vehicle`` and ``topics`` select as :func:`select_topics` does. A damaged log gives what can be read."""
    return {info.table: df for info, df in iter_tables(log, vehicle=vehicle, topics=topics)}


def read_table(log: str | Path | FlightLog, table: str) -> pd.DataFrame:
    """One table by name: a topic (``"/evader/telemetry/state"``) or a repeated field of one
    (``"/game/state.distances"``). Raises :class:`ExportError` naming the tables there are."""
    fl = _open(log)
    owners = [t for t in fl.topics() if table == t or table.startswith(f"{t}.")]
    tt = _topic_tables(fl, max(owners, key=len)) if owners else None
    if tt is None or table not in tt.tables:
        known = sorted(fl.topics())
        raise ExportError(f"{fl.path}: no table {table!r} (topics: {', '.join(known)})")
    return tt.tables[table].frame()




def table_file(table: str, suffix: str) -> Path:
    """Relative file of a table: the topic's segments as folders (``/game/state.distances`` ->
    ``game/state.distances.csv``); characters other than letters, digits, ``_.-`` become ``_``."""
    parts = [re.sub(r"[^A-Za-z0-9_.\-]", "_", p) for p in table.split("/") if p]
    parts = [p if p.strip(".") else "_" for p in parts] or ["_"]
    return Path(*parts[:-1], parts[-1] + suffix)


def write_tables(
    tables: Iterable[tuple[TableInfo, pd.DataFrame]], out_dir: Path, fmt: str
) -> tuple[list[Path], list[TableInfo]]:
    """Write each table as ``fmt`` (``csv`` or ``parquet``) under ``out_dir`` (see :func:`table_file`) and an
    ``index.csv`` (table, topic, schema, file, rows, columns); returns the files written (the index last) and
    the tables."""
    if fmt not in ("csv", "parquet"):
        raise ExportError(f"table format must be csv or parquet, got {fmt!r}")
    if out_dir.exists() and not out_dir.is_dir():
        raise ExportError(f"{out_dir}: exists and is not a directory (--out for {fmt} is a folder)")
    written: list[Path] = []
    infos: list[TableInfo] = []
    used: set[Path] = set()
    rows = []
    for ti, df in tables:
        rel = table_file(ti.table, f".{fmt}")
        n = 2
        while rel in used:  # two tables whose names differ only in replaced characters
            rel = rel.with_name(f"{rel.stem}_{n}{rel.suffix}")
            n += 1
        used.add(rel)
        path = out_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if fmt == "csv":
            df.to_csv(path, index=False)
        else:
            df.to_parquet(path, index=False)
        written.append(path)
        infos.append(ti)
        rows.append((ti.table, ti.topic, ti.schema, rel.as_posix(), ti.rows, ti.columns))
    if not infos:
        raise ExportError("no message of the selected topics could be decoded")
    index = out_dir / "index.csv"
    pd.DataFrame(rows, columns=["table", "topic", "schema", "file", "rows", "columns"]).to_csv(index, index=False)
    written.append(index)
    return written, infos
