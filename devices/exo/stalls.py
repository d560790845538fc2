"""Stalls of a dry run's process, in clock time, shared by the exoskeleton driver and twin.

A :class:`~devices.core.ScaledClock` runs on while the process that simulates the host and
the controller is stalled (a virtual machine's pause, a thread waiting for the GIL; 5-60 ms
of real time happen on a loaded two-core machine). At ``--speed N`` a stall of ``s`` real
seconds is ``N s`` of clock time in which no thread ran: at 8x a 10 ms stall is 80 ms
without a heartbeat, beyond the controller's 60 ms watchdog, and 25 ms is the host's 200 ms
controller-silence timeout. Those would be false trips: nothing in the simulated system
failed, the simulator did.

Each loop that runs on a schedule (the host's heartbeat loop, the controller twin's control
loop) records in the :class:`StallLog` of its clock every wake that comes more than
``stall_s`` of real time late (:class:`StallDetector`): the stall and the catching up after
it, at most :data:`MAX_EPISODE_S` of real time until the loop is on time again, so a loop
that cannot keep up at all still trips its peers' timeouts. The safety timeouts measured on
that clock leave the recorded intervals out (:meth:`StallLog.excluded`). A loop that stops
(a dead host, a withheld or paused heartbeat) records nothing, so its silence still trips
after the full timeout of clock time. Both sides share one log when they share the clock
object (one process); on a :class:`~devices.core.RealClock` at speed 1 nothing is recorded.
"""

from __future__ import annotations

import threading
import weakref
from collections import deque
from typing import Any

__all__ = ["DEFAULT_STALL_S", "MAX_EPISODE_S", "StallDetector", "StallLog", "stall_log"]

DEFAULT_STALL_S = 0.004
"""A wake later than this much real time is a stall of the process, s."""
MAX_EPISODE_S = 0.25
"""Most real time recorded as stalled before the loop is on time again, s."""

_MAX_INTERVALS = 256


class StallLog:
    """Clock-time intervals ``[start, end)`` (ns) in which the process was stalled."""

    def __init__(self) -> None:
        self._intervals: deque[tuple[int, int]] = deque(maxlen=_MAX_INTERVALS)
        self._lock = threading.Lock()
        self.count = 0
        self.total_ns = 0

    def add(self, start_ns: int, end_ns: int) -> None:
        """Record a stall from ``start_ns`` to ``end_ns`` (clock time)."""
        if end_ns <= start_ns:
            return
        with self._lock:
            self._intervals.append((int(start_ns), int(end_ns)))
            self.count += 1
            self.total_ns += int(end_ns - start_ns)

    def excluded(self, since_ns: int, until_ns: int) -> int:
        """Stalled clock time within ``[since_ns, until_ns]`` (overlaps counted once), ns."""
        intervals = self._intervals
        if not intervals or until_ns <= since_ns:
            return 0
        with self._lock:
            spans = sorted((max(a, since_ns), min(b, until_ns)) for a, b in intervals
                           if b > since_ns and a < until_ns)
        total = 0
        end = since_ns
        for a, b in spans:
            a = max(a, end)
            if b > a:
                total += b - a
                end = b
        return total


class StallDetector:
    """Decides which late wakes of one loop are stalls, and records them.

    Parameters
    ----------
    log : StallLog
        Where the stalls go.
    speed : float
        The clock's speed (clock time per real time).
    stall_s : float
        Real lateness from which a wake is a stall, s.
    max_episode_s : float
        Most real time recorded before an on-time wake, s.
    """

    def __init__(self, log: StallLog, speed: float, stall_s: float = DEFAULT_STALL_S,
                 max_episode_s: float = MAX_EPISODE_S) -> None:
        self.log = log
        self._threshold_ns = stall_s * speed * 1e9
        self._episode_ns = max_episode_s * speed * 1e9
        self._left_ns = self._episode_ns
        self.count = 0

    def wake(self, due_ns: int, now_ns: int) -> bool:
        """A wake at ``now_ns`` that was due at ``due_ns`` (clock time); True if a stall."""
        late = now_ns - due_ns
        if late <= self._threshold_ns:
            self._left_ns = self._episode_ns
            return False
        if self._left_ns <= 0:
            return False
        self._left_ns -= late
        self.count += 1
        self.log.add(due_ns, now_ns)
        return True


_LOGS: weakref.WeakKeyDictionary[Any, StallLog] = weakref.WeakKeyDictionary()
_LOGS_LOCK = threading.Lock()


def stall_log(clock: Any) -> StallLog:
    """The :class:`StallLog` of ``clock`` (one per clock object; a private one when the
    clock cannot be weakly referenced)."""
    with _LOGS_LOCK:
        try:
            log = _LOGS.get(clock)
            if log is None:
                log = _LOGS[clock] = StallLog()
        except TypeError:  # not weakly referenceable
            log = StallLog()
    return log
