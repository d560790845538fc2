"""Batched device samples (D28): wire format, recorder, batcher, and the exoskeleton's
acknowledgements while the bus is slow (the regression of the dry-run ack failures)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from devices.core import Sample, ScaledClock
from replay.io.mcap_file import load_session
from runtime.bus import Bus, BusBatch, encode_payload
from runtime.recorder import SessionRecorder
from runtime.services import SampleBatcher


def _samples(n: int, stream: str = "wrench") -> list[Sample]:
    return [Sample("forceplate", stream, 1_000 + 10 * i, 2_000 + 10 * i, i,
                   {"fz": 700.0 + i, "loaded": True, "note": "a\nb"}) for i in range(n)]


def test_encode_payload_adds_the_counter_and_never_a_raw_newline() -> None:
    assert encode_payload({}, 3) == b'{"counter":3}'
    assert encode_payload({"a": 1.5}, 7) == b'{"a":1.5,"counter":7}'
    assert encode_payload({"a": float("nan"), "counter": 1}, 7) == b'{"a":null,"counter":1}'
    assert b"\n" not in encode_payload({"text": "line\nbreak"})


def test_a_batch_arrives_as_its_samples_with_their_own_times() -> None:
    from devices.zenoh_util import free_port

    port = free_port()
    pub = Bus(listen=[port])
    sub = Bus(connect=[port])
    batches: list[BusBatch] = []
    messages = []
    done = threading.Event()

    def on_batch(batch: BusBatch) -> None:
        batches.append(batch)

    def on_message(message) -> None:
        messages.append(message)
        if len(messages) == 6:
            done.set()

    try:
        sub.add_batch_sink(on_batch)
        sub.add_sink(on_message)
        deadline = time.monotonic() + 10
        samples = _samples(5)
        while not messages and time.monotonic() < deadline:  # wait for the route
            pub.publish_sample(Sample("forceplate", "probe", 1, 1, 0, {}))
            time.sleep(0.1)
        messages.clear()
        batches.clear()
        pub.publish_samples(samples)
        pub.publish_sample(samples[0])
        assert done.wait(10)
    finally:
        pub.close()
        sub.close()
    batch = next(b for b in batches if len(b) == 5)
    assert batch.topic == "/forceplate/wrench"
    assert list(batch.log_times) == [s.log_time_ns for s in samples]
    assert list(batch.publish_times) == [s.publish_time_ns for s in samples]
    got = [m for m in messages if m.topic == "/forceplate/wrench"]
    assert [m.counter for m in got] == [0, 1, 2, 3, 4, 0]
    assert [m.data["fz"] for m in got[:5]] == [700.0, 701.0, 702.0, 703.0, 704.0]
    assert got[0].data["note"] == "a\nb"


def test_recorder_writes_one_mcap_message_per_batched_sample(tmp_path: Path) -> None:
    path = tmp_path / "batch.mcap"
    rec = SessionRecorder(path, health_interval_s=0.0, fsync=False).start({"t": 1})
    samples = _samples(40)
    payloads = [encode_payload(s.data, s.counter) for s in samples]
    assert rec.write_batch("/forceplate/wrench", payloads[:25],
                           [s.log_time_ns for s in samples[:25]],
                           [s.publish_time_ns for s in samples[:25]])
    assert rec.write_batch("/forceplate/wrench", payloads[25:],
                           [s.log_time_ns for s in samples[25:]],
                           [s.publish_time_ns for s in samples[25:]])
    rec.close()
    data = load_session(path)
    msgs = data.messages["/forceplate/wrench"]
    assert len(msgs) == 40
    assert [m[0] for m in msgs] == [s.log_time_ns for s in samples]
    assert [m[1] for m in msgs] == [s.publish_time_ns for s in samples]
    assert [m[2]["counter"] for m in msgs] == list(range(40))
    assert rec.stats.topics["/forceplate/wrench"].written == 40


class _SlowBus:
    """A bus whose publication takes 2 ms and releases the GIL (like a congested put)."""

    def __init__(self) -> None:
        self.calls = 0
        self.samples: list[Sample] = []

    def publish_samples(self, samples: list[Sample]) -> None:
        time.sleep(0.002)
        self.calls += 1
        self.samples.extend(samples)


def test_batcher_never_makes_the_driver_thread_wait_for_the_bus() -> None:
    bus = _SlowBus()
    batcher = SampleBatcher(bus, interval_s=0.005)  # type: ignore[arg-type]
    samples = _samples(2000)
    t0 = time.perf_counter()
    for s in samples:
        batcher(s)
    elapsed = time.perf_counter() - t0
    batcher.close()
    assert elapsed < 1.0  # 2000 x 2 ms if the sink published per sample
    assert [s.counter for s in bus.samples] == list(range(2000))
    assert bus.calls < 200


def test_exo_commands_are_acknowledged_at_4x_while_the_bus_is_slow() -> None:
    """The dry-run failure: every telemetry frame published from the CAN receive thread
    (a put that waits) let the receive backlog grow until no acknowledgement came in time.
    With the batcher the receive thread only appends; 20 zero-torque commands at 4x must
    all be acknowledged."""
    from devices.exo.driver import ExoDriver
    from devices.exo.twin import ExoControllerTwin

    clock = ScaledClock(4.0)
    twin = ExoControllerTwin(clock=clock)
    twin.config.watchdog_timeout_s *= 4.0  # as the rig does faster than real time (D20)
    twin.start()
    bus = _SlowBus()
    batcher = SampleBatcher(bus, interval_s=0.005)  # type: ignore[arg-type]
    driver = ExoDriver(interface="virtual", channel=twin.address, clock=clock,
                       silence_timeout_s=0.8)
    try:
        driver.connect()
        driver.configure()
        driver.start(batcher)
        time.sleep(0.5)
        states = []
        for _ in range(20):
            states.append(driver.zero_torque(attempts=1))
            time.sleep(0.02)
    finally:
        driver.stop()
        driver.close()
        batcher.close()
        twin.stop()
    assert all(s.acknowledged for s in states)
    assert max(s.ack_latency_s for s in states) < 0.25
    assert len(bus.samples) > 500  # telemetry flowed meanwhile
