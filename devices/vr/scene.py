"""The scene's state machine and plate (pure, no transport): what the Unity app keeps.

:class:`SceneModel` applies commands (validated against the contract's schemas), keeps the
state, turns gun frames into ink segments on the plate (contract section 4) and renders the
screenshot. It is not thread-safe; :class:`devices.vr.twin.VRSceneTwin` serialises access.
"""

from __future__ import annotations

import base64
import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from scenes_spec import vr
from scenes_spec.vr import SceneState
from scenes_spec.workpieces import (
    DEFAULT_WORKPIECE,
    WORKPIECES,
    Workpiece,
    encode_png,
    paint_ink,
    render_image,
)

APP_VERSION = "exolab-vr-twin 1.0"


class SceneModel:
    """State, plate and ink of one scene.

    Parameters
    ----------
    workpiece : str
        Workpiece loaded at start.
    scene, elevation : str
        Initial scene and elevation.
    plate_pose : scenes_spec.vr.Pose, optional
        Plate pose in the lab frame (default :func:`scenes_spec.vr.default_plate_pose`).
    """

    def __init__(self, *, workpiece: str = DEFAULT_WORKPIECE, scene: str = "balance",
                 elevation: str = "LE", plate_pose: vr.Pose | None = None,
                 app_version: str = APP_VERSION) -> None:
        if workpiece not in WORKPIECES:
            raise ValueError(f"unknown workpiece {workpiece!r}")
        if scene not in vr.SCENES or elevation not in vr.ELEVATIONS:
            raise ValueError(f"bad initial scene/elevation {scene!r}/{elevation!r}")
        wp = WORKPIECES[workpiece]
        self.state = SceneState(
            scene=scene, elevation=elevation, elevation_m=vr.ELEVATION_M[elevation],
            workpiece=workpiece,
            plate_pose_lab=plate_pose or vr.default_plate_pose(width_m=wp.width_m),
            app_version=app_version)
        self.segments: list[tuple[float, float, float, float, float]] = []
        self._weld = np.zeros(wp.shape_px, dtype=bool)
        self._plate_bounds = (wp.width_m, wp.height_m)
        self._last_uv: tuple[float, float] | None = None
        self.stroke = -1
        self.handlers: dict[str, Callable[[dict[str, Any]], str | None]] = {
            "set_elevation": self._set_elevation, "set_scene": self._set_scene,
            "set_workpiece": self._set_workpiece, "get_workpiece_image": self._no_change,
            "get_state": self._no_change,
        }

    @property
    def workpiece(self) -> Workpiece:
        return WORKPIECES[self.state.workpiece]

    # ------------------------------------------------------------------ commands
    def handle(self, command: str, request: Any, device_time_ns: int) -> tuple[dict, bool]:
        """Apply one command; return ``(reply, changed)``. Never raises on bad input."""
        before = self.state
        request_id = request.get("request_id") if isinstance(request, dict) else None
        if not isinstance(request_id, str):
            request_id = None
        problems = vr.message_errors(vr.REQUEST_SCHEMAS[command], request)
        error = "invalid request: " + "; ".join(problems) if problems else None
        if error is None:
            error = self.handlers[command](request)
        ok = error is None
        reply = vr.CommandReply(ok=ok, command=command, applied=self.state,
                                device_time_ns=int(device_time_ns), error=error,
                                request_id=request_id)
        out = reply.to_dict()
        if ok and command == "get_workpiece_image":
            out["image"] = self.image().to_dict()
        return out, self.state != before

    def error_reply(self, command: str, message: str, device_time_ns: int) -> dict:
        """Reply for a request that never reached :meth:`handle` (e.g. not JSON)."""
        return vr.CommandReply(ok=False, command=command, applied=self.state,
                               device_time_ns=int(device_time_ns), error=message).to_dict()

    def _set_elevation(self, request: dict[str, Any]) -> str | None:
        level = request["elevation"]
        height = float(request.get("elevation_m", vr.ELEVATION_M[level]))
        self.state = dataclasses.replace(self.state, elevation=level, elevation_m=height)
        return None

    def _set_scene(self, request: dict[str, Any]) -> str | None:
        self.state = dataclasses.replace(self.state, scene=request["scene"])
        if request["scene"] != "welding":
            self.lift()
        return None

    def _set_workpiece(self, request: dict[str, Any]) -> str | None:
        wp_id = request["workpiece"]
        if wp_id not in WORKPIECES:
            return (f"unknown workpiece {wp_id!r}; known: {', '.join(sorted(WORKPIECES))}")
        wp = WORKPIECES[wp_id]
        pose = self.state.plate_pose_lab
        self.state = dataclasses.replace(self.state, workpiece=wp_id, ink_segments=0,
                                         plate_pose_lab=pose)
        self.segments.clear()
        self._weld = np.zeros(wp.shape_px, dtype=bool)
        self._plate_bounds = (wp.width_m, wp.height_m)
        self._last_uv = None
        self.stroke = -1
        return None

    def _no_change(self, request: dict[str, Any]) -> str | None:
        return None

    # ------------------------------------------------------------------ ink
    def contact(self, u: float, v: float, n: float) -> bool:
        """Tip on the plate: ``0 <= n <= CONTACT_DISTANCE_M`` and ``(u, v)`` on the plate."""
        width, height = self._plate_bounds
        return 0.0 <= n <= vr.CONTACT_DISTANCE_M and 0.0 <= u <= width and 0.0 <= v <= height

    def deposit(self, u: float, v: float) -> dict[str, Any]:
        """Deposit ink at the tip ``(u, v)``; returns the segment fields of the ink message."""
        if self._last_uv is None:
            self.stroke += 1
            u0, v0 = u, v
        else:
            u0, v0 = self._last_uv
        r = self.workpiece.ink_radius_m
        seg = (float(u0), float(v0), float(u), float(v), float(r))
        self.segments.append(seg)
        paint_ink(self.workpiece, self._weld, [seg])
        self._last_uv = (u, v)
        self.state = dataclasses.replace(self.state, ink_segments=len(self.segments))
        return {"workpiece": self.state.workpiece, "stroke": self.stroke, "u0_m": seg[0],
                "v0_m": seg[1], "u1_m": seg[2], "v1_m": seg[3], "radius_m": seg[4]}

    def lift(self) -> None:
        """A frame without deposit: the current stroke ends."""
        self._last_uv = None

    @property
    def weld_mask(self) -> np.ndarray:
        """The ink on the plate as a mask (copy)."""
        return self._weld.copy()

    def image(self) -> vr.ImagePayload:
        """The screenshot of the loaded plate."""
        wp = self.workpiece
        png = encode_png(render_image(wp, self._weld))
        rows, cols = wp.shape_px
        return vr.ImagePayload(workpiece=wp.id, width_px=cols, height_px=rows,
                               px_per_m=wp.px_per_m, data_b64=base64.b64encode(png).decode())
