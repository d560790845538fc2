"""Tolerant MCAP reading and recovery.

:func:`read_records` streams a file record by record (decompressing chunks) and stops cleanly at
the first incomplete or corrupt record, so a file cut off by a crash or ``kill -9`` yields
everything up to its last complete chunk. :func:`load_session` collects the messages (JSON
decoded), channels, schemas, metadata and attachments; :func:`recover` rewrites a damaged file
as a complete, indexed one.

A file that is not MCAP gets :class:`NotMcapError` naming the file.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from replay.io.fast_mcap import MAGIC


class NotMcapError(ValueError):
    """The file is not an MCAP file (or not readable at all)."""


@dataclass
class McapContents:
    """Everything readable in one file."""

    path: Path
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: dict[str, list[tuple[int, int, dict[str, Any]]]] = field(
        default_factory=lambda: defaultdict(list))
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, Attachment] = field(default_factory=dict)
    complete: bool = True
    error: str | None = None
    bad_messages: int = 0

    def topics(self) -> list[str]:
        return sorted(self.messages)

    def count(self, topic: str) -> int:
        return len(self.messages.get(topic, ()))


def check_magic(path: Path) -> None:
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC:
        raise NotMcapError(f"{path}: not an MCAP file (bad magic bytes)")


def read_records(path: Path):
    """Yield MCAP records until the end of the file or the first damaged record.

    Returns (via StopIteration value) ``(complete, error)``.
    """
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=False, validate_crcs=True,
                              record_size_limit=256 * 1024 * 1024)
        it = iter(reader.records)
        while True:
            try:
                record = next(it)
            except StopIteration:
                return True, None
            except (McapError, EOFError, ValueError, KeyError, OSError, IndexError) as exc:
                return False, f"{type(exc).__name__}: {exc}"
            except Exception as exc:  # zstd / struct errors on a cut chunk
                return False, f"{type(exc).__name__}: {exc}"
            yield record


def load_session(path: Path | str, *, topics: set[str] | None = None) -> McapContents:
    """Read every complete record of ``path`` (tolerates truncation)."""
    path = Path(path)
    if not path.is_file():
        raise NotMcapError(f"{path}: no such file")
    check_magic(path)
    out = McapContents(path=path)
    gen = read_records(path)
    while True:
        try:
            record = next(gen)
        except StopIteration as stop:
            out.complete, out.error = stop.value if stop.value else (True, None)
            break
        if isinstance(record, Schema):
            out.schemas[record.id] = record
        elif isinstance(record, Channel):
            out.channels[record.id] = record
        elif isinstance(record, Message):
            channel = out.channels.get(record.channel_id)
            if channel is None:
                out.bad_messages += 1
                continue
            if topics is not None and channel.topic not in topics:
                continue
            try:
                payload = json.loads(record.data)
            except (ValueError, UnicodeDecodeError):
                out.bad_messages += 1
                continue
            out.messages[channel.topic].append((record.log_time, record.publish_time, payload))
        elif isinstance(record, Metadata):
            out.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Attachment):
            out.attachments[record.name] = record
    for msgs in out.messages.values():
        msgs.sort(key=lambda m: m[0])
    return out


def summary_is_readable(path: Path) -> bool:
    """True when the file has a valid summary section (it was closed properly)."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        return summary is not None
    except Exception:
        return False


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover` found and wrote."""

    source: Path
    output: Path
    was_complete: bool
    messages: int
    topics: dict[str, int]
    error: str | None


def recover(path: Path | str, output: Path | str | None = None) -> RecoveryReport:
    """Rewrite a (possibly truncated) MCAP file as a complete, indexed one.

    ``output`` defaults to ``<name>.recovered.mcap`` beside the source. Raw message bytes are
    copied unchanged (not re-encoded).
    """
    path = Path(path)
    check_magic(path)
    output = Path(output) if output else path.with_suffix(".recovered.mcap")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    counts: dict[str, int] = defaultdict(int)
    channels: dict[int, Channel] = {}
    total = 0
    tmp = output.with_suffix(output.suffix + ".tmp")
    with open(tmp, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="exolab", library="exolab-recover")
        gen = read_records(path)
        complete, error = True, None
        while True:
            try:
                record = next(gen)
            except StopIteration as stop:
                complete, error = stop.value if stop.value else (True, None)
                break
            if isinstance(record, Schema):
                schema_ids[record.id] = writer.register_schema(record.name, record.encoding,
                                                               record.data)
            elif isinstance(record, Channel):
                channels[record.id] = record
                channel_ids[record.id] = writer.register_channel(
                    record.topic, record.message_encoding,
                    schema_ids.get(record.schema_id, 0), dict(record.metadata))
            elif isinstance(record, Message) and record.channel_id in channel_ids:
                writer.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                                   record.publish_time, record.sequence)
                counts[channels[record.channel_id].topic] += 1
                total += 1
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Attachment):
                writer.add_attachment(record.create_time, record.log_time, record.name,
                                      record.media_type, record.data)
        writer.finish()
    tmp.replace(output)
    return RecoveryReport(path, output, complete, total, dict(counts), error)
