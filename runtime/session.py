"""One subject session end to end: devices, bus, recorder, safety monitor, engine.

``run_session(options)`` wires the parts in this order and tears them down in reverse on every
exit path (normal end, Ctrl-C, SIGTERM, exception), with zero torque first:

1. schedule (seeded, or read back from the file being resumed) and protocol settings;
2. the clock: real time, or one :class:`~devices.core.ScaledClock` shared by every twin,
   driver, the recorder and the engine (``--speed N``; ``max`` also skips idle waits);
3. twins (``--twin``: :class:`devices.rig.TwinRig`) and one driver per device, each behind a
   device service on the Zenoh bus;
4. the recorder, subscribed to every stream; session metadata and attachments (protocol
   files, schedule, rig configuration, calibration);
5. the safety monitor on the same stream, armed while a trial is set up or recording;
6. the engine, whose markers go out on the bus (and so into the file).

Resume (``--resume FILE``): the damaged file is read (everything up to its last complete
chunk), its schedule and completed trials are taken from its metadata and markers, the cut-off
trial gets an ``interrupted`` marker, and a new complete file is written that holds all of the
old data followed by the rest of the session; the damaged original is kept beside it
(``*.crashed.mcap``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import json
import os
import platform
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from importlib import resources
from pathlib import Path
from typing import Any

from devices.core import DEFAULT_CLOCK, RealClock, ScaledClock
from devices.registry import RigConfig, build_driver, load_config
from protocols.loader import load_builtin
from protocols.schedule import Schedule, subject_schedule
from protocols.subjects import check_subject_id
from replay.io.mcap_file import load_session
from scenes_spec import vr as vr_spec
from scenes_spec.keys import MARKERS_TOPIC

from .bus import Bus, BusBatch, BusMessage
from .control import REQUIRED_STREAMS, BusDeviceControl
from .engine import Engine, Event, SessionProgress, State
from .recorder import SessionRecorder
from .safety import SafetyConfig, SafetyMonitor
from .services import DeviceService, ExoService

MAX_SPEED = float(os.environ.get("EXOLAB_MAX_SPEED", "2.5"))
"""Simulated-time factor of ``--speed max`` (idle waits are compressed on top; D17, D29).

The device process (twins, drivers, the bus) is one GIL: on the two-core reference machine
it uses about half a core at real time and saturates between 3x and 4x (a kneeling session at
3x still saw stream silences of 0.3 s real), and a saturated device process falls behind
(telemetry backlog, late acknowledgements, silent streams)."""


@dataclass
class RunOptions:
    """What ``exolab run`` was asked to do."""

    subject: str = "S01"
    gait: str = "stance"
    protocols: str = "A,B"
    twin: bool = True
    speed: float | str = 1.0
    seed: int | None = None
    yes: bool = True
    out: Path = Path("sessions")
    config: Path | None = None
    resume: Path | None = None
    heart_rate_ceiling_bpm: float = 180.0
    trial_seconds: float | None = None  # dry runs only: override every trial's duration
    device_process: bool | None = None  # run the device services in their own process
    #  (default: yes for twins faster than real time, where one process cannot keep up)
    echo: Callable[[str], None] = print
    on_engine: Callable[[Engine], None] | None = None  # tests: reach the engine
    answers: Path | None = None  # questionnaire answers file (runtime.questionnaires)
    ask: Any = None  # console questionnaire prompt (runtime.questionnaires.Ask); None: no console


@dataclass
class SessionResult:
    path: Path
    progress: SessionProgress
    counts: dict[str, int] = field(default_factory=dict)
    safety_events: list[Any] = field(default_factory=list)
    duration_wall_s: float = 0.0


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("exolab", "numpy", "scipy", "eclipse-zenoh", "mcap", "python-can", "pyserial",
                 "cantools"):
        with contextlib.suppress(importlib_metadata.PackageNotFoundError):
            out[dist] = importlib_metadata.version(dist)
    return out


def _settings(gait: str, letters: tuple[str, ...]) -> tuple[dict, dict[str, bytes]]:
    settings, files = {}, {}
    for letter in letters:
        proto = load_builtin(gait, letter)
        for toi in proto.toi_ids:
            settings[(letter, toi)] = proto.trial(toi).exo
        name = f"{gait}_{letter}.toml"
        files[name] = resources.files("protocols").joinpath(name).read_bytes()
    return settings, files


def _clock(speed: float | str) -> tuple[Any, bool]:
    if speed == "max":
        return ScaledClock(MAX_SPEED), True
    value = float(speed)
    if value == 1.0:
        return RealClock(), False
    return ScaledClock(value), False


def _resume_state(path: Path) -> tuple[Schedule, SessionProgress, Any]:
    old = load_session(path)
    meta = old.metadata.get("session")
    if not meta or "schedule" not in meta:
        raise ValueError(f"{path}: not an exolab session (no session metadata with a schedule)")
    schedule = Schedule.from_dict(json.loads(meta["schedule"]))
    progress = SessionProgress()
    open_trial = None
    for _, _, marker in old.messages.get(MARKERS_TOPIC, []):
        kind = marker.get("kind")
        if kind == "toi_start":
            open_trial = marker.get("index")
        elif kind == "toi_stop":
            if marker.get("status") == "completed":
                progress.completed.add(int(marker["index"]))
            open_trial = None
    if open_trial is not None:
        progress.interrupted.append(int(open_trial))
    return schedule, progress, old


class _Status:
    """Operator-facing progress lines (state changes and a periodic live status)."""

    def __init__(self, echo: Callable[[str], None], clock: Any) -> None:
        self.echo = echo
        self.clock = clock
        self.latest_raw: dict[str, BusMessage] = {}
        self.rates: dict[str, int] = {}
        self._lock = threading.Lock()

    def on_message(self, message: BusMessage) -> None:
        with self._lock:
            self.latest_raw[message.topic] = message
            self.rates[message.topic] = self.rates.get(message.topic, 0) + 1

    def on_batch(self, batch: BusBatch) -> None:
        with self._lock:
            self.latest_raw[batch.topic] = batch.last()
            self.rates[batch.topic] = self.rates.get(batch.topic, 0) + len(batch)

    def on_state(self, state: State, trial: Any) -> None:
        if trial is None or state in (State.SAFE,):
            return
        what = f"trial {trial.index}/{8 if trial.index <= 8 else trial.index} TOI {trial.toi} " \
               f"({trial.case})"
        if state == State.RECORDING:
            self.echo(f"  recording {what} for {trial.duration_s:g} s")
        elif state == State.REST:
            self.echo(f"  rest {trial.rest_after_s:g} s after {what}")
        elif state == State.PAUSED:
            self.echo(f"  PAUSED during {what}: exoskeleton at zero torque")

    def line(self) -> str:
        with self._lock:
            raw = dict(self.latest_raw)
        wrench = raw["/forceplate/wrench"].data if "/forceplate/wrench" in raw else {}
        beat = raw["/heart/beat"].data if "/heart/beat" in raw else {}
        exo = raw["/exo/telemetry_left"].data if "/exo/telemetry_left" in raw else {}
        cop = wrench.get("cop_x_m")
        parts = [f"COP {1e3 * cop:+.1f} mm" if isinstance(cop, float) else "COP -",
                 f"HR {beat.get('bpm', 0):.0f} bpm" if beat else "HR -",
                 f"exo {exo.get('measured_torque_nm', exo.get('torque_measured_nm', 0.0)):+.1f} "
                 f"N m" if exo else "exo -"]
        return " | ".join(parts)


def run_session(options: RunOptions) -> SessionResult:
    """Run (or resume) one session; return the session file and what was done."""
    wall0 = time.monotonic()
    echo = options.echo
    old = None
    if options.resume is not None:
        schedule, progress, old = _resume_state(Path(options.resume))
    else:
        check_subject_id(options.subject)
        seed = options.seed if options.seed is not None else int(time.time()) % 100_000
        schedule = subject_schedule(options.subject, options.gait, options.protocols, seed=seed)
        if options.trial_seconds is not None:
            if not options.twin:
                raise ValueError("--trial-seconds is for dry runs on twins only")
            schedule = with_trial_seconds(schedule, options.trial_seconds)
        progress = SessionProgress()
    letters = tuple(p.letter for p in schedule.protocols)
    settings, protocol_files = _settings(schedule.gait, letters)
    speed = options.speed
    if old is not None:
        meta = old.metadata.get("session", {})
        if speed is None:  # resume at the recorded speed
            recorded = meta.get("speed", "1")
            speed = recorded if recorded == "max" else float(recorded)
        options.twin = options.twin or meta.get("twin") == "true"
    clock, skip_idle = _clock(1.0 if speed is None else speed)
    rig_config: RigConfig = load_config(options.config)
    if options.twin:
        rig_config = rig_config.with_kind("twin")
    elif clock is not DEFAULT_CLOCK and not isinstance(clock, RealClock):
        raise ValueError("--speed other than 1 needs --twin (real devices run in real time)")

    out_dir = Path(options.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    if old is not None:
        source = Path(options.resume)
        path = source
        crashed = source.with_suffix(".crashed.mcap")
        source.replace(crashed)
    else:
        stamp = time.strftime("%Y%m%dT%H%M%S")
        path = out_dir / f"{schedule.subject}_{schedule.gait}_{stamp}.mcap"

    rig = None
    services: list[DeviceService] = []
    bus = recorder = safety = None
    exo_service: ExoService | None = None
    status = _Status(echo, clock)
    counts: dict[str, int] = {}
    stop_signal = threading.Event()
    previous_handler = signal.getsignal(signal.SIGTERM)

    def on_sigterm(signum: int, frame: Any) -> None:
        stop_signal.set()
        raise KeyboardInterrupt("SIGTERM")

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_sigterm)
    device_proc = None
    separate = options.device_process
    if separate is None:
        separate = options.twin and isinstance(clock, ScaledClock)
    try:
        vr_port = None
        if separate:
            device_proc, info = _start_device_process(options, clock, schedule)
            vr_port = info.get("vr_port")
            bus = Bus(connect=[info["port"]] + ([vr_port] if vr_port else []), clock=clock)
        else:
            if options.twin:
                from devices.rig import TwinRig

                rig = TwinRig(rig_config, gait=schedule.gait, clock=clock,
                              seed=schedule.seed).start()
            if rig is not None and "vr" in rig.twins:
                vr_port = int(str(rig.twins["vr"].address).rsplit(":", 1)[1])
            elif "vr" in rig_config.devices:
                vr_port = int(rig_config.devices["vr"].options.get("port", vr_spec.DEFAULT_PORT))
            bus = Bus(connect=[vr_port] if vr_port else None, clock=clock)

        schemas = dict(vr_spec.mcap_schemas())
        recorder = SessionRecorder(path, schemas=schemas, clock=clock.now_ns,
                                   flush_interval_s=0.025)
        recorder.start({
            "subject": schedule.subject, "gait": schedule.gait, "protocols": ",".join(letters),
            "seed": schedule.seed, "schedule": json.dumps(schedule.to_dict()),
            "software": _versions(), "speed": str(speed), "twin": options.twin,
            "config": {n: {"family": d.family, "kind": d.kind, **d.options}
                       for n, d in rig_config.devices.items()},
            "resumed_from": str(options.resume) if options.resume else "",
        })
        for name, data in protocol_files.items():
            recorder.attach(name, data, "application/toml")
        recorder.attach("schedule.json", schedule.to_json().encode(), "application/json")
        if old is not None:
            _copy_old(old, recorder)

        def record(batch: BusBatch) -> None:
            recorder.write_batch(batch.topic, batch.payloads, batch.log_times,
                                 batch.publish_times)
            counts[batch.topic] = counts.get(batch.topic, 0) + len(batch)

        bus.add_batch_sink(record)
        bus.add_batch_sink(status.on_batch)

        for name, device in rig_config.devices.items():
            if device.family == "vr" or separate:
                continue  # the scene peer is on the bus itself (scenes_spec.vr contract)
            opts = rig.driver_options(name) if rig is not None else None
            driver = build_driver(device, clock=clock, options=opts)
            speed = float(getattr(clock, "speed", 1.0))
            if device.family == "exo" and speed > 1.0 and hasattr(driver, "silence_timeout_s"):
                driver.silence_timeout_s *= speed  # real-time budget in fast dry runs (D20)
            service_cls = ExoService if device.family == "exo" else DeviceService
            service = service_cls(name, driver, bus)
            service.start()
            services.append(service)
            if device.family == "exo":
                exo_service = service  # type: ignore[assignment]

        def zero_direct() -> None:
            if exo_service is not None:
                with contextlib.suppress(Exception):
                    exo_service.zero_now()
            elif "exo" in rig_config.devices:
                with contextlib.suppress(Exception):
                    bus.command("exo", "zero", {}, timeout_s=0.5)

        control = BusDeviceControl(bus, zero_fallback=zero_direct)
        bus.add_batch_sink(control.on_batch)
        engine_holder: dict[str, Engine] = {}

        def pause(reason: str) -> None:
            if "engine" in engine_holder:
                engine_holder["engine"].post(Event("pause", reason=reason, source="safety"))

        def resume(reason: str) -> None:
            if "engine" in engine_holder:
                engine_holder["engine"].post(Event("resume", reason=reason, source="safety"))

        def notify(event: Any) -> None:
            with contextlib.suppress(Exception):
                bus.publish("protocol", "safety", {"cause": event.cause, "active": event.active,
                                                   "detail": event.detail})
            echo(f"  safety: {'ACTIVE' if event.active else 'cleared'} {event.cause}: "
                 f"{event.detail}")

        def clear_exo_fault() -> bool:
            try:
                reply = bus.command("exo", "clear", {}, timeout_s=1.0).reply
            except Exception:
                return False
            state = str((reply.get("applied") or {}).get("state", "")).lower()
            return state != "fault"

        safety = SafetyMonitor(zero=zero_direct, pause=pause, resume=resume, clock=clock,
                               clear_exo_fault=clear_exo_fault if options.yes else None,
                               config=SafetyConfig(
                                   heart_rate_ceiling_bpm=options.heart_rate_ceiling_bpm),
                               notify=notify)
        bus.add_batch_sink(safety.on_batch)
        safety.start()
        required_topics = [REQUIRED_STREAMS[d.family] for d in rig_config.devices.values()
                           if d.family in REQUIRED_STREAMS and d.family != "vr"]

        def on_state(state: State, trial: Any) -> None:
            status.on_state(state, trial)
            if state in (State.RECORDING,):
                safety.arm(required_topics)
            elif state in (State.REST, State.DONE, State.ABORTED, State.SAFE):
                safety.disarm()

        def marker(kind: str, fields: dict[str, Any]) -> None:
            bus.publish("protocol", "markers", {"kind": kind, **fields})

        if progress.interrupted and old is not None:
            marker("toi_stop", {"index": progress.interrupted[-1], "status": "interrupted",
                                "reason": "crash (recovered on resume)"})
        # wait until every required stream is flowing before preflight
        _wait_streams(control, rig_config, clock, timeout_s=10.0)
        done_phases = {m.get("phase") for _, _, m in (old.messages.get(MARKERS_TOPIC, [])
                                                      if old is not None else [])
                       if m.get("kind") == "questionnaire"}

        def questionnaire(phase: str) -> dict[str, Any] | None:
            if phase in done_phases:  # answered before the crash this run resumes
                return None
            return _questionnaire(phase, options, schedule.seed, echo)

        engine = Engine(schedule, settings, control, marker, clock, skip_idle=skip_idle,
                        auto_resume=options.yes, progress=progress, on_state=on_state,
                        preflight_devices=list(rig_config.devices),
                        questionnaire=questionnaire)
        engine_holder["engine"] = engine
        if separate:  # a full cyclic GC pass over the start-up heap stalls every stream
            gc.collect()
            gc.freeze()
        if options.on_engine is not None:
            options.on_engine(engine)
        echo(f"session {schedule.subject} ({schedule.gait}, protocols {','.join(letters)}, "
             f"seed {schedule.seed}) -> {path}")
        engine.run()
    finally:
        if exo_service is not None:
            with contextlib.suppress(Exception):
                exo_service.zero_now()
        if safety is not None:
            safety.stop()
        for service in reversed(services):
            service.stop()
        if bus is not None:
            bus.wait_idle(2.0)
        if recorder is not None:
            with contextlib.suppress(Exception):
                recorder.close()
        if bus is not None:
            if device_proc is not None:
                with contextlib.suppress(Exception):
                    bus.command("exo", "zero", {}, timeout_s=0.5)
            bus.close()
        if rig is not None:
            rig.stop()
        if device_proc is not None:
            _stop_device_process(device_proc)
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, previous_handler)
    return SessionResult(path=path, progress=progress, counts=counts,
                         safety_events=list(safety.events) if safety else [],
                         duration_wall_s=time.monotonic() - wall0)


def _questionnaire(phase: str, options: RunOptions, seed: int,
                   echo: Callable[[str], None]) -> dict[str, Any]:
    """Administer one phase's questionnaires (source: file, console, simulated or none)."""
    from protocols import load_questionnaires
    from runtime.questionnaires import administer, load_answers

    qset = load_questionnaires(phase)
    if options.answers is not None:
        answers = load_answers(options.answers).get(phase)
        if answers is not None:
            return administer(qset, source="file", answers=answers,
                              answers_file=str(options.answers))
    if options.ask is not None:
        echo(f"{qset.title}")
        return administer(qset, source="operator", ask=options.ask)
    if options.twin:
        return administer(qset, source="simulated", seed=seed)
    echo(f"  {phase}-session questionnaires not administered (unattended, no --answers file)")
    return administer(qset, source="not_administered")


def _start_device_process(options: RunOptions, clock: Any, schedule: Schedule
                          ) -> tuple[subprocess.Popen, dict[str, Any]]:
    """Start ``runtime.device_host`` with the shared clock; wait for its ready line."""
    from devices.zenoh_util import free_port

    port = free_port()
    cmd = [sys.executable, "-m", "runtime.device_host", "--port", str(port), "--gait",
           schedule.gait, "--seed", str(schedule.seed)]
    if options.twin:
        cmd.append("--twin")
    if options.config is not None:
        cmd += ["--config", str(options.config)]
    if isinstance(clock, ScaledClock):
        cmd += ["--clock", json.dumps(clock.spec())]
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(root), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=None, text=True, env=env,
                            cwd=root)
    deadline = time.monotonic() + 60.0
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        with contextlib.suppress(ValueError):
            info = json.loads(line)
            if info.get("ready"):
                threading.Thread(target=_drain, args=(proc.stdout,), daemon=True).start()
                return proc, info
    _stop_device_process(proc)
    raise RuntimeError(f"the device process did not start (exit code {proc.poll()})")


def _drain(stream: Any) -> None:
    for _ in stream:
        pass


def _stop_device_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def with_trial_seconds(schedule: Schedule, seconds: float) -> Schedule:
    """The schedule with every trial lasting ``seconds`` (start offsets recomputed)."""
    if not seconds > 0:
        raise ValueError(f"trial seconds must be positive, got {seconds}")
    clock, trials = 0.0, []
    for t in schedule.trials:
        trials.append(dataclasses.replace(t, duration_s=float(seconds), start_offset_s=clock))
        clock += t.countdown_s + float(seconds) + t.rest_after_s
    return dataclasses.replace(schedule, trials=tuple(trials))


def _wait_streams(control: BusDeviceControl, rig_config: RigConfig, clock: Any,
                  timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    families = [d.family for d in rig_config.devices.values()]
    while time.monotonic() < end:
        if not control.preflight(families):
            return
        time.sleep(0.05)


def _copy_old(old: Any, recorder: SessionRecorder) -> None:
    """Write the recovered records of a crashed file into the new one (resume)."""
    for name, attachment in old.attachments.items():
        if name not in ("schedule.json",) and not name.endswith(".toml"):
            recorder.attach(name, attachment.data, attachment.media_type, attachment.log_time)
    for topic, messages in old.messages.items():
        for log_time, publish_time, payload in messages:
            while not recorder.write(topic, payload, log_time_ns=log_time,
                                     publish_time_ns=publish_time):
                time.sleep(0.001)


def main_echo(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()
