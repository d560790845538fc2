"""PulseSensor driver: PulseSensor Playground lines over a serial port, beats on the host.

Lines are parsed with :class:`~devices.heart.pulsesensor.PulseLineParser` (visualizer
``S``/``B``/``Q`` lines or the plotter CSV, recognised line by line). Streams:

``ppg`` (main stream, counted in ``stats``)
    One sample per reported raw value: ``signal_counts`` (ADC counts) and ``sample_index``
    (also ``Sample.counter``). The wire has no device counter or clock, so the index
    counts received samples and the device time is ``index / sample_rate_hz``; a lost or
    corrupted line therefore shifts later device times by one sample period.
    ``publish_time_ns`` maps that device time to host time
    (:class:`~devices.serial_util.DeviceTimeMapper`, reset after a reconnect and a clock
    skip), giving evenly spaced stamps; ``log_time_ns`` is the receive time of the read that
    brought the line (lines read together share it). Plotter
    rows also carry the device's ``bpm_device`` and ``ibi_device_s``.
``device_beat``
    The microcontroller's own detector: ``bpm_device`` (beats/min) and ``ibi_device_s``
    (s), on every ``B``/``Q`` pair (visualizer format) or whenever a plotter row's
    BPM/IBI changes. BPM 0 with IBI 0.6 s is the device's 2.5 s no-beat timeout.
``beat``
    Beats recomputed on the host by :func:`devices.heart.beats.detect_beats` over the last
    ``window_s`` (10 s) of samples, every ``analysis_interval_s`` (1 s) of samples. A beat
    is reported once it lies at least ``edge_guard_s`` (0.5 s) before the newest sample
    (so the detector has seen its whole upstroke), and only once: beats within
    ``dedup_s`` of an already reported beat are duplicates from an overlapping window.
    Payload: ``beat_time_ns`` (host time of the steepest systolic upstroke, also
    ``publish_time_ns``), ``ibi_s`` and ``bpm`` (from the previous beat; None after a gap
    longer than ``max_ibi_s`` or a reconnect), ``bpm_mean`` (60 / mean of the last up to
    10 IBIs), ``latency_s`` (report time minus beat time).

Latency of ``beat``: between ``edge_guard_s`` and ``edge_guard_s + analysis_interval_s``
(0.5-1.5 s with the defaults) after the beat, plus the serial transport delay. Analysis is
scheduled by sample count, not wall time, so a faster-than-real-time twin gives the same
beats.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from devices.core import Clock
from devices.heart.beats import detect_beats
from devices.heart.pulsesensor import (
    PulseBpm,
    PulseIbi,
    PulseLineParser,
    PulsePlotterRow,
    PulseSignal,
)
from devices.serial_util import DeviceTimeMapper, SerialStreamDriver

__all__ = ["BEAT_STREAM", "DEVICE_BEAT_STREAM", "PPG_STREAM", "HeartRateDriver"]

PPG_STREAM = "ppg"
DEVICE_BEAT_STREAM = "device_beat"
BEAT_STREAM = "beat"
_MEAN_IBIS = 10  # IBIs in bpm_mean, as the Playground averages


class HeartRateDriver(SerialStreamDriver):
    """PulseSensor over serial with host-side beat detection (see the module docstring).

    Parameters
    ----------
    name : str
        Device name.
    url : str
        pyserial URL (``/dev/ttyACM0``, a pty path, ``socket://127.0.0.1:PORT``...).
    clock : Clock or None
        Host clock for stamps.
    baudrate : int
        Line rate, baud (115200 for the Playground sketches).
    sample_rate_hz : float
        Rate of the reported samples, Hz (500 when every sample is printed; 50 for the
        Playground examples, which print every 10th).
    window_s : float
        Length of the analysis window, s.
    analysis_interval_s : float
        Analysis period, s of samples.
    edge_guard_s : float
        Beats closer than this to the newest sample wait for the next analysis, s.
    min_window_s : float
        No analysis before this much signal has arrived, s.
    dedup_s : float
        Beats closer than this to a reported beat are duplicates, s.
    max_ibi_s : float
        Longer intervals are gaps: no IBI is reported across them, s.
    multi_sensor : bool
        Parse the multi-sensor letters (only sensor 0 is used).
    **link : Any
        ``reconnect``, ``watchdog_s``, ``backoff_initial_s``, ``backoff_max_s``,
        ``exclusive``, ``settle_s`` (see :class:`~devices.serial_util.SerialStreamDriver`).
    """

    family = "heart"

    def __init__(self, name: str, url: str, *, clock: Clock | None = None,
                 baudrate: int = 115200, sample_rate_hz: float = 500.0, window_s: float = 10.0,
                 analysis_interval_s: float = 1.0, edge_guard_s: float = 0.5,
                 min_window_s: float = 4.0, dedup_s: float = 0.25, max_ibi_s: float = 2.5,
                 multi_sensor: bool = False, **link: Any) -> None:
        super().__init__(name, url, clock=clock, baudrate=baudrate, **link)
        if sample_rate_hz <= 0 or window_s <= 0 or analysis_interval_s <= 0:
            raise ValueError("sample_rate_hz, window_s and analysis_interval_s must be positive")
        self.fs = float(sample_rate_hz)
        self.window_s = window_s
        self.edge_guard_s = edge_guard_s
        self.min_window_s = min(min_window_s, window_s)
        self.dedup_s = dedup_s
        self.max_ibi_s = max_ibi_s
        self.multi_sensor = multi_sensor
        self._interval = max(1, round(analysis_interval_s * self.fs))
        self._parser = PulseLineParser(multi_sensor=multi_sensor)
        self._bad_base = 0
        self._skipped_base = 0
        self._mapper = DeviceTimeMapper(window=max(16, round(self.fs)))
        self._clock_epoch = getattr(self.clock, "epoch", 0)
        self._buffer: deque[int] = deque(maxlen=max(2, round(window_s * self.fs)))
        self._index = 0
        self._next_analysis = 0
        self._pending_bpm: int | None = None
        self._device_beat: tuple[int, float] | None = None
        self._last_beat: float | None = None  # sample index (fractional)
        self._ibis: deque[float] = deque(maxlen=_MEAN_IBIS)
        self.beats: list[dict[str, Any]] = []  # the last 100 host beats, for inspection

    # ------------------------------------------------------------------ hooks
    def _on_link_reset(self) -> None:
        self._parser.flush()
        self._bad_base += self._parser.bad_lines
        self._skipped_base += self._parser.skipped_bytes
        self._parser = PulseLineParser(multi_sensor=self.multi_sensor)
        self._mapper.reset()
        self._buffer.clear()
        self._next_analysis = self._index
        self._pending_bpm = None
        self._last_beat = None
        self._ibis.clear()

    def _begin_stream(self, port: Any) -> None:
        port.reset_input_buffer()  # stale lines from before the (re)connect

    def _on_bytes(self, data: bytes, t_ns: int) -> None:
        epoch = getattr(self.clock, "epoch", 0)
        if epoch != self._clock_epoch:  # a clock skip: the device time offset is new
            self._clock_epoch = epoch
            self._mapper.reset()
        for message in self._parser.feed(data):
            if getattr(message, "sensor", 0) != 0:
                continue
            if isinstance(message, PulseSignal):
                self._on_signal(message.signal, t_ns, {})
            elif isinstance(message, PulsePlotterRow):
                self._on_signal(message.signal, t_ns, {"bpm_device": message.bpm,
                                                       "ibi_device_s": message.ibi_s})
                key = (message.bpm, message.ibi_s)
                if key != self._device_beat:
                    self._device_beat = key
                    self._emit_device_beat(message.bpm, message.ibi_s, t_ns)
            elif isinstance(message, PulseBpm):
                self._pending_bpm = message.bpm
            elif isinstance(message, PulseIbi):
                self._emit_device_beat(self._pending_bpm, message.ibi_s, t_ns)
                self._pending_bpm = None
        self.stats.bad_frames = self._bad_base + self._parser.bad_lines
        self.stats.skipped_bytes = self._skipped_base + self._parser.skipped_bytes

    # ------------------------------------------------------------------ streams
    def _emit_device_beat(self, bpm: int | None, ibi_s: float, t_ns: int) -> None:
        publish = self._mapper.to_host((self._index - 1) / self.fs)
        self.emit_aux(DEVICE_BEAT_STREAM, {"bpm_device": bpm, "ibi_device_s": ibi_s},
                      publish_time_ns=publish, log_time_ns=t_ns)

    def _on_signal(self, signal: int, t_ns: int, extra: dict[str, Any]) -> None:
        index = self._index
        self._index += 1
        publish = self._mapper.update(index / self.fs, t_ns)
        self._buffer.append(signal)
        self.emit(PPG_STREAM, {"signal_counts": signal, "sample_index": index, **extra},
                  counter=index, device_time_ns=publish, log_time_ns=t_ns)
        if self._index >= self._next_analysis + self._interval:
            self._next_analysis = self._index
            if len(self._buffer) >= self.min_window_s * self.fs:
                self._analyse(t_ns)

    def _analyse(self, t_ns: int) -> None:
        signal = np.fromiter(self._buffer, dtype=np.float64, count=len(self._buffer))
        first = self._index - signal.size
        beats = detect_beats(signal, self.fs)
        newest_allowed = self._index - 1 - self.edge_guard_s * self.fs
        for beat_s in beats.tolist():
            position = first + beat_s * self.fs
            if position > newest_allowed:
                break
            if self._last_beat is not None and position <= self._last_beat + self.dedup_s * self.fs:
                continue
            self._report_beat(position, t_ns)

    def _report_beat(self, position: float, t_ns: int) -> None:
        ibi = None
        if self._last_beat is not None:
            ibi = (position - self._last_beat) / self.fs
            if ibi > self.max_ibi_s:
                ibi = None
                self._ibis.clear()
        self._last_beat = position
        if ibi is not None:
            self._ibis.append(ibi)
        beat_ns = self._mapper.to_host(position / self.fs) or t_ns
        data = {
            "beat_time_ns": beat_ns,
            "ibi_s": ibi,
            "bpm": 60.0 / ibi if ibi else None,
            "bpm_mean": 60.0 * len(self._ibis) / sum(self._ibis) if self._ibis else None,
            "latency_s": (t_ns - beat_ns) / 1e9,
        }
        self.beats.append(data)
        del self.beats[:-100]
        self.emit_aux(BEAT_STREAM, data, publish_time_ns=beat_ns, log_time_ns=t_ns)
