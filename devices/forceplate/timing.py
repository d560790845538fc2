"""Map device timestamps to host time: minimum-delay envelope with a linear drift fit.

Each frame gives ``d = t_host_receive - t_device``: the clock offset plus a transport delay
that is never negative and is smallest for the least-delayed frames. Per block of device time
(``block_s``, default 1 s) the map keeps the minimum ``d`` and fits a straight line through
the last ``blocks`` minima (offset and drift, so a device clock running ``k`` ppm fast is
followed). Until two blocks exist it uses the running minimum. Mapped times never lie after
the receive time. A jump of the residual beyond ``reset_s`` (device restarted, clock reset)
restarts the estimate.

    t_publish = t_device + a + b (t_device - t_ref)      (<= t_host_receive)
"""

from __future__ import annotations

from collections import deque

import numpy as np

__all__ = ["DeviceClockMap"]


class DeviceClockMap:
    """Device ns -> host ns (see the module docstring). Not thread-safe; one per stream."""

    def __init__(self, block_s: float = 1.0, blocks: int = 8, reset_s: float = 2.0) -> None:
        if block_s <= 0 or blocks < 2 or reset_s <= 0:
            raise ValueError("block_s and reset_s must be > 0 and blocks >= 2")
        self.block_ns = int(block_s * 1e9)
        self.reset_ns = int(reset_s * 1e9)
        self._minima: deque[tuple[int, int]] = deque(maxlen=blocks)
        self.resets = 0
        self._clear()

    def _clear(self) -> None:
        self._minima.clear()
        self._block_end: int | None = None
        self._block_min: tuple[int, int] | None = None
        self._running_min: int | None = None
        self._fit: tuple[int, float, float] | None = None  # (t_ref, a, b)

    @property
    def drift_ppm(self) -> float:
        """Estimated device clock rate error relative to the host, ppm (0 before a fit)."""
        if self._fit is None:
            return 0.0
        return -self._fit[2] * 1e6

    def offset_ns(self, device_ns: int) -> float:
        """Current offset estimate ``t_host - t_device`` at ``device_ns``."""
        if self._fit is not None:
            t_ref, a, b = self._fit
            return a + b * (device_ns - t_ref)
        return float(self._running_min if self._running_min is not None else 0)

    def update(self, device_ns: int, host_ns: int) -> int:
        """Feed one (device, receive) pair; return the mapped host time of ``device_ns``."""
        d = host_ns - device_ns
        running = self._running_min
        if running is not None:
            fit = self._fit
            offset = (fit[1] + fit[2] * (device_ns - fit[0]) if fit is not None
                      else float(running))
            if abs(d - offset) > self.reset_ns:
                self.resets += 1
                self._clear()
                running = None
        changed = running is None or d < running
        if changed:
            self._running_min = d
        if self._block_end is None:
            self._block_end = device_ns + self.block_ns
        block_min = self._block_min
        if block_min is None or d < block_min[1]:
            self._block_min = (device_ns, d)
        if device_ns >= self._block_end:
            self._minima.append(self._block_min)
            self._block_min = None
            self._block_end = device_ns + self.block_ns
            if len(self._minima) >= 2:
                self._refit()
                changed = True
        if changed or self._fit is None:
            offset = self.offset_ns(device_ns)
        mapped = int(device_ns + offset)
        return mapped if mapped <= host_ns else host_ns

    def _refit(self) -> None:
        t = np.array([m[0] for m in self._minima], dtype=np.int64)
        d = np.array([m[1] for m in self._minima], dtype=np.int64)
        t_ref, d_ref = int(t[-1]), int(d[-1])
        x = (t - t_ref).astype(float)
        y = (d - d_ref).astype(float)
        b, a = np.polyfit(x, y, 1)
        # the line through minima may still sit above the lowest point: lower it onto it
        a = min(a, float(np.min(y - b * x)))
        self._fit = (t_ref, d_ref + a, float(b))
