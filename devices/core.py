"""What every device shares: the clock, samples, stream statistics, the driver life cycle.

Time
----
All times are integer nanoseconds. A :class:`Clock` gives ``now_ns()``: wall-clock time derived
from a monotonic base fixed when the clock is made (so it never jumps backwards), and
``sleep_until(t_ns)``. :class:`RealClock` is the default; the runtime can give every driver and
twin one shared simulated clock instead (faster-than-real-time dry runs).

Samples
-------
A :class:`Sample` carries ``log_time_ns`` (host receive time), ``publish_time_ns`` (the device's
own timestamp mapped to host time, or the host time when the device has none), the raw device
``counter`` (to find gaps offline) and the SI payload.

Driver life cycle
-----------------
``connect() -> configure() -> start(sink) -> ... -> stop() -> close()``; ``run_with_reconnect``
re-runs connect/configure/start with exponential backoff after a transport error. Drivers keep a
:class:`StreamStats` (frames, bad frames, skipped bytes, counter gaps, rate).
"""

from __future__ import annotations

import abc
import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol


class Clock(Protocol):
    """Source of host time in integer nanoseconds."""

    def now_ns(self) -> int: ...

    def sleep_until(self, t_ns: int) -> None: ...


class RealClock:
    """Wall time from a monotonic base: ``wall0 + (monotonic - mono0)``; never jumps back."""

    speed = 1.0
    epoch = 0

    def __init__(self) -> None:
        self._mono0 = time.monotonic_ns()
        self._wall0 = time.time_ns()

    def now_ns(self) -> int:
        return self._wall0 + (time.monotonic_ns() - self._mono0)

    def monotonic_to_wall(self, mono_ns: int) -> int:
        """Map a ``time.monotonic_ns()`` reading to this clock's wall time."""
        return self._wall0 + (mono_ns - self._mono0)

    def sleep_until(self, t_ns: int) -> None:
        delay = (t_ns - self.now_ns()) / 1e9
        if delay > 0:
            time.sleep(delay)


class ScaledClock:
    """Simulated wall time running ``speed`` times faster than real time, shared by the
    engine and every twin of a dry run (``exolab run --speed N``).

    ``now = t0 + speed * (monotonic - mono0) + skipped``. :meth:`skip` jumps over idle time
    (rests, countdowns at ``--speed max``): sleepers wake, and ``epoch`` increments so that
    deadline-driven twins restart their schedule at the new time instead of producing the
    skipped samples in a burst.
    """

    def __init__(self, speed: float = 1.0, *, start_ns: int | None = None,
                 monotonic0_ns: int | None = None) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed}")
        self.speed = float(speed)
        self._mono0 = time.monotonic_ns() if monotonic0_ns is None else int(monotonic0_ns)
        self._t0 = time.time_ns() if start_ns is None else int(start_ns)
        self._skipped = 0
        self.epoch = 0
        self._cond = threading.Condition()

    def now_ns(self) -> int:
        return self._t0 + int(self.speed * (time.monotonic_ns() - self._mono0)) + self._skipped

    def sleep_until(self, t_ns: int) -> None:
        with self._cond:
            while True:
                remaining = t_ns - self.now_ns()
                if remaining <= 0:
                    return
                epoch = self.epoch
                self._cond.wait(timeout=remaining / self.speed / 1e9)
                if self.epoch != epoch:
                    return

    def spec(self) -> dict[str, float | int]:
        """What another process needs to run the same clock (CLOCK_MONOTONIC is system-wide)."""
        return {"speed": self.speed, "start_ns": self._t0, "monotonic0_ns": self._mono0,
                "skipped_ns": self._skipped}

    @classmethod
    def from_spec(cls, spec: dict) -> ScaledClock:
        clock = cls(float(spec["speed"]), start_ns=int(spec["start_ns"]),
                    monotonic0_ns=int(spec["monotonic0_ns"]))
        clock._skipped = int(spec.get("skipped_ns", 0))
        return clock

    def skip(self, duration_ns: int) -> None:
        """Advance simulated time by ``duration_ns`` at once."""
        with self._cond:
            self._skipped += max(0, int(duration_ns))
            self.epoch += 1
            self._cond.notify_all()


DEFAULT_CLOCK = RealClock()


class DeviceError(RuntimeError):
    """A device failed (connect, configure, protocol); the message names the device."""


class MissingDependencyError(DeviceError):
    """An optional vendor dependency is not installed (raised at connect time, not import)."""


@dataclass(frozen=True)
class Sample:
    """One decoded sample of one stream, in SI units."""

    device: str
    stream: str
    log_time_ns: int
    publish_time_ns: int
    counter: int | None
    data: dict[str, Any]


SampleSink = Callable[[Sample], None]


@dataclass
class StreamStats:
    """Health of one stream: counts, counter gaps and a sliding-window rate estimate.

    ``gaps`` counts discontinuities of the device counter and ``missed`` the samples they
    skipped (``counter`` increments by ``counter_step`` per sample; it may wrap at
    ``counter_modulo``).
    """

    counter_step: int = 1
    counter_modulo: int | None = None
    frames: int = 0
    bad_frames: int = 0
    skipped_bytes: int = 0
    gaps: int = 0
    missed: int = 0
    reconnects: int = 0
    last_counter: int | None = None
    _times: deque = field(default_factory=lambda: deque(maxlen=2048), repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def record(self, t_ns: int, counter: int | None = None) -> None:
        """Count one good sample received at host time ``t_ns``."""
        with self._lock:
            self.frames += 1
            self._times.append(t_ns)
            if counter is None:
                return
            if self.last_counter is not None:
                delta = counter - self.last_counter
                if self.counter_modulo:
                    delta %= self.counter_modulo
                if delta != self.counter_step and delta > 0:
                    self.gaps += 1
                    self.missed += max(delta // self.counter_step - 1, 0)
            self.last_counter = counter

    def rate_hz(self, window_s: float = 2.0) -> float:
        """Samples per second over the last ``window_s`` seconds of receive times."""
        with self._lock:
            if len(self._times) < 2:
                return 0.0
            end = self._times[-1]
            start = end - int(window_s * 1e9)
            recent = [t for t in self._times if t >= start]
        if len(recent) < 2 or recent[-1] == recent[0]:
            return 0.0
        return (len(recent) - 1) * 1e9 / (recent[-1] - recent[0])

    def summary(self) -> dict[str, float | int]:
        return {
            "frames": self.frames,
            "bad_frames": self.bad_frames,
            "skipped_bytes": self.skipped_bytes,
            "gaps": self.gaps,
            "missed": self.missed,
            "reconnects": self.reconnects,
            "rate_hz": round(self.rate_hz(), 3),
        }


class Driver(abc.ABC):
    """Base of every device driver (transport + codec + state machine)."""

    #: device family, e.g. "forceplate"
    family: str = "device"

    def __init__(self, name: str, *, clock: Clock | None = None) -> None:
        self.name = name
        self.clock: Clock = clock or DEFAULT_CLOCK
        self.stats = StreamStats()
        self._sink: SampleSink | None = None
        self._running = threading.Event()

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the transport; raise :class:`DeviceError` naming the device on failure."""

    def configure(self) -> None:  # noqa: B027 - optional hook
        """Put the device in its configured state (rate, masks, ...)."""

    @abc.abstractmethod
    def start(self, sink: SampleSink) -> None:
        """Begin streaming decoded samples into ``sink`` (from a background thread)."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop streaming (idempotent)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the transport (idempotent)."""

    @property
    def streaming(self) -> bool:
        return self._running.is_set()

    def emit(self, stream: str, data: dict[str, Any], *, counter: int | None = None,
             device_time_ns: int | None = None, log_time_ns: int | None = None) -> Sample:
        """Stamp, count and deliver one sample to the sink."""
        t = self.clock.now_ns() if log_time_ns is None else log_time_ns
        sample = Sample(self.name, stream, t, device_time_ns if device_time_ns else t, counter,
                        data)
        self.stats.record(t, counter)
        if self._sink is not None:
            self._sink(sample)
        return sample

    def __enter__(self) -> Driver:
        self.connect()
        self.configure()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
        self.close()


def backoff_delays(initial_s: float = 0.1, maximum_s: float = 5.0,
                   factor: float = 2.0) -> Iterator[float]:
    """Exponential backoff ``initial, initial*factor, ...`` capped at ``maximum_s``."""
    delay = initial_s
    while True:
        yield delay
        delay = min(delay * factor, maximum_s)


def run_with_reconnect(driver: Driver, sink: SampleSink, *, attempts: int = 5,
                       initial_s: float = 0.1, maximum_s: float = 5.0,
                       sleep: Callable[[float], None] = time.sleep) -> None:
    """Connect, configure and start ``driver``, retrying with backoff on :class:`DeviceError`.

    Raises the last error after ``attempts`` failures.
    """
    delays = backoff_delays(initial_s, maximum_s)
    last: Exception | None = None
    for attempt in range(attempts):
        try:
            driver.connect()
            driver.configure()
            driver.start(sink)
            if attempt:
                driver.stats.reconnects += 1
            return
        except (DeviceError, OSError) as exc:
            last = exc
            with contextlib.suppress(DeviceError, OSError):
                driver.close()
            sleep(next(delays))
    raise DeviceError(f"{driver.name}: gave up after {attempts} attempts: {last}") from last


@dataclass
class FaultPlan:
    """Fault injection for twins; every probability is per frame, times are in seconds.

    ``dropout_prob``: the frame is not sent. ``corrupt_prob``: one byte of the frame is flipped
    (a codec must count it as bad and resynchronise). ``jitter_s``: uniform extra send delay in
    ``[0, jitter_s]``. ``disconnect_after_s``: the twin drops the connection once after this
    long (``reconnect_after_s`` later it accepts again). ``stuck_after_s``: values freeze
    (the last frame repeats with a fresh counter). ``seed`` makes the draws reproducible.
    """

    dropout_prob: float = 0.0
    corrupt_prob: float = 0.0
    jitter_s: float = 0.0
    disconnect_after_s: float | None = None
    reconnect_after_s: float = 0.5
    stuck_after_s: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("dropout_prob", "corrupt_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {value}")
        if self.jitter_s < 0:
            raise ValueError("jitter_s must be non-negative")


class Twin(abc.ABC):
    """A simulated device speaking the real wire protocol (the device's side of it)."""

    family: str = "device"

    def __init__(self, name: str, *, clock: Clock | None = None,
                 faults: FaultPlan | None = None) -> None:
        self.name = name
        self.clock: Clock = clock or DEFAULT_CLOCK
        self.faults = faults or FaultPlan()

    @property
    @abc.abstractmethod
    def address(self) -> str:
        """Where a driver connects: a serial URL (pty path or ``socket://``), a CAN channel..."""

    @abc.abstractmethod
    def start(self) -> None:
        """Start serving (background thread); returns once ``address`` is usable."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop serving and release every resource (idempotent)."""

    def __enter__(self) -> Twin:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
