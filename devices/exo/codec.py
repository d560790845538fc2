"""Knee-exoskeleton host <-> controller CAN codec (pure: frames <-> typed messages, no I/O).

The wire format is the DBC file ``exo.dbc`` next to this module (classic CAN, 1 Mbit/s,
standard 11-bit identifiers, Intel byte order). cantools loads it; the per-frame bit packing,
scaling and range checks run on a layout compiled once from cantools' signal definitions
(:class:`_Layout`: shifts, masks, scales, ranges), because cantools' own per-frame
``encode``/``decode`` costs tens of microseconds, which the 400 telemetry frames per second
of every dry run pay. The compiled path computes exactly what cantools computes
(``round((value - offset) / scale)`` on encoding, ``raw * scale + offset`` on decoding); a
test checks it bit for bit against cantools. This module adds the checksum, the rolling
counters and SI dataclasses.

Messages
--------
====== ================== ===================== =================================================
ID     name               direction, rate       content
====== ================== ===================== =================================================
0x050  FaultReport        ctrl -> host, event   latched fault: code, leg, tripping value, limit
                          + 10 Hz while latched
0x100  HostCommand        host -> ctrl, event   enable, mode, torque limit [N m], velocity
                                                limit [rad/s], clear-faults request
0x101  HostHeartbeat      host -> ctrl, 50 Hz   counter only; feeds the controller watchdog
0x102  HostGains          host -> ctrl, event   k_r, k_p [N m/rad], k_d [N m s/rad], gamma
0x180  ControllerStatus   ctrl -> host, 20 Hz   state, active mode, fault, heartbeat age [ms],
                          + after each command  torque limit, echoed command/gains counters
0x200  LegTelemetryLeft   ctrl -> host, 200 Hz  knee angle [rad], velocity [rad/s], commanded
0x201  LegTelemetryRight  ctrl -> host, 200 Hz  and measured torque [N m], temperature [degC],
                                                fault bits
====== ================== ===================== =================================================

Integrity
---------
* **Checksum**: the last byte of every message is CRC-8/SAE-J1850 (polynomial 0x1D, initial
  value 0xFF, final XOR 0xFF, not reflected; check value 0x4B for ``b"123456789"``) computed
  over the identifier as two bytes, ``id & 0xFF`` then ``id >> 8``, followed by every data byte
  except the checksum. Including the identifier catches a payload that lands on a wrong ID.
* **Counter**: a 4-bit rolling counter per message type (:class:`RollingCounter`), +1 per frame.
  The decoder counts gaps (lost frames) and repeats (stale or duplicated frames) per identifier.

Encoding host messages is strict: a value outside its DBC range raises :class:`EncodeRangeError`
naming the signal and the range (the first, free layer of command saturation). Encoding
controller messages (telemetry, status, faults) saturates each value to its range instead,
because a measurement must still be reported when it lies beyond the scale.

Decoding never raises: :class:`ExoDecoder` returns a :class:`DecodeError` (unknown identifier,
extended or remote frame, wrong length, bad checksum, value out of range) and counts it in its
:class:`CodecStats`. :func:`decode_frame` is the raising variant for tests and tools.

Units: rad, rad/s, N m, N m/rad, N m s/rad, degC, s.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage

__all__ = [
    "CONTROLLER_MESSAGES",
    "DBC_PATH",
    "FRAME_IDS",
    "HOST_MESSAGES",
    "CanFrame",
    "CodecStats",
    "ControllerState",
    "ControllerStatus",
    "DecodeError",
    "DecodeErrorKind",
    "EncodeRangeError",
    "ExoDecodeError",
    "ExoDecoder",
    "ExoMessage",
    "FaultCode",
    "FaultReport",
    "HostCommand",
    "HostGains",
    "HostHeartbeat",
    "Leg",
    "LegFault",
    "LegTelemetry",
    "Mode",
    "RollingCounter",
    "crc8",
    "database",
    "decode_frame",
    "encode",
    "frame_checksum",
    "record_of",
    "stream_of",
    "telemetry_encoder",
]

DBC_PATH = Path(__file__).with_name("exo.dbc")
"""The protocol definition shipped with the package."""

COUNTER_MODULO = 16
"""Rolling counters are 4 bits wide."""


# --------------------------------------------------------------------------- enumerations
class Mode(enum.IntEnum):
    """Assistance mode (DBC value table of ``HostCommand.Mode``)."""

    OFF = 0
    TRANSPARENT = 1
    STIFFNESS = 2
    PD_GRAVITY = 3

    @property
    def law_name(self) -> Literal["off", "transparent", "stiffness", "pd_gravity"]:
        """The matching :data:`biomech.exo.ExoMode` name."""
        return self.name.lower()  # type: ignore[return-value]

    @property
    def applies_torque(self) -> bool:
        """True for the modes whose law produces torque (stiffness, pd_gravity)."""
        return self in (Mode.STIFFNESS, Mode.PD_GRAVITY)


class ControllerState(enum.IntEnum):
    """Controller state (``ControllerStatus.State``)."""

    DISABLED = 0
    ENABLED = 1
    FAULT = 2


class FaultCode(enum.IntEnum):
    """Fault codes (``FaultReport.FaultCode``, ``ControllerStatus.FaultCode``)."""

    NONE = 0
    OVER_TORQUE = 1
    OVER_VELOCITY = 2
    OVER_TEMPERATURE = 3
    HEARTBEAT_LOST = 4
    CAN_ERROR = 5
    MOTOR_ERROR = 6
    BAD_COMMAND = 7
    ESTOP = 8
    INTERNAL = 9


class Leg(enum.IntEnum):
    """Leg selector (``FaultReport.Leg``); telemetry uses LEFT and RIGHT only."""

    NONE = 0
    LEFT = 1
    RIGHT = 2
    BOTH = 3


class LegFault(enum.IntFlag):
    """Per-leg fault bits of ``LegTelemetry.FaultBits``."""

    NONE = 0
    OVER_TORQUE = 1
    OVER_VELOCITY = 2
    OVER_TEMPERATURE = 4


_LEG_FAULTS = tuple(LegFault(bits) for bits in range(8))  # every 3-bit FaultBits value


# --------------------------------------------------------------------------- messages
@dataclass(frozen=True, slots=True)
class HostCommand:
    """Enable/mode request (host -> controller, event-driven).

    Attributes
    ----------
    enable : bool
        Drive enabled (torque allowed).
    mode : Mode
        Requested mode.
    torque_limit_nm : float
        Per-leg torque clamp, N m, in [0, 35].
    velocity_limit_rad_s : float
        Over-velocity trip threshold, rad/s, in [0, 16.2].
    clear_faults : bool
        Request to clear the latched fault.
    counter : int
        Rolling counter 0..15.
    """

    enable: bool
    mode: Mode
    torque_limit_nm: float
    velocity_limit_rad_s: float
    clear_faults: bool = False
    counter: int = 0


@dataclass(frozen=True, slots=True)
class HostGains:
    """Torque-law gains (host -> controller, event-driven), per leg.

    Attributes
    ----------
    k_r : float
        Stance stiffness, N m/rad, in [0, 200].
    k_p : float
        Kneeling proportional gain, N m/rad, in [0, 200].
    k_d : float
        Kneeling derivative gain, N m s/rad, in [0, 10].
    gamma : float
        Gravity-compensation weight, in [0, 1].
    counter : int
        Rolling counter 0..15.
    """

    k_r: float = 0.0
    k_p: float = 0.0
    k_d: float = 0.0
    gamma: float = 0.0
    counter: int = 0


@dataclass(frozen=True, slots=True)
class HostHeartbeat:
    """Host-alive frame (host -> controller, 50 Hz)."""

    counter: int = 0


@dataclass(frozen=True, slots=True)
class LegTelemetry:
    """One leg's joint and motor state (controller -> host, 100-200 Hz).

    Attributes
    ----------
    leg : Leg
        LEFT or RIGHT (selects the identifier).
    knee_angle_rad, knee_velocity_rad_s : float
        Knee angle from the natural posture [rad] and its rate [rad/s].
    torque_commanded_nm, torque_measured_nm : float
        Law output after the clamp and motor torque [N m].
    motor_temperature_c : float
        Motor temperature [degC].
    fault_bits : LegFault
        Leg faults.
    counter : int
        Rolling counter 0..15.
    """

    leg: Leg
    knee_angle_rad: float
    knee_velocity_rad_s: float
    torque_commanded_nm: float
    torque_measured_nm: float
    motor_temperature_c: float
    fault_bits: LegFault = LegFault.NONE
    counter: int = 0


@dataclass(frozen=True, slots=True)
class ControllerStatus:
    """Controller state and acknowledgement (controller -> host, 20 Hz and per command).

    Attributes
    ----------
    state : ControllerState
        Disabled, enabled or fault (latched).
    mode : Mode
        Active mode.
    fault : FaultCode
        Latched primary fault.
    heartbeat_age_s : float
        Time since the last valid host heartbeat, s (saturates at 65.535 s).
    torque_limit_nm : float
        Torque clamp in force, N m.
    command_rejected : bool
        The last HostCommand was refused by the controller.
    command_counter_echo, gains_counter_echo : int
        Counters of the last HostCommand / HostGains processed.
    counter : int
        Rolling counter 0..15.
    """

    state: ControllerState
    mode: Mode
    fault: FaultCode
    heartbeat_age_s: float
    torque_limit_nm: float
    command_rejected: bool = False
    command_counter_echo: int = 0
    gains_counter_echo: int = 0
    counter: int = 0


@dataclass(frozen=True, slots=True)
class FaultReport:
    """A latched fault (controller -> host, at once and then 10 Hz while latched).

    Attributes
    ----------
    code : FaultCode
        What tripped.
    leg : Leg
        Leg concerned (NONE for controller-wide faults such as a lost heartbeat).
    latched : bool
        Still latched.
    value, limit : float
        Tripping measurement and the limit it crossed, in the fault's SI unit.
    counter : int
        Rolling counter 0..15.
    """

    code: FaultCode
    leg: Leg = Leg.NONE
    latched: bool = True
    value: float = 0.0
    limit: float = 0.0
    counter: int = 0


ExoMessage = HostCommand | HostGains | HostHeartbeat | LegTelemetry | ControllerStatus | FaultReport

FRAME_IDS: dict[str, int] = {
    "FaultReport": 0x050,
    "HostCommand": 0x100,
    "HostHeartbeat": 0x101,
    "HostGains": 0x102,
    "ControllerStatus": 0x180,
    "LegTelemetryLeft": 0x200,
    "LegTelemetryRight": 0x201,
}
"""DBC message name -> standard identifier."""
HOST_MESSAGES = frozenset({0x100, 0x101, 0x102})
"""Identifiers sent by the host."""
CONTROLLER_MESSAGES = frozenset({0x050, 0x180, 0x200, 0x201})
"""Identifiers sent by the controller."""


@dataclass(frozen=True, slots=True)
class CanFrame:
    """An encoded frame: standard identifier and data bytes."""

    arbitration_id: int
    data: bytes


# --------------------------------------------------------------------------- errors
class EncodeRangeError(ValueError):
    """A host-message value lies outside its DBC range (nothing was encoded)."""

    def __init__(self, message: str, signal: str, value: float, minimum: float,
                 maximum: float) -> None:
        super().__init__(
            f"{message}.{signal} = {value:g} outside its range [{minimum:g}, {maximum:g}]")
        self.signal = signal
        self.value = value
        self.minimum = minimum
        self.maximum = maximum


DecodeErrorKind = Literal[
    "unknown_id", "extended_id", "remote_frame", "bad_length", "bad_checksum", "bad_value"]


@dataclass(frozen=True, slots=True)
class DecodeError:
    """Why a frame was rejected (returned, never raised, by :class:`ExoDecoder`)."""

    kind: DecodeErrorKind
    arbitration_id: int
    detail: str


class ExoDecodeError(ValueError):
    """Raised by :func:`decode_frame`; carries the :class:`DecodeError`."""

    def __init__(self, error: DecodeError) -> None:
        super().__init__(f"frame 0x{error.arbitration_id:03X}: {error.kind}: {error.detail}")
        self.error = error


# --------------------------------------------------------------------------- checksum / counter
def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table()


def crc8(data: bytes | bytearray | memoryview) -> int:
    """CRC-8/SAE-J1850 of ``data`` (poly 0x1D, init 0xFF, xorout 0xFF); ``crc8(b"123456789")
    == 0x4B``."""
    crc = 0xFF
    table = _CRC8_TABLE
    for byte in bytes(data):
        crc = table[crc ^ byte]
    return crc ^ 0xFF


def frame_checksum(arbitration_id: int, data: bytes | bytearray) -> int:
    """Checksum byte of a frame: CRC-8 over the ID (low byte, high byte) and ``data[:-1]``."""
    return crc8(bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF)) + bytes(data[:-1]))


class RollingCounter:
    """A 4-bit rolling counter: ``next()`` returns 0, 1, ..., 15, 0, ... (thread-unsafe)."""

    def __init__(self, start: int = 0) -> None:
        self._value = start % COUNTER_MODULO

    def next(self) -> int:
        value = self._value
        self._value = (value + 1) % COUNTER_MODULO
        return value

    def peek(self) -> int:
        """The value the next call to :meth:`next` returns."""
        return self._value


# --------------------------------------------------------------------------- database
@functools.cache
def database() -> Database:
    """The protocol database, loaded once from :data:`DBC_PATH`."""
    db = cantools.database.load_file(str(DBC_PATH), database_format="dbc", strict=True)
    assert isinstance(db, Database)
    return db


@functools.cache
def _messages() -> dict[int, DbcMessage]:
    return {msg.frame_id: msg for msg in database().messages}


@dataclass(frozen=True, slots=True)
class _Field:
    """One signal of a compiled layout (Intel byte order)."""

    name: str
    shift: int
    mask: int
    sign_bit: int  # 0 for unsigned signals
    scale: float
    offset: float
    identity: bool  # raw value == physical value (scale 1, offset 0, integer)
    minimum: float
    maximum: float


@dataclass(frozen=True, slots=True)
class _Layout:
    """A DBC message compiled for fast packing: its fields, checksum last.

    ``pack(signals) -> bytes`` (values already in range, checksum appended),
    ``unpack(data) -> dict`` (physical values of every field but the checksum),
    ``encode(values, saturate) -> bytes`` (values in field order, range-checked or saturated
    as :func:`encode` documents) and ``decode(data) -> tuple`` (values in field order, or
    ``None`` when one lies outside its range) are straight-line functions generated from
    the fields: no per-signal loop or lookup.
    """

    frame_id: int
    name: str
    length: int
    fields: tuple[_Field, ...]  # every signal but the checksum, in DBC order
    checksum_shift: int
    crc_seed: int  # CRC-8 state after the two identifier bytes
    limits: tuple[tuple[str, float, float], ...]  # (name, minimum, maximum) per field
    pack: Callable[[dict[str, Any]], bytes]
    unpack: Callable[[bytes], dict[str, Any]]
    encode: Callable[[tuple[Any, ...], bool], bytes]
    decode: Callable[[bytes], tuple[Any, ...] | None]


def _compile(dbc: DbcMessage) -> _Layout:
    fields = []
    checksum_shift = -1
    for sig in dbc.signals:
        if sig.byte_order != "little_endian" or sig.is_float:
            raise ValueError(f"{dbc.name}.{sig.name}: only Intel integer signals are compiled")
        if sig.name == "Checksum":
            checksum_shift = sig.start
            continue
        conversion = sig.conversion
        scale, offset = conversion.scale, conversion.offset
        fields.append(_Field(
            sig.name, sig.start, (1 << sig.length) - 1,
            1 << (sig.length - 1) if sig.is_signed else 0, scale, offset,
            scale == 1 and offset == 0 and isinstance(scale, int) and isinstance(offset, int),
            float(sig.minimum), float(sig.maximum)))
    if checksum_shift != 8 * (dbc.length - 1):
        raise ValueError(f"{dbc.name}: the checksum must be the last byte")
    crc = 0xFF
    for byte in (dbc.frame_id & 0xFF, (dbc.frame_id >> 8) & 0xFF):
        crc = _CRC8_TABLE[crc ^ byte]
    return _Layout(dbc.frame_id, dbc.name, dbc.length, tuple(fields), checksum_shift, crc,
                   tuple((f.name, f.minimum, f.maximum) for f in fields),
                   *_generate(dbc.name, dbc.length, fields, crc))


def _generate(name: str, length: int, fields: list[_Field], crc_seed: int) -> tuple[Any, ...]:
    """A message's ``pack``, ``unpack``, ``encode`` and ``decode`` (see :class:`_Layout`),
    generated as source and compiled. Same arithmetic as cantools: ``round((value - offset)
    / scale)`` and ``raw * scale + offset``, constants written with ``repr`` (which
    round-trips floats exactly)."""
    def raw_of(value: str, f: _Field) -> str:
        return (f"round({value})" if f.identity
                else f"round(({value} - {f.offset!r}) / {f.scale!r})")

    def checksum() -> list[str]:
        return [f"    body = word.to_bytes({length - 1}, 'little')",
                f"    crc = {crc_seed}",
                "    for byte in body:",
                "        crc = table[crc ^ byte]",
                "    return body + bytes((crc ^ 0xFF,))"]

    pack = ["def pack(s):", "    word = 0"]
    encode = ["def encode(values, saturate):",
              f"    {', '.join(f'v{i}' for i in range(len(fields)))}, = values",
              "    word = 0"]
    unpack = ["def unpack(data):", "    word = int.from_bytes(data, 'little')"]
    physical = []
    for i, f in enumerate(fields):
        pack.append(f"    word |= ({raw_of(f's[{f.name!r}]', f)} & {f.mask:#x}) << {f.shift}")
        lo, hi = f.minimum, f.maximum
        encode += [f"    if not {lo!r} <= v{i} <= {hi!r}:  # also NaN",
                   f"        if v{i} != v{i} or not saturate:",
                   f"            raise EncodeRangeError({name!r}, {f.name!r}, v{i}, {lo!r}, "
                   f"{hi!r})",
                   f"        v{i} = min(max(v{i}, {lo!r}), {hi!r})",
                   f"    word |= ({raw_of(f'v{i}', f)} & {f.mask:#x}) << {f.shift}"]
        unpack.append(f"    r{i} = (word >> {f.shift}) & {f.mask:#x}")
        if f.sign_bit:
            unpack += [f"    if r{i} & {f.sign_bit:#x}:", f"        r{i} -= {f.sign_bit << 1:#x}"]
        if not f.identity:
            unpack.append(f"    r{i} = r{i} * {f.scale!r} + {f.offset!r}")
        physical.append(f"r{i}")
    decode = [line.replace("def unpack(", "def decode(") for line in unpack]
    bounds = " and ".join(f"{f.minimum - 1e-9!r} <= r{i} <= {f.maximum + 1e-9!r}"
                          for i, f in enumerate(fields))
    decode += [f"    if not ({bounds}):", "        return None",
               f"    return ({', '.join(physical)},)"]
    unpack.append("    return {" + ", ".join(f"{f.name!r}: r{i}" for i, f in enumerate(fields))
                  + "}")
    source = "\n".join(pack + checksum() + encode + checksum() + unpack + decode)
    namespace: dict[str, Any] = {"table": _CRC8_TABLE, "EncodeRangeError": EncodeRangeError}
    exec(compile(source, f"<exo codec {name}>", "exec"), namespace)
    return namespace["pack"], namespace["unpack"], namespace["encode"], namespace["decode"]


@functools.cache
def _layouts() -> dict[int, _Layout]:
    return {frame_id: _compile(dbc) for frame_id, dbc in _messages().items()}


def _pack(layout: _Layout, signals: dict[str, Any]) -> bytes:
    """Physical values (already in range) to frame bytes with the checksum."""
    return layout.pack(signals)


def _unpack(layout: _Layout, data: bytes) -> dict[str, Any]:
    """Physical values of every signal but the checksum (as cantools' ``decode``)."""
    return layout.unpack(data)


def _to_signals(msg: ExoMessage) -> tuple[int, dict[str, float]]:
    if isinstance(msg, LegTelemetry):
        if msg.leg not in (Leg.LEFT, Leg.RIGHT):
            raise ValueError(f"telemetry leg must be LEFT or RIGHT, got {msg.leg!r}")
        frame_id = FRAME_IDS["LegTelemetryLeft" if msg.leg == Leg.LEFT else "LegTelemetryRight"]
        return frame_id, {
            "KneeAngle": msg.knee_angle_rad, "KneeVelocity": msg.knee_velocity_rad_s,
            "TorqueCommanded": msg.torque_commanded_nm,
            "TorqueMeasured": msg.torque_measured_nm,
            "MotorTemperature": msg.motor_temperature_c, "FaultBits": int(msg.fault_bits),
            "Counter": msg.counter}
    if isinstance(msg, HostCommand):
        return FRAME_IDS["HostCommand"], {
            "Enable": int(msg.enable), "ClearFaults": int(msg.clear_faults),
            "Mode": int(msg.mode), "TorqueLimit": msg.torque_limit_nm,
            "VelocityLimit": msg.velocity_limit_rad_s, "Counter": msg.counter}
    if isinstance(msg, HostHeartbeat):
        return FRAME_IDS["HostHeartbeat"], {"Counter": msg.counter}
    if isinstance(msg, HostGains):
        return FRAME_IDS["HostGains"], {
            "KR": msg.k_r, "KP": msg.k_p, "KD": msg.k_d, "Gamma": msg.gamma,
            "Counter": msg.counter}
    if isinstance(msg, ControllerStatus):
        return FRAME_IDS["ControllerStatus"], {
            "State": int(msg.state), "CommandRejected": int(msg.command_rejected),
            "Mode": int(msg.mode), "FaultCode": int(msg.fault),
            "HeartbeatAge": msg.heartbeat_age_s * 1e3, "TorqueLimit": msg.torque_limit_nm,
            "CommandCounterEcho": msg.command_counter_echo,
            "GainsCounterEcho": msg.gains_counter_echo, "Counter": msg.counter}
    if isinstance(msg, FaultReport):
        return FRAME_IDS["FaultReport"], {
            "FaultCode": int(msg.code), "Leg": int(msg.leg), "Latched": int(msg.latched),
            "Value": msg.value, "Limit": msg.limit, "Counter": msg.counter}
    raise TypeError(f"not an exoskeleton message: {msg!r}")


def _to_values(msg: ExoMessage) -> tuple[int, tuple[Any, ...]]:
    """:func:`_to_signals` as values in the DBC field order (the compiled ``encode``)."""
    kind = type(msg)
    if kind is LegTelemetry:
        assert isinstance(msg, LegTelemetry)
        if msg.leg not in (Leg.LEFT, Leg.RIGHT):
            raise ValueError(f"telemetry leg must be LEFT or RIGHT, got {msg.leg!r}")
        return (0x200 if msg.leg == Leg.LEFT else 0x201), (
            msg.knee_angle_rad, msg.knee_velocity_rad_s, msg.torque_commanded_nm,
            msg.torque_measured_nm, msg.motor_temperature_c, int(msg.fault_bits), msg.counter)
    frame_id, signals = _to_signals(msg)
    return frame_id, tuple(signals[f.name] for f in _layouts()[frame_id].fields)


def _from_values(frame_id: int, v: tuple[Any, ...]) -> ExoMessage:
    """:func:`_from_signals` from values in the DBC field order (the compiled ``decode``)."""
    if frame_id == 0x200 or frame_id == 0x201:
        return LegTelemetry(Leg.LEFT if frame_id == 0x200 else Leg.RIGHT, float(v[0]),
                            float(v[1]), float(v[2]), float(v[3]), float(v[4]),
                            _LEG_FAULTS[v[5]], v[6])
    return _from_signals(frame_id, dict(zip((f.name for f in _layouts()[frame_id].fields), v,
                                            strict=True)))


def _from_signals(frame_id: int, s: dict[str, Any]) -> ExoMessage:
    if frame_id in (0x200, 0x201):
        return LegTelemetry(
            leg=Leg.LEFT if frame_id == 0x200 else Leg.RIGHT,
            knee_angle_rad=float(s["KneeAngle"]), knee_velocity_rad_s=float(s["KneeVelocity"]),
            torque_commanded_nm=float(s["TorqueCommanded"]),
            torque_measured_nm=float(s["TorqueMeasured"]),
            motor_temperature_c=float(s["MotorTemperature"]),
            fault_bits=LegFault(int(s["FaultBits"])), counter=int(s["Counter"]))
    if frame_id == 0x100:
        return HostCommand(
            enable=bool(s["Enable"]), mode=Mode(int(s["Mode"])),
            torque_limit_nm=float(s["TorqueLimit"]),
            velocity_limit_rad_s=float(s["VelocityLimit"]),
            clear_faults=bool(s["ClearFaults"]), counter=int(s["Counter"]))
    if frame_id == 0x101:
        return HostHeartbeat(counter=int(s["Counter"]))
    if frame_id == 0x102:
        return HostGains(k_r=float(s["KR"]), k_p=float(s["KP"]), k_d=float(s["KD"]),
                         gamma=float(s["Gamma"]), counter=int(s["Counter"]))
    if frame_id == 0x180:
        return ControllerStatus(
            state=ControllerState(int(s["State"])), mode=Mode(int(s["Mode"])),
            fault=FaultCode(int(s["FaultCode"])), heartbeat_age_s=float(s["HeartbeatAge"]) / 1e3,
            torque_limit_nm=float(s["TorqueLimit"]),
            command_rejected=bool(s["CommandRejected"]),
            command_counter_echo=int(s["CommandCounterEcho"]),
            gains_counter_echo=int(s["GainsCounterEcho"]), counter=int(s["Counter"]))
    if frame_id == 0x050:
        return FaultReport(code=FaultCode(int(s["FaultCode"])), leg=Leg(int(s["Leg"])),
                           latched=bool(s["Latched"]), value=float(s["Value"]),
                           limit=float(s["Limit"]), counter=int(s["Counter"]))
    raise KeyError(frame_id)  # pragma: no cover - guarded by the caller


# --------------------------------------------------------------------------- encode / decode
def encode(msg: ExoMessage, *, saturate: bool | None = None) -> CanFrame:
    """Encode one message into a frame with its checksum.

    Parameters
    ----------
    msg : ExoMessage
        The message; its ``counter`` is sent as is (take it from a :class:`RollingCounter`).
    saturate : bool, optional
        Clip values to their DBC ranges instead of refusing them. Defaults to False for host
        messages (commands must never be silently changed) and True for controller messages.

    Raises
    ------
    EncodeRangeError
        A value lies outside its range and ``saturate`` is false (or a value is NaN).
    """
    frame_id, values = _to_values(msg)
    if saturate is None:
        saturate = frame_id in CONTROLLER_MESSAGES
    return CanFrame(frame_id, _layouts()[frame_id].encode(values, saturate))


def _encode_reference(msg: ExoMessage, *, saturate: bool | None = None) -> CanFrame:
    """:func:`encode` through cantools' own packing (the reference of the compiled path)."""
    frame_id, signals = _to_signals(msg)
    dbc = _messages()[frame_id]
    if saturate is None:
        saturate = frame_id in CONTROLLER_MESSAGES
    for sig in dbc.signals:
        if sig.name == "Checksum":
            continue
        value = signals[sig.name]
        lo, hi = float(sig.minimum), float(sig.maximum)
        if isinstance(value, float) and math.isnan(value):
            raise EncodeRangeError(dbc.name, sig.name, value, lo, hi)
        if value < lo or value > hi:
            if not saturate:
                raise EncodeRangeError(dbc.name, sig.name, value, lo, hi)
            signals[sig.name] = min(max(value, lo), hi)
    signals["Checksum"] = 0
    data = bytearray(dbc.encode(signals, scaling=True, padding=False, strict=True))
    data[-1] = frame_checksum(frame_id, data)
    return CanFrame(frame_id, bytes(data))


def _check(arbitration_id: int, data: bytes, is_extended: bool,
           is_remote: bool) -> DecodeError | _Layout:
    if is_extended:
        return DecodeError("extended_id", arbitration_id, "the protocol uses standard IDs only")
    layout = _layouts().get(arbitration_id)
    if layout is None:
        return DecodeError("unknown_id", arbitration_id, "not in exo.dbc")
    if is_remote:
        return DecodeError("remote_frame", arbitration_id, "remote frames are not used")
    if len(data) != layout.length:
        return DecodeError("bad_length", arbitration_id,
                           f"{layout.name} has {layout.length} bytes, got {len(data)}")
    crc = layout.crc_seed
    table = _CRC8_TABLE
    for byte in data[:-1]:
        crc = table[crc ^ byte]
    expected = crc ^ 0xFF
    if data[-1] != expected:
        return DecodeError("bad_checksum", arbitration_id,
                           f"{layout.name} checksum 0x{data[-1]:02X}, expected 0x{expected:02X}")
    return layout


def telemetry_encoder(leg: Leg) -> Callable[[tuple[Any, ...]], bytes]:
    """The compiled, saturating encoder of one leg's telemetry frame (the twin's hot path).

    It takes the :class:`LegTelemetry` values in frame order, ``(knee_angle_rad,
    knee_velocity_rad_s, torque_commanded_nm, torque_measured_nm, motor_temperature_c,
    int(fault_bits), counter)``, and returns the frame's data: the bytes
    ``encode(LegTelemetry(leg, *values)).data`` gives, without building the message.
    """
    if leg not in (Leg.LEFT, Leg.RIGHT):
        raise ValueError(f"telemetry leg must be LEFT or RIGHT, got {leg!r}")
    compiled = _layouts()[0x200 if leg == Leg.LEFT else 0x201].encode
    return lambda values: compiled(values, True)


def _decode_checked(layout: _Layout, data: bytes) -> ExoMessage | DecodeError:
    values = layout.decode(data)
    if values is None:  # name the first value out of range
        raw = layout.unpack(data)
        for name, lo, hi in layout.limits:
            value = raw[name]
            if not lo - 1e-9 <= value <= hi + 1e-9:
                return DecodeError("bad_value", layout.frame_id,
                                   f"{layout.name}.{name} = {value} outside [{lo:g}, {hi:g}]")
        values = tuple(raw.values())  # pragma: no cover - the same bounds
    try:
        return _from_values(layout.frame_id, values)
    except ValueError as exc:  # an enum value missing from our tables
        return DecodeError("bad_value", layout.frame_id, f"{layout.name}: {exc}")


def _decode_reference(arbitration_id: int, data: bytes) -> dict[str, Any]:
    """cantools' decoding of a frame's signals (the reference of the compiled path)."""
    raw = _messages()[arbitration_id].decode(data, decode_choices=False, scaling=True)
    assert isinstance(raw, dict)
    return raw


def decode_frame(arbitration_id: int, data: bytes | bytearray, *, is_extended: bool = False,
                 is_remote: bool = False) -> ExoMessage:
    """Decode one frame, raising :class:`ExoDecodeError` when it is not a valid message."""
    result = _decode(arbitration_id, bytes(data), is_extended, is_remote)
    if isinstance(result, DecodeError):
        raise ExoDecodeError(result)
    return result


def _decode(arbitration_id: int, data: bytes, is_extended: bool,
            is_remote: bool) -> ExoMessage | DecodeError:
    checked = _check(arbitration_id, data, is_extended, is_remote)
    if isinstance(checked, DecodeError):
        return checked
    return _decode_checked(checked, data)


@dataclass
class CodecStats:
    """Counts kept by :class:`ExoDecoder` (all cumulative).

    ``frames`` counts every frame offered, ``good`` the valid ones; each rejection kind has its
    own count. ``counter_gaps`` counts discontinuities of a message's rolling counter and
    ``counter_missed`` the frames they skipped; ``counter_repeats`` counts frames whose counter
    did not advance (stale or duplicated).
    """

    frames: int = 0
    good: int = 0
    unknown_id: int = 0
    extended_id: int = 0
    remote_frame: int = 0
    bad_length: int = 0
    bad_checksum: int = 0
    bad_value: int = 0
    counter_gaps: int = 0
    counter_missed: int = 0
    counter_repeats: int = 0
    per_id: dict[int, int] = field(default_factory=dict)

    @property
    def bad(self) -> int:
        """Frames rejected for being damaged (length, checksum or value), not merely foreign."""
        return self.bad_length + self.bad_checksum + self.bad_value

    @property
    def foreign(self) -> int:
        """Frames that are not ours (unknown or extended ID, remote frames)."""
        return self.unknown_id + self.extended_id + self.remote_frame

    def summary(self) -> dict[str, int]:
        out = {name: getattr(self, name) for name in (
            "frames", "good", "unknown_id", "extended_id", "remote_frame", "bad_length",
            "bad_checksum", "bad_value", "counter_gaps", "counter_missed", "counter_repeats")}
        out["bad"] = self.bad
        return out


class ExoDecoder:
    """Decoding with statistics and per-identifier counter tracking; never raises.

    Not thread-safe: give each receive loop its own decoder.
    """

    def __init__(self) -> None:
        _layouts()  # load and compile exo.dbc now, not in the first frame's time budget
        self.stats = CodecStats()
        self._last_counter: dict[int, int] = {}
        self.last_counter_advanced = True
        """Whether the last good frame's counter advanced (False for a repeat)."""

    def decode(self, arbitration_id: int, data: bytes | bytearray, *, is_extended: bool = False,
               is_remote: bool = False) -> ExoMessage | DecodeError:
        """Decode one frame; a :class:`DecodeError` is returned (and counted) on rejection."""
        stats = self.stats
        stats.frames += 1
        try:
            result = _decode(arbitration_id, bytes(data), is_extended, is_remote)
        except Exception as exc:  # defensive: a receive loop must never die on a frame
            result = DecodeError("bad_value", arbitration_id, f"decoder error: {exc!r}")
        if isinstance(result, DecodeError):
            setattr(stats, result.kind, getattr(stats, result.kind) + 1)
            return result
        stats.good += 1
        stats.per_id[arbitration_id] = stats.per_id.get(arbitration_id, 0) + 1
        self._track_counter(arbitration_id, result.counter)
        return result

    def decode_message(self, msg: Any) -> ExoMessage | DecodeError:
        """Decode a ``can.Message`` (anything with ``arbitration_id``, ``data`` and flags)."""
        return self.decode(msg.arbitration_id, bytes(msg.data),
                           is_extended=bool(getattr(msg, "is_extended_id", False)),
                           is_remote=bool(getattr(msg, "is_remote_frame", False)))

    def _track_counter(self, arbitration_id: int, counter: int) -> None:
        last = self._last_counter.get(arbitration_id)
        self._last_counter[arbitration_id] = counter
        self.last_counter_advanced = True
        if last is None:
            return
        delta = (counter - last) % COUNTER_MODULO
        if delta == 0:
            self.stats.counter_repeats += 1
            self.last_counter_advanced = False
        elif delta != 1:
            self.stats.counter_gaps += 1
            self.stats.counter_missed += delta - 1


# --------------------------------------------------------------------------- records
STREAMS: dict[type, str] = {
    HostCommand: "host_command",
    HostGains: "host_gains",
    HostHeartbeat: "heartbeat",
    ControllerStatus: "status",
    FaultReport: "faults",
}


def stream_of(msg: ExoMessage) -> str:
    """Stream name of a message: ``telemetry_left``/``telemetry_right``, ``status``, ``faults``,
    or ``host_command``/``host_gains``/``heartbeat`` for the host's own frames."""
    if isinstance(msg, LegTelemetry):
        return "telemetry_left" if msg.leg == Leg.LEFT else "telemetry_right"
    return STREAMS[type(msg)]


_LEG_NAMES = {leg: leg.name.lower() for leg in Leg}
_FAULT_NAMES = tuple(tuple(flag.name.lower() for flag in LegFault  # type: ignore[union-attr]
                           if flag and flag in LegFault(bits)) for bits in range(8))


def _telemetry_record(msg: LegTelemetry) -> dict[str, Any]:
    """:func:`record_of` of a telemetry frame (400 per second: written out)."""
    bits = int(msg.fault_bits)
    return {"leg": _LEG_NAMES[msg.leg], "knee_angle_rad": msg.knee_angle_rad,
            "knee_velocity_rad_s": msg.knee_velocity_rad_s,
            "torque_commanded_nm": msg.torque_commanded_nm,
            "torque_measured_nm": msg.torque_measured_nm,
            "motor_temperature_c": msg.motor_temperature_c, "fault_bits": bits,
            "faults": list(_FAULT_NAMES[bits]), "counter": msg.counter}


def record_of(msg: ExoMessage) -> dict[str, Any]:
    """A flat JSON-ready dict of a message's fields (SI units, enums as lower-case names)."""
    if (type(msg) is LegTelemetry and type(msg.leg) is Leg
            and type(msg.fault_bits) is LegFault and 0 <= msg.fault_bits < 8):
        return _telemetry_record(msg)
    out: dict[str, Any] = {}
    for name in msg.__dataclass_fields__:
        value = getattr(msg, name)
        if isinstance(value, enum.IntFlag):
            out[name] = int(value)
            if name == "fault_bits":
                out["faults"] = [flag.name.lower() for flag in LegFault
                                 if flag and flag in value]  # type: ignore[union-attr]
        elif isinstance(value, enum.IntEnum):
            out[name] = value.name.lower()
        else:
            out[name] = value
    return out
