"""Force-plate throughput benchmarks: the parser alone, and twin -> TCP -> driver end to end.

Targets: the parser >= 100k frames/s (1000 Hz with a 100x margin); the twin and driver at
1000 Hz for 60 s with no drops (``frames_received == frames_sent``, no counter gaps), also
on a :class:`~devices.core.ScaledClock` running 8x faster (dry runs at ``--speed``), where the
pair should use well under half a core (``cpu_s_per_sim_s * speed``).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from devices.core import DEFAULT_CLOCK, Clock, FaultPlan, Sample
from devices.forceplate.codec import FrameParser
from devices.forceplate.driver import ForcePlateDriver
from devices.forceplate.state import PlateState
from devices.forceplate.twin import ForcePlateTwin
from scenes_spec.forceplate_wire import encode_data

__all__ = ["bench_parser", "bench_twin_driver", "typical_stream"]


def typical_stream(n_frames: int, rate_hz: float = 1000.0) -> bytes:
    """``n_frames`` consecutive DATA frames of a standing subject, bytes."""
    period = int(1e9 / rate_hz)
    rng = np.random.default_rng(0)
    w = np.array([4.0, -1.5, 667.0, -2.0, 25.0, 0.3]) + rng.normal(0, 0.5, (n_frames, 6))
    return b"".join(encode_data(i, i * period, row) for i, row in enumerate(w.tolist()))


def bench_parser(n_frames: int = 100_000, chunk_size: int = 4096, repeats: int = 3) -> float:
    """Parser throughput, frames/s (best of ``repeats``), feeding ``chunk_size``-byte reads."""
    stream = typical_stream(n_frames)
    chunks = [stream[i : i + chunk_size] for i in range(0, len(stream), chunk_size)]
    best = float("inf")
    for _ in range(repeats):
        parser = FrameParser()
        begin = time.perf_counter()
        for chunk in chunks:
            parser.feed(chunk)
        best = min(best, time.perf_counter() - begin)
        if parser.data_frames != n_frames:
            raise RuntimeError(f"parser found {parser.data_frames} of {n_frames} frames")
    return n_frames / best


def bench_twin_driver(rate_hz: float = 1000.0, duration_s: float = 60.0, *,
                      surface_offset_m: float = 0.015, faults: FaultPlan | None = None,
                      seed: int = 0, clock: Clock | None = None,
                      send_block_s: float = 0.01) -> dict[str, Any]:
    """Run a twin and a driver over loopback TCP for ``duration_s``; count and time frames.

    ``duration_s`` is clock time: with ``clock = ScaledClock(8)`` a 60 s run takes 7.5 s.
    ``send_block_s`` is the twin's option (0: one write per frame).

    Returns
    -------
    dict
        ``frames_sent`` (by the twin), ``frames_received`` (wrench samples), ``drops``
        (sent - received), ``gaps`` and ``missed`` (counter discontinuities seen by the
        driver), ``bad_frames``, ``skipped_bytes``, ``measured_rate_hz`` (received frames
        over receive time), latency from each frame's scheduled send time to its receive
        time (``max_latency_ms``, ``p99_latency_ms``, ``mean_latency_ms``),
        ``decimated_frames``, ``log_times_monotonic`` (the wrench log times never decrease),
        the wall time, the clock ``speed`` and the CPU time of the whole process (twin and
        driver threads) while streaming: ``cpu_s_per_sim_s`` (CPU seconds per second of
        clock time) and ``cpu_cores`` (CPU seconds per wall second).
    """
    clock = clock or DEFAULT_CLOCK
    twin = ForcePlateTwin(rate_hz=rate_hz, surface_offset_m=surface_offset_m, seed=seed,
                          faults=faults, status_step_s=0.005, autozero=False, clock=clock,
                          send_block_s=send_block_s)
    latencies: list[int] = []
    log_times: list[int] = []
    decimated = [0]
    lock = threading.Lock()

    def sink(sample: Sample) -> None:
        if sample.stream == "wrench":
            with lock:
                latencies.append(sample.log_time_ns - twin.scheduled_time_ns(sample.counter))
                log_times.append(sample.log_time_ns)
        elif sample.stream == "wrench_100hz":
            decimated[0] += 1

    decimate = 100.0 if rate_hz % 100 == 0 else None
    driver = ForcePlateDriver("forceplate", "tcp://127.0.0.1:1", reconnect=False,
                              decimate_hz=decimate, clock=clock)
    wall0 = time.perf_counter()
    cpu_s = sim_s = wall_streaming_s = 0.0
    twin.start()
    try:
        driver.url = twin.address
        driver.connect()
        driver.configure()
        driver.start(sink)
        driver.wait_for_state(PlateState.STREAMING, 5.0)
        cpu0, sim0, streaming0 = time.process_time(), clock.now_ns(), time.perf_counter()
        clock.sleep_until(sim0 + int(duration_s * 1e9))
        cpu_s = time.process_time() - cpu0
        sim_s = (clock.now_ns() - sim0) / 1e9
        wall_streaming_s = time.perf_counter() - streaming0
    finally:
        twin.stop()  # closes after its last send: the driver drains, then sees EOF
        deadline = time.monotonic() + 3.0
        while driver.streaming and time.monotonic() < deadline:
            time.sleep(0.01)
        driver.close()
    with lock:
        lat = np.asarray(latencies, dtype=float) / 1e6
        times = np.asarray(log_times, dtype=np.int64)
    received = int(lat.size)
    rate = (received - 1) * 1e9 / float(times[-1] - times[0]) if received > 1 else 0.0
    return {
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "frames_sent": twin.frames_sent,
        "frames_received": received,
        "drops": twin.frames_sent - received,
        "gaps": driver.stats.gaps,
        "missed": driver.stats.missed,
        "bad_frames": driver.stats.bad_frames,
        "skipped_bytes": driver.stats.skipped_bytes,
        "measured_rate_hz": rate,
        "max_latency_ms": float(lat.max()) if received else float("nan"),
        "p99_latency_ms": float(np.percentile(lat, 99)) if received else float("nan"),
        "mean_latency_ms": float(lat.mean()) if received else float("nan"),
        "decimated_frames": decimated[0],
        "log_times_monotonic": bool(np.all(np.diff(times) >= 0)),
        "wall_s": time.perf_counter() - wall0,
        "speed": float(getattr(clock, "speed", 1.0)),
        "send_block_s": send_block_s,
        "cpu_s_per_sim_s": cpu_s / sim_s if sim_s > 0 else float("nan"),
        "cpu_cores": cpu_s / wall_streaming_s if wall_streaming_s > 0 else float("nan"),
    }
