"""The VR wire contract (scenes_spec.vr, workpieces, schemas): pure tests, no Zenoh."""

from __future__ import annotations

import ast
import json
import math
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from jsonschema import Draft202012Validator

from scenes_spec import vr, workpieces
from scenes_spec.schemas import (
    BASE_URI,
    PayloadError,
    bundle_schema,
    errors,
    load_schema,
    schema_names,
    validate,
)
from scenes_spec.workpieces import WORKPIECES

SPEC = Path(vr.__file__).resolve().parent


def _state() -> dict:
    return vr.SceneState(app_version="test").to_dict()


# ---------------------------------------------------------------------------- schemas
def test_every_schema_is_draft_2020_12_with_its_id() -> None:
    names = schema_names()
    for needed in ("vr_state", "vr_reply", "vr_image", "vr_weld_gun", "vr_ink",
                   "vr_scene_state", *vr.REQUEST_SCHEMAS.values()):
        assert needed in names
    for name in names:
        schema = load_schema(name)
        Draft202012Validator.check_schema(schema)
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        assert schema["$id"] == f"{BASE_URI}{name}.json"
        assert schema["title"].startswith("exolab.")


def test_bundled_schemas_are_self_contained() -> None:
    reply = vr.CommandReply(True, "get_workpiece_image", vr.SceneState(), 1,
                            image=vr.ImagePayload("butt_straight", 600, 400, 2000.0, "AA==")
                            ).to_dict()
    bundled = bundle_schema("vr_reply")
    assert set(bundled["$defs"]) == {"vr_state", "vr_image"}
    validator = Draft202012Validator(bundled)  # no registry: refs resolve inside the bundle
    assert validator.is_valid(reply)
    bad = dict(reply, applied=dict(reply["applied"], scene="nowhere"))
    assert not validator.is_valid(bad)
    topics = vr.mcap_schemas()
    assert set(topics) == {"/vr/weld_gun", "/vr/ink", "/vr/scene_state"}
    assert "vr_state" in topics["/vr/scene_state"]["$defs"]


def test_reply_rules() -> None:
    ok = vr.CommandReply(True, "set_scene", vr.SceneState(), 5).to_dict()
    assert errors("vr_reply", ok) == []
    assert errors("vr_reply", dict(ok, ok=False))  # ok false needs an error
    assert errors("vr_reply", dict(ok, ok=False, error="bad")) == []
    img = dict(ok, command="get_workpiece_image")
    assert errors("vr_reply", img)  # a successful image reply needs the image
    assert errors("vr_reply", dict(img, ok=False, error="no plate")) == []
    assert errors("vr_reply", dict(ok, surprise=1))  # strict: no unknown fields


def test_requests_validate_and_reject() -> None:
    assert vr.set_elevation_request("HE") == {"elevation": "HE"}
    assert vr.set_elevation_request("LE", 2.5, "r1") == {"elevation": "LE", "elevation_m": 2.5,
                                                         "request_id": "r1"}
    assert vr.set_scene_request("welding") == {"scene": "welding"}
    assert vr.set_workpiece_request("arc_curved") == {"workpiece": "arc_curved"}
    with pytest.raises(PayloadError, match="elevation"):
        vr.set_elevation_request("MID")
    with pytest.raises(PayloadError):
        validate("vr_cmd_set_scene", {"scene": "welding", "speed": 3})
    with pytest.raises(PayloadError):
        validate("vr_cmd_set_workpiece", {"workpiece": "Has Spaces"})
    assert errors("vr_cmd_get_state", {}) == []
    with pytest.raises(KeyError, match="known"):
        load_schema("vr_nothing")


def test_stream_messages_validate() -> None:
    q = vr.quaternion_from_axes([0, 0, -1], [0, 1, 0])
    gun = vr.WeldGunMessage(3, 10, "butt_straight", (0.1, 0.1, 0.002), q, True, True).to_dict()
    assert vr.message_errors("vr_weld_gun", gun) == []
    assert gun["frame"] == "workpiece"
    bad_q = dict(gun, orientation_wxyz=[0.5, 0.5, 0.5, 0.0])
    assert any("norm" in e for e in vr.message_errors("vr_weld_gun", bad_q))
    assert vr.message_errors("vr_weld_gun", dict(gun, position_m=[0.1, 0.1]))
    ink = vr.InkMessage(0, 10, "butt_straight", 0, 3, 0.1, 0.1, 0.1, 0.1, 0.004).to_dict()
    assert vr.message_errors("vr_ink", ink) == []
    assert vr.message_errors("vr_ink", dict(ink, radius_m=0))
    state = vr.SceneStateMessage(0, 10, "startup", vr.SceneState()).to_dict()
    assert vr.message_errors("vr_scene_state", state) == []
    assert vr.message_errors("vr_scene_state", dict(state, reason="because"))
    assert vr.SceneState.from_dict(state["state"]) == vr.SceneState()


# ---------------------------------------------------------------------------- keys, frames
def test_keys() -> None:
    assert vr.command_key("set_elevation") == "exolab/rig1/vr/cmd/set_elevation"
    assert vr.stream_key("weld_gun", rig="rigB") == "exolab/rigB/vr/weld_gun"
    assert vr.liveliness_key() == "exolab/rig1/vr/alive"
    with pytest.raises(ValueError, match="unknown VR command"):
        vr.command_key("explode")
    with pytest.raises(ValueError, match="unknown VR stream"):
        vr.stream_key("video")


def test_elevations_and_defaults() -> None:
    assert vr.ELEVATION_M["HE"] > vr.ELEVATION_M["LE"] >= 0
    state = _state()
    assert (state["scene"], state["elevation"], state["workpiece"]) == \
        ("balance", "LE", workpieces.DEFAULT_WORKPIECE)
    assert errors("vr_state", state) == []


def test_quaternion_reference() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        x, z = rng.standard_normal(3), rng.standard_normal(3)
        q = vr.quaternion_from_axes(x, z)
        assert math.isclose(float(np.linalg.norm(q)), 1.0, abs_tol=1e-12)
        assert q[0] >= 0
        xn = x / np.linalg.norm(x)
        np.testing.assert_allclose(vr.rotate(q, [1, 0, 0]), xn, atol=1e-12)
        zr = vr.rotate(q, [0, 0, 1])
        assert abs(zr @ xn) < 1e-12 and zr @ z > 0
        np.testing.assert_allclose(np.cross(zr, xn), vr.rotate(q, [0, 1, 0]), atol=1e-12)
    assert vr.quaternion_from_matrix(np.eye(3)) == (1.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        vr.quaternion_from_axes([1, 0, 0], [2, 0, 0])


def test_default_plate_pose_faces_the_subject() -> None:
    pose = vr.default_plate_pose(distance_m=0.5, bottom_m=1.0, width_m=0.3)
    q = pose.orientation_wxyz
    np.testing.assert_allclose(vr.rotate(q, [1, 0, 0]), [0, -1, 0], atol=1e-12)  # u: right
    np.testing.assert_allclose(vr.rotate(q, [0, 1, 0]), [0, 0, 1], atol=1e-12)  # v: up
    np.testing.assert_allclose(vr.rotate(q, [0, 0, 1]), [-1, 0, 0], atol=1e-12)  # n: to subject
    assert pose.position_m == (0.5, 0.15, 1.0)


def test_scenes_spec_imports_nothing_of_ours() -> None:
    forbidden = {"biomech", "devices", "replay", "runtime", "protocols"}
    for path in SPEC.rglob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for name in names:
                assert name.split(".")[0] not in forbidden, f"{path.name} imports {name}"


# ---------------------------------------------------------------------------- workpieces
def test_catalogue() -> None:
    joints = {wp.joint for wp in WORKPIECES.values()}
    assert {"butt", "fillet", "arc"} <= joints
    data = json.loads(json.dumps(workpieces.catalogue()))
    assert len(data["workpieces"]) >= 3
    for wp in WORKPIECES.values():
        assert wp.shape_px == (round(wp.height_m * wp.px_per_m), round(wp.width_m * wp.px_per_m))
        assert wp.seam_length_m > 0.1
    arc = WORKPIECES["arc_curved"].seam
    np.testing.assert_allclose(np.hypot(arc[:, 0] - 0.15, arc[:, 1] - 0.03), 0.12, atol=2e-6)
    with pytest.raises(KeyError, match="known"):
        workpieces.get_workpiece("nope")


def test_workpiece_validation() -> None:
    good = dict(id="x", title="x", joint="butt", width_m=0.1, height_m=0.1,
                seam_m=((0.01, 0.05), (0.09, 0.05)), seam_width_m=0.005)
    workpieces.Workpiece(**good)
    with pytest.raises(ValueError, match="integer"):
        workpieces.Workpiece(**dict(good, width_m=0.10025))
    with pytest.raises(ValueError, match="leaves"):
        workpieces.Workpiece(**dict(good, seam_m=((0.01, 0.05), (0.2, 0.05))))
    with pytest.raises(ValueError, match="palette"):
        workpieces.Workpiece(**dict(good, palette=workpieces.Palette(ink=(70, 74, 82))))


@pytest.mark.parametrize("wp_id", sorted(WORKPIECES))
def test_target_raster_matches_definition(wp_id: str) -> None:
    wp = WORKPIECES[wp_id]
    T = workpieces.rasterize_target(wp)
    u, v = workpieces.pixel_centres(wp)
    uu, vv = np.meshgrid(u, v)
    d = workpieces.polyline_distance(np.column_stack([uu.ravel(), vv.ravel()]), wp.seam)
    np.testing.assert_array_equal(T.ravel(), d <= wp.seam_width_m / 2)
    # the pixel mapping: every centre maps back to its own pixel
    rows, cols = workpieces.uv_to_pixel(wp, uu, vv)
    np.testing.assert_array_equal(rows, np.arange(wp.shape_px[0])[:, None] + 0 * rows)
    np.testing.assert_array_equal(cols, np.arange(wp.shape_px[1])[None, :] + 0 * cols)
    assert workpieces.rasterize_plate(wp).all()


def test_plate_outline_polygon() -> None:
    wp = workpieces.Workpiece("l_plate", "L plate", "fillet", 0.1, 0.1,
                              ((0.02, 0.08), (0.02, 0.02), (0.08, 0.02)), 0.005, px_per_m=1000,
                              outline_m=((0, 0), (0.1, 0), (0.1, 0.05), (0.05, 0.05),
                                         (0.05, 0.1), (0, 0.1)))
    plate = workpieces.rasterize_plate(wp)
    assert plate[90, 10] and plate[10, 10] and not plate[10, 90]
    assert abs(plate.mean() - 0.75) < 0.01
    img = workpieces.render_image(wp)
    assert tuple(img[10, 90]) == wp.palette.outside


def _path_segments(wp: workpieces.Workpiece, fraction: float, radius: float) -> np.ndarray:
    seam = wp.seam
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(seam, axis=0).T))])
    s = np.linspace(0.0, fraction * cum[-1], 400)
    pts = np.column_stack([np.interp(s, cum, seam[:, 0]), np.interp(s, cum, seam[:, 1])])
    return np.column_stack([pts[:-1], pts[1:], np.full(len(pts) - 1, radius)])


@pytest.mark.parametrize("wp_id", sorted(WORKPIECES))
def test_scoring_checks_of_weld_scoring_md(wp_id: str) -> None:
    wp = WORKPIECES[wp_id]
    T = workpieces.rasterize_target(wp)
    empty = workpieces.score_weld(wp, np.zeros_like(T))
    assert (empty.accuracy, empty.precision, empty.completion_pct) == (0.0, None, 0.0)
    exact = workpieces.score_weld(wp, T)
    assert (exact.accuracy, exact.precision, exact.completion_pct) == (1.0, 0.0, 100.0)
    assert math.isclose(exact.A_wp_m2, T.sum() / wp.px_per_m**2)
    outside = workpieces.score_weld(wp, ~T)
    assert (outside.accuracy, outside.precision, outside.completion_pct) == (0.0, 1.0, 0.0)
    half = workpieces.score_weld(wp, workpieces.rasterize_ink(
        wp, _path_segments(wp, 0.5, wp.seam_width_m / 2)))
    assert 49.0 < half.completion_pct < 54.0
    assert half.precision == 0.0
    assert half.cross_sections == max(1, round(wp.seam_length_m * wp.px_per_m))


def test_cross_sections_geometry() -> None:
    wp = WORKPIECES["butt_straight"]
    cs = workpieces.cross_sections(wp)
    assert cs.row.shape == (480, 17) and cs.valid.all()
    np.testing.assert_allclose(cs.normal_uv, np.tile([0.0, 1.0], (480, 1)))
    np.testing.assert_allclose(cs.centre_uv[0], [0.03 + 0.24 / 960, 0.10])
    # a weld that misses one cross-section's pixels leaves exactly that one unwelded
    T = workpieces.rasterize_target(wp)
    W = T.copy()
    W[:, cs.col[100, 0]] = False
    score = workpieces.score_weld(wp, W)
    assert score.unwelded_cross_sections == 1
    assert math.isclose(score.A_u_m2, score.A_wp_m2 / 480)


def test_screenshot_round_trip() -> None:
    wp = WORKPIECES["fillet_l"]
    W = workpieces.rasterize_ink(wp, _path_segments(wp, 0.7, 0.003))
    img = workpieces.render_image(wp, W)
    assert {tuple(c) for c in img.reshape(-1, 3)} <= {wp.palette.plate, wp.palette.target,
                                                       wp.palette.ink}
    png = workpieces.encode_png(img)
    back = workpieces.decode_png(png)
    np.testing.assert_array_equal(back, img)
    np.testing.assert_array_equal(workpieces.weld_from_image(wp, back), W)
    with pytest.raises(ValueError, match="expected"):
        workpieces.weld_from_image(wp, back[:10])


def _png_with_filters(img: np.ndarray) -> bytes:
    """A PNG whose rows cycle through filter types 0-4 (as other encoders write them)."""
    rows, cols, ch = img.shape
    bpp, raw = ch, bytearray()
    prev = np.zeros(cols * ch, dtype=np.int64)
    for r in range(rows):
        line = img[r].reshape(-1).astype(np.int64)
        kind = r % 5
        left = np.concatenate([np.zeros(bpp, dtype=np.int64), line[:-bpp]])
        ul = np.concatenate([np.zeros(bpp, dtype=np.int64), prev[:-bpp]])
        if kind == 0:
            pred = np.zeros_like(line)
        elif kind == 1:
            pred = left
        elif kind == 2:
            pred = prev
        elif kind == 3:
            pred = (left + prev) // 2
        else:
            p = left + prev - ul
            pa, pb, pc = abs(p - left), abs(p - prev), abs(p - ul)
            pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prev, ul))
        raw.append(kind)
        raw.extend(((line - pred) % 256).astype(np.uint8).tobytes())
        prev = line

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(
            ">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    colour = {3: 2, 4: 6}[ch]
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", cols, rows, 8,
                                                               colour, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(bytes(raw))) + chunk(b"IEND", b""))


@pytest.mark.parametrize("channels", [3, 4])
def test_png_decoder_handles_every_filter(channels: int) -> None:
    img = np.random.default_rng(channels).integers(0, 256, (12, 9, channels), dtype=np.uint8)
    np.testing.assert_array_equal(workpieces.decode_png(_png_with_filters(img)), img)
    with pytest.raises(ValueError, match="signature"):
        workpieces.decode_png(b"GIF89a")
