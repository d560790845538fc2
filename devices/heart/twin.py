"""Simulated PulseSensor on an Arduino/Teensy: PulseSensor Playground lines over a pty or TCP.

The twin samples a :class:`~devices.heart.ppg.PpgGenerator` at ``sample_rate_hz`` on its
clock, runs the Playground's own beat detector (:class:`PlaygroundDetector`) on every
sample, and prints, for every ``report_every``-th sample:

* ``output_format="visualizer"``: ``S<signal>``, plus ``B<bpm>`` and ``Q<ibi_ms>`` after a
  sample on which the detector reported a beat;
* ``output_format="plotter"``: ``<bpm>,<ibi_ms>,<signal>``.

Lines end in CR LF (Arduino ``println``). The twin ignores what the host sends. Faults
(``FaultPlan``, per line): dropouts, one corrupted byte (made non-ASCII, so the line is
rejected), send jitter, one unplug (half a line is sent first, as a USB reset mid-line
would; the microcontroller restarts its detector when it comes back), stuck signal (the
ADC value freezes, so the on-device BPM times out to 0). :meth:`HeartRateTwin.set_finger_off`
flattens the signal.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from devices.core import Clock, FaultPlan
from devices.heart.ppg import PpgConfig, PpgGenerator
from devices.heart.pulsesensor import encode_beat, encode_plotter, encode_signal
from devices.serial_util import DEFAULT_MIN_WAKE_S, DEFAULT_WRITE_BLOCK_S, SerialTwin

__all__ = ["HeartRateTwin", "PlaygroundDetector"]

OutputFormat = Literal["visualizer", "plotter"]


class PlaygroundDetector:
    """The PulseSensor Playground beat detector (``PulseSensor::processLatestSample``).

    Re-implemented from its description in the shared ``device-protocols.md`` section 2.2:
    a 50 % adaptive threshold between tracked peak and trough, a dicrotic-notch guard of
    3/5 of the last IBI, a 250 ms refractory period, BPM from the mean of the last 10 IBIs
    (the first beat is discarded), and a 2.5 s timeout that resets to BPM 0, IBI 600 ms.
    Time is the sample count times ``sample_ms``, as on the device.

    Parameters
    ----------
    threshold : int
        User threshold, counts (the examples use 550).
    sample_ms : int
        Sample period, ms (2 ms at 500 Hz).
    """

    def __init__(self, threshold: int = 550, sample_ms: int = 2) -> None:
        self.threshold_setting = threshold
        self.sample_ms = sample_ms
        self.reset()

    def reset(self) -> None:
        """Power-on state."""
        self.sample_counter = 0
        self.last_beat_time = 0
        self.ibi_ms = 750
        self.peak = self.trough = 512
        self.thresh = self.threshold_setting
        self.amp = 100
        self.first_beat = True
        self.second_beat = False
        self.pulse = False
        self.bpm = 0
        self.rate = [0] * 10

    def process(self, signal: int) -> bool:
        """Process one sample; True when it starts a reported beat (the ``QS`` flag)."""
        self.sample_counter += self.sample_ms
        n = self.sample_counter - self.last_beat_time
        beat = False
        if signal < self.thresh and n > self.ibi_ms * 3 / 5 and signal < self.trough:
            self.trough = signal
        if signal > self.thresh and signal > self.peak:
            self.peak = signal
        if n > 250 and signal > self.thresh and not self.pulse and n > self.ibi_ms * 3 / 5:
            self.pulse = True
            self.ibi_ms = n
            self.last_beat_time = self.sample_counter
            if self.second_beat:
                self.second_beat = False
                self.rate = [self.ibi_ms] * 10
            if self.first_beat:
                self.first_beat = False
                self.second_beat = True
            else:
                self.rate = [*self.rate[1:], self.ibi_ms]
                self.bpm = round(60000 / (sum(self.rate) / 10))
                beat = True
        if signal < self.thresh and self.pulse:
            self.pulse = False
            self.amp = self.peak - self.trough
            self.thresh = self.amp / 2 + self.trough
            self.peak = self.trough = self.thresh
        if n > 2500:
            self.thresh = self.threshold_setting
            self.peak = self.trough = 512
            self.last_beat_time = self.sample_counter
            self.first_beat = True
            self.second_beat = False
            self.pulse = False
            self.bpm = 0
            self.ibi_ms = 600
            self.amp = 100
        return beat


class HeartRateTwin(SerialTwin):
    """Line-protocol PulseSensor twin (see the module docstring).

    Parameters
    ----------
    name : str
        Device name.
    output_format : {"visualizer", "plotter"}
        Line format.
    bpm : float
        Initial heart rate, beats/min.
    sample_rate_hz : float
        ADC sample rate, Hz (the detector assumes a whole number of ms per sample).
    report_every : int
        Print every n-th sample (1: every sample; the Playground examples use 10).
    ppg : PpgConfig or None
        Waveform model; its ``sample_rate_hz`` and ``bpm`` are overridden.
    threshold : int
        Detector threshold, counts.
    transport, port, link, clock, faults, write_block_s, min_wake_s
        See :class:`~devices.serial_util.SerialTwin` (lines go out in blocks of
        ``write_block_s`` of clock time, 16 ms by default).
    seed : int
        Waveform seed (unless ``ppg`` gives one).
    """

    family = "heart"

    def __init__(self, name: str = "heart", *, output_format: OutputFormat = "visualizer",
                 bpm: float = 72.0, sample_rate_hz: float = 500.0, report_every: int = 1,
                 ppg: PpgConfig | None = None, threshold: int = 550,
                 transport: Literal["pty", "tcp"] = "pty", port: int = 0,
                 link: str | Path | None = None, clock: Clock | None = None,
                 faults: FaultPlan | None = None, seed: int = 0,
                 write_block_s: float = DEFAULT_WRITE_BLOCK_S,
                 min_wake_s: float = DEFAULT_MIN_WAKE_S) -> None:
        super().__init__(name, transport=transport, port=port, link=link, clock=clock,
                         faults=faults, write_block_s=write_block_s, min_wake_s=min_wake_s)
        if output_format not in ("visualizer", "plotter"):
            raise ValueError(f"output_format must be 'visualizer' or 'plotter', "
                             f"got {output_format!r}")
        if report_every < 1:
            raise ValueError("report_every must be >= 1")
        self.output_format = output_format
        self.sample_rate_hz = float(sample_rate_hz)
        self.report_every = int(report_every)
        config = ppg or PpgConfig(seed=seed)
        config.sample_rate_hz = self.sample_rate_hz
        config.bpm = bpm
        self.generator = PpgGenerator(config)
        self.detector = PlaygroundDetector(threshold, max(1, round(1000 / sample_rate_hz)))
        self._period_ns = round(1e9 / self.sample_rate_hz)
        self._t0 = 0
        self._n = 0
        self._stuck_value: int | None = None
        self._last_signal = 512
        self._beat_pending = False
        self.lines_sent = 0
        self.beats_reported = 0

    def set_heart_rate(self, bpm: float) -> None:
        """Command a new heart rate, beats/min (approached smoothly by the waveform)."""
        self.generator.set_heart_rate(bpm)

    def set_finger_off(self, off: bool = True) -> None:
        """Finger off the sensor: a flat signal (the on-device BPM drops to 0 after 2.5 s)."""
        self.generator.finger_off = bool(off)

    # ------------------------------------------------------------------ hooks
    def _power_cycle(self, now_ns: int) -> None:
        self.detector.reset()
        self._beat_pending = False
        self._t0 = now_ns
        self._n = 0

    def _on_receive(self, data: bytes, now_ns: int) -> None:
        """The sketch does not read the serial port."""

    def _next_due_ns(self) -> int | None:
        return self._t0 + (self._n + 1) * self._period_ns

    def _on_clock_skip(self, now_ns: int) -> None:
        self._t0 = now_ns - self._n * self._period_ns  # the sample clock pauses

    def _keep_tail(self) -> int:
        return 2  # CR LF

    def _corrupt_pattern(self) -> int | None:
        return 0x80

    def _on_disconnect(self) -> bytes:
        line = encode_signal(self._last_signal)
        return line[: max(1, len(line) // 2)]

    def _stream_due(self, now_ns: int) -> list[tuple[int, bytes]]:
        due = (now_ns - self._t0) // self._period_ns - self._n
        if due <= 0:
            return []
        max_burst = max(1, round(self.sample_rate_hz))  # stalled > 1 s: skip ahead
        if due > max_burst:
            self._n += due - max_burst
            due = max_burst
        signals = self.generator.generate(due)
        stuck = self.injector.stuck((now_ns - self.t_start_ns) / 1e9)
        items = []
        for value in signals.tolist():
            self._n += 1
            t = self._t0 + self._n * self._period_ns
            if stuck:
                if self._stuck_value is None:
                    self._stuck_value = self._last_signal
                value = self._stuck_value
            self._last_signal = value
            if self.detector.process(value):
                self._beat_pending = True  # the QS flag, read at the next report
            if self._n % self.report_every:
                continue
            if self.output_format == "plotter":
                ibi_s = self.detector.ibi_ms / 1000.0
                items.append((t, encode_plotter(self.detector.bpm, ibi_s, value)))
            else:
                items.append((t, encode_signal(value)))
                if self._beat_pending:
                    items.append((t, encode_beat(self.detector.bpm,
                                                 self.detector.ibi_ms / 1000.0)))
            if self._beat_pending:
                self._beat_pending = False
                self.beats_reported += 1
        self.lines_sent += len(items)
        return items
