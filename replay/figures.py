"""PNG figures of one scored session, drawn from its metrics dict (``exolab.metrics/1``).

Every ``plot_*`` function takes the session metrics dict (or one trial of it), writes one PNG
into ``out_dir`` and returns the written path. A missing or ``None`` section never raises: the
panel it would have filled says ``not computed: <reason>`` (the reason comes from the trial's
``not_computed`` map when it has one). :func:`write_session_figures` draws them all and returns
the ``{name: path}`` map that :func:`replay.report.write_session_report` takes.

Figures (file names are fixed, so a report can link them):

``ip_curves.png``
    IP height / COM height against frequency (log x), one panel per TOI in a 2x4 grid
    (Protocol A, TOI 1-4, on top; Protocol B, TOI 5-8, below) with the COM line at 1 dashed
    and the crossover frequency marked, as in the paper's IP height-frequency figures.
``sway_cop.png`` / ``sway_acc.png``
    The COP excursion and the sway acceleration per TOI, scattered, with the 95 % prediction
    ellipse and its area.
``cop_psd.png``
    COP power spectral density (log-log), one panel per protocol, one colour per TOI,
    anterior-posterior solid and medio-lateral dashed, median frequency marked.
``heart_rate.png``
    Mean heart rate +- SD per TOI (bars), and the instantaneous rate over each trial.
``exo_torque.png``
    Exoskeleton torque (left and right knee) over time for every trial that carries it.
``weld_summary.png``
    Welding accuracy, precision and completion rate per TOI (bars).

The drawing is deterministic: Matplotlib's default style is forced (a user's matplotlibrc has
no effect), the size and dpi are fixed and the PNG carries no ``Software`` or date metadata, so
the same metrics give the same bytes. Only the Agg canvas is used (no pyplot, no GUI, no global
figure registry), so nothing needs closing and the module is safe headless.
"""

from __future__ import annotations

import functools
import math
import multiprocessing as mp
import os
import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib.style
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse
from matplotlib.ticker import AutoLocator, FuncFormatter, LogLocator, MaxNLocator, NullLocator

__all__ = [
    "DPI",
    "FIGURE_FILES",
    "plot_cop_psd",
    "plot_exo_torque",
    "plot_heart_rate",
    "plot_ip_curves",
    "plot_sway_ellipses",
    "plot_weld_summary",
    "write_session_figures",
]

DPI = 100
"""Resolution of every PNG (dots per inch); the sizes below are in inches."""

FIGURE_FILES: dict[str, str] = {
    "ip_curves": "ip_curves.png",
    "sway_cop": "sway_cop.png",
    "sway_acc": "sway_acc.png",
    "cop_psd": "cop_psd.png",
    "heart_rate": "heart_rate.png",
    "exo_torque": "exo_torque.png",
    "weld_summary": "weld_summary.png",
}
"""Figure name -> file name written by :func:`write_session_figures`."""

TOIS = tuple(range(1, 9))
TOI_CASES = {1: "LE", 2: "HE", 3: "LE+Exo", 4: "HE+Exo", 5: "LE", 6: "HE", 7: "LE+Exo", 8: "HE+Exo"}

# Metadata keys Matplotlib would otherwise fill in; None removes them from the PNG.
_PNG_METADATA: dict[str, str | None] = {"Software": None}
# Session-level settings a style must not touch (Matplotlib's own style blacklist).
_NOT_STYLE = frozenset({"backend", "backend_fallback", "interactive", "toolbar", "timezone",
                        "tk.window_focus", "figure.raise_window", "figure.max_open_warning",
                        "docstring.hardcopy", "savefig.directory", "date.epoch"})
_PNG_COMPRESSION = 3  # zlib level: files ~10 % larger than level 6, encoding twice as fast
_STYLE: dict[str, Any] = {
    "font.size": 8.0,
    "axes.titlesize": 8.5,
    "axes.labelsize": 8.0,
    "legend.fontsize": 6.5,
    "xtick.labelsize": 7.0,
    "ytick.labelsize": 7.0,
    "lines.linewidth": 1.0,
    "path.simplify": True,
    "agg.path.chunksize": 0,
    # A fixed title height skips Matplotlib's per-axes title/tick overlap search (slow).
    "axes.titley": 1.0,
    "axes.titlepad": 4.0,
}
_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")
_MISSING_COLOUR = "#888888"


# --------------------------------------------------------------------------- helpers


def _floats(values: Iterable[Any] | None) -> np.ndarray:
    """A float array from a JSON list; ``None`` (JSON null) and non-numbers become NaN."""
    if values is None:
        return np.empty(0)
    out = []
    for v in values:
        try:
            out.append(float(v) if v is not None else math.nan)
        except (TypeError, ValueError):
            out.append(math.nan)
    return np.asarray(out, dtype=float)


def _num(value: Any) -> float | None:
    """A finite float, or None for a missing, null, non-numeric or non-finite value."""
    if value is None or isinstance(value, bool):
        return None
    try:
        f = float(value)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _section(trial: Mapping[str, Any], name: str) -> Mapping[str, Any] | None:
    """The trial's ``name`` section when it is a mapping, else None."""
    value = trial.get(name)
    return value if isinstance(value, Mapping) else None


def _reason(trial: Mapping[str, Any], *names: str) -> str:
    """Why a section is absent: the first matching ``not_computed`` entry, else a default."""
    reasons = trial.get("not_computed")
    if isinstance(reasons, Mapping):
        for name in names:
            if reasons.get(name):
                return str(reasons[name])
        for key, why in reasons.items():
            if any(str(key).startswith(name) for name in names) and why:
                return str(why)
    return "no data"


def _trials(metrics: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """The metrics' trials that are mappings, in their recorded order."""
    trials = metrics.get("trials") or []
    return [t for t in trials if isinstance(t, Mapping)]


def _by_toi(metrics: Mapping[str, Any]) -> dict[int, list[Mapping[str, Any]]]:
    """Trials grouped by TOI (1-8); trials with another or no TOI are left out."""
    groups: dict[int, list[Mapping[str, Any]]] = {toi: [] for toi in TOIS}
    for trial in _trials(metrics):
        toi = trial.get("toi")
        if isinstance(toi, int) and toi in groups:
            groups[toi].append(trial)
    return groups


def _label(trial: Mapping[str, Any]) -> str:
    """Short legend label of a trial: ``#index`` plus ``(int.)`` when interrupted."""
    label = f"#{trial.get('index', '?')}"
    if trial.get("status") == "interrupted":
        label += " (int.)"
    return label


def _toi_title(toi: int, trials: Sequence[Mapping[str, Any]]) -> str:
    """Panel title ``TOI n: case`` (the case from the data, else the paper's)."""
    case = next((str(t["case"]) for t in trials if t.get("case")), TOI_CASES.get(toi, ""))
    return f"TOI {toi}: {case}"


def _note(ax: Axes, text: str) -> None:
    """Write a centred grey note (e.g. ``not computed: ...``) into an empty panel."""
    ax.text(0.5, 0.5, _wrap(text, 34), transform=ax.transAxes, ha="center", va="center",
            color=_MISSING_COLOUR, fontsize=7)


def _wrap(text: str, width: int) -> str:
    """Break ``text`` on spaces into lines of at most about ``width`` characters."""
    lines: list[str] = []
    line = ""
    for word in text.split():
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    lines.append(line)
    return "\n".join(lines[:4])


_PLAIN_LOG_FORMAT = FuncFormatter(lambda value, _pos: f"{value:g}")
"""Log-axis tick labels as plain numbers (0.1, 1, 1e-05): no mathtext parsing, much faster."""


def _lean_ticks(fig: Figure) -> None:
    """Few major ticks and no minor ticks on every axes: tick objects dominate drawing time.

    Explicitly placed ticks (a ``FixedLocator``, e.g. bar labels) are kept.
    """
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            if axis.get_scale() == "log":
                axis.set_major_locator(LogLocator(numticks=5))
                axis.set_major_formatter(_PLAIN_LOG_FORMAT)
            elif isinstance(axis.get_major_locator(), AutoLocator):
                axis.set_major_locator(MaxNLocator(nbins=5))
            axis.set_minor_locator(NullLocator())


def _new_figure(width_in: float, height_in: float) -> Figure:
    """A figure on its own Agg canvas (no pyplot state)."""
    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _draw(path: Path, width_in: float, height_in: float,
          body: Callable[[Figure], None]) -> Path:
    """Draw ``body`` on a fresh figure in the fixed style and save it as a deterministic PNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with matplotlib.rc_context(_rc()):
        fig = _new_figure(width_in, height_in)
        body(fig)
        _lean_ticks(fig)
        fig.savefig(path, format="png", dpi=DPI, metadata=_PNG_METADATA,
                    pil_kwargs={"compress_level": _PNG_COMPRESSION})
    return path


@functools.cache
def _rc() -> dict[str, Any]:
    """Matplotlib's default style plus ours, resolved once (applying a style is slow)."""
    with matplotlib.style.context(["default", _STYLE]):
        return {k: v for k, v in matplotlib.rcParams.items()
                if k not in _NOT_STYLE and not k.startswith("webagg.")}


def _toi_grid(fig: Figure, xlabel: str, ylabel: str) -> list[Axes]:
    """Eight axes sharing both scales in a 2x4 grid, TOI 1-4 on the top row and 5-8 below.

    Shared scales make the TOIs comparable at a glance (as in the paper's grids) and only the
    outer panels carry tick labels, which also keeps drawing fast.
    """
    axes = fig.subplots(2, 4, squeeze=False, sharex=True, sharey=True)
    fig.subplots_adjust(left=0.065, right=0.985, bottom=0.1, top=0.88, wspace=0.12, hspace=0.28)
    fig.supxlabel(xlabel, fontsize=8, y=0.01)
    fig.supylabel(ylabel, fontsize=8, x=0.005)
    flat = [ax for row in axes for ax in row]
    for ax in flat:
        ax.label_outer()
    return flat


def _suptitle(fig: Figure, metrics: Mapping[str, Any], what: str) -> None:
    """Figure title: what is shown, for which subject and gait."""
    raw = metrics.get("session")
    session: Mapping[str, Any] = raw if isinstance(raw, Mapping) else {}
    subject = session.get("subject") or "?"
    gait = session.get("gait") or "?"
    fig.suptitle(f"{what} - subject {subject}, {gait}", fontsize=9.5)


# --------------------------------------------------------------------------- IP curves


def _ip_panel(ax: Axes, toi: int, trials: Sequence[Mapping[str, Any]]) -> None:
    """One TOI's IP ratio curves with the COM line and the crossover markers."""
    ax.set_title(_toi_title(toi, trials))
    ax.axhline(1.0, color="black", linestyle="--", linewidth=0.8)
    if not trials:
        _note(ax, "no trial")
        return
    drawn = 0
    reasons = []
    for k, trial in enumerate(trials):
        ip = _section(trial, "ip")
        freq = _floats(ip.get("frequencies_hz")) if ip else np.empty(0)
        ratio = _floats(ip.get("ip_ratio")) if ip else np.empty(0)
        n = min(freq.size, ratio.size)
        freq, ratio = freq[:n], ratio[:n]
        ok = (freq > 0) & np.isfinite(freq)
        if not ip or not np.any(ok & np.isfinite(ratio)):
            reasons.append(f"{_label(trial)} not computed: {_reason(trial, 'ip')}")
            continue
        colour = _COLOURS[k % len(_COLOURS)]
        label = _label(trial)
        ax.plot(freq[ok], ratio[ok], color=colour, label=label)
        cf = _num(ip.get("crossover_hz"))
        if cf is not None and cf > 0:
            ax.plot([cf], [1.0], marker="o", markersize=4, color=colour, markeredgecolor="black",
                    markeredgewidth=0.5, linestyle="none")
            ax.annotate(f"CF {cf:.2f} Hz", (cf, 1.0), xytext=(3, 4), textcoords="offset points",
                        fontsize=6, color=colour)
        drawn += 1
    if drawn:
        ax.set_xscale("log")  # shared: every panel of the grid becomes log-x
        if len(trials) > 1:
            ax.legend(loc="upper right", frameon=False)
    if reasons:
        if drawn:
            ax.text(0.02, 0.02, "\n".join(reasons), transform=ax.transAxes, fontsize=5.5,
                    color=_MISSING_COLOUR, va="bottom")
        else:
            _note(ax, "; ".join(r.split(" ", 1)[1] if len(trials) == 1 else r for r in reasons))


def plot_ip_curves(metrics: Mapping[str, Any], out_dir: Path | str,
                   filename: str = FIGURE_FILES["ip_curves"]) -> Path:
    """IP height-frequency curves normalised by COM height, one panel per TOI (2x4).

    Each panel plots ``ip.ip_ratio`` against ``ip.frequencies_hz`` on a log frequency axis,
    dashes the COM height (ratio 1) and marks the crossover frequency on it. Null ratios are
    gaps in the line. Returns the written path.
    """
    groups = _by_toi(metrics)

    def body(fig: Figure) -> None:
        for ax, toi in zip(_toi_grid(fig, "frequency (Hz)", "IP height / COM height"), TOIS,
                           strict=True):
            _ip_panel(ax, toi, groups[toi])
        _suptitle(fig, metrics, "IP height-frequency curves")

    return _draw(Path(out_dir) / filename, 12.0, 5.6, body)


# --------------------------------------------------------------------------- sway ellipses

_SWAY_KINDS = {
    # kind: (xy key, ellipse key, area key, to-plot scale, axis unit, area unit, title)
    "cop": ("cop_xy_m", "cop_ellipse", "cop_area_cm2", 100.0, "cm", "cm²", "COP sway"),
    "acc": ("acc_xy_mps2", "acc_ellipse", "acc_area_cm2_s4", 100.0, "cm/s²", "cm²/s⁴",
            "Sway acceleration"),
}


def _sway_panel(ax: Axes, toi: int, trials: Sequence[Mapping[str, Any]], kind: str) -> None:
    """One TOI's scatter and 95 % ellipse(s) for COP (``cop``) or acceleration (``acc``)."""
    xy_key, ell_key, area_key, scale, _, area_unit, _ = _SWAY_KINDS[kind]
    ax.set_title(_toi_title(toi, trials))
    if not trials:
        _note(ax, "no trial")
        return
    areas = []
    reasons = []
    for k, trial in enumerate(trials):
        sway = _section(trial, "sway")
        xy = sway.get(xy_key) if sway else None
        xs = _floats(xy.get("x")) * scale if isinstance(xy, Mapping) else np.empty(0)
        ys = _floats(xy.get("y")) * scale if isinstance(xy, Mapping) else np.empty(0)
        n = min(xs.size, ys.size)
        xs, ys = xs[:n], ys[:n]
        ellipse = sway.get(ell_key) if sway else None
        area = _num(sway.get(area_key)) if sway else None
        if n == 0 and not isinstance(ellipse, Mapping):
            reasons.append(f"not computed: {_reason(trial, ell_key, area_key, 'sway')}")
            continue
        colour = _COLOURS[k % len(_COLOURS)]
        if n:
            ax.plot(xs, ys, linestyle="none", marker=".", markersize=2.0, markeredgewidth=0,
                    color=colour, alpha=0.6)
        if isinstance(ellipse, Mapping):
            centre = _floats(ellipse.get("centre"))
            axes_ = _floats(ellipse.get("semi_axes"))
            angle = _num(ellipse.get("angle_rad")) or 0.0
            if centre.size == 2 and axes_.size == 2 and np.all(np.isfinite(np.r_[centre, axes_])):
                ax.add_patch(Ellipse((centre[0] * scale, centre[1] * scale),
                                     2 * axes_[0] * scale, 2 * axes_[1] * scale,
                                     angle=math.degrees(angle), fill=False, edgecolor=colour,
                                     linewidth=1.2))
                ax.plot([centre[0] * scale], [centre[1] * scale], marker="+", color=colour)
        if area is not None:
            areas.append(f"{_label(trial)} A={area:.3g} {area_unit}" if len(trials) > 1
                         else f"A = {area:.3g} {area_unit}")
    if reasons and not areas and not ax.lines and not ax.patches:
        _note(ax, "; ".join(reasons))
        return
    ax.set_aspect("equal", adjustable="box")
    text = "\n".join(areas + reasons)
    if text:
        ax.text(0.02, 0.98, text, transform=ax.transAxes, va="top", fontsize=6,
                bbox={"boxstyle": "round,pad=0.2", "facecolor": "white", "alpha": 0.8,
                      "linewidth": 0})


def plot_sway_ellipses(metrics: Mapping[str, Any], out_dir: Path | str, kind: str = "cop",
                       filename: str | None = None) -> Path:
    """Scatter plus 95 % prediction ellipse per TOI, for the COP or the sway acceleration.

    ``kind="cop"`` draws ``sway.cop_xy_m`` with ``sway.cop_ellipse`` (plotted in cm, area in
    cm²); ``kind="acc"`` draws ``sway.acc_xy_mps2`` with ``sway.acc_ellipse`` (plotted in
    cm/s², area in cm²/s⁴). The ellipse centre and semi-axes are taken in the units of the
    samples (m or m/s²) and the angle from the x axis (lab axes of scenes_spec.conventions:
    x anterior, A-P; y to the left, M-L). Returns the written path.
    """
    if kind not in _SWAY_KINDS:
        raise ValueError(f"kind must be one of {sorted(_SWAY_KINDS)}, not {kind!r}")
    groups = _by_toi(metrics)
    name = filename or FIGURE_FILES[f"sway_{kind}"]

    def body(fig: Figure) -> None:
        unit = _SWAY_KINDS[kind][4]
        axes = _toi_grid(fig, f"A-P, x ({unit})", f"M-L, y ({unit})")
        for ax, toi in zip(axes, TOIS, strict=True):
            _sway_panel(ax, toi, groups[toi], kind)
        _suptitle(fig, metrics, f"{_SWAY_KINDS[kind][6]} with 95 % ellipse")

    return _draw(Path(out_dir) / name, 12.0, 6.0, body)


# --------------------------------------------------------------------------- COP PSD


def _psd_panel(ax: Axes, protocol: str, trials: Sequence[Mapping[str, Any]]) -> None:
    """PSD lines (AP solid, ML dashed) of one protocol's trials, coloured by TOI."""
    ax.set_title(f"Protocol {protocol}")
    reasons = []
    drawn = 0
    for trial in trials:
        toi = trial.get("toi")
        colour = _COLOURS[(toi - 1) % len(_COLOURS)] if isinstance(toi, int) else "black"
        psd = _section(trial, "cop_psd")
        freq = _floats(psd.get("frequencies_hz")) if psd else np.empty(0)
        label = f"TOI {toi} {_label(trial)}"
        shown = False
        for key, style, axis in (("psd_ap_m2_per_hz", "-", "AP"), ("psd_ml_m2_per_hz", "--", "ML")):
            power = _floats(psd.get(key)) if psd else np.empty(0)
            n = min(freq.size, power.size)
            f, p = freq[:n], power[:n]
            ok = np.isfinite(f) & np.isfinite(p) & (f > 0) & (p > 0)
            if np.any(ok):
                ax.plot(f[ok], p[ok], color=colour, linestyle=style,
                        label=f"{label} {axis}")
                shown = True
        if not shown:
            reasons.append(f"{label}: not computed: {_reason(trial, 'cop_psd', 'psd')}")
            continue
        drawn += 1
        median = _num(psd.get("median_frequency_hz")) if psd else None
        if median is not None and median > 0:
            ax.axvline(median, color=colour, linestyle=":", linewidth=0.8)
    if not trials:
        _note(ax, "no trial")
        return
    if drawn:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel("COP PSD (m²/Hz)")
        ax.legend(loc="lower left", frameon=False, ncol=2)
        if reasons:
            ax.text(0.98, 0.98, "\n".join(reasons), transform=ax.transAxes, ha="right", va="top",
                    fontsize=5.5, color=_MISSING_COLOUR)
    else:
        _note(ax, "; ".join(reasons))


def plot_cop_psd(metrics: Mapping[str, Any], out_dir: Path | str,
                 filename: str = FIGURE_FILES["cop_psd"]) -> Path:
    """COP power spectral density on log-log axes, one panel per protocol (A, B).

    Each trial gives an anterior-posterior (solid) and a medio-lateral (dashed) line in its
    TOI's colour, and a dotted vertical line at its median frequency. Returns the written path.
    """
    trials = _trials(metrics)
    protocols = sorted({str(t.get("protocol")) for t in trials if t.get("protocol")}) or ["A", "B"]

    def body(fig: Figure) -> None:
        axes = fig.subplots(1, len(protocols), squeeze=False)[0]
        fig.subplots_adjust(left=0.08, right=0.98, bottom=0.13, top=0.86, wspace=0.25)
        for ax, protocol in zip(axes, protocols, strict=True):
            _psd_panel(ax, protocol, [t for t in trials if str(t.get("protocol")) == protocol])
        _suptitle(fig, metrics, "COP power spectral density")

    return _draw(Path(out_dir) / filename, 5.0 * len(protocols) + 1.0, 4.0, body)


# --------------------------------------------------------------------------- heart rate


def _ordered(metrics: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """Trials sorted by TOI then index (trials without a TOI last)."""
    def key(t: Mapping[str, Any]) -> tuple[int, int]:
        toi, index = t.get("toi"), t.get("index")
        return (toi if isinstance(toi, int) else 99, index if isinstance(index, int) else 0)
    return sorted(_trials(metrics), key=key)


def plot_heart_rate(metrics: Mapping[str, Any], out_dir: Path | str,
                    filename: str = FIGURE_FILES["heart_rate"]) -> Path:
    """Heart rate per trial: mean +- SD bars by TOI (left) and the instantaneous rate (right).

    ``heart.bpm`` may be as long as ``heart.beat_times_s`` or one shorter (one rate per
    interval, drawn at the interval's end); times are shown relative to the trial's first beat.
    Returns the written path.
    """
    trials = _ordered(metrics)

    def body(fig: Figure) -> None:
        ax_bar, ax_line = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.4]})
        fig.subplots_adjust(left=0.07, right=0.98, bottom=0.16, top=0.86, wspace=0.22)
        labels, means, sds, colours, missing = [], [], [], [], []
        lines = 0
        for trial in trials:
            toi = trial.get("toi")
            colour = _COLOURS[(toi - 1) % len(_COLOURS)] if isinstance(toi, int) else "black"
            labels.append(f"T{toi}\n{_label(trial)}")
            heart = _section(trial, "heart")
            mean = _num(heart.get("mean_bpm")) if heart else None
            means.append(mean if mean is not None else 0.0)
            sd = _num(heart.get("sd_bpm")) if heart else None
            sds.append(sd if sd is not None else 0.0)
            colours.append(colour if mean is not None else "none")
            if mean is None:
                missing.append(len(labels) - 1)
            if heart:
                times = _floats(heart.get("beat_times_s"))
                bpm = _floats(heart.get("bpm"))
                if times.size == bpm.size + 1:
                    times = times[1:]
                n = min(times.size, bpm.size)
                if n:
                    t0 = times[0] if np.isfinite(times[0]) else 0.0
                    ax_line.plot(times[:n] - t0, bpm[:n], color=colour,
                                 label=f"TOI {toi} {_label(trial)}")
                    lines += 1
        ax_bar.set_title("Mean heart rate per trial (± SD)")
        ax_line.set_title("Instantaneous heart rate")
        if not trials:
            _note(ax_bar, "no trial")
            _note(ax_line, "no trial")
            return
        x = np.arange(len(labels))
        ax_bar.bar(x, means, yerr=sds, color=colours, edgecolor="black", linewidth=0.5,
                   capsize=2, error_kw={"linewidth": 0.7})
        ax_bar.set_xticks(x, labels, fontsize=6)
        ax_bar.set_ylabel("heart rate (bpm)")
        valid = [m for i, m in enumerate(means) if i not in missing]
        if valid:
            ax_bar.set_ylim(0.0, max(m + s for m, s in zip(means, sds, strict=True)) * 1.15)
        for i in missing:
            ax_bar.text(x[i], 0.02, "not computed", rotation=90, ha="center", va="bottom",
                        fontsize=6, color=_MISSING_COLOUR, transform=ax_bar.get_xaxis_transform())
        if lines:
            ax_line.set_xlabel("time from first beat (s)")
            ax_line.set_ylabel("heart rate (bpm)")
            ax_line.legend(loc="upper right", frameon=False, ncol=2)
        else:
            reasons = {_reason(t, "heart") for t in trials}
            _note(ax_line, "not computed: " + "; ".join(sorted(reasons)))
        _suptitle(fig, metrics, "Heart rate")

    return _draw(Path(out_dir) / filename, 11.0, 3.8, body)


# --------------------------------------------------------------------------- exo torque


def plot_exo_torque(metrics: Mapping[str, Any], out_dir: Path | str,
                    filename: str = FIGURE_FILES["exo_torque"]) -> Path:
    """Left and right knee exoskeleton torque over time, one row per trial that has a trace.

    Trials whose ``exo`` section is missing are listed in a note instead. Returns the written
    path.
    """
    with_trace, without = [], []
    for trial in _ordered(metrics):
        exo = _section(trial, "exo")
        t = _floats(exo.get("torque_t_s")) if exo else np.empty(0)
        if t.size:
            with_trace.append((trial, exo))
        else:
            without.append(trial)
    rows = max(1, len(with_trace))

    def body(fig: Figure) -> None:
        axes = fig.subplots(rows, 1, squeeze=False, sharex=False)[:, 0]
        fig.subplots_adjust(left=0.08, right=0.98, bottom=0.5 / (1.0 + 1.4 * rows),
                            top=1.0 - 0.45 / (1.0 + 1.4 * rows), hspace=0.6)
        if not with_trace:
            reasons = sorted({_reason(t, "exo") for t in without}) or ["no trial"]
            axes[0].set_title("Exoskeleton torque")
            _note(axes[0], "not computed: " + "; ".join(reasons))
            return
        for ax, (trial, exo) in zip(axes, with_trace, strict=True):
            t = _floats(exo.get("torque_t_s"))
            for key, colour, side in (("torque_left_nm", "#1f77b4", "left"),
                                      ("torque_right_nm", "#d62728", "right")):
                tau = _floats(exo.get(key))
                n = min(t.size, tau.size)
                if n:
                    stats = _section(exo, side)
                    rms = _num(stats.get("rms_nm")) if stats else None
                    extra = f" (RMS {rms:.2f} N·m)" if rms is not None else ""
                    ax.plot(t[:n], tau[:n], color=colour, label=f"{side}{extra}")
            ax.axhline(0.0, color="black", linewidth=0.5)
            ax.set_title(f"TOI {trial.get('toi')} {trial.get('case', '')} {_label(trial)} "
                         f"({trial.get('exo_mode', '')})", loc="left")
            ax.set_ylabel("τ (N·m)")
            ax.legend(loc="upper right", frameon=False, ncol=2)
        axes[-1].set_xlabel("time (s)")
        if without:
            names = ", ".join(f"TOI {t.get('toi')} {_label(t)}" for t in without)
            fig.text(0.01, 0.005, _wrap(f"no torque trace: {names}", 160), fontsize=6,
                     color=_MISSING_COLOUR, va="bottom")
        _suptitle(fig, metrics, "Exoskeleton torque")

    return _draw(Path(out_dir) / filename, 9.0, 1.0 + 1.4 * rows, body)


# --------------------------------------------------------------------------- weld summary

_WELD_METRICS = (
    ("accuracy", "Accuracy (A_t / A_wp)", 1.0, ""),
    ("precision", "Precision (A_o / A_w)", 1.0, ""),
    ("completion_pct", "Completion rate", 1.0, " %"),
)


def plot_weld_summary(metrics: Mapping[str, Any], out_dir: Path | str,
                      filename: str = FIGURE_FILES["weld_summary"]) -> Path:
    """Welding accuracy, precision and completion rate, one bar per welding trial by TOI.

    Only welding trials (``task == "welding"`` or a ``weld`` section) are shown; a trial
    without a score is a hatched empty slot labelled ``n/c``. Returns the written path.
    """
    trials = [t for t in _ordered(metrics) if t.get("task") == "welding" or _section(t, "weld")]

    def body(fig: Figure) -> None:
        axes = fig.subplots(1, 3)
        fig.subplots_adjust(left=0.06, right=0.98, bottom=0.17, top=0.84, wspace=0.3)
        labels = [f"T{t.get('toi')}\n{_label(t)}" for t in trials]
        x = np.arange(len(trials))
        for ax, (key, title, scale, unit) in zip(axes, _WELD_METRICS, strict=True):
            ax.set_title(title)
            if not trials:
                _note(ax, "no welding trial")
                continue
            values, colours = [], []
            for t in trials:
                weld = _section(t, "weld")
                v = _num(weld.get(key)) if weld else None
                values.append(v)
                toi = t.get("toi")
                colours.append(_COLOURS[(toi - 1) % len(_COLOURS)] if isinstance(toi, int)
                               else "black")
            heights = [v * scale if v is not None else 0.0 for v in values]
            ax.bar(x, heights, color=colours, edgecolor="black", linewidth=0.5)
            for i, v in enumerate(values):
                if v is None:
                    ax.text(x[i], 0.02, "n/c", ha="center", va="bottom", fontsize=6,
                            color=_MISSING_COLOUR, transform=ax.get_xaxis_transform())
                else:
                    ax.text(x[i], heights[i], f"{v * scale:.3g}{unit}", ha="center",
                            va="bottom", fontsize=6)
            ax.set_xticks(x, labels, fontsize=6)
            top = max([h for h in heights if h > 0], default=1.0)
            ax.set_ylim(0.0, top * 1.18)
        _suptitle(fig, metrics, "Welding performance")

    return _draw(Path(out_dir) / filename, 11.0, 3.4, body)


# --------------------------------------------------------------------------- all


def _figure_jobs(metrics: Mapping[str, Any]) -> list[tuple[str, Callable[..., Path], tuple]]:
    """The session's figures as ``(name, function, extra args)``, heaviest first."""
    trials = _trials(metrics)
    jobs: list[tuple[str, Callable[..., Path], tuple]] = [
        ("sway_cop", plot_sway_ellipses, ("cop",)),
        ("sway_acc", plot_sway_ellipses, ("acc",)),
        ("ip_curves", plot_ip_curves, ()),
        ("cop_psd", plot_cop_psd, ()),
        ("heart_rate", plot_heart_rate, ()),
    ]
    if any(_section(t, "exo") or str(t.get("exo_mode", "off")).lower() not in ("off", "none", "")
           for t in trials):
        jobs.insert(1, ("exo_torque", plot_exo_torque, ()))
    if any(t.get("task") == "welding" or _section(t, "weld") for t in trials):
        jobs.append(("weld_summary", plot_weld_summary, ()))
    return jobs


def _run_jobs(metrics: Mapping[str, Any], out: Path,
              jobs: list[tuple[str, Callable[..., Path], tuple]]) -> dict[str, Path]:
    return {name: fn(metrics, out, *args) for name, fn, args in jobs}


def write_session_figures(metrics: Mapping[str, Any], out_dir: Path | str, *,
                          processes: int | None = None) -> dict[str, Path]:
    """Write every session figure into ``out_dir``; returns ``{name: path}`` (see FIGURE_FILES).

    The weld summary is drawn only when the session has a welding trial, the exo torque only
    when a trial has an ``exo`` section or an exo mode other than ``off``/``none``.

    ``processes`` (default: 2 where ``fork`` exists, the machine has 2+ CPUs and this process
    runs no other thread; else 1): the figures are split between forked children, which
    inherit the imported matplotlib and the metrics, so the drawing (CPU-bound, under the
    GIL) runs on several cores. The output is byte-identical either way.
    """
    out = Path(out_dir)
    jobs = _figure_jobs(metrics)
    n = processes if processes is not None else (
        2 if (os.cpu_count() or 1) >= 2 and "fork" in mp.get_all_start_methods() else 1)
    # forking a process with other threads running can deadlock the child: draw in-process
    if n <= 1 or len(jobs) < 2 or mp.current_process().daemon or threading.active_count() > 1:
        return _run_jobs(metrics, out, jobs)
    shares = [jobs[i::n] for i in range(n)]
    ctx = mp.get_context("fork")
    with ctx.Pool(n) as pool:
        parts = pool.starmap(_run_jobs, [(metrics, out, share) for share in shares])
    merged = {k: v for part in parts for k, v in part.items()}
    return {name: merged[name] for name, _, _ in jobs}
