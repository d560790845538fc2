"""Per-trial metrics of a recorded session (the ``trials`` entries of ``metrics.json``).

For every trial cut by :mod:`replay.io.trials`:

* ``sway``: 95 % prediction ellipse of the COP (``/forceplate/wrench_100hz``, m; area in cm^2)
  and of the chest IMU's horizontal specific force (``/imu/imu`` ``acc_x/acc_y``, m/s^2; area
  in cm^2/s^4 = 10^4 (m/s^2)^2). The paper labels its acceleration area "cm^2/s"; we state the
  dimensionally right unit of an area in the acceleration plane.
* ``cop_psd``: Welch PSD of the A-P (x) and M-L (y) COP, its median frequency.
* ``ip``: intersection-point curve ``z_IP / z_COM`` by the band-pass method in the sagittal
  plane (foot-force angle ``q = F_x / F_z`` of the plate reading, COP x), crossover frequency
  and HFA slope (:mod:`biomech.ipcurve`).
* ``heart``: mean heart rate from the host-detected beats (``/heart/beat``).
* ``exo``: measured knee torque per leg: RMS, peak |tau|, mean [N m].
* ``weld``: reconstruction and scores (welding trials), by :mod:`replay.weld`.
* ``quality``: per-stream counts and rates, gaps, recorder drops, pauses, bad payloads.

A metric that cannot be computed is None and ``not_computed[name]`` says why (missing stream,
too short, invalid signal); nothing here raises for bad data.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from biomech.presets import body_model
from replay.analysis.heart import heart_rate_summary
from replay.analysis.ip import PAPER_SETTINGS, SignalError, Trial, ip_curve_bandpass
from replay.analysis.psd import cop_psd, spectral_descriptors
from replay.analysis.sway import Ellipse, prediction_ellipse
from replay.io.trials import EXPECTED_RATES_HZ, SessionData, TrialData

PLATE_TOPIC = "/forceplate/wrench_100hz"
IMU_TOPIC = "/imu/imu"
BEAT_TOPIC = "/heart/beat"
EXO_TOPICS = {"left": "/exo/telemetry_left", "right": "/exo/telemetry_right"}

#: fewest samples for a sway/PSD/IP estimate (2 s at 100 Hz)
MIN_SAMPLES = 200
#: points kept in plotted traces
PLOT_POINTS = 600
#: a gap is an inter-sample interval longer than max(GAP_PERIODS / rate, GAP_MIN_S)
GAP_PERIODS = 5.0
GAP_MIN_S = 0.05
M2_TO_CM2 = 1e4


def com_height_m(gait: str, height_m: float | None = None) -> float:
    """Upright COM height of the gait's body model [m] (Table 2 preset, scaled by height)."""
    return body_model("stance-tip" if gait == "stance" else "kneel-dip",
                      height_m=height_m).com_height


def _finite(v: float | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _decimate(values: np.ndarray, n: int = PLOT_POINTS) -> list[float | None]:
    if len(values) > n:
        values = values[np.linspace(0, len(values) - 1, n).round().astype(int)]
    return [_finite(v) for v in values]


def _ellipse_dict(e: Ellipse) -> dict[str, Any]:
    return {"centre": [e.center_x, e.center_y], "semi_axes": [e.semi_major, e.semi_minor],
            "angle_rad": e.angle_rad, "n": e.n}


def _valid_pair(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ok = np.isfinite(x) & np.isfinite(y)
    return x[ok], y[ok]


def _ellipse_entry(trial: TrialData, topic: str, fields: tuple[str, str],
                   why: dict[str, str], why_key: str) -> tuple[Ellipse, dict] | None:
    """Prediction ellipse of two columns of ``topic`` and their decimated samples."""
    stream = trial.stream(topic)
    x, y = _valid_pair(stream.column(fields[0]), stream.column(fields[1]))
    if len(x) < MIN_SAMPLES:
        why[why_key] = f"{len(x)} valid {topic} samples (< {MIN_SAMPLES})"
        return None
    return prediction_ellipse(x, y), {"x": _decimate(x), "y": _decimate(y)}


def sway_metrics(trial: TrialData, why: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for kind, topic, fields, area_key, xy_key in (
            ("cop", PLATE_TOPIC, ("cop_x_m", "cop_y_m"), "cop_area_cm2", "cop_xy_m"),
            ("acc", IMU_TOPIC, ("acc_x_mps2", "acc_y_mps2"), "acc_area_cm2_s4", "acc_xy_mps2")):
        found = _ellipse_entry(trial, topic, fields, why, f"{kind}_sway")
        e, xy = found if found is not None else (None, None)
        out[area_key] = e.area * M2_TO_CM2 if e is not None else None
        out[f"{kind}_ellipse"] = _ellipse_dict(e) if e is not None else None
        out[xy_key] = xy
    return out


def _plate_arrays(trial: TrialData) -> dict[str, np.ndarray]:
    plate = trial.stream(PLATE_TOPIC)
    cols = {k: plate.column(k) for k in ("cop_x_m", "cop_y_m", "grf_x_n", "grf_z_n")}
    ok = np.all([np.isfinite(v) for v in cols.values()], axis=0) if len(plate) else \
        np.zeros(0, bool)
    return {k: v[ok] for k, v in cols.items()}


def psd_metrics(plate: dict[str, np.ndarray], why: dict[str, str]) -> dict[str, Any] | None:
    x, y = plate["cop_x_m"], plate["cop_y_m"]
    if len(x) < MIN_SAMPLES:
        why["cop_psd"] = f"{len(x)} valid {PLATE_TOPIC} samples (< {MIN_SAMPLES})"
        return None
    sx, sy = cop_psd(x, 100.0, fmax=10.0), cop_psd(y, 100.0, fmax=10.0)
    return {"frequencies_hz": [float(f) for f in sx.frequency_hz],
            "psd_ap_m2_per_hz": [float(p) for p in sx.psd],
            "psd_ml_m2_per_hz": [float(p) for p in sy.psd],
            "median_frequency_hz": _finite(spectral_descriptors(sx)["median_frequency_hz"]),
            "median_frequency_ml_hz": _finite(
                spectral_descriptors(sy)["median_frequency_hz"]),
            "resolution_hz": sx.resolution_hz}


def ip_metrics(plate: dict[str, np.ndarray], com_m: float,
               why: dict[str, str]) -> dict[str, Any] | None:
    n = len(plate["cop_x_m"])
    if n < MIN_SAMPLES:
        why["ip"] = f"{n} valid {PLATE_TOPIC} samples (< {MIN_SAMPLES})"
        return None
    # plate reading Fx = -grf_x (conventions: q = -grf_x / grf_z)
    trial = Trial(cop=plate["cop_x_m"], fx=-plate["grf_x_n"], fz=plate["grf_z_n"], fs=100.0)
    try:
        curve = ip_curve_bandpass(trial, com_m, PAPER_SETTINGS)
    except SignalError as exc:
        why["ip"] = str(exc)
        return None
    d = curve.to_dict()
    return {"frequencies_hz": d["frequency_hz"], "ip_ratio": d["ip_ratio"],
            "com_height_m": com_m, "crossover_hz": _finite(d["crossover_hz"]),
            "hfa_slope": _finite(d["hfa_slope"]),
            **{k: d[k] for k in ("crossover_reason", "hfa_reason") if k in d}}


def heart_metrics(trial: TrialData, why: dict[str, str]) -> dict[str, Any] | None:
    beats = trial.stream(BEAT_TOPIC)
    times = beats.column("beat_time_ns")
    times = np.unique(times[np.isfinite(times)]) / 1e9
    if len(times) < 3:
        why["heart"] = f"{len(times)} beats in {BEAT_TOPIC} (< 3)"
        return None
    s = heart_rate_summary(times)
    if s.mean_bpm is None:
        why["heart"] = s.reason or "no accepted beat interval"
    rel = times - trial.start_ns / 1e9
    ibi = np.diff(times)
    return {"mean_bpm": _finite(s.mean_bpm), "sd_bpm": _sd_bpm(ibi), "n_beats": s.n_beats,
            "n_rejected": s.n_rejected, "beat_times_s": [float(t) for t in rel[1:]],
            "bpm": [float(60.0 / i) for i in ibi]}


def _sd_bpm(ibi: np.ndarray) -> float | None:
    ok = ibi[(ibi > 0.3) & (ibi < 1.5)]
    return _finite(float(np.std(60.0 / ok, ddof=1))) if len(ok) >= 2 else None


def exo_metrics(trial: TrialData, why: dict[str, str]) -> dict[str, Any] | None:
    out: dict[str, Any] = {}
    trace: dict[str, Any] = {}
    for leg, topic in EXO_TOPICS.items():
        s = trial.stream(topic)
        tau = s.column("torque_measured_nm")
        ok = np.isfinite(tau)
        if not ok.any():
            continue
        t = tau[ok]
        out[leg] = {"rms_nm": float(np.sqrt(np.mean(t**2))), "peak_nm": float(np.max(np.abs(t))),
                    "mean_nm": float(np.mean(t)), "n": int(ok.sum())}
        if "torque_t_s" not in trace:
            trace["torque_t_s"] = _decimate(s.t_s[ok], 1000)
        trace[f"torque_{leg}_nm"] = _decimate(t, 1000)
    if not out:
        why["exo"] = "no exoskeleton telemetry in the trial"
        return None
    return {**out, **trace, "mode": trial.exo_mode}


def quality_metrics(trial: TrialData, session: SessionData) -> dict[str, Any]:
    streams: dict[str, Any] = {}
    gaps = 0
    bad = 0
    dur = max(trial.duration_s, 1e-9)
    for topic, rate in EXPECTED_RATES_HZ.items():
        if not trial.recorded(topic):
            continue
        s = trial.stream(topic)
        limit = max(GAP_PERIODS / rate, GAP_MIN_S)
        n_gaps = int(np.sum(np.diff(s.publish_ns) > limit * 1e9)) if len(s) > 1 else 0
        gaps += n_gaps
        bad += s.bad_payloads
        streams[topic] = {"count": len(s), "rate_hz": len(s) / dur, "expected_hz": rate,
                          "gaps": n_gaps, "max_gap_s": _finite(s.max_gap_s())}
    pauses = sum(1 for e in trial.events if e.get("kind") == "pause")
    return {"gaps": gaps, "drops": _drops(session.health, trial.start_ns, trial.stop_ns),
            "pauses": pauses, "interrupted": trial.status != "completed",
            "bad_messages": bad, "streams": streams}


def _drops(health: list[dict[str, Any]], start_ns: int, stop_ns: int) -> int:
    """Recorder drops during ``[start, stop)``: growth of the ``dropped`` counters."""
    def total(snapshot: dict[str, Any]) -> int:
        topics = snapshot.get("topics") or {}
        return sum(int(v.get("dropped", 0) or 0) for v in topics.values() if isinstance(v, dict))

    before = [h for h in health if int(h.get("time_ns", 0)) <= start_ns]
    after = [h for h in health if int(h.get("time_ns", 0)) >= stop_ns]
    during = [h for h in health if start_ns < int(h.get("time_ns", 0)) < stop_ns]
    first = total(before[-1]) if before else 0
    last_snap = after[0] if after else (during[-1] if during else None)
    return max(0, total(last_snap) - first) if last_snap else 0


def trial_metrics(trial: TrialData, session: SessionData, *, out_dir: Path | None = None,
                  com_m: float | None = None) -> dict[str, Any]:
    """All metrics of one trial as a JSON-ready dict (see the module docstring)."""
    why: dict[str, str] = {}
    com = com_m if com_m is not None else com_height_m(session.gait)
    plate = _plate_arrays(trial)
    row: dict[str, Any] = {
        "index": trial.index, "protocol": trial.protocol, "toi": trial.toi, "case": trial.case,
        "task": "welding" if trial.welding else "balance", "elevation": trial.elevation,
        "exo_mode": trial.exo_mode, "workpiece": trial.workpiece, "status": trial.status,
        "reason": trial.reason, "attempt": trial.attempt, "start_s": trial.start_s,
        "duration_s": trial.duration_s, "planned_s": trial.planned_s,
        "quality": quality_metrics(trial, session),
        "sway": sway_metrics(trial, why),
        "cop_psd": psd_metrics(plate, why),
        "ip": ip_metrics(plate, com, why),
        "heart": heart_metrics(trial, why),
        "exo": exo_metrics(trial, why),
        "weld": None,
    }
    if trial.welding:
        from replay.weld_trial import weld_metrics

        row["weld"] = weld_metrics(trial, out_dir, why)
    row["not_computed"] = why
    return row


def flat_row(session: SessionData, m: dict[str, Any]) -> dict[str, Any]:
    """One row of the per-trial table (``trials.csv``, the study statistics' input)."""
    sway, ip, heart, exo, weld = (m.get(k) or {} for k in ("sway", "ip", "heart", "exo", "weld"))
    rms = [exo[leg]["rms_nm"] for leg in ("left", "right") if leg in exo]
    return {
        "subject": session.subject, "gait": session.gait, "session": session.path.stem,
        "protocol": m["protocol"], "toi": m["toi"], "case": m["case"], "index": m["index"],
        "attempt": m["attempt"], "status": m["status"], "duration_s": round(m["duration_s"], 3),
        "cop_sway_area_cm2": sway.get("cop_area_cm2"),
        "acc_area_cm2_s4": sway.get("acc_area_cm2_s4"),
        "cf_hz": ip.get("crossover_hz"), "hfa_slope": ip.get("hfa_slope"),
        "cop_median_hz": (m.get("cop_psd") or {}).get("median_frequency_hz"),
        "hr_mean_bpm": heart.get("mean_bpm"),
        "weld_accuracy": weld.get("accuracy"), "weld_precision": weld.get("precision"),
        "weld_completion_pct": weld.get("completion_pct"),
        "exo_torque_rms_nm": float(np.mean(rms)) if rms else None,
        "gaps": m["quality"]["gaps"], "drops": m["quality"]["drops"],
        "pauses": m["quality"]["pauses"],
    }
