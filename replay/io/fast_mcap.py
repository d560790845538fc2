"""Fast, tolerant MCAP scanning for scoring: raw payload bytes per topic, no per-record objects.

The ``mcap`` library builds a Python object for every record, about 20 us each; a 60 s x 8
trial session holds over a million messages (1 kHz force plate, 500 Hz PPG), which would take
half a minute to read. Scoring needs a few topics, so this module walks the file with
``struct.unpack_from`` over a ``bytes`` and only copies the payloads of wanted channels.

Layout (MCAP spec, little endian): magic ``\\x89MCAP0\\r\\n``; records ``opcode:u8 length:u64
body``. Chunks (opcode 0x06) hold ``message_start_time:u64 message_end_time:u64
uncompressed_size:u64 uncompressed_crc:u32 compression:str records:bytes(u64)``; inside them
the same record framing. Messages (0x05) are ``channel_id:u16 sequence:u32 log_time:u64
publish_time:u64 data``. Strings are ``u32 length + UTF-8``; maps ``u32 byte length`` then
key/value strings.

Reading stops cleanly at the first incomplete or corrupt record (a file cut off by a crash):
everything before it is returned and ``complete`` is False with the reason.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zstandard

MAGIC = b"\x89MCAP0\r\n"  # the file's opening and closing bytes (MCAP spec)

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_ATTACHMENT = 0x09
OP_METADATA = 0x0C
OP_DATA_END = 0x0F

_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_CHUNK_HEAD = struct.Struct("<QQQI")
#: messages of one channel in one chunk from which numpy gathers beat a Python loop
VECTOR_MIN = 64


class McapFormatError(ValueError):
    """The file is not MCAP at all (bad magic) or not readable."""


@dataclass
class RawTopic:
    """Raw messages of one topic, in file order: times in ns and JSON payload bytes."""

    topic: str
    schema: str = ""
    log_ns: list[int] = field(default_factory=list)
    publish_ns: list[int] = field(default_factory=list)
    payloads: list[bytes] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.payloads)


@dataclass
class RawSession:
    """What :func:`scan` found in one file."""

    path: Path
    topics: dict[str, RawTopic] = field(default_factory=dict)
    channel_topics: dict[int, str] = field(default_factory=dict)
    message_counts: dict[str, int] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    profile: str = ""
    library: str = ""
    complete: bool = True
    error: str | None = None
    orphan_messages: int = 0


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    return bytes(buf[pos:pos + n]).decode("utf-8"), pos + n


def _string_map(buf: bytes, pos: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + n
    out: dict[str, str] = {}
    while pos < end:
        key, pos = _string(buf, pos)
        value, pos = _string(buf, pos)
        out[key] = value
    return out, end


class _Scanner:
    def __init__(self, path: Path, wanted: set[str] | None) -> None:
        self.out = RawSession(path=path)
        self.wanted = wanted
        self.schemas: dict[int, str] = {}
        self.keep: dict[int, RawTopic | None] = {}
        self.counts: dict[int, int] = {}
        self._dctx = zstandard.ZstdDecompressor()
        #: the last chunk's records and the message-index bodies that followed it
        self._pending: tuple[bytes, list[bytes]] | None = None
        #: every channel is known up front (from the summary of a complete file)
        self.channels_known = False

    # -------------------------------------------------------------- records
    def channel(self, body: bytes) -> None:
        (cid,) = _U16.unpack_from(body, 0)
        (schema_id,) = _U16.unpack_from(body, 2)
        topic, _pos = _string(body, 4)
        if cid in self.out.channel_topics:
            return
        self.out.channel_topics[cid] = topic
        self.counts.setdefault(cid, 0)
        if self.wanted is None or topic in self.wanted:
            raw = self.out.topics.get(topic)
            if raw is None:
                raw = RawTopic(topic, self.schemas.get(schema_id, ""))
                self.out.topics[topic] = raw
            self.keep[cid] = raw
        else:
            self.keep[cid] = None

    def records(self, buf: bytes, start: int, end: int, *, top: bool) -> bool:
        """Walk records in ``buf[start:end]``; False at data end or a damaged record."""
        pos = start
        keep = self.keep
        counts = self.counts
        unpack_rec = _REC.unpack_from
        unpack_msg = _MSG.unpack_from
        unpack_cid = _U16.unpack_from
        while pos < end:
            if end - pos < 9:
                return self._damaged(f"incomplete record header at byte {pos}", top)
            op, length = unpack_rec(buf, pos)
            body_end = pos + 9 + length
            if body_end > end:
                return self._damaged(f"record 0x{op:02x} at byte {pos} is cut off", top)
            if op == OP_MESSAGE:
                cid = unpack_cid(buf, pos + 9)[0]
                target = keep.get(cid, False)
                if target is None:
                    counts[cid] += 1
                elif target is False:
                    self.out.orphan_messages += 1
                else:
                    counts[cid] += 1
                    _cid, _seq, log_t, pub_t = unpack_msg(buf, pos + 9)
                    target.log_ns.append(log_t)
                    target.publish_ns.append(pub_t)
                    target.payloads.append(buf[pos + 31:body_end])
                pos = body_end
                continue
            body_start = pos + 9
            if op == OP_MESSAGE_INDEX and top:
                if self._pending is not None:
                    self._pending[1].append(buf[body_start:body_end])
                pos = body_end
                continue
            if top and not self.finish_chunk():
                return False
            if op == OP_CHUNK:
                if not self.chunk(buf[body_start:body_end], pos, top):
                    return False
            elif op == OP_CHANNEL:
                self.channel(buf[body_start:body_end])
            elif op == OP_SCHEMA:
                body = buf[body_start:body_end]
                (sid,) = _U16.unpack_from(body, 0)
                self.schemas[sid], _ = _string(body, 2)
            elif op == OP_METADATA:
                body = buf[body_start:body_end]
                name, p = _string(body, 0)
                self.out.metadata[name], _ = _string_map(body, p)
            elif op == OP_ATTACHMENT:
                body = buf[body_start:body_end]
                name, p = _string(body, 16)
                _media, p = _string(body, p)
                (n,) = _U64.unpack_from(body, p)
                self.out.attachments[name] = bytes(body[p + 8:p + 8 + n])
            elif op == OP_HEADER:
                body = buf[body_start:body_end]
                self.out.profile, p = _string(body, 0)
                self.out.library, _ = _string(body, p)
            elif op in (OP_DATA_END, OP_FOOTER) and top:
                return False
            pos = body_end
        return not top or self.finish_chunk()

    def chunk(self, body: bytes, at: int, top: bool) -> bool:
        try:
            _t0, _t1, size, crc = _CHUNK_HEAD.unpack_from(body, 0)
            compression, p = _string(body, 28)
            (n,) = _U64.unpack_from(body, p)
            data = body[p + 8:p + 8 + n]
            if compression == "zstd":
                plain = self._dctx.decompress(data, max_output_size=size)
            elif compression == "":
                plain = bytes(data)
            elif compression == "lz4":
                import lz4.frame  # optional: only for files written by other tools

                plain = lz4.frame.decompress(bytes(data))
            else:
                return self._damaged(f"chunk at byte {at}: unknown compression {compression!r}",
                                     True)
        except (struct.error, zstandard.ZstdError, UnicodeDecodeError) as exc:
            return self._damaged(f"chunk at byte {at}: {exc}", True)
        if len(plain) != size or (crc and zlib.crc32(plain) != crc):
            return self._damaged(f"chunk at byte {at}: CRC or size mismatch", True)
        if not top:
            return self.records(plain, 0, len(plain), top=False)
        self._pending = (plain, [])
        return True

    def finish_chunk(self) -> bool:
        """Take the pending chunk's messages, through its message indexes when they allow.

        A chunk followed by message-index records (opcode 0x07: ``channel_id:u16`` then
        ``u32`` byte length of ``(log_time:u64, offset:u64)`` entries) whose channels are all
        known needs no walk: the wanted channels' records are read at their offsets and the
        others only counted. Otherwise (a cut-off tail, a chunk that declares a new channel)
        every record of the chunk is walked.
        """
        if self._pending is None:
            return True
        plain, indexes = self._pending
        self._pending = None
        parsed = []
        for body in indexes:
            (cid,) = _U16.unpack_from(body, 0)
            (n,) = _U32.unpack_from(body, 2)
            if cid not in self.keep or 6 + n > len(body):
                return self.records(plain, 0, len(plain), top=False)
            parsed.append((cid, body, n // 16))
        if not parsed or not self.channels_known:
            return self.records(plain, 0, len(plain), top=False)
        for cid, body, count in parsed:
            self.counts[cid] += count
            target = self.keep[cid]
            if target is None or count == 0:
                continue
            if count < VECTOR_MIN:
                ok = self._take_loop(plain, body, count, target)
            else:
                ok = self._take_vector(plain, body, count, target)
            if not ok:
                return self._damaged("message index points outside its chunk's messages", True)
        return True

    @staticmethod
    def _take_loop(plain: bytes, index: bytes, count: int, target: RawTopic) -> bool:
        offsets = sorted(struct.unpack_from(f"<{2 * count}Q", index, 6)[1::2])
        unpack_rec, unpack_msg = _REC.unpack_from, _MSG.unpack_from
        size = len(plain)
        for o in offsets:
            if o + 31 > size:
                return False
            op, length = unpack_rec(plain, o)
            if op != OP_MESSAGE or o + 9 + length > size:
                return False
            _cid, _seq, log_t, pub_t = unpack_msg(plain, o + 9)
            target.log_ns.append(log_t)
            target.publish_ns.append(pub_t)
            target.payloads.append(plain[o + 31:o + 9 + length])
        return True

    @staticmethod
    def _take_vector(plain: bytes, index: bytes, count: int, target: RawTopic) -> bool:
        entries = np.frombuffer(index, dtype="<u8", count=2 * count, offset=6)
        offsets = np.sort(entries[1::2].astype(np.int64))
        raw = np.frombuffer(plain, dtype=np.uint8)
        if offsets[-1] + 31 > len(plain) or np.any(raw[offsets] != OP_MESSAGE):
            return False
        ends = offsets + 9 + _gather_u64(raw, offsets + 1).astype(np.int64)
        if ends.max() > len(plain):
            return False
        target.log_ns.extend(_gather_u64(raw, offsets + 15).tolist())
        target.publish_ns.extend(_gather_u64(raw, offsets + 23).tolist())
        target.payloads.extend([plain[a:b] for a, b in zip((offsets + 31).tolist(),
                                                            ends.tolist(), strict=True)])
        return True

    def _damaged(self, reason: str, top: bool) -> bool:
        self.out.complete = False
        self.out.error = reason
        return False


_FOOTER = struct.Struct("<BQQQI")


def _gather_u64(raw: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Little-endian u64 values starting at byte offsets ``at`` of ``raw``."""
    return raw[at[:, None] + np.arange(8)].copy().view("<u8").ravel()


def _read_summary_channels(scanner: _Scanner, buf: bytes) -> None:
    """Register the schemas and channels of a complete file's summary section, if any.

    Footer: ``opcode 0x02, length 20, summary_start:u64, summary_offset_start:u64,
    summary_crc:u32`` followed by the closing magic. A truncated file has none; then channels
    are learnt while walking and every chunk is walked.
    """
    end = len(buf) - len(MAGIC) - _FOOTER.size
    if end < len(MAGIC) or not buf.endswith(MAGIC):
        return
    try:
        op, length, summary_start, _offsets, _crc = _FOOTER.unpack_from(buf, end)
    except struct.error:
        return
    if op != OP_FOOTER or length != 20 or not len(MAGIC) <= summary_start < end:
        return
    pos = summary_start
    try:
        while pos < end:
            op, length = _REC.unpack_from(buf, pos)
            body = buf[pos + 9:pos + 9 + length]
            if op == OP_SCHEMA:
                (sid,) = _U16.unpack_from(body, 0)
                scanner.schemas[sid], _ = _string(body, 2)
            elif op == OP_CHANNEL:
                scanner.channel(body)
            pos += 9 + length
    except (struct.error, UnicodeDecodeError):
        return
    scanner.channels_known = True


def scan(path: Path | str, topics: Iterable[str] | None = None) -> RawSession:
    """Read ``path`` and keep the raw messages of ``topics`` (all topics when None).

    Metadata, attachments and per-topic message counts are always collected. Raises
    :class:`McapFormatError` naming the file when it is missing or not MCAP.
    """
    path = Path(path)
    if not path.is_file():
        raise McapFormatError(f"{path}: no such file")
    data = path.read_bytes()
    if not data.startswith(MAGIC):
        raise McapFormatError(f"{path}: not an MCAP file (bad magic bytes)")
    scanner = _Scanner(path, set(topics) if topics is not None else None)
    buf = bytes(data)
    _read_summary_channels(scanner, buf)
    try:
        finished = scanner.records(buf, len(MAGIC), len(buf), top=True)
    except (struct.error, UnicodeDecodeError) as exc:
        scanner.out.complete, scanner.out.error = False, f"damaged record: {exc}"
        finished = False
    if finished and scanner.out.complete:
        # ran off the end without a DataEnd record: the file was cut off between records
        scanner.out.complete, scanner.out.error = False, "no data-end record (truncated file)"
    out = scanner.out
    out.message_counts = {out.channel_topics[c]: n for c, n in scanner.counts.items()}
    return out
