"""Force-plate wire protocol: what a DAQ/network bridge (or the Bertec SDK bridge) sends.

A bridge next to the plate (the Bertec Device SDK on a Windows PC, a DAQ reading the
amplifier's analog outputs, or :mod:`devices.forceplate.twin`) streams one framed binary
message per plate sample over TCP or a serial line. This module is the whole contract: frame
layout, message types, status codes, axes and units. It is pure (``struct`` and
``binascii`` only) and imports nothing else of exolab, so a bridge written elsewhere can copy
it as is.

Frame layout (every multi-byte field little-endian)::

    offset  size  type   field
    0       2     u8[2]  sync bytes 0xA5 0x5A
    2       1     u8     protocol version (1)
    3       1     u8     message type: 1 DATA, 2 STATUS, 3 HELLO, 4 COMMAND
    4       2     u16    payload length n (0..MAX_PAYLOAD)
    6       4     u32    counter (see below)
    10      8     u64    device timestamp, ns (the device's own clock)
    18      n     ...    payload (by message type, below)
    18+n    2     u16    CRC-16/CCITT-FALSE of bytes [0, 18+n): poly 0x1021, init 0xFFFF,
                         not reflected, no final XOR (check value 0x29B1 for "123456789")

``counter``: in DATA, the device frame counter (+1 per sample, wraps at 2**32; a jump means
frames were lost); in STATUS and HELLO, the counter the next DATA frame will carry (where the
event sits in the stream); in COMMAND (host -> device), the host's command sequence number.
``timestamp``: device time of the sample or event, integer ns (host time in COMMAND).

Payloads::

    DATA (n = 26):  u8 aux, u8 sync, f32 Fx, Fy, Fz [N], f32 Mx, My, Mz [N m]
    STATUS:         i32 status code (:class:`Status`), u8 k, k bytes UTF-8 text
    HELLO:          f32 rate [Hz], f32 surface offset h [m], str8 serial, str8 model,
                    u8 channel count c, c x str8 channel name
    COMMAND (n=1):  u8 command code (:class:`Command`)

``str8`` is a u8 length followed by that many UTF-8 bytes. ``aux`` and ``sync`` are the
Bertec SDK's rolling 8-bit pin samples (MSB = current level); bridges without pins send 0.
A data frame is ``DATA_FRAME_SIZE = 46`` bytes (46 kB/s at 1000 Hz).

Plate frame (the channels on the wire)
--------------------------------------
The Bertec convention: the wrench is what the subject exerts *on the plate*, at the
transducer origin, in plate axes ``x_plate`` anterior, ``y_plate`` to the subject's right,
``z_plate`` down (right-handed). A standing subject therefore gives a positive ``Fz``. The
contact surface lies a distance ``h`` (HELLO ``surface offset``, e.g. a cover's thickness)
above the transducer origin, i.e. at ``z_plate = -h``. Bridges send calibrated SI channels
(N, N m) when they can; a DAQ bridge sending volts says so by its channel names and the host
applies scale factors (``devices.forceplate.calibration``).

Centre of pressure (Bertec's formula, plate frame, on the contact surface)::

    COPx = (-h Fx - My) / Fz        COPy = (-h Fy + Mx) / Fz
    Tz   = Mz - COPx Fy + COPy Fx    (free moment about z_plate)

Bertec worked example (h = 0.015 m): Fx = -145.0, Fy = 223.5, Fz = 714.8 N, Mx = 92.9,
My = -17.3 N m give COPx = 0.027 m, COPy = 0.125 m.

Plate -> lab mapping
--------------------
Lab axes (``scenes_spec.conventions``): x anterior, y left, z up, origin at the plate surface
centre. A rotation of 180 degrees about x, and the origin ``h`` above the transducer::

    x_lab = x_plate      y_lab = -y_plate      z_lab = -z_plate - h   (points)
    axis signs PLATE_TO_LAB_AXES = (+1, -1, -1)                        (vectors)

Ground reaction force on the subject in lab axes is ``grf = -(R F_plate)``:
``grf_x = -Fx``, ``grf_y = +Fy``, ``grf_z = +Fz``; the COP in the lab is
``cop_x = COPx``, ``cop_y = -COPy``; the free moment on the subject about lab +z equals
``Tz`` (the two sign flips cancel). Note ``Fx / Fz = -grf_x / grf_z``, the foot-force angle
``q`` of ``scenes_spec.conventions``.

Connection sequence
-------------------
On connection the device sends HELLO, then STATUS events following the Bertec SDK
(LOOKING_FOR_DEVICES -45, INITIALIZING_DEVICES -46, DEVICES_READY -50, STREAM_SUCCESSFUL
-551, optionally AUTOZERO_WORKING -51 and AUTOZERO_ZEROFOUND -52), and DATA frames once the
stream is up. NO_DATA_RECEIVED (-11) and DEVICE_HAS_FAULTED (-12) may arrive at any time. The
host may send COMMAND SEND_HELLO (for instance after opening a serial port whose bridge is
already running) and SEND_STATUS; a device ignores commands it does not know.

Golden bytes (the worked example as a DATA frame: counter 1000, timestamp 1 s, aux 0x80,
sync 0x01, Mz = 1.25 N m)::

    a5 5a 01 01 1a 00 e8 03 00 00 00 ca 9a 3b 00 00
    00 00 80 01 00 00 11 c3 00 80 5f 43 33 b3 32 44
    cd cc b9 42 66 66 8a c1 00 00 a0 3f b1 ed

and a STATUS STREAM_SUCCESSFUL event (counter 0, timestamp 0, no text)::

    a5 5a 01 02 05 00 00 00 00 00 00 00 00 00 00 00
    00 00 d9 fd ff ff 00 7b e4
"""

from __future__ import annotations

import binascii
import enum
import struct
from dataclasses import dataclass
from typing import NamedTuple

__all__ = [
    "CHANNEL_NAMES",
    "CHANNEL_UNITS",
    "COMMAND_PAYLOAD",
    "CRC",
    "DATA_FRAME",
    "DATA_FRAME_SIZE",
    "DATA_PAYLOAD",
    "DATA_PAYLOAD_SIZE",
    "HEADER",
    "HEADER_SIZE",
    "MAX_PAYLOAD",
    "PLATE_TO_LAB_AXES",
    "SYNC",
    "VERSION",
    "Command",
    "CommandMessage",
    "DataMessage",
    "HelloMessage",
    "Message",
    "MessageType",
    "Status",
    "StatusMessage",
    "WireError",
    "crc16_ccitt",
    "decode_frame",
    "decode_payload",
    "encode_command",
    "encode_data",
    "encode_frame",
    "encode_hello",
    "encode_message",
    "encode_status",
    "status_name",
]

SYNC = b"\xa5\x5a"
"""Two sync bytes that start every frame."""
VERSION = 1
"""Protocol version this module speaks."""
MAX_PAYLOAD = 1024
"""Largest payload a receiver accepts, bytes (a HELLO with 32 named channels fits)."""
COUNTER_MODULO = 1 << 32
"""The frame counter wraps here."""

HEADER = struct.Struct("<2sBBHIQ")
"""sync, version, type, payload length, counter, timestamp (18 bytes)."""
HEADER_SIZE = HEADER.size
CRC = struct.Struct("<H")
DATA_PAYLOAD = struct.Struct("<BB6f")
"""aux, sync, Fx, Fy, Fz, Mx, My, Mz (26 bytes)."""
DATA_PAYLOAD_SIZE = DATA_PAYLOAD.size
DATA_FRAME = struct.Struct("<2sBBHIQBB6f")
"""A whole DATA frame up to (not including) its CRC (44 bytes)."""
DATA_FRAME_SIZE = DATA_FRAME.size + CRC.size
STATUS_HEAD = struct.Struct("<iB")
HELLO_HEAD = struct.Struct("<ff")
COMMAND_PAYLOAD = struct.Struct("<B")

CHANNEL_NAMES = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
"""Order of the six DATA channels (plate frame)."""
CHANNEL_UNITS = ("N", "N", "N", "N m", "N m", "N m")
PLATE_TO_LAB_AXES = (1, -1, -1)
"""Sign of each plate axis in the lab: ``v_lab = diag(PLATE_TO_LAB_AXES) v_plate``."""


class WireError(ValueError):
    """A byte string is not a valid frame (bad sync, version, length, CRC or payload)."""


class MessageType(enum.IntEnum):
    """Message type byte (offset 3)."""

    DATA = 1
    STATUS = 2
    HELLO = 3
    COMMAND = 4


class Status(enum.IntEnum):
    """Bertec Device SDK status codes carried by STATUS messages (SDK >= 2.50)."""

    NOERROR = 0
    DATA_BUFFER_OVERFLOW = -4
    NO_DEVICES_FOUND = -5
    NO_DATA_RECEIVED = -11
    DEVICE_HAS_FAULTED = -12
    LOOKING_FOR_DEVICES = -45
    INITIALIZING_DEVICES = -46
    DEVICES_READY = -50
    AUTOZERO_WORKING = -51
    AUTOZERO_ZEROFOUND = -52
    STREAM_STARTING = -550
    STREAM_SUCCESSFUL = -551
    STREAM_FAILURE = -552


def status_name(code: int) -> str:
    """Name of a status code, or ``"UNKNOWN(<code>)"`` for codes outside :class:`Status`."""
    try:
        return Status(code).name
    except ValueError:
        return f"UNKNOWN({code})"


class Command(enum.IntEnum):
    """Host -> device command codes (COMMAND payload)."""

    SEND_HELLO = 1
    SEND_STATUS = 2


class DataMessage(NamedTuple):
    """One plate sample: plate-frame wrench at the transducer origin (module docstring).

    Forces in N, moments in N m, ``timestamp_ns`` on the device clock.
    """

    counter: int
    timestamp_ns: int
    aux: int
    sync: int
    fx: float
    fy: float
    fz: float
    mx: float
    my: float
    mz: float

    @property
    def wrench(self) -> tuple[float, float, float, float, float, float]:
        """(Fx, Fy, Fz, Mx, My, Mz) in N and N m."""
        return (self.fx, self.fy, self.fz, self.mx, self.my, self.mz)


@dataclass(frozen=True, slots=True)
class StatusMessage:
    """A device status event (``code`` from :class:`Status`, unknown codes kept as int)."""

    counter: int
    timestamp_ns: int
    code: int
    text: str = ""

    @property
    def name(self) -> str:
        return status_name(self.code)


@dataclass(frozen=True, slots=True)
class HelloMessage:
    """Device description sent on connection (and on SEND_HELLO).

    ``rate_hz`` is the DATA rate, ``surface_offset_m`` the height ``h`` of the contact
    surface above the transducer origin (m, >= 0).
    """

    counter: int
    timestamp_ns: int
    rate_hz: float
    surface_offset_m: float
    serial: str
    model: str
    channels: tuple[str, ...] = CHANNEL_NAMES


@dataclass(frozen=True, slots=True)
class CommandMessage:
    """A host -> device command (``seq`` = host command sequence, ``timestamp_ns`` host)."""

    seq: int
    timestamp_ns: int
    command: int


Message = DataMessage | StatusMessage | HelloMessage | CommandMessage


def crc16_ccitt(data: bytes | bytearray | memoryview, value: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, MSB first, no final XOR).

    ``binascii.crc_hqx`` computes exactly this in C; ``crc16_ccitt(b"123456789") == 0x29B1``.
    """
    return binascii.crc_hqx(data, value)


def _check_u32(name: str, value: int) -> int:
    if not 0 <= value < COUNTER_MODULO:
        raise WireError(f"{name} must fit in u32, got {value}")
    return value


def _check_u64(name: str, value: int) -> int:
    if not 0 <= value < 1 << 64:
        raise WireError(f"{name} must fit in u64, got {value}")
    return value


def encode_frame(message_type: int, counter: int, timestamp_ns: int, payload: bytes = b"") -> bytes:
    """Frame ``payload`` with header and CRC (layout in the module docstring).

    Raises
    ------
    WireError
        When a field is out of range or the payload exceeds :data:`MAX_PAYLOAD`.
    """
    if len(payload) > MAX_PAYLOAD:
        raise WireError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    if not 0 <= message_type <= 0xFF:
        raise WireError(f"message type must fit in u8, got {message_type}")
    head = HEADER.pack(SYNC, VERSION, message_type, len(payload),
                       _check_u32("counter", counter), _check_u64("timestamp_ns", timestamp_ns))
    body = head + payload
    return body + CRC.pack(binascii.crc_hqx(body, 0xFFFF))


def encode_data(counter: int, timestamp_ns: int, wrench: tuple[float, ...] | list[float],
                aux: int = 0, sync: int = 0) -> bytes:
    """DATA frame for one sample; ``wrench`` = (Fx, Fy, Fz [N], Mx, My, Mz [N m]), plate frame.

    Values are rounded to float32 on the wire. This is the hot path of a bridge (about 2 us).
    """
    try:
        body = DATA_FRAME.pack(SYNC, VERSION, MessageType.DATA, DATA_PAYLOAD_SIZE,
                               counter, timestamp_ns, aux, sync, *wrench)
    except struct.error as exc:
        raise WireError(f"cannot encode data frame: {exc}") from exc
    return body + CRC.pack(binascii.crc_hqx(body, 0xFFFF))


def _str8(text: str) -> bytes:
    raw = text.encode("utf-8")
    if len(raw) > 255:
        raise WireError(f"string of {len(raw)} bytes exceeds 255: {text[:20]!r}...")
    return bytes((len(raw),)) + raw


def encode_status(code: int, counter: int = 0, timestamp_ns: int = 0, text: str = "") -> bytes:
    """STATUS frame with a status ``code`` (:class:`Status`) and optional UTF-8 ``text``."""
    if not -(1 << 31) <= code < 1 << 31:
        raise WireError(f"status code must fit in i32, got {code}")
    raw = text.encode("utf-8")
    if len(raw) > 255:
        raise WireError("status text exceeds 255 bytes")
    return encode_frame(MessageType.STATUS, counter, timestamp_ns,
                        STATUS_HEAD.pack(code, len(raw)) + raw)


def encode_hello(rate_hz: float, surface_offset_m: float, serial: str, model: str = "",
                 channels: tuple[str, ...] | list[str] = CHANNEL_NAMES, counter: int = 0,
                 timestamp_ns: int = 0) -> bytes:
    """HELLO frame describing the device (rate [Hz], surface offset h [m], names)."""
    if len(channels) > 255:
        raise WireError("at most 255 channels")
    payload = (HELLO_HEAD.pack(rate_hz, surface_offset_m) + _str8(serial) + _str8(model)
               + bytes((len(channels),)) + b"".join(_str8(name) for name in channels))
    return encode_frame(MessageType.HELLO, counter, timestamp_ns, payload)


def encode_command(command: int, seq: int = 0, timestamp_ns: int = 0) -> bytes:
    """COMMAND frame (host -> device)."""
    if not 0 <= command <= 0xFF:
        raise WireError(f"command must fit in u8, got {command}")
    return encode_frame(MessageType.COMMAND, seq, timestamp_ns, COMMAND_PAYLOAD.pack(command))


def encode_message(message: Message) -> bytes:
    """Encode any decoded message back to its frame (inverse of :func:`decode_frame`)."""
    if isinstance(message, DataMessage):
        return encode_data(message.counter, message.timestamp_ns, message.wrench,
                           message.aux, message.sync)
    if isinstance(message, StatusMessage):
        return encode_status(message.code, message.counter, message.timestamp_ns, message.text)
    if isinstance(message, HelloMessage):
        return encode_hello(message.rate_hz, message.surface_offset_m, message.serial,
                            message.model, message.channels, message.counter,
                            message.timestamp_ns)
    if isinstance(message, CommandMessage):
        return encode_command(message.command, message.seq, message.timestamp_ns)
    raise TypeError(f"not a force-plate message: {message!r}")


class _Reader:
    """Cursor over a payload that raises :class:`WireError` when it runs out."""

    __slots__ = ("data", "pos")

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.pos = 0

    def take(self, n: int) -> bytes:
        if self.pos + n > len(self.data):
            raise WireError("payload too short")
        chunk = self.data[self.pos : self.pos + n]
        self.pos += n
        return chunk

    def str8(self) -> str:
        (n,) = self.take(1)
        try:
            return self.take(n).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise WireError(f"invalid UTF-8 string: {exc}") from exc

    def done(self) -> None:
        if self.pos != len(self.data):
            raise WireError(f"{len(self.data) - self.pos} trailing payload bytes")


def decode_payload(message_type: int, counter: int, timestamp_ns: int, payload: bytes) -> Message:
    """Decode a payload whose header fields are already known.

    Raises
    ------
    WireError
        On an unknown type or a malformed payload.
    """
    if message_type == MessageType.DATA:
        if len(payload) != DATA_PAYLOAD_SIZE:
            raise WireError(f"DATA payload must be {DATA_PAYLOAD_SIZE} bytes, got {len(payload)}")
        return DataMessage(counter, timestamp_ns, *DATA_PAYLOAD.unpack(payload))
    reader = _Reader(bytes(payload))
    if message_type == MessageType.STATUS:
        code, n = STATUS_HEAD.unpack(reader.take(STATUS_HEAD.size))
        try:
            text = reader.take(n).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise WireError(f"invalid UTF-8 status text: {exc}") from exc
        reader.done()
        return StatusMessage(counter, timestamp_ns, code, text)
    if message_type == MessageType.HELLO:
        rate, offset = HELLO_HEAD.unpack(reader.take(HELLO_HEAD.size))
        serial = reader.str8()
        model = reader.str8()
        (count,) = reader.take(1)
        channels = tuple(reader.str8() for _ in range(count))
        reader.done()
        return HelloMessage(counter, timestamp_ns, rate, offset, serial, model, channels)
    if message_type == MessageType.COMMAND:
        (command,) = COMMAND_PAYLOAD.unpack(reader.take(COMMAND_PAYLOAD.size))
        reader.done()
        return CommandMessage(counter, timestamp_ns, command)
    raise WireError(f"unknown message type {message_type}")


def decode_frame(frame: bytes | bytearray | memoryview) -> Message:
    """Decode exactly one complete frame (sync, version, length, CRC and payload checked).

    Raises
    ------
    WireError
        When any check fails. Streams with garbage need the resynchronising parser
        (``devices.forceplate.codec.FrameParser``), not this function.
    """
    frame = bytes(frame)
    if len(frame) < HEADER_SIZE + CRC.size:
        raise WireError(f"frame too short ({len(frame)} bytes)")
    sync, version, message_type, length, counter, timestamp = HEADER.unpack_from(frame)
    if sync != SYNC:
        raise WireError(f"bad sync bytes {sync.hex()}")
    if version != VERSION:
        raise WireError(f"unsupported protocol version {version}")
    if length > MAX_PAYLOAD or len(frame) != HEADER_SIZE + length + CRC.size:
        raise WireError(f"length field {length} does not match a {len(frame)}-byte frame")
    end = HEADER_SIZE + length
    (crc,) = CRC.unpack_from(frame, end)
    if binascii.crc_hqx(frame[:end], 0xFFFF) != crc:
        raise WireError("CRC mismatch")
    return decode_payload(message_type, counter, timestamp, frame[HEADER_SIZE:end])
