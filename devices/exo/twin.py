"""Exoskeleton controller twin: the Teensy side of ``exo.dbc`` on a python-can bus.

The twin stands in for the controller so that host code (``ExoDriver``) can be tested without
hardware. It speaks the same frames as the real controller, through the same codec.

Control loop
------------
One thread runs the loop at ``loop_hz`` (>= 500 Hz) with phase-locked deadlines: tick ``k`` is
due at ``start + k * period`` (never a sum of sleeps, so errors do not accumulate); a tick that
starts a whole period late skips the missed deadlines and keeps the phase. Each tick's
lateness against its deadline is recorded (:meth:`ExoControllerTwin.timing_summary`).

Timing modes. On a :class:`~devices.core.RealClock` (speed 1) the loop sleeps until
``spin_s`` before each deadline and busy-waits the rest, and each tick runs at the clock time
it actually starts, as on the hardware. On any other clock (a shared
:class:`~devices.core.ScaledClock` of a dry run) it never busy-waits: it wakes with
``clock.sleep_until`` and, when the loop period in real time (``1 / (loop_hz * speed)``) is
shorter than ``min_wake_s``, computes the ticks of ``min_wake_s`` of real time per wake
(``floor(min_wake_s * speed * loop_hz)``; a late wake catches up the ticks of up to
``max_catch_up_s`` of real time, older missed ticks are skipped). Every tick then
runs at its own deadline (exact ``dt``, telemetry exactly on its schedule) and sees exactly
the host frames that had arrived by that deadline: each received frame is dated on the
clock from its bus time stamp (its real age times the clock's speed), so batching never
makes a heartbeat look older or younger than it is. On a ``virtual`` bus every frame the
twin sends carries the bus (wall) time of its tick (``preserve_timestamps``), so the host's
publish times are the ticks' times, batched or not. Every safety time of the controller
(watchdog, heartbeat age, fault times, the silent window) is on the twin's clock, the one
shared with the driver; a :meth:`~devices.core.ScaledClock.skip` (an idle jump) restarts
the schedule and does not count as heartbeat silence.

Simulator stalls. A scaled clock runs on while the process is stalled (a virtual machine's
pause, a thread waiting for the GIL), and at ``--speed N`` a stall of ``s`` real seconds is
``N s`` of clock time in which nothing ran: at 8x a 10 ms stall is 80 ms without a
heartbeat, beyond the 60 ms watchdog. On a scaled clock the heartbeat age therefore leaves
out the stalls recorded in the clock's :class:`~devices.exo.stalls.StallLog`: by this loop
(a wake later than ``stall_s`` of real time, :attr:`ExoControllerTwin.stalls`; the stalled
ticks are still computed, up to ``max_catch_up_s``, yielding to the other threads every 64
ticks) and by the host's heartbeat loop when it shares the clock. A host that
stops sending (dead, paused, withholding) records no stall and still trips the watchdog
after 60 ms of clock time; on a :class:`~devices.core.RealClock` nothing is left out. Each
tick:

1. apply the host frames (heartbeat, command, gains) that had arrived by the tick's time;
2. **watchdog**, every tick: while the drive is enabled, no valid heartbeat (good checksum and
   an advancing counter) for ``watchdog_timeout_s`` (60 ms) latches ``heartbeat_lost``;
3. per leg: the knee state (from the :class:`~devices.subject.SimulatedSubject` when given,
   else from a rigid shank model), the torque law of ``biomech.exo`` (an ``ExoLaw`` built from
   the received mode, gains and torque limit, ``pd_gravity`` with the subject's kneeling-DIP
   links or the preset's; evaluated on floats by :func:`scalar_law`, the same arithmetic),
   the clamp, a first-order motor torque lag (2 ms) and a thermal
   model (heats with torque^2, cools to ambient);
4. fault checks: over-velocity (knee speed above the commanded velocity limit, itself at most
   16.2 rad/s), over-torque (measured above the torque limit plus a margin; after the limit is
   lowered the check follows it down with twice the motor lag), over-temperature, injected
   faults. A fault zeroes both motors in the same tick (drive disabled, as the real
   controller drops the enable pin), sets the mode off and latches until the host clears it;
5. the torque goes to the body: ``subject.set_exo_torque(left + right)`` (the subject is
   advanced to the tick's clock time when the twin owns it), or into the shank models;
6. telemetry per leg at ``telemetry_hz`` (200 Hz), status at ``status_hz`` (20 Hz) and after
   every host command, fault reports at once and at 10 Hz while latched.

Fault injection: a :class:`~devices.core.FaultPlan` (telemetry/status dropouts, byte
corruption, send jitter, a silent period, frozen telemetry) and the explicit methods
:meth:`~ExoControllerTwin.inject_fault`, :meth:`~ExoControllerTwin.set_temperature`,
:meth:`~ExoControllerTwin.set_joint` and :meth:`~ExoControllerTwin.set_external_torque`.
"""

from __future__ import annotations

import contextlib
import heapq
import logging
import math
import random
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from biomech.exo import PEAK_TORQUE_NM, PEAK_VELOCITY_RAD_S, ExoLaw, KneelingBody, clamp_torque
from biomech.presets import body_model, default_exo_law
from devices.core import Clock, DeviceError, FaultPlan, RealClock, Twin

from .codec import (
    FRAME_IDS,
    CanFrame,
    ControllerState,
    ControllerStatus,
    DecodeError,
    ExoDecoder,
    FaultCode,
    FaultReport,
    HostCommand,
    HostGains,
    HostHeartbeat,
    Leg,
    LegFault,
    Mode,
    RollingCounter,
    encode,
    telemetry_encoder,
)
from .stalls import DEFAULT_STALL_S, StallDetector, stall_log
from .wire import WireMessage

if TYPE_CHECKING:
    from devices.subject import SimulatedSubject

__all__ = ["ControllerConfig", "ExoControllerTwin", "LegSnapshot", "MotorModel", "ShankModel",
           "scalar_law"]

log = logging.getLogger(__name__)

LEGS = (Leg.LEFT, Leg.RIGHT)
_TORQUE_MODES = frozenset(mode for mode in Mode if mode.applies_torque)


@dataclass
class ControllerConfig:
    """Controller twin settings (times in s, rates in Hz, temperatures in degC).

    Attributes
    ----------
    loop_hz : float
        Control-loop rate (>= 500 Hz).
    telemetry_hz : float
        Telemetry rate per leg (100-200 Hz).
    status_hz, fault_report_hz : float
        Periodic ControllerStatus rate and FaultReport repeat rate while latched.
    watchdog_timeout_s : float
        Heartbeat silence that latches ``heartbeat_lost`` (default 3 heartbeat periods).
    torque_margin_nm : float
        Over-torque trips when the measured torque exceeds the limit by this much, N m.
    over_temperature_c, clear_hysteresis_c : float
        Over-temperature trip, and how far below it the motor must cool before a clear.
    ambient_c : float
        Ambient (and initial motor) temperature.
    motor_time_constant_s : float
        First-order lag of the motor torque (current loop), s.
    thermal_time_constant_s, heating_c_per_nm2_s : float
        Thermal model ``dT/dt = a tau^2 - (T - T_amb) / tau_th``; the default ``a`` gives a
        steady-state rise of about 85 degC at a continuous 35 N m.
    spin_s : float
        The loop sleeps until this long before a deadline, then busy-waits (real clock at
        speed 1 only).
    min_wake_s : float
        Shortest real time between two wakes of the loop on any other clock, s: the ticks
        due meanwhile are computed together, each at its own deadline.
    max_catch_up_s : float
        On any other clock, a late wake still computes the ticks due over this much real
        time (each at its deadline: no telemetry is lost); older ones are skipped, s.
    stall_s : float
        On any other clock, a wake later than this much real time means the process (the
        whole simulator, host included) stalled; the stalled clock time is not counted in
        the heartbeat age, s (0 disables). See the module docstring.
    max_rx_per_tick : int
        Received frames handled per tick at most (the rest wait for the next tick).
    """

    loop_hz: float = 500.0
    telemetry_hz: float = 200.0
    status_hz: float = 20.0
    fault_report_hz: float = 10.0
    watchdog_timeout_s: float = 0.06
    torque_margin_nm: float = 2.0
    over_temperature_c: float = 80.0
    clear_hysteresis_c: float = 5.0
    ambient_c: float = 25.0
    motor_time_constant_s: float = 0.002
    thermal_time_constant_s: float = 300.0
    heating_c_per_nm2_s: float = 2.3e-4
    spin_s: float = 0.0002
    min_wake_s: float = 0.008
    max_catch_up_s: float = 0.25
    stall_s: float = DEFAULT_STALL_S
    max_rx_per_tick: int = 64

    def __post_init__(self) -> None:
        if self.loop_hz < 500:
            raise ValueError(f"loop_hz must be >= 500 Hz, got {self.loop_hz}")
        if not 100 <= self.telemetry_hz <= 200:
            raise ValueError(f"telemetry_hz must lie in [100, 200] Hz, got {self.telemetry_hz}")
        if not 0 < self.watchdog_timeout_s <= 0.09:
            raise ValueError("watchdog_timeout_s must lie in (0, 0.09] s so that torque is zero "
                             f"within 100 ms of heartbeat silence, got {self.watchdog_timeout_s}")
        for name in ("status_hz", "fault_report_hz", "motor_time_constant_s",
                     "thermal_time_constant_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")
        if not 0 <= self.min_wake_s <= 0.01:
            raise ValueError(f"min_wake_s must lie in [0, 0.01] s, got {self.min_wake_s}")
        if not 0 <= self.max_catch_up_s <= 1.0:
            raise ValueError(f"max_catch_up_s must lie in [0, 1] s, got {self.max_catch_up_s}")
        if not 0 <= self.stall_s <= 0.1:
            raise ValueError(f"stall_s must lie in [0, 0.1] s, got {self.stall_s}")


@dataclass
class ShankModel:
    """Rigid shank about the knee: ``J theta'' = tau_exo + tau_ext - b theta' - k theta``.

    Attributes
    ----------
    inertia_kgm2 : float
        Shank-and-foot inertia about the knee, kg m^2.
    damping_nms_per_rad, stiffness_nm_per_rad : float
        Passive joint damping [N m s/rad] and stiffness [N m/rad].
    angle_rad, velocity_rad_s : float
        State.
    external_torque_nm : float
        Torque the person (or a test rig) applies, N m.
    held : bool
        The joint is pinned (fixture): the state does not evolve.
    """

    inertia_kgm2: float = 0.35
    damping_nms_per_rad: float = 0.8
    stiffness_nm_per_rad: float = 15.0
    angle_rad: float = 0.0
    velocity_rad_s: float = 0.0
    external_torque_nm: float = 0.0
    held: bool = False

    def step(self, exo_torque_nm: float, dt: float) -> None:
        """Advance ``dt`` seconds (semi-implicit Euler, sub-steps of at most 0.5 ms)."""
        if self.held or dt <= 0:
            return
        steps = max(1, math.ceil(dt / 5e-4))
        h = dt / steps
        torque = exo_torque_nm + self.external_torque_nm
        b, k, inertia = self.damping_nms_per_rad, self.stiffness_nm_per_rad, self.inertia_kgm2
        angle, velocity = self.angle_rad, self.velocity_rad_s
        for _ in range(steps):
            velocity += (torque - b * velocity - k * angle) / inertia * h
            angle += velocity * h
        self.angle_rad, self.velocity_rad_s = angle, velocity


@dataclass
class MotorModel:
    """Motor torque lag and temperature of one actuator.

    ``tau`` follows the command with time constant ``time_constant_s`` while the drive is
    enabled and drops to zero at once when it is disabled (enable pin low). Temperature:
    ``dT/dt = a tau^2 - (T - T_amb) / tau_th`` (exact for a step of constant torque).
    """

    time_constant_s: float = 0.002
    ambient_c: float = 25.0
    thermal_time_constant_s: float = 300.0
    heating_c_per_nm2_s: float = 2.3e-4
    torque_nm: float = 0.0
    temperature_c: float = 25.0

    def step(self, command_nm: float, enabled: bool, dt: float) -> float:
        """Advance ``dt`` seconds; return the measured torque [N m]."""
        if not enabled:
            self.torque_nm = 0.0
        elif dt > 0:
            alpha = 1.0 - math.exp(-dt / self.time_constant_s)
            self.torque_nm += (command_nm - self.torque_nm) * alpha
        if dt > 0:
            steady = self.ambient_c + (self.heating_c_per_nm2_s * self.torque_nm ** 2
                                       * self.thermal_time_constant_s)
            decay = math.exp(-dt / self.thermal_time_constant_s)
            self.temperature_c = steady + (self.temperature_c - steady) * decay
        return self.torque_nm


@dataclass(frozen=True)
class LegSnapshot:
    """One leg's internal state (SI units), for tests and diagnostics."""

    leg: Leg
    knee_angle_rad: float
    knee_velocity_rad_s: float
    torque_commanded_nm: float
    torque_measured_nm: float
    motor_temperature_c: float
    fault_bits: LegFault


@dataclass
class _LegState:
    leg: Leg
    motor: MotorModel
    shank: ShankModel
    angle: float = 0.0
    velocity: float = 0.0
    command: float = 0.0
    faults: LegFault = LegFault.NONE
    counter: RollingCounter = field(default_factory=RollingCounter)
    frozen: tuple[Any, ...] | None = None  # the last telemetry values sent (stuck fault)


@dataclass(frozen=True)
class FaultEvent:
    """A latched fault as the twin recorded it (host time in ns)."""

    t_ns: int
    code: FaultCode
    leg: Leg
    value: float
    limit: float


def _clamp(torque: float, limit: float) -> float:
    """:func:`biomech.exo.clamp_torque` on a float: NaN -> 0, clipped to +-limit."""
    if torque != torque:  # NaN
        return 0.0
    return min(max(torque, -limit), limit)


LegLaw = Callable[[float, float, float], float]
"""Per-leg torque [N m] from the knee angle [rad], knee velocity [rad/s] and hip angle [rad]."""


def scalar_law(law: ExoLaw) -> LegLaw:
    """``law.per_leg_torque`` on plain floats, for the control loop.

    :meth:`biomech.exo.ExoLaw.per_leg_torque` works on arrays; on the two scalars of a leg
    its NumPy overhead (tens of microseconds per call) would dominate a 500 Hz loop. This is
    the same arithmetic, term for term, on floats (``math.sin`` for ``np.sin``), clamped like
    :func:`biomech.exo.clamp_torque`; the tests check it against ``ExoLaw`` for every mode. A
    mode it does not know falls back to ``ExoLaw`` itself.
    """
    limit = float(law.limit)
    if limit < 0:
        raise ValueError(f"torque limit must be non-negative, got {limit}")
    if law.mode in ("off", "transparent"):
        return lambda knee, knee_velocity, hip: 0.0
    if law.mode == "stiffness":
        k_r = law.k_r

        def stiffness(knee: float, knee_velocity: float, hip: float) -> float:
            return _clamp(-k_r * knee, limit)

        return stiffness
    if law.mode == "pd_gravity" and law.body is not None:
        b, k_p, k_d, gamma, gravity = law.body, law.k_p, law.k_d, law.gamma, law.gravity
        sin = math.sin

        def pd_gravity(knee: float, knee_velocity: float, hip: float) -> float:
            try:
                load = 0.5 * b.hat_mass * (b.thigh_length * sin(knee) - b.hat_com * sin(hip))
            except ValueError:  # an infinite angle: np.sin gives NaN, the clamp then 0
                return 0.0
            load = load + b.thigh_mass * b.thigh_com * sin(knee)
            return _clamp(-k_p * knee - k_d * knee_velocity - gamma * gravity * load, limit)

        return pd_gravity
    size = max(law.knee_index, law.hip_index) + 1

    def fallback(knee: float, knee_velocity: float, hip: float) -> float:
        q, qd = np.zeros(size), np.zeros(size)
        q[law.hip_index] = hip
        q[law.knee_index], qd[law.knee_index] = knee, knee_velocity
        return float(clamp_torque(law.per_leg_torque(q, qd), limit))

    return fallback


def _kneeling_body(subject: SimulatedSubject | None) -> KneelingBody:
    """Kneeling-DIP body of the subject (when kneeling), else of the ``kneel-dip`` preset."""
    if subject is not None and subject.sagittal_body.name == "kneel-dip":
        law = default_exo_law(subject.sagittal_body)
    else:
        law = default_exo_law(body_model("kneel-dip"))
    assert law.body is not None
    return law.body


class _DelayedSender:
    """Sends frames after a delay (FaultPlan jitter) from its own thread."""

    def __init__(self, send: Any) -> None:
        self._send = send
        self._heap: list[tuple[float, int, can.Message]] = []
        self._cond = threading.Condition()
        self._seq = 0
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="exo-twin-jitter", daemon=True)
        self._thread.start()

    def submit(self, msg: can.Message, delay_s: float) -> None:
        with self._cond:
            self._seq += 1
            heapq.heappush(self._heap, (time.monotonic() + delay_s, self._seq, msg))
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._stopped and not self._heap:
                    self._cond.wait()
                if self._stopped:
                    return
                due, _, msg = self._heap[0]
                wait = due - time.monotonic()
                if wait > 0:
                    self._cond.wait(wait)
                    continue
                heapq.heappop(self._heap)
            self._send(msg)

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify()
        self._thread.join(timeout=1.0)


class ExoControllerTwin(Twin):
    """Simulated exoskeleton controller on a python-can bus (see the module docstring).

    Parameters
    ----------
    name : str
        Device name.
    channel : str, optional
        CAN channel; default a fresh unique ``virtual`` channel name.
    interface : str
        python-can interface (``virtual`` for tests, ``socketcan`` with ``vcan0``...).
    bus_kwargs : dict, optional
        Extra keyword arguments of ``can.Bus``.
    subject : SimulatedSubject, optional
        Body whose knee the device acts on; without one each leg is a :class:`ShankModel`.
    advance_subject : bool
        Advance the subject in real time from the control loop (set False when another
        component owns the subject's time; the twin then only reads it and sets the torque).
    subject_lock : threading.Lock, optional
        Held around every access to the subject when it is shared between threads.
    config : ControllerConfig, optional
        Rates, limits and models.
    clock : Clock, optional
        Time source (real clock by default).
    faults : FaultPlan, optional
        Fault injection.
    """

    family = "exo"

    def __init__(self, name: str = "exo", *, channel: str | None = None,
                 interface: str = "virtual", bus_kwargs: dict[str, Any] | None = None,
                 subject: SimulatedSubject | None = None, advance_subject: bool = True,
                 subject_lock: threading.Lock | None = None,
                 config: ControllerConfig | None = None, clock: Clock | None = None,
                 faults: FaultPlan | None = None) -> None:
        super().__init__(name, clock=clock, faults=faults)
        self.config = cfg = config or ControllerConfig()
        self.interface = interface
        self.channel = channel or f"exo-twin-{uuid.uuid4().hex[:12]}"
        self.bus_kwargs = dict(bus_kwargs or {})
        if subject is not None and subject.knee_index is None:
            raise ValueError("the subject's body model has no knee joint")
        self.subject = subject
        self.advance_subject = advance_subject
        self._subject_lock = subject_lock or contextlib.nullcontext()
        self._body = _kneeling_body(subject)
        if subject is not None:
            self._knee_index = int(subject.knee_index)  # type: ignore[arg-type]
            hip = subject.sagittal_body.hip_index
            self._hip_index = int(hip) if hip is not None else self._knee_index
        else:
            self._knee_index, self._hip_index = 0, 1

        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._bus: can.BusABC | None = None
        self._jitter: _DelayedSender | None = None
        self._rng = random.Random(self.faults.seed)
        self._decoder = ExoDecoder()

        # controller state
        self._state = ControllerState.DISABLED
        self._mode = Mode.OFF
        self._torque_limit = PEAK_TORQUE_NM
        self._torque_envelope = PEAK_TORQUE_NM
        self._velocity_limit = PEAK_VELOCITY_RAD_S
        self._gains = HostGains()
        self._law = ExoLaw(mode="off")
        self._leg_law: LegLaw = scalar_law(self._law)
        self._rx: deque[tuple[int, can.Message]] = deque()  # (arrival clock time ns, frame)
        self._speed = float(getattr(self.clock, "speed", 1.0)) or 1.0
        scaled = not (isinstance(self.clock, RealClock) and self._speed == 1.0)
        self._stall_log = stall_log(self.clock) if scaled and cfg.stall_s > 0 else None
        self._suspicious_age_ns = int(cfg.watchdog_timeout_s * 1e9) // 2
        self._wall_ref = self._tick_wall = time.time()  # wall time at clock time _clock_ref
        self._clock_ref = 0
        self._fault: FaultEvent | None = None
        self._fault_log: list[FaultEvent] = []
        self._pending_reports: deque[FaultEvent] = deque()
        self._injected: list[tuple[FaultCode, Leg]] = []
        self._last_heartbeat_ns: int | None = None
        self._command_echo = 0
        self._gains_echo = 0
        self._rejected = False
        self._status_due = False
        self._legs = {leg: _LegState(leg, self._new_motor(), ShankModel()) for leg in LEGS}
        self._leg_list = tuple(self._legs.values())
        self._telemetry_encoders = tuple(
            (FRAME_IDS["LegTelemetryLeft" if leg == Leg.LEFT else "LegTelemetryRight"],
             telemetry_encoder(leg)) for leg in self._legs)
        self._counters = {"status": RollingCounter(), "fault": RollingCounter()}

        # timing
        self._start_ns = 0
        self._last_tick_ns = 0
        self._subject_t_ns = 0
        self._next_telemetry_ns = 0
        self._next_status_ns = 0
        self._next_fault_ns = 0
        self._silent: tuple[int, int] | None = None
        self._lateness_ns: deque[int] = deque(maxlen=int(cfg.loop_hz * 600))
        self.ticks = 0
        self.missed_ticks = 0
        self.tick_errors = 0
        self.tx_frames = 0
        self.tx_errors = 0
        self.rx_errors = 0
        self.tx_dropped = 0
        self.telemetry_skipped = 0
        """Telemetry frames never made because the loop fell behind their slot."""
        self.stalls = 0
        """Wakes later than ``stall_s`` on a scaled clock (simulator stalls) this loop saw."""
        self.zero_torque_ns: int | None = None
        """Host time at which the last fault zeroed the torque."""

    def _new_motor(self) -> MotorModel:
        cfg = self.config
        return MotorModel(time_constant_s=cfg.motor_time_constant_s, ambient_c=cfg.ambient_c,
                          thermal_time_constant_s=cfg.thermal_time_constant_s,
                          heating_c_per_nm2_s=cfg.heating_c_per_nm2_s,
                          temperature_c=cfg.ambient_c)

    # ------------------------------------------------------------------ Twin interface
    @property
    def address(self) -> str:
        """The CAN channel name the driver must open."""
        return self.channel

    def start(self) -> None:
        """Open the bus and start the control loop; returns once the loop runs."""
        if self._thread is not None and self._thread.is_alive():
            return
        kwargs = dict(self.bus_kwargs)
        if self.interface == "virtual":  # frames keep the bus time of their tick (_send)
            kwargs.setdefault("preserve_timestamps", True)
        try:
            self._bus = can.Bus(interface=self.interface, channel=self.channel, **kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DeviceError(f"exo twin {self.name!r}: cannot open {self.interface} channel "
                              f"{self.channel!r}: {exc}") from exc
        if self.faults.jitter_s > 0:
            self._jitter = _DelayedSender(self._bus_send)
        self._stop.clear()
        self._ready.clear()
        self._thread = threading.Thread(target=self._run, name=f"exo-twin-{self.name}",
                                        daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout=5.0):
            self.stop()
            raise DeviceError(f"exo twin {self.name!r}: control loop did not start")

    def stop(self) -> None:
        """Stop the loop, zero the torque on the body, join threads and shut the bus down."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
        with self._lock:
            for leg in self._legs.values():
                leg.motor.torque_nm = 0.0
                leg.command = 0.0
            if self.subject is not None:
                with self._subject_lock:
                    self.subject.set_exo_torque(0.0)
        if self._jitter is not None:
            self._jitter.stop()
            self._jitter = None
        bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.shutdown()

    # ------------------------------------------------------------------ inspection
    @property
    def state(self) -> ControllerState:
        return self._state

    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def fault(self) -> FaultCode:
        return self._fault.code if self._fault else FaultCode.NONE

    @property
    def fault_log(self) -> list[FaultEvent]:
        """Every fault latched since start (primary and secondary)."""
        with self._lock:
            return list(self._fault_log)

    @property
    def gains(self) -> HostGains:
        return self._gains

    @property
    def torque_limit_nm(self) -> float:
        return self._torque_limit

    @property
    def velocity_limit_rad_s(self) -> float:
        return self._velocity_limit

    @property
    def codec_stats(self) -> dict[str, int]:
        """Counts of the host frames received (good, bad checksum, counter gaps...)."""
        with self._lock:
            return self._decoder.stats.summary()

    def leg_state(self, leg: Leg) -> LegSnapshot:
        """Internal state of one leg."""
        with self._lock:
            s = self._legs[Leg(leg)]
            return LegSnapshot(s.leg, s.angle, s.velocity, s.command, s.motor.torque_nm,
                               s.motor.temperature_c, s.faults)

    def period_errors_ms(self) -> np.ndarray:
        """Lateness of each recent tick against its phase-locked deadline, ms."""
        with self._lock:
            return np.asarray(self._lateness_ns, dtype=float) / 1e6

    def timing_summary(self) -> dict[str, float]:
        """p50/p99/max tick lateness [ms], tick and missed-tick counts."""
        errors = self.period_errors_ms()
        if errors.size == 0:
            return {"ticks": 0, "missed_ticks": self.missed_ticks, "p50_ms": math.nan,
                    "p99_ms": math.nan, "max_ms": math.nan, "mean_ms": math.nan}
        return {"ticks": int(errors.size), "missed_ticks": self.missed_ticks,
                "p50_ms": float(np.percentile(errors, 50)),
                "p99_ms": float(np.percentile(errors, 99)), "max_ms": float(errors.max()),
                "mean_ms": float(errors.mean())}

    def reset_timing(self) -> None:
        """Forget the recorded tick lateness (e.g. after a warm-up)."""
        with self._lock:
            self._lateness_ns.clear()
            self.missed_ticks = 0

    # ------------------------------------------------------------------ fault injection
    def inject_fault(self, code: FaultCode, leg: Leg = Leg.NONE) -> None:
        """Latch ``code`` at the next tick, as if the controller had detected it."""
        code = FaultCode(code)
        if code == FaultCode.NONE:
            raise ValueError("inject a fault code other than NONE")
        with self._lock:
            self._injected.append((code, Leg(leg)))

    def set_temperature(self, temperature_c: float, leg: Leg | None = None) -> None:
        """Set the motor temperature of one leg (or both), degC."""
        with self._lock:
            for state in self._select(leg):
                state.motor.temperature_c = float(temperature_c)

    def set_joint(self, leg: Leg | None = None, *, angle_rad: float | None = None,
                  velocity_rad_s: float | None = None, hold: bool | None = None) -> None:
        """Set the shank model's knee angle/velocity; ``hold`` pins (True) or frees the joint.

        Only without a subject (the subject's knee moves by itself).
        """
        if self.subject is not None:
            raise RuntimeError("set_joint acts on the shank model; this twin drives a subject")
        with self._lock:
            for state in self._select(leg):
                if angle_rad is not None:
                    state.shank.angle_rad = state.angle = float(angle_rad)
                if velocity_rad_s is not None:
                    state.shank.velocity_rad_s = state.velocity = float(velocity_rad_s)
                if hold is not None:
                    state.shank.held = bool(hold)

    def set_external_torque(self, torque_nm: float, leg: Leg | None = None) -> None:
        """Torque the person applies on the shank model, N m."""
        if self.subject is not None:
            raise RuntimeError("set_external_torque acts on the shank model only")
        with self._lock:
            for state in self._select(leg):
                state.shank.external_torque_nm = float(torque_nm)

    def _select(self, leg: Leg | None) -> list[_LegState]:
        if leg is None or Leg(leg) in (Leg.BOTH, Leg.NONE):
            return list(self._legs.values())
        return [self._legs[Leg(leg)]]

    # ------------------------------------------------------------------ loop
    def _run(self) -> None:
        cfg = self.config
        period = int(round(1e9 / cfg.loop_hz))
        speed = float(getattr(self.clock, "speed", 1.0))
        t0 = self.clock.now_ns()
        # (the config may have been changed between construction and start)
        self._suspicious_age_ns = int(cfg.watchdog_timeout_s * 1e9) // 2
        with self._lock:
            self._start_ns = self._last_tick_ns = self._subject_t_ns = t0
            self._next_telemetry_ns = self._next_status_ns = self._next_fault_ns = t0
            plan = self.faults
            if plan.disconnect_after_s is not None:
                begin = t0 + int(plan.disconnect_after_s * 1e9)
                self._silent = (begin, begin + int(plan.reconnect_after_s * 1e9))
        self._ready.set()
        if isinstance(self.clock, RealClock) and speed == 1.0:
            self._run_precise(t0, period)
        else:
            batch = max(1, int(cfg.min_wake_s * speed * cfg.loop_hz))
            self._run_scaled(t0, period, batch,
                             max(batch, int(cfg.max_catch_up_s * speed * cfg.loop_hz)))

    def _run_precise(self, t0: int, period: int) -> None:
        """Real clock: sleep, busy-wait the last ``spin_s``, tick at the actual time."""
        spin_ns = int(self.config.spin_s * 1e9)
        k = 0
        while not self._stop.is_set():
            k += 1
            deadline = t0 + k * period
            remaining = deadline - self.clock.now_ns()
            if remaining > spin_ns:
                time.sleep((remaining - spin_ns) / 1e9)
            while self.clock.now_ns() < deadline:
                pass
            now = self.clock.now_ns()
            self._wall_ref, self._clock_ref = time.time(), now
            late = now - deadline
            with self._lock:
                self._lateness_ns.append(late)
                if late >= period:
                    skipped = late // period
                    k += skipped
                    self.missed_ticks += skipped
                self._receive(now)
                self._safe_tick(now)

    def _run_scaled(self, t0: int, period: int, batch: int, catch_up: int) -> None:
        """Any other clock: wake every ``batch`` ticks, run each tick at its own deadline.

        A late wake computes up to ``catch_up`` due ticks (older ones are skipped, counted in
        :attr:`missed_ticks`). The lateness recorded for each tick is that of its wake
        against the newest deadline due.
        """
        clock = self.clock
        epoch = getattr(clock, "epoch", 0)
        stalls = (StallDetector(self._stall_log, self._speed, self.config.stall_s)
                  if self._stall_log is not None else None)
        k = 0  # ticks done
        while not self._stop.is_set():
            wake = t0 + (k + batch) * period
            clock.sleep_until(wake)
            now = clock.now_ns()
            self._wall_ref, self._clock_ref = time.time(), now
            with self._lock:
                if getattr(clock, "epoch", 0) != epoch:  # the clock skipped idle time
                    epoch = getattr(clock, "epoch", 0)
                    self._on_clock_skip(now)
                    t0, k = now - period, 0
                elif stalls is not None and stalls.wake(wake, now):
                    self.stalls += 1
                due = (now - t0) // period  # the newest tick due
                if due <= k:
                    continue
                self._receive(now)
                if due - k > catch_up:  # fell far behind: skip the oldest, keep the phase
                    self.missed_ticks += due - k - catch_up
                    k = due - catch_up
                late = now - (t0 + due * period)
                for tick in range(k + 1, due + 1):
                    self._lateness_ns.append(late)
                    self._safe_tick(t0 + tick * period)
                    if not (due - tick) % 64 and tick < due:  # catching up: let the host run
                        self._lock.release()
                        time.sleep(0)
                        self._lock.acquire()
                k = due

    def _on_clock_skip(self, now: int) -> None:
        """The clock jumped over idle time: neither heartbeat silence nor a stall."""
        last = self._last_heartbeat_ns
        if last is not None and self._last_tick_ns - last <= self.config.watchdog_timeout_s * 1e9:
            self._last_heartbeat_ns = now - (self._last_tick_ns - last)
        self._rx = deque((now, msg) for _, msg in self._rx)
        self._last_tick_ns = now - int(round(1e9 / self.config.loop_hz))
        # the output schedules restart now (nothing was skipped), the subject goes on from now
        self._next_telemetry_ns = max(self._next_telemetry_ns, now)
        self._next_status_ns = max(self._next_status_ns, now)
        self._next_fault_ns = max(self._next_fault_ns, now)
        self._subject_t_ns = now

    def _safe_tick(self, now: int) -> None:
        try:
            self._tick(now)
        except Exception:  # the loop must survive: latch a fault, zero torque
            self.tick_errors += 1
            log.exception("exo twin %s: control tick failed", self.name)
            self._latch(now, FaultCode.INTERNAL, Leg.NONE, 0.0, 0.0)
            self._zero_all()
        self.ticks += 1

    def _tick(self, now: int) -> None:
        cfg = self.config
        dt = min(max((now - self._last_tick_ns) / 1e9, 0.0), 0.05)
        self._last_tick_ns = now
        # the tick's time as a bus (wall) time: what its frames are stamped with
        self._tick_wall = self._wall_ref - (self._clock_ref - now) / self._speed / 1e9
        silent = self._silent is not None and self._silent[0] <= now < self._silent[1]
        self._drain(now, silent)

        # watchdog, every tick
        if self._state == ControllerState.ENABLED:
            age = self._heartbeat_age_s(now)
            if age > cfg.watchdog_timeout_s:
                self._latch(now, FaultCode.HEARTBEAT_LOST, Leg.NONE, min(age, 327.0),
                            cfg.watchdog_timeout_s)
        while self._injected:
            code, leg = self._injected.pop(0)
            self._latch(now, code, leg, 0.0, 0.0)

        self._control(now, dt)
        if not silent:
            self._transmit(now)

    def _heartbeat_age_s(self, now: int) -> float:
        """Clock time since the last valid heartbeat, simulator stalls left out, s."""
        last = self._last_heartbeat_ns
        if last is None:
            return math.inf
        age = now - last
        if self._stall_log is not None and age > self._suspicious_age_ns:
            age -= self._stall_log.excluded(last, now)
        return max(age, 0) / 1e9

    # ------------------------------------------------------------------ receive
    def _receive(self, now: int) -> None:
        """Move every frame waiting on the bus into the receive queue, dated on the clock.

        A frame's arrival is ``now`` minus its real age (from its bus time stamp: the send
        time on ``virtual``, the kernel receive time on socketcan) times the clock's speed,
        never later than ``now``; without a plausible time stamp it is ``now``.
        """
        bus = self._bus
        if bus is None:
            return
        speed_ns = self._speed * 1e9
        wall = time.time()
        rx = self._rx
        while True:
            try:
                msg = bus.recv(0.0)
            except can.CanError:
                self.rx_errors += 1
                return
            if msg is None:
                return
            age = wall - msg.timestamp if msg.timestamp else -1.0
            rx.append((now - int(age * speed_ns) if 0.0 <= age < 1.0 else now, msg))

    def _drain(self, now: int, silent: bool) -> None:
        """Apply the received frames that had arrived by ``now`` (``max_rx_per_tick`` at most)."""
        rx = self._rx
        for _ in range(self.config.max_rx_per_tick):
            if not rx or rx[0][0] > now:
                return
            msg = rx.popleft()[1]
            if silent:
                continue
            result = self._decoder.decode_message(msg)
            if isinstance(result, DecodeError):
                continue
            if isinstance(result, HostHeartbeat):
                if self._decoder.last_counter_advanced or self._last_heartbeat_ns is None:
                    self._last_heartbeat_ns = now
            elif isinstance(result, HostCommand):
                self._apply_command(result, now)
            elif isinstance(result, HostGains):
                self._gains = replace(result, counter=0)
                self._gains_echo = result.counter
                self._rebuild_law()
                self._status_due = True

    def _apply_command(self, cmd: HostCommand, now: int) -> None:
        self._command_echo = cmd.counter
        self._status_due = True
        rejected = False
        self._torque_limit = min(cmd.torque_limit_nm, PEAK_TORQUE_NM)
        self._velocity_limit = min(cmd.velocity_limit_rad_s, PEAK_VELOCITY_RAD_S)
        if cmd.clear_faults:
            if cmd.enable or cmd.mode != Mode.OFF:
                rejected = True
            elif self._fault is not None:
                if self._fault_cause_gone(now):
                    self._fault = None
                    self._pending_reports.clear()
                    for leg in self._legs.values():
                        leg.faults = LegFault.NONE
                    self._state = ControllerState.DISABLED
                else:
                    rejected = True
        if not cmd.enable:
            if self._state != ControllerState.FAULT:
                self._state = ControllerState.DISABLED
            self._mode = Mode.OFF
            rejected = rejected or cmd.mode != Mode.OFF
        elif self._state == ControllerState.FAULT:
            rejected = True
        elif self._state == ControllerState.DISABLED:
            fresh = self._heartbeat_age_s(now) <= self.config.watchdog_timeout_s
            if cmd.mode != Mode.OFF or not fresh:
                rejected = True
            else:
                self._state = ControllerState.ENABLED
        elif (cmd.mode.applies_torque and self._mode.applies_torque
              and cmd.mode != self._mode):
            rejected = True
        else:
            self._mode = cmd.mode
        self._rejected = rejected
        self._rebuild_law()

    def _fault_cause_gone(self, now: int) -> bool:
        cfg = self.config
        if self._heartbeat_age_s(now) > cfg.watchdog_timeout_s:
            return False
        for leg in self._legs.values():
            if leg.motor.temperature_c > cfg.over_temperature_c - cfg.clear_hysteresis_c:
                return False
            if abs(leg.velocity) > self._velocity_limit:
                return False
        return True

    def _rebuild_law(self) -> None:
        g = self._gains
        mode = self._mode if self._state == ControllerState.ENABLED else Mode.OFF
        self._law = ExoLaw(mode=mode.law_name, knee_index=self._knee_index,
                           hip_index=self._hip_index, k_r=g.k_r, k_p=g.k_p, k_d=g.k_d,
                           gamma=min(max(g.gamma, 0.0), 1.0), body=self._body, legs=1,
                           limit=self._torque_limit)
        self._leg_law = scalar_law(self._law)

    # ------------------------------------------------------------------ faults
    def _latch(self, now: int, code: FaultCode, leg: Leg, value: float, limit: float) -> None:
        event = FaultEvent(now, code, leg, float(value), float(limit))
        self._fault_log.append(event)
        self._pending_reports.append(event)
        bit = {FaultCode.OVER_TORQUE: LegFault.OVER_TORQUE,
               FaultCode.OVER_VELOCITY: LegFault.OVER_VELOCITY,
               FaultCode.OVER_TEMPERATURE: LegFault.OVER_TEMPERATURE}.get(code)
        if bit is not None:
            for state in self._select(leg):
                state.faults |= bit
        if self._fault is None:
            self._fault = event
            self.zero_torque_ns = now
        self._state = ControllerState.FAULT
        self._mode = Mode.OFF
        self._rebuild_law()
        self._zero_all()
        self._status_due = True
        log.warning("exo twin %s: fault %s (leg %s, value %.3g, limit %.3g)", self.name,
                    code.name.lower(), leg.name.lower(), value, limit)

    def _zero_all(self) -> None:
        for state in self._legs.values():
            state.command = 0.0
            state.motor.torque_nm = 0.0

    # ------------------------------------------------------------------ control
    def _control(self, now: int, dt: float) -> None:
        cfg = self.config
        subject = self.subject
        legs = self._leg_list
        hip = 0.0  # the shank model has no hip: the law sees it upright
        if subject is not None:
            with self._subject_lock:
                x = subject.sagittal.x
                n = subject.sagittal.n
                knee, knee_velocity = float(x[self._knee_index]), float(x[n + self._knee_index])
                hip = float(x[self._hip_index])
            for state in legs:
                state.angle, state.velocity = knee, knee_velocity
        else:
            for state in legs:
                shank = state.shank
                state.angle, state.velocity = shank.angle_rad, shank.velocity_rad_s

        drive_on = self._state == ControllerState.ENABLED
        torque_on = drive_on and self._mode in _TORQUE_MODES
        limit = self._torque_limit
        # over-torque envelope: follows a raised limit at once, a lowered one with twice the
        # motor lag (the measured torque needs that long to come down)
        if limit >= self._torque_envelope:
            self._torque_envelope = limit
        else:
            decay = math.exp(-dt / (2.0 * cfg.motor_time_constant_s))
            self._torque_envelope = limit + (self._torque_envelope - limit) * decay
        law = self._leg_law
        for state in legs:
            command = _clamp(law(state.angle, state.velocity, hip), limit) if torque_on else 0.0
            state.command = command
            state.motor.step(command, drive_on, dt)

        velocity_limit = self._velocity_limit
        ceiling = self._torque_envelope + cfg.torque_margin_nm
        hot = cfg.over_temperature_c
        for state in legs:  # a latch zeroes both motors: the next leg sees that
            motor = state.motor
            if drive_on:
                speed = abs(state.velocity)
                if speed > velocity_limit:
                    self._latch(now, FaultCode.OVER_VELOCITY, state.leg, speed, velocity_limit)
                torque = abs(motor.torque_nm)
                if torque > ceiling:
                    self._latch(now, FaultCode.OVER_TORQUE, state.leg, torque, ceiling)
            if motor.temperature_c > hot and not state.faults & LegFault.OVER_TEMPERATURE:
                self._latch(now, FaultCode.OVER_TEMPERATURE, state.leg, motor.temperature_c, hot)

        if subject is not None:
            total = 0.0
            for state in legs:
                total += state.motor.torque_nm
            with self._subject_lock:
                subject.set_exo_torque(total)
                if self.advance_subject:
                    steps = (now - self._subject_t_ns) // subject.dt_ns
                    if steps > 100:  # a long stall: do not replay it, drop the lost time
                        self._subject_t_ns += (steps - 100) * subject.dt_ns
                        steps = 100
                    if steps > 0:
                        subject.advance(int(steps))
                        self._subject_t_ns += int(steps) * subject.dt_ns
        else:
            for state in legs:
                state.shank.step(state.motor.torque_nm, dt)

    # ------------------------------------------------------------------ transmit
    def _transmit(self, now: int) -> None:
        cfg = self.config
        plan = self.faults
        if now >= self._next_telemetry_ns:
            due = self._next_telemetry_ns
            self._next_telemetry_ns = self._advance(due, now, cfg.telemetry_hz)
            slots = (self._next_telemetry_ns - due) // int(round(1e9 / cfg.telemetry_hz))
            if slots > 1:  # fell behind: those telemetry frames are never sent
                self.telemetry_skipped += (slots - 1) * len(self._legs)
            stuck = (plan.stuck_after_s is not None
                     and now - self._start_ns >= plan.stuck_after_s * 1e9)
            for state, (frame_id, encoder) in zip(self._leg_list, self._telemetry_encoders,
                                                  strict=True):
                # LegTelemetry's values in frame order, encoded without building the message
                if stuck and state.frozen is not None:
                    values = (*state.frozen[:-1], state.counter.next())
                else:
                    motor = state.motor
                    values = (state.angle, state.velocity, state.command, motor.torque_nm,
                              motor.temperature_c, int(state.faults), state.counter.next())
                    state.frozen = values
                self._send_data(frame_id, encoder(values), lossy=True)
        while self._pending_reports:
            event = self._pending_reports.popleft()
            self._send_fault(event)
            self._next_fault_ns = now + int(1e9 / cfg.fault_report_hz)
        if self._fault is not None and now >= self._next_fault_ns:
            self._next_fault_ns = self._advance(self._next_fault_ns, now, cfg.fault_report_hz)
            self._send_fault(self._fault)
        if self._status_due or now >= self._next_status_ns:
            if not self._status_due:
                self._next_status_ns = self._advance(self._next_status_ns, now, cfg.status_hz)
            self._status_due = False
            age = self._heartbeat_age_s(now)
            status = ControllerStatus(
                state=self._state, mode=self._mode if self._state == ControllerState.ENABLED
                else Mode.OFF, fault=self.fault,
                heartbeat_age_s=min(age, 65.535), torque_limit_nm=self._torque_limit,
                command_rejected=self._rejected, command_counter_echo=self._command_echo,
                gains_counter_echo=self._gains_echo, counter=self._counters["status"].next())
            self._send(encode(status), lossy=False)

    def _send_fault(self, event: FaultEvent) -> None:
        report = FaultReport(event.code, event.leg, self._fault is not None, event.value,
                             event.limit, self._counters["fault"].next())
        self._send(encode(report), lossy=False)

    @staticmethod
    def _advance(due_ns: int, now: int, rate_hz: float) -> int:
        period = int(round(1e9 / rate_hz))
        due_ns += period
        if due_ns <= now:  # fell behind: keep the phase, skip what was missed
            due_ns += ((now - due_ns) // period + 1) * period
        return due_ns

    def _send(self, frame: CanFrame, *, lossy: bool) -> None:
        self._send_data(frame.arbitration_id, frame.data, lossy=lossy)

    def _send_data(self, arbitration_id: int, data: bytes, *, lossy: bool) -> None:
        plan = self.faults
        if lossy and plan.dropout_prob and self._rng.random() < plan.dropout_prob:
            self.tx_dropped += 1
            return
        if plan.corrupt_prob and self._rng.random() < plan.corrupt_prob:
            damaged = bytearray(data)
            damaged[self._rng.randrange(len(data))] ^= self._rng.randrange(1, 256)
            data = bytes(damaged)
        msg = WireMessage(timestamp=self._tick_wall, arbitration_id=arbitration_id, data=data,
                          is_extended_id=False)
        if self._jitter is not None:  # jitter_s is clock time; the sender waits in real time
            delay = self._rng.uniform(0.0, plan.jitter_s) / self._speed
            msg.timestamp += delay
            self._jitter.submit(msg, delay)
        else:
            self._bus_send(msg)

    def _bus_send(self, msg: can.Message) -> None:
        bus = self._bus
        if bus is None:
            return
        try:
            bus.send(msg, timeout=0.01)
            self.tx_frames += 1
        except can.CanError:
            self.tx_errors += 1
