"""The VR scene contract: what the Unity app (or any scene peer) implements on Zenoh.

This module, ``scenes_spec/workpieces.py`` and the JSON Schemas in ``scenes_spec/schemas``
(``vr_*.json``) are the whole contract. Contract version :data:`CONTRACT_VERSION`.

1. Transport
------------
Zenoh 1.x, JSON payloads (UTF-8, encoding ``application/json``), one JSON object per message.
The scene runs a Zenoh session in ``peer`` mode with multicast scouting **off** and explicit
endpoints: by default it *listens* on ``tcp/127.0.0.1:<port>`` (:data:`DEFAULT_PORT`) on the
same machine, or on ``tcp/<vr-pc-address>:<port>`` when the runtime runs elsewhere (or it
connects to a lab router; TLS per the lab's configuration). ``<rig>`` defaults to ``rig1``
(:mod:`scenes_spec.keys`). Keys and payload schemas::

    exolab/<rig>/vr/alive                     liveliness token (presence)
    exolab/<rig>/vr/cmd/set_elevation         queryable    vr_cmd_set_elevation -> vr_reply
    exolab/<rig>/vr/cmd/set_scene             queryable    vr_cmd_set_scene -> vr_reply
    exolab/<rig>/vr/cmd/set_workpiece         queryable    vr_cmd_set_workpiece -> vr_reply
    exolab/<rig>/vr/cmd/get_workpiece_image   queryable    vr_cmd_get_workpiece_image -> vr_reply
    exolab/<rig>/vr/cmd/get_state             queryable    vr_cmd_get_state -> vr_reply
    exolab/<rig>/vr/weld_gun                  publisher    vr_weld_gun, 60-90 Hz
    exolab/<rig>/vr/ink                       publisher    vr_ink, one per deposit
    exolab/<rig>/vr/scene_state               publisher    vr_scene_state, change + 1 Hz

Any Zenoh 1.x binding works (from Unity e.g. zenoh-c through P/Invoke). Numbers are finite
JSON numbers (no NaN/Infinity); lengths in metres, times in integer nanoseconds. Payloads
reject unknown fields; put vendor extras under an ``ext`` object where a schema allows it.

Presence
    Declare the liveliness token once the queryables are declared; undeclare it (before
    closing the session) on shutdown. Its presence is the scene's "I am ready".

2. Frames, units, time
----------------------
Lab frame
    :mod:`scenes_spec.conventions`: right-handed, x anterior (the subject's forward), y left,
    z up, origin at the force-plate surface centre, metres.
Plate frame ``(u, v, n)``
    :mod:`scenes_spec.workpieces`: origin at the plate's lower-left corner as the welder
    sees it, u right along the bottom edge, v up along the left edge, n = u x v towards the
    welder; the surface is n = 0. Where the plate is in the lab is reported in the state
    (``plate_pose_lab``: origin position and the quaternion rotating plate vectors into lab
    vectors).
Gun frame
    Origin at the nozzle tip (where ink leaves); x along the nozzle, pointing out of the tip;
    z out of the top of the gun (up when held level); y = z x x (to the left).
Quaternions
    ``[w, x, y, z]``, Hamilton convention, unit norm (|q| within 1e-3 of 1), rotating
    vectors of the child frame into the parent frame: ``v_parent = q v_child q*``.
    :func:`quaternion_from_axes` is the reference: pass the gun's x and z axes expressed in
    plate coordinates. Unity is left-handed with y up: express the axes as plate components
    yourself (dot products of the gun's ``forward`` and ``up`` with the plate's right, up and
    towards-the-welder directions), never reuse a Unity ``Quaternion`` as is.
Time
    ``device_time_ns``: integer nanoseconds since the Unix epoch on the scene's clock, from
    a monotonic clock anchored to the wall clock at app start (never goes backwards).
    Counters are 0 at app start and add 1 per message of their stream (never reset), so
    the host can count losses.

3. Commands (Zenoh queries)
---------------------------
The client sends ``get(key, payload=<request JSON>)``; the scene replies **exactly once**
with ``query.reply(query.key_expr, <reply JSON>)`` and then finalises the query. An empty or
absent payload equals ``{}``. Requests carry an optional ``request_id`` (echoed back).

``set_elevation`` ``{"elevation": "LE"|"HE", "elevation_m"?: number}``
    Move the subject's virtual floor to the level's height :data:`ELEVATION_M` (LE 0.3 m:
    a small platform slightly above the ground; HE 90 m: the top of a 30-storey building
    under construction) or to ``elevation_m`` when given.
``set_scene`` ``{"scene": "balance"|"welding"}``
    ``balance``: the elevated site only; ``welding``: the site plus the loaded plate and the
    weld gun. Switching scenes keeps the plate's ink.
``set_workpiece`` ``{"workpiece": ID}``
    Load a *clean* plate of catalogue entry ID (``scenes_spec.workpieces.WORKPIECES``;
    ``python -m scenes_spec.workpieces`` prints the geometry and palettes as JSON for the
    scene to load), clearing all ink even when the ID is unchanged (this starts a welding
    trial). Allowed in either scene. Unknown ID: error reply.
``get_workpiece_image`` ``{}``
    Reply with the screenshot of the loaded plate (``image``, schema ``vr_image``): an RGB
    PNG of exactly the workpiece raster, rendered orthographically in the plate frame with
    only the palette colours (no lighting, no anti-aliasing; render it from the ink
    segments, see :mod:`scenes_spec.workpieces`), base64-encoded.
``get_state`` ``{}``
    Reply with the state only.

Reply (schema ``vr_reply``)::

    {"ok": true, "command": "set_scene", "applied": {<state>}, "device_time_ns": ...,
     "request_id"?: ..., "error"?: "...", "image"?: {...}}

``applied`` is the full state *after* the command took effect (visible from the next
rendered frame at the latest). On any failure (payload not JSON, schema violation, unknown
workpiece) reply ``ok: false`` with a one-line ``error`` naming the problem and the
unchanged state; never crash, never stay silent, do not use ``reply_err``. Reply within
:data:`ACK_DEADLINE_S` (``get_workpiece_image``: :data:`IMAGE_DEADLINE_S`). Queries arrive
on a Zenoh thread: hand them to the main thread (queue) and reply from there.

The state (schema ``vr_state``)::

    {"scene": "balance", "elevation": "LE", "elevation_m": 0.3, "workpiece": "butt_straight",
     "ink_segments": 0, "plate_pose_lab": {"position_m": [...], "orientation_wxyz": [...]},
     "contract_version": "1.0", "app_version": "..."}

At app start the scene shows ``balance`` at ``LE`` with :data:`DEFAULT_WORKPIECE` loaded.

4. Streams (Zenoh publications)
-------------------------------
``weld_gun`` (schema ``vr_weld_gun``), every rendered frame at 60-90 Hz while the welding
scene is shown (silent in ``balance``); congestion control *drop*::

    {"counter": 1234, "device_time_ns": ..., "workpiece": "butt_straight",
     "frame": "workpiece", "position_m": [u, v, n], "orientation_wxyz": [w, x, y, z],
     "trigger": true, "contact": true}

``contact`` is true when ``0 <= n <= CONTACT_DISTANCE_M`` and ``(u, v)`` lies on the plate.

``ink`` (schema ``vr_ink``), one message per frame in which ink is deposited, i.e. when
``trigger and contact``; congestion control *block* (never drop ink)::

    {"counter": 17, "device_time_ns": ..., "workpiece": "butt_straight", "stroke": 2,
     "gun_counter": 1234, "u0_m": ..., "v0_m": ..., "u1_m": ..., "v1_m": ..., "radius_m": 0.004}

The segment runs from the previous deposit point of the same stroke to the tip's current
``(u, v)``; the first deposit of a stroke has ``(u0, v0) = (u1, v1)``. A stroke ends when a
frame deposits nothing; ``stroke`` counts from 0 per plate. ``radius_m`` is the workpiece's
``ink_radius_m``. The ink on the plate (and in the screenshot) is exactly the union of these
capsules.

``scene_state`` (schema ``vr_scene_state``): ``{"counter", "device_time_ns", "reason":
"startup"|"change"|"periodic", "state": {...}}`` once at startup, after every command that
changed the state, and every :data:`SCENE_STATE_PERIOD_S` (1 s).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from scenes_spec import keys
from scenes_spec.schemas import bundle_schema, errors, validate
from scenes_spec.workpieces import DEFAULT_WORKPIECE, WORKPIECES

CONTRACT_VERSION = "1.0"
DEVICE = "vr"
DEFAULT_PORT = 7461
"""Default TCP port of the scene peer's listener (``tcp/127.0.0.1:7461``)."""

Elevation = Literal["LE", "HE"]
Scene = Literal["balance", "welding"]
ELEVATIONS: tuple[str, ...] = ("LE", "HE")
ELEVATION_M: dict[str, float] = {"LE": 0.3, "HE": 90.0}
"""Default virtual floor height per level [m] (HE: 30 storeys of 3 m)."""
SCENES: tuple[str, ...] = ("balance", "welding")

COMMANDS: tuple[str, ...] = ("set_elevation", "set_scene", "set_workpiece",
                             "get_workpiece_image", "get_state")
STREAMS: tuple[str, ...] = ("weld_gun", "ink", "scene_state")
REQUEST_SCHEMAS: dict[str, str] = {c: f"vr_cmd_{c}" for c in COMMANDS}
REPLY_SCHEMA = "vr_reply"
STATE_SCHEMA = "vr_state"
STREAM_SCHEMAS: dict[str, str] = {s: f"vr_{s}" for s in STREAMS}

WELD_GUN_MIN_RATE_HZ = 60.0
WELD_GUN_MAX_RATE_HZ = 90.0
SCENE_STATE_PERIOD_S = 1.0
CONTACT_DISTANCE_M = 0.01
"""The tip touches the plate when ``0 <= n <= CONTACT_DISTANCE_M`` [m]."""
ACK_DEADLINE_S = 0.2
IMAGE_DEADLINE_S = 2.0
QUATERNION_TOLERANCE = 1e-3

if DEFAULT_WORKPIECE not in WORKPIECES:  # pragma: no cover - catalogue consistency
    raise RuntimeError("DEFAULT_WORKPIECE missing from the catalogue")


# ---------------------------------------------------------------------------- keys
def command_key(command: str, rig: str = keys.DEFAULT_RIG) -> str:
    """Zenoh key of a VR command queryable."""
    if command not in COMMANDS:
        raise ValueError(f"unknown VR command {command!r}; known: {', '.join(COMMANDS)}")
    return keys.command_key(DEVICE, command, rig)


def stream_key(stream: str, rig: str = keys.DEFAULT_RIG) -> str:
    """Zenoh key of a VR stream."""
    if stream not in STREAMS:
        raise ValueError(f"unknown VR stream {stream!r}; known: {', '.join(STREAMS)}")
    return keys.stream_key(DEVICE, stream, rig)


def liveliness_key(rig: str = keys.DEFAULT_RIG) -> str:
    """Liveliness token key of the VR scene."""
    return keys.liveliness_key(DEVICE, rig)


def mcap_schemas() -> dict[str, dict[str, Any]]:
    """MCAP topic -> self-contained JSON Schema for every VR stream."""
    return {keys.mcap_topic(DEVICE, s): bundle_schema(STREAM_SCHEMAS[s]) for s in STREAMS}


# ---------------------------------------------------------------------------- quaternions
def quaternion_from_matrix(R: np.ndarray | Sequence[Sequence[float]]) -> tuple[float, ...]:
    """Unit quaternion ``(w, x, y, z)`` (``w >= 0``) of a rotation matrix (columns = child axes)."""
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
    arr = np.asarray(q) / np.linalg.norm(q)
    if arr[0] < 0:
        arr = -arr
    return tuple(float(c) for c in arr)


def quaternion_from_axes(x_axis: Sequence[float], z_axis: Sequence[float]) -> tuple[float, ...]:
    """Quaternion of a frame given its x and (approximate) z axes in parent coordinates.

    ``x`` is normalised, ``z`` is made orthogonal to it (Gram-Schmidt), ``y = z x x``.
    For the weld gun: ``x_axis`` = nozzle direction, ``z_axis`` = the gun's top, both in
    plate ``(u, v, n)`` components.
    """
    x = np.asarray(x_axis, dtype=float)
    x = x / np.linalg.norm(x)
    z = np.asarray(z_axis, dtype=float)
    z = z - (z @ x) * x
    norm = np.linalg.norm(z)
    if norm < 1e-9:
        raise ValueError("z_axis is parallel to x_axis")
    z = z / norm
    y = np.cross(z, x)
    return quaternion_from_matrix(np.column_stack([x, y, z]))


def rotate(q: Sequence[float], vector: Sequence[float]) -> np.ndarray:
    """Rotate a child-frame ``vector`` into the parent frame with ``q = (w, x, y, z)``."""
    w, x, y, z = (float(c) for c in q)
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return R @ np.asarray(vector, dtype=float)


# ---------------------------------------------------------------------------- messages
def _listify(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_listify(v) for v in value]
    if isinstance(value, dict):
        return {k: _listify(v) for k, v in value.items() if v is not None}
    if hasattr(value, "to_dict"):
        return value.to_dict()
    return value


@dataclass(frozen=True)
class Pose:
    """A frame's origin [m] and orientation (unit quaternion w, x, y, z) in its parent."""

    position_m: tuple[float, float, float]
    orientation_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    def to_dict(self) -> dict[str, Any]:
        return {"position_m": list(self.position_m),
                "orientation_wxyz": list(self.orientation_wxyz)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Pose:
        return cls(tuple(d["position_m"]), tuple(d["orientation_wxyz"]))


def default_plate_pose(distance_m: float = 0.5, bottom_m: float = 1.0,
                       width_m: float = 0.30) -> Pose:
    """A vertical plate facing the subject, ``distance_m`` in front, lower edge at ``bottom_m``.

    Plate u = lab -y (the subject's right), v = lab +z, n = lab -x (towards the subject).
    """
    R = np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
    return Pose((distance_m, width_m / 2, bottom_m), quaternion_from_matrix(R))


@dataclass(frozen=True)
class SceneState:
    """Mirror of schema ``vr_state``."""

    scene: str = "balance"
    elevation: str = "LE"
    elevation_m: float = ELEVATION_M["LE"]
    workpiece: str = DEFAULT_WORKPIECE
    ink_segments: int = 0
    plate_pose_lab: Pose = field(default_factory=default_plate_pose)
    app_version: str = "unknown"
    contract_version: str = CONTRACT_VERSION

    def to_dict(self) -> dict[str, Any]:
        return _listify(dict(self.__dict__))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SceneState:
        validate(STATE_SCHEMA, d)
        fields = {k: v for k, v in d.items() if k != "ext"}
        fields["plate_pose_lab"] = Pose.from_dict(d["plate_pose_lab"])
        return cls(**fields)


@dataclass(frozen=True)
class WeldGunMessage:
    """Mirror of schema ``vr_weld_gun``."""

    counter: int
    device_time_ns: int
    workpiece: str
    position_m: tuple[float, float, float]
    orientation_wxyz: tuple[float, float, float, float]
    trigger: bool
    contact: bool
    frame: str = "workpiece"

    def to_dict(self) -> dict[str, Any]:
        return _listify(dict(self.__dict__))


@dataclass(frozen=True)
class InkMessage:
    """Mirror of schema ``vr_ink``."""

    counter: int
    device_time_ns: int
    workpiece: str
    stroke: int
    gun_counter: int
    u0_m: float
    v0_m: float
    u1_m: float
    v1_m: float
    radius_m: float

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def segment(self) -> tuple[float, float, float, float, float]:
        """``(u0, v0, u1, v1, r)`` for :func:`scenes_spec.workpieces.rasterize_ink`."""
        return (self.u0_m, self.v0_m, self.u1_m, self.v1_m, self.radius_m)


@dataclass(frozen=True)
class SceneStateMessage:
    """Mirror of schema ``vr_scene_state``."""

    counter: int
    device_time_ns: int
    reason: str
    state: SceneState

    def to_dict(self) -> dict[str, Any]:
        return _listify(dict(self.__dict__))


@dataclass(frozen=True)
class ImagePayload:
    """Mirror of schema ``vr_image``."""

    workpiece: str
    width_px: int
    height_px: int
    px_per_m: float
    data_b64: str
    format: str = "png"

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class CommandReply:
    """Mirror of schema ``vr_reply``."""

    ok: bool
    command: str
    applied: SceneState
    device_time_ns: int
    error: str | None = None
    request_id: str | None = None
    image: ImagePayload | None = None

    def to_dict(self) -> dict[str, Any]:
        return _listify(dict(self.__dict__))


# ---------------------------------------------------------------------------- requests
def request(command: str, **fields: Any) -> dict[str, Any]:
    """A validated request payload for ``command`` (``None`` fields are left out)."""
    payload = {k: v for k, v in fields.items() if v is not None}
    validate(REQUEST_SCHEMAS[command], payload)
    return payload


def set_elevation_request(elevation: str, elevation_m: float | None = None,
                          request_id: str | None = None) -> dict[str, Any]:
    return request("set_elevation", elevation=elevation, elevation_m=elevation_m,
                   request_id=request_id)


def set_scene_request(scene: str, request_id: str | None = None) -> dict[str, Any]:
    return request("set_scene", scene=scene, request_id=request_id)


def set_workpiece_request(workpiece: str, request_id: str | None = None) -> dict[str, Any]:
    return request("set_workpiece", workpiece=workpiece, request_id=request_id)


# ---------------------------------------------------------------------------- checks
def _quaternion_problem(path: str, q: Any) -> list[str]:
    try:
        norm = math.sqrt(sum(float(c) ** 2 for c in q))
    except (TypeError, ValueError):
        return []
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        return [f"{path}: quaternion norm {norm:.4f} is not 1"]
    return []


def message_errors(schema: str, payload: Any) -> list[str]:
    """Schema violations plus the checks a schema cannot express (quaternion norms)."""
    problems = errors(schema, payload)
    if problems or not isinstance(payload, dict):
        return problems
    if "orientation_wxyz" in payload:
        problems += _quaternion_problem("$.orientation_wxyz", payload["orientation_wxyz"])
    state = payload.get("state") or payload.get("applied")
    if isinstance(state, dict):
        pose = state.get("plate_pose_lab", {})
        problems += _quaternion_problem("$.state.plate_pose_lab.orientation_wxyz",
                                        pose.get("orientation_wxyz"))
    return problems
