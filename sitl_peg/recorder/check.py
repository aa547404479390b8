"""``sitl-peg log check``: integrity of a flight log, and recovery of what a damaged one still holds."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from sitl_peg.recorder.reader import LogScan, scan


@dataclass(frozen=True)
class TopicStats:
    topic: str
    schema: str
    messages: int
    first_s: float
    last_s: float

    @property
    def rate_hz(self) -> float:
        span = self.last_s - self.first_s
        return (
            (self.messages - 1) / span
            if self.messages > 1 and span > 0
            else float("nan")
        )


@dataclass(frozen=True)
class CheckReport:
    path: Path
    intact: bool
    file_size: int
    footer: bool
    data_end: bool
    chunks_ok: int
    chunks_bad: tuple[str, ...]
    compression: tuple[str, ...]
    messages: int
    statistics_messages: (
        int | None
    )  # message count the writer's summary claims (None without a summary)
    time_span_s: tuple[float, float] | None  # sim time of first and last message
    topics: tuple[TopicStats, ...]
    metadata: tuple[str, ...]
    attachments: tuple[str, ...]
    truncated_at: int | None
    error: str | None

    def to_text(self) -> str:
        lines = [
            f"{self.path}: {'OK' if self.intact else 'DAMAGED'} ({self.file_size} bytes)"
        ]
        lines.append(
            f"  footer: {'yes' if self.footer else 'MISSING'}; data end: {'yes' if self.data_end else 'MISSING'}"
        )
        lines.append(
            f"  chunks: {self.chunks_ok} ok (CRC checked), {len(self.chunks_bad)} bad; compression: "
            f"{', '.join(self.compression) or '-'}"
        )
        for reason in self.chunks_bad:
            lines.append(f"    bad {reason}")
        if self.truncated_at is not None:
            lost = self.file_size - self.truncated_at
            lines.append(
                f"  truncated: unreadable from byte {self.truncated_at} ({lost} bytes lost): {self.error}"
            )
        claim = (
            ""
            if self.statistics_messages is None
            else f" (summary says {self.statistics_messages})"
        )
        lines.append(f"  messages: {self.messages}{claim}")
        if self.time_span_s:
            a, b = self.time_span_s
            lines.append(f"  sim time: {a:.3f} .. {b:.3f} s ({b - a:.3f} s)")
        lines.append(
            f"  metadata: {', '.join(self.metadata) or '-'}; attachments: {', '.join(self.attachments) or '-'}"
        )
        w = max((len(t.topic) for t in self.topics), default=5)
        lines.append(f"  {'topic'.ljust(w)}  {'messages':>8}  {'rate Hz':>8}  schema")
        for t in self.topics:
            rate = "-" if t.rate_hz != t.rate_hz else f"{t.rate_hz:.1f}"
            lines.append(
                f"  {t.topic.ljust(w)}  {t.messages:>8}  {rate:>8}  {t.schema}"
            )
        return "\n".join(lines)


def _epoch_ns(s: LogScan) -> int:
    info = s.metadata.get("run_info", {})
    if "wall_epoch_ns" in info:
        return int(info["wall_epoch_ns"])
    return s.messages[0].log_time_ns if s.messages else 0


def check_log(path: str | Path) -> CheckReport:
    """Integrity report: footer/summary, chunk CRCs, per-topic counts and rates, sim-time span, truncation."""
    s = scan(path)
    epoch = _epoch_ns(s)
    per: dict[int, list[int]] = {}
    for m in s.messages:
        per.setdefault(m.channel_id, []).append(m.log_time_ns)
    topics = []
    for cid, times in per.items():
        ch = s.channels.get(cid)
        if ch is None:
            continue
        schema = s.schemas[ch.schema_id].name if ch.schema_id in s.schemas else "?"
        topics.append(
            TopicStats(
                ch.topic,
                schema,
                len(times),
                (min(times) - epoch) * 1e-9,
                (max(times) - epoch) * 1e-9,
            )
        )
    topics.sort(key=lambda t: t.topic)
    span = None
    if s.messages:
        span = (
            (s.messages[0].log_time_ns - epoch) * 1e-9,
            (s.messages[-1].log_time_ns - epoch) * 1e-9,
        )
    return CheckReport(
        path=s.path,
        intact=s.intact,
        file_size=s.file_size,
        footer=s.footer,
        data_end=s.data_end,
        chunks_ok=s.chunks_ok,
        chunks_bad=tuple(s.chunks_bad),
        compression=tuple(sorted(s.compression)),
        messages=len(s.messages),
        statistics_messages=None
        if s.statistics is None
        else s.statistics.message_count,
        time_span_s=span,
        topics=tuple(topics),
        metadata=tuple(sorted(s.metadata)),
        attachments=tuple(sorted(s.attachments)),
        truncated_at=s.truncated_at,
        error=s.error,
    )


def recover_log(path: str | Path, out: str | Path) -> int:
    """Write every readable record of ``path`` into a new, properly closed MCAP ``out``; returns the number of
    messages recovered."""
    s = scan(path)
    out_p = Path(out)
    if out_p.resolve() == s.path.resolve():
        raise ValueError(f"--recover output {out_p} must differ from the input file")
    with open(out_p, "wb") as f:
        w = McapWriter(f, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        w.start(profile=s.profile, library=s.library or "sitl-peg recover")
        schema_ids: dict[int, int] = {}
        for sid, sch in s.schemas.items():
            schema_ids[sid] = w.register_schema(
                name=sch.name, encoding=sch.encoding, data=sch.data
            )
        channel_ids: dict[int, int] = {}
        for cid, ch in s.channels.items():
            if ch.schema_id not in schema_ids:
                continue
            channel_ids[cid] = w.register_channel(
                topic=ch.topic,
                message_encoding=ch.message_encoding,
                schema_id=schema_ids[ch.schema_id],
                metadata=dict(ch.metadata),
            )
        n = 0
        for m in s.messages:
            out_id = channel_ids.get(m.channel_id)
            if out_id is None:
                continue
            w.add_message(
                channel_id=out_id,
                log_time=m.log_time_ns,
                data=m.data,
                publish_time=m.log_time_ns,
                sequence=m.sequence,
            )
            n += 1
        for name, data in s.metadata.items():
            w.add_metadata(name, data)
        for name, blob in s.attachments.items():
            w.add_attachment(
                0,
                0,
                name,
                s.attachment_media_types.get(name, "application/octet-stream"),
                blob,
            )
        w.finish()
    return n


def report_dict(r: CheckReport) -> dict[str, Any]:
    """JSON-ready form of a report (``log check --json``)."""
    return {
        "path": str(r.path),
        "intact": r.intact,
        "file_size": r.file_size,
        "footer": r.footer,
        "data_end": r.data_end,
        "chunks_ok": r.chunks_ok,
        "chunks_bad": list(r.chunks_bad),
        "messages": r.messages,
        "statistics_messages": r.statistics_messages,
        "time_span_s": r.time_span_s,
        "truncated_at": r.truncated_at,
        "error": r.error,
        "metadata": list(r.metadata),
        "attachments": list(r.attachments),
        "topics": {
            t.topic: {"schema": t.schema, "messages": t.messages, "rate_hz": t.rate_hz}
            for t in r.topics
        },
    }
