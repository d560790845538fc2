"""exolab benchmarks: ``make bench`` prints each figure beside its target.

Each benchmark reports the median of several repetitions after one warm-up call (imports and
caches are not counted), wall-clock time on this machine. These are measurements, not tests:
the script never fails on a missed target, it marks it.

Usage: ``python -m benchmarks.run [--only SUBSTRING] [--json FILE]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REFERENCE = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "data"
MATLAB_REPORTED_FIT_S = 30 * 60.0  # "over 30 min" for the same grid in MATLAB
DEVICE_SOAK_S = float(os.environ.get("EXOLAB_BENCH_SOAK_S", "60"))


@dataclass
class Figure:
    name: str
    value: float
    unit: str
    target: float
    better: str  # "lower" or "higher"
    note: str = ""

    @property
    def ok(self) -> bool:
        return self.value <= self.target if self.better == "lower" else self.value >= self.target

    def line(self) -> str:
        sign = "<=" if self.better == "lower" else ">="
        mark = "ok  " if self.ok else "MISS"
        return (f"{mark} {self.name:<58} {self.value:>12.4g} {self.unit:<8} "
                f"(target {sign} {self.target:g} {self.unit}) {self.note}")


def median_time(fn: Callable[[], object], repeat: int) -> float:
    """Median wall time [s] of ``repeat`` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


# ----------------------------------------------------------------------------- science core
def bench_ip_from_data() -> Figure:
    from biomech.ipmodel import ModelSpec
    from biomech.lqr import paper_R
    from biomech.presets import body_model
    from biomech.simulate import simulate_linear
    from replay.analysis.ip import PAPER_SETTINGS, Trial, ip_curve_bandpass

    body = body_model("stance-tip")
    sim = simulate_linear(ModelSpec(body, R=paper_R(1e6, [0.2, 0.1, 0.3]), noise=[1, 1, 1]),
                          duration_s=60.0, trials=1, seed=1)
    trial = Trial(cop=sim.cop[0], fx=-sim.fx[0], fz=sim.fz[0], fs=100.0)
    t = median_time(lambda: ip_curve_bandpass(trial, body.com_height, PAPER_SETTINGS), 50)
    return Figure("IP from data, 60 s at 100 Hz, 38 bands (paper settings)", t * 1e3, "ms", 5.0,
                  "lower", "Parseval engine")


def bench_ip_from_data_filtfilt() -> Figure:
    from dataclasses import replace

    from replay.analysis.ip import PAPER_SETTINGS, Trial, ip_curve_bandpass

    rng = np.random.default_rng(0)
    q = np.cumsum(rng.normal(size=6000)) * 1e-4
    trial = Trial(cop=1.1 * q + rng.normal(size=6000) * 1e-5, fx=q * 700.0,
                  fz=np.full(6000, 700.0), fs=100.0)
    settings = replace(PAPER_SETTINGS, engine="filtfilt")
    t = median_time(lambda: ip_curve_bandpass(trial, 1.0, settings), 10)
    return Figure("  same, time-domain filtfilt engine (for comparison)", t * 1e3, "ms", 50.0,
                  "lower", "informative")


def bench_model_ip() -> list[Figure]:
    from biomech.ipmodel import ModelSpec, model_ip_curve
    from biomech.lqr import paper_R
    from biomech.presets import body_model, default_exo_law

    figures = []
    for name, beta in (("stance-tip", [0.2, 0.1, 0.3]), ("kneel-dip", [0.5, 2.0])):
        body = body_model(name)
        spec = ModelSpec(body, R=paper_R(1e6, beta), noise=[1.0] * body.n,
                         exo=default_exo_law(body))
        t = median_time(lambda spec=spec: model_ip_curve(spec), 300)
        figures.append(Figure(f"Closed-form model IP, 38 bands, with LQR solve ({name})",
                              t * 1e3, "ms", 1.0, "lower"))
    return figures


def bench_published_fit() -> list[Figure]:
    from biomech.fit import fit_shiozawa
    from biomech.presets import body_model

    summary = REFERENCE / "dossantos2017" / "bestfit_summary.json"
    if not summary.exists():
        return [Figure("Published fit grid (skipped: ../shared absent)", float("nan"), "s", 2.0,
                       "lower")]
    ref = json.loads(summary.read_text())
    body = body_model("ankle-hip-dip", mass_kg=68.7, height_m=1.61)
    t = median_time(lambda: fit_shiozawa(body, ref["frequency_hz"], ref["target_ip_ratio"],
                                         grid=ref["grid"]), 5)
    points = 32 * 36 * 21
    return [
        Figure(f"Published fit grid ({points} points)", t, "s", 2.0, "lower",
               f"{MATLAB_REPORTED_FIT_S / t:,.0f}x faster than the reported 30 min MATLAB run"),
        fit_peak_memory(),
    ]


def fit_peak_memory() -> Figure:
    """Peak RSS of a fresh process that runs the published fit (interpreter included)."""
    code = (
        "import json,resource;from pathlib import Path;"
        "from biomech.fit import fit_shiozawa;from biomech.presets import body_model;"
        f"ref=json.loads(Path({str(REFERENCE / 'dossantos2017' / 'bestfit_summary.json')!r})"
        ".read_text());"
        "b=body_model('ankle-hip-dip',mass_kg=68.7,height_m=1.61);"
        "fit_shiozawa(b,ref['frequency_hz'],ref['target_ip_ratio'],grid=ref['grid']);"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    mb = int(out.stdout.strip()) / 1024
    return Figure("Peak memory of the fit (whole process RSS)", mb, "MB", 500.0, "lower")


def bench_monte_carlo() -> Figure:
    from biomech.ipmodel import ModelSpec
    from biomech.lqr import paper_R
    from biomech.presets import TABLE6_STANCE, body_model, default_exo_law
    from biomech.simulate import simulate_linear

    body = body_model("stance-tip")
    p = TABLE6_STANCE[3]
    spec = ModelSpec(body, R=paper_R(p.alpha, p.beta), noise=p.sigma, exo=default_exo_law(body))
    t = median_time(lambda: simulate_linear(spec, duration_s=50.0, fs=100.0, trials=30, seed=1),
                    10)
    return Figure("Monte-Carlo 30 trials x 50 s at 100 Hz, TIP with exoskeleton", t * 1e3, "ms",
                  100.0, "lower")


# ----------------------------------------------------------------------------- devices
def bench_devices() -> list[Figure]:
    try:
        from devices import bench as device_bench
    except ImportError:
        return []
    figures = []
    if hasattr(device_bench, "bench_lpbus_parser"):
        figures.append(Figure("LP-BUS parser", device_bench.bench_lpbus_parser(), "frames/s",
                              200_000, "higher"))
    if hasattr(device_bench, "bench_beat_detection"):
        figures.append(Figure("Beat detection, 1 h of 500 Hz PPG",
                              device_bench.bench_beat_detection(), "s", 1.0, "lower"))
    from devices.exo.bench import bench_twin_loop
    from devices.forceplate.bench import bench_twin_driver

    loop = bench_twin_loop(duration_s=DEVICE_SOAK_S)
    figures.append(Figure(f"Exoskeleton twin loop 500 Hz, p99 period error ({DEVICE_SOAK_S:g} s)",
                          loop["p99_ms"], "ms", 1.0, "lower",
                          f"max {loop['max_ms']:.1f} ms, missed {loop['missed_ticks']} ticks"))
    plate = bench_twin_driver(rate_hz=1000, duration_s=DEVICE_SOAK_S)
    figures.append(Figure(f"Force plate twin -> driver 1000 Hz, {DEVICE_SOAK_S:g} s: drops",
                          plate["drops"], "frames", 0, "lower",
                          f"{plate['frames_received']} received, {plate['gaps']} gaps, max "
                          f"latency {plate['max_latency_ms']:.1f} ms"))
    return figures


def _rows_to_figures(rows: list[tuple[str, float, str]]) -> list[Figure]:
    """``(name, seconds, "<= X s" | "info")`` rows of the replay benchmarks as Figures."""
    out = []
    for name, value, target in rows:
        text = target.strip()
        if text.startswith("<="):
            parts = text[2:].split()
            unit = parts[1] if len(parts) > 1 else "s"
            out.append(Figure(name, value, unit, float(parts[0]), "lower"))
        else:
            out.append(Figure(name, value, "s", float("inf"), "lower", note=text))
    return out


def bench_weld() -> list[Figure]:
    from benchmarks import weld_bench

    return _rows_to_figures(weld_bench.run())


def bench_study_statistics() -> list[Figure]:
    from benchmarks import study_bench

    return _rows_to_figures(study_bench.run())


def bench_scoring() -> list[Figure]:
    """Score the demo session (<= 10 s) and a 16-session study (<= 60 s) on 2 processes."""
    from benchmarks import scoring_bench

    return _rows_to_figures(scoring_bench.run())


BENCHMARKS: list[Callable[[], Figure | list[Figure]]] = [
    bench_ip_from_data,
    bench_ip_from_data_filtfilt,
    bench_model_ip,
    bench_published_fit,
    bench_monte_carlo,
    bench_devices,
    bench_weld,
    bench_study_statistics,
    bench_scoring,
]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="", help="run benchmarks whose function name has this")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    figures: list[Figure] = []
    for bench in BENCHMARKS:
        if args.only and args.only not in bench.__name__:
            continue
        result = bench()
        for fig in result if isinstance(result, list) else [result]:
            print(fig.line(), flush=True)
            figures.append(fig)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"(benchmark process peak RSS {rss:.0f} MB)")
    if args.json:
        args.json.write_text(json.dumps([f.__dict__ | {"ok": f.ok} for f in figures], indent=1))
    return 0



def bench_recorder_realtime() -> list[Figure]:
    """Real time, force plate at 1000 Hz and every other twin streaming, for RECORDER_SOAK_S.

    The device services run in their own process (as on a rig); this process is the
    recorder: Zenoh subscription, decoding, the MCAP writer thread. Its CPU is this process's
    CPU time over the soak. Latency: each message's log time (the driver's host receive time)
    to the moment its chunk was flushed to the file.
    """
    import statistics as st
    import tempfile
    import time as _time

    import runtime.session as session_mod
    from devices.core import ScaledClock
    from protocols.schedule import subject_schedule
    from runtime.bus import Bus
    from runtime.recorder import SessionRecorder
    from runtime.session import RunOptions

    soak = float(os.environ.get("EXOLAB_BENCH_RECORDER_S", "600"))
    clock = ScaledClock(1.0)
    schedule = subject_schedule("S01", "stance", "A", seed=1)
    proc, info = session_mod._start_device_process(RunOptions(twin=True), clock, schedule)
    try:
        bus = Bus(connect=[info["port"], info["vr_port"]], clock=clock)
        path = Path(tempfile.mkdtemp()) / "bench.mcap"
        rec = SessionRecorder(path, clock=clock.now_ns, flush_interval_s=0.025)
        rec.start({"bench": True})
        rec.track_latency()
        bus.add_sink(lambda m: rec.write_raw(m.topic, m.payload, log_time_ns=m.log_time_ns,
                                             publish_time_ns=m.publish_time_ns))
        _time.sleep(2.0)
        c0 = os.times()
        t0 = _time.monotonic()
        n0 = bus.received
        rec.stats.write_latency_ns.clear()
        _time.sleep(soak)
        c1 = os.times()
        wall = _time.monotonic() - t0
        received = bus.received - n0
        lat = sorted(rec.stats.write_latency_ns)
        bus.close()
        rec.close()
    finally:
        session_mod._stop_device_process(proc)
    cpu = (c1.user + c1.system - c0.user - c0.system) / wall * 100
    drops = sum(c.dropped for c in rec.stats.topics.values()) + bus.dropped
    p99 = lat[int(0.99 * (len(lat) - 1))] / 1e6 if lat else float("nan")
    return [
        Figure(f"Recorder CPU, real time, all streams ({soak:g} s, {received / wall:.0f} msg/s)",
               cpu, "% core", 25.0, "lower"),
        Figure("Sample-to-disk latency p99 (log time -> chunk flushed)", p99, "ms", 50.0,
               "lower", f"median {st.median(lat) / 1e6 if lat else float('nan'):.1f} ms"),
        Figure("Recorder drops over the soak", drops, "msgs", 0, "lower"),
    ]


BENCHMARKS.append(bench_recorder_realtime)


if __name__ == "__main__":
    raise SystemExit(main())
