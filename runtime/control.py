"""The engine's :class:`~runtime.engine.DeviceControl` over the bus.

Every command is a Zenoh query to the device's service and waits for its acknowledgement;
each command and its ack latency is published as a ``/protocol/commands`` record. Preflight
checks presence (liveliness) and that every required stream delivered samples recently.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from protocols.model import ExoSetting

from .bus import Bus, BusBatch, BusMessage, CommandError

GAIN_NAMES = {"k_r_nm_per_rad": "k_r", "k_p_nm_per_rad": "k_p", "k_d_nm_s_per_rad": "k_d",
              "gamma": "gamma"}

REQUIRED_STREAMS = {
    "forceplate": "/forceplate/wrench",
    "imu": "/imu/imu",
    "heart": "/heart/ppg",
    "exo": "/exo/telemetry_left",
    "vr": "/vr/scene_state",
}


class BusDeviceControl:
    """Commands and checks through the bus (see module docstring)."""

    def __init__(self, bus: Bus, *, timeout_s: float = 3.0,
                 zero_fallback: Callable[[], None] | None = None,
                 recent_s: float = 2.5) -> None:
        self.bus = bus
        self.timeout_s = timeout_s
        self.zero_fallback = zero_fallback
        self.recent_s = recent_s
        self._last_seen: dict[str, int] = {}
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ stream tracking
    def on_message(self, message: BusMessage) -> None:
        with self._lock:
            self._last_seen[message.topic] = self.bus.clock.now_ns()

    def on_batch(self, batch: BusBatch) -> None:
        with self._lock:
            self._last_seen[batch.topic] = self.bus.clock.now_ns()

    def _log(self, command: str, payload: Any, ack: Any = None, error: str | None = None) -> None:
        record = {"command": command, "request": payload, "ok": error is None}
        if ack is not None:
            record["latency_ms"] = round(ack.latency_ns / 1e6, 3)
            record["reply"] = ack.reply
        if error:
            record["error"] = error
        with contextlib.suppress(Exception):
            self.bus.publish("protocol", "commands", record)

    def _command(self, device: str, command: str, payload: dict[str, Any]) -> dict[str, Any]:
        try:
            ack = self.bus.command(device, command, payload, timeout_s=self.timeout_s)
        except CommandError as exc:
            self._log(f"{device}.{command}", payload, error=str(exc))
            raise
        self._log(f"{device}.{command}", payload, ack)
        return ack.reply

    # ------------------------------------------------------------------ DeviceControl
    def preflight(self, required: Sequence[str]) -> dict[str, str]:
        problems: dict[str, str] = {}
        now = self.bus.clock.now_ns()
        for device in required:
            if not self.bus.present(device):
                problems[device] = "not present on the bus (no liveliness token)"
                continue
            topic = REQUIRED_STREAMS.get(device)
            with self._lock:
                seen = self._last_seen.get(topic) if topic else now
            if topic and (seen is None or now - seen > self.recent_s * 1e9):
                problems[device] = f"no samples on {topic} in the last {self.recent_s:g} s"
        return problems

    def set_vr(self, elevation: str, scene: str, workpiece: str | None) -> Mapping[str, Any]:
        reply = self._command("vr", "set_scene", {"scene": scene})
        reply = self._command("vr", "set_elevation", {"elevation": elevation})
        if scene == "welding" and workpiece:
            reply = self._command("vr", "set_workpiece", {"workpiece": workpiece})
        return reply.get("applied", {})

    def set_exo(self, setting: ExoSetting) -> Mapping[str, Any]:
        gains = {GAIN_NAMES[k]: v for k, v in setting.gains().items() if v is not None}
        reply = self._command("exo", "apply", {"mode": setting.mode,
                                               "torque_limit_nm": setting.torque_limit_nm,
                                               "gains": gains})
        return reply.get("applied", {})

    def exo_zero(self) -> None:
        try:
            self._command("exo", "zero", {})
        except Exception:
            if self.zero_fallback is not None:
                with contextlib.suppress(Exception):
                    self.zero_fallback()
