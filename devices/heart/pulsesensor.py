"""PulseSensor Playground serial line protocol (pure: bytes <-> messages, no I/O).

Two output formats of the Playground library arrive as ASCII lines ending in CR LF:

* Processing-visualizer format, one sensor: ``S<signal>`` for each reported sample,
  and ``B<bpm>`` followed by ``Q<ibi_ms>`` on each beat. With several sensors the
  sample prefix is ``a``, ``b``, ... (``'a' + index``), the BPM prefix ``'A' + index``
  and the IBI prefix ``'M' + index``; that variant is enabled with ``multi_sensor=True``
  because ``B`` and ``Q`` mean something else there.
* Serial-plotter format (the library default), one sensor: ``<bpm>,<ibi_ms>,<signal>``.

The format is recognised line by line: a letter first means the visualizer format, three
comma-separated integers the plotter format. ``signal`` is the raw ADC value (0..1023 on
a 10-bit ADC; negative values are accepted), BPM is beats per minute and IBI arrives in
integer milliseconds and is converted to seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "DEFAULT_MAX_LINE_LENGTH",
    "MAX_SENSORS",
    "PulseBpm",
    "PulseIbi",
    "PulseLineParser",
    "PulseMessage",
    "PulsePlotterRow",
    "PulseSignal",
    "encode_beat",
    "encode_bpm",
    "encode_ibi",
    "encode_message",
    "encode_plotter",
    "encode_signal",
]

DEFAULT_MAX_LINE_LENGTH = 64
"""Parser default cap on a line's length without its terminator, bytes."""
MAX_SENSORS = 12
"""Sensors addressable in the multi-sensor format (BPM prefixes ``A``..``L``)."""
_CRLF = b"\r\n"
_ORD_A, _ORD_M, _ORD_LOWER_A = ord("A"), ord("M"), ord("a")


@dataclass(frozen=True, slots=True)
class PulseSignal:
    """One reported raw sample (``S`` line).

    Attributes
    ----------
    signal : int
        Raw ADC value, counts.
    sensor : int
        Sensor index (0 for the single-sensor format).
    """

    signal: int
    sensor: int = 0


@dataclass(frozen=True, slots=True)
class PulseBpm:
    """Beats per minute reported by the device at a beat (``B`` line).

    Attributes
    ----------
    bpm : int
        Heart rate, beats/min (the library's mean of the last 10 IBIs; 0 after timeout).
    sensor : int
        Sensor index.
    """

    bpm: int
    sensor: int = 0


@dataclass(frozen=True, slots=True)
class PulseIbi:
    """Inter-beat interval reported by the device at a beat (``Q`` line).

    Attributes
    ----------
    ibi_s : float
        Inter-beat interval, s (the wire carries integer milliseconds).
    sensor : int
        Sensor index.
    """

    ibi_s: float
    sensor: int = 0


@dataclass(frozen=True, slots=True)
class PulsePlotterRow:
    """One serial-plotter line ``BPM,IBI,Signal`` (single sensor, every reported sample).

    Attributes
    ----------
    bpm : int
        Heart rate, beats/min.
    ibi_s : float
        Last inter-beat interval, s.
    signal : int
        Raw ADC value, counts.
    """

    bpm: int
    ibi_s: float
    signal: int


PulseMessage = PulseSignal | PulseBpm | PulseIbi | PulsePlotterRow
"""Any message the parser returns."""


def _parse_int(text: bytes, *, signed: bool) -> int | None:
    """Strict ASCII integer: digits with an optional leading minus; None when invalid."""
    if text.isdigit():
        return int(text)
    if signed and text[:1] == b"-" and text[1:].isdigit():
        return int(text)
    return None


class PulseLineParser:
    """Incremental parser for PulseSensor serial output.

    Any of CR LF, LF, CR or LF CR ends a line; blank lines are ignored. A line that cannot
    be parsed is counted in :attr:`bad_lines` and its bytes in :attr:`skipped_bytes`; the
    parser never raises on device input. A line that grows beyond ``max_line_length``
    without a terminator (for example binary garbage at the wrong baud rate) is discarded
    up to the next terminator and counted once.

    Parameters
    ----------
    multi_sensor : bool
        Decode the multi-sensor letters (``a..l`` samples, ``A..L`` BPM, ``M..X`` IBI)
        instead of ``S``/``B``/``Q``.
    max_line_length : int
        Longest accepted line without its terminator, bytes.

    Attributes
    ----------
    good_lines : int
        Lines decoded into a message.
    bad_lines : int
        Lines rejected (unknown prefix, malformed number, over-long).
    skipped_bytes : int
        Bytes of rejected lines, terminators excluded.
    """

    __slots__ = (
        "_discarding",
        "_partial",
        "bad_lines",
        "good_lines",
        "max_line_length",
        "multi_sensor",
        "skipped_bytes",
    )

    def __init__(
        self, *, multi_sensor: bool = False, max_line_length: int = DEFAULT_MAX_LINE_LENGTH
    ) -> None:
        if max_line_length < 1:
            raise ValueError(f"max_line_length must be positive, got {max_line_length}")
        self.multi_sensor = multi_sensor
        self.max_line_length = max_line_length
        self._partial = b""
        self._discarding = False
        self.good_lines = 0
        self.bad_lines = 0
        self.skipped_bytes = 0

    @property
    def pending_bytes(self) -> int:
        """Bytes of an unterminated line held back for the next call."""
        return len(self._partial)

    def feed(self, data: bytes | bytearray | memoryview) -> list[PulseMessage]:
        """Add received bytes and return the messages of the lines they complete.

        Parameters
        ----------
        data : bytes-like
            Bytes as read from the serial port; lines may be split anywhere.

        Returns
        -------
        list of PulseMessage
            Messages in stream order.
        """
        text = self._partial + bytes(data)
        lines = text.replace(b"\r", b"\n").split(b"\n")
        tail = lines.pop()
        messages: list[PulseMessage] = []
        for line in lines:
            if self._discarding:  # the rest of an over-long line
                self.skipped_bytes += len(line)
                self._discarding = False
                continue
            self._accept(line, messages)
        if len(tail) > self.max_line_length:
            self.skipped_bytes += len(tail)
            if not self._discarding:
                self.bad_lines += 1
                self._discarding = True
            tail = b""
        self._partial = tail
        return messages

    def flush(self) -> list[PulseMessage]:
        """End of stream: treat the held-back partial line as complete.

        Returns
        -------
        list of PulseMessage
            The message of the partial line, if it parses.
        """
        tail, self._partial = self._partial, b""
        messages: list[PulseMessage] = []
        if self._discarding:
            self.skipped_bytes += len(tail)
            self._discarding = False
        else:
            self._accept(tail, messages)
        return messages

    def _accept(self, raw_line: bytes, messages: list[PulseMessage]) -> None:
        line = raw_line.strip()
        if not line:
            return
        message = None
        if len(line) <= self.max_line_length:
            message = self._decode(line)
        if message is None:
            self.bad_lines += 1
            self.skipped_bytes += len(raw_line)
            return
        self.good_lines += 1
        messages.append(message)

    def _decode(self, line: bytes) -> PulseMessage | None:
        prefix = line[0]
        if not line[:1].isalpha():
            return self._decode_plotter(line)
        value = _parse_int(line[1:], signed=True)
        if value is None:
            return None
        if not self.multi_sensor:
            if prefix == 0x53:  # "S"
                return PulseSignal(value)
            if value < 0:
                return None
            if prefix == 0x42:  # "B"
                return PulseBpm(value)
            if prefix == 0x51:  # "Q"
                return PulseIbi(value / 1000.0)
            return None
        if 0 <= prefix - _ORD_LOWER_A < MAX_SENSORS:
            return PulseSignal(value, prefix - _ORD_LOWER_A)
        if value < 0:
            return None
        if 0 <= prefix - _ORD_A < MAX_SENSORS:
            return PulseBpm(value, prefix - _ORD_A)
        if 0 <= prefix - _ORD_M < MAX_SENSORS:
            return PulseIbi(value / 1000.0, prefix - _ORD_M)
        return None

    @staticmethod
    def _decode_plotter(line: bytes) -> PulsePlotterRow | None:
        fields = line.split(b",")
        if len(fields) != 3:
            return None
        bpm = _parse_int(fields[0].strip(), signed=False)
        ibi_ms = _parse_int(fields[1].strip(), signed=False)
        signal = _parse_int(fields[2].strip(), signed=True)
        if bpm is None or ibi_ms is None or signal is None:
            return None
        return PulsePlotterRow(bpm, ibi_ms / 1000.0, signal)


# --------------------------------------------------------------------------------------
# Encoders (the twin's direction)
# --------------------------------------------------------------------------------------


def _ibi_ms(ibi_s: float) -> int:
    ms = round(ibi_s * 1000.0)
    if ms < 0:
        raise ValueError(f"IBI must not be negative, got {ibi_s} s")
    return ms


def _non_negative(name: str, value: int) -> int:
    if value < 0:
        raise ValueError(f"{name} must not be negative, got {value}")
    return int(value)


def _prefix(base: int, single: str, sensor: int, multi_sensor: bool) -> bytes:
    if multi_sensor:
        if not 0 <= sensor < MAX_SENSORS:
            raise ValueError(f"sensor index must be in 0..{MAX_SENSORS - 1}, got {sensor}")
        return bytes([base + sensor])
    if sensor != 0:
        raise ValueError("a sensor index other than 0 needs multi_sensor=True")
    return single.encode("ascii")


def encode_signal(signal: int, line_ending: bytes = _CRLF) -> bytes:
    """``S<signal>`` line for one raw sample (single-sensor visualizer format)."""
    return b"S%d" % int(signal) + line_ending


def encode_bpm(bpm: int, line_ending: bytes = _CRLF) -> bytes:
    """``B<bpm>`` line (beats/min)."""
    return b"B%d" % _non_negative("bpm", bpm) + line_ending


def encode_ibi(ibi_s: float, line_ending: bytes = _CRLF) -> bytes:
    """``Q<ibi_ms>`` line; ``ibi_s`` in seconds, rounded to whole milliseconds."""
    return b"Q%d" % _ibi_ms(ibi_s) + line_ending


def encode_beat(bpm: int, ibi_s: float, line_ending: bytes = _CRLF) -> bytes:
    """The two lines the visualizer format sends on each beat: ``B<bpm>`` then ``Q<ibi>``."""
    return encode_bpm(bpm, line_ending) + encode_ibi(ibi_s, line_ending)


def encode_plotter(bpm: int, ibi_s: float, signal: int, line_ending: bytes = _CRLF) -> bytes:
    """``BPM,IBI,Signal`` serial-plotter line; IBI in seconds, written in milliseconds."""
    bpm = _non_negative("bpm", bpm)
    return b"%d,%d,%d" % (bpm, _ibi_ms(ibi_s), int(signal)) + line_ending


def encode_message(
    message: PulseMessage, *, multi_sensor: bool = False, line_ending: bytes = _CRLF
) -> bytes:
    """Encode any message as the line the device would print.

    Parameters
    ----------
    message : PulseMessage
        Message to encode.
    multi_sensor : bool
        Use the multi-sensor letters (required for a sensor index other than 0).
    line_ending : bytes
        Terminator; the Arduino ``println`` sends CR LF.

    Returns
    -------
    bytes
        One line including its terminator.
    """
    if isinstance(message, PulseSignal):
        prefix = _prefix(_ORD_LOWER_A, "S", message.sensor, multi_sensor)
        return prefix + b"%d" % int(message.signal) + line_ending
    if isinstance(message, PulseBpm):
        prefix = _prefix(_ORD_A, "B", message.sensor, multi_sensor)
        return prefix + b"%d" % _non_negative("bpm", message.bpm) + line_ending
    if isinstance(message, PulseIbi):
        prefix = _prefix(_ORD_M, "Q", message.sensor, multi_sensor)
        return prefix + b"%d" % _ibi_ms(message.ibi_s) + line_ending
    if isinstance(message, PulsePlotterRow):
        if multi_sensor:
            raise ValueError("the plotter row format is single-sensor only")
        return encode_plotter(message.bpm, message.ibi_s, message.signal, line_ending)
    raise TypeError(f"not a PulseMessage: {message!r}")
