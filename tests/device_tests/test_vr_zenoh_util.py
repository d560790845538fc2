"""devices.zenoh_util: real Zenoh sessions on loopback with explicit endpoints."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from devices import zenoh_util
from devices.zenoh_util import (
    JsonQueryable,
    QueryFailedError,
    QueryTimeoutError,
    ZenohSetupError,
    free_port,
    open_session,
    query_json,
)

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    port = free_port()
    server = open_session(listen=[port])
    client = open_session(connect=[port])
    yield server, client
    client.close()
    server.close()


def _wait_reply(client: zenoh.Session, key: str, payload: object, deadline_s: float = 3.0):
    """Query until the queryable's declaration has propagated (first seconds only)."""
    end = time.monotonic() + deadline_s
    while True:
        try:
            return query_json(client, key, payload, timeout_s=1.0)
        except QueryTimeoutError:
            if time.monotonic() > end:
                raise
            time.sleep(0.02)


def test_config_defaults() -> None:
    conf = zenoh_util.session_config(listen=[7000], connect=["tcp/10.0.0.2:7447"],
                                     lease_ms=3000, tls={"root_ca_certificate": "/ca.pem"},
                                     extra={"timestamping/enabled": True})
    get = conf.get_json
    assert json.loads(get("mode")) == "peer"
    assert json.loads(get("scouting/multicast/enabled")) is False
    assert json.loads(get("listen/endpoints")) == ["tcp/127.0.0.1:7000"]
    assert json.loads(get("connect/endpoints")) == ["tcp/10.0.0.2:7447"]
    assert json.loads(get("connect/exit_on_failure")) is False
    assert json.loads(get("transport/link/tx/lease")) == 3000
    assert json.loads(get("transport/link/tls/root_ca_certificate")) == "/ca.pem"
    with pytest.raises(ZenohSetupError, match="router"):
        zenoh_util.session_config(mode="router")
    with pytest.raises(ZenohSetupError, match="configuration"):
        zenoh_util.session_config(extra={"no/such/key": 1})


def test_json_query_round_trip_and_pubsub(pair) -> None:
    server, client = pair
    key = "exolab/test/echo/cmd/echo"
    seen_threads = []

    def handler(request):
        seen_threads.append(threading.current_thread().name)
        return {"ok": True, "echo": request}

    q = JsonQueryable(server, key, handler)
    try:
        first = _wait_reply(client, key, {"a": 1})
        assert first.payload == {"ok": True, "echo": {"a": 1}}
        latencies = [query_json(client, key, {"i": i}).latency_ns for i in range(20)]
        assert all(0 < lat < 200e6 for lat in latencies)
        assert query_json(client, key, None).payload["echo"] == {}
        assert seen_threads[0].startswith("queryable:")  # our worker, not a Zenoh thread
        got = []
        sub = client.declare_subscriber("exolab/test/echo/data", lambda s: got.append(
            s.payload.to_bytes()))
        pub = server.declare_publisher("exolab/test/echo/data")
        end = time.monotonic() + 3
        while not got and time.monotonic() < end:
            pub.put(b"x")
            time.sleep(0.02)
        assert got
        sub.undeclare()
        pub.undeclare()
    finally:
        q.close()


def test_errors_become_replies_and_never_crash_the_worker(pair) -> None:
    server, client = pair
    key = "exolab/test/err/cmd/x"

    def handler(request):
        if request.get("boom"):
            raise RuntimeError("boom")
        return {"ok": True}

    q = JsonQueryable(server, key, handler, on_error=lambda msg: {"ok": False, "error": msg})
    bare = JsonQueryable(server, key + "_bare", handler)
    try:
        _wait_reply(client, key, {})
        _wait_reply(client, key + "_bare", {})
        assert query_json(client, key, {"boom": True}).payload == {
            "ok": False, "error": "internal error: RuntimeError: boom"}
        replies = list(client.get(key, payload=b"{not json", timeout=1.0))
        body = json.loads(replies[0].ok.payload.to_bytes())
        assert body["ok"] is False and "not JSON" in body["error"]
        with pytest.raises(QueryFailedError, match="boom"):
            query_json(client, key + "_bare", {"boom": True})
        assert query_json(client, key, {}).payload == {"ok": True}  # still serving
    finally:
        q.close()
        bare.close()


def test_timeouts(pair) -> None:
    server, client = pair
    t0 = time.monotonic()
    with pytest.raises(QueryTimeoutError, match="no queryable"):
        query_json(client, "exolab/test/none/cmd/x", {}, timeout_s=1.0)
    assert time.monotonic() - t0 < 1.0
    key = "exolab/test/slow/cmd/x"
    q = JsonQueryable(server, key, lambda r: time.sleep(r.get("sleep", 0)) or {"ok": True})
    try:
        _wait_reply(client, key, {})
        t0 = time.monotonic()
        with pytest.raises(QueryTimeoutError, match=r"within 0\.2 s"):
            query_json(client, key, {"sleep": 0.6}, timeout_s=0.2)
        assert 0.15 < time.monotonic() - t0 < 0.6
    finally:
        q.close()


def test_port_clash_is_a_clear_error() -> None:
    port = free_port()
    first = open_session(listen=[port])
    try:
        with pytest.raises(ZenohSetupError, match=str(port)):
            open_session(listen=[port])
    finally:
        first.close()


def test_sessions_in_two_processes() -> None:
    port = free_port()
    script = textwrap.dedent(f"""
        import sys, time
        from devices.zenoh_util import JsonQueryable, open_session
        s = open_session(listen=[{port}])
        q = JsonQueryable(s, "exolab/test/proc/cmd/ping", lambda r: {{"pong": r}})
        print("ready", flush=True)
        sys.stdin.readline()
        q.close(); s.close()
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        client = open_session(connect=[port])
        try:
            reply = _wait_reply(client, "exolab/test/proc/cmd/ping", {"n": 7})
            assert reply.payload == {"pong": {"n": 7}}
            assert reply.latency_ns > 0
        finally:
            client.close()
    finally:
        proc.communicate("\n", timeout=10)
    assert proc.returncode == 0
