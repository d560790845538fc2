"""Device services: a driver behind the bus (samples out, commands in, presence).

A :class:`DeviceService` starts a driver with a :class:`SampleBatcher` as its sink and
declares the device's liveliness token. The batcher publishes each stream's samples
together, every ``BATCH_INTERVAL_S`` of real time (5 ms): one bus message per stream and
interval, each sample keeping its own times and counter (the recorder writes them as
individual MCAP messages, D28). A driver thread only appends to a list, so its receive path
(the exoskeleton's acknowledgements above all) never waits on the bus. Every service on
one bus shares one batcher (one flusher thread: each thread wake costs the process the
GIL hand-over, ~0.1 ms on a loaded two-core machine).

:class:`ExoService` also serves the exoskeleton's commands as queryables
(``exolab/<rig>/exo/cmd/<command>``): ``apply`` (mode, gains and torque limit of a trial,
acknowledged with the controller's applied state) and ``zero`` (zero torque; always
answered). The engine reaches the device only through these.
"""

from __future__ import annotations

import contextlib
import threading
from typing import Any

from devices.core import DeviceError, Driver, Sample

from .bus import Bus
from .jsonio import plain as _plain

BATCH_INTERVAL_S = 0.005
"""Real time between two publications of a stream's buffered samples, s."""


class SampleBatcher:
    """A driver sink that publishes each stream's samples in batches (module docstring).

    Calling it (from any driver thread) only appends the sample; a flusher thread publishes
    what has accumulated every ``interval_s`` of real time, per stream in arrival order,
    with :meth:`runtime.bus.Bus.publish_samples`. :meth:`close` publishes the rest.

    Parameters
    ----------
    bus : Bus
        Where the samples go.
    interval_s : float
        Flush period, s of real time (the most a sample waits before it is published).
    name : str
        Thread name suffix.
    """

    def __init__(self, bus: Bus, *, interval_s: float = BATCH_INTERVAL_S,
                 name: str = "device") -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s must be positive, got {interval_s}")
        self.bus = bus
        self.interval_s = float(interval_s)
        self.published = 0
        self.failed = 0
        self._pending: dict[tuple[str, str], list[Sample]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"batch-{name}", daemon=True)
        self._thread.start()

    def __call__(self, sample: Sample) -> None:
        key = (sample.device, sample.stream)
        with self._lock:
            buffer = self._pending.get(key)
            if buffer is None:
                self._pending[key] = [sample]
            else:
                buffer.append(sample)

    def flush(self) -> None:
        """Publish every buffered sample now (one message per stream)."""
        with self._lock:
            if not self._pending:
                return
            pending, self._pending = self._pending, {}
        for samples in pending.values():
            try:
                self.bus.publish_samples(samples)
                self.published += len(samples)
            except Exception:
                self.failed += len(samples)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.flush()

    @property
    def closed(self) -> bool:
        return self._stop.is_set()

    def close(self) -> None:
        """Stop the flusher and publish what is left (idempotent)."""
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self.flush()


_SHARED: dict[int, tuple[SampleBatcher, int]] = {}
_SHARED_LOCK = threading.Lock()


def _acquire_batcher(bus: Bus) -> SampleBatcher:
    """The batcher shared by every service on ``bus`` (made on first use)."""
    with _SHARED_LOCK:
        batcher, users = _SHARED.get(id(bus), (None, 0))
        if batcher is None or batcher.closed:
            batcher, users = SampleBatcher(bus, name="samples"), 0
        _SHARED[id(bus)] = (batcher, users + 1)
        return batcher


def _release_batcher(bus: Bus, batcher: SampleBatcher) -> None:
    """Flush; close the shared batcher when its last service lets go of it."""
    with _SHARED_LOCK:
        current, users = _SHARED.get(id(bus), (None, 0))
        last = current is batcher and users <= 1
        if current is batcher:
            if last:
                del _SHARED[id(bus)]
            else:
                _SHARED[id(bus)] = (batcher, users - 1)
    if last:
        batcher.close()
    else:
        batcher.flush()


class DeviceService:
    """Run ``driver`` and publish its samples on ``bus`` (batched per stream)."""

    def __init__(self, name: str, driver: Driver, bus: Bus) -> None:
        self.name = name
        self.driver = driver
        self.bus = bus
        self._batcher: SampleBatcher | None = None

    @property
    def batcher(self) -> SampleBatcher | None:
        """The sink the driver delivers to (shared by the services of the bus)."""
        return self._batcher

    def start(self) -> None:
        self.driver.connect()
        self.driver.configure()
        if self._batcher is None:
            self._batcher = _acquire_batcher(self.bus)
        self.driver.start(self._batcher)
        self.bus.announce(self.name)

    def stop(self) -> None:
        with contextlib.suppress(DeviceError, OSError):
            self.driver.stop()
        with contextlib.suppress(DeviceError, OSError):
            self.driver.close()
        batcher, self._batcher = self._batcher, None
        if batcher is not None:
            _release_batcher(self.bus, batcher)


class ExoService(DeviceService):
    """The exoskeleton's service: telemetry out, ``apply`` / ``zero`` commands in."""

    def start(self) -> None:
        super().start()
        self.bus.serve(self.name, "apply", self._apply)
        self.bus.serve(self.name, "zero", self._zero)
        self.bus.serve(self.name, "clear", self._clear)

    def zero_now(self) -> dict[str, Any]:
        """Zero torque through the driver (never raises)."""
        state = self.driver.zero_torque()  # type: ignore[attr-defined]
        return {"ok": True, "applied": _plain(state)}

    def _zero(self, request: Any) -> dict[str, Any]:
        return self.zero_now()

    def _clear(self, request: Any) -> dict[str, Any]:
        """Clear a latched fault (refused by the controller while its cause lasts)."""
        try:
            state = self.driver.clear_faults()  # type: ignore[attr-defined]
        except (DeviceError, ValueError) as exc:
            return {"ok": False, "error": str(exc)}
        return {"ok": True, "applied": _plain(state)}

    def _apply(self, request: Any) -> dict[str, Any]:
        """``{mode, torque_limit_nm, gains: {k_r|k_p,k_d,gamma}}`` -> acknowledged state."""
        drv = self.driver
        mode = str(request.get("mode", "off"))
        try:
            drv.zero_torque()  # type: ignore[attr-defined]
            if mode == "off":
                return {"ok": True, "applied": _plain(drv.zero_torque())}  # type: ignore[attr-defined]
            state = drv.clear_faults() if _faulted(drv) else None  # type: ignore[attr-defined]
            drv.set_torque_limit(float(request.get("torque_limit_nm", 35.0)))  # type: ignore[attr-defined]
            gains = {k: float(v) for k, v in (request.get("gains") or {}).items()}
            if gains:
                drv.set_gains(**gains)  # type: ignore[attr-defined]
            drv.enable()  # type: ignore[attr-defined]
            state = drv.set_mode(mode)  # type: ignore[attr-defined]
            return {"ok": True, "applied": _plain(state)}
        except (DeviceError, ValueError) as exc:
            with contextlib.suppress(Exception):
                drv.zero_torque()  # type: ignore[attr-defined]
            return {"ok": False, "error": str(exc)}


def _faulted(driver: Any) -> bool:
    status = getattr(driver, "last_status", None)
    state = getattr(status, "state", None)
    return getattr(state, "name", "") == "FAULT"
