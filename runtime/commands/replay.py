"""``exolab replay`` (republish a recording on the bus) and ``exolab record`` (record the bus)."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import click

from runtime.commands import InputError
from runtime.commands.run import parse_speed


def _stop_event() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


@click.command("replay")
@click.argument("session_file", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--speed", default="1", show_default=True,
              help="time factor N, or 'max' (as fast as the bus takes it)")
@click.option("--listen", multiple=True, help="Zenoh endpoint or port to listen on")
@click.option("--connect", multiple=True, help="Zenoh endpoint or port to connect to")
@click.option("--rig", default="rig1", show_default=True, help="rig name in the bus keys")
@click.option("--wait-s", type=float, default=0.5, show_default=True,
              help="wait this long for subscribers before the first message")
def replay(session_file: Path, speed: str, listen: tuple[str, ...], connect: tuple[str, ...],
           rig: str, wait_s: float) -> None:
    """Republish a recorded session's streams on the bus as if live."""
    from devices.zenoh_util import ZenohSetupError, open_session
    from replay.io.fast_mcap import McapFormatError
    from runtime.replayer import replay_session

    parsed = parse_speed(speed)
    factor = None if parsed == "max" else float(parsed)
    if not session_file.is_file():
        raise InputError(f"{session_file}: no such file")
    try:
        session = open_session(listen=list(listen) or None, connect=list(connect) or None)
    except ZenohSetupError as exc:
        raise InputError(str(exc)) from None
    stop = _stop_event()
    try:
        time.sleep(wait_s)
        stats = replay_session(session_file, session, rig=rig, speed=factor,
                               should_stop=stop.is_set,
                               progress=lambda s: click.echo(f"\r  replayed {s:7.1f} s",
                                                             nl=False, err=True))
    except McapFormatError as exc:
        raise InputError(str(exc)) from None
    finally:
        session.close()
    click.echo("", err=True)
    click.echo(f"{session_file.name}: {stats.messages} messages on {len(stats.per_topic)} "
               f"topics, {stats.span_s:.1f} s of session in {stats.wall_s:.1f} s wall"
               + (f" (max lag {stats.late_max_s * 1000:.0f} ms)" if factor else ""))


@click.command("record")
@click.argument("out_file", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--listen", multiple=True, help="Zenoh endpoint or port to listen on")
@click.option("--connect", multiple=True, help="Zenoh endpoint or port to connect to")
@click.option("--rig", default="rig1", show_default=True)
@click.option("--idle-stop-s", type=float, default=None,
              help="stop after this many seconds without a message (after the first one)")
@click.option("--duration-s", type=float, default=None, help="stop after this long")
def record(out_file: Path, listen: tuple[str, ...], connect: tuple[str, ...], rig: str,
           idle_stop_s: float | None, duration_s: float | None) -> None:
    """Record every stream on the bus into one MCAP file (Ctrl-C stops)."""
    from runtime.recorder_service import record_bus

    if out_file.exists():
        raise InputError(f"{out_file}: exists (choose a new file)")
    stop = _stop_event()
    result = record_bus(out_file, listen=list(listen) or None, connect=list(connect) or None,
                        rig=rig, idle_stop_s=idle_stop_s, duration_s=duration_s,
                        should_stop=stop.is_set)
    click.echo(f"{out_file}: {result.messages} messages on {len(result.per_topic)} topics "
               f"({result.dropped} dropped)")


REPLAY_GROUPS = (replay, record)
