"""Simulated LPMS IMU: an LP-BUS responder behind a pty or a TCP port.

Device model
------------
* Two modes. At power-on the twin streams (like a real LPMS, so a driver must expect data
  while it waits for its first ACK); GOTO_COMMAND_MODE stops the stream, GOTO_STREAM_MODE
  restarts it. In stream mode only the two mode commands are answered.
* Command mode answers SETs with ACK (NACK for unsupported values: rates outside the
  generation's list, masks the codec cannot lay out) and GETs with the same command number
  plus data; unknown commands get a NACK. Both generations are implemented with their own
  command numbers (V0: 4 GET_CONFIG, 10/11 transmit data and rate, 47/90/91/92 info; V1:
  20-23 info, 30/31 mask, 34/35 rate, 36/37 deg/rad, ...). WRITE_REGISTERS makes the
  current settings the power-on settings.
* Data frames go out at the configured rate, scheduled on the twin's clock; the u32
  timestamp advances by ``1 / (rate * tick)`` per frame (V1: 0.002 s ticks; V0: 0.0025 s,
  0.00125 s above 400 Hz).
* Optional line-rate emulation (``baudrate``, pty only): when the driver's port is set to
  another baud, received bytes are ignored and streamed frames arrive as garbage, as on a
  real UART at the wrong baud.
* ``silent=True`` models a device that never answers nor streams (the "no ACK" case).

Physics
-------
The chest kinematics come from a :class:`ChestSource` (``latest() -> dict`` with
``chest_acc_x/y/z`` [m/s^2, kinematic, lab frame] and ``trunk_pitch/roll`` [rad]). The
sensor, mounted as the driver assumes (x anterior, y left, z up when upright), is tilted
by the trunk angles (:func:`devices.imu.driver.tilt_quaternion`); it reports the specific
force ``R^T (a + g e_z)`` in g, the angular velocity from the tilt rate (finite difference
between frames), the quaternion, Euler angles (roll, -pitch, 0), the Earth magnetic field,
the linear acceleration ``R^T a`` and constant temperature/pressure, plus white noise on
acceleration and gyro (and a constant gyro bias).

Sources:

* :class:`SubjectChestSource` advances its own private :class:`~devices.subject.SimulatedSubject`
  to the clock's time on each call (the default when a twin owns the subject);
* :class:`LatestFrameSource` is fed by whoever owns the subject (for example the force-plate
  twin) with :meth:`LatestFrameSource.push`, so the IMU twin never calls ``advance()``;
* :class:`QuietStanceSource` is a cheap quiet-standing sway model (sum of sinusoids at
  0.1-1 Hz) used when no subject is given.

Faults (``FaultPlan``, streamed frames only): dropouts (counter gaps), one corrupted byte
(bad LRC/terminator, the parser resynchronises), send jitter, one unplug (the device comes
back ``reconnect_after_s`` later in its power-on state, streaming), stuck values.
"""

from __future__ import annotations

import dataclasses
import math
import random
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, Protocol

from devices.core import DEFAULT_CLOCK, Clock, FaultPlan
from devices.imu.driver import SUPPORTED_RATES_HZ, quat_to_matrix, tilt_quaternion
from devices.imu.lpbus import (
    STANDARD_GRAVITY_MPS2,
    Command,
    CommandV0,
    CommandV1,
    DataFormat,
    Frame,
    Generation,
    ImuSample,
    LpbusParser,
    ack,
    encode_imu_data,
    encode_imu_frame,
    nack,
    string_reply,
    u32_reply,
)
from devices.serial_util import DEFAULT_MIN_WAKE_S, DEFAULT_WRITE_BLOCK_S, SerialTwin

__all__ = [
    "DEFAULT_POWER_ON_MASKS",
    "V0_RATE_CODES",
    "ChestSource",
    "ImuTwin",
    "LatestFrameSource",
    "QuietStanceSource",
    "SubjectChestSource",
]

CHEST_KEYS = ("chest_acc_x", "chest_acc_y", "chest_acc_z", "trunk_pitch", "trunk_roll")
V0_RATE_CODES = {5: 0, 10: 1, 25: 2, 50: 3, 100: 4, 200: 5, 400: 6, 800: 7}
"""Sampling-rate code in bits 0-2 of the V0 GET_CONFIG word (assumed LpSensor numbering)."""
DEFAULT_POWER_ON_MASKS = {
    Generation.V1: (1 << 0) | (1 << 1) | (1 << 11) | (1 << 12) | (1 << 16),
    Generation.V0: (1 << 11) | (1 << 12) | (1 << 17) | (1 << 18),
}
"""Factory transmit masks of the twin (deliberately not the driver's, to exercise set-up)."""
_EARTH_FIELD_T = (20e-6, 0.0, -45e-6)  # lab frame, T
_CHEST_HEIGHT_M = 1.3  # quiet-stance model: chest height above the ankles


def _zero_chest() -> dict[str, float]:
    return dict.fromkeys(CHEST_KEYS, 0.0)


class ChestSource(Protocol):
    """Where an IMU twin gets the chest kinematics (lab frame, SI units).

    A source may also offer ``at(t_ns) -> dict``: the kinematics at clock time ``t_ns``
    (not after the clock's present). The twin then samples each frame at its own
    scheduled time, also when it makes the frames of a write block at once; without it
    every frame of a block gets :meth:`latest`.
    """

    def latest(self) -> dict[str, float]:
        """Latest ``chest_acc_x/y/z`` [m/s^2, no gravity] and ``trunk_pitch/roll`` [rad]."""
        ...


class LatestFrameSource:
    """A :class:`ChestSource` fed by the owner of a subject (thread-safe).

    The owner calls :meth:`push` with each :class:`~devices.subject.SubjectFrame` (or a
    mapping with the chest keys) it produces; :meth:`latest` returns the mean chest
    acceleration of the last push (a block average, as an anti-alias filter) and its last
    tilt. Before any push it returns zeros (upright, at rest).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest = _zero_chest()
        self.pushes = 0

    def push(self, frame: Any) -> None:
        """Store a :class:`~devices.subject.SubjectFrame` or a mapping of chest values."""
        if isinstance(frame, dict):
            values = {key: float(frame.get(key, 0.0)) for key in CHEST_KEYS}
        else:
            values = {}
            for key in CHEST_KEYS:
                column = getattr(frame, key)
                if len(column) == 0:
                    return
                values[key] = (float(column.mean()) if key.startswith("chest_acc")
                               else float(column[-1]))
        with self._lock:
            self._latest = values
            self.pushes += 1

    def latest(self) -> dict[str, float]:
        with self._lock:
            return dict(self._latest)


class SubjectChestSource:
    """A :class:`ChestSource` that advances its own :class:`~devices.subject.SimulatedSubject`.

    Each :meth:`latest` advances the subject by the clock time elapsed since the previous
    call (whole 1 ms steps, at most ``max_steps`` at once) and returns the block-averaged
    chest acceleration and the last tilt. Use it only when nobody else advances the subject.

    Parameters
    ----------
    subject : SimulatedSubject or None
        The subject to own; None creates a private default one.
    clock : Clock or None
        Time base.
    max_steps : int
        Longest catch-up per call, steps (a stalled caller does not stall the subject).
    """

    def __init__(self, subject: Any = None, *, clock: Clock | None = None,
                 max_steps: int = 2000) -> None:
        from devices.subject import SimulatedSubject  # heavy (biomech, scipy): on demand

        self.subject = subject if subject is not None else SimulatedSubject()
        self.clock = clock or DEFAULT_CLOCK
        self.max_steps = max_steps
        self._lock = threading.Lock()
        self._t_ns: int | None = None
        self._inner = LatestFrameSource()

    def latest(self) -> dict[str, float]:
        return self.at(self.clock.now_ns())

    def at(self, t_ns: int) -> dict[str, float]:
        """Advance the subject to clock time ``t_ns`` (never backwards) and sample it."""
        with self._lock:
            now = t_ns
            if self._t_ns is None:
                self._t_ns = now - self.subject.dt_ns
            steps = (now - self._t_ns) // self.subject.dt_ns
            if steps > 0:
                self._inner.push(self.subject.advance(int(min(steps, self.max_steps))))
                self._t_ns += steps * self.subject.dt_ns
            return self._inner.latest()


class QuietStanceSource:
    """Quiet-standing sway without a subject model: sums of sinusoids at 0.1-1 Hz.

    The trunk tilts ``theta(t) = sum_k A_k sin(2 pi f_k t + phi_k)`` in each plane (about
    0.15 degrees r.m.s. sagittal, 0.09 frontal), and the chest, ``chest_height_m`` above
    the ankles, accelerates with ``-h theta''`` (small angles; backward pitch moves it
    towards -x, positive roll towards -y): about 0.04 m/s^2 r.m.s. A-P.

    Parameters
    ----------
    clock : Clock or None
        Time base.
    seed : int
        Random phases and amplitudes.
    chest_height_m : float
        Pendulum length to the sensor, m.
    """

    def __init__(self, *, clock: Clock | None = None, seed: int = 0,
                 chest_height_m: float = _CHEST_HEIGHT_M) -> None:
        self.clock = clock or DEFAULT_CLOCK
        self.height = chest_height_m
        rng = random.Random(seed)
        freqs = (0.1, 0.17, 0.29, 0.45, 0.7, 1.0)
        self._planes = []
        for scale in (1.0, 0.6):  # sagittal, frontal
            components = []
            for f in freqs:
                amplitude = scale * 0.0025 / (1.0 + 3.0 * f) * rng.uniform(0.5, 1.5)
                components.append((amplitude, 2.0 * math.pi * f, rng.uniform(0, 2 * math.pi)))
            self._planes.append(components)
        self._t0 = self.clock.now_ns()

    def _angle(self, plane: int, t: float) -> tuple[float, float]:
        angle = accel = 0.0
        for amplitude, omega, phase in self._planes[plane]:
            s = math.sin(omega * t + phase)
            angle += amplitude * s
            accel -= amplitude * omega * omega * s
        return angle, accel

    def latest(self) -> dict[str, float]:
        return self.at(self.clock.now_ns())

    def at(self, t_ns: int) -> dict[str, float]:
        """The sway at clock time ``t_ns``."""
        t = (t_ns - self._t0) / 1e9
        pitch, pitch_acc = self._angle(0, t)
        roll, roll_acc = self._angle(1, t)
        return {"chest_acc_x": -self.height * pitch_acc, "chest_acc_y": -self.height * roll_acc,
                "chest_acc_z": 0.0, "trunk_pitch": pitch, "trunk_roll": roll}


@dataclasses.dataclass
class _Settings:
    rate_hz: int
    mask: int
    radians: bool = False
    sensor_id: int = 1


def _mat_t_vec(rows: Sequence[Sequence[float]], v: Sequence[float]) -> tuple[float, ...]:
    """``R^T v`` for a row-major 3x3 ``R``."""
    (a, b, c), (d, e, f), (g, h, i) = rows
    x, y, z = v
    return (a * x + d * y + g * z, b * x + e * y + h * z, c * x + f * y + i * z)


class ImuTwin(SerialTwin):
    """LP-BUS responder with chest-IMU physics (see the module docstring).

    Parameters
    ----------
    name : str
        Device name.
    generation : Generation or str
        Firmware generation to emulate.
    source : ChestSource or None
        Chest kinematics; None uses :class:`QuietStanceSource`.
    transport : {"pty", "tcp"}
        Byte pipe (see :class:`~devices.serial_util.SerialTwin`).
    port : int
        TCP port (0: free port).
    link : str or Path or None
        pty symlink path.
    clock : Clock or None
        Drives the stream schedule and the device counter.
    faults : FaultPlan or None
        Faults on streamed frames.
    rate_hz : int
        Power-on stream rate, Hz.
    transmit_mask : int or None
        Power-on mask; None uses :data:`DEFAULT_POWER_ON_MASKS`.
    sensor_id : int
        OpenMAT id in replies.
    model, firmware, serial_number : str or None
        Identification strings (defaults depend on the generation).
    start_streaming : bool
        Stream at power-on (True, like the real sensor) or start in command mode.
    baudrate : int or None
        Emulated line rate (pty only); None accepts any.
    silent : bool
        Never answer nor stream.
    acc_noise_mps2, gyr_noise_rads, gyr_bias_rads : float
        Accelerometer and gyro white-noise standard deviations, and the gyro bias scale.
    acc_sign : float
        +1: report specific force; -1: the opposite sign.
    seed : int
        Sensor-noise seed.
    write_block_s, min_wake_s : float
        Clock time of frames gathered into one write and shortest real time between two
        writes, s (see :class:`~devices.serial_util.SerialTwin`); every frame keeps its own
        timestamp and kinematics.
    """

    family = "imu"

    def __init__(self, name: str = "imu", *, generation: Generation | str = Generation.V1,
                 source: ChestSource | None = None,
                 transport: Literal["pty", "tcp"] = "pty", port: int = 0,
                 link: str | Path | None = None, clock: Clock | None = None,
                 faults: FaultPlan | None = None, rate_hz: int = 100,
                 transmit_mask: int | None = None, sensor_id: int = 1,
                 model: str | None = None, firmware: str | None = None,
                 serial_number: str = "TWIN-0001", start_streaming: bool = True,
                 baudrate: int | None = None, silent: bool = False,
                 acc_noise_mps2: float = 0.015, gyr_noise_rads: float = 0.003,
                 gyr_bias_rads: float = 0.002, acc_sign: float = 1.0, seed: int = 0,
                 write_block_s: float = DEFAULT_WRITE_BLOCK_S,
                 min_wake_s: float = DEFAULT_MIN_WAKE_S) -> None:
        super().__init__(name, transport=transport, port=port, link=link, clock=clock,
                         faults=faults, write_block_s=write_block_s, min_wake_s=min_wake_s)
        self.generation = Generation(generation)
        v1 = self.generation is Generation.V1
        self.source: ChestSource = source or QuietStanceSource(clock=self.clock, seed=seed)
        mask = DEFAULT_POWER_ON_MASKS[self.generation] if transmit_mask is None else transmit_mask
        if not self._check_rate(rate_hz):
            raise ValueError(f"{name}: {rate_hz} Hz is not a {self.generation.value} stream "
                             f"rate; choose one of {SUPPORTED_RATES_HZ[self.generation]}")
        self._power_on = _Settings(rate_hz, mask, sensor_id=sensor_id)
        self._format_for(self._power_on)  # validates the mask
        self.model = model or ("LPMS-IG1-TWIN" if v1 else "LPMS-CU2-TWIN")
        self.firmware = firmware or ("2.5.1-twin" if v1 else "1.3.5-twin")
        self.serial_number = serial_number
        self.start_streaming = start_streaming
        self.baudrate = baudrate
        self.silent = silent
        self.acc_noise = acc_noise_mps2
        self.gyr_noise = gyr_noise_rads
        self.acc_sign = acc_sign
        self.rng = random.Random(seed)
        self.gyr_bias = tuple(self.rng.gauss(0.0, gyr_bias_rads) for _ in range(3))
        self._noise_lock = threading.Lock()
        # state (set by _power_cycle)
        self.settings = dataclasses.replace(self._power_on)
        self.mode: Literal["command", "stream"] = "stream"
        self.data_format = self._format_for(self.settings)
        self._parser = LpbusParser()
        self._t_boot = 0
        self._stream_t0 = 0
        self._frame_k = 0
        self._base_ticks = 0
        self._next_frame_ns: int | None = None
        self._prev_tilt: tuple[float, float] | None = None
        self._last_sample: ImuSample | None = None
        self.frames_sent = 0
        self.commands_received: list[int] = []

    # ------------------------------------------------------------------ settings
    def _check_rate(self, rate_hz: int) -> bool:
        return rate_hz in SUPPORTED_RATES_HZ[self.generation]

    def _format_for(self, settings: _Settings) -> DataFormat:
        degrees = self.generation is Generation.V1 and not settings.radians
        data_format = DataFormat(self.generation, settings.mask, angles_in_degrees=degrees,
                                 stream_freq_hz=settings.rate_hz)
        data_format.payload_length  # noqa: B018 - raises ValueError for unusable masks
        return data_format

    def _power_cycle(self, now_ns: int) -> None:
        self.settings = dataclasses.replace(self._power_on)
        self.data_format = self._format_for(self.settings)
        self._parser = LpbusParser()
        self._t_boot = now_ns
        self._prev_tilt = None
        if self.start_streaming and not self.silent:
            self._enter_stream(now_ns)
        else:
            self.mode = "command"
            self._next_frame_ns = None

    def _enter_stream(self, now_ns: int) -> None:
        self.mode = "stream"
        self.data_format = self._format_for(self.settings)
        tick_ns = self.data_format.tick_s * 1e9
        self._stream_t0 = now_ns
        self._frame_k = 0
        self._base_ticks = round((now_ns - self._t_boot) / tick_ns)
        self._next_frame_ns = now_ns + self._period_ns

    @property
    def _period_ns(self) -> int:
        return round(1e9 / self.settings.rate_hz)

    def _baud_mismatch(self) -> bool:
        if self.baudrate is None or self.pipe is None:
            return False
        line = self.pipe.line_baudrate()
        return line is not None and line != self.baudrate

    # ------------------------------------------------------------------ commands
    def _on_receive(self, data: bytes, now_ns: int) -> None:
        if self.silent or self._baud_mismatch():
            return
        for frame in self._parser.feed(data):
            self.commands_received.append(frame.command)
            reply = self._handle(frame, now_ns)
            if reply is not None:
                self.reply(reply.to_bytes())

    def _handle(self, frame: Frame, now_ns: int) -> Frame | None:
        sid = self.settings.sensor_id
        command = frame.command
        if command == Command.GOTO_COMMAND_MODE:
            self.mode = "command"
            self._next_frame_ns = None
            return ack(sid)
        if command == Command.GOTO_STREAM_MODE:
            self._enter_stream(now_ns)
            return ack(sid)
        if self.mode == "stream":
            return None  # only mode changes are answered while streaming
        if command == Command.GET_IMU_DATA:
            payload = encode_imu_data(self._sample(now_ns), self.data_format)
            return Frame(sid, int(Command.GET_IMU_DATA), payload)
        if self.generation is Generation.V1:
            return self._handle_v1(frame)
        return self._handle_v0(frame)

    def _u32_arg(self, frame: Frame) -> int | None:
        if len(frame.payload) != 4:
            return None
        return int.from_bytes(frame.payload, "little")

    def _set_rate(self, value: int | None) -> bool:
        if value is None or not self._check_rate(value):
            return False
        self.settings.rate_hz = value
        return True

    def _set_mask(self, value: int | None) -> bool:
        if value is None:
            return False
        try:
            self._format_for(dataclasses.replace(self.settings, mask=value))
        except ValueError:
            return False
        self.settings.mask = value
        return True

    def _handle_v1(self, frame: Frame) -> Frame | None:
        sid, c = self.settings.sensor_id, frame.command
        arg = self._u32_arg(frame)
        strings = {CommandV1.GET_SENSOR_MODEL: self.model,
                   CommandV1.GET_FIRMWARE_INFO: self.firmware,
                   CommandV1.GET_SERIAL_NUMBER: self.serial_number,
                   CommandV1.GET_FILTER_VERSION: "twin-filter-1"}
        if c in strings:
            return string_reply(c, strings[c], sid)
        getters = {CommandV1.GET_IMU_TRANSMIT_DATA: self.settings.mask,
                   CommandV1.GET_STREAM_FREQ: self.settings.rate_hz,
                   CommandV1.GET_DEGRAD_OUTPUT: int(self.settings.radians),
                   CommandV1.GET_IMU_ID: sid, CommandV1.GET_SENSOR_STATUS: 0}
        if c in getters:
            return u32_reply(c, getters[c], sid)
        ok = False
        if c == CommandV1.SET_IMU_TRANSMIT_DATA:
            ok = self._set_mask(arg)
        elif c == CommandV1.SET_STREAM_FREQ:
            ok = self._set_rate(arg)
        elif c == CommandV1.SET_DEGRAD_OUTPUT and arg in (0, 1):
            self.settings.radians, ok = bool(arg), True
        elif c == CommandV1.SET_IMU_ID and arg is not None and arg <= 0xFFFF:
            self.settings.sensor_id, ok = arg, True
        elif c == CommandV1.WRITE_REGISTERS:
            self._power_on, ok = dataclasses.replace(self.settings), True
        elif c == CommandV1.RESTORE_FACTORY_VALUE:
            mask = DEFAULT_POWER_ON_MASKS[Generation.V1]
            self.settings = _Settings(100, mask, sensor_id=sid)
            ok = True
        return ack(self.settings.sensor_id) if ok else nack(sid)

    def _handle_v0(self, frame: Frame) -> Frame | None:
        sid, c = self.settings.sensor_id, frame.command
        arg = self._u32_arg(frame)
        if c == CommandV0.GET_DEVICE_NAME:
            return string_reply(c, self.model[:16], sid, size=16)
        if c == CommandV0.GET_FIRMWARE_INFO:
            return string_reply(c, self.firmware, sid)
        if c == CommandV0.GET_SERIAL_NUMBER:
            return string_reply(c, self.serial_number, sid)
        if c == CommandV0.GET_FIRMWARE_VERSION:
            return Frame(sid, c, (1).to_bytes(4, "little", signed=True)
                         + (3).to_bytes(4, "little", signed=True)
                         + (5).to_bytes(4, "little", signed=True))
        if c == CommandV0.GET_CONFIG:
            word = self.settings.mask | V0_RATE_CODES.get(self.settings.rate_hz, 0)
            return u32_reply(c, word, sid)
        if c == CommandV0.GET_STATUS:
            return u32_reply(c, 0, sid)
        ok = False
        if c == CommandV0.SET_TRANSMIT_DATA:
            ok = self._set_mask(arg)
        elif c == CommandV0.SET_STREAM_FREQ:
            ok = self._set_rate(arg)
        elif c == CommandV0.WRITE_REGISTERS:
            self._power_on, ok = dataclasses.replace(self.settings), True
        elif c == CommandV0.RESTORE_FACTORY:
            self.settings = _Settings(100, DEFAULT_POWER_ON_MASKS[Generation.V0], sensor_id=sid)
            ok = True
        return ack(sid) if ok else nack(sid)

    # ------------------------------------------------------------------ stream
    def _next_due_ns(self) -> int | None:
        return self._next_frame_ns if self.mode == "stream" and not self.silent else None

    def _on_clock_skip(self, now_ns: int) -> None:
        """The device pauses over skipped clock time: its counter goes on without a gap."""
        if self._next_frame_ns is not None:
            jump = max(now_ns - (self._next_frame_ns - self._period_ns), 0)
            self._stream_t0 += jump
            self._t_boot += jump
            self._next_frame_ns += jump

    def _stream_due(self, now_ns: int) -> list[tuple[int, bytes]]:
        if self.mode != "stream" or self.silent or self._next_frame_ns is None:
            return []
        period = self._period_ns
        if now_ns - self._next_frame_ns > 1_000_000_000:  # stalled > 1 s: skip ahead
            self._frame_k = (now_ns - self._stream_t0) // period
            self._next_frame_ns = self._stream_t0 + (self._frame_k + 1) * period
        garbage = self._baud_mismatch()
        items = []
        while self._next_frame_ns <= now_ns:
            t_frame = self._next_frame_ns
            self._frame_k += 1
            self._next_frame_ns = self._stream_t0 + (self._frame_k + 1) * period
            frame = encode_imu_frame(self._sample(t_frame), self.data_format,
                                     self.settings.sensor_id)
            if garbage:
                frame = bytes(self.rng.randrange(256) for _ in frame)
            items.append((t_frame, frame))
            self.frames_sent += 1
        return items

    def _ticks(self) -> int:
        return (self._base_ticks + round(self._frame_k * self.data_format.ticks_per_frame)) \
            & 0xFFFFFFFF


    def _sample(self, t_ns: int) -> ImuSample:
        ticks = self._ticks()
        tick_s = self.data_format.tick_s
        if self._last_sample is not None and self.injector.stuck((t_ns - self.t_start_ns) / 1e9):
            return dataclasses.replace(self._last_sample, timestamp_ticks=ticks,
                                       timestamp_s=ticks * tick_s)
        at = getattr(self.source, "at", None)
        chest = at(t_ns) if at is not None else self.source.latest()
        sample = self._physics(chest, ticks, ticks * tick_s)
        self._last_sample = sample
        return sample

    def _physics(self, chest: dict[str, float], ticks: int, t_s: float) -> ImuSample:
        pitch, roll = float(chest["trunk_pitch"]), float(chest["trunk_roll"])
        acc_w = (float(chest["chest_acc_x"]), float(chest["chest_acc_y"]),
                 float(chest.get("chest_acc_z", 0.0)))
        quat = tilt_quaternion(pitch, roll)
        rows = quat_to_matrix(quat)
        g = STANDARD_GRAVITY_MPS2
        dt = 1.0 / self.settings.rate_hz
        if self._prev_tilt is None:
            pitch_rate = roll_rate = 0.0
        else:
            pitch_rate = (pitch - self._prev_tilt[0]) / dt
            roll_rate = (roll - self._prev_tilt[1]) / dt
        self._prev_tilt = (pitch, roll)
        # body rate: roll about lab x, then -pitch rate about the rolled y axis
        omega_w = (roll_rate, -pitch_rate * math.cos(roll), -pitch_rate * math.sin(roll))
        specific = _mat_t_vec(rows, (acc_w[0], acc_w[1], acc_w[2] + g))
        gyr = _mat_t_vec(rows, omega_w)
        lin = _mat_t_vec(rows, acc_w)
        mag = _mat_t_vec(rows, _EARTH_FIELD_T)
        sign, acc_noise, gyr_noise = self.acc_sign, self.acc_noise, self.gyr_noise
        (sx, sy, sz), (wx, wy, wz), (bx, by, bz) = specific, gyr, self.gyr_bias
        with self._noise_lock:  # the draws in this order: acc x, y, z, then gyro x, y, z
            gauss = self.rng.gauss
            acc3 = (sign * (sx + gauss(0.0, acc_noise)), sign * (sy + gauss(0.0, acc_noise)),
                    sign * (sz + gauss(0.0, acc_noise)))
            gyr3 = (wx + bx + gauss(0.0, gyr_noise), wy + by + gauss(0.0, gyr_noise),
                    wz + bz + gauss(0.0, gyr_noise))
        return ImuSample(
            timestamp_ticks=ticks, timestamp_s=t_s,
            acc_raw_mps2=acc3, acc_cal_mps2=acc3,
            gyr0_raw_rads=gyr3, gyr1_raw_rads=gyr3, gyr0_bias_cal_rads=gyr3,
            gyr1_bias_cal_rads=gyr3, gyr0_align_cal_rads=gyr3, gyr1_align_cal_rads=gyr3,
            mag_raw_t=(mag[0], mag[1], mag[2]), mag_cal_t=(mag[0], mag[1], mag[2]),
            ang_vel_rads=gyr3, quat_wxyz=quat, euler_rad=(roll, -pitch, 0.0),
            lin_acc_mps2=(lin[0], lin[1], lin[2]), pressure_pa=101325.0, altitude_m=0.0,
            temperature_c=34.0, heave_m=0.0)
