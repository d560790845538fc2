"""A dry-run rig: every twin of a rig configuration around one simulated subject.

The force-plate twin owns and advances the :class:`~devices.subject.SimulatedSubject`; the IMU
twin reads the subject's chest kinematics from the force-plate twin's latest frame; the
exoskeleton controller twin reads the knee and applies its torque to the same body; the VR
welder's tremor follows the same body's sway. A condition follower watches the VR scene
(balance or welding, LE or HE) and the exoskeleton mode and switches the subject to that TOI's
controller (:meth:`SimulatedSubject.set_condition`), so the simulated person behaves like the
paper's subjects under each condition.

:meth:`TwinRig.driver_options` gives, per device, the options that point its real driver at
its twin (serial URL, TCP URL, CAN channel, Zenoh endpoint).
"""

from __future__ import annotations

import contextlib
import threading
import uuid
from dataclasses import dataclass
from typing import Any

from .core import Clock, Twin
from .registry import DeviceConfig, RigConfig, build_twin
from .subject import Gait, SimulatedSubject, SubjectConfig

# options that configure a family's twin, not its driver (and the reverse)
_TWIN_ONLY = {
    "forceplate": {"faults", "subject", "noise_n", "offset_n", "drift_ppm", "port"},
    "imu": {"transport", "port", "link", "faults", "generation"},
    "heart": {"transport", "port", "link", "output_format", "bpm", "faults"},
    "exo": {"faults", "loop_hz"},
    "vr": {"workpiece", "scene", "elevation", "welder", "faults", "seed", "rate_hz"},
}


@dataclass(frozen=True)
class _Condition:
    scene: str
    elevation: str
    exo_on: bool


def toi_of(scene: str, elevation: str, exo_on: bool) -> int:
    """The paper's TOI number of a condition (1-4 balance, 5-8 welding)."""
    base = 5 if scene == "welding" else 1
    return base + (1 if elevation == "HE" else 0) + (2 if exo_on else 0)


class _ChestFromPlate:
    """IMU chest source reading the force-plate twin's latest subject frame."""

    def __init__(self, plate_twin: Any) -> None:
        from .imu.twin import LatestFrameSource

        self._plate = plate_twin
        self._inner = LatestFrameSource()
        self._last: Any = None

    def latest(self) -> dict[str, float]:
        frame = getattr(self._plate, "latest_frame", None)
        if frame is not None and frame is not self._last:
            self._last = frame
            self._inner.push(frame)
        return self._inner.latest()


class TwinRig:
    """Start every twin of ``config`` around one subject (see module docstring)."""

    def __init__(self, config: RigConfig, *, gait: Gait = "stance", clock: Clock | None = None,
                 seed: int = 0, subject_config: SubjectConfig | None = None) -> None:
        self.config = config
        self.clock = clock
        self.seed = seed
        cfg = subject_config or SubjectConfig(gait=gait, seed=seed)
        self.subject = SimulatedSubject(cfg, start_ns=clock.now_ns() if clock else 0)
        self.twins: dict[str, Twin] = {}
        self._stop = threading.Event()
        self._follower: threading.Thread | None = None
        self._condition: _Condition | None = None
        self.can_channel = f"exolab-{uuid.uuid4().hex[:8]}"

    def _family(self, family: str) -> list[DeviceConfig]:
        return [d for d in self.config.devices.values() if d.family == family]

    def _twin_options(self, device: DeviceConfig) -> dict[str, Any]:
        opts = {k: v for k, v in device.options.items()
                if k in _TWIN_ONLY.get(device.family, set()) or k in ("rate_hz",
                                                                      "sample_rate_hz")}
        if device.family == "exo":
            opts.setdefault("channel", self.can_channel)
            opts.setdefault("interface", "virtual")
        if device.family == "vr":
            from .zenoh_util import free_port

            opts.setdefault("port", free_port())
        return opts

    def start(self) -> TwinRig:
        """Start the twins (force plate first: it owns the subject)."""
        try:
            order = sorted(self.config.devices.values(),
                           key=lambda d: ("forceplate", "exo", "imu", "heart", "vr").index(
                               d.family))
            plate = None
            for device in order:
                cfg = DeviceConfig(device.name, device.family, "twin", self._twin_options(device))
                if device.family == "forceplate":
                    twin = build_twin(cfg, subject=self.subject, clock=self.clock)
                    plate = twin
                elif device.family == "imu":
                    source = _ChestFromPlate(plate) if plate is not None else self.subject
                    twin = build_twin(cfg, subject=source, clock=self.clock)
                else:
                    twin = build_twin(cfg, subject=self.subject, clock=self.clock)
                    if device.family == "exo" and plate is not None:
                        # the plate twin owns the subject's time: the controller only reads
                        # the knee and applies torque, under the plate's lock
                        twin.advance_subject = False
                        twin._subject_lock = plate.subject_lock
                    speed = float(getattr(self.clock, "speed", 1.0))
                    if device.family == "exo" and speed > 1.0:
                        # Faster than real time the watchdog keeps its *real-time* budget
                        # (60 ms): OS scheduling jitter does not shrink with the simulation.
                        twin.config.watchdog_timeout_s *= speed
                twin.start()
                self.twins[device.name] = twin
        except Exception:
            self.stop()
            raise
        self._follower = threading.Thread(target=self._follow, name="rig-conditions",
                                          daemon=True)
        self._follower.start()
        return self

    def stop(self) -> None:
        """Stop every twin (reverse order; idempotent)."""
        self._stop.set()
        if self._follower is not None:
            self._follower.join(timeout=2.0)
        for twin in reversed(list(self.twins.values())):
            with contextlib.suppress(Exception):
                twin.stop()
        self.twins.clear()

    def __enter__(self) -> TwinRig:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ drivers
    def driver_options(self, name: str) -> dict[str, Any]:
        """Options pointing the real driver of ``name`` at its twin."""
        device = self.config.devices[name]
        twin = self.twins[name]
        base = {k: v for k, v in device.options.items()
                if k not in _TWIN_ONLY.get(device.family, set())}
        if device.family in ("forceplate", "imu", "heart"):
            base.pop("rate_hz", None) if device.family == "forceplate" else None
            base.pop("sample_rate_hz", None) if device.family == "heart" else None
            return {**base, "url": twin.address}
        if device.family == "exo":
            return {**base, "interface": "virtual", "channel": twin.address}
        if device.family == "vr":
            port = int(str(twin.address).rsplit(":", 1)[1])
            return {**base, "port": port}
        return base

    # ------------------------------------------------------------------ conditions
    def _current_condition(self) -> _Condition | None:
        vr = next((t for t in self.twins.values() if getattr(t, "family", "") == "vr"), None)
        exo = next((t for t in self.twins.values() if getattr(t, "family", "") == "exo"), None)
        scene, elevation = "balance", "LE"
        if vr is not None:
            state = vr.scene.state
            scene, elevation = state.scene, state.elevation
        exo_on = False
        if exo is not None:
            mode = getattr(exo, "mode", None)
            exo_on = str(getattr(mode, "name", mode)).lower() in ("stiffness", "pd_gravity")
        return _Condition(scene, elevation, exo_on)

    def _follow(self) -> None:
        while not self._stop.wait(0.02):
            try:
                cond = self._current_condition()
            except Exception:
                continue
            if cond is not None and cond != self._condition:
                self._condition = cond
                plate = next((t for t in self.twins.values()
                              if getattr(t, "family", "") == "forceplate"), None)
                lock = getattr(plate, "subject_lock", None) or contextlib.nullcontext()
                with lock:
                    self.subject.set_condition(toi_of(cond.scene, cond.elevation, cond.exo_on),
                                               cond.exo_on)
