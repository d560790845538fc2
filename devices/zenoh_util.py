"""Zenoh with exolab's defaults: sessions, JSON queryables and JSON queries with ack latency.

Defaults (``DESIGN.md``): peer mode, multicast scouting off, explicit endpoints on loopback
(``tcp/127.0.0.1:<port>``), commands as queryables that reply with a JSON acknowledgement.

Pitfalls guarded against
------------------------
- **Discovery without multicast** (eclipse-zenoh/zenoh#2090, dora-rs/dora#1778): multicast
  scouting is disabled and every session gets explicit ``listen``/``connect`` endpoints.
- **Blocking in callbacks / GIL deadlocks** (zenoh-python#434, #106, zenoh#1092): our Zenoh
  callbacks only ``put_nowait`` into a queue; parsing, handler code, replies and sinks run
  on our own worker threads. Never call Zenoh from inside a Zenoh callback.
- **Hanging queries**: a query is finalised only when every ``Query`` object is dropped, so
  the worker calls ``query.drop()`` after replying (also on errors); a handler exception
  becomes a JSON error reply rather than silence. Replies use the query's own key
  expression (replies on disjoint keys are rejected by default).
- **Undeclare before close** (zenoh-python#434, #624): :class:`JsonQueryable.close` and the
  drivers undeclare subscribers, queryables and liveliness tokens before ``session.close()``.
- **Start order and restarts**: ``connect/exit_on_failure`` is false, so a peer may start
  before the one it connects to; the connect retry period is short (100 ms doubling to
  1 s) so a restarted peer is found again within about a second.
- **Port clashes** raise :class:`ZenohSetupError` naming the endpoint (not a bare ``ZError``).
- **Lease**: a hung (not closed) peer is detected after the link lease (Zenoh default 10 s);
  pass ``lease_ms`` to shorten it. A closed or killed process is detected at once (TCP close).
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import zenoh

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
LOOPBACK = "127.0.0.1"
JSON = zenoh.Encoding.APPLICATION_JSON


class ZenohSetupError(RuntimeError):
    """A session could not be opened with the requested configuration."""


class QueryTimeoutError(TimeoutError):
    """No reply arrived within the timeout (or no queryable matched the key)."""


class QueryFailedError(RuntimeError):
    """The queryable answered with ``reply_err`` or with a payload that is not JSON."""


def endpoint(port: int, host: str = LOOPBACK, protocol: str = "tcp") -> str:
    """Zenoh endpoint string, e.g. ``tcp/127.0.0.1:7447``."""
    return f"{protocol}/{host}:{int(port)}"


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port that was free a moment ago (for tests; racy by nature)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def _endpoints(items: Sequence[str | int] | str | int | None, host: str,
               protocol: str) -> list[str]:
    if items is None:
        return []
    if isinstance(items, (str, int)):
        items = [items]
    return [endpoint(i, host, protocol) if isinstance(i, int) else str(i) for i in items]


def session_config(*, listen: Sequence[str | int] | str | int | None = None,
                   connect: Sequence[str | int] | str | int | None = None,
                   host: str = LOOPBACK, mode: Mode = "peer", protocol: str = "tcp",
                   multicast: bool = False, tls: Mapping[str, Any] | None = None,
                   lease_ms: int | None = None, retry_ms: tuple[int, int] = (100, 1000),
                   extra: Mapping[str, Any] | None = None,
                   config_file: str | None = None) -> zenoh.Config:
    """Build a Zenoh configuration with exolab's defaults.

    Parameters
    ----------
    listen, connect : endpoint(s)
        Endpoint strings (``"tcp/10.0.0.5:7447"``) or bare ports, which become
        ``<protocol>/<host>:<port>``.
    host : str
        Address used for bare ports (loopback by default).
    mode : {"peer", "client", "router"}
        Zenoh mode; ``router`` needs a ``listen`` endpoint.
    protocol : str
        Link protocol for bare ports (``tcp``, or ``tls`` with ``tls`` settings).
    multicast : bool
        Enable multicast scouting (off by default: see the module notes).
    tls : mapping, optional
        Passed through to ``transport/link/tls`` (e.g. ``root_ca_certificate``,
        ``listen_certificate``, ``listen_private_key``, ``enable_mtls``).
    lease_ms : int, optional
        Link lease [ms] (how long until a silent peer is declared gone).
    retry_ms : (int, int)
        Initial and maximum connect retry period [ms].
    extra : mapping, optional
        Further ``"path/to/key": value`` insertions (values are JSON-encoded), e.g.
        ``{"access_control": {...}}``.
    config_file : str, optional
        Start from this JSON5 file instead of Zenoh's defaults.
    """
    try:
        conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
        listen_eps = _endpoints(listen, host, protocol)
        connect_eps = _endpoints(connect, host, protocol)
        if mode == "router" and not listen_eps:
            raise ZenohSetupError("router mode needs a listen endpoint")
        settings: dict[str, Any] = {
            "mode": mode,
            "scouting/multicast/enabled": bool(multicast),
            "listen/endpoints": listen_eps,
            "connect/endpoints": connect_eps,
            "connect/exit_on_failure": False,
            "connect/retry": {"period_init_ms": int(retry_ms[0]),
                              "period_max_ms": int(retry_ms[1]),
                              "period_increase_factor": 2},
        }
        if tls:
            settings["transport/link/tls"] = dict(tls)
        if lease_ms is not None:
            settings["transport/link/tx/lease"] = int(lease_ms)
        settings.update(extra or {})
        for key, value in settings.items():
            conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ZenohSetupError(f"bad Zenoh configuration: {exc}") from exc
    return conf


def open_session(**kwargs: Any) -> zenoh.Session:
    """Open a session with :func:`session_config` ``(**kwargs)``.

    Raises :class:`ZenohSetupError` (naming the endpoints) when Zenoh refuses, e.g. when a
    listen port is already taken.
    """
    conf = kwargs.pop("config", None) or session_config(**kwargs)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = f"listen={conf.get_json('listen/endpoints')} " \
                f"connect={conf.get_json('connect/endpoints')}"
        raise ZenohSetupError(f"cannot open Zenoh session ({where}): {exc}") from exc


def to_json_bytes(payload: Any) -> bytes:
    """Compact UTF-8 JSON."""
    return json.dumps(payload, separators=(",", ":"), allow_nan=False).encode("utf-8")


def decode_json(data: bytes | None) -> Any:
    """Decode a JSON payload; an empty or absent payload decodes to ``{}``."""
    if not data:
        return {}
    return json.loads(data.decode("utf-8"))


# ---------------------------------------------------------------------------- queryable
QueryHandler = Callable[[Any], Any]
"""Called on the worker thread with the decoded request; returns the JSON reply object."""
ErrorReply = Callable[[str], Any]
"""Builds the JSON reply for a request that could not be decoded or made the handler raise."""


class JsonQueryable:
    """A queryable whose Zenoh callback only enqueues; a worker thread answers in JSON.

    Parameters
    ----------
    session : zenoh.Session
    key : str
        Key expression served.
    handler : callable
        ``handler(request) -> reply`` (JSON-serialisable), run on the worker thread.
    on_error : callable, optional
        ``on_error(message) -> reply`` for undecodable payloads and handler exceptions;
        without it those get ``reply_err`` with the message.
    max_pending : int
        Queries waiting beyond this are released unanswered (counted in ``refused``), so
        the Zenoh callback never blocks.
    """

    def __init__(self, session: zenoh.Session, key: str, handler: QueryHandler, *,
                 on_error: ErrorReply | None = None, max_pending: int = 64) -> None:
        self.key = key
        self._handler = handler
        self._on_error = on_error
        self._queue: queue.Queue = queue.Queue(maxsize=max_pending)
        self.refused = 0
        self.served = 0
        self._worker = threading.Thread(target=self._run, name=f"queryable:{key}", daemon=True)
        self._worker.start()
        self._queryable = session.declare_queryable(key, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        # Zenoh callback: never block and never call Zenoh here. A refused query is simply
        # released (finalised when this reference goes), so the querier sees no reply.
        try:
            self._queue.put_nowait(query)
        except queue.Full:
            self.refused += 1

    def _error_payload(self, message: str) -> Any:
        return None if self._on_error is None else self._on_error(message)

    def _reply(self, query: zenoh.Query, reply: Any, error: str = "") -> None:
        try:
            if reply is None:
                query.reply_err(error.encode("utf-8") or b"error",
                                encoding=zenoh.Encoding.TEXT_PLAIN)
            else:
                query.reply(query.key_expr, to_json_bytes(reply), encoding=JSON)
        except Exception as exc:  # the querier may be gone; never kill the worker
            log.warning("%s: reply failed: %s", self.key, exc)
        finally:
            query.drop()

    def _run(self) -> None:
        while True:
            query = self._queue.get()
            if query is None:
                return
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                request = decode_json(payload)
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                message = f"payload is not JSON: {exc}"
                self._reply(query, self._error_payload(message), message)
                continue
            try:
                reply = self._handler(request)
            except Exception as exc:
                log.exception("%s: handler failed", self.key)
                message = f"internal error: {type(exc).__name__}: {exc}"
                self._reply(query, self._error_payload(message), message)
                continue
            self.served += 1
            self._reply(query, reply)

    def close(self) -> None:
        """Undeclare the queryable and stop the worker (idempotent)."""
        if self._queryable is not None:
            with contextlib.suppress(zenoh.ZError):
                self._queryable.undeclare()
            self._queryable = None
            self._queue.put(None)
            self._worker.join(timeout=2.0)


def declare_json_queryable(session: zenoh.Session, key: str, handler: QueryHandler,
                           **kwargs: Any) -> JsonQueryable:
    """Declare a :class:`JsonQueryable` (see there)."""
    return JsonQueryable(session, key, handler, **kwargs)


# ---------------------------------------------------------------------------- query
@dataclass(frozen=True)
class JsonReply:
    """The first reply to a query and its round-trip (ack) latency."""

    payload: Any
    latency_ns: int
    key: str


def query_json(session: zenoh.Session, key: str, payload: Any = None, *,
               timeout_s: float = 1.0) -> JsonReply:
    """Send ``payload`` (JSON) to the queryable at ``key`` and wait for its first reply.

    Returns
    -------
    JsonReply
        Decoded reply and the latency from sending to receiving it [ns].

    Raises
    ------
    QueryTimeoutError
        Nothing answered within ``timeout_s`` (or nothing serves ``key``).
    QueryFailedError
        The queryable replied with an error or with a payload that is not JSON.
    """
    body = b"" if payload is None else to_json_bytes(payload)
    t0 = time.perf_counter_ns()
    replies = session.get(key, payload=body, encoding=JSON, timeout=float(timeout_s))
    for reply in replies:
        latency = time.perf_counter_ns() - t0
        if reply.ok is not None:
            data = reply.ok.payload.to_bytes()
            try:
                return JsonReply(decode_json(data), latency, str(reply.ok.key_expr))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise QueryFailedError(f"{key}: reply is not JSON: {exc}") from exc
        message = reply.err.payload.to_bytes().decode("utf-8", "replace")
        if message == "Timeout" and latency >= 0.9 * timeout_s * 1e9:
            break  # Zenoh's own timeout notice, not the queryable's answer
        raise QueryFailedError(f"{key}: error reply: {message}")
    waited = (time.perf_counter_ns() - t0) / 1e9
    if waited < 0.9 * timeout_s:
        raise QueryTimeoutError(f"{key}: no reply: no queryable serves this key "
                                f"(query closed after {waited:.3f} s)")
    raise QueryTimeoutError(f"{key}: no reply within {timeout_s:g} s")


def liveliness_present(session: zenoh.Session, key: str, *, timeout_s: float = 0.5) -> bool:
    """Ask the network whether a liveliness token matching ``key`` exists now (blocking)."""
    replies = session.liveliness().get(key, timeout=float(timeout_s))
    return any(reply.ok is not None for reply in replies)
