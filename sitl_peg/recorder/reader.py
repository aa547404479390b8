"""Reading flight logs, including damaged ones.

:func:`scan` walks the file record by record (never trusting the footer or summary, which a killed writer never
wrote), checks every chunk's CRC on its own and skips a bad chunk instead of giving up, and stops cleanly where a
truncated file ends. :class:`FlightLog` decodes the messages with the protobuf schemas stored in the file itself,
so any log can be read without this package's schema table.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader, breakup_chunk


class LogReadError(ValueError):
    """The file is not an MCAP log at all (as opposed to a damaged one, which is salvaged)."""


@dataclass(frozen=True)
class RawMessage:
    channel_id: int
    log_time_ns: int
    data: bytes
    sequence: int = 0  # per-channel counter from 1 (logs written before sequences were set have 0)


@dataclass
class LogScan:
    """Everything one pass over the file found, plus what went wrong where."""

    path: Path
    file_size: int
    profile: str = ""
    library: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[RawMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    attachment_media_types: dict[str, str] = field(default_factory=dict)
    chunks_ok: int = 0
    chunks_bad: list[str] = field(
        default_factory=list
    )  # one reason per chunk that failed CRC/decompression
    compression: set[str] = field(default_factory=set)
    data_end: bool = False
    footer: bool = False
    statistics: Statistics | None = None
    truncated_at: int | None = (
        None  # byte offset of the first unreadable record, None if read to the end
    )
    error: str | None = None

    @property
    def intact(self) -> bool:
        """Read to the footer, every chunk's CRC good, and as many messages as the writer's statistics claim."""
        counted_ok = self.statistics is None or self.statistics.message_count == len(
            self.messages
        )
        return (
            self.footer
            and self.data_end
            and not self.chunks_bad
            and self.truncated_at is None
            and counted_ok
        )

    def topic(self, channel_id: int) -> str:
        return self.channels[channel_id].topic

    def counts_by_topic(self) -> dict[str, int]:
        counts: dict[str, int] = defaultdict(int)
        for m in self.messages:
            counts[self.channels[m.channel_id].topic] += 1
        return dict(sorted(counts.items()))


def scan(path: str | Path) -> LogScan:
    """Read every record that can be read; never raises for damage (see ``LogScan.error``), only for a file
    that is missing or not MCAP at all."""
    p = Path(path)
    if p.is_dir():
        raise LogReadError(f"{p}: is a directory, not a log file")
    if not p.is_file():
        raise LogReadError(f"{p}: no such log file")
    result = LogScan(path=p, file_size=p.stat().st_size)
    if result.file_size == 0:
        raise LogReadError(f"{p}: empty file (0 bytes), not an MCAP log")
    with open(p, "rb") as f:
        magic = f.read(8)
        if magic != b"\x89MCAP0\r\n":
            raise LogReadError(f"{p}: not an MCAP file (bad magic {magic!r})")
        f.seek(0)
        reader = StreamReader(
            f,
            skip_magic=False,
            emit_chunks=True,
            validate_crcs=False,
            record_size_limit=max(result.file_size, 1),
        )
        last_good = 8
        try:
            for record in reader.records:
                _take(result, record)
                last_good = f.tell()
        except Exception as e:  # noqa: BLE001  (damaged bytes can fail any record parser: stop here, keep the rest)
            result.truncated_at = last_good
            result.error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        else:
            end = f.tell()
            if result.footer and end < result.file_size:  # the reader stops at the end magic: nothing may follow it
                result.truncated_at = end
                result.error = (f"{result.file_size - end} bytes after the end of the log (another log appended to it, "
                                "or junk): the file is not one closed log")  # fmt: skip
    result.messages.sort(key=lambda m: m.log_time_ns)
    return result


def _take(result: LogScan, record: Any) -> None:
    if isinstance(record, Chunk):
        try:
            inner = breakup_chunk(record, validate_crc=True)
        except Exception as e:  # noqa: BLE001  (CRC mismatch, corrupt zstd frame, bad inner record: skip the chunk)
            result.chunks_bad.append(
                f"chunk {record.message_start_time}-{record.message_end_time}: {e}"
            )
            return
        result.chunks_ok += 1
        result.compression.add(record.compression or "none")
        for r in inner:
            _take(result, r)
    elif isinstance(record, Message):
        result.messages.append(
            RawMessage(record.channel_id, record.log_time, record.data, record.sequence)
        )
    elif isinstance(record, Schema):
        result.schemas.setdefault(
            record.id, record
        )  # the data-section copy wins over the summary's
    elif isinstance(record, Channel):
        result.channels.setdefault(record.id, record)
    elif isinstance(record, Metadata):
        result.metadata[record.name] = dict(record.metadata)
    elif isinstance(record, Attachment):
        result.attachments[record.name] = bytes(record.data)
        result.attachment_media_types[record.name] = record.media_type
    elif isinstance(record, Header):
        result.profile, result.library = record.profile, record.library
    elif isinstance(record, DataEnd):
        result.data_end = True
    elif isinstance(record, Footer):
        result.footer = True
    elif isinstance(record, Statistics):
        result.statistics = record


class _Decoders:
    """Message classes built from the FileDescriptorSets stored in the log (one private pool per log)."""

    def __init__(self, schemas: dict[int, Schema]) -> None:
        self._pool = descriptor_pool.DescriptorPool()
        self._added: set[str] = set()
        self._classes: dict[int, Any] = {}
        self.errors: dict[int, str] = {}  # schema id -> why it cannot be used
        for sid, schema in schemas.items():
            if schema.encoding != "protobuf":
                self.errors[sid] = (
                    f"schema {schema.name!r} has encoding {schema.encoding!r}, not protobuf"
                )
                continue
            try:
                fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                for fdp in fds.file:
                    if fdp.name not in self._added:
                        self._pool.Add(fdp)
                        self._added.add(fdp.name)
                self._classes[sid] = message_factory.GetMessageClass(
                    self._pool.FindMessageTypeByName(schema.name)
                )
            except Exception as e:  # noqa: BLE001  (a damaged schema record: its topics become undecodable)
                self.errors[sid] = (
                    f"schema {schema.name!r} is unreadable: {type(e).__name__}: {e}"
                )

    def decode(self, schema_id: int, data: bytes) -> Any:
        cls = self._classes.get(schema_id)
        if cls is None:
            raise LogReadError(
                self.errors.get(schema_id, f"schema id {schema_id} is not in this log")
            )
        try:
            return cls.FromString(data)
        except Exception as e:  # noqa: BLE001  (protobuf DecodeError on damaged bytes)
            raise LogReadError(
                f"undecodable {cls.DESCRIPTOR.full_name} message: {e}"
            ) from None


def json_or_none(text: str) -> Any:
    """``text`` parsed as JSON, or None when it is not JSON (a damaged record)."""
    try:
        return json.loads(text)
    except (ValueError, TypeError):
        return None


class FlightLog:
    """A decoded flight log. ``messages(topic)`` gives ``[(t_s, message)]`` in time order, with ``t_s`` the sim
    time (log time minus the run's ``wall_epoch_ns``)."""

    def __init__(self, path: str | Path) -> None:
        self.scan = scan(path)
        self.path = self.scan.path
        info = self.scan.metadata.get("run_info", {})
        if "wall_epoch_ns" in info:
            self.wall_epoch_ns = int(info["wall_epoch_ns"])
        else:  # a log cut before run info: fall back to the first message (the writer's t=0 /tf record)
            self.wall_epoch_ns = (
                self.scan.messages[0].log_time_ns if self.scan.messages else 0
            )
        self._decoders = _Decoders(self.scan.schemas)
        self._by_topic: dict[str, list[RawMessage]] = defaultdict(list)
        for m in self.scan.messages:
            ch = self.scan.channels.get(m.channel_id)
            if ch is not None:
                self._by_topic[ch.topic].append(m)
        self._cache: dict[str, list[tuple[float, Any]]] = {}
        self._records: dict[str, list[tuple[RawMessage, Any]]] = {}
        self.undecodable: dict[
            str, int
        ] = {}  # topic -> messages skipped because they could not be decoded

    @property
    def run_info(self) -> dict[str, str]:
        return dict(self.scan.metadata.get("run_info", {}))

    @property
    def result(self) -> dict[str, Any] | None:
        """The run's result (metadata ``result``); None when the log has none, or when its JSON is damaged (then
        :attr:`undecodable` counts it under ``"metadata:result"``)."""
        meta = self.scan.metadata.get("result")
        if not meta or "result_json" not in meta:
            return None
        value = json_or_none(meta["result_json"])
        if not isinstance(value, dict):
            self.undecodable["metadata:result"] = 1
            return None
        return value

    def topics(self) -> dict[str, int]:
        return {t: len(v) for t, v in sorted(self._by_topic.items())}

    def schema_name(self, topic: str) -> str:
        for ch in self.scan.channels.values():
            if ch.topic == topic:
                return self.scan.schemas[ch.schema_id].name
        raise KeyError(f"{topic} is not a topic of {self.path}")

    def vehicles(self) -> list[str]:
        """Vehicle names, from topics ``/<vehicle>/...`` (excluding ``/game`` and ``/events``)."""
        names = {
            t.split("/")[1]
            for t in self._by_topic
            if t.count("/") >= 2 and not t.startswith("/game/")
        }
        return sorted(names)

    def t_s(self, log_time_ns: int) -> float:
        return (log_time_ns - self.wall_epoch_ns) * 1e-9

    def iter_records(self, topic: str) -> Iterator[tuple[RawMessage, Any]]:
        """Decoded messages of ``topic`` with their raw records (log time, sequence), in time order, decoded as
        they are taken and not kept; damaged ones are skipped, and a full pass sets their count in
        :attr:`undecodable`."""
        bad = 0
        for m in self._by_topic.get(topic, []):
            ch = self.scan.channels[m.channel_id]
            try:
                msg = self._decoders.decode(ch.schema_id, m.data)
            except LogReadError:
                bad += 1
                continue
            yield m, msg
        if bad:
            self.undecodable[topic] = bad

    def records(self, topic: str) -> list[tuple[RawMessage, Any]]:
        """:meth:`iter_records` as a list, kept for the next call."""
        cached = self._records.get(topic)
        if cached is None:
            cached = self._records[topic] = list(self.iter_records(topic))
        return cached

    def messages(self, topic: str) -> list[tuple[float, Any]]:
        """Decoded messages of ``topic`` as ``(t_s, message)`` in time order (see :meth:`records`)."""
        cached = self._cache.get(topic)
        if cached is None:
            cached = [(self.t_s(m.log_time_ns), msg) for m, msg in self.records(topic)]
            self._cache[topic] = cached
        return cached

    def iter_all(self) -> Iterator[tuple[str, float, Any]]:
        """Every decodable message as (topic, t_s, message), in time order."""
        for m in self.scan.messages:
            ch = self.scan.channels[m.channel_id]
            try:
                yield (
                    ch.topic,
                    self.t_s(m.log_time_ns),
                    self._decoders.decode(ch.schema_id, m.data),
                )
            except LogReadError:
                continue


def extract_run_files(path: str | Path, out_dir: str | Path) -> list[Path]:
    """Write the run's attachments (``mission.toml``, ``airframes/<vehicle>.toml``, ``result.json``) and a
    ``run_info.json`` (seed, speed factor, versions, command line) into ``out_dir``: what is needed to fly the run
    again. Attachment names that would escape ``out_dir`` are refused."""
    s = scan(path)
    if not s.attachments and "run_info" not in s.metadata:
        raise LogReadError(f"{s.path}: nothing to extract (no run files or run information readable"
                           f"{': ' + s.error if s.error else ''})")  # fmt: skip
    root = Path(out_dir).resolve()
    root.mkdir(parents=True, exist_ok=True)
    written = []
    for name, blob in sorted(s.attachments.items()):
        target = (root / name).resolve()
        if root not in target.parents:
            raise LogReadError(
                f"{s.path}: attachment name {name!r} points outside {root}"
            )
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(blob)
        written.append(target)
    info = dict(s.metadata.get("run_info", {}))
    info.pop("mission_toml", None)  # already written as mission.toml
    for key in ("vehicles", "software_versions", "command_line", "scoring_rules"):
        if key in info:
            info[key] = json.loads(info[key])
    out = root / "run_info.json"
    out.write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    written.append(out)
    if not s.intact:
        raise LogDamaged(f"{s.path}: damaged log ({s.error or 'not closed properly'}): wrote what it still holds", written)
    return written


class LogDamaged(LogReadError):
    """The command did what the damaged log allowed (``written``); the message says what is wrong with it."""

    def __init__(self, message: str, written: list[Path] | None = None) -> None:
        super().__init__(message)
        self.written = list(written or [])
