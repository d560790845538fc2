"""``exolab analyze``, ``exolab model`` and ``exolab fit``: IP curves, sway ellipses, model fits.

- ``analyze ip``: IP curve ``zIP/zCOM`` of a force-plate text table (band-pass or CPSD method).
- ``analyze sway``: prediction ellipse of two columns (e.g. COP M-L and A-P).
- ``model ip``: closed-form IP curve of a preset body model or of a JSON model spec.
- ``fit ip``: grid search of LQR parameters against a target IP curve (JSON).

Every input problem becomes an :class:`~runtime.commands.InputError` whose one-line message
names the file, column and line or the parameter (see :mod:`runtime.commands`).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np

from biomech.chain import STANDARD_GRAVITY, chain_from_arrays
from biomech.fit import SHIOZAWA_DEFAULT_GRID, FitResult, fit_paper, fit_shiozawa
from biomech.ipcurve import (
    PAPER_BAND_WIDTH_HZ,
    PAPER_FMAX_HZ,
    PAPER_FMIN_HZ,
    IPCurve,
    band_centres,
)
from biomech.ipmodel import ModelSpec, model_ip_curve
from biomech.lqr import (
    R_EIGENVALUE_FLOOR,
    ControllerError,
    check_R,
    is_positive_definite,
    paper_R,
    shiozawa_R,
)
from biomech.presets import (
    PRESET_NAMES,
    TABLE6_STANCE,
    BodyModel,
    ControllerParams,
    body_model,
    default_exo_law,
    upright_com_height,
)
from replay.analysis.ip import (
    PAPER_SETTINGS,
    BandpassSettings,
    CpsdSettings,
    SignalError,
    Trial,
    ip_curve_bandpass,
    ip_curve_cpsd,
    with_overrides,
)
from replay.analysis.sway import EllipseMethod, prediction_ellipse
from replay.textio import Table, TableError, read_table

from . import (
    FLOAT_LIST,
    POSITIVE,
    InputError,
    aligned_table,
    echo_json,
    format_number,
    json_ready,
)

INPUT_FILE = click.Path(exists=True, dir_okay=False, path_type=Path)
OUTPUT_FILE = click.Path(dir_okay=False, writable=True, path_type=Path)
DEFAULT_TIME_COLUMN = "time (s)"
JSON_HELP = "Print machine-readable JSON instead of a table."


@click.group()
def analyze() -> None:
    """Analyse recorded data (IP curves, sway ellipses)."""


@click.group()
def model() -> None:
    """Closed-form curves of LQR-controlled pendulum body models."""


@click.group()
def fit() -> None:
    """Fit model parameters to measured curves."""


ANALYSIS_GROUPS: tuple[click.Group, ...] = (analyze, model, fit)
"""The groups this module registers on the ``exolab`` CLI."""


# =========================================================================== shared helpers
def load_table(path: Path, columns: Sequence[str], optional: Sequence[str] = ()) -> Table:
    """Read ``columns`` of a text table; :class:`TableError` becomes an input error."""
    try:
        return read_table(path, columns, optional=optional)
    except TableError as exc:
        raise InputError(str(exc)) from exc


def load_json(path: Path) -> Any:
    """Parse a JSON file; syntax and read errors name the file and the position."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the file: {exc}") from exc
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(
            f"{path}: malformed JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}"
        ) from exc


@dataclass(frozen=True)
class Bands:
    """Band-centre options as given (None = the paper's value)."""

    fmin: float | None
    fmax: float | None
    width: float | None

    @property
    def given(self) -> bool:
        return any(v is not None for v in (self.fmin, self.fmax, self.width))

    def resolved(self) -> tuple[float, float, float]:
        return (
            PAPER_FMIN_HZ if self.fmin is None else self.fmin,
            PAPER_FMAX_HZ if self.fmax is None else self.fmax,
            PAPER_BAND_WIDTH_HZ if self.width is None else self.width,
        )

    def centres(self) -> np.ndarray:
        try:
            return band_centres(*self.resolved())
        except ValueError as exc:
            raise InputError(f"--fmin/--fmax/--band-width: {exc}") from exc


def band_options(func: Any) -> Any:
    """Decorator adding ``--fmin``, ``--fmax`` and ``--band-width``."""
    for option in reversed((
        click.option("--fmin", type=POSITIVE, metavar="F",
                     help=f"Lowest band centre [Hz] (default {PAPER_FMIN_HZ})."),
        click.option("--fmax", type=POSITIVE, metavar="F",
                     help=f"Highest band centre [Hz] (default {PAPER_FMAX_HZ})."),
        click.option("--band-width", type=POSITIVE, metavar="W",
                     help=f"Band width and spacing [Hz] (default {PAPER_BAND_WIDTH_HZ})."),
    )):
        func = option(func)
    return func


def echo_curve_report(title: str, curve: IPCurve) -> None:
    """Human-readable IP curve: one row per band, then the CF and HFA lines."""
    rows = [
        (f"{f:.2f}", format_number(float(r)))
        for f, r in zip(curve.frequency_hz, curve.ip_ratio, strict=True)
    ]
    click.echo(title)
    click.echo(aligned_table(("f (Hz)", "zIP/zCOM"), rows))
    cf = curve.crossover()
    if cf.frequency_hz is None:
        click.echo(f"crossover frequency: none ({cf.reason})")
    else:
        click.echo(f"crossover frequency: {cf.frequency_hz:.3f} Hz")
    hfa = curve.hfa()
    if hfa.slope is None:
        click.echo(f"HFA slope: none ({hfa.reason})")
    else:
        click.echo(
            f"HFA slope: {hfa.slope:.4f} 1/Hz over {hfa.f_hfa_hz:g} Hz and up "
            f"(asymptote {format_number(hfa.asymptote)})"
        )


def curve_json(curve: IPCurve) -> dict[str, Any]:
    """``IPCurve.to_dict()`` with band centres rounded (no ``1.7000000000000002``)."""
    out = curve.to_dict()
    out["frequency_hz"] = [round(f, 10) for f in out["frequency_hz"]]
    return out


def reject_options(given: Mapping[str, object], condition: str) -> None:
    """Usage error when any of the named options was given (not None/False)."""
    used = [name for name, value in given.items() if value is not None and value is not False]
    if used:
        raise click.UsageError(f"{', '.join(used)}: only {condition}")


# =========================================================================== analyze ip
IP_SIGNAL_OPTIONS = {"cop": "--cop", "fx": "--fx", "fz": "--fz"}


@analyze.command("ip")
@click.argument("file", type=INPUT_FILE)
@click.option("--cop", "cop_column", required=True, metavar="COL",
              help="Column of the A-P centre of pressure [m].")
@click.option("--fx", "fx_column", required=True, metavar="COL",
              help="Column of the A-P (shear) force [N].")
@click.option("--fz", "fz_column", required=True, metavar="COL",
              help="Column of the vertical force [N].")
@click.option("--com-height", type=POSITIVE, required=True, metavar="M",
              help="COM height zCOM normalising zIP [m] (0.56 x body height).")
@click.option("--fs", type=POSITIVE, metavar="HZ",
              help="Sampling rate [Hz]; else the median step of the time column.")
@click.option("--time", "time_column", metavar="COL",
              help=f"Time column [s] for the sampling rate (default {DEFAULT_TIME_COLUMN!r}).")
@click.option("--method", type=click.Choice(["bpf", "cpsd"]), default="bpf", show_default=True,
              help="Band-pass filters (the paper) or Welch cross-spectra.")
@click.option("--window", type=click.Choice(["hann", "rect"]),
              help=f"Record window (bpf; default {PAPER_SETTINGS.window}).")
@click.option("--detrend", type=click.Choice(["none", "mean", "linear"]),
              help=f"Detrending (bpf; default {PAPER_SETTINGS.detrend}).")
@band_options
@click.option("--trim", type=click.FloatRange(0.0, 0.5, max_open=True), metavar="FRACTION",
              help="Fraction dropped at each end after filtering (bpf; default 0).")
@click.option("--zero-pad", type=click.FloatRange(min=0.0), metavar="FRACTION",
              help=f"Zero padding per side, fraction of the record (bpf; default "
                   f"{PAPER_SETTINGS.zero_pad}).")
@click.option("--slope", type=click.Choice(["ols", "tls"]), default="ols", show_default=True,
              help="Slope of COP on the force angle.")
@click.option("--negate-fx", is_flag=True, help="Use q = -Fx/Fz instead of Fx/Fz.")
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def analyze_ip(
    file: Path,
    cop_column: str,
    fx_column: str,
    fz_column: str,
    com_height: float,
    fs: float | None,
    time_column: str | None,
    method: str,
    window: str | None,
    detrend: str | None,
    fmin: float | None,
    fmax: float | None,
    band_width: float | None,
    trim: float | None,
    zero_pad: float | None,
    slope: str,
    negate_fx: bool,
    as_json: bool,
) -> None:
    """IP curve zIP/zCOM of one force-plate record FILE (a delimited text table)."""
    if method == "cpsd":
        reject_options({"--window": window, "--detrend": detrend, "--trim": trim,
                        "--zero-pad": zero_pad}, "with --method bpf")
    columns = {"cop": cop_column, "fx": fx_column, "fz": fz_column}
    required_time, optional_time = time_columns(fs, time_column)
    table = load_table(file, [*columns.values(), *required_time], optional=optional_time)
    rate = fs if fs is not None else sampling_rate(table, time_column or DEFAULT_TIME_COLUMN)
    trial = Trial(cop=table[cop_column], fx=table[fx_column], fz=table[fz_column], fs=rate)
    settings = with_overrides(
        PAPER_SETTINGS, window=window, detrend=detrend, fmin=fmin, fmax=fmax,
        band_width=band_width, trim=trim, zero_pad=zero_pad, slope=slope, negate_fx=negate_fx,
    )
    checked_band_settings(settings)
    try:
        curve = measured_curve(trial, com_height, settings, method)
    except SignalError as exc:
        raise signal_input_error(exc, table, columns) from exc
    if as_json:
        echo_json({**curve_json(curve), "method": method, "fs_hz": rate,
                   "n_samples": table.n_rows, "slope": slope})
        return
    title = (f"IP curve of {file} ({method}, {slope}; {table.n_rows} samples at {rate:g} Hz; "
             f"zCOM {com_height:g} m)")
    echo_curve_report(title, curve)


def time_columns(fs: float | None, time_column: str | None) -> tuple[list[str], list[str]]:
    """(required, optional) time columns: none with --fs, --time's, else the default's."""
    if fs is not None:
        return [], []
    if time_column is not None:
        return [time_column], []
    return [], [DEFAULT_TIME_COLUMN]


def sampling_rate(table: Table, time_name: str) -> float:
    """``1 / median(diff(time))`` of the time column, or an input error saying what to pass."""
    if time_name not in table:
        raise InputError(
            f"{table.source}: no sampling rate: pass --fs HZ or --time COL (no column "
            f"{time_name!r}; available columns: {', '.join(repr(h) for h in table.header)})"
        )
    time = table[time_name]
    step = float(np.median(np.diff(time))) if time.size >= 2 else math.nan
    if not step > 0:
        raise InputError(
            f"{table.source}: column {time_name!r}: cannot infer the sampling rate (median time "
            f"step {step:g} s is not positive); pass --fs HZ"
        )
    return 1.0 / step


def checked_band_settings(settings: BandpassSettings) -> None:
    """Validate the band layout up front so its error names the options."""
    try:
        settings.validate()
        settings.centres()
    except ValueError as exc:
        raise InputError(f"--fmin/--fmax/--band-width: {exc}") from exc


def measured_curve(trial: Trial, com_height: float, settings: BandpassSettings, method: str
                   ) -> IPCurve:
    """IP curve of one trial by the chosen method."""
    if method == "cpsd":
        cpsd = CpsdSettings(fmin=settings.fmin, fmax=settings.fmax,
                            band_width=settings.band_width, slope=settings.slope,
                            negate_fx=settings.negate_fx)
        return ip_curve_cpsd(trial, com_height, cpsd)
    return ip_curve_bandpass(trial, com_height, settings)


def signal_input_error(exc: SignalError, table: Table, columns: Mapping[str, str]) -> InputError:
    """Map a :class:`SignalError` back to the user's column and file line."""
    message = re.sub(r" at sample \d+", "", str(exc))
    where = []
    column = columns.get(exc.signal_name or "")
    if column is not None:
        where.append(f"column {column!r}")
    if exc.index is not None and 0 <= exc.index < table.n_rows:
        where.append(f"line {table.line_of(exc.index)}")
    prefix = f"{table.source}: " + (", ".join(where) + ": " if where else "")
    return InputError(prefix + message)


# =========================================================================== analyze sway
SQUARE_CM_PER_UNIT = {"m": 1.0e4, "cm": 1.0, "mm": 1.0e-2}


@analyze.command("sway")
@click.argument("file", type=INPUT_FILE)
@click.option("--x", "x_column", required=True, metavar="COL", help="Column of x (e.g. M-L COP).")
@click.option("--y", "y_column", required=True, metavar="COL", help="Column of y (e.g. A-P COP).")
@click.option("--method", type=click.Choice(["chi2", "f"]), default="chi2", show_default=True,
              help="Large-sample chi-square or finite-sample F prediction ellipse.")
@click.option("--units", type=click.Choice(list(SQUARE_CM_PER_UNIT)), default="m",
              show_default=True, help="Length unit of the two columns.")
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def analyze_sway(file: Path, x_column: str, y_column: str, method: str, units: str,
                 as_json: bool) -> None:
    """95 % prediction ellipse of two columns of FILE (a delimited text table)."""
    table = load_table(file, [x_column, y_column])
    ellipse_method: EllipseMethod = "f" if method == "f" else "chi2"
    try:
        ellipse = prediction_ellipse(table[x_column], table[y_column], method=ellipse_method)
    except ValueError as exc:
        raise InputError(f"{file}: columns {x_column!r}, {y_column!r}: {exc}") from exc
    summary = {
        "area": ellipse.area,
        "area_cm2": ellipse.area * SQUARE_CM_PER_UNIT[units],
        "units": units,
        "semi_major": ellipse.semi_major,
        "semi_minor": ellipse.semi_minor,
        "angle_rad": ellipse.angle_rad,
        "angle_deg": math.degrees(ellipse.angle_rad),
        "center_x": ellipse.center_x,
        "center_y": ellipse.center_y,
        "coverage": ellipse.coverage,
        "n": ellipse.n,
        "method": ellipse.method,
    }
    if as_json:
        echo_json(summary)
        return
    click.echo(f"sway ellipse of {file} ({x_column!r} vs {y_column!r}; "
               f"{ellipse.coverage:.0%} prediction, {method}; n = {ellipse.n})")
    area = f"{ellipse.area:.6g} {units}^2"
    if units != "cm":
        area += f" ({summary['area_cm2']:.6g} cm^2)"
    click.echo(aligned_table(("quantity", "value"), [
        ("area", area),
        ("semi-major", f"{ellipse.semi_major:.6g} {units}"),
        ("semi-minor", f"{ellipse.semi_minor:.6g} {units}"),
        ("angle", f"{summary['angle_deg']:.2f} deg ({ellipse.angle_rad:.4f} rad)"),
    ], label_column=True))


# =========================================================================== model ip
PRESET_CONTROLLER_DEFAULTS: dict[str, ControllerParams] = {
    "stance-tip": TABLE6_STANCE[1],
    "kneel-dip": ControllerParams(1e6, (0.5, 2.0), (1.0, 1.0)),
    "ankle-hip-dip": ControllerParams(1e6, (0.2, 5.0), (1.6, 1.0)),
}
"""Default alpha, beta and sigma per preset (Table 6 TOI 1; the reference DIP models)."""


def preset_body(name: str, mass: float | None, height: float | None,
                gravity: float | None = None) -> BodyModel:
    """A preset body, or an input error listing the preset names."""
    if name not in PRESET_NAMES:
        raise InputError(f"--preset: unknown preset {name!r}; choose one of "
                         f"{', '.join(PRESET_NAMES)}")
    return body_model(name, mass_kg=mass, height_m=height, gravity=gravity)


def check_joint_count(option: str, values: Sequence[float], body: BodyModel) -> None:
    """Input error unless ``values`` has one entry per joint of ``body``."""
    if len(values) != body.n:
        joints = ", ".join(body.chain.joint_names)
        raise InputError(f"{option}: expected {body.n} values (one per joint: {joints}), "
                         f"got {len(values)}")


def checked_R(R: np.ndarray, n: int, where: str) -> np.ndarray:
    """``R`` validated by the LQR rules; the error names ``where`` it came from."""
    try:
        return check_R(R, n)
    except ControllerError as exc:
        raise InputError(f"{where}: {exc}") from exc


@dataclass(frozen=True)
class PresetOptions:
    """``model ip`` options that build a preset model."""

    preset: str
    mass: float | None
    height: float | None
    gravity: float | None
    alpha: float | None
    beta: tuple[float, ...] | None
    sigma: tuple[float, ...] | None
    exo: bool | None
    virtual: bool
    com_height: float | None


def preset_controller(opts: PresetOptions) -> ControllerParams:
    """alpha, beta and sigma: the options, else the preset's defaults."""
    defaults = PRESET_CONTROLLER_DEFAULTS[opts.preset]
    return ControllerParams(
        alpha=defaults.alpha if opts.alpha is None else opts.alpha,
        beta=opts.beta or defaults.beta,
        sigma=opts.sigma or defaults.sigma,
    )


def preset_model(opts: PresetOptions) -> tuple[ModelSpec, ControllerParams]:
    """ModelSpec of a preset and the controller parameters it uses."""
    body = preset_body(opts.preset, opts.mass, opts.height, opts.gravity)
    params = preset_controller(opts)
    check_joint_count("--beta", params.beta, body)
    check_joint_count("--sigma", params.sigma, body)
    R = checked_R(paper_R(params.alpha, params.beta), body.n,
                  "--alpha/--beta (R = alpha diag(beta))")
    if opts.exo and body.knee_index is None:
        raise InputError(f"--exo: preset {opts.preset!r} has no knee joint for the exoskeleton")
    exo = default_exo_law(body, on=True) if opts.exo else None
    spec = ModelSpec(body, R=R, noise=np.asarray(params.sigma), exo=exo,
                     com_height=normalising_height(opts))
    return spec, params


def normalising_height(opts: PresetOptions) -> float | None:
    """``--com-height``, the 'virtual' upright height (kneel-dip) or None (the body's)."""
    if opts.virtual and opts.com_height is not None:
        raise click.UsageError("give --virtual or --com-height, not both")
    if opts.virtual:
        if opts.preset != "kneel-dip":
            raise click.UsageError("--virtual applies to --preset kneel-dip only")
        return upright_com_height(opts.height)
    return opts.com_height


def preset_summary(spec: ModelSpec, opts: PresetOptions, params: ControllerParams
                   ) -> dict[str, Any]:
    """The preset model's parameters for the JSON output."""
    return {
        "preset": opts.preset,
        "joints": list(spec.body.chain.joint_names),
        "gravity": spec.body.chain.gravity,
        "alpha": params.alpha,
        "beta": list(params.beta),
        "sigma": list(params.sigma),
        "exo": spec.exo.mode if spec.exo is not None else "off",
    }


class SpecReader:
    """Typed access to a JSON model spec; every error names the file and the key."""

    KEYS = ("name", "links", "joint_names", "gravity", "R", "alpha", "beta", "Q", "noise",
            "com_height", "frequency_hz")
    LINK_KEYS = ("name", "mass", "length", "com", "inertia")

    def __init__(self, path: Path) -> None:
        self.path = path
        data = load_json(path)
        if not isinstance(data, dict):
            raise self.error("top level", "must be a JSON object")
        unknown = sorted(set(data) - set(self.KEYS))
        if unknown:
            raise self.error(unknown[0], f"unknown key; known keys: {', '.join(self.KEYS)}")
        self.data = data

    def error(self, where: str, problem: str) -> InputError:
        return InputError(f"{self.path}: {where}: {problem}")

    def number(self, value: Any, where: str, *, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(where, f"must be a number, got {json.dumps(value)}")
        if not math.isfinite(value) or (positive and value <= 0):
            raise self.error(where, f"must be a {'positive' if positive else 'finite'} number, "
                                    f"got {value}")
        return float(value)

    def numbers(self, value: Any, where: str, length: int | None = None) -> list[float]:
        if not isinstance(value, list) or not value:
            raise self.error(where, "must be a non-empty list of numbers")
        if length is not None and len(value) != length:
            raise self.error(where, f"must have {length} entries (one per joint), "
                                    f"got {len(value)}")
        return [self.number(v, f"{where}[{i}]") for i, v in enumerate(value)]

    def matrix(self, value: Any, where: str, size: int) -> np.ndarray:
        if not isinstance(value, list) or len(value) != size:
            raise self.error(where, f"must be a {size}x{size} list of rows")
        rows = [self.numbers(row, f"{where}[{i}]", size) for i, row in enumerate(value)]
        return np.array(rows)

    def body(self) -> BodyModel:
        links = self.data.get("links")
        if not isinstance(links, list) or not links:
            raise self.error("links", "must be a non-empty list of link objects")
        fields = {key: [] for key in self.LINK_KEYS}
        for i, link in enumerate(links):
            if not isinstance(link, dict):
                raise self.error(f"links[{i}]", "must be an object with "
                                 f"{', '.join(self.LINK_KEYS)}")
            for key in self.LINK_KEYS[1:]:
                if key not in link:
                    raise self.error(f"links[{i}]", f"missing {key!r}")
                fields[key].append(self.number(link[key], f"links[{i}].{key}"))
            fields["name"].append(str(link.get("name", f"link{i + 1}")))
        gravity = self.number(self.data.get("gravity", STANDARD_GRAVITY), "gravity", positive=True)
        joint_names = self.data.get("joint_names")
        if joint_names is not None and (
            not isinstance(joint_names, list)
            or not all(isinstance(name, str) for name in joint_names)
        ):
            raise self.error("joint_names", "must be a list of strings (one per link)")
        try:
            chain = chain_from_arrays(fields["mass"], fields["length"], fields["com"],
                                      fields["inertia"], names=fields["name"],
                                      joint_names=joint_names, gravity=gravity)
        except ValueError as exc:
            raise self.error("links", str(exc)) from exc
        com_height = self.data.get("com_height")
        height = (chain.com_height_upright() if com_height is None
                  else self.number(com_height, "com_height", positive=True))
        return BodyModel(str(self.data.get("name", "spec")), chain, height, None, None)

    def weight_R(self, n: int) -> np.ndarray:
        if "R" in self.data:
            if "beta" in self.data or "alpha" in self.data:
                raise self.error("R", "give either 'R' or 'alpha' + 'beta', not both")
            return checked_R(self.matrix(self.data["R"], "R", n), n, f"{self.path}: R")
        if "beta" not in self.data:
            raise self.error("R", "missing: give 'R' (a matrix) or 'beta' (with 'alpha')")
        alpha = self.number(self.data.get("alpha", 1e6), "alpha")
        beta = self.numbers(self.data["beta"], "beta", n)
        return checked_R(paper_R(alpha, beta), n, f"{self.path}: alpha/beta")

    def noise(self, n: int) -> np.ndarray:
        value = self.data.get("noise")
        if value is None:
            raise self.error("noise", "missing: give joint sigmas [..] or a covariance [[..]]")
        if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
            return self.matrix(value, "noise", n)
        return np.array(self.numbers(value, "noise", n))

    def state_weight(self, n: int) -> np.ndarray | None:
        value = self.data.get("Q")
        return None if value is None else self.matrix(value, "Q", 2 * n)

    def frequencies(self) -> np.ndarray | None:
        value = self.data.get("frequency_hz")
        if value is None:
            return None
        f = np.array(self.numbers(value, "frequency_hz"))
        if np.any(f <= 0):
            raise self.error("frequency_hz", "frequencies must be positive")
        return f

    def model(self, com_height: float | None) -> ModelSpec:
        body = self.body()
        return ModelSpec(body, R=self.weight_R(body.n), noise=self.noise(body.n),
                         Q=self.state_weight(body.n), com_height=com_height)


@model.command("ip")
@click.option("--preset", metavar="NAME", help=f"Body model: {', '.join(PRESET_NAMES)}.")
@click.option("--spec", "spec_file", type=INPUT_FILE, metavar="FILE.json",
              help="Whole model as JSON (links, gravity, R or alpha+beta, Q, noise, "
                   "com_height, frequency_hz).")
@click.option("--mass", type=POSITIVE, metavar="KG", help="Body mass (scales the preset).")
@click.option("--height", type=POSITIVE, metavar="M", help="Body height (scales the preset).")
@click.option("--gravity", type=POSITIVE, metavar="G", help="Gravity [m/s^2].")
@click.option("--alpha", type=float, metavar="A", help="R = alpha diag(beta) (default 1e6).")
@click.option("--beta", type=FLOAT_LIST, help="Per-joint beta, comma-separated.")
@click.option("--sigma", type=FLOAT_LIST, help="Per-joint noise sigma, comma-separated.")
@click.option("--exo/--no-exo", default=None, help="Add the preset's exoskeleton law.")
@click.option("--com-height", type=POSITIVE, metavar="M", help="Normalising COM height [m].")
@click.option("--virtual", is_flag=True,
              help="kneel-dip: normalise by the upright stance COM height.")
@click.option("--slope", type=click.Choice(["ols", "tls"]), default="ols", show_default=True)
@band_options
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def model_ip(
    preset: str | None,
    spec_file: Path | None,
    mass: float | None,
    height: float | None,
    gravity: float | None,
    alpha: float | None,
    beta: tuple[float, ...] | None,
    sigma: tuple[float, ...] | None,
    exo: bool | None,
    com_height: float | None,
    virtual: bool,
    slope: str,
    fmin: float | None,
    fmax: float | None,
    band_width: float | None,
    as_json: bool,
) -> None:
    """Closed-form IP curve of a preset body (--preset) or a JSON model (--spec)."""
    if (preset is None) == (spec_file is None):
        raise click.UsageError("give exactly one of --preset NAME and --spec FILE.json")
    bands = Bands(fmin, fmax, band_width)
    if spec_file is not None:
        reject_options({"--mass": mass, "--height": height, "--gravity": gravity,
                        "--alpha": alpha, "--beta": beta, "--sigma": sigma, "--exo": exo,
                        "--virtual": virtual}, "with --preset (--spec holds the whole model)")
        reader = SpecReader(spec_file)
        spec = reader.model(com_height)
        spec_frequencies = reader.frequencies()
        summary: dict[str, Any] = {"spec": str(spec_file),
                                   "joints": list(spec.body.chain.joint_names)}
        name = str(spec_file)
    else:
        assert preset is not None
        opts = PresetOptions(preset, mass, height, gravity, alpha, beta, sigma, exo, virtual,
                             com_height)
        spec, params = preset_model(opts)
        spec_frequencies = None
        summary = preset_summary(spec, opts, params)
        name = preset
    use_spec_f = spec_frequencies is not None and not bands.given
    frequencies = spec_frequencies if use_spec_f else bands.centres()
    try:
        curve = model_ip_curve(spec, frequencies, slope=slope)  # type: ignore[arg-type]
    except ControllerError as exc:
        raise InputError(f"model {name}: {exc}") from exc
    if as_json:
        echo_json({**curve_json(curve), "slope": slope, "model": summary})
        return
    joints = ", ".join(spec.body.chain.joint_names)
    exo_mode = spec.exo.mode if spec.exo is not None else "off"
    echo_curve_report(f"IP curve of model {name} ({joints}; exo {exo_mode}; {slope}; "
                      f"zCOM {spec.normalising_height:.4g} m)", curve)


# =========================================================================== fit ip
PAPER_DEFAULT_ALPHA = (1e4, 1e6, 1e8, 1e10)
PAPER_DEFAULT_BETA = (0.1, 0.2, 0.3, 0.5, 1.0, 3.0, 10.0, 33.3)
PAPER_DEFAULT_SIGMA = (0.3, 0.7, 1.0)
SHIOZAWA_DEFAULT_ALPHA = 1e6
GRID_KEYS = {"paper": ("alpha", "beta", "sigma"),
             "shiozawa": ("alpha", "beta", "sigma_r", "omega")}
GRID_OUT_SUFFIXES = (".npy", ".csv", ".json")


def paper_default_grid(n: int) -> dict[str, list]:
    """The modest default paper grid: 4 alphas, 8 betas per joint, 3 sigmas (last fixed 1)."""
    return {
        "alpha": list(PAPER_DEFAULT_ALPHA),
        "beta": [list(PAPER_DEFAULT_BETA) for _ in range(n)],
        "sigma": [list(PAPER_DEFAULT_SIGMA) for _ in range(n - 1)] + [[1.0]],
    }


def load_target(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``frequency_hz`` and ``ip_ratio`` (null -> NaN) of a target curve JSON file."""
    data = load_json(path)
    if not isinstance(data, dict) or not {"frequency_hz", "ip_ratio"} <= set(data):
        raise InputError(f"{path}: a target curve needs the keys 'frequency_hz' and 'ip_ratio'")
    f, r = data["frequency_hz"], data["ip_ratio"]
    if not isinstance(f, list) or not isinstance(r, list) or len(f) != len(r):
        raise InputError(f"{path}: 'frequency_hz' and 'ip_ratio' must be lists of equal length")
    freq = np.array([_json_number(v, path, f"frequency_hz[{i}]") for i, v in enumerate(f)])
    ratio = np.array([math.nan if v is None else _json_number(v, path, f"ip_ratio[{i}]")
                      for i, v in enumerate(r)])
    if freq.size and (np.any(freq <= 0) or np.any(~np.isfinite(freq))):
        raise InputError(f"{path}: 'frequency_hz' must hold positive numbers")
    if np.isfinite(ratio).sum() < 2:
        raise InputError(f"{path}: 'ip_ratio' needs at least two finite values")
    return freq, ratio


def _json_number(value: Any, path: Path, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{path}: {where}: must be a number, got {json.dumps(value)}")
    return float(value)


def _grid_axis(value: Any, where: str, *, nested: bool = False) -> list:
    """A grid axis: a number, a list of numbers or (``nested``) a list of per-joint lists."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        return [float(value)]
    if isinstance(value, list) and value:
        if nested and all(isinstance(v, list) for v in value):
            return [_grid_axis(v, f"{where}[{i}]") for i, v in enumerate(value)]
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            return [float(v) for v in value]
    raise InputError(f"{where}: must be a number or a non-empty list of numbers"
                     + (" (or one list per joint)" if nested else ""))


def load_grid(path: Path, space: str) -> dict[str, list]:
    """Grid axes from a JSON file, checked against the parameter space's names."""
    data = load_json(path)
    if not isinstance(data, dict):
        raise InputError(f"{path}: a grid file must be a JSON object of parameter lists")
    known = GRID_KEYS[space]
    for key in data:
        if key not in known:
            raise InputError(f"{path}: unknown grid parameter {key!r} for --param-space {space} "
                             f"(expected {', '.join(known)})")
    nested = {"beta", "sigma"} if space == "paper" else set()
    return {key: _grid_axis(value, f"{path}: {key}", nested=key in nested)
            for key, value in data.items()}


def per_joint_axes(axis: list, n: int, where: str) -> list[list[float]]:
    """Shared list -> one copy per joint; per-joint lists checked for their count."""
    if axis and isinstance(axis[0], list):
        if len(axis) != n:
            raise InputError(f"{where}: expected {n} per-joint lists, got {len(axis)}")
        return axis
    return [list(axis) for _ in range(n)]


@dataclass(frozen=True)
class GridOptions:
    """``fit ip`` options that override grid axes."""

    alpha: float | None
    beta: tuple[float, ...] | None
    sigma: tuple[float, ...] | None
    sigma_r: tuple[float, ...] | None
    omega: tuple[float, ...] | None


def paper_grid(n: int, from_file: Mapping[str, list], opts: GridOptions, source: str
               ) -> dict[str, list]:
    """Default paper grid, updated by the grid file (named ``source``), then the options."""
    grid = {**paper_default_grid(n), **from_file}
    if opts.alpha is not None:
        grid["alpha"] = [opts.alpha]
    if opts.beta is not None:
        grid["beta"] = list(opts.beta)
    if opts.sigma is not None:
        grid["sigma"] = list(opts.sigma)
    grid["beta"] = per_joint_axes(grid["beta"], n, f"{source}: beta")
    grid["sigma"] = per_joint_axes(grid["sigma"], n, f"{source}: sigma")
    return grid


def shiozawa_grid(from_file: Mapping[str, list], opts: GridOptions
                  ) -> tuple[float, dict[str, list]]:
    """Fixed alpha and the (beta, sigma_r, omega) axes: defaults, grid file, options."""
    grid = {key: list(v) for key, v in SHIOZAWA_DEFAULT_GRID.items()}
    grid.update({k: v for k, v in from_file.items() if k != "alpha"})
    alphas = from_file.get("alpha", [SHIOZAWA_DEFAULT_ALPHA])
    if len(alphas) != 1:
        raise InputError("grid alpha: the shiozawa parametrisation fixes alpha: give one value")
    alpha = opts.alpha if opts.alpha is not None else alphas[0]
    for key in ("beta", "sigma_r", "omega"):
        value = getattr(opts, key)
        if value is not None:
            grid[key] = list(value)
    return alpha, grid


def require_some_pd_shiozawa(alpha: float, grid: Mapping[str, list]) -> None:
    """Input error when no (beta, omega) of the grid gives a positive-definite R."""
    if any(b > 0 and is_positive_definite(shiozawa_R(alpha, b, w))
           for b in grid["beta"] for w in grid["omega"]):
        return
    raise InputError(
        "--alpha/--beta/--omega: R = alpha [[beta, omega], [omega, 1/beta]] is not positive "
        f"definite at any grid point (needs every eigenvalue > {R_EIGENVALUE_FLOOR:g}; "
        f"alpha {alpha:g}, beta {_short(grid['beta'])}, omega {_short(grid['omega'])})"
    )


def require_some_pd_paper(grid: Mapping[str, list]) -> None:
    """Input error when no (alpha, beta) of the grid gives a positive-definite diagonal R."""
    for alpha in grid["alpha"]:
        if all(any(alpha * b > R_EIGENVALUE_FLOOR for b in axis) for axis in grid["beta"]):
            return
    raise InputError(
        "--alpha/--beta: R = alpha diag(beta) is not positive definite at any grid point "
        f"(needs alpha beta_j > {R_EIGENVALUE_FLOOR:g} for every joint; "
        f"alpha {_short(grid['alpha'])}, beta {_short(grid['beta'])})"
    )


def _short(values: Sequence[Any], limit: int = 6) -> str:
    text = json.dumps(json_ready(list(values)[:limit]))
    return text[:-1] + ", ...]" if len(values) > limit else text


def run_fit(body: BodyModel, space: str, f: np.ndarray, target: np.ndarray,
            grid_from_file: Mapping[str, list], opts: GridOptions, refine: bool,
            grid_source: str = "grid") -> FitResult:
    """Assemble the grid for ``space``, check it can give a controller, and search it."""
    if space == "shiozawa" and body.n != 2:
        raise InputError(f"--param-space shiozawa needs a two-joint preset (kneel-dip or "
                         f"ankle-hip-dip); {body.name} has {body.n} joints")
    try:
        if space == "shiozawa":
            alpha, grid = shiozawa_grid(grid_from_file, opts)
            require_some_pd_shiozawa(alpha, grid)
            return fit_shiozawa(body, f, target, alpha=alpha, grid=grid, refine=refine)
        grid = paper_grid(body.n, grid_from_file, opts, grid_source)
        require_some_pd_paper(grid)
        return fit_paper(body, f, target, grid=grid, refine=refine)
    except ControllerError as exc:
        raise InputError(f"fit ({space}, preset {body.name}): {exc}") from exc
    except ValueError as exc:
        raise InputError(f"fit grid ({space}): {exc}") from exc


def check_grid_out(path: Path) -> None:
    """Fail before the search when the RMSE grid could not be written."""
    if path.suffix.lower() not in GRID_OUT_SUFFIXES:
        raise click.BadParameter("use a .npy, .csv or .json file name",
                                 param_hint="'--grid-out'")
    if not path.parent.is_dir():
        raise click.BadParameter(f"folder {str(path.parent)!r} does not exist",
                                 param_hint="'--grid-out'")


def write_rmse_grid(path: Path, result: FitResult) -> None:
    """Save the RMSE grid as .npy, .csv (rows = first axis, C order) or .json."""
    grid = result.rmse_grid
    names = list(result.axes)
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            np.save(path, grid)
        elif suffix == ".csv":
            header = (f"RMSE grid, axes ({', '.join(names)}), shape {list(grid.shape)}; rows = "
                      f"{names[0]}, columns = the other axes flattened in C order; nan = no "
                      "usable controller")
            np.savetxt(path, grid.reshape(grid.shape[0], -1), delimiter=",", header=header,
                       comments="# ")
        else:
            payload = {"axes": {k: v for k, v in result.axes.items()},
                       "shape": list(grid.shape), "rmse": grid}
            path.write_text(json.dumps(json_ready(payload), allow_nan=False) + "\n")
    except OSError as exc:
        raise InputError(f"--grid-out {path}: {exc.strerror or exc}") from exc


@fit.command("ip")
@click.option("--target", "target_file", type=INPUT_FILE, required=True, metavar="CURVE.json",
              help="Target curve JSON with 'frequency_hz' and 'ip_ratio' (null = missing).")
@click.option("--preset", required=True, metavar="NAME",
              help=f"Body model: {', '.join(PRESET_NAMES)}.")
@click.option("--param-space", type=click.Choice(["paper", "shiozawa"]), required=True,
              help="R = alpha diag(beta) with per-joint sigma, or Shiozawa's two-joint R.")
@click.option("--mass", type=POSITIVE, metavar="KG", help="Body mass (scales the preset).")
@click.option("--height", type=POSITIVE, metavar="M", help="Body height (scales the preset).")
@click.option("--alpha", type=float, metavar="A",
              help="paper: fix the alpha axis; shiozawa: the fixed alpha (default 1e6).")
@click.option("--grid", "grid_file", type=INPUT_FILE, metavar="FILE.json",
              help="Grid axes as JSON lists (paper: alpha, beta, sigma; shiozawa: beta, "
                   "sigma_r, omega, alpha).")
@click.option("--beta", type=FLOAT_LIST, help="beta axis (paper: shared by every joint).")
@click.option("--sigma", type=FLOAT_LIST, help="paper: sigma axis shared by every joint.")
@click.option("--sigma-r", type=FLOAT_LIST, help="shiozawa: ankle/hip noise ratio axis.")
@click.option("--omega", type=FLOAT_LIST, help="shiozawa: off-diagonal R axis.")
@click.option("--refine", is_flag=True, help="Nelder-Mead refinement from the grid optimum.")
@click.option("--grid-out", type=OUTPUT_FILE, metavar="FILE",
              help="Write the RMSE grid (.npy, .csv or .json).")
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def fit_ip(
    target_file: Path,
    preset: str,
    param_space: str,
    mass: float | None,
    height: float | None,
    alpha: float | None,
    grid_file: Path | None,
    beta: tuple[float, ...] | None,
    sigma: tuple[float, ...] | None,
    sigma_r: tuple[float, ...] | None,
    omega: tuple[float, ...] | None,
    refine: bool,
    grid_out: Path | None,
    as_json: bool,
) -> None:
    """Grid-search LQR parameters of a preset model against a target IP curve."""
    if param_space == "paper":
        reject_options({"--sigma-r": sigma_r, "--omega": omega},
                       "with --param-space shiozawa")
    else:
        reject_options({"--sigma": sigma}, "with --param-space paper")
    if grid_out is not None:
        check_grid_out(grid_out)
    freq, target = load_target(target_file)
    body = preset_body(preset, mass, height)
    from_file = load_grid(grid_file, param_space) if grid_file is not None else {}
    opts = GridOptions(alpha, beta, sigma, sigma_r, omega)
    result = run_fit(body, param_space, freq, target, from_file, opts, refine,
                     str(grid_file) if grid_file is not None else "grid")
    if grid_out is not None:
        write_rmse_grid(grid_out, result)
    model_ratio = result.curve.ip_ratio if result.curve is not None else np.full_like(freq, np.nan)
    if as_json:
        echo_json({
            "param_space": param_space, "preset": preset, "best": result.best,
            "rmse": result.rmse, "grid_shape": list(result.grid_shape),
            "axes": result.axes, "refined": result.refined,
            "frequency_hz": freq, "target_ip_ratio": target, "model_ip_ratio": model_ratio,
        })
        return
    shape = " x ".join(str(s) for s in result.grid_shape)
    click.echo(f"fit of {target_file} with {preset} ({param_space}); grid {shape} = "
               f"{result.rmse_grid.size} points{'; refined' if result.refined else ''}")
    best = ", ".join(f"{k} = {json.dumps(json_ready(v))}" for k, v in result.best.items())
    click.echo(f"best: {best}")
    click.echo(f"RMSE: {result.rmse:.6g}")
    rows = [(f"{fr:.2f}", format_number(float(t)), format_number(float(m)))
            for fr, t, m in zip(freq, target, model_ratio, strict=True)]
    click.echo(aligned_table(("f (Hz)", "target", "model"), rows))
    if grid_out is not None:
        click.echo(f"RMSE grid written to {grid_out}")
