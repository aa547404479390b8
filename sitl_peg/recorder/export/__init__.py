"""Log export: tables for pandas (:func:`read_tables`, CSV/Parquet folders) and one ULog per vehicle for PX4 tools.

:func:`export_log` is ``sitl-peg log export``: it opens the log with the salvaging reader, refuses what is not a
sitl-peg log, writes the files and says what a damaged log lost (:attr:`ExportResult.damage`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sitl_peg.recorder.export.px4 import ULogFile, write_ulogs
from sitl_peg.recorder.export.tables import (
    ExportError,
    TableInfo,
    iter_tables,
    read_table,
    read_tables,
    select_topics,
    write_tables,
)
from sitl_peg.recorder.reader import FlightLog

FORMATS = ("csv", "parquet", "ulog")
PROFILE = "sitl-peg"  # the MCAP profile RunRecorder writes


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_log` wrote. ``damage`` says what a damaged log lost (None: intact)."""

    files: list[Path]
    tables: list[TableInfo]  # csv/parquet
    ulogs: list[ULogFile]  # ulog
    messages: int
    damage: str | None


def open_log(path: str | Path) -> FlightLog:
    """The log, read as far as it can be; :class:`ExportError` (or :class:`~sitl_peg.recorder.reader.LogReadError`
    for a file that is not MCAP at all) for a log with no sitl-peg channels or no messages."""
    fl = FlightLog(path)
    s = fl.scan
    if not s.messages:
        lost = f" ({damage_note(fl)})" if not s.intact else ""
        raise ExportError(f"{fl.path}: the log holds no messages to export{lost}")
    ours = s.profile == PROFILE or any(sch.name.startswith("sitl_peg.") for sch in s.schemas.values())
    if not ours:
        topics = sorted({c.topic for c in s.channels.values()})
        shown = ", ".join(topics[:8]) + (", ..." if len(topics) > 8 else "")
        raise ExportError(
            f"{fl.path}: not a sitl-peg flight log: no sitl_peg.* channels and profile {s.profile!r} "
            f"({len(topics)} channels{': ' + shown if topics else ''})"
        )
    return fl


def damage_note(fl: FlightLog) -> str | None:
    """One sentence on what a damaged log lost and what is left, or None for an intact log; messages found
    undecodable so far (:attr:`FlightLog.undecodable`) count as lost."""
    s = fl.scan
    undecodable = sum(fl.undecodable.values())
    if s.intact and not undecodable:
        return None
    parts = []
    if s.truncated_at is not None:
        parts.append(
            f"unreadable from byte {s.truncated_at} of {s.file_size} "
            f"({s.file_size - s.truncated_at} bytes lost: {s.error})"
        )
    elif not s.footer:
        parts.append("no footer (the writer never closed it)")
    if s.chunks_bad:
        parts.append(f"{len(s.chunks_bad)} chunk(s) failed their CRC and were skipped")
    if s.statistics is not None and s.statistics.message_count != len(s.messages):
        parts.append(f"the writer's summary lists {s.statistics.message_count} messages")
    if undecodable:
        parts.append(f"{undecodable} undecodable message(s) skipped")
    kept = len(s.messages) - undecodable
    if kept <= 0:
        return f"damaged log: {'; '.join(parts)}; no message could be read"
    span = f"sim time {fl.t_s(s.messages[0].log_time_ns):.3f} .. {fl.t_s(s.messages[-1].log_time_ns):.3f} s"
    return f"damaged log: {'; '.join(parts)}; exported the {kept} messages that could be read, {span}"


def export_log(
    path: str | Path,
    fmt: str,
    out: str | Path | None = None,
    *,
    vehicle: str | None = None,
    topics: str | None = None,
) -> ExportResult:
    """Export ``path`` as ``fmt``: ``csv``/``parquet`` write one file per table and ``index.csv`` into the folder
    ``out`` (default ``<log stem>_<fmt>/`` beside the log); ``ulog`` writes one ``.ulg`` per vehicle
    (:func:`~sitl_peg.recorder.export.px4.write_ulogs`). ``vehicle`` and ``topics`` (comma-separated globs: MCAP
    topics for tables, uORB topics for ULog) select what is exported."""
    if fmt not in FORMATS:
        raise ExportError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    fl = open_log(path)
    out_p = None if out is None else Path(out)
    if fmt == "ulog":
        note = damage_note(fl)  # before any message is decoded: what the file lost
        notes = [f"exported from {fl.path.name}: {note}"] if note else []
        ulogs = write_ulogs(fl, out_p, vehicle=vehicle, topics=topics, notes=notes)
        return ExportResult([u.path for u in ulogs], [], ulogs, len(fl.scan.messages), damage_note(fl))
    select_topics(fl, vehicle, topics)  # bad selections fail before any file is written
    folder = out_p if out_p is not None else fl.path.with_name(f"{fl.path.stem}_{fmt}")
    try:
        files, info = write_tables(iter_tables(fl, vehicle=vehicle, topics=topics), folder, fmt)
    except ExportError as e:
        raise ExportError(f"{fl.path}: {e}") from None
    return ExportResult(files, info, [], len(fl.scan.messages), damage_note(fl))


__all__ = [
    "FORMATS",
    "ExportError",
    "ExportResult",
    "damage_note",
    "export_log",
    "iter_tables",
    "open_log",
    "read_table",
    "read_tables",
]
