"""Byte transports for the force-plate bridge: TCP sockets and pyserial URLs.

``tcp://host:port`` opens a plain TCP socket (``TCP_NODELAY``); anything else goes to
``serial.serial_for_url`` (a device path such as ``/dev/ttyUSB0`` or ``COM3``,
``socket://host:port``, ``rfc2217://...``, ``loop://``). Both give ``read`` (returns ``b""``
when nothing arrived within the poll timeout and raises ``ConnectionError`` when the link is
gone), ``write`` and ``close``.
"""

from __future__ import annotations

import contextlib
import socket
from typing import Protocol
from urllib.parse import urlsplit

__all__ = ["SerialTransport", "TcpTransport", "Transport", "open_transport", "parse_tcp_url"]


class Transport(Protocol):
    def read(self, size: int) -> bytes: ...

    def write(self, data: bytes) -> None: ...

    def close(self) -> None: ...


def parse_tcp_url(url: str) -> tuple[str, int]:
    """``tcp://host:port`` -> (host, port); raises ``ValueError`` on anything else."""
    parts = urlsplit(url)
    if parts.scheme != "tcp" or not parts.hostname or parts.port is None:
        raise ValueError(f"expected tcp://host:port, got {url!r}")
    return parts.hostname, parts.port


class TcpTransport:
    """A connected TCP socket with a short receive poll timeout."""

    def __init__(self, host: str, port: int, *, connect_timeout_s: float = 2.0,
                 poll_s: float = 0.05) -> None:
        self.sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with contextlib.suppress(OSError):
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.settimeout(poll_s)

    def read(self, size: int) -> bytes:
        try:
            data = self.sock.recv(size)
        except TimeoutError:
            return b""
        if not data:
            raise ConnectionError("connection closed by the device")
        return data

    def write(self, data: bytes) -> None:
        self.sock.sendall(data)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()


class SerialTransport:
    """A pyserial port opened from a URL (``serial_for_url``)."""

    def __init__(self, url: str, *, baudrate: int = 921600, poll_s: float = 0.05) -> None:
        import serial  # pyserial; imported here so TCP users never need it

        self._serial_exception = serial.SerialException
        try:
            self.port = serial.serial_for_url(url, baudrate=baudrate, timeout=poll_s,
                                              write_timeout=1.0)
        except (serial.SerialException, ValueError) as exc:
            raise ConnectionError(f"cannot open {url}: {exc}") from exc

    def read(self, size: int) -> bytes:
        try:
            waiting = self.port.in_waiting
            return self.port.read(min(max(waiting, 1), size))
        except self._serial_exception as exc:
            raise ConnectionError(str(exc)) from exc

    def write(self, data: bytes) -> None:
        try:
            self.port.write(data)
        except self._serial_exception as exc:
            raise ConnectionError(str(exc)) from exc

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.port.close()


def open_transport(url: str, *, connect_timeout_s: float = 2.0, poll_s: float = 0.05,
                   baudrate: int = 921600) -> Transport:
    """Open ``url`` (see the module docstring); raises ``OSError`` / ``ConnectionError``."""
    if url.startswith("tcp://"):
        host, port = parse_tcp_url(url)
        return TcpTransport(host, port, connect_timeout_s=connect_timeout_s, poll_s=poll_s)
    return SerialTransport(url, baudrate=baudrate, poll_s=poll_s)
