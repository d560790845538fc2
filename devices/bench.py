"""Throughput benchmarks of the device codecs, for the project's benchmark runner.

Each function builds its own synthetic input (not timed), runs the measured step a few
times and returns the best run, which is the least disturbed by other load on the machine.
"""

from __future__ import annotations

import time

from devices.heart.beats import detect_beats, synthetic_ppg
from devices.imu.lpbus import DataFormat, Generation, ImuSample, LpbusParser, encode_imu_frame

__all__ = ["TYPICAL_V1_MASK", "bench_beat_detection", "bench_lpbus_parser", "typical_lpbus_stream"]

TYPICAL_V1_MASK = sum(1 << bit for bit in (0, 1, 3, 5, 7, 8, 9, 11, 12, 16))
"""Transmit mask of the reference LPMS-CU3 capture: accRaw, accCal, gyr1 raw/bias/align,
magRaw, magCal, quat, euler, temperature (120-byte payload, 131-byte frames)."""


def typical_lpbus_stream(n_frames: int) -> bytes:
    """``n_frames`` consecutive 100 Hz data frames in the CU3 capture layout, bytes."""
    data_format = DataFormat(Generation.V1, TYPICAL_V1_MASK)
    frames = []
    for index in range(n_frames):
        phase = 1e-3 * index
        sample = ImuSample(
            timestamp_ticks=5 * index,
            timestamp_s=0.01 * index,
            acc_raw_mps2=(0.3 + phase, -9.9, 0.01),
            acc_cal_mps2=(0.29 + phase, -9.81, 0.0),
            gyr1_raw_rads=(0.01, -0.02, phase),
            gyr1_bias_cal_rads=(0.011, -0.021, phase),
            gyr1_align_cal_rads=(0.012, -0.022, phase),
            mag_raw_t=(12e-6, 8.9e-6, 25.9e-6),
            mag_cal_t=(12.1e-6, 9.0e-6, 26.0e-6),
            quat_wxyz=(0.99, 0.01, -0.1, phase),
            euler_rad=(0.02, -0.2, phase),
            temperature_c=34.0,
        )
        frames.append(encode_imu_frame(sample, data_format))
    return b"".join(frames)


def bench_lpbus_parser(n_frames: int = 100_000, chunk_size: int = 4096, repeats: int = 3) -> float:
    """Parser throughput on a stream of typical data frames, frames/s (best of ``repeats``).

    Parameters
    ----------
    n_frames : int
        Frames in the stream.
    chunk_size : int
        Bytes per ``feed`` call (a typical serial read size).
    repeats : int
        Timed runs.
    """
    stream = typical_lpbus_stream(n_frames)
    chunks = [stream[start : start + chunk_size] for start in range(0, len(stream), chunk_size)]
    best = float("inf")
    for _ in range(repeats):
        parser = LpbusParser()
        begin = time.perf_counter()
        for chunk in chunks:
            parser.feed(chunk)
        elapsed = time.perf_counter() - begin
        if parser.good_frames != n_frames:
            raise RuntimeError(f"parser found {parser.good_frames} of {n_frames} frames")
        best = min(best, elapsed)
    return n_frames / best


def bench_beat_detection(duration_s: float = 3600.0, fs: float = 500.0, repeats: int = 3) -> float:
    """Seconds to detect the beats of ``duration_s`` of PPG at ``fs`` (best of ``repeats``).

    Parameters
    ----------
    duration_s : float
        Signal length, s (default one hour).
    fs : float
        Sampling rate, Hz.
    repeats : int
        Timed runs.
    """
    signal, _ = synthetic_ppg(duration_s, fs, 75.0, noise_std=0.1, seed=0)
    best = float("inf")
    for _ in range(repeats):
        begin = time.perf_counter()
        detect_beats(signal, fs)
        best = min(best, time.perf_counter() - begin)
    return best
