"""The ``can.Message`` the exoskeleton driver and twin send.

python-can's ``virtual`` interface (every dry run) deep-copies each sent message once per
receiving bus, and ``can.Message.__deepcopy__`` copies its ``bytearray`` through the generic
``copy`` machinery, a few microseconds per frame at 400+ frames per simulated second.
:class:`WireMessage` is a ``can.Message`` whose deep copy builds the copy directly: a plain
``can.Message`` with the same fields and its own copy of the data, which is all a deep copy
of a message is. Other interfaces never copy and see an ordinary ``can.Message``.
"""

from __future__ import annotations

import copy
from typing import Any

import can

__all__ = ["WireMessage"]

_ATOMIC = (str, int, type(None))


class WireMessage(can.Message):
    """A ``can.Message`` with a cheap, still deep, ``__deepcopy__``."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        channel = self.channel
        return can.Message(
            timestamp=self.timestamp, arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id, is_remote_frame=self.is_remote_frame,
            is_error_frame=self.is_error_frame,
            channel=channel if isinstance(channel, _ATOMIC) else copy.deepcopy(channel, memo),
            dlc=self.dlc, data=bytearray(self.data), is_fd=self.is_fd, is_rx=self.is_rx,
            bitrate_switch=self.bitrate_switch,
            error_state_indicator=self.error_state_indicator)
