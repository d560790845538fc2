"""IP height frequency curve from force-plate data (band-pass and CPSD methods).

Inputs per trial: the A-P centre of pressure ``cop`` [m], the A-P and vertical force
components ``fx``, ``fz`` [N] on one axis convention, and the sampling rate ``fs`` [Hz]. The
foot-force angle is ``q = fx / fz`` (pass ``negate_fx=True`` for ``q = -fx/fz``): with the
plate reading (force on the plate) this is ``-Fx_ground-on-body / Fz``, so that
``COP = zIP * q`` for forces through a point at height ``zIP``.

Band-pass method (Boehm et al. 2019; the paper's method)
--------------------------------------------------------
1. Detrend: ``none``; ``mean`` (``fx`` is made zero-mean *before* ``q`` is formed, then ``q``
   and ``cop`` are made zero-mean: how the published reference zIP was computed); or
   ``linear`` (least-squares line removed from ``q`` and ``cop``).
2. Window the whole record: symmetric Hann (MATLAB ``hann(N)``) or rectangular.
3. Optionally zero-pad ``zero_pad * N`` samples on each side (reduces filter edge effects).
4. Per band ``[fc - w/2, fc + w/2]``: a 2nd-order Butterworth band-pass applied forwards and
   backwards (zero lag; ``sosfiltfilt`` with odd padding of ``3 (nfilt - 1) = 12`` samples, as
   MATLAB's ``filtfilt``).
5. Remove the padding, then trim the edges: with ``k = round(trim N)`` the samples kept are
   ``k .. N-k`` in 1-based inclusive indexing (``k-1`` dropped at the start, ``k`` at the end),
   the convention of the published reference (it drops 6 %).
6. Slope of COP on q: OLS ``cov(q_f, cop_f) / var(q_f)`` (default; what the model's
   ``Co_12/Co_11`` matches) or TLS (principal axis of the 2x2 covariance).
7. Ratio = slope / ``com_height`` (0.56 x body height for human data).

Two engines compute step 4-6. ``filtfilt`` runs the filters in the time domain. ``spectral``
uses Parseval's theorem: when the windowed record sits inside zero padding of many filter time
constants (the paper's Hann + padding), forward-backward filtering is a zero-phase circular
convolution with ``|h|^2``, so each band covariance is one weighted sum over the record's DFT,
``sum_n y_i y_j = (1/N) sum_k |h_b(f_k)|^4 Re(X_i X_j*)``, with the Butterworth magnitude in
closed form (bilinear transform, ``W = tan(pi f/fs)``, ``W0^2 = W1 W2``, ``B = W2 - W1``):
``|h|^2 = 1 / (1 + ((W^2 - W0^2)/(W B))^(2 order))``. It agrees with ``filtfilt`` to ~1e-7
relative (tested) and is ~20x faster. ``auto`` picks ``spectral`` when that condition holds
(Hann window, no trim, padding >= 10 time constants ``fs/(pi B)`` of the narrowest band).

Several trials are pooled by summing their band covariances (equivalent to concatenating the
band-passed records), or by averaging per-trial ratios (``pool="mean"``).

CPSD method (Sugimoto-Dimitrova et al. 2024)
--------------------------------------------
``q`` and ``cop`` linearly detrended; Welch cross-spectral matrix (Hann segments of
``nperseg`` samples, 50 % overlap, ``nfft = 2 nperseg``, each segment linearly detrended); the
real co-spectrum is averaged over trials and, per band, over the bins inside the band; the
ratio is ``Re S_q,cop / S_q,q`` (OLS) or the principal eigenvector (TLS), over ``com_height``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from scipy import signal

from biomech.ipcurve import IPCurve, band_centres

Window = Literal["hann", "rect"]
Detrend = Literal["none", "mean", "linear"]
Slope = Literal["ols", "tls"]
MATLAB_FILTFILT_PADLEN = 12  # 3 * (nfilt - 1) for a 4-pole band-pass


class SignalError(ValueError):
    """Bad input signal; ``signal_name`` and ``index`` (0-based sample) locate the problem."""

    def __init__(self, message: str, *, signal_name: str | None = None,
                 index: int | None = None, trial: int | None = None) -> None:
        super().__init__(message)
        self.signal_name = signal_name
        self.index = index
        self.trial = trial


@dataclass(frozen=True)
class Trial:
    """One force-plate record: ``cop`` [m], ``fx`` and ``fz`` [N] at ``fs`` [Hz]."""

    cop: np.ndarray
    fx: np.ndarray
    fz: np.ndarray
    fs: float


@dataclass(frozen=True)
class BandpassSettings:
    """All choices of the band-pass method (see module docstring)."""

    window: Window = "hann"
    detrend: Detrend = "linear"
    fmin: float = 0.5
    fmax: float = 7.9
    band_width: float = 0.2
    trim: float = 0.0
    zero_pad: float = 0.5
    order: int = 2
    slope: Slope = "ols"
    negate_fx: bool = False
    engine: Literal["auto", "filtfilt", "spectral"] = "auto"

    def centres(self) -> np.ndarray:
        return band_centres(self.fmin, self.fmax, self.band_width)

    def validate(self) -> None:
        if self.window not in ("hann", "rect"):
            raise ValueError(f"window must be 'hann' or 'rect', got {self.window!r}")
        if self.detrend not in ("none", "mean", "linear"):
            raise ValueError(f"detrend must be none, mean or linear, got {self.detrend!r}")
        if self.slope not in ("ols", "tls"):
            raise ValueError(f"slope must be 'ols' or 'tls', got {self.slope!r}")
        if not 0.0 <= self.trim < 0.5:
            raise ValueError(f"trim must be a fraction in [0, 0.5), got {self.trim}")
        if self.engine not in ("auto", "filtfilt", "spectral"):
            raise ValueError(f"engine must be auto, filtfilt or spectral, got {self.engine!r}")
        if self.zero_pad < 0:
            raise ValueError(f"zero_pad must be non-negative, got {self.zero_pad}")
        if self.band_width <= 0 or self.fmin - self.band_width / 2 <= 0:
            raise ValueError(
                f"the lowest band [{self.fmin - self.band_width / 2:g}, "
                f"{self.fmin + self.band_width / 2:g}] Hz must start above 0 Hz"
            )


PAPER_SETTINGS = BandpassSettings()
"""The paper: Hann window, linear detrend, 38 bands of 0.2 Hz centred 0.5-7.9 Hz."""
REFERENCE_SETTINGS = BandpassSettings(
    window="rect", detrend="mean", fmin=1.0, fmax=6.0, band_width=0.5, trim=0.06, zero_pad=0.0
)
"""How the published dos Santos zIP was computed: 0.5 Hz bands 1-6 Hz, rectangular, 6 % trim."""


def _check_finite(x: np.ndarray, name: str, trial: int | None) -> None:
    bad = np.flatnonzero(~np.isfinite(x))
    if bad.size:
        raise SignalError(f"{name} has a non-finite value (NaN or inf) at sample {bad[0]}",
                          signal_name=name, index=int(bad[0]), trial=trial)


def validate_trial(trial: Trial, settings: BandpassSettings, index: int | None = None) -> None:
    """Check shapes, finiteness, non-zero vertical force, record length and Nyquist."""
    if not np.isfinite(trial.fs) or trial.fs <= 0:
        raise SignalError(f"sampling rate must be positive, got {trial.fs}", trial=index)
    n = {np.size(trial.cop), np.size(trial.fx), np.size(trial.fz)}
    if len(n) != 1:
        raise SignalError("cop, fx and fz must have the same number of samples", trial=index)
    for name in ("cop", "fx", "fz"):
        _check_finite(np.asarray(getattr(trial, name), dtype=float), name, index)
    fz = np.asarray(trial.fz, dtype=float)
    tiny = np.flatnonzero(np.abs(fz) < 1e-9)
    if tiny.size:
        raise SignalError(f"vertical force is zero at sample {tiny[0]} (q = fx/fz undefined)",
                          signal_name="fz", index=int(tiny[0]), trial=index)
    lowest = settings.fmin - settings.band_width / 2
    highest = settings.fmax + settings.band_width / 2
    if highest >= trial.fs / 2:
        raise SignalError(f"the highest band edge {highest:g} Hz is not below the Nyquist "
                          f"frequency {trial.fs / 2:g} Hz", trial=index)
    samples = next(iter(n))
    needed = int(np.ceil(3.0 / lowest * trial.fs))
    if samples < max(needed, 3 * MATLAB_FILTFILT_PADLEN):
        raise SignalError(
            f"record too short for the lowest band ({lowest:g} Hz): {samples} samples, "
            f"need at least {needed} (3 periods)", trial=index)


def prepare_signals(trial: Trial, settings: BandpassSettings) -> tuple[np.ndarray, np.ndarray]:
    """Foot-force angle ``q`` [rad] and COP [m] after detrending (step 1)."""
    fx = np.asarray(trial.fx, dtype=float)
    fz = np.asarray(trial.fz, dtype=float)
    cop = np.asarray(trial.cop, dtype=float)
    if settings.negate_fx:
        fx = -fx
    if settings.detrend == "mean":
        q = (fx - fx.mean()) / fz
        return q - q.mean(), cop - cop.mean()
    q = fx / fz
    if settings.detrend == "linear":
        return signal.detrend(q, type="linear"), signal.detrend(cop, type="linear")
    return q, cop


def _band_sos(centres: np.ndarray, settings: BandpassSettings, fs: float) -> list[np.ndarray]:
    w = settings.band_width / 2
    return [
        signal.butter(settings.order, [fc - w, fc + w], btype="band", fs=fs, output="sos")
        for fc in centres
    ]


def spectral_engine_applies(settings: BandpassSettings, n: int, fs: float) -> bool:
    """True when the Parseval engine equals time-domain filtfilt (see module docstring)."""
    time_constant = fs / (np.pi * settings.band_width)  # samples
    pad = int(round(settings.zero_pad * n))
    return settings.window == "hann" and settings.trim == 0 and pad >= 10 * time_constant


def butterworth_bandpass_power(
    f: np.ndarray, lo: float, hi: float, fs: float, order: int = 2
) -> np.ndarray:
    """``|h(f)|^2`` of scipy's digital Butterworth band-pass ``butter(order, [lo, hi], fs)``."""
    w = np.tan(np.pi * np.asarray(f, dtype=float) / fs)
    w1, w2 = np.tan(np.pi * lo / fs), np.tan(np.pi * hi / fs)
    with np.errstate(divide="ignore"):
        x = (w**2 - w1 * w2) / (w * (w2 - w1))
    return 1.0 / (1.0 + x ** (2 * order))


def _spectral_band_covariances(x: np.ndarray, settings: BandpassSettings, fs: float
                               ) -> np.ndarray:
    n = x.shape[1]
    spec = np.fft.rfft(x, axis=1)
    weights = np.full(spec.shape[1], 2.0)
    weights[0] = 1.0
    if n % 2 == 0:
        weights[-1] = 1.0
    cross = np.stack([
        (spec[0] * spec[0].conj()).real,
        (spec[0] * spec[1].conj()).real,
        (spec[1] * spec[1].conj()).real,
    ]) * weights / n  # (3, nk)
    freqs = np.fft.rfftfreq(n, d=1.0 / fs)
    half = settings.band_width / 2
    centres = settings.centres()
    # |h|^4 of every band is below 1e-12 past 1.6 x the top edge + 1 Hz: skip those bins.
    used = freqs <= min(1.6 * (centres[-1] + half) + 1.0, fs / 2)
    gain = butterworth_bandpass_power(freqs[None, used], centres[:, None] - half,
                                      centres[:, None] + half, fs, settings.order) ** 2
    sums = gain @ cross[:, used].T  # (n_bands, 3)
    out = np.empty((centres.size, 2, 2))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 1] = sums[:, 0], sums[:, 1], sums[:, 2]
    out[:, 1, 0] = out[:, 0, 1]
    return out


def band_covariances(
    trial: Trial, settings: BandpassSettings, sos_bank: list[np.ndarray] | None = None
) -> np.ndarray:
    """Per-band 2x2 covariance sums of ``(q_f, cop_f)``, shape (n_bands, 2, 2) (steps 1-5)."""
    q, cop = prepare_signals(trial, settings)
    n = q.size
    x = np.vstack([q, cop])
    if settings.window == "hann":
        x = x * signal.windows.hann(n, sym=True)
    pad = int(round(settings.zero_pad * n))
    if pad:
        x = np.pad(x, ((0, 0), (pad, pad)))
    engine = settings.engine
    if engine == "auto":
        engine = "spectral" if spectral_engine_applies(settings, n, trial.fs) else "filtfilt"
    if engine == "spectral":
        return _spectral_band_covariances(x, settings, trial.fs)
    trim = int(round(settings.trim * n))
    keep = slice(pad + max(trim - 1, 0), pad + n - trim)
    bank = sos_bank if sos_bank is not None else _band_sos(settings.centres(), settings, trial.fs)
    out = np.empty((len(bank), 2, 2))
    padlen = min(MATLAB_FILTFILT_PADLEN * settings.order // 2, x.shape[1] - 1)
    for b, sos in enumerate(bank):
        y = signal.sosfiltfilt(sos, x, axis=1, padtype="odd", padlen=padlen)[:, keep]
        y = y - y.mean(axis=1, keepdims=True)
        out[b] = y @ y.T
    return out


def slope_from_covariance(cov: np.ndarray, slope: Slope) -> np.ndarray:
    """COP-on-q slope [m/rad] per band from (..., 2, 2) covariances."""
    if slope == "ols":
        return cov[..., 0, 1] / cov[..., 0, 0]
    _, vecs = np.linalg.eigh(cov)
    principal = vecs[..., :, -1]
    return principal[..., 1] / principal[..., 0]


def ip_curve_bandpass(
    trials: Trial | Sequence[Trial],
    com_height: float,
    settings: BandpassSettings = PAPER_SETTINGS,
    *,
    pool: Literal["concatenate", "mean"] = "concatenate",
) -> IPCurve:
    """IP curve ``zIP/zCOM`` of one or several trials by the band-pass method."""
    settings.validate()
    trial_list = [trials] if isinstance(trials, Trial) else list(trials)
    if not trial_list:
        raise SignalError("no trials given")
    if not np.isfinite(com_height) or com_height <= 0:
        raise SignalError(f"COM height must be positive, got {com_height}")
    centres = settings.centres()
    banks: dict[float, list[np.ndarray]] = {}
    covs = []
    for i, tr in enumerate(trial_list):
        validate_trial(tr, settings, i if len(trial_list) > 1 else None)
        bank = None
        if settings.engine == "filtfilt" or not spectral_engine_applies(
            settings, np.size(tr.cop), tr.fs
        ):
            bank = banks.setdefault(float(tr.fs), _band_sos(centres, settings, tr.fs))
        covs.append(band_covariances(tr, settings, bank))
    if pool == "concatenate":
        ratio = slope_from_covariance(np.sum(covs, axis=0), settings.slope) / com_height
    elif pool == "mean":
        ratio = np.mean([slope_from_covariance(c, settings.slope) for c in covs], axis=0)
        ratio = ratio / com_height
    else:
        raise ValueError(f"pool must be 'concatenate' or 'mean', got {pool!r}")
    return IPCurve(frequency_hz=centres, ip_ratio=ratio, com_height_m=float(com_height),
                   meta={"method": "bpf", "settings": dict(settings.__dict__), "trials": len(covs)})


@dataclass(frozen=True)
class CpsdSettings:
    """Choices of the CPSD method."""

    nperseg: int = 512
    fmin: float = 0.5
    fmax: float = 7.9
    band_width: float = 0.2
    slope: Slope = "ols"
    negate_fx: bool = False


def ip_curve_cpsd(
    trials: Trial | Sequence[Trial], com_height: float, settings: CpsdSettings = CpsdSettings()
) -> IPCurve:
    """IP curve by the Welch cross-spectral method (see module docstring)."""
    trial_list = [trials] if isinstance(trials, Trial) else list(trials)
    if not trial_list:
        raise SignalError("no trials given")
    bp = BandpassSettings(detrend="linear", fmin=settings.fmin, fmax=settings.fmax,
                          band_width=settings.band_width, negate_fx=settings.negate_fx)
    bp.validate()
    centres = bp.centres()
    total = None
    freqs = None
    for i, tr in enumerate(trial_list):
        validate_trial(tr, bp, i if len(trial_list) > 1 else None)
        q, cop = prepare_signals(tr, bp)
        nper = min(settings.nperseg, q.size)
        x = np.vstack([q, cop])
        freqs, s = signal.csd(x[:, None, :], x[None, :, :], fs=tr.fs, window="hann",
                              nperseg=nper, noverlap=nper // 2, nfft=2 * nper,
                              detrend="linear", axis=-1)
        co = np.moveaxis(s.real, -1, 0)  # (nf, 2, 2)
        total = co if total is None else total + co
    assert total is not None and freqs is not None
    w = settings.band_width / 2
    band_co = np.full((centres.size, 2, 2), np.nan)
    for b, fc in enumerate(centres):
        inside = (freqs >= fc - w) & (freqs <= fc + w)
        if not inside.any():
            inside = np.abs(freqs - fc) == np.abs(freqs - fc).min()
        band_co[b] = total[inside].mean(axis=0)
    ratio = slope_from_covariance(band_co, settings.slope) / com_height
    return IPCurve(frequency_hz=centres, ip_ratio=ratio, com_height_m=float(com_height),
                   meta={"method": "cpsd", "trials": len(trial_list)})


def with_overrides(settings: BandpassSettings, **changes: object) -> BandpassSettings:
    """Copy of ``settings`` with the non-None ``changes`` applied."""
    return replace(settings, **{k: v for k, v in changes.items() if v is not None})
