"""CPU cost of the twin + driver pairs of the serial and CAN devices, per simulated second.

:func:`bench_pair` builds one family's twin and driver with the family's own factory
(``twin_from_config`` / ``driver_from_config``), all on one shared
:class:`~devices.core.ScaledClock`, streams for ``duration_s`` simulated seconds after a
warm-up and reports the process CPU time spent per simulated second together with what
was delivered. Only the pair runs in the process while it is measured (call it from a
quiet interpreter: other threads' CPU time counts too).

* ``imu``: LPMS twin (pty, V1, 100 Hz by default) -> :class:`~devices.imu.driver.ImuDriver`;
  drops are the device-counter gaps (``stats.missed``).
* ``heart``: PulseSensor twin (pty, 500 ``S`` lines/s) ->
  :class:`~devices.heart.driver.HeartRateDriver`; the wire has no counter, so drops are
  found by aligning the received ``signal_counts`` with the values the twin generated.
* ``exo``: controller twin (``virtual`` CAN, 500 Hz loop, 200 Hz telemetry per leg, rigid
  shank models pushed by an external torque so that torque flows) ->
  :class:`~devices.exo.driver.ExoDriver`, enabled in stiffness mode; drops are the 4-bit
  counter gaps of both telemetry streams; faults are every fault the controller latched,
  every host fault sample and a controller left in any state but enabled.

Run ``python -m devices.bench_pairs [--speed 1 8] [--duration 10]`` for a table.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from typing import Any

from devices.core import Sample, ScaledClock

__all__ = ["FAMILIES", "bench_pair", "thread_cpu_s"]

FAMILIES = ("imu", "heart", "exo")


def thread_cpu_s() -> dict[str, float]:
    """CPU time (user + system) of each live Python thread of this process, s, by name.

    Reads ``/proc/self/task/<tid>/stat`` (Linux); empty elsewhere.
    """
    try:
        tick = 1.0 / float(os.sysconf("SC_CLK_TCK"))
    except (ValueError, OSError, AttributeError):
        return {}
    out: dict[str, float] = {}
    for thread in threading.enumerate():
        tid = getattr(thread, "native_id", None)
        if tid is None:
            continue
        try:
            with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        cpu = (int(fields[11]) + int(fields[12])) * tick  # utime, stime
        out[thread.name] = out.get(thread.name, 0.0) + cpu
    return out


class _Counter:
    """Sink counting main-stream samples (and keeping what the checks need)."""

    def __init__(self, streams: Sequence[str], keep_signal: bool = False) -> None:
        self.streams = frozenset(streams)
        self.count = 0
        self.keep_signal = keep_signal
        self.signals: list[int] = []
        self.host_faults: list[dict[str, Any]] = []
        self.heartbeat_age_max_s = 0.0
        self.measuring = False
        self._lock = threading.Lock()

    def __call__(self, sample: Sample) -> None:
        if sample.stream in self.streams:
            with self._lock:
                self.count += 1
                if self.keep_signal:
                    self.signals.append(int(sample.data["signal_counts"]))
        elif sample.stream == "faults" and sample.data.get("source") == "host":
            self.host_faults.append(dict(sample.data))
        elif sample.stream == "status" and self.measuring:
            self.heartbeat_age_max_s = max(self.heartbeat_age_max_s,
                                           float(sample.data["heartbeat_age_s"]))


def _aligned_drops(sent: Sequence[int], received: Sequence[int], probe: int = 24) -> int | None:
    """Samples of ``sent`` missing from ``received`` between its first and last sample.

    ``received`` must be ``sent`` from some offset on with samples left out (a serial
    line loses bytes but never reorders). None when the first ``probe`` received values
    are not found in ``sent``.
    """
    if not received:
        return None
    head = list(received[:probe])
    start = None
    for i in range(len(sent) - len(head) + 1):
        if sent[i] == head[0] and list(sent[i:i + len(head)]) == head:
            start = i
            break
    if start is None:
        return None
    drops = 0
    j = start
    for value in received:
        while j < len(sent) and sent[j] != value:
            j += 1
            drops += 1
        if j >= len(sent):
            return None
        j += 1
    return drops


@contextlib.contextmanager
def _serial_pair(family: str, clock: ScaledClock,
                 twin_options: dict[str, Any] | None,
                 driver_options: dict[str, Any] | None,
                 sink: _Counter, history: list[int]) -> Iterator[tuple[Any, Any]]:
    if family == "imu":
        from devices.imu import factory
    else:
        from devices.heart import factory  # type: ignore[no-redef]
    defaults: dict[str, Any] = ({"transport": "pty", "rate_hz": 100} if family == "imu"
                                else {"transport": "pty", "sample_rate_hz": 500})
    twin = factory.twin_from_config(family, {**defaults, **(twin_options or {})}, clock=clock)
    if family == "heart":  # remember every generated value, to find lost samples
        generate = twin.generator.generate

        def recording(n: int) -> Any:
            values = generate(n)
            history.extend(values.tolist())
            return values

        twin.generator.generate = recording
    twin.start()
    rate_key = "rate_hz" if family == "imu" else "sample_rate_hz"
    drv_defaults: dict[str, Any] = {"url": twin.address, rate_key: defaults[rate_key]}
    if family == "imu":
        drv_defaults["settle_s"] = 0.0
    driver = factory.driver_from_config(family, {**drv_defaults, **(driver_options or {})},
                                        clock=clock)
    try:
        driver.connect()
        driver.configure()
        driver.start(sink)
        yield twin, driver
    finally:
        driver.close()
        twin.stop()


@contextlib.contextmanager
def _exo_pair(clock: ScaledClock, twin_options: dict[str, Any] | None,
              driver_options: dict[str, Any] | None,
              sink: _Counter) -> Iterator[tuple[Any, Any]]:
    from devices.exo import factory
    from devices.exo.codec import Mode

    channel = f"exo-bench-{uuid.uuid4().hex[:12]}"
    twin = factory.twin_from_config("exo", {"interface": "virtual", "channel": channel,
                                            **(twin_options or {})}, clock=clock)
    twin.start()
    driver = factory.driver_from_config("exo", {"interface": "virtual", "channel": channel,
                                                **(driver_options or {})}, clock=clock)
    try:
        driver.connect()
        driver.configure()
        driver.start(sink)
        twin.set_external_torque(6.0)  # the shank leans on the spring: torque flows
        driver.enable()
        driver.set_gains(k_r=50.0)
        driver.set_mode(Mode.STIFFNESS)
        yield twin, driver
    finally:
        driver.close()
        twin.stop()


def bench_pair(family: str, speed: float = 8.0, duration_s: float = 10.0, *,
               warmup_s: float = 1.0, twin_options: dict[str, Any] | None = None,
               driver_options: dict[str, Any] | None = None,
               per_thread: bool = False) -> dict[str, Any]:
    """Run one twin + driver pair on ``ScaledClock(speed)`` and measure its CPU cost.

    Parameters
    ----------
    family : {"imu", "heart", "exo"}
        Device family.
    speed : float
        Clock speed (simulated seconds per real second).
    duration_s : float
        Measured simulated time, s (the run takes ``duration_s / speed`` real seconds).
    warmup_s : float
        Simulated time streamed before the measurement, s.
    twin_options, driver_options : dict, optional
        Extra factory options.
    per_thread : bool
        Also report the CPU seconds of each thread during the measurement.

    Returns
    -------
    dict
        ``cpu_s_per_sim_s`` (process CPU time per simulated second), ``core_fraction``
        (CPU time per real second: the share of one core), ``samples`` (main-stream samples
        delivered during the measurement), ``expected`` (the device's nominal rate times the
        measured simulated time), ``drops`` (samples lost, see the module docstring; None
        when it could not be determined), ``faults`` (list of fault descriptions; empty when
        none), plus ``family``, ``speed``, ``sim_s``, ``wall_s``, ``cpu_s``,
        ``loadavg_1min`` (the machine's load: other processes slow the pair down), for exo
        ``heartbeat_age_max_s`` (the largest heartbeat age the controller reported; its
        watchdog trips above 0.06 s), ``stalls`` and ``stalled_s`` (simulator stalls the
        safety timeouts left out, :mod:`devices.exo.stalls`) and, with ``per_thread``,
        ``threads``.
    """
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    if duration_s <= 0 or speed <= 0:
        raise ValueError("duration_s and speed must be positive")
    clock = ScaledClock(speed)
    history: list[int] = []
    if family == "exo":
        sink = _Counter(("telemetry_left", "telemetry_right"))
        pair = _exo_pair(clock, twin_options, driver_options, sink)
    else:
        sink = _Counter(("imu",) if family == "imu" else ("ppg",), keep_signal=family == "heart")
        pair = _serial_pair(family, clock, twin_options, driver_options, sink, history)
    faults: list[str] = []
    with pair as (twin, driver):
        time.sleep(warmup_s / speed)
        if family == "exo":
            missed0 = sum(driver.stream_stats[s].missed
                          for s in ("telemetry_left", "telemetry_right"))
            rate = 2.0 * twin.config.telemetry_hz
        else:
            missed0 = driver.stats.missed
            rate = float(driver.rate_hz if family == "imu" else driver.fs)
        threads0 = thread_cpu_s() if per_thread else {}
        dropped0 = getattr(twin, "bytes_dropped", 0)
        skipped0 = getattr(twin, "telemetry_skipped", 0)
        count0 = sink.count
        sink.measuring = True
        sim0, wall0, cpu0 = clock.now_ns(), time.monotonic(), time.process_time()
        time.sleep(duration_s / speed)
        cpu1, wall1, sim1 = time.process_time(), time.monotonic(), clock.now_ns()
        count1 = sink.count
        threads1 = thread_cpu_s() if per_thread else {}
        sim_s = (sim1 - sim0) / 1e9
        if family == "exo":
            drops: int | None = sum(driver.stream_stats[s].missed
                                    for s in ("telemetry_left", "telemetry_right")) - missed0
            drops += twin.tx_dropped + getattr(twin, "telemetry_skipped", 0) - skipped0
            faults += [f"controller {e.code.name.lower()} (leg {e.leg.name.lower()}, value "
                       f"{e.value:.3g}, limit {e.limit:.3g})" for e in twin.fault_log]
            faults += [f"host {f['code']}: {f.get('reason', '')}" for f in sink.host_faults]
            if twin.state.name != "ENABLED" or twin.mode.name != "STIFFNESS":
                faults.append(f"controller {twin.state.name.lower()} / "
                              f"{twin.mode.name.lower()} at the end")
            if driver.controller_silent:
                faults.append("host: controller silent")
            torque = abs(twin.leg_state(1).torque_measured_nm)
            if torque < 1.0:
                faults.append(f"no torque flowing ({torque:.2f} N m)")
        else:
            drops = driver.stats.missed - missed0
            if family == "heart":
                with sink._lock:
                    received = list(sink.signals)
                drops = _aligned_drops(list(history), received)
            stats = driver.stats
            if stats.reconnects:
                faults.append(f"{stats.reconnects} reconnect(s): {driver.last_error}")
            if stats.bad_frames:
                faults.append(f"{stats.bad_frames} bad frame(s) / line(s)")
            if driver.link_state != "streaming":
                faults.append(f"link {driver.link_state}")
            dropped_bytes = getattr(twin, "bytes_dropped", 0) - dropped0
            if dropped_bytes:
                faults.append(f"twin could not write {dropped_bytes} byte(s)")
    cpu_s, wall_s = cpu1 - cpu0, wall1 - wall0
    result: dict[str, Any] = {
        "family": family, "speed": speed, "sim_s": sim_s, "wall_s": wall_s, "cpu_s": cpu_s,
        "cpu_s_per_sim_s": cpu_s / sim_s, "core_fraction": cpu_s / wall_s,
        "samples": count1 - count0, "expected": round(rate * sim_s), "drops": drops,
        "faults": faults, "loadavg_1min": os.getloadavg()[0],
    }
    if family == "exo":
        from devices.exo.stalls import stall_log

        result["heartbeat_age_max_s"] = sink.heartbeat_age_max_s
        log = stall_log(clock)
        result["stalls"], result["stalled_s"] = log.count, log.total_ns / 1e9
    if per_thread:
        result["threads"] = {name: round(cpu - threads0.get(name, 0.0), 3)
                             for name, cpu in threads1.items()
                             if cpu - threads0.get(name, 0.0) > 0}
    return result


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--family", nargs="*", default=list(FAMILIES), choices=FAMILIES)
    parser.add_argument("--speed", nargs="*", type=float, default=[1.0, 8.0])
    parser.add_argument("--duration", type=float, default=10.0, help="simulated s measured")
    parser.add_argument("--threads", action="store_true", help="CPU per thread")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    rows = []
    for family in args.family:
        for speed in args.speed:
            row = bench_pair(family, speed, args.duration, per_thread=args.threads)
            rows.append(row)
            if not args.json:
                print(f"{family:5s} x{speed:<4g} cpu/sim-s {1e3 * row['cpu_s_per_sim_s']:7.2f} ms"
                      f"  core {100 * row['core_fraction']:5.1f} %  samples {row['samples']}"
                      f"/{row['expected']}  drops {row['drops']}  faults {row['faults'] or '-'}",
                      flush=True)
                if args.threads:
                    print("      threads", row["threads"], flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
