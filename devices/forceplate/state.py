"""The plate's connection state, driven by Bertec-style status events and by data.

::

    DISCONNECTED --connect--> CONNECTING --HELLO--> (status events)
      LOOKING_FOR_DEVICES (-45) -> INITIALIZING (-46) -> READY (-50) -> STREAMING (-551)
    NO_DEVICES (-5), NO_DATA (-11, or host-side silence), FAULTED (-12, latched),
    any transport error -> DISCONNECTED

A data frame moves every state except FAULTED to STREAMING. FAULTED stays until the device
reports INITIALIZING, READY or STREAM_SUCCESSFUL again (the SDK's advice is a power cycle) or
the link is re-established. Autozero (-51 working, -52 zero found) is tracked separately in
:attr:`PlateStateMachine.autozero` because the stream keeps running through it.
"""

from __future__ import annotations

import enum
import threading
from collections import deque
from dataclasses import dataclass

from scenes_spec.forceplate_wire import Status, status_name

__all__ = ["PlateState", "PlateStateMachine", "StateChange"]


class PlateState(enum.Enum):
    DISCONNECTED = "disconnected"
    CONNECTING = "connecting"
    LOOKING_FOR_DEVICES = "looking_for_devices"
    INITIALIZING = "initializing"
    READY = "ready"
    STREAMING = "streaming"
    NO_DEVICES = "no_devices"
    NO_DATA = "no_data"
    FAULTED = "faulted"


_BY_STATUS = {
    Status.LOOKING_FOR_DEVICES: PlateState.LOOKING_FOR_DEVICES,
    Status.INITIALIZING_DEVICES: PlateState.INITIALIZING,
    Status.DEVICES_READY: PlateState.READY,
    Status.STREAM_SUCCESSFUL: PlateState.STREAMING,
    Status.NO_DEVICES_FOUND: PlateState.NO_DEVICES,
    Status.NO_DATA_RECEIVED: PlateState.NO_DATA,
    Status.DEVICE_HAS_FAULTED: PlateState.FAULTED,
}
_CLEARS_FAULT = {Status.INITIALIZING_DEVICES, Status.DEVICES_READY, Status.STREAM_SUCCESSFUL}


@dataclass(frozen=True)
class StateChange:
    """One entry of the state history (``code`` is None for non-status causes)."""

    time_ns: int
    old: PlateState
    new: PlateState
    code: int | None
    reason: str


class PlateStateMachine:
    """Thread-safe state holder; every transition is kept in :attr:`history` (bounded)."""

    def __init__(self, history: int = 1000) -> None:
        self._lock = threading.Lock()
        self._state = PlateState.DISCONNECTED
        self.autozero: str | None = None
        self.history: deque[StateChange] = deque(maxlen=history)
        self.statuses: deque[tuple[int, int]] = deque(maxlen=history)
        self._changed = threading.Condition(self._lock)

    @property
    def state(self) -> PlateState:
        return self._state

    def _set(self, new: PlateState, time_ns: int, code: int | None,
             reason: str) -> StateChange | None:
        old = self._state
        if new is old:
            return None
        self._state = new
        change = StateChange(time_ns, old, new, code, reason)
        self.history.append(change)
        self._changed.notify_all()
        return change

    def on_status(self, code: int, time_ns: int) -> StateChange | None:
        """Apply a status event; return the change, if any."""
        with self._lock:
            self.statuses.append((time_ns, code))
            if code == Status.AUTOZERO_WORKING:
                self.autozero = "working"
            elif code == Status.AUTOZERO_ZEROFOUND:
                self.autozero = "zero_found"
            new = _BY_STATUS.get(code)
            if new is None:
                self._changed.notify_all()
                return None
            if self._state is PlateState.FAULTED and code not in _CLEARS_FAULT \
                    and new is not PlateState.FAULTED:
                return None
            return self._set(new, time_ns, code, status_name(code))

    def on_data(self, time_ns: int) -> StateChange | None:
        """A data frame arrived (cheap when already streaming)."""
        if self._state is PlateState.STREAMING or self._state is PlateState.FAULTED:
            return None
        with self._lock:
            if self._state in (PlateState.STREAMING, PlateState.FAULTED):
                return None
            return self._set(PlateState.STREAMING, time_ns, None, "data")

    def on_event(self, new: PlateState, time_ns: int, reason: str) -> StateChange | None:
        """A host-side event (connecting, disconnected, host-detected silence)."""
        with self._lock:
            if new is PlateState.NO_DATA and self._state is PlateState.FAULTED:
                return None
            if new in (PlateState.CONNECTING, PlateState.DISCONNECTED):
                self.autozero = None
            return self._set(new, time_ns, None, reason)

    def wait_for(self, states: set[PlateState] | PlateState, timeout_s: float) -> bool:
        """Block until the state is one of ``states``; False on timeout."""
        wanted = {states} if isinstance(states, PlateState) else set(states)
        with self._changed:
            return self._changed.wait_for(lambda: self._state in wanted, timeout_s)

    def seen_statuses(self) -> list[int]:
        """Status codes received so far, in order."""
        with self._lock:
            return [code for _, code in self.statuses]
