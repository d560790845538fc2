"""Run a rig's device services in their own process (``exolab devices serve``).

Each configured device gets its driver behind a device service on a Zenoh bus that listens on
``--port``; with ``--twin`` the twins run here too, around one simulated subject
(:class:`devices.rig.TwinRig`). The runtime (engine, recorder, safety monitor) connects to
that port. Splitting the devices from the recorder puts them on two cores (Python's GIL
otherwise serialises everything), which is what makes dry runs faster than real time, and it
is the same layout as a device service running next to its hardware on another machine.

The process prints one JSON line ``{"ready": true, "port": P, ...}`` on stdout once every
service is up, then serves until SIGTERM or SIGINT. It also serves rig commands for tests and
operators on ``exolab/<rig>/rig/cmd/*``: ``step_off``, ``step_on`` (the simulated subject
leaves or returns to the plate) and ``ping``.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from devices.core import RealClock, ScaledClock
from devices.registry import build_driver, load_config

from .bus import Bus
from .services import DeviceService, ExoService

SWITCH_INTERVAL_S = float(os.environ.get("EXOLAB_SWITCH_INTERVAL_S", "0.01"))
"""GIL switch interval of the device process, s (Python's default is 0.005).

About fifteen threads share one GIL here (twins, drivers, the batcher, Zenoh handlers),
nearly all of them waking many times a second to do a little work. With the default 5 ms a
CPU-bound thread is asked to hand the GIL over every 5 ms and the hand-overs themselves
(futex wake-ups, context switches) become a large part of the load; at ``--speed 4`` the
process then falls behind (exoskeleton acknowledgements wait behind a backlog of telemetry,
streams pause). 10 ms halves the forced hand-overs; threads that block on I/O (nearly all of
them, after a few hundred microseconds) still hand it over at once (D29)."""


def serve(config_path: Path | None, *, twin: bool, port: int, clock_spec: dict | None,
          gait: str, seed: int, stop: threading.Event | None = None,
          announce: Any = None) -> None:
    """Start everything, announce readiness, serve until ``stop`` is set."""
    clock = ScaledClock.from_spec(clock_spec) if clock_spec else RealClock()
    cfg = load_config(config_path)
    if twin:
        cfg = cfg.with_kind("twin")
    stop = stop or threading.Event()
    rig = None
    services: list[DeviceService] = []
    bus = None
    try:
        if twin:
            from devices.rig import TwinRig

            rig = TwinRig(cfg, gait=gait, clock=clock, seed=seed).start()
        vr_port = None
        if rig is not None and "vr" in rig.twins:
            vr_port = int(str(rig.twins["vr"].address).rsplit(":", 1)[1])
        bus = Bus(listen=[port], connect=[vr_port] if vr_port else None, clock=clock)
        for name, device in cfg.devices.items():
            if device.family == "vr":
                continue
            opts = rig.driver_options(name) if rig is not None else None
            driver = build_driver(device, clock=clock, options=opts)
            speed = float(getattr(clock, "speed", 1.0))
            if device.family == "exo" and speed > 1.0 and hasattr(driver, "silence_timeout_s"):
                driver.silence_timeout_s *= speed  # real-time budget in fast dry runs (D20)
            service = (ExoService if device.family == "exo" else DeviceService)(name, driver, bus)
            service.start()
            services.append(service)
        if rig is not None:
            subject = rig.subject
            plate = next((t for t in rig.twins.values()
                          if getattr(t, "family", "") == "forceplate"), None)

            def step_off(_: Any) -> dict[str, Any]:
                (plate.step_off if plate is not None else subject.step_off)()
                return {"ok": True, "applied": {"loaded": False}}

            def step_on(_: Any) -> dict[str, Any]:
                (plate.step_on if plate is not None else subject.step_on)()
                return {"ok": True, "applied": {"loaded": True}}

            bus.serve("rig", "step_off", step_off)
            bus.serve("rig", "step_on", step_on)
        bus.serve("rig", "ping", lambda _: {"ok": True})
        _freeze_heap()
        info = {"ready": True, "port": port, "devices": list(cfg.devices),
                "vr_port": vr_port, "twin": twin}
        (announce or _print_json)(info)
        stop.wait()
    finally:
        for service in reversed(services):
            with contextlib.suppress(Exception):
                if isinstance(service, ExoService):
                    service.zero_now()
            service.stop()
        if bus is not None:
            bus.close()
        if rig is not None:
            rig.stop()


def _freeze_heap() -> None:
    """Move everything alive after start-up (modules, twins, drivers) out of the cyclic
    garbage collector's reach: a full collection over it takes ~0.1 s of real time on a
    loaded machine, 0.7 s of clock time at 7x, longer than the safety monitor's 0.5 s
    stream-silence limit. The samples made afterwards are still collected as usual."""
    gc.collect()
    gc.freeze()


def _exit_with_parent(stop: threading.Event) -> None:
    """Stop (zero torque, close) when the runtime that started us dies, even by kill -9."""
    parent = os.getppid()

    def watch() -> None:
        while not stop.wait(0.2):
            if os.getppid() != parent:
                stop.set()

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _print_json(info: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(info) + "\n")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=None)
    parser.add_argument("--twin", action="store_true")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--clock", type=str, default=None, help="ScaledClock spec (JSON)")
    parser.add_argument("--gait", default="stance")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    _exit_with_parent(stop)
    serve(args.config, twin=args.twin, port=args.port,
          clock_spec=json.loads(args.clock) if args.clock else None, gait=args.gait,
          seed=args.seed, stop=stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
