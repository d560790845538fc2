"""Zenoh key expressions and MCAP topic names.

Keys follow ``exolab/<rig>/<device>/<stream>``; commands are queryables under
``exolab/<rig>/<device>/cmd/<command>`` that reply with an acknowledgement; device presence is
a liveliness token at ``exolab/<rig>/<device>/alive``. The MCAP topic of a stream is
``/<device>/<stream>``.
"""

from __future__ import annotations

import re

PREFIX = "exolab"
DEFAULT_RIG = "rig1"
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")

DEVICES = ("forceplate", "imu", "heart", "exo", "vr")


def _check(*parts: str) -> None:
    for part in parts:
        if not _NAME.match(part):
            raise ValueError(f"invalid key segment {part!r}: use letters, digits, _ and -")


def stream_key(device: str, stream: str, rig: str = DEFAULT_RIG) -> str:
    """Zenoh key of a published stream."""
    _check(rig, device, stream)
    return f"{PREFIX}/{rig}/{device}/{stream}"


def command_key(device: str, command: str, rig: str = DEFAULT_RIG) -> str:
    """Zenoh key of a command queryable."""
    _check(rig, device, command)
    return f"{PREFIX}/{rig}/{device}/cmd/{command}"


def liveliness_key(device: str, rig: str = DEFAULT_RIG) -> str:
    """Zenoh liveliness token announcing a device service."""
    _check(rig, device)
    return f"{PREFIX}/{rig}/{device}/alive"


def all_streams_key(rig: str = DEFAULT_RIG) -> str:
    """Key expression matching every stream of a rig (for the recorder)."""
    _check(rig)
    return f"{PREFIX}/{rig}/*/*"


def mcap_topic(device: str, stream: str) -> str:
    """MCAP channel topic of a stream."""
    _check(device, stream)
    return f"/{device}/{stream}"


MARKERS_TOPIC = "/protocol/markers"
HEALTH_TOPIC = "/health/streams"
