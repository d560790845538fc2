"""Tests for the session figures (replay.figures), drawn from a synthetic metrics dict.

``synthetic_metrics`` builds an ``exolab.metrics/1`` dict of an 8-trial stance session (TOI 1-8,
Protocols A and B) with every section filled; ``tests/test_report.py`` reuses it.
"""

from __future__ import annotations

import atexit
import copy
import functools
import hashlib
import math
import shutil
import struct
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from replay import figures
from replay.figures import (
    FIGURE_FILES,
    plot_exo_torque,
    plot_heart_rate,
    plot_ip_curves,
    plot_sway_ellipses,
    plot_weld_summary,
    write_session_figures,
)

CASES = {1: "LE", 2: "HE", 3: "LE+Exo", 4: "HE+Exo", 5: "LE", 6: "HE", 7: "LE+Exo", 8: "HE+Exo"}


def _ellipse(x: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """95 % prediction ellipse of samples, in the contract's shape (same units as x, y)."""
    cov = np.cov(x, y)
    values, vectors = np.linalg.eigh(cov)
    k = math.sqrt(-2.0 * math.log(0.05))
    major = vectors[:, 1]
    return {"centre": [float(x.mean()), float(y.mean())],
            "semi_axes": [float(k * math.sqrt(values[1])), float(k * math.sqrt(values[0]))],
            "angle_rad": float(math.atan2(major[1], major[0]))}


def synthetic_trial(index: int, toi: int, rng: np.random.Generator) -> dict[str, Any]:
    """One fully populated trial of the metrics contract."""
    welding = toi >= 5
    exo = toi in (3, 4, 7, 8)
    n = 600
    theta = rng.uniform(0, math.pi)
    a, b = 0.004 * (1 + 0.1 * toi), 0.0015
    u, v = rng.normal(0, a, n), rng.normal(0, b, n)
    x = u * math.cos(theta) - v * math.sin(theta)
    y = u * math.sin(theta) + v * math.cos(theta)
    cop_e = _ellipse(x, y)
    ax_, ay_ = rng.normal(0, 0.05, n), rng.normal(0, 0.03, n)
    acc_e = _ellipse(ax_, ay_)
    freq = np.linspace(0.1, 10.0, 60)
    ratio = 1.6 * np.exp(-0.5 * freq) + 0.55 + rng.normal(0, 0.02, freq.size)
    ratio_list: list[float | None] = [float(r) for r in ratio]
    ratio_list[7] = None  # the contract allows nulls
    pf = np.linspace(0.0, 25.0, 128)
    psd_ap = 1e-5 / (1.0 + (pf / 0.5) ** 2)
    psd_ml = 4e-6 / (1.0 + (pf / 0.8) ** 2)
    beats = np.cumsum(rng.uniform(0.7, 0.9, 40))
    bpm = 60.0 / np.diff(beats)
    t = np.linspace(0.0, 10.0, 200)
    trial: dict[str, Any] = {
        "index": index, "protocol": "B" if welding else "A", "toi": toi, "case": CASES[toi],
        "task": "welding" if welding else "balance",
        "elevation": "high" if toi % 2 == 0 else "low",
        "exo_mode": ("kneeling_pd" if exo else "off"), "workpiece": "plate_a" if welding else None,
        "status": "completed", "start_s": 100.0 * index, "duration_s": 60.0,
        "quality": {"gaps": 0, "drops": 0, "pauses": 0, "interrupted": False, "bad_messages": 0,
                    "streams": {"/forceplate/wrench_100hz": {"count": 6000, "rate_hz": 100.0,
                                                             "expected_hz": 100.0},
                                "/heart/beat": {"count": 40, "rate_hz": 1.3,
                                                "expected_hz": None}}},
        "sway": {"cop_area_cm2": math.pi * cop_e["semi_axes"][0] * cop_e["semi_axes"][1] * 1e4,
                 "cop_ellipse": cop_e, "cop_xy_m": {"x": x.tolist(), "y": y.tolist()},
                 "acc_area_cm2_s4": math.pi * acc_e["semi_axes"][0] * acc_e["semi_axes"][1] * 1e4,
                 "acc_ellipse": acc_e, "acc_xy_mps2": {"x": ax_.tolist(), "y": ay_.tolist()}},
        "cop_psd": {"frequencies_hz": pf.tolist(), "psd_ap_m2_per_hz": psd_ap.tolist(),
                    "psd_ml_m2_per_hz": psd_ml.tolist(), "median_frequency_hz": 0.42},
        "ip": {"frequencies_hz": freq.tolist(), "ip_ratio": ratio_list, "com_height_m": 0.98,
               "crossover_hz": float(2 * math.log(1.6 / 0.45)), "hfa_slope": -0.02},
        "heart": {"mean_bpm": float(bpm.mean()), "sd_bpm": float(bpm.std()), "n_beats": 40,
                  "beat_times_s": beats.tolist(), "bpm": bpm.tolist()},
        "exo": ({"left": {"rms_nm": 3.1, "peak_nm": 6.0, "mean_nm": 2.5},
                 "right": {"rms_nm": 2.9, "peak_nm": 5.5, "mean_nm": 2.2},
                 "torque_t_s": t.tolist(), "torque_left_nm": (3 + np.sin(t)).tolist(),
                 "torque_right_nm": (2.5 + np.cos(t)).tolist()} if exo else None),
        "weld": ({"accuracy": 0.6 + 0.05 * (toi - 5), "precision": 0.12,
                  "completion_pct": 70.0 + 5 * (toi - 5),
                  "areas": {"wp": 1000, "w": 700, "t": 600, "o": 84, "u": 300},
                  "image": f"weld/trial_{index:02d}.png"} if welding else None),
        "not_computed": {} if exo else {"exo": "exoskeleton off in this TOI"},
    }
    if not welding:
        trial["not_computed"]["weld"] = "balance task"
    return trial


def synthetic_metrics(seed: int = 3) -> dict[str, Any]:
    """An 8-trial stance session (TOI 1-8, shuffled order) with every section present."""
    rng = np.random.default_rng(seed)
    order = [3, 1, 4, 2, 7, 5, 8, 6]
    return {
        "schema": "exolab.metrics/1",
        "session": {"file": "sessions/S07 stance & co.mcap", "subject": "S07", "gait": "stance",
                    "protocols": "A,B", "seed": seed, "complete": True, "read_error": None,
                    "duration_s": 1234.5},
        "trials": [synthetic_trial(i, toi, rng) for i, toi in enumerate(order)],
    }


def sparse_metrics() -> dict[str, Any]:
    """The synthetic session with sections removed or emptied in every way the contract allows."""
    metrics = synthetic_metrics()
    t = metrics["trials"]
    t[0]["ip"] = None
    t[0]["not_computed"]["ip"] = "force plate stream missing"
    t[1].pop("sway")
    t[1]["not_computed"]["cop_ellipse"] = "fewer than 3 samples"
    t[2]["cop_psd"] = None
    t[3]["heart"] = None
    t[4]["weld"] = None
    t[4]["not_computed"]["weld"] = "no workpiece image"
    t[5]["ip"]["ip_ratio"] = [None] * len(t[5]["ip"]["frequencies_hz"])
    t[5]["ip"]["crossover_hz"] = None
    t[6]["exo"] = None
    t[6]["status"] = "interrupted"
    t[7]["sway"]["acc_ellipse"] = None
    t[7]["sway"]["acc_xy_mps2"] = {"x": [], "y": []}
    t[7]["heart"]["bpm"] = t[7]["heart"]["bpm"] + [70.0]  # aligned with beat_times_s
    del t[7]["toi"]  # a trial without a TOI is left out of the per-TOI grids
    return metrics


def png_text_chunks(data: bytes) -> dict[str, bytes]:
    """The tEXt/zTXt/iTXt chunks of a PNG (keyword -> raw text)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    chunks: dict[str, bytes] = {}
    pos = 8
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        if kind in (b"tEXt", b"zTXt", b"iTXt"):
            key, _, rest = body.partition(b"\x00")
            chunks[key.decode("latin-1")] = rest
        if kind == b"tIME":
            chunks["tIME"] = body
        pos += 12 + length
    return chunks


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) in pixels from the PNG header."""
    data = path.read_bytes()
    return struct.unpack(">II", data[16:24])


def png_pixels(path: Path) -> np.ndarray:
    """The PNG's pixels as an (height, width, 4) uint8 RGBA array (decoded by Pillow)."""
    with Image.open(path) as image:
        return np.asarray(image.convert("RGBA"))


# The session figures take ~1 s on a desktop but several on a loaded 2-vCPU CI runner; the
# bound below is a regression guard; the 3 s target is measured by hand (see the report).
TIME_LIMIT_S = 10.0


@pytest.fixture(scope="module")
def metrics() -> dict[str, Any]:
    """The full synthetic session."""
    return synthetic_metrics()


@functools.cache
def drawn_session() -> tuple[dict[str, Path], float]:
    """All figures of ``synthetic_metrics()``, drawn once per test process, and the CPU time.

    Shared with ``tests/test_report.py`` (drawing is the slow part of both); callers must not
    modify the files (copy them first).
    """
    out = Path(tempfile.mkdtemp(prefix="exolab-figures-"))
    atexit.register(shutil.rmtree, out, True)
    plot_weld_summary({}, out / "warm-up")  # one-off font and canvas set-up, not timed
    start = time.process_time()
    paths = write_session_figures(synthetic_metrics(), out)
    return paths, time.process_time() - start


@pytest.fixture
def drawn() -> tuple[dict[str, Path], float]:
    """The shared session figures (see :func:`drawn_session`)."""
    return drawn_session()


def test_all_figures_written_with_fixed_names_sizes_and_in_time(
        drawn: tuple[dict[str, Path], float]) -> None:
    paths, elapsed = drawn
    assert set(paths) == set(FIGURE_FILES)
    for name, path in paths.items():
        assert path.name == FIGURE_FILES[name]
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png_size(paths["ip_curves"]) == (1200, 560)  # 12 x 5.6 in at 100 dpi
    assert png_size(paths["exo_torque"])[1] == 100 + 140 * 4  # one row per exo trial (3,4,7,8)
    assert elapsed < TIME_LIMIT_S, f"8-trial session figures took {elapsed:.2f} s of CPU"


def test_same_input_gives_same_png_bytes_without_metadata(
        drawn: tuple[dict[str, Path], float], tmp_path: Path) -> None:
    first, _ = drawn
    second = write_session_figures(synthetic_metrics(), tmp_path)
    for name in first:
        a, b = first[name].read_bytes(), second[name].read_bytes()
        assert hashlib.sha256(a).digest() == hashlib.sha256(b).digest(), name
        chunks = png_text_chunks(a)
        assert "Software" not in chunks and "tIME" not in chunks, name
        assert not any(b"Matplotlib" in v for v in chunks.values()), name


def test_different_input_gives_different_png(
        metrics: dict[str, Any], drawn: tuple[dict[str, Path], float], tmp_path: Path) -> None:
    changed = copy.deepcopy(metrics)
    changed["trials"][0]["ip"]["crossover_hz"] = 0.3
    assert plot_ip_curves(changed, tmp_path).read_bytes() != drawn[0]["ip_curves"].read_bytes()


def test_user_rc_params_do_not_change_output(
        metrics: dict[str, Any], drawn: tuple[dict[str, Path], float], tmp_path: Path) -> None:
    import matplotlib as mpl

    with mpl.rc_context({"axes.facecolor": "black", "font.size": 20, "lines.linewidth": 5}):
        styled = plot_weld_summary(metrics, tmp_path).read_bytes()
    assert styled == drawn[0]["weld_summary"].read_bytes()
    assert mpl.rcParams["font.size"] != 20  # and the caller's rc is restored afterwards


def test_ip_panel_draws_curve_com_line_and_crossover_on_log_axis(
        metrics: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    captured: list[Any] = []
    real = figures._ip_panel

    def spy(ax: Any, toi: int, trials: Any) -> None:
        real(ax, toi, trials)
        captured.append((toi, ax))

    monkeypatch.setattr(figures, "_ip_panel", spy)
    plot_ip_curves(metrics, tmp_path)
    assert [toi for toi, _ in captured] == list(range(1, 9))
    toi1 = next(ax for toi, ax in captured if toi == 1)
    trial = next(t for t in metrics["trials"] if t["toi"] == 1)
    assert toi1.get_xscale() == "log"
    assert toi1.get_title() == "TOI 1: LE"
    lines = toi1.get_lines()
    com = [ln for ln in lines if ln.get_linestyle() == "--"]
    assert len(com) == 1 and set(com[0].get_ydata()) == {1.0}
    curve = next(ln for ln in lines if len(ln.get_xdata()) > 2)
    assert np.isnan(curve.get_ydata()[7])  # the null ratio is a gap, not a zero
    np.testing.assert_allclose(curve.get_xdata(), trial["ip"]["frequencies_hz"])
    marker = next(ln for ln in lines if ln.get_marker() == "o")
    assert marker.get_xdata()[0] == pytest.approx(trial["ip"]["crossover_hz"])
    assert marker.get_ydata()[0] == 1.0


def test_sway_panel_ellipse_matches_metrics_in_cm(
        metrics: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    captured: dict[int, Any] = {}
    real = figures._sway_panel

    def spy(ax: Any, toi: int, trials: Any, kind: str) -> None:
        real(ax, toi, trials, kind)
        captured[toi] = ax

    monkeypatch.setattr(figures, "_sway_panel", spy)
    plot_sway_ellipses(metrics, tmp_path, "cop")
    trial = next(t for t in metrics["trials"] if t["toi"] == 4)
    ax = captured[4]
    (patch,) = ax.patches
    e = trial["sway"]["cop_ellipse"]
    assert patch.width == pytest.approx(200 * e["semi_axes"][0])
    assert patch.height == pytest.approx(200 * e["semi_axes"][1])
    assert patch.angle == pytest.approx(math.degrees(e["angle_rad"]))
    assert patch.center == pytest.approx((100 * e["centre"][0], 100 * e["centre"][1]))
    samples = next(ln for ln in ax.get_lines() if ln.get_linestyle() == "None")
    offsets = np.column_stack([samples.get_xdata(), samples.get_ydata()])
    np.testing.assert_allclose(offsets[:, 0], 100 * np.asarray(trial["sway"]["cop_xy_m"]["x"]))
    assert len(offsets) == 600
    assert f"{trial['sway']['cop_area_cm2']:.3g} cm²" in " ".join(t.get_text() for t in ax.texts)
    # About 95 % of the samples lie inside the drawn 95 % ellipse.
    inside = patch.contains_points(ax.transData.transform(offsets))
    assert 0.9 < inside.mean() < 0.99


def test_sparse_sections_never_crash_and_say_not_computed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    notes: list[str] = []
    real = figures._note

    def spy(ax: Any, text: str) -> None:
        notes.append(text)
        real(ax, text)

    monkeypatch.setattr(figures, "_note", spy)
    paths = write_session_figures(sparse_metrics(), tmp_path, processes=1)  # spy: same process
    assert set(paths) == set(FIGURE_FILES)
    joined = " | ".join(notes)
    assert "not computed: force plate stream missing" in joined
    assert "not computed: fewer than 3 samples" in joined
    assert "no trial" in joined  # the TOI of the trial that lost its TOI has no panel data


def test_empty_session_draws_placeholders(tmp_path: Path) -> None:
    empty: dict[str, Any] = {"schema": "exolab.metrics/1", "session": {}, "trials": []}
    # No exo and no welding trial: those figures are not part of the session set...
    assert set(write_session_figures(empty, tmp_path)) == {
        "ip_curves", "sway_cop", "sway_acc", "cop_psd", "heart_rate"}
    # ...but drawing them anyway gives a placeholder, as does a null trial list.
    assert plot_exo_torque(empty, tmp_path).is_file()
    assert plot_weld_summary({"trials": None}, tmp_path).is_file()


def test_bad_sway_kind_is_rejected(metrics: dict[str, Any], tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="kind"):
        plot_sway_ellipses(metrics, tmp_path, "force")


def test_weld_bars_are_drawn_in_toi_colours(
        metrics: dict[str, Any], drawn: tuple[dict[str, Path], float], tmp_path: Path) -> None:
    pixels = png_pixels(drawn[0]["weld_summary"])
    assert pixels.shape == (340, 1100, 4)
    # Bars are filled in the TOI colours; TOI 5 -> the fifth colour (purple) must appear.
    purple = np.array([0x94, 0x67, 0xBD])
    assert np.count_nonzero(np.all(pixels[:, :, :3] == purple, axis=-1)) > 1000
    # A balance-only session has no bars at all, only the placeholder note.
    balance = {"trials": [t for t in metrics["trials"] if t["task"] == "balance"]}
    empty = png_pixels(plot_weld_summary(balance, tmp_path))
    assert not np.any(np.all(empty[:, :, :3] == purple, axis=-1))


def test_heart_rate_accepts_bpm_of_either_length(
        metrics: dict[str, Any], drawn: tuple[dict[str, Path], float], tmp_path: Path) -> None:
    aligned = copy.deepcopy(metrics)
    for t in aligned["trials"]:  # one rate per beat (first repeated) instead of per interval
        t["heart"]["bpm"] = [t["heart"]["bpm"][0], *t["heart"]["bpm"]]
    out = plot_heart_rate(aligned, tmp_path)
    assert out.is_file() and out.read_bytes() != drawn[0]["heart_rate"].read_bytes()
