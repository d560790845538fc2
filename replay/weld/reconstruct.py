"""Rebuild a trial's weld (mask and screenshot) from the recorded VR streams.

Inputs are the decoded JSON payloads of one trial as recorded in MCAP: ``/vr/ink``,
``/vr/weld_gun`` and ``/vr/scene_state`` (contract :mod:`scenes_spec.vr`).

Primary source: ink
    Every ink message is one capsule ``(u0, v0) -> (u1, v1)`` of radius ``radius_m`` in the
    plate frame; the plate's ink is their union (``workpieces.rasterize_ink``), exactly what
    the scene's screenshot shows.
Fallback: weld gun (only when no valid ink message exists)
    The scene deposits in every frame with ``trigger and contact``; the segment runs from the
    previous deposit of the stroke to the tip's ``(u, v)``. So we replay the frames in counter
    order: a frame with ``trigger and contact`` deposits at the tip projected on the plate
    plane (``n`` dropped: the contract's ``position_m`` is already ``(u, v, n)`` in the plate
    frame); the first deposit of a stroke is a point, the next ones join the previous
    deposit; a received frame without deposit ends the stroke. Radius = the workpiece's
    ``ink_radius_m`` (contract: ``radius_m`` equals it). Assumptions: (1) the recorded
    ``trigger`` and ``contact`` flags are the scene's own; (2) frames lost in transport
    (``weld_gun`` is sent with congestion control *drop*; counter gaps) deposited like their
    neighbours: two deposits at most ``max_gap_frames`` missing frames apart are joined by one
    straight capsule, a longer gap starts a new stroke; (3) a message with ``frame: "lab"``
    (not contract 1.0; accepted for lab-frame trackers) is mapped into the plate frame with
    the latest ``plate_pose_lab``: ``p_plate = R(q)^T (p_lab - o)``.
Plate clears
    ``set_workpiece`` loads a clean plate (even with the same ID) and restarts ``stroke`` at 0;
    ``scene_state.state.ink_segments`` counts the segments since then. Events are replayed in
    ``device_time_ns`` order (one scene clock; ink and gun before a scene state of the same
    time) and the plate is cleared when (a) an ink or gun message names another workpiece
    than the previous one, (b) an ink ``stroke`` number decreases, or (c) a scene state
    reports another workpiece or fewer segments ``k`` than held since the last clear ``n``:
    only the newest ``k`` are kept. The weld is the plate at the end: its segments of the
    requested workpiece.
Malformed messages
    Skipped and counted under a reason naming the stream and field
    (``"ink.u0_m: not a finite number"``); nothing raises.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scenes_spec import vr
from scenes_spec.workpieces import (
    Workpiece,
    get_workpiece,
    rasterize_ink,
    rasterize_target,
    render_image,
)

from .score import WeldScore, score_masks

MAX_GAP_FRAMES = 3
"""Default longest run of lost weld_gun frames bridged inside a stroke (fallback)."""

_INK_FIELDS = ("u0_m", "v0_m", "u1_m", "v1_m")


class _BadMessageError(Exception):
    """A malformed message; ``str`` is the skip reason."""


def _field(msg: Mapping[str, Any], stream: str, name: str) -> Any:
    if name not in msg:
        raise _BadMessageError(f"{stream}.{name}: missing")
    return msg[name]


def _number(msg: Mapping[str, Any], stream: str, name: str) -> float:
    value = msg.get(name)
    if type(value) is float or type(value) is int:  # bool excluded on purpose
        if math.isfinite(value):
            return float(value)
    elif name not in msg:
        raise _BadMessageError(f"{stream}.{name}: missing")
    raise _BadMessageError(f"{stream}.{name}: not a finite number")


def _integer(msg: Mapping[str, Any], stream: str, name: str) -> int:
    value = msg.get(name)
    if type(value) is int and value >= 0:
        return value
    value = _field(msg, stream, name)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise _BadMessageError(f"{stream}.{name}: not a non-negative integer")
    return int(value)


def _flag(msg: Mapping[str, Any], stream: str, name: str) -> bool:
    value = _field(msg, stream, name)
    if not isinstance(value, bool):
        raise _BadMessageError(f"{stream}.{name}: not a boolean")
    return value


def _text(msg: Mapping[str, Any], stream: str, name: str) -> str:
    value = _field(msg, stream, name)
    if not isinstance(value, str) or not value:
        raise _BadMessageError(f"{stream}.{name}: not a non-empty string")
    return value


def _vector(msg: Mapping[str, Any], stream: str, name: str, n: int) -> np.ndarray:
    value = _field(msg, stream, name)
    if not isinstance(value, list | tuple) or len(value) != n or any(
            isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x)
            for x in value):
        raise _BadMessageError(f"{stream}.{name}: not {n} finite numbers")
    return np.asarray(value, dtype=float)


@dataclass(frozen=True)
class _Event:
    """One replayed event: a segment deposit or a scene state."""

    time_ns: int
    order: int  # 0 = deposit, 1 = scene state (deposits first at equal times)
    seq: int
    workpiece: str
    segment: tuple[float, float, float, float, float] | None = None
    stroke: int | None = None
    ink_segments: int | None = None


@dataclass
class WeldReconstruction:
    """The weld of one trial.

    Attributes
    ----------
    workpiece : Workpiece
        The scored workpiece.
    image : numpy.ndarray, (rows, cols, 3) uint8
        Screenshot raster in the workpiece's palette (``workpieces.render_image``).
    weld : numpy.ndarray of bool
        ``W``: the ink on the plate.
    target : numpy.ndarray of bool
        ``T``: the workpiece's target band.
    segments : numpy.ndarray, (n, 5)
        The segments used, rows ``(u0, v0, u1, v1, r)`` [m].
    source : str
        ``ink``, ``weld_gun`` (fallback) or ``none`` (no usable message: empty weld).
    counts : dict
        ``segments_used``, ``ink_messages``, ``gun_messages``, ``scene_states`` (received),
        ``cleared_segments`` (dropped by plate clears), ``plate_clears``,
        ``other_workpiece_segments`` (on the final plate but of another workpiece than the
        requested one: not used),
        ``bridged_gun_gaps``, ``ink_counter_gaps`` (ink messages missing by counter),
        ``missing_segments`` (the last scene state counts more segments than we hold),
        ``skipped`` (total malformed).
    skipped : dict
        Reason -> number of malformed messages skipped.
    """

    workpiece: Workpiece
    image: np.ndarray
    weld: np.ndarray
    target: np.ndarray
    segments: np.ndarray
    source: str
    counts: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)

    def score(self) -> WeldScore:
        """Score ``W`` against ``T`` with the workpiece's reference cross-sections."""
        return score_masks(self.target, self.weld, self.workpiece)


# ---------------------------------------------------------------------------- parsing
def _parse_ink(messages: Iterable[Any], skipped: Counter[str]) -> tuple[list[_Event], int, int]:
    events: list[_Event] = []
    counters: list[int] = []
    total = 0
    for seq, msg in enumerate(messages):
        total += 1
        try:
            if not isinstance(msg, Mapping):
                raise _BadMessageError("ink: not a JSON object")
            t = _integer(msg, "ink", "device_time_ns")
            wp = _text(msg, "ink", "workpiece")
            stroke = _integer(msg, "ink", "stroke")
            u0, v0, u1, v1 = (_number(msg, "ink", k) for k in _INK_FIELDS)
            r = _number(msg, "ink", "radius_m")
            if not 0.0 < r <= 0.05:
                raise _BadMessageError("ink.radius_m: outside (0, 0.05] m")
            if "counter" in msg:
                counters.append(_integer(msg, "ink", "counter"))
        except _BadMessageError as exc:
            skipped[str(exc)] += 1
            continue
        events.append(_Event(t, 0, seq, wp, (u0, v0, u1, v1, r), stroke))
    gaps = 0
    if counters:
        c = np.unique(np.asarray(counters))
        gaps = int(c[-1] - c[0] + 1 - len(c))
    return events, total, gaps


@dataclass(frozen=True)
class _Frame:
    counter: int
    time_ns: int
    workpiece: str
    frame: str
    position: np.ndarray
    deposit: bool
    seq: int


def _parse_gun(messages: Iterable[Any], skipped: Counter[str]) -> tuple[list[_Frame], int]:
    frames: list[_Frame] = []
    total = 0
    for seq, msg in enumerate(messages):
        total += 1
        try:
            if not isinstance(msg, Mapping):
                raise _BadMessageError("weld_gun: not a JSON object")
            counter = _integer(msg, "weld_gun", "counter")
            t = _integer(msg, "weld_gun", "device_time_ns")
            wp = _text(msg, "weld_gun", "workpiece")
            frame = _text(msg, "weld_gun", "frame")
            if frame not in ("workpiece", "lab"):
                raise _BadMessageError("weld_gun.frame: not 'workpiece' (or 'lab')")
            pos = _vector(msg, "weld_gun", "position_m", 3)
            deposit = _flag(msg, "weld_gun", "trigger") and _flag(msg, "weld_gun", "contact")
        except _BadMessageError as exc:
            skipped[str(exc)] += 1
            continue
        frames.append(_Frame(counter, t, wp, frame, pos, deposit, seq))
    return frames, total


@dataclass(frozen=True)
class _State:
    time_ns: int
    workpiece: str
    ink_segments: int
    plate_origin: np.ndarray
    plate_q: np.ndarray
    seq: int


def _parse_states(messages: Iterable[Any], skipped: Counter[str]) -> tuple[list[_State], int]:
    states: list[_State] = []
    total = 0
    for seq, msg in enumerate(messages):
        total += 1
        try:
            if not isinstance(msg, Mapping):
                raise _BadMessageError("scene_state: not a JSON object")
            t = _integer(msg, "scene_state", "device_time_ns")
            state = _field(msg, "scene_state", "state")
            if not isinstance(state, Mapping):
                raise _BadMessageError("scene_state.state: not an object")
            wp = _text(state, "scene_state.state", "workpiece")
            k = _integer(state, "scene_state.state", "ink_segments")
            pose = _field(state, "scene_state.state", "plate_pose_lab")
            if not isinstance(pose, Mapping):
                raise _BadMessageError("scene_state.state.plate_pose_lab: not an object")
            origin = _vector(pose, "scene_state.state.plate_pose_lab", "position_m", 3)
            q = _vector(pose, "scene_state.state.plate_pose_lab", "orientation_wxyz", 4)
            if abs(float(np.linalg.norm(q)) - 1.0) > vr.QUATERNION_TOLERANCE:
                raise _BadMessageError("scene_state.state.plate_pose_lab.orientation_wxyz: "
                                       "not a unit quaternion")
        except _BadMessageError as exc:
            skipped[str(exc)] += 1
            continue
        states.append(_State(t, wp, k, origin, q, seq))
    return states, total


def _rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (columns = child axes)."""
    return np.column_stack([vr.rotate(q, e) for e in np.eye(3)])


def _gun_segments(frames: list[_Frame], states: list[_State], max_gap_frames: int,
                  skipped: Counter[str], counts: Counter[str]) -> list[_Event]:
    """Deposit events rebuilt from weld-gun frames (see the module docstring)."""
    frames = sorted(frames, key=lambda f: (f.counter, f.time_ns))
    states_by_time = sorted(states, key=lambda s: s.time_ns)
    state_times = [s.time_ns for s in states_by_time]
    events: list[_Event] = []
    last: tuple[int, str, float, float] | None = None  # counter, workpiece, u, v
    for f in frames:
        if not f.deposit:
            last = None
            continue
        if f.frame == "lab":
            i = int(np.searchsorted(state_times, f.time_ns, side="right")) - 1
            if i < 0:
                skipped["weld_gun.frame: 'lab' before any scene_state plate_pose_lab"] += 1
                continue
            st = states_by_time[i]
            u, v, _ = _rotation(st.plate_q).T @ (f.position - st.plate_origin)
        else:
            u, v = float(f.position[0]), float(f.position[1])
        try:
            radius = get_workpiece(f.workpiece).ink_radius_m
        except KeyError:
            skipped[f"weld_gun.workpiece: unknown workpiece {f.workpiece!r}"] += 1
            last = None
            continue
        joined = (last is not None and last[1] == f.workpiece
                  and 0 < f.counter - last[0] <= max_gap_frames + 1)
        if joined and last is not None:
            if f.counter - last[0] > 1:
                counts["bridged_gun_gaps"] += 1
            seg = (last[2], last[3], float(u), float(v), radius)
        else:
            seg = (float(u), float(v), float(u), float(v), radius)
        events.append(_Event(f.time_ns, 0, f.seq, f.workpiece, seg, None))
        last = (f.counter, f.workpiece, float(u), float(v))
    return events


# ---------------------------------------------------------------------------- replay
def _replay(events: list[_Event], counts: Counter[str]) -> list[_Event]:
    """Apply the plate-clear rules (a)-(c); returns the deposits on the final plate."""
    plate: list[_Event] = []
    plate_wp: str | None = None
    last_stroke: int | None = None
    last_state: tuple[int, int] | None = None  # (k reported, n held) at the last scene state

    def keep_newest(k: int) -> None:
        nonlocal plate
        counts["plate_clears"] += 1
        counts["cleared_segments"] += len(plate) - k
        plate = plate[len(plate) - k:] if k > 0 else []

    for ev in sorted(events, key=lambda e: (e.time_ns, e.order, e.seq)):
        if ev.segment is not None:
            if plate and (ev.workpiece != plate_wp or (
                    ev.stroke is not None and last_stroke is not None
                    and ev.stroke < last_stroke)):
                keep_newest(0)
            plate_wp = ev.workpiece
            last_stroke = ev.stroke if ev.stroke is not None else last_stroke
            plate.append(ev)
            continue
        k = int(ev.ink_segments or 0)
        if plate and ev.workpiece != plate_wp:
            keep_newest(0)
        elif k < len(plate):
            keep_newest(k)
        if not plate:
            last_stroke = None
        plate_wp = ev.workpiece
        last_state = (k, len(plate))
    if last_state is not None:
        counts["missing_segments"] = max(0, last_state[0] - last_state[1])
    return plate


def reconstruct_weld(workpiece_id: str, ink_messages: Iterable[Any] | None,
                     gun_messages: Iterable[Any] | None = None,
                     scene_states: Iterable[Any] | None = None, *,
                     max_gap_frames: int = MAX_GAP_FRAMES) -> WeldReconstruction:
    """The weld of one trial from its recorded VR messages (see the module docstring).

    Parameters
    ----------
    workpiece_id : str
        Catalogue ID of the trial's workpiece (``KeyError`` naming the known IDs otherwise).
    ink_messages, gun_messages, scene_states : iterables of dict, optional
        Decoded payloads of ``/vr/ink``, ``/vr/weld_gun``, ``/vr/scene_state``.
    max_gap_frames : int
        Longest run of lost weld-gun frames bridged inside a stroke (fallback only).

    Returns
    -------
    WeldReconstruction
        Never raises on message content: malformed messages are skipped and counted.
    """
    wp: Workpiece = get_workpiece(workpiece_id)
    skipped: Counter[str] = Counter()
    counts: Counter[str] = Counter()
    ink_events, counts["ink_messages"], counts["ink_counter_gaps"] = \
        _parse_ink(ink_messages or [], skipped)
    frames, counts["gun_messages"] = _parse_gun(gun_messages or [], skipped)
    states, counts["scene_states"] = _parse_states(scene_states or [], skipped)
    if ink_events:
        source, deposits = "ink", ink_events
    elif any(f.deposit for f in frames):
        source = "weld_gun"
        deposits = _gun_segments(frames, states, max_gap_frames, skipped, counts)
    else:
        source, deposits = ("weld_gun" if frames else "none"), []
    state_events = [_Event(s.time_ns, 1, s.seq, s.workpiece, ink_segments=s.ink_segments)
                    for s in states]
    plate = _replay([*deposits, *state_events], counts)
    used = [e for e in plate if e.workpiece == wp.id]
    counts["other_workpiece_segments"] = len(plate) - len(used)
    segments = (np.asarray([e.segment for e in used], dtype=float) if used
                else np.zeros((0, 5)))
    counts["segments_used"] = len(used)
    counts["skipped"] = sum(skipped.values())
    weld = rasterize_ink(wp, segments)
    for key in ("plate_clears", "cleared_segments", "bridged_gun_gaps", "missing_segments"):
        counts.setdefault(key, 0)
    return WeldReconstruction(
        workpiece=wp, image=render_image(wp, weld), weld=weld, target=rasterize_target(wp),
        segments=segments, source=source, counts=dict(counts), skipped=dict(skipped))
