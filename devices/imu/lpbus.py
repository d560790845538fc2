"""LP-BUS codec for LP-RESEARCH LPMS inertial sensors (pure: bytes <-> objects, no I/O).

Frame layout (all multi-byte fields little-endian)::

    offset  size  field
    0       1     start byte 0x3A (":")
    1       2     sensor id ("OpenMAT ID"; replies carry the sensor's id)
    3       2     command id
    5       2     payload length n
    7       n     payload
    7+n     2     LRC: arithmetic sum of the 6 header bytes after the start byte and of
                  every payload byte, truncated to 16 bits
    9+n     2     terminator 0x0D 0x0A

Two firmware generations share this framing but not their command numbers nor their
data-packet layout: legacy ``V0`` (LPMS-B2, -CU2, -URS2, -USBAL2) and ``V1`` (IG1, BE1,
LPMS3); the reference is section 1 of the shared ``device-protocols.md``.

Units and sign conventions of decoded samples (:class:`ImuSample`)
-----------------------------------------------------------------
* Accelerations: the firmware reports g; the codec multiplies by standard gravity
  ``STANDARD_GRAVITY_MPS2 = 9.80665`` m/s^2 per g. Nothing else changes: the values stay
  in the sensor frame (axes as printed on the housing) with the sensor's own sign, i.e. at
  rest the accelerometer vector has a magnitude of about 9.81 m/s^2 along the vertical
  sensor axis, with the sign the sensor reports (the reference CU3 capture reads about
  -1.01 g on its y axis). Mapping to the lab frame (x anterior, y medial-lateral, z up) and
  any sign flip belong to the mounting calibration in the driver, not to the codec.
* Angular rates in rad/s and angles in rad. V1 firmware sends deg/s and deg unless
  SET_DEGRAD_OUTPUT selected radians; V0 firmware sends rad/s and rad.
* Magnetic field in tesla (wire: microtesla), pressure in Pa (wire: kPa), altitude and
  heave in m, temperature in degrees Celsius, quaternion (w, x, y, z) unitless.
* Device time: the raw u32 counter is kept as ``timestamp_ticks``; ``timestamp_s`` is the
  counter times the tick (V1: 0.002 s; V0: 0.0025 s, or 0.00125 s above 400 Hz).
"""

from __future__ import annotations

import enum
import functools
import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DEFAULT_MAX_PAYLOAD",
    "DEFAULT_SENSOR_ID",
    "MAX_PAYLOAD_LIMIT",
    "STANDARD_GRAVITY_MPS2",
    "START_BYTE",
    "TERMINATOR",
    "Command",
    "CommandV0",
    "CommandV1",
    "DataFormat",
    "Frame",
    "Generation",
    "ImuSample",
    "LpbusDecodeError",
    "LpbusParser",
    "Request",
    "ack",
    "count_missed_frames",
    "decode_firmware_version",
    "decode_imu_data",
    "decode_imu_data_batch",
    "decode_string",
    "decode_u32",
    "detect_generation",
    "encode_frame",
    "encode_imu_data",
    "encode_imu_frame",
    "get_firmware_info",
    "get_imu_data",
    "get_sensor_model",
    "get_serial_number",
    "get_stream_freq",
    "get_transmit_data",
    "goto_command_mode",
    "goto_stream_mode",
    "lrc",
    "nack",
    "set_degrad_output",
    "set_stream_freq",
    "set_transmit_data",
    "string_reply",
    "u32_reply",
    "write_registers",
]

START_BYTE = 0x3A
"""First byte of every frame (ASCII ``:``)."""
TERMINATOR = b"\r\n"
"""Last two bytes of every frame."""
DEFAULT_SENSOR_ID = 1
"""Factory default OpenMAT id; also used on host-to-sensor frames (OpenZen sends 0)."""
DEFAULT_MAX_PAYLOAD = 512
"""Parser default cap on the payload length, bytes."""
MAX_PAYLOAD_LIMIT = 0xFFFF
"""Largest payload length the u16 length field can express, bytes."""
STANDARD_GRAVITY_MPS2 = 9.80665
"""Conversion factor from g to m/s^2 (standard gravity, exact by definition)."""

_HEADER = struct.Struct("<HHH")  # sensor id, command, payload length (after the start byte)
_FOOTER = struct.Struct("<HH")  # LRC, terminator read as a u16
_U32 = struct.Struct("<I")
_TERMINATOR_U16 = 0x0A0D  # b"\r\n" read as a little-endian u16
_FRAME_OVERHEAD = 11  # start byte + header (6) + LRC (2) + terminator (2), bytes
_ADLER_EXACT_SPAN = 256  # up to this many bytes, the Adler-32 "A" sum is the exact byte sum
_STRING_REPLY_SIZE = 24  # char[24] replies (model, firmware info, serial number)


class LpbusDecodeError(ValueError):
    """A payload does not match the layout it is decoded with."""


class Generation(enum.Enum):
    """LPMS firmware generation, which fixes command numbers and the data layout."""

    V0 = "v0"
    """Legacy firmware: LPMS-B2, -CU2, -URS2, -USBAL2 (OpenZen ``EDevicePropertyV0``)."""
    V1 = "v1"
    """IG1, BE1 and LPMS3 firmware (OpenZen ``EDevicePropertyV1``)."""


class Command(enum.IntEnum):
    """Command ids shared by both generations."""

    ACK = 0
    NACK = 1
    GOTO_COMMAND_MODE = 6
    GOTO_STREAM_MODE = 7
    GET_IMU_DATA = 9
    """Also the command id of every streamed data packet."""


class CommandV0(enum.IntEnum):
    """Legacy (V0) command ids with unambiguous names in the reference."""

    ACK = 0
    NACK = 1
    GET_CONFIG = 4
    GET_STATUS = 5
    GOTO_COMMAND_MODE = 6
    GOTO_STREAM_MODE = 7
    GET_SENSOR_DATA = 9
    SET_TRANSMIT_DATA = 10
    SET_STREAM_FREQ = 11
    WRITE_REGISTERS = 15
    RESTORE_FACTORY = 16
    SET_ORIENTATION_OFFSET = 18
    START_GYRO_CALIBRATION = 22
    SET_STREAM_FORMAT = 45
    GET_FIRMWARE_VERSION = 47
    SET_TIMESTAMP = 66
    SET_DATA_MODE = 75
    RESET_ORIENTATION_OFFSET = 82
    GET_SERIAL_NUMBER = 90
    GET_DEVICE_NAME = 91
    GET_FIRMWARE_INFO = 92
    START_SYNC = 96
    STOP_SYNC = 97
    GET_PING = 98


class CommandV1(enum.IntEnum):
    """IG1 / BE1 / LPMS3 (V1) command ids."""

    ACK = 0
    NACK = 1
    WRITE_REGISTERS = 4
    RESTORE_FACTORY_VALUE = 5
    GOTO_COMMAND_MODE = 6
    GOTO_STREAM_MODE = 7
    GET_SENSOR_STATUS = 8
    GET_IMU_DATA = 9
    GET_SENSOR_MODEL = 20
    GET_FIRMWARE_INFO = 21
    GET_SERIAL_NUMBER = 22
    GET_FILTER_VERSION = 23
    SET_IMU_TRANSMIT_DATA = 30
    GET_IMU_TRANSMIT_DATA = 31
    SET_IMU_ID = 32
    GET_IMU_ID = 33
    SET_STREAM_FREQ = 34
    GET_STREAM_FREQ = 35
    SET_DEGRAD_OUTPUT = 36
    GET_DEGRAD_OUTPUT = 37
    SET_ORIENTATION_OFFSET = 38
    RESET_ORIENTATION_OFFSET = 39
    SET_ACC_RANGE = 50
    GET_ACC_RANGE = 51
    SET_GYR_RANGE = 60
    GET_GYR_RANGE = 61
    START_GYR_CALIBRATION = 62
    SET_MAG_RANGE = 70
    GET_MAG_RANGE = 71
    SET_FILTER_MODE = 90
    GET_FILTER_MODE = 91
    SET_UART_BAUDRATE = 130
    GET_UART_BAUDRATE = 131
    SET_UART_FORMAT = 132
    GET_UART_FORMAT = 133
    SET_LPBUS_DATA_PRECISION = 136
    GET_LPBUS_DATA_PRECISION = 137
    SET_TIMESTAMP = 152


# --------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------


def _byte_sum(data: bytes | memoryview) -> int:
    """Sum of all bytes of ``data`` (exact, not truncated)."""
    total = 0
    for offset in range(0, len(data), _ADLER_EXACT_SPAN):
        # Adler-32 starts its "A" sum at 1 and reduces it modulo 65521; for at most 256
        # bytes the sum stays below 65521, so A - 1 is the exact byte sum (C speed).
        chunk = data[offset : offset + _ADLER_EXACT_SPAN]
        total += (zlib.adler32(chunk) & 0xFFFF) - 1
    return total


def lrc(data: bytes | memoryview) -> int:
    """LP-BUS checksum: arithmetic byte sum truncated to 16 bits.

    Parameters
    ----------
    data : bytes
        The six header bytes (sensor id, command, length) followed by the payload.

    Returns
    -------
    int
        The 16-bit LRC.
    """
    return _byte_sum(data) & 0xFFFF


def _check_u16(name: str, value: int) -> None:
    if not 0 <= value <= 0xFFFF:
        raise ValueError(f"{name} must fit in an unsigned 16-bit field, got {value}")


def encode_frame(sensor_id: int, command: int, payload: bytes = b"") -> bytes:
    """Encode one LP-BUS frame.

    Parameters
    ----------
    sensor_id : int
        OpenMAT id, 0..65535.
    command : int
        Command id, 0..65535.
    payload : bytes
        Frame data, at most 65535 bytes.

    Returns
    -------
    bytes
        ``0x3A``, header, payload, LRC and ``CR LF``.

    Raises
    ------
    ValueError
        If a field does not fit its u16 slot.
    """
    _check_u16("sensor_id", sensor_id)
    _check_u16("command", command)
    _check_u16("payload length", len(payload))
    header = _HEADER.pack(sensor_id, command, len(payload))
    checksum = (_byte_sum(header) + _byte_sum(payload)) & 0xFFFF
    return b":" + header + bytes(payload) + _FOOTER.pack(checksum, _TERMINATOR_U16)


@dataclass(frozen=True, slots=True)
class Frame:
    """One validated LP-BUS frame.

    Attributes
    ----------
    sensor_id : int
        OpenMAT id of the sender (host frames: the addressed sensor).
    command : int
        Command id; its meaning depends on the :class:`Generation`.
    payload : bytes
        Frame data.
    """

    sensor_id: int
    command: int
    payload: bytes = b""

    def to_bytes(self) -> bytes:
        """Encode this frame with :func:`encode_frame`."""
        return encode_frame(self.sensor_id, self.command, self.payload)

    @property
    def is_ack(self) -> bool:
        """True for an acknowledgement (command 0)."""
        return self.command == Command.ACK

    @property
    def is_nack(self) -> bool:
        """True for a negative acknowledgement (command 1)."""
        return self.command == Command.NACK


class LpbusParser:
    """Incremental, resynchronising LP-BUS frame parser.

    Feed it whatever the transport returns; it keeps a partial frame between calls. A
    candidate frame starts at any ``0x3A`` byte and is accepted only when its length is at
    most ``max_payload`` and both its LRC and its terminator are right. After a rejection
    the search restarts one byte after the rejected start byte, because ``0x3A`` also
    occurs inside float payloads; so garbage or a truncated frame never costs a following
    good frame.

    Parameters
    ----------
    max_payload : int
        Largest payload length accepted, bytes (0..65535). Headers announcing more are
        rejected at once instead of waiting for that many bytes.

    Attributes
    ----------
    good_frames : int
        Frames accepted.
    bad_checksum : int
        Complete candidates with the right terminator but a wrong LRC.
    bad_terminator : int
        Complete candidates whose last two bytes are not ``CR LF``.
    truncated_frames : int
        Candidates still incomplete when :meth:`flush` was called.
    oversize_headers : int
        Candidates rejected because the announced length exceeds ``max_payload``; most are
        stray ``0x3A`` bytes, so they are not counted in :attr:`bad_frames`.
    skipped_bytes : int
        Bytes that belong to no accepted frame. Once the parser is flushed, bytes fed =
        bytes of accepted frames + ``skipped_bytes``.
    """

    __slots__ = (
        "_pending",
        "bad_checksum",
        "bad_terminator",
        "good_frames",
        "max_payload",
        "oversize_headers",
        "skipped_bytes",
        "truncated_frames",
    )

    def __init__(self, max_payload: int = DEFAULT_MAX_PAYLOAD) -> None:
        if not 0 <= max_payload <= MAX_PAYLOAD_LIMIT:
            raise ValueError(f"max_payload must be in 0..{MAX_PAYLOAD_LIMIT}, got {max_payload}")
        self.max_payload = max_payload
        self._pending = b""
        self.good_frames = 0
        self.bad_checksum = 0
        self.bad_terminator = 0
        self.truncated_frames = 0
        self.oversize_headers = 0
        self.skipped_bytes = 0

    @property
    def bad_frames(self) -> int:
        """Rejected candidates with a plausible header: bad LRC, bad terminator, truncated."""
        return self.bad_checksum + self.bad_terminator + self.truncated_frames

    @property
    def pending_bytes(self) -> int:
        """Bytes held back as the start of an incomplete frame."""
        return len(self._pending)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add received bytes and return the frames they complete, in stream order.

        Parameters
        ----------
        data : bytes-like
            Bytes as read from the transport, any length (may split frames anywhere).

        Returns
        -------
        list of Frame
            Frames completed by this call; never raises on bad input.
        """
        buffer = self._pending + bytes(data) if self._pending else bytes(data)
        return self._scan(buffer, final=False)

    def flush(self) -> list[Frame]:
        """End of stream: resolve the held-back tail, then forget it.

        An incomplete candidate is counted in :attr:`truncated_frames` and scanning
        resumes one byte after its start, so complete frames inside it are still found.

        Returns
        -------
        list of Frame
            Frames found in the tail.
        """
        buffer, self._pending = self._pending, b""
        return self._scan(buffer, final=True)

    def _scan(self, buffer: bytes, *, final: bool) -> list[Frame]:
        frames: list[Frame] = []
        append = frames.append
        find = buffer.find
        unpack_header = _HEADER.unpack_from
        unpack_footer = _FOOTER.unpack_from
        adler32 = zlib.adler32
        max_payload = self.max_payload
        exact_span = _ADLER_EXACT_SPAN
        end_of_data = len(buffer)
        view = memoryview(buffer)
        good = bad_checksum = bad_terminator = truncated = oversize = skipped = 0
        position = 0
        while True:
            start = find(b":", position)
            if start < 0:
                skipped += end_of_data - position
                position = end_of_data
                break
            skipped += start - position
            if start + 7 > end_of_data:  # header incomplete
                if not final:
                    position = start
                    break
                truncated += 1
                skipped += 1
                position = start + 1
                continue
            sensor_id, command, length = unpack_header(buffer, start + 1)
            if length > max_payload:
                oversize += 1
                skipped += 1
                position = start + 1
                continue
            data_end = start + 7 + length
            frame_end = data_end + 4
            if frame_end > end_of_data:  # body incomplete
                if not final:
                    position = start
                    break
                truncated += 1
                skipped += 1
                position = start + 1
                continue
            checksum, terminator = unpack_footer(buffer, data_end)
            if terminator != _TERMINATOR_U16:
                bad_terminator += 1
                skipped += 1
                position = start + 1
                continue
            span = view[start + 1 : data_end]
            total = (  # Adler-32's "A" sum minus 1 is the exact byte sum up to 256 bytes
                (adler32(span) & 0xFFFF) - 1 if length + 6 <= exact_span else _byte_sum(span)
            )
            if total & 0xFFFF != checksum:
                bad_checksum += 1
                skipped += 1
                position = start + 1
                continue
            append(Frame(sensor_id, command, buffer[start + 7 : data_end]))
            good += 1
            position = frame_end
        view.release()
        self._pending = buffer[position:] if position < end_of_data else b""
        self.good_frames += good
        self.bad_checksum += bad_checksum
        self.bad_terminator += bad_terminator
        self.truncated_frames += truncated
        self.oversize_headers += oversize
        self.skipped_bytes += skipped
        return frames


# --------------------------------------------------------------------------------------
# Commands (host -> sensor) and replies (sensor -> host, for the twin)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Request:
    """A host-to-sensor command frame and the reply command that answers it.

    Attributes
    ----------
    frame : Frame
        The command frame.
    reply_command : int
        ``Command.ACK`` for SET and mode commands, the command's own id for GET commands.
        A NACK (command 1) can answer either.
    """

    frame: Frame
    reply_command: int

    def to_bytes(self) -> bytes:
        """Encode the command frame."""
        return self.frame.to_bytes()

    def is_answered_by(self, reply: Frame) -> bool:
        """True when ``reply`` is the expected answer or a NACK."""
        return reply.command in (self.reply_command, Command.NACK)


def _set(sensor_id: int, command: int, payload: bytes = b"") -> Request:
    return Request(Frame(sensor_id, int(command), payload), int(Command.ACK))


def _get(sensor_id: int, command: int) -> Request:
    return Request(Frame(sensor_id, int(command)), int(command))


def _u32(value: int) -> bytes:
    if not 0 <= value <= 0xFFFFFFFF:
        raise ValueError(f"value must fit in an unsigned 32-bit field, got {value}")
    return _U32.pack(value)


def _by_generation(generation: Generation, v0: int, v1: int) -> int:
    return v1 if Generation(generation) is Generation.V1 else v0


def goto_command_mode(sensor_id: int = DEFAULT_SENSOR_ID) -> Request:
    """GOTO_COMMAND_MODE (6), answered by ACK; the same on both generations."""
    return _set(sensor_id, Command.GOTO_COMMAND_MODE)


def goto_stream_mode(sensor_id: int = DEFAULT_SENSOR_ID) -> Request:
    """GOTO_STREAM_MODE (7), answered by ACK; the same on both generations."""
    return _set(sensor_id, Command.GOTO_STREAM_MODE)


def get_imu_data(sensor_id: int = DEFAULT_SENSOR_ID) -> Request:
    """GET_IMU_DATA (9): poll one data packet (answered by a command-9 frame)."""
    return _get(sensor_id, Command.GET_IMU_DATA)


def get_sensor_model(generation: Generation, sensor_id: int = DEFAULT_SENSOR_ID) -> Request:
    """Model string: GET_SENSOR_MODEL (20) on V1, GET_DEVICE_NAME (91) on V0."""
    command = _by_generation(generation, CommandV0.GET_DEVICE_NAME, CommandV1.GET_SENSOR_MODEL)
    return _get(sensor_id, command)


def get_firmware_info(generation: Generation, sensor_id: int = DEFAULT_SENSOR_ID) -> Request:
    """Firmware string: GET_FIRMWARE_INFO, 21 on V1 (also the generation probe), 92 on V0."""
    command = _by_generation(generation, CommandV0.GET_FIRMWARE_INFO, CommandV1.GET_FIRMWARE_INFO)
    return _get(sensor_id, command)


def get_serial_number(generation: Generation, sensor_id: int = DEFAULT_SENSOR_ID) -> Request:
    """Serial number string: 22 on V1, 90 on V0."""
    command = _by_generation(generation, CommandV0.GET_SERIAL_NUMBER, CommandV1.GET_SERIAL_NUMBER)
    return _get(sensor_id, command)


def set_stream_freq(
    freq_hz: int, generation: Generation, sensor_id: int = DEFAULT_SENSOR_ID
) -> Request:
    """SET_STREAM_FREQ with a u32 rate in Hz: 34 on V1, 11 on V0; answered by ACK.

    Parameters
    ----------
    freq_hz : int
        Stream rate, Hz. Firmware accepts only some values (V1 IG1: 5, 10, 50, 100, 500;
        V0: 5, 10, 25, 50, 100, 200, 400, some 800); the codec does not round.
    generation : Generation
        Firmware generation of the sensor.
    sensor_id : int
        Addressed sensor.
    """
    command = _by_generation(generation, CommandV0.SET_STREAM_FREQ, CommandV1.SET_STREAM_FREQ)
    return _set(sensor_id, command, _u32(freq_hz))


def get_stream_freq(sensor_id: int = DEFAULT_SENSOR_ID) -> Request:
    """GET_STREAM_FREQ (35, V1 only; V0 reports its rate code in GET_CONFIG bits 0-2)."""
    return _get(sensor_id, CommandV1.GET_STREAM_FREQ)


def set_transmit_data(
    mask: int, generation: Generation, sensor_id: int = DEFAULT_SENSOR_ID
) -> Request:
    """Select the data-packet blocks with a u32 bit mask: 30 on V1, 10 on V0; ACK."""
    command = _by_generation(
        generation, CommandV0.SET_TRANSMIT_DATA, CommandV1.SET_IMU_TRANSMIT_DATA
    )
    return _set(sensor_id, command, _u32(mask))


def get_transmit_data(generation: Generation, sensor_id: int = DEFAULT_SENSOR_ID) -> Request:
    """Read the transmit mask back: GET_IMU_TRANSMIT_DATA (31) on V1, GET_CONFIG (4) on V0.

    The V0 GET_CONFIG word holds the output bits together with other configuration
    (the sampling-rate code in bits 0-2).
    """
    command = _by_generation(generation, CommandV0.GET_CONFIG, CommandV1.GET_IMU_TRANSMIT_DATA)
    return _get(sensor_id, command)


def write_registers(generation: Generation, sensor_id: int = DEFAULT_SENSOR_ID) -> Request:
    """Persist the settings in flash: 4 on V1, 15 on V0; answered by ACK."""
    command = _by_generation(generation, CommandV0.WRITE_REGISTERS, CommandV1.WRITE_REGISTERS)
    return _set(sensor_id, command)


def set_degrad_output(radians: bool, sensor_id: int = DEFAULT_SENSOR_ID) -> Request:
    """SET_DEGRAD_OUTPUT (36, V1 only): u32 0 = degrees (default), 1 = radians; ACK."""
    return _set(sensor_id, CommandV1.SET_DEGRAD_OUTPUT, _u32(int(bool(radians))))


def ack(sensor_id: int = DEFAULT_SENSOR_ID) -> Frame:
    """An ACK frame (command 0, no data), as a sensor sends it."""
    return Frame(sensor_id, int(Command.ACK))


def nack(sensor_id: int = DEFAULT_SENSOR_ID) -> Frame:
    """A NACK frame (command 1, no data), as a sensor sends it."""
    return Frame(sensor_id, int(Command.NACK))


def string_reply(
    command: int, text: str, sensor_id: int = DEFAULT_SENSOR_ID, size: int = _STRING_REPLY_SIZE
) -> Frame:
    """A GET reply carrying a NUL-padded ASCII string (model, firmware info, serial).

    Raises
    ------
    ValueError
        If ``text`` is not ASCII or longer than ``size`` bytes.
    """
    raw = text.encode("ascii")
    if len(raw) > size:
        raise ValueError(f"text longer than {size} bytes: {text!r}")
    return Frame(sensor_id, int(command), raw.ljust(size, b"\0"))


def u32_reply(command: int, value: int, sensor_id: int = DEFAULT_SENSOR_ID) -> Frame:
    """A GET reply carrying one u32 (stream frequency, transmit mask, config word)."""
    return Frame(sensor_id, int(command), _u32(value))


def decode_string(payload: bytes) -> str:
    """Decode a char[] reply: ASCII up to the first NUL, trailing blanks removed.

    Non-ASCII bytes are replaced (U+FFFD) rather than raising.
    """
    return payload.split(b"\0", 1)[0].decode("ascii", errors="replace").rstrip()


def decode_u32(payload: bytes) -> int:
    """Decode a u32 reply (stream frequency in Hz, transmit mask, V0 config word).

    Raises
    ------
    LpbusDecodeError
        If the payload is not exactly 4 bytes.
    """
    if len(payload) != _U32.size:
        raise LpbusDecodeError(f"u32 reply needs 4 bytes, got {len(payload)}")
    return _U32.unpack(payload)[0]


def decode_firmware_version(payload: bytes) -> tuple[int, int, int]:
    """Decode the V0 GET_FIRMWARE_VERSION reply: int32[3] (major, minor, patch).

    Raises
    ------
    LpbusDecodeError
        If the payload is not exactly 12 bytes.
    """
    if len(payload) != 12:
        raise LpbusDecodeError(f"firmware version reply needs 12 bytes, got {len(payload)}")
    major, minor, patch = struct.unpack("<3i", payload)
    return major, minor, patch


def detect_generation(firmware_info_reply: Frame | None) -> Generation:
    """Classify a sensor from its answer to command 21 (sent after GOTO_COMMAND_MODE).

    A command-21 reply with a 24-byte string means V1 (IG1/BE1/LPMS3); anything else,
    including no reply (``None``) or a NACK, means legacy V0.
    """
    if (
        firmware_info_reply is not None
        and firmware_info_reply.command == CommandV1.GET_FIRMWARE_INFO
        and len(firmware_info_reply.payload) == _STRING_REPLY_SIZE
    ):
        return Generation.V1
    return Generation.V0


# --------------------------------------------------------------------------------------
# Data packets (command 9)
# --------------------------------------------------------------------------------------


class _Quantity(enum.Enum):
    """Physical kind of a data block; fixes the wire-to-SI conversion."""

    ACCELERATION = "acceleration"  # wire g
    ANGULAR_RATE = "angular_rate"  # wire deg/s or rad/s
    ANGLE = "angle"  # wire deg or rad
    MAGNETIC_FIELD = "magnetic_field"  # wire microtesla
    QUATERNION = "quaternion"  # unitless
    PRESSURE = "pressure"  # wire kPa
    LENGTH = "length"  # wire m (altitude, heave)
    TEMPERATURE = "temperature"  # wire degC


@dataclass(frozen=True, slots=True)
class _BlockSpec:
    field: str
    bit: int
    count: int
    quantity: _Quantity


_ACC, _RATE, _ANGLE = _Quantity.ACCELERATION, _Quantity.ANGULAR_RATE, _Quantity.ANGLE
_MAG, _QUAT = _Quantity.MAGNETIC_FIELD, _Quantity.QUATERNION

# V1 blocks appear in bit order.
_V1_BLOCKS = (
    _BlockSpec("acc_raw_mps2", 0, 3, _ACC),
    _BlockSpec("acc_cal_mps2", 1, 3, _ACC),
    _BlockSpec("gyr0_raw_rads", 2, 3, _RATE),
    _BlockSpec("gyr1_raw_rads", 3, 3, _RATE),
    _BlockSpec("gyr0_bias_cal_rads", 4, 3, _RATE),
    _BlockSpec("gyr1_bias_cal_rads", 5, 3, _RATE),
    _BlockSpec("gyr0_align_cal_rads", 6, 3, _RATE),
    _BlockSpec("gyr1_align_cal_rads", 7, 3, _RATE),
    _BlockSpec("mag_raw_t", 8, 3, _MAG),
    _BlockSpec("mag_cal_t", 9, 3, _MAG),
    _BlockSpec("ang_vel_rads", 10, 3, _RATE),
    _BlockSpec("quat_wxyz", 11, 4, _QUAT),
    _BlockSpec("euler_rad", 12, 3, _ANGLE),
    _BlockSpec("lin_acc_mps2", 13, 3, _ACC),
    _BlockSpec("pressure_pa", 14, 1, _Quantity.PRESSURE),
    _BlockSpec("altitude_m", 15, 1, _Quantity.LENGTH),
    _BlockSpec("temperature_c", 16, 1, _Quantity.TEMPERATURE),
)
# V0 blocks appear in this fixed order (not bit order); the raw-gyro/acc/mag bits fill the
# *_raw fields, following the legacy bit names.
_V0_BLOCKS = (
    _BlockSpec("gyr0_raw_rads", 12, 3, _RATE),
    _BlockSpec("acc_raw_mps2", 11, 3, _ACC),
    _BlockSpec("mag_raw_t", 10, 3, _MAG),
    _BlockSpec("ang_vel_rads", 16, 3, _RATE),
    _BlockSpec("quat_wxyz", 18, 4, _QUAT),
    _BlockSpec("euler_rad", 17, 3, _ANGLE),
    _BlockSpec("lin_acc_mps2", 21, 3, _ACC),
    _BlockSpec("pressure_pa", 9, 1, _Quantity.PRESSURE),
    _BlockSpec("altitude_m", 19, 1, _Quantity.LENGTH),
    _BlockSpec("temperature_c", 13, 1, _Quantity.TEMPERATURE),
    _BlockSpec("heave_m", 14, 1, _Quantity.LENGTH),
)
_LOW_PRECISION_BIT = 22
_V1_KNOWN_BITS = sum(1 << block.bit for block in _V1_BLOCKS) | (1 << _LOW_PRECISION_BIT)
# V0 16-bit fixed-point divisors; the reference gives none for temperature and heave.
_V0_FIXED_POINT_SCALE = {
    _ACC: 1000.0,
    _RATE: 1000.0,
    _MAG: 100.0,
    _QUAT: 10000.0,
    _ANGLE: 10000.0,
    _Quantity.PRESSURE: 100.0,
    _Quantity.LENGTH: 10.0,  # altitude
}
_V1_TICK_S = 0.002
_V0_TICK_S = 0.0025
_V0_FAST_TICK_S = 0.00125  # above 400 Hz
_V0_FAST_RATE_HZ = 400.0


@dataclass(frozen=True, slots=True)
class DataFormat:
    """What a data packet contains: cached from the sensor's configuration.

    Parameters
    ----------
    generation : Generation
        Firmware generation.
    transmit_mask : int
        The u32 transmit-data bit mask (V0: the GET_CONFIG word works as is).
    angles_in_degrees : bool or None
        Whether rates and angles arrive in deg/s and deg. ``None`` means the firmware
        default: degrees on V1 (unless SET_DEGRAD_OUTPUT = 1), radians on V0.
    low_precision : bool or None
        16-bit fixed-point values instead of float32. ``None`` reads bit 22 of the mask.
    stream_freq_hz : float
        Stream rate, Hz; selects the V0 timestamp tick and the expected counter step.
    """

    generation: Generation
    transmit_mask: int
    angles_in_degrees: bool | None = None
    low_precision: bool | None = None
    stream_freq_hz: float = 100.0

    @property
    def degrees(self) -> bool:
        """Resolved angle unit flag (True: deg and deg/s on the wire)."""
        if self.angles_in_degrees is not None:
            return self.angles_in_degrees
        return self.generation is Generation.V1

    @property
    def fixed_point(self) -> bool:
        """Resolved precision flag (True: int16 values on the wire)."""
        if self.low_precision is not None:
            return self.low_precision
        return bool(self.transmit_mask >> _LOW_PRECISION_BIT & 1)

    @property
    def tick_s(self) -> float:
        """Duration of one timestamp tick, s."""
        if self.generation is Generation.V1:
            return _V1_TICK_S
        return _V0_FAST_TICK_S if self.stream_freq_hz > _V0_FAST_RATE_HZ else _V0_TICK_S

    @property
    def ticks_per_frame(self) -> float:
        """Expected timestamp step between consecutive frames, ticks (1 / (f * tick))."""
        return 1.0 / (self.stream_freq_hz * self.tick_s)

    @property
    def payload_length(self) -> int:
        """Length of one data packet in bytes."""
        return _compile_layout(
            self.generation, self.transmit_mask, self.fixed_point, self.degrees
        ).struct.size

    @property
    def fields(self) -> tuple[str, ...]:
        """Names of the :class:`ImuSample` fields this format fills, in wire order."""
        layout = _compile_layout(
            self.generation, self.transmit_mask, self.fixed_point, self.degrees
        )
        return tuple(block.field for block in layout.blocks)


@dataclass(frozen=True, slots=True)
class _CompiledBlock:
    field: str
    start: int  # index of the first value in the unpacked tuple
    count: int
    factor: float  # SI value = wire value * factor


@dataclass(frozen=True, slots=True)
class _Layout:
    struct: struct.Struct
    blocks: tuple[_CompiledBlock, ...]
    fixed_point: bool
    value_count: int


def _si_factor(quantity: _Quantity, degrees: bool) -> float:
    if quantity is _Quantity.ACCELERATION:
        return STANDARD_GRAVITY_MPS2
    if quantity in (_Quantity.ANGULAR_RATE, _Quantity.ANGLE):
        return math.pi / 180.0 if degrees else 1.0
    if quantity is _Quantity.MAGNETIC_FIELD:
        return 1e-6
    if quantity is _Quantity.PRESSURE:
        return 1000.0
    return 1.0


@functools.lru_cache(maxsize=64)
def _compile_layout(generation: Generation, mask: int, fixed_point: bool, degrees: bool) -> _Layout:
    if not 0 <= mask <= 0xFFFFFFFF:
        raise ValueError(f"transmit mask must be a u32, got {mask:#x}")
    if generation is Generation.V1:
        unknown = mask & ~_V1_KNOWN_BITS
        if unknown:
            raise ValueError(f"V1 transmit mask has bits of unknown layout: {unknown:#x}")
        if fixed_point:
            raise ValueError("V1 16-bit (low-precision) scales are not documented")
        specs = _V1_BLOCKS
    else:
        specs = _V0_BLOCKS
    blocks: list[_CompiledBlock] = []
    start = 1  # value 0 is the timestamp
    for spec in specs:
        if not mask >> spec.bit & 1:
            continue
        factor = _si_factor(spec.quantity, degrees)
        if fixed_point:
            scale = _V0_FIXED_POINT_SCALE.get(spec.quantity)
            if scale is None or spec.field == "heave_m":
                raise ValueError(f"no documented 16-bit scale for {spec.field}")
            factor /= scale
        blocks.append(_CompiledBlock(spec.field, start, spec.count, factor))
        start += spec.count
    value_count = start - 1
    code = "<I" + ("h" if fixed_point else "f") * value_count
    return _Layout(struct.Struct(code), tuple(blocks), fixed_point, value_count)


def _layout_of(data_format: DataFormat) -> _Layout:
    return _compile_layout(
        Generation(data_format.generation),
        data_format.transmit_mask,
        data_format.fixed_point,
        data_format.degrees,
    )


Vector3 = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One LPMS data packet in SI units (sensor frame; see the module docstring).

    Blocks not enabled in the transmit mask are ``None``. Field suffixes give units:
    ``_mps2`` m/s^2, ``_rads`` rad/s, ``_rad`` rad, ``_t`` tesla, ``_pa`` Pa, ``_m`` m,
    ``_c`` degrees Celsius.

    Attributes
    ----------
    timestamp_ticks : int
        Raw u32 device counter (keep it to detect gaps; it wraps at 2**32).
    timestamp_s : float
        ``timestamp_ticks`` times the generation's tick, s.
    acc_raw_mps2, acc_cal_mps2 : tuple of 3 float or None
        Raw and calibrated acceleration (specific force), m/s^2.
    gyr0_raw_rads, gyr1_raw_rads, gyr0_bias_cal_rads, gyr1_bias_cal_rads,
    gyr0_align_cal_rads, gyr1_align_cal_rads : tuple of 3 float or None
        Gyroscope 0 / 1: raw, bias-calibrated, alignment-calibrated, rad/s. The LPMS-BE1
        reports its single gyroscope in the gyr1 slots. V0 raw gyro fills ``gyr0_raw``.
    mag_raw_t, mag_cal_t : tuple of 3 float or None
        Magnetic field, T.
    ang_vel_rads : tuple of 3 float or None
        Angular velocity output of the sensor's filter, rad/s.
    quat_wxyz : tuple of 4 float or None
        Orientation quaternion (w, x, y, z).
    euler_rad : tuple of 3 float or None
        Euler angles, rad.
    lin_acc_mps2 : tuple of 3 float or None
        Linear acceleration (gravity removed by the sensor), m/s^2.
    pressure_pa, altitude_m, temperature_c, heave_m : float or None
        Barometric pressure (Pa), altitude (m), temperature (degC), heave (m, V0 only).
    """

    timestamp_ticks: int
    timestamp_s: float
    acc_raw_mps2: Vector3 | None = None
    acc_cal_mps2: Vector3 | None = None
    gyr0_raw_rads: Vector3 | None = None
    gyr1_raw_rads: Vector3 | None = None
    gyr0_bias_cal_rads: Vector3 | None = None
    gyr1_bias_cal_rads: Vector3 | None = None
    gyr0_align_cal_rads: Vector3 | None = None
    gyr1_align_cal_rads: Vector3 | None = None
    mag_raw_t: Vector3 | None = None
    mag_cal_t: Vector3 | None = None
    ang_vel_rads: Vector3 | None = None
    quat_wxyz: Quaternion | None = None
    euler_rad: Vector3 | None = None
    lin_acc_mps2: Vector3 | None = None
    pressure_pa: float | None = None
    altitude_m: float | None = None
    temperature_c: float | None = None
    heave_m: float | None = None

    @property
    def acceleration_mps2(self) -> Vector3 | None:
        """Best available acceleration: calibrated, else raw, m/s^2."""
        return self.acc_cal_mps2 if self.acc_cal_mps2 is not None else self.acc_raw_mps2

    @property
    def angular_rate_rads(self) -> Vector3 | None:
        """Best available angular rate, rad/s.

        Preference: filter output, then alignment-, bias-calibrated, raw (gyro 0 before 1).
        """
        for candidate in (
            self.ang_vel_rads,
            self.gyr0_align_cal_rads,
            self.gyr1_align_cal_rads,
            self.gyr0_bias_cal_rads,
            self.gyr1_bias_cal_rads,
            self.gyr0_raw_rads,
            self.gyr1_raw_rads,
        ):
            if candidate is not None:
                return candidate
        return None


def decode_imu_data(payload: bytes, data_format: DataFormat) -> ImuSample:
    """Decode a command-9 data packet into SI units.

    Parameters
    ----------
    payload : bytes
        Frame payload (``Frame.payload``).
    data_format : DataFormat
        Generation, transmit mask and unit settings of the sensor.

    Returns
    -------
    ImuSample
        The sample; blocks not in the mask are ``None``.

    Raises
    ------
    LpbusDecodeError
        If the payload length does not match the format.
    ValueError
        If the format itself is not decodable (unknown V1 bits, undocumented 16-bit scale).
    """
    layout = _layout_of(data_format)
    if len(payload) != layout.struct.size:
        raise LpbusDecodeError(
            f"data packet of {len(payload)} bytes, format expects {layout.struct.size}"
        )
    values = layout.struct.unpack(payload)
    ticks = values[0]
    fields: dict[str, object] = {}
    for block in layout.blocks:
        chunk = values[block.start : block.start + block.count]
        factor = block.factor
        if factor != 1.0 or layout.fixed_point:
            chunk = tuple([value * factor for value in chunk])
        fields[block.field] = chunk if block.count > 1 else chunk[0]
    return ImuSample(ticks, ticks * data_format.tick_s, **fields)  # type: ignore[arg-type]


def encode_imu_data(sample: ImuSample, data_format: DataFormat) -> bytes:
    """Encode a sample as a command-9 payload (the twin's direction).

    Only the blocks enabled in the mask are written; other fields are ignored. Values are
    converted back from SI to wire units (g, deg or rad, uT, kPa) and rounded to float32
    (or to int16 in V0 16-bit mode).

    Parameters
    ----------
    sample : ImuSample
        Values in SI units; ``timestamp_ticks`` is written, ``timestamp_s`` is not.
    data_format : DataFormat
        Target format.

    Returns
    -------
    bytes
        The payload (``data_format.payload_length`` bytes).

    Raises
    ------
    ValueError
        If an enabled block is ``None`` or has the wrong length, or a value does not fit
        the wire type.
    """
    layout = _layout_of(data_format)
    wire: list[float | int] = [sample.timestamp_ticks]
    for block in layout.blocks:
        value = getattr(sample, block.field)
        if value is None:
            raise ValueError(f"{block.field} is enabled in the transmit mask but is None")
        values = (value,) if block.count == 1 else tuple(value)
        if len(values) != block.count:
            raise ValueError(f"{block.field} needs {block.count} values, got {len(values)}")
        if layout.fixed_point:
            wire.extend(round(v / block.factor) for v in values)
        else:
            wire.extend(v / block.factor for v in values)
    try:
        return layout.struct.pack(*wire)
    except (struct.error, OverflowError) as error:
        raise ValueError(f"sample does not fit the wire format: {error}") from error


def encode_imu_frame(
    sample: ImuSample, data_format: DataFormat, sensor_id: int = DEFAULT_SENSOR_ID
) -> bytes:
    """Encode a sample as a complete command-9 frame (payload plus framing)."""
    return encode_frame(sensor_id, Command.GET_IMU_DATA, encode_imu_data(sample, data_format))


def decode_imu_data_batch(payloads: Sequence[bytes], data_format: DataFormat) -> np.ndarray:
    """Decode many data packets at once into a numpy structured array (SI units).

    Parameters
    ----------
    payloads : sequence of bytes
        Command-9 payloads, all in ``data_format``.
    data_format : DataFormat
        Their format.

    Returns
    -------
    numpy.ndarray
        One row per payload with fields ``timestamp_ticks`` (u4), ``timestamp_s`` (f8) and
        one float64 field per enabled block (shape (3,) or (4,) for vectors), named as in
        :class:`ImuSample`.

    Raises
    ------
    LpbusDecodeError
        If any payload length does not match the format.
    """
    layout = _layout_of(data_format)
    size = layout.struct.size
    if any(len(payload) != size for payload in payloads):
        raise LpbusDecodeError(f"every data packet must be {size} bytes")
    wire_dtype = np.dtype(
        [
            ("ticks", "<u4"),
            ("values", "<i2" if layout.fixed_point else "<f4", (layout.value_count,)),
        ]
    )
    raw = np.frombuffer(b"".join(payloads), dtype=wire_dtype)
    out_fields: list[tuple] = [("timestamp_ticks", "<u4"), ("timestamp_s", "<f8")]
    for block in layout.blocks:
        shape = (block.count,) if block.count > 1 else ()
        out_fields.append((block.field, "<f8", shape))
    out = np.empty(raw.shape[0], dtype=np.dtype(out_fields))
    out["timestamp_ticks"] = raw["ticks"]
    out["timestamp_s"] = raw["ticks"] * data_format.tick_s
    values = raw["values"].astype(np.float64)
    for block in layout.blocks:
        column = values[:, block.start - 1 : block.start - 1 + block.count] * block.factor
        out[block.field] = column if block.count > 1 else column[:, 0]
    return out


def count_missed_frames(previous_ticks: int, ticks: int, ticks_per_frame: float) -> int:
    """Frames lost between two consecutive data packets, from their device counters.

    Parameters
    ----------
    previous_ticks, ticks : int
        ``timestamp_ticks`` of two consecutive received packets (u32, wraps at 2**32).
    ticks_per_frame : float
        Expected step, ``DataFormat.ticks_per_frame`` (5 at 100 Hz on V1).

    Returns
    -------
    int
        Number of missing packets (0 when consecutive; never negative).
    """
    delta = (ticks - previous_ticks) & 0xFFFFFFFF
    return max(round(delta / ticks_per_frame) - 1, 0)
