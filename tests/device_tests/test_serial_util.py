"""Tests for the shared serial transport helpers (devices.serial_util), with real pyserial."""

from __future__ import annotations

import socket
import sys
import threading
import time
from collections.abc import Callable

import pytest
import serial

from devices.core import DEFAULT_CLOCK, DeviceError, FaultPlan, MissingDependencyError, ScaledClock
from devices.serial_util import (
    DeviceTimeMapper,
    FaultInjector,
    LinkLostError,
    PortUnavailableError,
    PtyPair,
    SerialReader,
    SerialTwin,
    TcpSerialServer,
    baud_is_ignored,
    fault_plan,
    import_pyserial,
    open_serial,
    read_some,
    take_options,
)


def wait_for(predicate: Callable[[], bool], timeout: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def read_exactly(read: Callable[[], bytes], count: int, timeout: float = 2.0) -> bytes:
    data = b""
    deadline = time.monotonic() + timeout
    while len(data) < count and time.monotonic() < deadline:
        data += read()
    return data


def free_tcp_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


# --- opening ports --------------------------------------------------------------------


def test_missing_port_names_device_and_url() -> None:
    with pytest.raises(PortUnavailableError) as info:
        open_serial("/dev/does-not-exist-exolab", device="imu")
    assert isinstance(info.value, DeviceError)
    assert "imu" in str(info.value) and "/dev/does-not-exist-exolab" in str(info.value)


def test_refused_socket_names_url() -> None:
    url = f"socket://127.0.0.1:{free_tcp_port()}"
    with pytest.raises(PortUnavailableError, match=url):
        open_serial(url, device="heart")


def test_missing_pyserial_is_a_missing_dependency(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "serial", None)
    with pytest.raises(MissingDependencyError, match="pyserial"):
        import_pyserial("imu")
    with pytest.raises(MissingDependencyError):
        open_serial("loop://", device="imu")


def test_loop_url_round_trip() -> None:
    port = open_serial("loop://", device="loop")
    try:
        port.write(b"S512\r\nB72\r\n")
        assert read_exactly(lambda: read_some(port, 0.05), 11) == b"S512\r\nB72\r\n"
        assert read_some(port, 0.0) == b""
    finally:
        port.close()
    assert baud_is_ignored("loop://") and baud_is_ignored("socket://h:1")
    assert not baud_is_ignored("/dev/ttyUSB0")


# --- pty pairs ------------------------------------------------------------------------


def test_pty_pair_is_raw_in_both_directions() -> None:
    every_byte = bytes(range(256)) * 4  # CR, LF, ^C, ^D, XON/XOFF... must pass untouched
    with PtyPair() as pair:
        port = open_serial(pair.slave_path, device="pty", baudrate=460800)
        try:
            for start in range(0, len(every_byte), 256):
                assert pair.write(every_byte[start : start + 256]) == 256
                got = read_exactly(lambda: read_some(port, 0.05), 256)
                assert got == every_byte[start : start + 256]
            port.write(every_byte[:256])
            assert read_exactly(lambda: pair.read(timeout=0.05), 256) == every_byte[:256]
            assert pair.line_baudrate() == 460800
            port.baudrate = 115200
            assert pair.line_baudrate() == 115200
        finally:
            port.close()


def test_pty_exclusive_open(tmp_path) -> None:
    with PtyPair(tmp_path / "ttyTEST") as pair:
        assert pair.url == str(tmp_path / "ttyTEST")
        first = open_serial(pair.url, device="imu")
        try:
            with pytest.raises(PortUnavailableError, match="ttyTEST"):
                open_serial(pair.url, device="imu")
        finally:
            first.close()
        open_serial(pair.url, device="imu").close()  # released on close


def test_pty_unplug_requests_reconnect_and_link_comes_back(tmp_path) -> None:
    pair = PtyPair(tmp_path / "ttyU")
    received: list[bytes] = []
    port = open_serial(pair.url, device="imu")
    reader = SerialReader(port, lambda data, t: received.append(data),
                          clock=DEFAULT_CLOCK, name="imu", url=pair.url).start()
    try:
        pair.write(b"hello")
        assert wait_for(lambda: b"".join(received) == b"hello")
        pair.disconnect(down_s=0.2)
        assert reader.reconnect_requested.wait(1.0)
        assert isinstance(reader.error, LinkLostError) and pair.url in str(reader.error)
        assert wait_for(lambda: not reader.alive)
        with pytest.raises(PortUnavailableError):  # unplugged: the link is gone
            open_serial(pair.url, device="imu")
        assert wait_for(lambda: pair.read(timeout=0.01) == b"" and pair.is_up, timeout=1.0)
        again = open_serial(pair.url, device="imu")
        pair.write(b"back")
        assert read_exactly(lambda: read_some(again, 0.05), 4) == b"back"
        again.close()
    finally:
        reader.stop()
        port.close()
        pair.close()
    assert not (tmp_path / "ttyU").exists()


# --- TCP server -----------------------------------------------------------------------


def test_tcp_server_survives_client_disconnects() -> None:
    with TcpSerialServer() as server:
        assert server.url.startswith("socket://127.0.0.1:")
        assert server.write(b"nobody listens") == 0
        for round_ in range(2):
            client = open_serial(server.url, device="heart")
            try:
                assert wait_for(lambda: (server.read(timeout=0.01), server.connected)[1])
                message = b"round %d\r\n" % round_
                assert server.write(message) == len(message)
                assert read_exactly(lambda c=client: read_some(c, 0.05), len(message)) == message
                client.write(b"ping")
                assert read_exactly(lambda: server.read(timeout=0.05), 4) == b"ping"
            finally:
                client.close()
            assert wait_for(lambda: (server.read(timeout=0.01), not server.connected)[1])
        assert server.clients_accepted == 2


def test_tcp_forced_disconnect_refuses_then_accepts() -> None:
    with TcpSerialServer() as server:
        client = open_serial(server.url, device="imu")
        lost = threading.Event()
        reader = SerialReader(client, lambda data, t: None, clock=DEFAULT_CLOCK, name="imu",
                              url=server.url, on_lost=lambda exc: lost.set()).start()
        try:
            assert wait_for(lambda: (server.read(timeout=0.01), server.connected)[1])
            server.disconnect(down_s=0.3)
            assert lost.wait(1.0)
            with pytest.raises(PortUnavailableError, match=str(server.port)):
                open_serial(server.url, device="imu")
            time.sleep(0.3)
            server.read(timeout=0.01)  # the twin loop revives the listener
            again = open_serial(server.url, device="imu")
            assert wait_for(lambda: (server.read(timeout=0.01), server.connected)[1])
            again.close()
        finally:
            reader.stop()
            client.close()


def test_tcp_newest_client_replaces_the_current_one() -> None:
    with TcpSerialServer() as server:
        old = open_serial(server.url, device="imu")
        assert wait_for(lambda: (server.read(timeout=0.01), server.connected)[1])
        new = open_serial(server.url, device="imu")
        try:
            assert wait_for(lambda: (server.read(timeout=0.01), server.clients_accepted)[1] == 2)
            server.write(b"to the new one")
            assert read_exactly(lambda: read_some(new, 0.05), 14) == b"to the new one"
            with pytest.raises(serial.SerialException):
                read_exactly(lambda: read_some(old, 0.05), 1, timeout=1.0)
        finally:
            old.close()
            new.close()


# --- small helpers --------------------------------------------------------------------


def test_device_time_mapper_takes_the_least_delayed_offset() -> None:
    mapper = DeviceTimeMapper(window=50)
    base = 1_000_000_000
    delays_ns = [3_000_000, 500_000, 8_000_000, 1_000_000] * 25
    mapped = [mapper.update(i * 0.01, base + i * 10_000_000 + d)
              for i, d in enumerate(delays_ns)]
    assert mapper.offset_ns == base + 500_000
    assert all(m == base + i * 10_000_000 + 500_000 for i, m in enumerate(mapped) if i >= 2)
    assert mapper.to_host(2.0) == base + 2_000_000_000 + 500_000
    mapper.reset()
    assert mapper.offset_ns is None and mapper.to_host(1.0) is None


def test_fault_injector_is_seeded_and_keeps_tails() -> None:
    plan = FaultPlan(dropout_prob=0.5, corrupt_prob=1.0, jitter_s=0.01, disconnect_after_s=1.0,
                     seed=7)
    a, b = FaultInjector(plan), FaultInjector(plan)
    drops = [a.drop() for _ in range(400)]
    assert drops == [b.drop() for _ in range(400)]
    assert 150 < sum(drops) < 250
    line = b"S512\r\n"
    for _ in range(50):
        bad = a.corrupt(line, keep_tail=2, xor=0x80)
        assert bad[-2:] == b"\r\n"
        assert sum(x != y for x, y in zip(bad, line, strict=True)) == 1
    assert all(0 <= a.delay_ns() <= 10_000_000 for _ in range(100))
    assert not a.disconnect_due(0.5) and a.disconnect_due(1.2) and not a.disconnect_due(2.0)
    assert FaultInjector(FaultPlan()).corrupt(line) == line


def test_option_helpers() -> None:
    opts = take_options("imu", {"rate": 50, "url": "x"}, ("url", "rate_hz"), {"rate": "rate_hz"})
    assert opts == {"rate_hz": 50, "url": "x"}
    with pytest.raises(ValueError, match="unknown option 'baud'"):
        take_options("imu", {"baud": 1}, ("url",))
    with pytest.raises(ValueError, match="twice"):
        take_options("imu", {"rate": 1, "rate_hz": 2}, ("rate_hz",), {"rate": "rate_hz"})
    assert fault_plan({"dropout_prob": 0.1}) == FaultPlan(dropout_prob=0.1)
    assert fault_plan(None) is None


# --- twin output in blocks of clock time ----------------------------------------------


class _Ticker(SerialTwin):
    """Streams a 4-byte counter every millisecond of clock time."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__("ticker", **kwargs)  # type: ignore[arg-type]
        self.n = 0
        self.t0 = 0

    def _power_cycle(self, now_ns: int) -> None:
        self.t0, self.n = now_ns, 0

    def _on_receive(self, data: bytes, now_ns: int) -> None:
        pass

    def _next_due_ns(self) -> int:
        return self.t0 + (self.n + 1) * 1_000_000

    def _stream_due(self, now_ns: int) -> list[tuple[int, bytes]]:
        items = []
        while self._next_due_ns() <= now_ns:
            self.n += 1
            items.append((self.t0 + self.n * 1_000_000, self.n.to_bytes(4, "little")))
        return items

    def _on_clock_skip(self, now_ns: int) -> None:
        self.t0 = now_ns - self.n * 1_000_000


def _run_ticker(clock: object, seconds: float, **kwargs: object) -> tuple[_Ticker, int, list[int]]:
    twin = _Ticker(clock=clock, **kwargs)
    twin.start()
    writes = 0
    assert twin.pipe is not None
    write = twin.pipe.write

    def counting(data: bytes) -> int:
        nonlocal writes
        writes += 1
        return write(data)

    twin.pipe.write = counting  # type: ignore[method-assign]
    port = open_serial(twin.address, device="ticker")
    data = b""
    try:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            data += read_some(port, 0.05)
        data += read_some(port, 0.05)
    finally:
        port.close()
        twin.stop()
    values = [int.from_bytes(data[i:i + 4], "little") for i in range(0, len(data) - 3, 4)]
    return twin, writes, values


@pytest.mark.parametrize(("speed", "block_s", "per_sim_s"), [(1.0, 0.016, 62.5),
                                                              (8.0, 0.016, 31.25),
                                                              (1.0, 0.0, 1000.0)])
def test_serial_twin_writes_blocks_of_clock_time(speed: float, block_s: float,
                                                 per_sim_s: float) -> None:
    clock = ScaledClock(speed)
    t0 = clock.now_ns()
    twin, writes, values = _run_ticker(clock, 0.2, write_block_s=block_s)
    sim_s = (clock.now_ns() - t0) / 1e9
    # every item, in order, each with its own schedule (the counter)
    assert values and values == list(range(values[0], values[0] + len(values)))
    assert len(values) == pytest.approx(1000 * sim_s, rel=0.15)
    # one write per block: write_block_s of clock time, at least min_wake_s (4 ms) of real time
    assert writes <= per_sim_s * sim_s * 1.2 + 3
    assert writes >= min(per_sim_s * sim_s, len(values)) * 0.5
    assert twin.bytes_dropped == 0


def test_serial_twin_pauses_over_a_clock_skip() -> None:
    clock = ScaledClock(4.0)
    twin = _Ticker(clock=clock)
    twin.start()
    try:
        time.sleep(0.1)
        before = twin.n
        clock.skip(20_000_000_000)
        time.sleep(0.1)
        made = twin.n - before
    finally:
        twin.stop()
    assert made < 1200  # ~0.4 s of clock time, not the 20 s skipped
