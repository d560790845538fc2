"""LPMS IMU driver: LP-BUS over a serial port (USB-serial, pty or ``socket://``).

Start-up (after the shared ``device-protocols.md`` section 1.5), run on connect and again
after every reconnect:

1. Open the port (exclusive). With ``baudrate=None`` the bauds in ``probe_bauds`` (default
   921600, 460800, 230400, 115200) are tried in turn; ``socket://`` and ``loop://`` ignore
   the baud, so there only one attempt is made. A port that does not open is a
   :class:`~devices.serial_util.PortUnavailableError` ("no port", names the URL) at once;
   a port that opens but never acknowledges is a :class:`NoAckError` ("no ACK") after all
   bauds were tried.
2. Wait ``settle_s``, drop stale input, send GOTO_COMMAND_MODE and wait for its ACK
   (``ack_timeout_s``, ``ack_retries`` attempts). Data frames of a stream that is already
   running are skipped while waiting.
3. Detect the firmware generation (unless configured): GET_FIRMWARE_INFO (21) answered by
   a 24-byte string means V1 (IG1/BE1/LPMS3), anything else legacy V0. Read model,
   firmware and serial number (V1: 20/21/22; V0: 91/92/90).
4. Configure: V1 SET_DEGRAD_OUTPUT = radians; SET_STREAM_FREQ (``rate_hz``, which must be a
   rate the generation supports) with read-back (V1: GET_STREAM_FREQ); SET_TRANSMIT_DATA
   (acceleration, angular velocity, quaternion; the timestamp is always sent) with
   read-back (V1: GET_IMU_TRANSMIT_DATA; V0: the output bits of GET_CONFIG).
5. GOTO_STREAM_MODE (ACK), then a reader thread parses frames with
   :class:`~devices.imu.lpbus.LpbusParser` and emits samples on stream ``imu``.

Payload of an ``imu`` sample (SI units)
---------------------------------------
``acc_x_mps2, acc_y_mps2, acc_z_mps2``
    Specific force in the sensor frame, m/s^2 (the wire's g times 9.80665, times
    ``acc_sign``): about +9.81 on the upward axis at rest.
``gyr_x_rads, gyr_y_rads, gyr_z_rads``
    Angular velocity in the sensor frame, rad/s.
``quat_w, quat_x, quat_y, quat_z``
    Orientation (rotates sensor-frame vectors into the sensor's Earth frame, z up).
``acc_ap_mps2, acc_ml_mps2, acc_vert_mps2``
    Kinematic chest acceleration with gravity removed, in a heading-free lab frame:
    anterior-posterior (+ forwards), medial-lateral (+ to the subject's left), vertical
    (+ up). Ready for the replay's 95 % acceleration ellipse (AP, ML).
``timestamp_ticks, device_time_s``
    Raw u32 device counter (also ``Sample.counter``) and its value in seconds.

``Sample.publish_time_ns`` is the device time mapped to host time with
:class:`~devices.serial_util.DeviceTimeMapper`; ``log_time_ns`` is the host receive time of
the read that brought the frame (frames read together share it). The mapper is reset after
a reconnect and when the clock skips idle time.

Mounting assumption
-------------------
The sensor sits on the sternum with its x axis pointing anterior (out of the chest), y to
the subject's left and z up along the trunk when the subject stands upright; its
accelerometer reports specific force (+1 g on the upward axis at rest). A sensor that
reports the opposite sign is handled with ``acc_sign=-1``. The quaternion supplies the tilt;
the anterior direction is the horizontal projection of the sensor x axis, so the sensor's
heading reference (magnetic north or wherever the filter started) does not matter. The
horizontal components are undefined (NaN) when the sensor x axis is vertical.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

from devices.core import Clock, DeviceError
from devices.imu.lpbus import (
    STANDARD_GRAVITY_MPS2,
    Command,
    DataFormat,
    Frame,
    Generation,
    LpbusDecodeError,
    LpbusParser,
    Request,
    decode_imu_data,
    decode_string,
    decode_u32,
    detect_generation,
    get_firmware_info,
    get_sensor_model,
    get_serial_number,
    get_stream_freq,
    get_transmit_data,
    goto_command_mode,
    goto_stream_mode,
    set_degrad_output,
    set_stream_freq,
    set_transmit_data,
)
from devices.serial_util import (
    DeviceTimeMapper,
    SerialStreamDriver,
    baud_is_ignored,
    open_serial,
    read_some,
)

__all__ = [
    "AUTO_BAUDS",
    "DEFAULT_MASKS",
    "STREAM",
    "SUPPORTED_RATES_HZ",
    "ImuDriver",
    "NoAckError",
    "quat_multiply",
    "quat_to_matrix",
    "tilt_quaternion",
    "world_acceleration",
]

STREAM = "imu"
"""Stream name of the IMU samples."""
AUTO_BAUDS = (921600, 460800, 230400, 115200)
"""Bauds probed, in order, when no baud rate is configured."""
SUPPORTED_RATES_HZ: dict[Generation, tuple[int, ...]] = {
    Generation.V1: (5, 10, 50, 100, 500),
    Generation.V0: (5, 10, 25, 50, 100, 200, 400, 800),
}
"""Stream rates the firmware accepts (V0: 800 Hz only on some firmware), Hz."""
DEFAULT_MASKS: dict[Generation, int] = {
    Generation.V1: (1 << 1) | (1 << 10) | (1 << 11),  # accCal, angVel, quat
    Generation.V0: (1 << 11) | (1 << 16) | (1 << 18),  # acc, angVel, quat
}
"""Transmit masks: acceleration, angular velocity, quaternion (timestamp always)."""
_V0_CONFIG_RATE_BITS = 0x7  # GET_CONFIG bits 0-2: sampling-rate code, not outputs
_MAX_REPLY_PAYLOAD = 32  # longest command reply payload (char[24] strings, int32[3]), bytes


class NoAckError(DeviceError):
    """The port opened but the sensor did not acknowledge (or answer) a command."""


# --------------------------------------------------------------------------------------
# Orientation helpers (pure)
# --------------------------------------------------------------------------------------

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]


def quat_multiply(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a * b`` of (w, x, y, z) quaternions (apply ``b`` first)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def tilt_quaternion(pitch_rad: float, roll_rad: float) -> Quat:
    """Orientation of an upright-mounted chest sensor for a trunk tilt (lab conventions).

    Parameters
    ----------
    pitch_rad : float
        Trunk pitch, rad, positive leaning backwards (towards -x), as in
        :class:`devices.subject.SimulatedSubject`: a rotation by ``-pitch`` about y.
    roll_rad : float
        Trunk roll, rad, positive leaning towards -y (the subject's right): a rotation
        by ``+roll`` about x, applied after the pitch.

    Returns
    -------
    tuple of 4 float
        (w, x, y, z), rotating sensor-frame vectors into the lab frame.
    """
    half_p, half_r = -0.5 * pitch_rad, 0.5 * roll_rad
    q_pitch = (math.cos(half_p), 0.0, math.sin(half_p), 0.0)
    q_roll = (math.cos(half_r), math.sin(half_r), 0.0, 0.0)
    return quat_multiply(q_roll, q_pitch)


def quat_to_matrix(q: Sequence[float]) -> tuple[Vec3, Vec3, Vec3]:
    """Rotation matrix (rows) of a (w, x, y, z) quaternion, normalised first.

    Raises
    ------
    ValueError
        If the quaternion has zero norm.
    """
    w, x, y, z = (float(v) for v in q)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not norm > 0:
        raise ValueError("zero quaternion")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def world_acceleration(acc_sensor_mps2: Sequence[float], quat_wxyz: Sequence[float],
                       gravity_mps2: float = STANDARD_GRAVITY_MPS2) -> Vec3:
    """Gravity-free acceleration in the heading-free lab frame (see the module docstring).

    Parameters
    ----------
    acc_sensor_mps2 : sequence of 3 float
        Specific force in the sensor frame, m/s^2.
    quat_wxyz : sequence of 4 float
        Sensor orientation (sensor to Earth frame, z up).
    gravity_mps2 : float
        Gravity removed from the vertical, m/s^2.

    Returns
    -------
    tuple of 3 float
        (anterior-posterior, medial-lateral, vertical) acceleration, m/s^2; AP and ML are
        NaN when the sensor x axis is vertical.
    """
    rows = quat_to_matrix(quat_wxyz)
    fx, fy, fz = (float(v) for v in acc_sensor_mps2)
    ax = rows[0][0] * fx + rows[0][1] * fy + rows[0][2] * fz
    ay = rows[1][0] * fx + rows[1][1] * fy + rows[1][2] * fz
    az = rows[2][0] * fx + rows[2][1] * fy + rows[2][2] * fz - gravity_mps2
    hx, hy = rows[0][0], rows[1][0]  # sensor x axis in the Earth frame, horizontal part
    norm = math.hypot(hx, hy)
    if norm < 1e-6:
        return (math.nan, math.nan, az)
    hx, hy = hx / norm, hy / norm
    return (ax * hx + ay * hy, -ax * hy + ay * hx, az)


# --------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------


class ImuDriver(SerialStreamDriver):
    """LPMS IMU over LP-BUS (both firmware generations); see the module docstring.

    Parameters
    ----------
    name : str
        Device name (samples, messages).
    url : str
        pyserial URL: ``/dev/ttyUSB0``, a pty path, ``socket://127.0.0.1:PORT``...
    clock : Clock or None
        Host clock for sample stamps.
    baudrate : int or None
        Line rate, baud; None probes ``probe_bauds``.
    probe_bauds : sequence of int
        Bauds tried in order when ``baudrate`` is None.
    rate_hz : int
        Stream rate, Hz (must be in :data:`SUPPORTED_RATES_HZ` unless ``allow_any_rate``).
    generation : Generation, str or None
        Firmware generation; None detects it.
    sensor_id : int
        OpenMAT id addressed by commands.
    transmit_mask : int or None
        Data blocks to stream; None uses :data:`DEFAULT_MASKS`. Must include an
        acceleration block and the quaternion for the world-frame keys.
    ack_timeout_s : float
        Wait for each reply, s.
    ack_retries : int
        Attempts per command.
    settle_s : float
        Pause after opening the port, s.
    acc_sign : float
        +1 if the sensor reports specific force, -1 if it reports the opposite sign.
    allow_any_rate : bool
        Skip the rate check (firmware with other rates).
    **link : Any
        ``reconnect``, ``watchdog_s``, ``backoff_initial_s``, ``backoff_max_s``,
        ``exclusive`` (see :class:`~devices.serial_util.SerialStreamDriver`).
    """

    family = "imu"

    def __init__(self, name: str, url: str, *, clock: Clock | None = None,
                 baudrate: int | None = 921600, probe_bauds: Sequence[int] = AUTO_BAUDS,
                 rate_hz: int = 100, generation: Generation | str | None = None,
                 sensor_id: int = 1, transmit_mask: int | None = None,
                 ack_timeout_s: float = 0.3, ack_retries: int = 3, settle_s: float = 0.25,
                 acc_sign: float = 1.0, allow_any_rate: bool = False, **link: Any) -> None:
        super().__init__(name, url, clock=clock, baudrate=baudrate or probe_bauds[0],
                         settle_s=settle_s, **link)
        if ack_retries < 1 or ack_timeout_s <= 0:
            raise ValueError("ack_retries must be >= 1 and ack_timeout_s positive")
        self.requested_baudrate = baudrate
        self.probe_bauds = tuple(probe_bauds)
        self.rate_hz = int(rate_hz)
        self.configured_generation = Generation(generation) if generation else None
        self.sensor_id = sensor_id
        self.transmit_mask_option = transmit_mask
        self.ack_timeout_s = ack_timeout_s
        self.ack_retries = ack_retries
        self.acc_sign = float(acc_sign)
        self.allow_any_rate = allow_any_rate
        # learned from the device
        self.generation: Generation | None = None
        self.model: str | None = None
        self.firmware: str | None = None
        self.serial_number: str | None = None
        self.baudrate_in_use: int | None = None
        self.data_format: DataFormat | None = None
        # per link
        self._parser = LpbusParser()
        self._bad_base = 0
        self._skipped_base = 0
        self.decode_errors = 0
        self._mapper = DeviceTimeMapper()
        self._clock_epoch = getattr(self.clock, "epoch", 0)
        self._last_ticks: int | None = None
        self._tick_wraps = 0

    # ------------------------------------------------------------------ info
    @property
    def info(self) -> dict[str, Any]:
        """What the driver learned and set: generation, model, firmware, baud, rate, mask."""
        fmt = self.data_format
        return {
            "generation": self.generation.value if self.generation else None,
            "model": self.model,
            "firmware": self.firmware,
            "serial_number": self.serial_number,
            "baudrate": self.baudrate_in_use,
            "rate_hz": self.rate_hz,
            "transmit_mask": fmt.transmit_mask if fmt else None,
        }

    # ------------------------------------------------------------------ transactions
    def _new_parser(self) -> None:
        self._bad_base += self._parser.bad_frames
        self._skipped_base += self._parser.skipped_bytes
        self._parser = LpbusParser()

    def _transact(self, port: Any, request: Request, *,
                  retries: int | None = None) -> Frame | None:
        """Send ``request`` and return its answer (or a NACK); None after the retries."""
        for _ in range(retries or self.ack_retries):
            self._parser.feed(read_some(port, 0.0))  # drop stale replies and stream data
            port.write(request.to_bytes())
            deadline = time.monotonic() + self.ack_timeout_s
            while (remaining := deadline - time.monotonic()) > 0:
                self._check_cancel()
                for frame in self._parser.feed(read_some(port, min(remaining, 0.05))):
                    streamed = frame.command == Command.GET_IMU_DATA
                    if streamed and request.reply_command != Command.GET_IMU_DATA:
                        continue  # a stream still running
                    if request.is_answered_by(frame):
                        return frame
        return None

    def _require(self, port: Any, request: Request, what: str) -> Frame:
        """Like :meth:`_transact`, but a missing answer or a NACK raises."""
        frame = self._transact(port, request)
        kind = "ACK" if request.reply_command == Command.ACK else "reply"
        if frame is None:
            raise NoAckError(
                f"{self.name}: no {kind} to {what} from {self.url!r} "
                f"({self.ack_retries} x {self.ack_timeout_s:.2f} s)")
        if frame.is_nack and request.reply_command != Command.NACK:
            raise DeviceError(f"{self.name}: {what} refused (NACK) by the sensor at {self.url!r}")
        return frame

    def _query_string(self, port: Any, request: Request) -> str | None:
        """A string GET; None when unanswered or refused (identification is optional)."""
        frame = self._transact(port, request, retries=1)
        if frame is None or frame.is_nack:
            return None
        return decode_string(frame.payload)

    # ------------------------------------------------------------------ hooks
    def _open_link(self) -> Any:
        if self.requested_baudrate is not None:
            bauds: tuple[int, ...] = (self.requested_baudrate,)
        elif baud_is_ignored(self.url):
            bauds = self.probe_bauds[:1]
        else:
            bauds = self.probe_bauds
        for baud in bauds:
            port = open_serial(self.url, device=self.name, baudrate=baud,
                               exclusive=self.exclusive)  # "no port" raises at once
            try:
                self._settle()
                port.reset_input_buffer()
                self._new_parser()
                if self._transact(port, goto_command_mode(self.sensor_id)) is not None:
                    self.baudrate_in_use = baud
                    return port
            except BaseException:
                self._close_port(port)
                raise
            self._close_port(port)
        tried = ", ".join(str(b) for b in bauds)
        raise NoAckError(
            f"{self.name}: the port {self.url!r} opened, but the sensor sent no ACK to "
            f"GOTO_COMMAND_MODE at {tried} baud ({self.ack_retries} x "
            f"{self.ack_timeout_s:.2f} s each): check the baud rate, the sensor type and "
            f"that it is powered")

    def _handshake(self, port: Any) -> None:
        if self.configured_generation is not None:
            generation = self.configured_generation
            firmware_reply = None
        else:
            probe = get_firmware_info(Generation.V1, self.sensor_id)
            firmware_reply = self._transact(port, probe, retries=1)
            generation = detect_generation(firmware_reply)
        self.generation = generation
        self.model = self._query_string(port, get_sensor_model(generation, self.sensor_id))
        if generation is Generation.V1 and firmware_reply is not None:
            self.firmware = decode_string(firmware_reply.payload)
        else:
            self.firmware = self._query_string(port,
                                               get_firmware_info(generation, self.sensor_id))
        self.serial_number = self._query_string(port,
                                                get_serial_number(generation, self.sensor_id))

    def _setup(self, port: Any) -> None:
        generation = self.generation
        if generation is None:
            raise DeviceError(f"{self.name}: not connected (call connect() first)")
        rates = SUPPORTED_RATES_HZ[generation]
        if not self.allow_any_rate and self.rate_hz not in rates:
            raise DeviceError(f"{self.name}: {self.rate_hz} Hz is not a {generation.value} "
                              f"stream rate; choose one of {rates}")
        mask = self.transmit_mask_option
        if mask is None:
            mask = DEFAULT_MASKS[generation]
        data_format = DataFormat(generation, mask, angles_in_degrees=False,
                                 stream_freq_hz=self.rate_hz)
        data_format.payload_length  # noqa: B018 - validates the mask before sending it
        sid = self.sensor_id
        if generation is Generation.V1:
            self._require(port, set_degrad_output(True, sid), "SET_DEGRAD_OUTPUT")
        self._require(port, set_stream_freq(self.rate_hz, generation, sid), "SET_STREAM_FREQ")
        if generation is Generation.V1:
            got = decode_u32(self._require(port, get_stream_freq(sid),
                                           "GET_STREAM_FREQ").payload)
            if got != self.rate_hz:
                raise DeviceError(f"{self.name}: stream rate read back as {got} Hz, "
                                  f"set {self.rate_hz} Hz")
        self._require(port, set_transmit_data(mask, generation, sid), "SET_TRANSMIT_DATA")
        word = decode_u32(self._require(port, get_transmit_data(generation, sid),
                                        "GET_TRANSMIT_DATA").payload)
        if generation is Generation.V0:
            word &= ~_V0_CONFIG_RATE_BITS
        if word != mask:
            raise DeviceError(f"{self.name}: transmit mask read back as {word:#x}, "
                              f"set {mask:#x}")
        self.data_format = data_format
        # A corrupted length field makes the parser wait for that many bytes; capping the
        # length at what this link can carry keeps the resynchronisation delay short.
        self._parser.max_payload = max(data_format.payload_length, _MAX_REPLY_PAYLOAD)
        ticks = data_format.ticks_per_frame
        self.stats.counter_step = max(1, round(ticks))
        self.stats.counter_modulo = 1 << 32

    def _begin_stream(self, port: Any) -> None:
        if self.data_format is None:
            self._setup(port)
        self._require(port, goto_stream_mode(self.sensor_id), "GOTO_STREAM_MODE")

    def _end_stream(self, port: Any) -> None:
        port.write(goto_command_mode(self.sensor_id).to_bytes())

    def _on_link_reset(self) -> None:
        self._parser.flush()
        self._new_parser()
        self._mapper.reset()
        self._last_ticks = None
        self._tick_wraps = 0

    # ------------------------------------------------------------------ stream
    def _on_bytes(self, data: bytes, t_ns: int) -> None:
        epoch = getattr(self.clock, "epoch", 0)
        if epoch != self._clock_epoch:  # a clock skip: the device time offset is new
            self._clock_epoch = epoch
            self._mapper.reset()
        data_format = self.data_format
        frames = self._parser.feed(data)
        if data_format is not None:
            for frame in frames:
                if frame.command == Command.GET_IMU_DATA:
                    self._emit_frame(frame, data_format, t_ns)
        self.stats.bad_frames = self._bad_base + self._parser.bad_frames + self.decode_errors
        self.stats.skipped_bytes = self._skipped_base + self._parser.skipped_bytes

    def _emit_frame(self, frame: Frame, data_format: DataFormat, t_ns: int) -> None:
        try:
            sample = decode_imu_data(frame.payload, data_format)
        except (LpbusDecodeError, ValueError):
            self.decode_errors += 1
            return
        ticks = sample.timestamp_ticks
        if self._last_ticks is not None and ticks < self._last_ticks:
            if self._last_ticks - ticks > 1 << 31:
                self._tick_wraps += 1  # u32 wrap
            else:  # the device restarted its clock
                self._mapper.reset()
                self._tick_wraps = 0
        self._last_ticks = ticks
        device_s = ((self._tick_wraps << 32) + ticks) * data_format.tick_s
        payload: dict[str, Any] = {"timestamp_ticks": ticks, "device_time_s": device_s}
        acc = sample.acceleration_mps2
        if acc is not None:
            sign = self.acc_sign
            acc = (acc[0] * sign, acc[1] * sign, acc[2] * sign)
            payload["acc_x_mps2"], payload["acc_y_mps2"], payload["acc_z_mps2"] = acc
        gyr = sample.angular_rate_rads
        if gyr is not None:
            payload["gyr_x_rads"], payload["gyr_y_rads"], payload["gyr_z_rads"] = gyr
        quat = sample.quat_wxyz
        if quat is not None:
            payload["quat_w"], payload["quat_x"], payload["quat_y"], payload["quat_z"] = quat
            if acc is not None:
                try:
                    ap, ml, vert = world_acceleration(acc, quat)
                except ValueError:
                    ap = ml = vert = math.nan
                payload["acc_ap_mps2"], payload["acc_ml_mps2"], payload["acc_vert_mps2"] = (
                    ap, ml, vert)
        self.emit(STREAM, payload, counter=ticks,
                  device_time_ns=self._mapper.update(device_s, t_ns), log_time_ns=t_ns)
