"""Self-contained HTML reports of a scored session and of a study.

:func:`write_session_report` turns a session metrics dict (``exolab.metrics/1``, see
:mod:`replay.figures`) plus the figures drawn from it into ``out_dir/report.html``;
:func:`write_study_report` does the same for the study tables (``replay.study_tables``) and the
LQR fits. Both pages work offline: the CSS is inline, nothing is fetched from the network and
no script library is used.

Images are referenced by *relative* paths to files inside ``out_dir`` (the figures and the weld
images are written there, and the folder travels as a whole). That keeps the page small, lets
a figure be regenerated without rewriting the report, and lets a broken link be detected: a
10-line inline script (the page is complete without it) counts on ``load`` how many ``<img>``
loaded and writes ``data-images-loaded`` / ``data-images-total`` on ``<body>``, and shows a
banner when one failed. An image that lies outside ``out_dir`` is embedded as a ``data:`` URI
instead, and ``embed_images=True`` embeds every image, for a single file to mail around.

Every string taken from the data is HTML-escaped; the output has no timestamp, so the same
input gives the same bytes.
"""

from __future__ import annotations

import base64
import html
import math
import os
import urllib.parse
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "FIGURE_CAPTIONS",
    "SESSION_REPORT",
    "STUDY_REPORT",
    "format_value",
    "render_table",
    "write_session_report",
    "write_study_report",
]

SESSION_REPORT = "report.html"
"""File name of the session report inside its output folder."""
STUDY_REPORT = "study_report.html"
"""File name of the study report inside its output folder."""

FIGURE_CAPTIONS: dict[str, str] = {
    "ip_curves": "IP height-frequency curves normalised by COM height, per TOI. Dashed: COM "
                 "height (ratio 1); dots: crossover frequency (CF).",
    "sway_cop": "COP sway per TOI with the 95 % prediction ellipse and its area.",
    "sway_acc": "Sway acceleration per TOI with the 95 % prediction ellipse and its area.",
    "cop_psd": "COP power spectral density per protocol (AP solid, ML dashed, median "
               "frequency dotted).",
    "heart_rate": "Heart rate per trial: mean ± SD and the instantaneous rate.",
    "exo_torque": "Knee exoskeleton torque, left and right, per trial.",
    "weld_summary": "Welding accuracy, precision and completion rate per TOI.",
}
"""Captions of the figures of :mod:`replay.figures`; other names are captioned by their name."""

_MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".gif": "image/gif",
         ".svg": "image/svg+xml", ".webp": "image/webp"}
_RATE_TOLERANCE = 0.05  # a stream is flagged when its rate is off the expected one by > 5 %
_DASH = "–"

_CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;color:#222;
margin:0 auto;max-width:1280px;padding:0 1.2em 3em}
h1{font-size:1.6em;margin:.8em 0 .2em}h2{font-size:1.25em;margin:1.6em 0 .4em;
border-bottom:1px solid #ccc}h3{font-size:1.05em;margin:1.2em 0 .3em}
.scroll{overflow-x:auto}table{border-collapse:collapse;margin:.4em 0 1em;font-size:12.5px}
th,td{border:1px solid #ccc;padding:2px 6px;text-align:left;vertical-align:top}
th{background:#f0f0f0}td.num{text-align:right;font-variant-numeric:tabular-nums}
td.flag,li.flag{background:#fde2e1}.ok{color:#176a2c}.bad{color:#a31515;font-weight:600}
.banner{border:1px solid #d88;background:#fde2e1;padding:.5em .8em;margin:.6em 0}
.note{color:#666;font-size:12.5px}nav a{margin-right:1em}
figure{margin:1em 0;page-break-inside:avoid}figure img{max-width:100%;height:auto;
border:1px solid #ddd}figcaption{font-size:12.5px;color:#444}
figure.broken{outline:3px solid #d33}.welds{display:flex;flex-wrap:wrap;gap:1em}
.welds figure{max-width:300px}dl.kv{display:grid;grid-template-columns:max-content auto;
gap:2px 1em}dl.kv dt{font-weight:600}dl.kv dd{margin:0}
"""

# Counts the images that loaded once the page (and every image) has finished loading.
_IMAGE_CHECK = """
window.addEventListener("load", function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) {
    if (imgs[i].complete && imgs[i].naturalWidth > 0) { ok++; }
    else if (imgs[i].parentNode) { imgs[i].parentNode.classList.add("broken"); }
  }
  document.body.dataset.imagesLoaded = String(ok);
  document.body.dataset.imagesTotal = String(imgs.length);
  if (ok < imgs.length) {
    var b = document.getElementById("image-check");
    b.textContent = (imgs.length - ok) + " of " + imgs.length + " images failed to load.";
    b.hidden = false;
  }
});
"""


# --------------------------------------------------------------------------- formatting


def _e(value: Any) -> str:
    """HTML-escape ``str(value)`` (quotes too, so it is safe in attributes)."""
    return html.escape(str(value), quote=True)


def format_value(value: Any, digits: int = 4) -> str:
    """Plain-text rendering of a metric value (not escaped).

    ``None`` and non-finite numbers are a dash, booleans ``yes``/``no``, floats ``digits``
    significant figures, sequences comma-separated and mappings ``key: value`` pairs.
    """
    if value is None:
        return _DASH
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return _DASH
        # Below a million, never round away integer digits: 1234.5 stays 1234.5, not 1234.
        whole = int(math.log10(abs(value))) + 2 if 1.0 <= abs(value) < 1e6 else 0
        return format(value, f".{max(digits, whole)}g")
    if isinstance(value, Mapping):
        return "; ".join(f"{k}: {format_value(v, digits)}" for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return ", ".join(format_value(v, digits) for v in value)
    return str(value)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _cell(value: Any, flag: bool = False, tag: str = "td") -> str:
    """One table cell, right-aligned for numbers, highlighted when ``flag``."""
    classes = [c for c, on in (("num", _is_number(value)), ("flag", flag)) if on]
    cls = f' class="{" ".join(classes)}"' if classes else ""
    return f"<{tag}{cls}>{_e(format_value(value))}</{tag}>"


def _table(columns: Sequence[Any], rows: Iterable[Sequence[Any]],
           flags: Iterable[Sequence[bool]] | None = None, caption: str | None = None) -> str:
    """An HTML table; ``flags`` (same shape as ``rows``) highlights cells."""
    flag_rows = list(flags) if flags is not None else None
    out = ['<div class="scroll"><table>']
    if caption:
        out.append(f"<caption>{_e(caption)}</caption>")
    out.append("<thead><tr>" + "".join(f"<th>{_e(c)}</th>" for c in columns) + "</tr></thead>")
    out.append("<tbody>")
    for i, row in enumerate(rows):
        marks = flag_rows[i] if flag_rows is not None else [False] * len(row)
        out.append("<tr>" + "".join(_cell(v, bool(f)) for v, f in zip(row, marks, strict=False))
                   + "</tr>")
    out.append("</tbody></table></div>")
    return "\n".join(out)


def render_table(table: Mapping[str, Any], level: int = 3) -> str:
    """Render a generic ``{title, columns, rows, notes}`` table (the study-table shape).

    ``rows`` may hold lists (in column order) or mappings (looked up by column name; when
    ``columns`` is missing, the keys of the rows in first-seen order). ``notes`` (a string or a
    list of strings) become a list under the table. Everything is escaped.
    """
    rows = list(table.get("rows") or [])
    columns = list(table.get("columns") or [])
    if not columns and rows and all(isinstance(r, Mapping) for r in rows):
        for r in rows:
            columns.extend(k for k in r if k not in columns)
    body = [[r.get(c) for c in columns] if isinstance(r, Mapping) else list(r) for r in rows]
    title = table.get("title") or table.get("name") or ""
    anchor = f' id="{_e(_slug(table.get("name") or title))}"' if title else ""
    out = [f"<h{level}{anchor}>{_e(title)}</h{level}>"] if title else []
    out.append(_table(columns, body) if columns or body else '<p class="note">(empty table)</p>')
    notes = table.get("notes") or []
    if isinstance(notes, str):
        notes = [notes]
    if notes:
        out.append('<ul class="note">' + "".join(f"<li>{_e(n)}</li>" for n in notes) + "</ul>")
    return "\n".join(out)


def _slug(text: Any) -> str:
    """An id-safe slug of ``text``."""
    keep = "".join(ch if ch.isalnum() else "-" for ch in str(text).lower())
    return "-".join(part for part in keep.split("-") if part) or "section"


def _kv(pairs: Iterable[tuple[str, Any]]) -> str:
    """A definition list of key/value pairs."""
    items = "".join(f"<dt>{_e(k)}</dt><dd>{_e(format_value(v))}</dd>" for k, v in pairs)
    return f'<dl class="kv">{items}</dl>'


# --------------------------------------------------------------------------- images


class _Images:
    """Turns image paths into ``src`` values for a page in ``out_dir`` and notes missing files."""

    def __init__(self, out_dir: Path, embed: bool) -> None:
        self.out_dir = out_dir
        self.root = out_dir.resolve()
        self.embed = embed
        self.missing: list[str] = []

    def src(self, path: Path | str) -> str:
        """The (unescaped) ``src`` of an image: a relative URL, or a data: URI when embedded."""
        p = Path(path)
        full = p if p.is_absolute() else self.out_dir / p
        try:
            rel: Path | None = full.resolve().relative_to(self.root)
        except ValueError:
            rel = None  # outside out_dir: embed so the report stays self-contained
        if not full.is_file():
            self.missing.append(str(path))
            shown = rel if rel is not None else Path(os.path.relpath(full, self.out_dir))
            return urllib.parse.quote(shown.as_posix())
        if self.embed or rel is None:
            mime = _MIME.get(full.suffix.lower(), "application/octet-stream")
            data = base64.b64encode(full.read_bytes()).decode("ascii")
            return f"data:{mime};base64,{data}"
        return urllib.parse.quote(rel.as_posix())

    def figure(self, path: Path | str, caption: str, alt: str, anchor: str | None = None) -> str:
        """A ``<figure>`` with the image and its caption."""
        ident = f' id="{_e(anchor)}"' if anchor else ""
        return (f"<figure{ident}><img src=\"{_e(self.src(path))}\" alt=\"{_e(alt)}\">"
                f"<figcaption>{_e(caption)}</figcaption></figure>")

    def warning(self) -> str:
        """A banner listing image files that were missing when the page was written."""
        if not self.missing:
            return ""
        items = "".join(f"<li>{_e(m)}</li>" for m in self.missing)
        return (f'<div class="banner" id="missing-images"><b>{len(self.missing)} image file(s) '
                f"missing when the report was written:</b><ul>{items}</ul></div>")


# --------------------------------------------------------------------------- page


def _page(title: str, body: Sequence[str]) -> str:
    """The full HTML document around ``body``."""
    return "\n".join([
        "<!DOCTYPE html>",
        '<html lang="en">',
        "<head>",
        '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title>",
        f"<style>{_CSS}</style>",
        f"<script>{_IMAGE_CHECK}</script>",
        "</head>",
        "<body>",
        '<div class="banner" id="image-check" hidden></div>',
        *body,
        '<p class="note">Written by exolab <code>replay.report</code>.</p>',
        "</body>",
        "</html>",
        "",
    ])


def _write(out_dir: Path, name: str, text: str) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / name
    path.write_text(text, encoding="utf-8")
    return path


def _mapping(value: Any) -> Mapping[str, Any]:
    return value if isinstance(value, Mapping) else {}


# --------------------------------------------------------------------------- session report


def _quality_flags(trial: Mapping[str, Any]) -> list[str]:
    """Human-readable data-quality problems of one trial (empty when clean)."""
    q = _mapping(trial.get("quality"))
    flags = []
    for key, word in (("gaps", "gap"), ("drops", "drop"), ("pauses", "pause"),
                      ("bad_messages", "bad message")):
        n = q.get(key)
        if _is_number(n) and n > 0:
            flags.append(f"{format_value(n)} {word}{'s' if n != 1 else ''}")
    if q.get("interrupted") or trial.get("status") == "interrupted":
        flags.append("interrupted")
    for topic, stream in _mapping(q.get("streams")).items():
        s = _mapping(stream)
        rate, expected = s.get("rate_hz"), s.get("expected_hz")
        if _is_number(expected) and expected > 0 and (
                not _is_number(rate) or abs(rate / expected - 1.0) > _RATE_TOLERANCE):
            flags.append(f"{topic} at {format_value(rate)} Hz "
                         f"(expected {format_value(expected)} Hz)")
        if s.get("count") == 0:
            flags.append(f"{topic}: no messages")
    return flags


def _session_header(metrics: Mapping[str, Any]) -> str:
    s = _mapping(metrics.get("session"))
    trials = [t for t in metrics.get("trials") or [] if isinstance(t, Mapping)]
    out = [_kv([
        ("file", s.get("file")), ("subject", s.get("subject")), ("gait", s.get("gait")),
        ("protocols", s.get("protocols")), ("seed", s.get("seed")),
        ("complete", s.get("complete")), ("read error", s.get("read_error")),
        ("duration (s)", s.get("duration_s")), ("trials", len(trials)),
        ("schema", metrics.get("schema")),
    ])]
    problems = []
    if s.get("read_error"):
        problems.append(f"The recording could not be read completely: {s['read_error']}")
    if s.get("complete") is False:
        problems.append("The session is incomplete (not every planned trial was recorded).")
    if metrics.get("schema") not in (None, "exolab.metrics/1"):
        problems.append(f"Unexpected metrics schema {metrics.get('schema')!r}.")
    out.extend(f'<div class="banner">{_e(p)}</div>' for p in problems)
    return "\n".join(out)


def _quality_section(trials: Sequence[Mapping[str, Any]]) -> str:
    columns = ["#", "TOI", "status", "gaps", "drops", "pauses", "interrupted", "bad msgs",
               "streams (rate / expected Hz)", "flags"]
    rows, marks = [], []
    for t in trials:
        q = _mapping(t.get("quality"))
        streams = "; ".join(
            f"{topic}: {format_value(_mapping(st).get('rate_hz'))}"
            f" / {format_value(_mapping(st).get('expected_hz'))}"
            f" (n={format_value(_mapping(st).get('count'))})"
            for topic, st in _mapping(q.get("streams")).items())
        flags = _quality_flags(t)
        row = [t.get("index"), t.get("toi"), t.get("status"), q.get("gaps"), q.get("drops"),
               q.get("pauses"), q.get("interrupted"), q.get("bad_messages"), streams or None,
               "; ".join(flags) or "ok"]
        rows.append(row)
        marks.append([False, False, t.get("status") == "interrupted",
                      *[_is_number(v) and v > 0 for v in row[3:6]], bool(q.get("interrupted")),
                      _is_number(row[7]) and row[7] > 0, any(" Hz (expected" in f for f in flags),
                      bool(flags)])
    flagged = [(t, _quality_flags(t)) for t in trials]
    flagged = [(t, f) for t, f in flagged if f]
    summary = ('<p class="ok">No data-quality flags.</p>' if not flagged else
               '<ul id="quality-flags">' + "".join(
                   f'<li class="flag">trial #{_e(t.get("index"))} (TOI {_e(t.get("toi"))}): '
                   f"{_e('; '.join(f))}</li>" for t, f in flagged) + "</ul>")
    return summary + "\n" + _table(columns, rows, marks)


def _metric_rows(trials: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[Any]]]:
    columns = ["#", "prot.", "TOI", "case", "task", "elevation", "exo mode", "workpiece",
               "status", "start (s)", "duration (s)", "sway (cm²)", "acc. area (cm²/s⁴)",
               "COP f50 (Hz)", "CF (Hz)", "HFA slope", "COM h (m)", "HR mean (bpm)",
               "HR SD (bpm)", "beats", "exo RMS L/R (N·m)", "exo peak L/R (N·m)",
               "weld accuracy", "weld precision", "completion (%)"]
    rows = []
    for t in trials:
        sway, psd, ip = (_mapping(t.get(k)) for k in ("sway", "cop_psd", "ip"))
        heart, exo, weld = (_mapping(t.get(k)) for k in ("heart", "exo", "weld"))
        left, right = _mapping(exo.get("left")), _mapping(exo.get("right"))
        rms, peak = (f"{format_value(left.get(k))} / {format_value(right.get(k))}" if exo
                     else None for k in ("rms_nm", "peak_nm"))
        rows.append([
            t.get("index"), t.get("protocol"), t.get("toi"), t.get("case"), t.get("task"),
            t.get("elevation"), t.get("exo_mode"), t.get("workpiece"), t.get("status"),
            t.get("start_s"), t.get("duration_s"), sway.get("cop_area_cm2"),
            sway.get("acc_area_cm2_s4"), psd.get("median_frequency_hz"), ip.get("crossover_hz"),
            ip.get("hfa_slope"), ip.get("com_height_m"), heart.get("mean_bpm"),
            heart.get("sd_bpm"), heart.get("n_beats"), rms, peak,
            weld.get("accuracy"), weld.get("precision"), weld.get("completion_pct"),
        ])
    return columns, rows


def _not_computed(trials: Sequence[Mapping[str, Any]]) -> str:
    items = []
    for t in trials:
        for name, why in _mapping(t.get("not_computed")).items():
            items.append(f"<li>trial #{_e(t.get('index'))} (TOI {_e(t.get('toi'))}, "
                         f"{_e(t.get('case'))}): {_e(name)} — not computed: {_e(why)}</li>")
    if not items:
        return '<p class="ok">Every metric was computed.</p>'
    return '<ul id="not-computed">' + "".join(items) + "</ul>"


def _weld_section(trials: Sequence[Mapping[str, Any]], images: _Images) -> str:
    figures, rows = [], []
    for t in trials:
        weld = t.get("weld")
        if not isinstance(weld, Mapping):
            continue
        areas = _mapping(weld.get("areas"))
        rows.append([t.get("index"), t.get("toi"), t.get("case"), t.get("workpiece"),
                     weld.get("accuracy"), weld.get("precision"), weld.get("completion_pct"),
                     *(areas.get(k) for k in ("wp", "w", "t", "o", "u"))])
        if weld.get("image"):
            caption = (f"Trial #{format_value(t.get('index'))}, TOI {format_value(t.get('toi'))} "
                       f"({format_value(t.get('case'))}): accuracy "
                       f"{format_value(weld.get('accuracy'), 3)}, precision "
                       f"{format_value(weld.get('precision'), 3)}, completion "
                       f"{format_value(weld.get('completion_pct'), 3)} %")
            figures.append(images.figure(weld["image"], caption,
                                         f"weld image of trial {t.get('index')}"))
    if not rows:
        return '<p class="note">No welding trial was scored.</p>'
    table = _table(["#", "TOI", "case", "workpiece", "accuracy", "precision", "completion (%)",
                    "A_wp", "A_w", "A_t", "A_o", "A_u"], rows)
    return table + "\n" + ('<div class="welds">' + "".join(figures) + "</div>" if figures else "")


def _figures_section(figures: Mapping[str, Path | str], images: _Images) -> str:
    if not figures:
        return '<p class="note">No figures were drawn.</p>'
    return "\n".join(images.figure(path, FIGURE_CAPTIONS.get(name, name), name,
                                   anchor=f"fig-{_slug(name)}")
                     for name, path in figures.items())


def write_session_report(metrics: Mapping[str, Any], out_dir: Path | str,
                         figures: Mapping[str, Path | str], *, embed_images: bool = False,
                         filename: str = SESSION_REPORT) -> Path:
    """Write the HTML report of one session to ``out_dir/report.html``; returns its path.

    ``metrics`` is the session metrics dict (``exolab.metrics/1``); ``figures`` maps figure
    names (those of :data:`replay.figures.FIGURE_FILES` get captions) to image paths, absolute
    or relative to ``out_dir``. Weld images are taken from each trial's ``weld.image``
    (relative to ``out_dir``). Sections: session header, data-quality flags, per-trial
    metrics, figures, weld images, metrics not computed. Missing sections and missing image
    files are reported in the page, never raised.
    """
    out = Path(out_dir)
    images = _Images(out, embed_images)
    trials = [t for t in metrics.get("trials") or [] if isinstance(t, Mapping)]
    session = _mapping(metrics.get("session"))
    title = (f"exolab session report: subject {format_value(session.get('subject'))}, "
             f"{format_value(session.get('gait'))}")
    columns, rows = _metric_rows(trials)
    parts = [
        f"<h1>{_e(title)}</h1>",
        '<nav><a href="#session">Session</a><a href="#quality">Data quality</a>'
        '<a href="#metrics">Metrics</a><a href="#figures">Figures</a>'
        '<a href="#welds">Weld images</a><a href="#not-computed-h">Not computed</a></nav>',
        '<h2 id="session">Session</h2>', _session_header(metrics),
        '<h2 id="quality">Data quality</h2>', _quality_section(trials),
        '<h2 id="metrics">Per-trial metrics</h2>',
        _table(columns, rows) if trials else '<p class="note">No trial in this session.</p>',
        '<h2 id="figures">Figures</h2>', _figures_section(figures, images),
        '<h2 id="welds">Weld images</h2>', _weld_section(trials, images),
        '<h2 id="not-computed-h">Not computed</h2>', _not_computed(trials),
    ]
    parts.insert(1, images.warning())
    return _write(out, filename, _page(title, parts))


# --------------------------------------------------------------------------- study report


def write_study_report(study: Mapping[str, Any], out_dir: Path | str,
                       figures: Mapping[str, Path | str] | None = None, *,
                       embed_images: bool = False, filename: str = STUDY_REPORT) -> Path:
    """Write the HTML report of a study to ``out_dir/study_report.html``; returns its path.

    ``study`` holds ``{"gaits": {gait: {"tables": [table, ...]}}, "fits": [row, ...]}``; every
    table has the generic ``{name, title, columns, rows, notes}`` shape (see
    :func:`render_table`) and the fit rows are mappings (``toi``, ``case``, ``alpha``, ...) or
    lists. Any other top-level key holding such tables (a table or a list of them) is rendered
    too. ``figures`` are shown as in the session report.
    """
    out = Path(out_dir)
    images = _Images(out, embed_images)
    title = str(study.get("title") or "exolab study report")
    parts = [f"<h1>{_e(title)}</h1>"]
    gaits = _mapping(study.get("gaits"))
    nav = [f'<a href="#gait-{_e(_slug(g))}">{_e(g)}</a>' for g in gaits]
    nav.append('<a href="#fits">Model fits</a>')
    if figures:
        nav.append('<a href="#figures">Figures</a>')
    parts.append("<nav>" + "".join(nav) + "</nav>")
    if not gaits:
        parts.append('<p class="note">No per-gait tables.</p>')
    for gait, content in gaits.items():
        parts.append(f'<h2 id="gait-{_e(_slug(gait))}">Gait: {_e(gait)}</h2>')
        tables = _mapping(content).get("tables") or []
        if not tables:
            parts.append('<p class="note">No tables for this gait.</p>')
        parts.extend(render_table(t) for t in tables if isinstance(t, Mapping))
    parts.append('<h2 id="fits">Model fits</h2>')
    fits = study.get("fits")
    if isinstance(fits, Mapping):
        parts.append(render_table(fits))
    elif fits:
        parts.append(render_table({"title": "Best-fit LQR parameters per TOI", "rows": fits,
                                   "name": "fits"}))
    else:
        parts.append('<p class="note">No model fits.</p>')
    for key, value in study.items():
        if key in ("gaits", "fits", "title"):
            continue
        tables = [value] if isinstance(value, Mapping) else value
        if isinstance(tables, list) and tables and all(
                isinstance(t, Mapping) and "rows" in t for t in tables):
            parts.append(f'<h2 id="{_e(_slug(key))}">{_e(key)}</h2>')
            parts.extend(render_table(t) for t in tables)
    if figures:
        parts += ['<h2 id="figures">Figures</h2>', _figures_section(figures, images)]
    parts.insert(1, images.warning())
    return _write(out, filename, _page(title, parts))
