"""``exolab devices``: list, check, run a twin standalone, decode raw captures."""

from __future__ import annotations

import dataclasses
import enum
import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

import click

from devices.core import DeviceError, Sample
from devices.registry import ConfigError, RigConfig, build_driver, build_twin, load_config
from runtime.commands import InputError

CONFIG_OPTION = click.option(
    "--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
    help="rig configuration (TOML); default: the built-in all-twin rig")


def _config(path: Path | None) -> RigConfig:
    try:
        return load_config(path)
    except ConfigError as exc:
        raise InputError(str(exc)) from exc


@click.group("devices")
def devices_group() -> None:
    """Configured devices: list, check, run a twin, decode captures."""


@devices_group.command("list")
@CONFIG_OPTION
@click.option("--json", "as_json", is_flag=True, help="machine-readable output")
def list_devices(config_path: Path | None, as_json: bool) -> None:
    """List the configured devices, real or twin."""
    cfg = _config(config_path)
    rows = [{"name": d.name, "family": d.family, "kind": d.kind, "options": d.options}
            for d in cfg.devices.values()]
    if as_json:
        click.echo(json.dumps({"source": cfg.source, "devices": rows}, indent=1))
        return
    click.echo(f"devices of {cfg.source}:")
    for r in rows:
        opts = ", ".join(f"{k}={v}" for k, v in r["options"].items())
        click.echo(f"  {r['name']:<12} {r['family']:<11} {r['kind']:<5} {opts}")


def check_rig(cfg: RigConfig, seconds: float, *, seed: int = 0) -> list[dict[str, Any]]:
    """Connect every device (to twins when ``cfg`` is all-twin), stream, report per device."""
    from devices.rig import TwinRig

    counts: dict[str, dict[str, int]] = {n: {} for n in cfg.names()}
    lock = threading.Lock()

    def sink(sample: Sample) -> None:
        with lock:
            per = counts.setdefault(sample.device, {})
            per[sample.stream] = per.get(sample.stream, 0) + 1

    twins = [d for d in cfg.devices.values() if d.kind == "twin"]
    rig = None
    if twins:
        rig = TwinRig(RigConfig({d.name: d for d in twins}, cfg.source), seed=seed).start()
    results: list[dict[str, Any]] = []
    drivers = {}
    try:
        for device in cfg.devices.values():
            opts = rig.driver_options(device.name) if rig and device.kind == "twin" else None
            result: dict[str, Any] = {"device": device.name, "kind": device.kind, "ok": False}
            try:
                driver = build_driver(device, options=opts)
                driver.connect()
                driver.configure()
                driver.start(sink)
                drivers[device.name] = driver
            except (DeviceError, OSError, ValueError) as exc:
                result["error"] = str(exc)
            results.append(result)
        with lock:
            before = {n: dict(c) for n, c in counts.items()}
        t0 = time.monotonic()
        time.sleep(seconds)
        elapsed = time.monotonic() - t0
        for result in results:
            driver = drivers.get(result["device"])
            if driver is None:
                continue
            stats = driver.stats.summary()
            with lock:
                streams = dict(counts.get(result["device"], {}))
            start = before.get(result["device"], {})
            window = {k: v - start.get(k, 0) for k, v in streams.items()}
            frames = sum(streams.values())
            result.update(frames=frames, streams=streams,
                          rate_hz=round(max(window.values(), default=0) / elapsed, 1),
                          bad_frames=stats.get("bad_frames", 0),
                          skipped_bytes=stats.get("skipped_bytes", 0), gaps=stats.get("gaps", 0),
                          ok=frames > 0)
            if frames == 0:
                result["error"] = f"no samples in {seconds:g} s"
    finally:
        for driver in drivers.values():
            try:
                driver.stop()
                driver.close()
            except (DeviceError, OSError):
                pass
        if rig is not None:
            rig.stop()
    return results


@devices_group.command("check")
@CONFIG_OPTION
@click.option("--twin", is_flag=True, help="check against twins instead of the real devices")
@click.option("--seconds", type=click.FloatRange(0.5, 60), default=3.0, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="machine-readable output")
def check(config_path: Path | None, twin: bool, seconds: float, as_json: bool) -> None:
    """Connect, configure and stream each device; a line per device; exit 1 on any failure."""
    cfg = _config(config_path)
    if twin:
        cfg = cfg.with_kind("twin")
    results = check_rig(cfg, seconds)
    if as_json:
        click.echo(json.dumps(results, indent=1))
    else:
        for r in results:
            if r["ok"]:
                click.echo(f"ok    {r['device']:<11} {r['kind']:<5} {r['rate_hz']:>8.1f} Hz "
                           f"{r['frames']:>7} frames  {r['bad_frames']} bad  "
                           f"{r['skipped_bytes']} skipped bytes  {r['gaps']} gaps")
            else:
                click.echo(f"FAIL  {r['device']:<11} {r['kind']:<5} {r.get('error', '')}")
    if not all(r["ok"] for r in results):
        raise SystemExit(1)


@devices_group.command("twin")
@click.argument("name")
@CONFIG_OPTION
@click.option("--port", type=int, default=None, help="TCP/Zenoh port to serve on")
@click.option("--seconds", type=float, default=None, help="stop after this long")
def run_twin(name: str, config_path: Path | None, port: int | None,
             seconds: float | None) -> None:
    """Run one twin standalone so a real driver or another program can talk to it."""
    cfg = _config(config_path)
    if name not in cfg.devices:
        raise InputError(f"no device {name!r}; configured: {', '.join(cfg.names())}")
    device = cfg.devices[name]
    options = dict(device.options)
    options.pop("kind", None)
    if port is not None:
        if device.family in ("imu", "heart"):
            options.update(transport="tcp", port=port)
        else:
            options["port"] = port
    if device.family == "exo" and options.get("interface", "virtual") == "virtual":
        raise InputError("a standalone exoskeleton twin needs a shared CAN interface "
                         "(e.g. interface = 'socketcan', channel = 'vcan0'): python-can's "
                         "'virtual' bus is in-process only")
    twin = build_twin(dataclasses.replace(device, options=options))
    twin.start()
    click.echo(f"{name} twin serving at {twin.address} (Ctrl-C to stop)", err=False)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        stop.wait(seconds)
    except KeyboardInterrupt:
        pass
    finally:
        twin.stop()


# ---------------------------------------------------------------------------- decode
def _jsonable(value: Any) -> Any:
    if hasattr(value, "_asdict"):
        return {k: _jsonable(v) for k, v in value._asdict().items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.name.lower()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, bytes):
        return value.hex()
    try:
        import numpy as np

        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
    except ImportError:  # pragma: no cover
        pass
    return value


def decode_imu(data: bytes, generation: str, mask: int | None) -> dict[str, Any]:
    from devices.bench import TYPICAL_V1_MASK
    from devices.imu import lpbus

    gen = lpbus.Generation.V0 if generation.lower() == "v0" else lpbus.Generation.V1
    fmt = lpbus.DataFormat(gen, mask if mask is not None else TYPICAL_V1_MASK)
    parser = lpbus.LpbusParser()
    frames = parser.feed(data) + parser.flush()
    samples, undecodable = [], 0
    for frame in frames:
        if frame.command == lpbus.Command.GET_IMU_DATA:
            try:
                samples.append(_jsonable(lpbus.decode_imu_data(bytes(frame.payload), fmt)))
            except (lpbus.LpbusDecodeError, ValueError):
                undecodable += 1
        else:
            samples.append({"command": int(frame.command), "length": len(frame.payload)})
    return {"frames": parser.good_frames, "bad_frames": parser.bad_frames + undecodable,
            "skipped_bytes": parser.skipped_bytes, "samples": samples}


def decode_heart(data: bytes) -> dict[str, Any]:
    from devices.heart.pulsesensor import PulseLineParser

    parser = PulseLineParser()
    messages = parser.feed(data) + parser.flush()
    samples = [{"type": type(m).__name__, **_jsonable(m)} for m in messages]
    return {"frames": parser.good_lines, "bad_frames": parser.bad_lines,
            "skipped_bytes": parser.skipped_bytes, "samples": samples}


def decode_forceplate(data: bytes) -> dict[str, Any]:
    from devices.forceplate.codec import FrameParser

    parser = FrameParser()
    messages = parser.feed(data) + parser.flush()
    samples = [{"type": type(m).__name__, **_jsonable(m)} for m in messages]
    bad = parser.bad_crc + parser.bad_header + parser.bad_payload + parser.truncated_frames
    return {"frames": parser.good_frames, "bad_frames": bad,
            "skipped_bytes": parser.skipped_bytes, "samples": samples}


def decode_exo(path: Path) -> dict[str, Any]:
    from devices.exo.logs import decode_capture

    report = decode_capture(path)
    return {"frames": report.frames, "bad_frames": report.bad_frames,
            "skipped_bytes": report.skipped_bytes, "unknown_frames": report.unknown_frames,
            "skipped_lines": report.skipped_lines, "samples": _jsonable(report.samples)}


@devices_group.command("decode")
@click.argument("device", type=click.Choice(["imu", "heart", "forceplate", "exo"]))
@click.argument("file", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--generation", type=click.Choice(["v0", "v1"]), default="v1",
              show_default=True, help="LP-BUS firmware generation (imu)")
@click.option("--mask", type=str, default=None, help="LP-BUS transmit mask, e.g. 0x1199b (imu)")
@click.option("--json", "as_json", is_flag=True, help="machine-readable output")
def decode(device: str, file: Path, generation: str, mask: str | None, as_json: bool) -> None:
    """Decode a raw capture into samples; report good frames, bad frames and skipped bytes."""
    mask_value = None
    if mask is not None:
        try:
            mask_value = int(mask, 0)
        except ValueError as exc:
            raise InputError(f"--mask: {mask!r} is not an integer") from exc
    if device == "exo":
        report = decode_exo(file)
    else:
        data = file.read_bytes()
        if device == "imu":
            report = decode_imu(data, generation, mask_value)
        elif device == "heart":
            report = decode_heart(data)
        else:
            report = decode_forceplate(data)
    if as_json:
        click.echo(json.dumps(report, default=str))
        return
    click.echo(f"{file}: {report['frames']} good frames, {report['bad_frames']} bad frames, "
               f"{report['skipped_bytes']} skipped bytes, {len(report['samples'])} samples")
    for sample in report["samples"][:10]:
        click.echo(f"  {json.dumps(sample, default=str)[:160]}")
    if len(report["samples"]) > 10:
        click.echo(f"  ... {len(report['samples']) - 10} more (use --json)")


DEVICE_GROUPS = (devices_group,)
