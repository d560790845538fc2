"""Synthetic session recordings with known answers, written by the real recorder.

The streams are built so that every score has an analytic value:

* COP ``x = z_IP q`` with ``q = F_x / F_z`` of the plate reading: every IP band gives exactly
  ``z_IP / z_COM``;
* COP x and y independent Gaussian (SDs ``sx``, ``sy``): the 95 % prediction ellipse area
  tends to ``pi chi2_95(2) sx sy``;
* beats exactly every ``ibi_s``: heart rate ``60 / ibi_s``;
* constant exoskeleton torques: RMS = |tau|, mean = tau;
* welding trials ink exactly the first half of the straight seam: completion 50 %.

Only the stdlib, numpy, scenes_spec and the runtime recorder are used (a real MCAP file with
the recorder's channels, metadata and health snapshots).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime.recorder import SessionRecorder
from scenes_spec.keys import MARKERS_TOPIC

T0_NS = 1_800_000_000_000_000_000


@dataclass
class SyntheticSpec:
    subject: str = "S07"
    gait: str = "stance"
    trial_s: float = 20.0
    tois: tuple[int, ...] = (1, 2, 5, 6)
    z_ip_ratio: float = 0.8
    com_m: float = 0.9
    sx_m: float = 0.004
    sy_m: float = 0.002
    ibi_s: float = 0.8
    torque_nm: tuple[float, float] = (5.0, -3.0)
    weld_fraction: float = 0.5
    seed: int = 3
    interrupt_last: bool = False
    #: also write the raw 1 kHz plate and 500 Hz PPG streams (file size of a real session)
    raw_streams: bool = False
    extra_markers: list[dict] = field(default_factory=list)


CASES = {1: "LE", 2: "HE", 3: "LE+Exo", 4: "HE+Exo", 5: "LE", 6: "HE", 7: "LE+Exo", 8: "HE+Exo"}


def _trial_fields(index: int, toi: int) -> dict:
    welding = toi >= 5
    return {"index": index, "protocol": "B" if welding else "A", "toi": toi,
            "case": CASES[toi], "elevation": "HE" if "HE" in CASES[toi] else "LE",
            "scene": "welding" if welding else "balance",
            "task": "welding" if welding else "none",
            "workpiece": "butt_straight" if welding else None,
            "exo_mode": "stiffness" if "Exo" in CASES[toi] else "off", "duration_s": 20.0}


class _DirectWriter:
    """The recorder's file layout (JSON channels, zstd chunks, ``session`` metadata) written
    straight through ``mcap``'s writer: for large benchmark sessions, 10x faster."""

    def __init__(self, path: Path) -> None:
        from mcap.writer import CompressionType, Writer

        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="exolab", library="exolab-tests")
        self._channels: dict[str, int] = {}

    def start(self, metadata: dict) -> None:
        self._writer.add_metadata("session", {k: str(v) for k, v in metadata.items()})

    def write(self, topic: str, msg: dict, *, log_time_ns: int, publish_time_ns: int) -> bool:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channels[topic] = self._writer.register_channel(topic, "json", 0)
        self._writer.add_message(cid, log_time_ns, json.dumps(msg, separators=(",", ":"))
                                 .encode(), publish_time_ns)
        return True

    def close(self) -> None:
        self._writer.finish()
        self._file.close()


def _put(rec: SessionRecorder | _DirectWriter, topic: str, msg: dict, t_ns: int) -> None:
    while not rec.write(topic, msg, log_time_ns=t_ns, publish_time_ns=t_ns):
        import time

        time.sleep(0.001)


def write_session(path: Path, spec: SyntheticSpec | None = None, *,
                  direct: bool = False) -> Path:
    """Write a synthetic session to ``path`` with the runtime recorder (``direct``: with the
    mcap writer itself, much faster for benchmark-sized sessions); returns the path."""
    from scenes_spec.workpieces import get_workpiece

    spec = spec or SyntheticSpec()
    rng = np.random.default_rng(spec.seed)
    rec: SessionRecorder | _DirectWriter = (
        _DirectWriter(path) if direct else SessionRecorder(path, health_interval_s=0.0,
                                                           fsync=False))
    rec.start({"subject": spec.subject, "gait": spec.gait, "protocols": "A,B",
               "seed": spec.seed})
    t = T0_NS
    _put(rec, MARKERS_TOPIC, {"kind": "session_start", "subject": spec.subject,
                              "gait": spec.gait, "seed": spec.seed,
                              "trials": len(spec.tois), "resumed": False}, t)
    for m in spec.extra_markers:
        t += 1_000_000
        _put(rec, MARKERS_TOPIC, m, t)
    n = round(spec.trial_s * 100)
    for i, toi in enumerate(spec.tois, start=1):
        fields = _trial_fields(i, toi)
        fields["duration_s"] = spec.trial_s
        start = t + 2_000_000_000
        _put(rec, MARKERS_TOPIC, {"kind": "trial_setup", **fields}, start - 1_000_000_000)
        _put(rec, MARKERS_TOPIC, {"kind": "toi_start", **fields, "start_ns": start}, start)
        # plate: q filtered noise, COP x = z_IP q exactly, y independent
        q = np.convolve(rng.normal(0, 1, n + 50), np.ones(10) / 10, "same")[25:25 + n]
        q = q / q.std() * (spec.sx_m / (spec.z_ip_ratio * spec.com_m))
        fz = 700.0 + rng.normal(0, 2.0, n)
        x = spec.z_ip_ratio * spec.com_m * q
        y = rng.normal(0, spec.sy_m, n)
        acc = rng.normal(0, 0.05, (n, 2))
        for k in range(n):
            tk = start + k * 10_000_000
            _put(rec, "/forceplate/wrench_100hz", {
                "frame_counter": k * 10, "grf_x_n": float(-q[k] * fz[k]), "grf_y_n": 0.0,
                "grf_z_n": float(fz[k]), "cop_x_m": float(x[k]), "cop_y_m": float(y[k]),
                "free_moment_nm": 0.0, "loaded": True, "counter": k * 10}, tk)
            _put(rec, "/imu/imu", {"acc_x_mps2": float(acc[k, 0]),
                                   "acc_y_mps2": float(acc[k, 1]), "acc_z_mps2": 9.81,
                                   "counter": k}, tk + 3_000_000)
            for leg, tau in zip(("left", "right"), spec.torque_nm, strict=True):
                for h in range(2):
                    _put(rec, f"/exo/telemetry_{leg}", {
                        "leg": leg, "torque_measured_nm": tau, "torque_commanded_nm": tau,
                        "knee_angle_rad": 0.0, "counter": 2 * k + h},
                        tk + h * 5_000_000 + 1_000_000)
        if spec.raw_streams:
            for k in range(n * 10):
                tk = start + k * 1_000_000
                j = k // 10
                _put(rec, "/forceplate/wrench", {
                    "frame_counter": k, "device_time_ns": tk, "aux": 0, "sync": 0,
                    "fx_plate_n": float(q[j] * fz[j]), "fy_plate_n": 0.0,
                    "fz_plate_n": float(fz[j]), "mx_plate_nm": 0.0, "my_plate_nm": 0.0,
                    "mz_plate_nm": 0.0, "grf_x_n": float(-q[j] * fz[j]), "grf_y_n": 0.0,
                    "grf_z_n": float(fz[j]), "cop_x_m": float(x[j]), "cop_y_m": float(y[j]),
                    "loaded": True, "counter": k}, tk)
                if k % 2 == 0:
                    _put(rec, "/heart/ppg", {"signal_counts": 512 + k % 97,
                                             "sample_index": k // 2, "counter": k // 2},
                         tk + 200_000)
        beat = start + 100_000_000
        while beat < start + n * 10_000_000:
            _put(rec, "/heart/beat", {"beat_time_ns": beat, "ibi_s": spec.ibi_s,
                                      "bpm": 60 / spec.ibi_s}, beat + 50_000_000)
            beat += round(spec.ibi_s * 1e9)
        if fields["scene"] == "welding":
            wp = get_workpiece("butt_straight")
            (u0, v0), (u1, v1) = wp.seam[0], wp.seam[-1]
            steps = 40
            for s in range(steps):
                a = spec.weld_fraction * s / steps
                b = spec.weld_fraction * (s + 1) / steps
                _put(rec, "/vr/ink", {
                    "counter": s, "device_time_ns": start + s * 10_000_000,
                    "workpiece": wp.id, "stroke": 0, "gun_counter": s,
                    "u0_m": u0 + a * (u1 - u0), "v0_m": v0 + a * (v1 - v0),
                    "u1_m": u0 + b * (u1 - u0), "v1_m": v0 + b * (v1 - v0),
                    "radius_m": wp.ink_radius_m}, start + s * 10_000_000 + 1)
        stop = start + n * 10_000_000
        last = spec.interrupt_last and i == len(spec.tois)
        if last:
            _put(rec, MARKERS_TOPIC, {"kind": "pause", "reason": "forceplate unloaded",
                                      "source": "safety", "trial": i}, stop - 5_000_000_000)
        _put(rec, MARKERS_TOPIC, {"kind": "toi_stop", **fields,
                                  "status": "interrupted" if last else "completed",
                                  **({"reason": "pause"} if last else {}), "stop_ns": stop},
             stop)
        t = stop
    _put(rec, MARKERS_TOPIC, {"kind": "session_end", "completed": list(range(1, 5))}, t + 1)
    rec.close()
    return path


def expected(spec: SyntheticSpec) -> dict:
    """The analytic answers for ``spec`` (see the module docstring)."""
    return {"ip_height_m": spec.z_ip_ratio * spec.com_m, "hr_bpm": 60 / spec.ibi_s,
            "torque_rms": tuple(abs(v) for v in spec.torque_nm), "completion_pct": 50.0,
            "sway_cm2": np.pi * 5.991464547107979 * spec.sx_m * spec.sy_m * 1e4}


if __name__ == "__main__":  # pragma: no cover - manual use
    import sys

    p = write_session(Path(sys.argv[1]))
    print(json.dumps({"written": str(p)}))
