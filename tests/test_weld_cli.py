"""Masks from images and files (replay.weld.masks) and ``exolab score-weld`` (CliRunner)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from replay.weld import (
    WeldImageError,
    identify_workpiece,
    masks_from_files,
    masks_from_image,
    score_masks,
)
from runtime.cli import cli
from scenes_spec.workpieces import WORKPIECES, rasterize_ink, render_image, score_weld

WP = WORKPIECES["fillet_l"]
SEGMENTS = [(0.06, 0.17, 0.06, 0.09, 0.004), (0.10, 0.05, 0.20, 0.06, 0.003),
            (0.25, 0.15, 0.28, 0.18, 0.004)]


def _weld() -> np.ndarray:
    return rasterize_ink(WP, SEGMENTS)


def _write_rgb(path: Path, rgb: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path


def _write_mask(path: Path, mask: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), mask.astype(np.uint8) * 255)
    return path


def _run(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(cli, list(args), standalone_mode=True)
    return result.exit_code, result.stdout, result.stderr


# ---------------------------------------------------------------------------- masks
def test_masks_from_image_exact_and_with_tolerance() -> None:
    W = _weld()
    img = render_image(WP, W)
    m = masks_from_image(img, WP)
    np.testing.assert_array_equal(m.weld, W)
    assert m.mismatch_px == 0 and m.target.sum() == score_weld(WP, W).A_wp_m2 * 2000**2
    noisy = np.clip(img.astype(int) + np.random.default_rng(0).integers(-3, 4, img.shape),
                    0, 255).astype(np.uint8)
    assert masks_from_image(noisy, WP).weld.sum() < 0.5 * W.sum()  # exact match misses
    np.testing.assert_array_equal(masks_from_image(noisy, WP, tolerance=3).weld, W)
    with pytest.raises(WeldImageError, match="overlap"):
        masks_from_image(img, WP, tolerance=100)
    with pytest.raises(WeldImageError, match="600x400"):
        masks_from_image(img[:-1], WP)
    # bare palette: the visible target only (ink hides the rest)
    bare = masks_from_image(img, WP.palette)
    np.testing.assert_array_equal(bare.target, m.target & ~W)


def test_opening_removes_specks() -> None:
    W = _weld()
    specks = W.copy()
    specks[5, 5] = specks[300, 500] = True
    img = render_image(WP, specks)
    assert masks_from_image(img, WP).weld.sum() == W.sum() + 2
    cleaned = masks_from_image(img, WP, open_px=1).weld
    assert not cleaned[5, 5] and not cleaned[300, 500]
    assert cleaned.sum() >= 0.97 * W.sum()


def test_identify_workpiece() -> None:
    for wp in WORKPIECES.values():
        assert identify_workpiece(render_image(wp, _weld())) is wp
    with pytest.raises(WeldImageError, match="known: arc_curved"):
        identify_workpiece(np.zeros((400, 600, 3), dtype=np.uint8))


def test_masks_from_files(tmp_path: Path) -> None:
    T = render_image(WP)[..., 0] == WP.palette.target[0]
    W = _weld()
    t, w = masks_from_files(_write_mask(tmp_path / "t.png", T), _write_mask(tmp_path / "w.png", W))
    np.testing.assert_array_equal(t, T)
    np.testing.assert_array_equal(w, W)
    rgb_mask = np.zeros((*W.shape, 3), dtype=np.uint8)
    rgb_mask[W, 1] = 7  # any nonzero channel counts
    _write_rgb(tmp_path / "w3.png", rgb_mask)
    np.testing.assert_array_equal(masks_from_files(tmp_path / "t.png", tmp_path / "w3.png")[1], W)
    with pytest.raises(WeldImageError, match=re.escape("missing.png: no such file")):
        masks_from_files(tmp_path / "missing.png", tmp_path / "w.png")
    (tmp_path / "fake.png").write_text("not an image")
    with pytest.raises(WeldImageError, match=re.escape("fake.png: not a PNG")):
        masks_from_files(tmp_path / "t.png", tmp_path / "fake.png")
    (tmp_path / "cut.png").write_bytes((tmp_path / "t.png").read_bytes()[:40])
    with pytest.raises(WeldImageError, match=re.escape("cut.png: unreadable")):
        masks_from_files(tmp_path / "cut.png", tmp_path / "w.png")
    _write_mask(tmp_path / "small.png", W[:100])
    with pytest.raises(WeldImageError, match=re.escape("small.png is 600x100 px but target mask")):
        masks_from_files(tmp_path / "t.png", tmp_path / "small.png")


# ---------------------------------------------------------------------------- CLI
def test_cli_image_json_matches_reference(tmp_path: Path) -> None:
    W = _weld()
    shot = _write_rgb(tmp_path / "shot.png", render_image(WP, W))
    code, out, _ = _run("score-weld", str(shot), "--json")
    assert code == 0
    data = json.loads(out)
    assert set(data) == {"accuracy", "precision", "completion_pct", "areas"}
    assert set(data["areas"]) == {"wp", "w", "t", "o", "u"}
    ref = score_weld(WP, W)
    assert data["accuracy"] == pytest.approx(ref.accuracy)
    assert data["precision"] == pytest.approx(ref.precision)
    assert data["completion_pct"] == pytest.approx(ref.completion_pct)
    assert data["areas"]["w"] == int(W.sum())
    code2, out2, _ = _run("score-weld", str(shot), "--workpiece", "fillet_l", "--json")
    assert code2 == 0 and json.loads(out2) == data
    code3, table, _ = _run("score-weld", str(shot))
    assert code3 == 0 and "accuracy" in table and "completion" in table and "fillet_l" in table


def test_cli_masks(tmp_path: Path) -> None:
    W = _weld()
    T = masks_from_image(render_image(WP), WP).target
    t = _write_mask(tmp_path / "T.png", T)
    w = _write_mask(tmp_path / "W.png", W)
    code, out, _ = _run("score-weld", "--target-mask", str(t), "--weld-mask", str(w), "--json")
    assert code == 0
    data = json.loads(out)
    skeleton = score_masks(T, W)
    assert data["completion_pct"] == pytest.approx(skeleton.completion_pct)
    assert data["completion_pct"] == pytest.approx(score_weld(WP, W).completion_pct, abs=0.5)
    code, out, _ = _run("score-weld", "--target-mask", str(t), "--weld-mask", str(w),
                        "--workpiece", "fillet_l", "--json")
    assert json.loads(out)["completion_pct"] == pytest.approx(score_weld(WP, W).completion_pct)
    empty = _write_mask(tmp_path / "W0.png", np.zeros_like(W))
    code, out, _ = _run("score-weld", "--target-mask", str(t), "--weld-mask", str(empty), "--json")
    assert json.loads(out)["precision"] is None and json.loads(out)["completion_pct"] == 0.0


@pytest.mark.parametrize("args, message", [
    ((), "give IMAGE or both --target-mask and --weld-mask"),
    (("{shot}", "--target-mask", "{t}", "--weld-mask", "{t}"), "not both"),
    (("{shot}", "--workpiece", "nope"), "unknown workpiece 'nope'; known: arc_curved, "
                                        "butt_straight, fillet_l"),
    (("{dir}/absent.png",), "absent.png: no such file"),
    (("{fake}",), "fake.png: not a PNG"),
    (("--target-mask", "{t}"), "--weld-mask is missing"),
    (("--target-mask", "{t}", "--weld-mask", "{small}"), "small.png is 600x100 px"),
    (("--target-mask", "{zero}", "--weld-mask", "{t}"), "empty target"),
    (("{small}",), "matches no catalogue workpiece"),
    (("{small}", "--workpiece", "fillet_l"), "is 600x100 px but workpiece 'fillet_l'"),
])
def test_cli_errors(tmp_path: Path, args: tuple[str, ...], message: str) -> None:
    files = {
        "dir": str(tmp_path),
        "shot": str(_write_rgb(tmp_path / "shot.png", render_image(WP, _weld()))),
        "t": str(_write_mask(tmp_path / "t.png", masks_from_image(render_image(WP), WP).target)),
        "small": str(_write_mask(tmp_path / "small.png", _weld()[:100])),
        "zero": str(_write_mask(tmp_path / "zero.png", np.zeros((400, 600), dtype=bool))),
    }
    (tmp_path / "fake.png").write_text("hello")
    files["fake"] = str(tmp_path / "fake.png")
    code, out, err = _run("score-weld", *(a.format(**files) for a in args))
    assert code == 2
    assert err.startswith("exolab: error: ") and err.count("\n") == 1
    assert message in err and "Traceback" not in err + out
