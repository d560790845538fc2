"""Timing benchmark of the exoskeleton controller twin's control loop.

:func:`bench_twin_loop` runs the twin (500 Hz loop, telemetry at 200 Hz per leg) against a
real :class:`~devices.exo.driver.ExoDriver` on a private ``virtual`` CAN channel: the driver's
50 Hz heartbeat runs, the drive is enabled in stiffness mode and, by default, the twin moves a
:class:`~devices.subject.SimulatedSubject`. It reports the lateness of each tick against its
phase-locked deadline (``start + k * period``). Target: p99 <= 1 ms over 60 s.
"""

from __future__ import annotations

import time
import uuid
from typing import Any

from .codec import Mode
from .driver import ExoDriver
from .twin import ControllerConfig, ExoControllerTwin

__all__ = ["bench_twin_loop"]


def bench_twin_loop(duration_s: float = 60.0, *, loop_hz: float = 500.0,
                    with_subject: bool = True, warmup_s: float = 0.5) -> dict[str, Any]:
    """Run the twin loop for ``duration_s`` with a host heartbeat; return its timing.

    Parameters
    ----------
    duration_s : float
        Measured duration, s (60 s for the target; shorter in tests).
    loop_hz : float
        Control-loop rate, Hz.
    with_subject : bool
        Drive a simulated standing subject (else the rigid shank models).
    warmup_s : float
        Run before the measurement starts (not recorded), s.

    Returns
    -------
    dict
        ``p50_ms``, ``p99_ms``, ``max_ms``, ``mean_ms`` (tick lateness), ``ticks``,
        ``missed_ticks``, ``loop_hz``, ``duration_s``, ``telemetry_hz`` (measured, left leg),
        ``heartbeat_age_max_s`` (largest heartbeat age the controller reported) and
        ``target_met`` (p99 <= 1 ms).
    """
    if duration_s <= 0:
        raise ValueError("duration_s must be positive")
    subject = None
    if with_subject:
        from devices.subject import SimulatedSubject, SubjectConfig

        subject = SimulatedSubject(SubjectConfig(gait="stance", exo_on=True))
    channel = f"exo-bench-{uuid.uuid4().hex[:12]}"
    twin = ExoControllerTwin("exo-bench", channel=channel, subject=subject,
                             config=ControllerConfig(loop_hz=loop_hz))
    driver = ExoDriver("exo-bench", interface="virtual", channel=channel)
    ages: list[float] = []

    def sink(sample: Any) -> None:
        if sample.stream == "status":
            ages.append(sample.data["heartbeat_age_s"])

    twin.start()
    try:
        driver.connect()
        driver.configure()
        driver.start(sink)
        driver.enable()
        driver.set_gains(k_r=50.0)
        driver.set_mode(Mode.STIFFNESS)
        time.sleep(warmup_s)
        twin.reset_timing()
        ages.clear()
        frames0 = driver.stream_stats["telemetry_left"].frames
        begin = time.monotonic()
        time.sleep(duration_s)
        elapsed = time.monotonic() - begin
        frames = driver.stream_stats["telemetry_left"].frames - frames0
        summary = twin.timing_summary()
    finally:
        driver.close()
        twin.stop()
    summary.update(loop_hz=loop_hz, duration_s=duration_s, telemetry_hz=frames / elapsed,
                   heartbeat_age_max_s=max(ages) if ages else float("nan"),
                   target_met=bool(summary["p99_ms"] <= 1.0))
    return summary
