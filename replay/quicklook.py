"""A first per-trial look at a recorded session (the full scoring is ``replay``'s job).

For every completed trial (cut by the protocol markers): the 95 % COP sway ellipse area, the
IP curve's crossover frequency and HFA slope from the 100 Hz force-plate stream, the COP median
frequency, the mean heart rate from the host-detected beats and the exoskeleton torque.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from replay.analysis.heart import heart_rate_summary
from replay.analysis.ip import PAPER_SETTINGS, SignalError, Trial, ip_curve_bandpass
from replay.analysis.psd import cop_psd, spectral_descriptors
from replay.analysis.sway import cop_sway_area_cm2
from replay.io.mcap_file import load_session

COM_HEIGHT_M = {"stance": 0.56 * 1.75, "kneeling": 0.687}


def _window(messages: list, start: int, stop: int) -> list:
    return [m for m in messages if start <= m[0] < stop]


def trial_windows(data: Any) -> list[dict[str, Any]]:
    """Completed trials with their start/stop log times (ns)."""
    out, open_ = [], {}
    for t, _, m in data.messages.get("/protocol/markers", []):
        if m.get("kind") == "toi_start":
            open_[m["index"]] = (t, m)
        elif m.get("kind") == "toi_stop" and m.get("status") == "completed":
            start = open_.pop(m["index"], None)
            if start:
                out.append({**start[1], "start_ns": start[0], "stop_ns": t})
    return sorted(out, key=lambda w: w["start_ns"])


def quicklook(path: Path | str) -> list[dict[str, Any]]:
    data = load_session(path)
    gait = data.metadata.get("session", {}).get("gait", "stance")
    rows = []
    for w in trial_windows(data):
        row: dict[str, Any] = {"index": w["index"], "toi": w["toi"], "case": w["case"]}
        plate = _window(data.messages.get("/forceplate/wrench_100hz", []), w["start_ns"],
                        w["stop_ns"])
        if len(plate) > 50:
            x = np.array([m[2]["cop_x_m"] for m in plate], dtype=float)
            y = np.array([m[2]["cop_y_m"] for m in plate], dtype=float)
            fx = -np.array([m[2]["grf_x_n"] for m in plate], dtype=float)
            fz = np.array([m[2]["grf_z_n"] for m in plate], dtype=float)
            row["sway_cm2"] = cop_sway_area_cm2(x, y)
            row["cop_median_hz"] = spectral_descriptors(cop_psd(x, 100.0))["median_frequency_hz"]
            try:
                curve = ip_curve_bandpass(Trial(cop=x, fx=fx, fz=fz, fs=100.0),
                                          COM_HEIGHT_M.get(gait, 0.98), PAPER_SETTINGS)
                row["cf_hz"] = curve.crossover().frequency_hz
                row["hfa"] = curve.hfa().slope
            except SignalError as exc:
                row["ip_error"] = str(exc)
        beats = _window(data.messages.get("/heart/beat", []), w["start_ns"], w["stop_ns"])
        times = [m[2]["beat_time_ns"] / 1e9 for m in beats if "beat_time_ns" in m[2]]
        if len(times) >= 3:
            row["hr_bpm"] = heart_rate_summary(np.array(sorted(set(times)))).mean_bpm
        exo = _window(data.messages.get("/exo/telemetry_left", []), w["start_ns"], w["stop_ns"])
        if exo:
            tau = np.array([m[2].get("torque_measured_nm", 0.0) for m in exo], dtype=float)
            row["exo_rms_nm"] = float(np.sqrt(np.mean(tau**2)))
        rows.append(row)
    return rows


def format_rows(rows: list[dict[str, Any]]) -> str:
    def f(v: Any, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    lines = [f"{'#':>2} {'TOI':>3} {'case':<13}{'sway cm2':>9}{'CF Hz':>7}{'HFA':>8}"
             f"{'COP f50':>8}{'HR':>6}{'exo Nm':>8}"]
    for r in rows:
        lines.append(f"{r['index']:>2} {r['toi']:>3} {r['case']:<13}"
                     f"{f(r.get('sway_cm2'), '.2f'):>9}{f(r.get('cf_hz'), '.2f'):>7}"
                     f"{f(r.get('hfa'), '.3f'):>8}{f(r.get('cop_median_hz'), '.2f'):>8}"
                     f"{f(r.get('hr_bpm'), '.0f'):>6}{f(r.get('exo_rms_nm'), '.2f'):>8}")
    return "\n".join(lines)
