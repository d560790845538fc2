"""Synthetic photoplethysmogram (PPG) in PulseSensor ADC counts, generated sample by sample.

Model (all knobs in :class:`PpgConfig`):

* **Pulse shape**, as a function of the phase ``p`` in [0, 1) of the current beat: a
  systolic Gaussian wave (peak at ``p = 0.17``) followed by a smaller diastolic wave
  (``p = 0.40``); the trough between them is the dicrotic notch.
* **Heart rate** approaches the commanded rate (:meth:`PpgGenerator.set_heart_rate`) as a
  first-order lag (time constant ``hr_time_constant_s``); each beat's interval is drawn
  when it starts, from the current rate, with respiratory sinus arrhythmia (the interval
  follows the respiration phase) and random beat-to-beat variability.
* **Respiration** (``respiration_hz``, about 0.25 Hz) wanders the baseline and modulates
  the pulse amplitude by 10 %; a slower 0.05 Hz drift adds to the wander.
* **Noise**: white Gaussian noise; **motion artefacts**: Poisson-timed bursts of
  1-4 Hz oscillation under a raised-cosine envelope.
* **Finger off**: a flat, slightly noisy level (the sensor sees ambient light only).
* Output: integer ADC counts clipped to 0..1023 (10-bit, like the PulseSensor on an
  Arduino).

The generator is stateful and streams: successive :meth:`PpgGenerator.generate` calls
continue the same signal. Times are seconds of signal, ``n / sample_rate_hz``.
"""

from __future__ import annotations

import math
import random
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["ADC_MAX", "PpgConfig", "PpgGenerator", "pulse_shape"]

ADC_MAX = 1023
"""Largest 10-bit ADC value, counts."""
_SYSTOLIC = (0.17, 0.06, 1.0)  # (phase of the peak, width, amplitude)
_DIASTOLIC = (0.40, 0.08, 0.45)
_MIN_BPM, _MAX_BPM = 20.0, 240.0
_SLOW_DRIFT_HZ = 0.05


def pulse_shape(phase: float) -> float:
    """Normalised pulse wave at a beat phase in [0, 1): systolic peak 1, dicrotic notch."""
    value = 0.0
    for centre, width, amplitude in (_SYSTOLIC, _DIASTOLIC):
        z = (phase - centre) / width
        value += amplitude * math.exp(-0.5 * z * z)
    return value


@dataclass
class PpgConfig:
    """Knobs of :class:`PpgGenerator` (counts are 10-bit ADC units).

    Attributes
    ----------
    sample_rate_hz : float
        Samples per second (the PulseSensor Playground samples at 500 Hz).
    bpm : float
        Initial heart rate, beats/min.
    hr_time_constant_s : float
        Time constant of the approach to a newly commanded rate, s.
    hrv_fraction : float
        Random beat-to-beat interval variability (s.d. relative to the interval).
    rsa_fraction : float
        Respiratory sinus arrhythmia: interval modulation amplitude, relative.
    respiration_hz : float
        Breathing rate, Hz.
    baseline_counts : float
        Level of the diastolic trough, counts.
    pulse_counts : float
        Systolic amplitude above the trough, counts.
    wander_counts : float
        Respiratory baseline wander amplitude, counts.
    noise_counts : float
        White-noise s.d., counts.
    motion_rate_hz : float
        Mean rate of motion-artefact bursts, 1/s (0: none).
    motion_counts : float
        Peak amplitude of a burst, counts.
    motion_duration_s : tuple of float
        Range of burst durations, s.
    seed : int or None
        Random seed.
    """

    sample_rate_hz: float = 500.0
    bpm: float = 72.0
    hr_time_constant_s: float = 2.0
    hrv_fraction: float = 0.02
    rsa_fraction: float = 0.03
    respiration_hz: float = 0.25
    baseline_counts: float = 450.0
    pulse_counts: float = 250.0
    wander_counts: float = 25.0
    noise_counts: float = 2.0
    motion_rate_hz: float = 0.0
    motion_counts: float = 150.0
    motion_duration_s: tuple[float, float] = (0.5, 2.0)
    seed: int | None = 0


def _check_bpm(bpm: float) -> float:
    bpm = float(bpm)
    if not _MIN_BPM <= bpm <= _MAX_BPM:
        raise ValueError(f"heart rate must lie in [{_MIN_BPM}, {_MAX_BPM}] bpm, got {bpm}")
    return bpm


class PpgGenerator:
    """Streaming synthetic PPG (see the module docstring); thread-safe.

    Parameters
    ----------
    config : PpgConfig or None
        Model parameters.

    Attributes
    ----------
    beat_onsets_s : collections.deque of float
        Start times of the last 1000 beats, s of signal (ground truth for tests).
    """

    def __init__(self, config: PpgConfig | None = None) -> None:
        self.config = cfg = config or PpgConfig()
        if cfg.sample_rate_hz <= 0:
            raise ValueError("sample_rate_hz must be positive")
        self._rng = random.Random(cfg.seed)
        self._lock = threading.Lock()
        self._dt = 1.0 / cfg.sample_rate_hz
        self._alpha = 1.0 - math.exp(-self._dt / max(cfg.hr_time_constant_s, 1e-9))
        self._target = _check_bpm(cfg.bpm)
        self._hr = self._target
        self._n = 0
        self._phase = self._rng.random()
        self._ibi = 60.0 / self._hr
        self._resp_phase = self._rng.uniform(0, 2 * math.pi)
        self._drift_phase = self._rng.uniform(0, 2 * math.pi)
        self._burst: tuple[int, int, float, float, float, float] | None = None
        self.finger_off = False
        self.beat_onsets_s: deque[float] = deque(maxlen=1000)

    @property
    def time_s(self) -> float:
        """Time of the next sample, s of signal."""
        return self._n * self._dt

    @property
    def heart_rate_bpm(self) -> float:
        """Current (smoothed) heart rate, beats/min."""
        return self._hr

    @property
    def target_bpm(self) -> float:
        """Commanded heart rate, beats/min."""
        return self._target

    def set_heart_rate(self, bpm: float) -> None:
        """Command a new heart rate, beats/min; the signal approaches it smoothly."""
        with self._lock:
            self._target = _check_bpm(bpm)

    def _new_interval(self, t: float) -> float:
        cfg = self.config
        rsa = cfg.rsa_fraction * math.sin(2 * math.pi * cfg.respiration_hz * t + self._resp_phase)
        jitter = cfg.hrv_fraction * self._rng.gauss(0.0, 1.0)
        return min(max(60.0 / self._hr * (1.0 + rsa + jitter), 0.25), 3.0)

    def _motion(self, n: int) -> float:
        cfg = self.config
        if self._burst is None:
            if cfg.motion_rate_hz > 0 and self._rng.random() < cfg.motion_rate_hz * self._dt:
                duration = self._rng.uniform(*cfg.motion_duration_s)
                self._burst = (n, max(1, round(duration / self._dt)),
                               self._rng.uniform(0.4, 1.0) * cfg.motion_counts,
                               self._rng.uniform(1.0, 4.0), self._rng.uniform(1.0, 4.0),
                               self._rng.uniform(0, 2 * math.pi))
            return 0.0
        start, length, amplitude, f1, f2, phase = self._burst
        k = n - start
        if k >= length:
            self._burst = None
            return 0.0
        envelope = math.sin(math.pi * k / length) ** 2
        t = k * self._dt
        wave = 0.7 * math.sin(2 * math.pi * f1 * t + phase) + 0.3 * math.sin(2 * math.pi * f2 * t)
        return amplitude * envelope * wave

    def generate(self, count: int) -> np.ndarray:
        """The next ``count`` samples, int ADC counts in 0..1023.

        Parameters
        ----------
        count : int
            Number of samples.

        Returns
        -------
        numpy.ndarray of int64, shape (count,)
        """
        cfg = self.config
        out = np.empty(count, dtype=np.int64)
        two_pi = 2 * math.pi
        gauss = self._rng.gauss
        with self._lock:
            for i in range(count):
                n = self._n
                t = n * self._dt
                self._hr += (self._target - self._hr) * self._alpha
                self._phase += self._dt / self._ibi
                if self._phase >= 1.0:
                    self._phase -= 1.0
                    self._ibi = self._new_interval(t)
                    self.beat_onsets_s.append(t - self._phase * self._ibi)
                resp = math.sin(two_pi * cfg.respiration_hz * t + self._resp_phase)
                drift = math.sin(two_pi * _SLOW_DRIFT_HZ * t + self._drift_phase)
                noise = gauss(0.0, cfg.noise_counts)
                if self.finger_off:
                    value = 0.5 * cfg.baseline_counts + 0.5 * noise
                else:
                    pulse = pulse_shape(self._phase) * (1.0 + 0.1 * resp)
                    value = (cfg.baseline_counts + cfg.pulse_counts * pulse
                             + cfg.wander_counts * (resp + 0.5 * drift) + noise
                             + self._motion(n))
                out[i] = min(max(round(value), 0), ADC_MAX)
                self._n = n + 1
        return out
