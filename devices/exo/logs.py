"""Offline decoding of exoskeleton CAN captures (used by ``exolab devices decode exo FILE``).

Formats
-------
* candump log files (``candump -l``; suffix ``.log`` or ``.candump``): lines
  ``(1712345678.123456) can0 180#0102030405060708``, optionally followed by ``R``/``T``
  (direction), with ``ID#R`` remote frames and ``ID##<flags><data>`` CAN FD frames. Parsed here
  line by line: a malformed line is skipped and counted, never fatal.
* Everything python-can's ``can.LogReader`` reads (``.asc``, ``.blf``, ``.trc``, ``.csv``,
  ``.db``, ``.mf4``...). A reader error ends the file early; it is counted as one skipped
  record and reported in ``reader_error``.

Every frame goes through the same :class:`~devices.exo.codec.ExoDecoder` as the live driver:
frames with other identifiers (other nodes, extended IDs, error frames) count as
``unknown_frames``; damaged frames (length, checksum, value range) as ``bad_frames``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from .codec import DecodeError, ExoDecoder, record_of, stream_of

__all__ = ["CANDUMP_SUFFIXES", "DecodeReport", "candump_line", "decode_capture"]

CANDUMP_SUFFIXES = (".log", ".candump")
"""File suffixes parsed as candump logs."""

_CANDUMP = re.compile(
    r"^\((?P<ts>\d+(?:\.\d*)?)\)\s+(?P<channel>\S+)\s+(?P<id>[0-9A-Fa-f]{1,8})#(?P<data>\S*)"
    r"(?:\s+(?P<dir>[RrTt]))?$")
_CAN_ERR_FLAG = 0x20000000


@dataclass
class DecodeReport:
    """What :func:`decode_capture` found.

    Attributes
    ----------
    path : str
        The capture.
    frames : int
        Valid exoskeleton frames decoded (one sample each).
    bad_frames : int
        Exoskeleton frames rejected as damaged (length, checksum or value range).
    unknown_frames : int
        Frames that are not exoskeleton messages (other IDs, extended IDs, error and remote
        frames).
    skipped_lines : int
        Unparseable lines (candump) or a reader error (other formats).
    skipped_bytes : int
        Characters of the skipped lines, newline included.
    counter_gaps, counter_missed, counter_repeats : int
        Rolling-counter discontinuities, frames they skipped, and repeated counters.
    per_stream : dict
        Samples per stream name.
    errors : dict
        Rejections per kind (``bad_checksum``, ``bad_length``, ``unknown_id``...).
    samples : list of dict
        One dict per valid frame: ``t_s`` (capture time stamp, s), ``channel``,
        ``arbitration_id``, ``stream`` and the message's fields in SI units.
    reader_error : str or None
        Why a python-can reader stopped early.
    """

    path: str
    frames: int = 0
    bad_frames: int = 0
    unknown_frames: int = 0
    skipped_lines: int = 0
    skipped_bytes: int = 0
    counter_gaps: int = 0
    counter_missed: int = 0
    counter_repeats: int = 0
    per_stream: dict[str, int] = field(default_factory=dict)
    errors: dict[str, int] = field(default_factory=dict)
    samples: list[dict[str, Any]] = field(default_factory=list)
    reader_error: str | None = None

    def summary(self) -> dict[str, Any]:
        """Everything but the samples (JSON-ready)."""
        return {
            "path": self.path, "frames": self.frames, "bad_frames": self.bad_frames,
            "unknown_frames": self.unknown_frames, "skipped_lines": self.skipped_lines,
            "skipped_bytes": self.skipped_bytes, "counter_gaps": self.counter_gaps,
            "counter_missed": self.counter_missed, "counter_repeats": self.counter_repeats,
            "per_stream": dict(self.per_stream), "errors": dict(self.errors),
            "reader_error": self.reader_error,
        }


def candump_line(timestamp_s: float, channel: str, arbitration_id: int, data: bytes) -> str:
    """One candump log line (standard ID), without the newline."""
    return f"({timestamp_s:.6f}) {channel} {arbitration_id:03X}#{bytes(data).hex().upper()}"


class _Collector:
    def __init__(self, report: DecodeReport) -> None:
        self.report = report
        self.decoder = ExoDecoder()

    def frame(self, t_s: float, channel: Any, arbitration_id: int, data: bytes, *,
              is_extended: bool = False, is_remote: bool = False,
              is_error: bool = False) -> None:
        report = self.report
        if is_error:
            report.unknown_frames += 1
            report.errors["error_frame"] = report.errors.get("error_frame", 0) + 1
            return
        result = self.decoder.decode(arbitration_id, data, is_extended=is_extended,
                                     is_remote=is_remote)
        if isinstance(result, DecodeError):
            report.errors[result.kind] = report.errors.get(result.kind, 0) + 1
            if result.kind in ("unknown_id", "extended_id", "remote_frame"):
                report.unknown_frames += 1
            else:
                report.bad_frames += 1
            return
        stream = stream_of(result)
        report.frames += 1
        report.per_stream[stream] = report.per_stream.get(stream, 0) + 1
        sample = {"t_s": t_s, "channel": channel, "arbitration_id": arbitration_id,
                  "stream": stream}
        sample.update(record_of(result))
        report.samples.append(sample)

    def finish(self) -> DecodeReport:
        stats = self.decoder.stats
        self.report.counter_gaps = stats.counter_gaps
        self.report.counter_missed = stats.counter_missed
        self.report.counter_repeats = stats.counter_repeats
        return self.report


def _parse_candump(path: Path, collector: _Collector) -> None:
    report = collector.report
    with path.open("r", encoding="utf-8", errors="replace", newline="") as handle:
        for raw in handle:
            line = raw.strip()
            if not line:
                continue
            parsed = _parse_candump_line(line)
            if parsed is None:
                report.skipped_lines += 1
                report.skipped_bytes += len(raw.encode("utf-8", errors="replace"))
                continue
            collector.frame(*parsed[:4], is_extended=parsed[4], is_remote=parsed[5],
                            is_error=parsed[6])


def _parse_candump_line(
        line: str) -> tuple[float, str, int, bytes, bool, bool, bool] | None:
    match = _CANDUMP.match(line)
    if match is None:
        return None
    id_text, data_text = match["id"], match["data"]
    if len(id_text) not in (3, 8):
        return None
    arbitration_id = int(id_text, 16)
    is_extended = len(id_text) == 8
    is_error = is_extended and bool(arbitration_id & _CAN_ERR_FLAG)
    is_remote = False
    if data_text[:1] in ("R", "r"):
        is_remote, data_text = True, ""
    elif data_text[:1] == "#":  # CAN FD: one flags nibble, then data
        if len(data_text) < 2:
            return None
        data_text = data_text[2:]
    if len(data_text) % 2:
        return None
    try:
        data = bytes.fromhex(data_text)
    except ValueError:
        return None
    if len(data) > 64:
        return None
    if is_extended:
        arbitration_id &= 0x1FFFFFFF
    return (float(match["ts"]), match["channel"], arbitration_id, data, is_extended,
            is_remote, is_error)


def _read_with_python_can(path: Path, collector: _Collector) -> None:
    report = collector.report
    try:
        for msg in can.LogReader(str(path)):
            collector.frame(float(msg.timestamp), msg.channel, msg.arbitration_id,
                            bytes(msg.data), is_extended=msg.is_extended_id,
                            is_remote=msg.is_remote_frame, is_error=msg.is_error_frame)
    except Exception as exc:  # a damaged file: keep what was read, report why it stopped
        report.skipped_lines += 1
        report.reader_error = f"{type(exc).__name__}: {exc}"


def decode_capture(path: str | Path) -> DecodeReport:
    """Decode a CAN capture into exoskeleton samples with good/bad/skipped counts.

    Parameters
    ----------
    path : str or Path
        A candump log (``.log``, ``.candump``) or any format ``can.LogReader`` reads.

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    ValueError
        python-can knows no reader for the suffix.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such capture: {path}")
    report = DecodeReport(str(path))
    collector = _Collector(report)
    if path.suffix.lower() in CANDUMP_SUFFIXES:
        _parse_candump(path, collector)
    else:
        try:
            can.LogReader(str(path)).stop()
        except ValueError as exc:
            raise ValueError(f"unsupported capture format {path.suffix!r}: {exc}") from exc
        _read_with_python_can(path, collector)
    return collector.finish()
