"""Streaming anti-alias FIR decimation (1000 Hz -> 100 Hz for the recorder).

A linear-phase low-pass FIR (``scipy.signal.firwin``, Hamming window) is evaluated once per
output sample on the last ``numtaps`` inputs, i.e. polyphase decimation by the integer factor
``q = rate_in / rate_out``::

    y[m] = sum_k h[k] x[m q - k]

Defaults: cutoff ``0.4 rate_out`` (40 Hz at 100 Hz out), ``numtaps = 16 q + 1`` (161 at
1000 Hz: about -50 dB from 50 Hz on). The group delay ``(numtaps - 1) / 2`` samples is
compensated: each output carries the counter and time of the input sample at the centre of
the window, and outputs sit on device counters divisible by ``q`` (deterministic alignment).
Gaps of up to ``max_fill`` frames are bridged by holding the last value; longer gaps, or a
counter going backwards, restart the filter (the first output then comes ``numtaps`` frames
later). This beats the SDK's own resampling, which adds delay and disables SYNC/AUX.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import signal

__all__ = ["FirDecimator"]

_MOD = 1 << 32


class FirDecimator:
    """Anti-alias FIR and integer downsampling of a multi-channel stream.

    Parameters
    ----------
    rate_in_hz, rate_out_hz : float
        Input and output rates; their ratio must be an integer.
    numtaps : int, optional
        Odd filter length (default ``16 q + 1``).
    cutoff_hz : float, optional
        -6 dB frequency (default ``0.4 rate_out_hz``).
    channels : int
        Values per sample.
    max_fill : int, optional
        Longest counter gap bridged by holding the last value (default ``numtaps``).
    """

    def __init__(self, rate_in_hz: float, rate_out_hz: float = 100.0, *,
                 numtaps: int | None = None, cutoff_hz: float | None = None,
                 channels: int = 6, max_fill: int | None = None) -> None:
        ratio = rate_in_hz / rate_out_hz
        q = int(round(ratio))
        if q < 1 or abs(ratio - q) > 1e-9:
            raise ValueError(f"input rate {rate_in_hz:g} Hz is not an integer multiple of "
                             f"the output rate {rate_out_hz:g} Hz")
        self.q = q
        self.rate_in_hz = float(rate_in_hz)
        self.rate_out_hz = float(rate_out_hz)
        if q == 1:
            taps = np.ones(1)
        else:
            n = numtaps if numtaps is not None else 16 * q + 1
            if n < 3 or n % 2 == 0:
                raise ValueError(f"numtaps must be odd and >= 3, got {n}")
            cutoff = cutoff_hz if cutoff_hz is not None else 0.4 * rate_out_hz
            if not 0 < cutoff < rate_in_hz / 2:
                raise ValueError(f"cutoff {cutoff:g} Hz outside (0, {rate_in_hz / 2:g})")
            taps = signal.firwin(n, cutoff, fs=rate_in_hz)
        self.taps = taps
        self._h = taps[::-1].copy()
        self.numtaps = n = taps.size
        self.delay_samples = (n - 1) // 2
        self.channels = channels
        self.max_fill = n if max_fill is None else int(max_fill)
        self._x = np.zeros((2 * n, channels))
        self._t = [0] * (2 * n)  # times and counters: plain lists (cheap to update)
        self._c = [0] * (2 * n)
        self.resets = 0
        self.filled_frames = 0
        self._reset()

    def _reset(self) -> None:
        self._i = 0
        self._count = 0
        self._last: tuple[int, int, tuple[float, ...]] | None = None

    def reset(self) -> None:
        """Forget the history (after a reconnect)."""
        self.resets += 1
        self._reset()

    def _write(self, counter: int, t_ns: int, values: tuple[float, ...] | np.ndarray,
               out: list[tuple[int, int, np.ndarray]]) -> None:
        n = self.numtaps
        i = self._i
        self._x[i] = values
        self._x[i + n] = values
        self._t[i] = self._t[i + n] = t_ns
        self._c[i] = self._c[i + n] = counter
        i += 1
        self._i = i if i < n else 0
        self._count += 1
        if self._count < n:
            return
        start = self._i
        centre = start + self.delay_samples
        c_centre = int(self._c[centre])
        if c_centre % self.q == 0:
            y = self._h @ self._x[start : start + n]
            out.append((c_centre, int(self._t[centre]), y))

    def push(self, counter: int, t_ns: int,
             values: tuple[float, ...] | np.ndarray) -> list[tuple[int, int, np.ndarray]]:
        """Add one input sample; return the outputs it completes as (counter, t_ns, values).

        Parameters
        ----------
        counter : int
            Device frame counter (u32, wraps).
        t_ns : int
            Time of the sample (device time mapped to host), ns.
        values : sequence of float
            ``channels`` values.
        """
        out: list[tuple[int, int, np.ndarray]] = []
        last = self._last
        if last is not None:
            delta = (counter - last[0]) % _MOD
            if delta == 0 or delta > self.max_fill:
                self.reset()
            elif delta > 1:
                c0, t0, v0 = last
                step = (t_ns - t0) / delta
                for k in range(1, delta):
                    self._write((c0 + k) % _MOD, int(t0 + k * step), v0, out)
                self.filled_frames += delta - 1
        self._write(counter, t_ns, values, out)
        self._last = (counter, t_ns, tuple(values))
        return out

    def _write_many(self, counters: list[int], times: list[int], values: np.ndarray) -> None:
        """Store consecutive samples in the ring (both halves), no outputs."""
        n = self.numtaps
        done, total = 0, len(counters)
        while done < total:
            i = self._i
            take = min(total - done, n - i)
            rows = slice(done, done + take)
            self._x[i : i + take] = self._x[i + n : i + n + take] = values[rows]
            self._t[i : i + take] = self._t[i + n : i + n + take] = times[rows]
            self._c[i : i + take] = self._c[i + n : i + n + take] = counters[rows]
            i += take
            self._i = i if i < n else 0
            done += take
        self._count += total

    def push_block(self, counters: Sequence[int], times_ns: Sequence[int],
                   values: np.ndarray) -> list[tuple[int, int, int, np.ndarray]]:
        """Add many samples; the same outputs as :meth:`push` sample by sample.

        Returns
        -------
        list of (index, counter, t_ns, values)
            ``index`` is the position in the block of the sample that completed the output.
        """
        m = len(counters)
        values = np.asarray(values, dtype=float).reshape(m, self.channels)
        last = self._last
        consecutive = m > 0 and (last is None or (counters[0] - last[0]) % _MOD == 1)
        if consecutive and m > 1:
            c0 = counters[0]
            if c0 + m <= _MOD:
                consecutive = list(counters) == list(range(c0, c0 + m))
            else:  # wraps inside the block
                steps = np.diff(np.asarray(counters, dtype=np.int64)) % _MOD
                consecutive = bool(np.all(steps == 1))
        if not consecutive:  # gaps, repeats or restarts: the sample-by-sample path
            out = []
            for i in range(m):
                out.extend((i, *item) for item in self.push(counters[i], times_ns[i],
                                                            values[i].tolist()))
            return out
        n, q, delay = self.numtaps, self.q, self.delay_samples
        first = n - self._count - 1  # the first sample whose window is full
        triggers = [j for j in range(max(first, 0), m)
                    if (counters[j] - delay) % _MOD % q == 0]
        c_arr = [int(c) for c in counters]
        t_arr = [int(t) for t in times_ns]
        results: list[tuple[int, int, int, np.ndarray]] = []
        pos = 0
        for j in triggers:
            self._write_many(c_arr[pos : j + 1], t_arr[pos : j + 1], values[pos : j + 1])
            pos = j + 1
            start = self._i
            centre = start + delay
            y = self._h @ self._x[start : start + n]
            results.append((j, int(self._c[centre]), int(self._t[centre]), y))
        if pos < m:
            self._write_many(c_arr[pos:], t_arr[pos:], values[pos:])
        self._last = (int(counters[-1]), int(times_ns[-1]), tuple(values[-1].tolist()))
        return results
