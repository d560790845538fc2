"""Tests for the HTML reports (replay.report), including a headless-Chromium load check.

The Chromium tests render the real report (figures drawn by ``replay.figures``) with
``chromium --headless --dump-dom`` and read the counts the page's inline script writes on
``<body>`` once every image has loaded or failed. They skip when Chromium is not installed,
unless ``EXOLAB_REQUIRE_CHROMIUM=1`` (set by ``.ci/run``), in which case they fail.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

# pytest imports the test modules by base name (tests/ has no __init__.py), so this is the
# very module pytest runs, and its figure cache is shared rather than drawn twice.
from test_figures import drawn_session, sparse_metrics, synthetic_metrics

from replay.figures import FIGURE_FILES
from replay.report import (
    SESSION_REPORT,
    STUDY_REPORT,
    format_value,
    render_table,
    write_session_report,
    write_study_report,
)

EVIL = '<script>alert("x")</script> & <b>'
CHROMIUM_TIMEOUT_S = 30


class Page(HTMLParser):
    """Collects what the tests look at: images, links, scripts, body attributes, table rows."""

    def __init__(self, text: str) -> None:
        super().__init__(convert_charrefs=True)
        self.images: list[dict[str, str | None]] = []
        self.links: list[str] = []
        self.scripts: list[dict[str, str | None]] = []
        self.body: dict[str, str | None] = {}
        self.ids: set[str] = set()
        self.rows_per_table: list[int] = []
        self.figure_classes: list[str] = []
        self.text: list[str] = []
        self._in_tbody = False
        self._skip = 0  # inside <style> or <script>: not page text
        self.feed(text)

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag in ("style", "script"):
            self._skip += 1
        if a.get("id"):
            self.ids.add(str(a["id"]))
        if tag == "img":
            self.images.append(a)
        elif tag in ("a", "link") and a.get("href"):
            self.links.append(str(a["href"]))
        elif tag == "script":
            self.scripts.append(a)
        elif tag == "body":
            self.body = a
        elif tag == "figure":
            self.figure_classes.append(a.get("class") or "")
        elif tag == "tbody":
            self._in_tbody = True
            self.rows_per_table.append(0)
        elif tag == "tr" and self._in_tbody:
            self.rows_per_table[-1] += 1

    def handle_endtag(self, tag: str) -> None:
        if tag == "tbody":
            self._in_tbody = False
        elif tag in ("style", "script"):
            self._skip -= 1

    def handle_data(self, data: str) -> None:
        if not self._skip:
            self.text.append(data)

    @property
    def all_text(self) -> str:
        return " ".join(" ".join(self.text).split())


def session_metrics() -> dict[str, Any]:
    """The synthetic session with some hostile strings and some data-quality problems."""
    metrics = synthetic_metrics()
    metrics["session"]["subject"] = EVIL
    metrics["session"]["read_error"] = "truncated chunk at 12 MB"
    metrics["session"]["complete"] = False
    t = metrics["trials"]
    t[2]["quality"]["gaps"] = 2
    t[2]["quality"]["streams"]["/forceplate/wrench_100hz"]["rate_hz"] = 80.0
    t[3]["quality"]["bad_messages"] = 5
    t[3]["status"] = "interrupted"
    t[5]["not_computed"]["ip"] = "reason with <markup> & ampersand"
    t[5]["case"] = "LE<i>"
    return metrics


def write_weld_images(metrics: dict[str, Any], out: Path) -> list[str]:
    """Small stand-in weld images at each welding trial's ``weld.image`` path."""
    paths = []
    for k, trial in enumerate(metrics["trials"]):
        weld = trial.get("weld")
        if weld and weld.get("image"):
            path = out / weld["image"]
            path.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.full((24, 32, 3), 30 * k % 256, dtype=np.uint8)).save(path)
            paths.append(weld["image"])
    return paths


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], dict]:
    """A report folder: real figures (copies of the shared ones), weld images, report.html."""
    out = tmp_path_factory.mktemp("session")
    metrics = session_metrics()
    figs = {name: Path(shutil.copy(path, out / path.name))
            for name, path in drawn_session()[0].items()}
    write_weld_images(metrics, out)
    write_session_report(metrics, out, figs)
    return out, metrics, figs


def tiny_png(path: Path) -> Path:
    """A 4x4 PNG at ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.zeros((4, 4, 3), dtype=np.uint8)).save(path)
    return path


# --------------------------------------------------------------------------- static checks


def test_report_has_every_section_figure_and_weld_image(
        session: tuple[Path, dict[str, Any], dict]) -> None:
    out, metrics, figs = session
    page = Page((out / SESSION_REPORT).read_text(encoding="utf-8"))
    assert {"session", "quality", "metrics", "figures", "welds", "not-computed"} <= page.ids
    srcs = [str(img["src"]) for img in page.images]
    weld = [t["weld"]["image"] for t in metrics["trials"] if t.get("weld")]
    assert sorted(srcs) == sorted([FIGURE_FILES[name] for name in figs] + weld)
    for src in srcs:  # relative paths to files that exist inside out_dir
        assert not src.startswith(("/", "file:", "http")) and (out / src).is_file()
    assert all(img.get("alt") for img in page.images)
    # Quality table and metrics table: one row per trial.
    assert page.rows_per_table[:2] == [8, 8]


def test_quality_flags_and_not_computed_reasons_are_shown(
        session: tuple[Path, dict[str, Any], dict]) -> None:
    out, _, _ = session
    page = Page((out / SESSION_REPORT).read_text(encoding="utf-8"))
    text = page.all_text
    assert "trial #2 (TOI 4): 2 gaps; /forceplate/wrench_100hz at 80 Hz (expected 100 Hz)" in text
    assert "trial #3 (TOI 2): 5 bad messages; interrupted" in text
    assert "truncated chunk at 12 MB" in text
    assert "session is incomplete" in text
    assert "ip — not computed: reason with <markup> & ampersand" in text
    assert "exo — not computed: exoskeleton off in this TOI" in text


def test_data_strings_are_escaped(session: tuple[Path, dict[str, Any], dict]) -> None:
    out, _, _ = session
    raw = (out / SESSION_REPORT).read_text(encoding="utf-8")
    assert raw.count("<script") == 1  # only the report's own image check
    assert "<markup>" not in raw and "LE<i>" not in raw and '<b>"' not in raw
    assert "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt; &amp; &lt;b&gt;" in raw
    assert "&lt;markup&gt; &amp; ampersand" in raw
    # The escaped strings read back as the originals.
    page = Page(raw)
    assert EVIL in page.all_text


def test_report_is_offline_and_deterministic(
        session: tuple[Path, dict[str, Any], dict], tmp_path: Path) -> None:
    out, metrics, figs = session
    raw = (out / SESSION_REPORT).read_text(encoding="utf-8")
    page = Page(raw)
    assert all(not s.get("src") for s in page.scripts)  # inline only, no library
    assert all(link.startswith("#") for link in page.links)
    assert "http://" not in raw and "https://" not in raw and "<link" not in raw
    assert "<style>" in raw
    again = write_session_report(metrics, out, figs, filename="again.html")
    assert again.read_bytes() == (out / SESSION_REPORT).read_bytes()


def test_missing_sections_never_crash(tmp_path: Path) -> None:
    for metrics in (sparse_metrics(), {"trials": [{"index": 0}, None]}, {}):
        path = write_session_report(metrics, tmp_path, {})
        page = Page(path.read_text(encoding="utf-8"))
        assert "No figures were drawn." in page.all_text
    page = Page(write_session_report(sparse_metrics(), tmp_path, {}).read_text("utf-8"))
    text = page.all_text
    assert "ip — not computed: force plate stream missing" in text
    assert "weld — not computed: no workpiece image" in text
    assert "trial #6 (TOI 8): interrupted" in text


def test_missing_image_file_is_flagged_in_the_page(tmp_path: Path) -> None:
    figs = {"ip_curves": tiny_png(tmp_path / "ip_curves.png"), "cop_psd": "cop_psd.png"}
    page = Page(write_session_report(synthetic_metrics(), tmp_path, figs).read_text("utf-8"))
    assert "missing-images" in page.ids
    assert "cop_psd.png" in page.all_text
    assert "ip_curves.png" not in page.all_text.split("missing when the report was written")[1]


def test_embedding_and_images_outside_out_dir(tmp_path: Path) -> None:
    out = tmp_path / "out"
    inside = tiny_png(out / "figs" / "a b#1.png")
    outside = tiny_png(tmp_path / "elsewhere.png")
    metrics = {"trials": []}
    page = Page(write_session_report(metrics, out, {"inside": inside,
                                                    "outside": outside}).read_text("utf-8"))
    srcs = [str(i["src"]) for i in page.images]
    assert srcs[0] == "figs/a%20b%231.png"  # relative and URL-quoted
    assert srcs[1].startswith("data:image/png;base64,")  # outside out_dir: embedded
    page = Page(write_session_report(metrics, out, {"inside": "figs/a b#1.png"},
                                     embed_images=True).read_text("utf-8"))
    assert str(page.images[0]["src"]).startswith("data:image/png;base64,")


# --------------------------------------------------------------------------- study report


def study_fixture() -> dict[str, Any]:
    """A study dict in the study_tables shape, with hostile strings."""
    table = {"name": "sway_area", "title": "Mean sway area (cm²) <per TOI>",
             "columns": ["TOI", "mean", "SD", "n", "p"],
             "rows": [[1, 1.234567, 0.2, 7, None], [2, 2.5, float("nan"), 7, 0.031]],
             "notes": ["ANOVA across TOIs & subjects", "p < 0.05 marked *"]}
    return {"gaits": {"stance": {"tables": [table, {"name": "hr", "title": "Heart rate",
                                                    "columns": ["TOI", "bpm"],
                                                    "rows": [[5, {"mean": 78.0, "sd": 4.0}]],
                                                    "notes": "one note as a string"}]},
                      "kneeling": {"tables": []}},
            "fits": [{"toi": 1, "case": "LE", "alpha": 1e10, "beta_i": [1.0, 0.5, 2.0],
                      "sigma_i": [0.1, 0.2, 0.1], "rmse": 0.012},
                     {"toi": 2, "case": "HE<x>", "alpha": 1e8, "beta_i": [1.0, 0.5, 3.0],
                      "sigma_i": [0.1, 0.2, 0.2], "rmse": 0.02, "note": "extra key"}]}


def test_study_report_renders_generic_tables_and_fits(tmp_path: Path) -> None:
    fig = tiny_png(tmp_path / "study_ip.png")
    path = write_study_report(study_fixture(), tmp_path, {"study_ip": fig})
    assert path == tmp_path / STUDY_REPORT
    raw = path.read_text(encoding="utf-8")
    page = Page(raw)
    text = page.all_text
    assert {"gait-stance", "gait-kneeling", "fits", "figures", "sway-area"} <= page.ids
    assert "Mean sway area (cm²) <per TOI>" in text and "<per TOI>" not in raw
    assert "HE<x>" in text and "HE<x>" not in raw
    assert "ANOVA across TOIs & subjects" in text and "one note as a string" in text
    assert "1.235" in text and "mean: 78; sd: 4" in text
    assert "No tables for this gait." in text
    # Fit rows are mappings: columns are the union of their keys, lists are joined.
    assert "toi case alpha beta_i sigma_i rmse note" in text
    assert "1e+10 1, 0.5, 2 0.1, 0.2, 0.1 0.012" in text
    assert page.rows_per_table == [2, 1, 2]
    assert [i["src"] for i in page.images] == ["study_ip.png"]


def test_render_table_accepts_mapping_rows_and_missing_parts() -> None:
    page = Page(render_table({"title": "T", "columns": ["a", "b"],
                              "rows": [{"b": 2, "a": 1}, [3, 4]]}))
    assert page.rows_per_table == [2]
    assert "a b 1 2 3 4" in page.all_text
    assert "(empty table)" in render_table({"title": "empty"})


def test_format_value() -> None:
    assert format_value(None) == "–" and format_value(float("inf")) == "–"
    assert format_value(1234.5) == "1234.5" and format_value(0.0123456) == "0.01235"
    assert format_value(True) == "yes" and format_value([1, None]) == "1, –"


# --------------------------------------------------------------------------- Chromium


@pytest.fixture(scope="module")
def chromium() -> str:
    """Path of the Chromium binary; skips (or fails under EXOLAB_REQUIRE_CHROMIUM) without it."""
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        message = ("chromium is not installed (Debian: apt-get install chromium); "
                   "the headless image-load check of the report cannot run")
        if os.environ.get("EXOLAB_REQUIRE_CHROMIUM") == "1":
            pytest.fail(message)
        pytest.skip(message)
    return found


def render(chromium: str, page: Path, profile: Path) -> Page:
    """Load ``page`` in headless Chromium and parse the DOM as it is after ``load``."""
    cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu",
           "--disable-background-networking", "--disable-dev-shm-usage",
           "--no-first-run", f"--user-data-dir={profile}", "--dump-dom", page.as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=CHROMIUM_TIMEOUT_S,
                          check=False)
    dom = Page(proc.stdout)
    assert "data-images-total" in dom.body, (
        f"no image counts in the dumped DOM (rc={proc.returncode}); "
        f"stderr tail: {proc.stderr[-800:]}")
    return dom


def test_chromium_loads_every_image(
        chromium: str, session: tuple[Path, dict[str, Any], dict], tmp_path: Path) -> None:
    out, metrics, figs = session
    dom = render(chromium, out / SESSION_REPORT, tmp_path / "profile")
    expected = len(figs) + sum(1 for t in metrics["trials"] if t.get("weld"))
    assert int(str(dom.body["data-images-total"])) == expected > 0
    assert dom.body["data-images-loaded"] == dom.body["data-images-total"]
    assert not any("broken" in c for c in dom.figure_classes)
    assert "failed to load" not in dom.all_text


def test_chromium_detects_a_broken_image(
        chromium: str, session: tuple[Path, dict[str, Any], dict], tmp_path: Path) -> None:
    out, _, _ = session
    broken = tmp_path / "report"
    shutil.copytree(out, broken)
    (broken / FIGURE_FILES["cop_psd"]).unlink()
    # A figure that is not a PNG at all also counts as broken.
    (broken / FIGURE_FILES["heart_rate"]).write_bytes(b"not an image")
    dom = render(chromium, broken / SESSION_REPORT, tmp_path / "profile")
    total = int(str(dom.body["data-images-total"]))
    assert int(str(dom.body["data-images-loaded"])) == total - 2
    assert sum("broken" in c for c in dom.figure_classes) == 2
    assert f"2 of {total} images failed to load." in dom.all_text
