"""Tests of the ``exolab`` CLI (runtime.cli) and the text-table reader (replay.textio)."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner, Result

from biomech.presets import upright_com_height
from replay.analysis.sway import prediction_ellipse
from replay.textio import TableError, read_table
from runtime.cli import cli

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DOSSANTOS = SHARED / "reference" / "data" / "dossantos2017"
needs_reference = pytest.mark.skipif(
    not DOSSANTOS.is_dir(), reason=f"reference data folder {DOSSANTOS} is absent"
)

REFERENCE_OPTIONS = [
    "--window", "rect", "--detrend", "mean", "--fmin", "1", "--fmax", "6",
    "--band-width", "0.5", "--trim", "0.06", "--zero-pad", "0", "--com-height", "0.98",
]
PLATE_COLUMNS = ("time (s)", "Fap (N)", "Fvert (N)", "CPap (m)")
PLATE_OPTIONS = ["--cop", "CPap (m)", "--fx", "Fap (N)", "--fz", "Fvert (N)"]

# Shiozawa's default lumped ankle-hip model (reference numbers of the closed form).
SHIOZAWA_SPEC = {
    "links": [
        {"name": "legs", "mass": 26.30, "length": 0.867, "com": 0.589, "inertia": 1.400},
        {"name": "HAT", "mass": 42.88, "length": 0.8, "com": 0.332, "inertia": 2.227},
    ],
    "gravity": 9.81,
    "R": [[0.2e6, 0.0], [0.0, 5e6]],
    "noise": [1.6, 1.0],
    "com_height": 0.967,
}
SHIOZAWA_RATIO_1_TO_6_HZ = [1.2146, 0.8429, 0.7004, 0.6279, 0.5873, 0.5627]


# ----------------------------------------------------------------------------- helpers
def run(args: Sequence[str]) -> Result:
    return CliRunner().invoke(cli, [str(a) for a in args])


def run_json(args: Sequence[str]) -> dict:
    result = run([*args, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def assert_input_error(result: Result, *words: str) -> None:
    """Exit status 2, one ``exolab: error:`` line on stderr naming ``words``, no traceback."""
    assert result.exit_code == 2, result.output
    message = result.stderr.strip()
    assert message.startswith("exolab: error: "), message
    assert "\n" not in message, message
    assert "Traceback" not in result.output
    for word in words:
        assert word in message, f"{word!r} not in {message!r}"


def plate_samples(n: int = 3000, fs: float = 100.0, seed: int = 0) -> dict[str, np.ndarray]:
    """A synthetic force-plate record whose COP follows the force angle through 0.9 m."""
    rng = np.random.default_rng(seed)
    fz = 700.0 + rng.normal(0.0, 5.0, n)
    fx = np.convolve(rng.normal(0.0, 3.0, n), np.ones(5) / 5, mode="same")
    cop = 0.9 * fx / fz + rng.normal(0.0, 1e-4, n)
    return {"time (s)": np.arange(n) / fs, "Fap (N)": fx, "Fvert (N)": fz, "CPap (m)": cop}


def write_table(
    path: Path,
    columns: Mapping[str, np.ndarray],
    *,
    delimiter: str = "\t",
    cells: Mapping[tuple[int, str], str] | None = None,
) -> Path:
    """Write a header + rows table; ``cells[(row, column)]`` replaces a cell's text."""
    names = list(columns)
    lines = [delimiter.join(names)]
    for row in range(len(next(iter(columns.values())))):
        fields = [f"{columns[name][row]:.9g}" for name in names]
        for (r, name), text in (cells or {}).items():
            if r == row:
                fields[names.index(name)] = text
        lines.append(delimiter.join(fields))
    path.write_text("\n".join(lines) + "\n")
    return path


def plate_file(
    tmp_path: Path, n: int = 3000, cells: Mapping[tuple[int, str], str] | None = None
) -> Path:
    """``plate.txt``: a synthetic tab-separated record (see :func:`plate_samples`)."""
    return write_table(tmp_path / "plate.txt", plate_samples(n), cells=cells)


# ----------------------------------------------------------------------------- entry point
def test_installed_entry_point_prints_help() -> None:
    exe = Path(sys.executable).with_name("exolab")
    if not exe.exists():
        pytest.skip(f"console script {exe} is not installed")
    done = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    for group in ("analyze", "model", "fit"):
        assert group in done.stdout


def test_version_option() -> None:
    result = run(["--version"])
    assert result.exit_code == 0
    assert "exolab" in result.output


def test_unknown_option_is_one_line_usage_error(tmp_path: Path) -> None:
    result = run(["analyze", "ip", plate_file(tmp_path), *PLATE_OPTIONS, "--bogus"])
    assert_input_error(result, "--bogus")


# ----------------------------------------------------------------------------- analyze ip
@needs_reference
def test_analyze_ip_reproduces_published_reference_trial() -> None:
    raw = DOSSANTOS / "raw" / "Control 0 trial 0.txt"
    out = run_json([
        "analyze", "ip", raw, "--cop", "dominant CPap (m)", "--fx", "dominant Fap (N)",
        "--fz", "dominant Fvert (N)", *REFERENCE_OPTIONS,
    ])
    with (DOSSANTOS / "zip_published.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    published = np.array([float(r["dominant subject0 trial0"]) for r in rows])
    np.testing.assert_allclose(out["frequency_hz"], [float(r["frequency_hz"]) for r in rows])
    np.testing.assert_allclose(out["ip_ratio"], published, rtol=1e-3)
    assert out["fs_hz"] == pytest.approx(100.0)
    assert out["com_height_m"] == pytest.approx(0.98)
    assert {"crossover_hz", "hfa_slope"} <= set(out)


def test_analyze_ip_sampling_rate_from_time_column_equals_fs(tmp_path: Path) -> None:
    path = plate_file(tmp_path)
    from_time = run_json(["analyze", "ip", path, *PLATE_OPTIONS, "--com-height", "0.9"])
    given = run_json(["analyze", "ip", path, *PLATE_OPTIONS, "--com-height", "0.9",
                      "--fs", "100"])
    assert from_time["fs_hz"] == pytest.approx(100.0)
    np.testing.assert_allclose(from_time["ip_ratio"], given["ip_ratio"], rtol=1e-12)
    assert len(from_time["frequency_hz"]) == 38  # the paper's bands by default
    assert from_time["frequency_hz"][6] == 1.7


def test_analyze_ip_table_output_and_negate_fx(tmp_path: Path) -> None:
    path = plate_file(tmp_path)
    result = run(["analyze", "ip", path, *PLATE_OPTIONS, "--com-height", "0.9",
                  "--fmin", "1", "--fmax", "3", "--band-width", "1"])
    assert result.exit_code == 0, result.output
    assert "zIP/zCOM" in result.stdout
    assert "crossover frequency" in result.stdout and "HFA slope: none" in result.stdout
    plain = run_json(["analyze", "ip", path, *PLATE_OPTIONS, "--com-height", "0.9"])
    negated = run_json(["analyze", "ip", path, *PLATE_OPTIONS, "--com-height", "0.9",
                        "--negate-fx"])
    np.testing.assert_allclose(negated["ip_ratio"], -np.array(plain["ip_ratio"]), rtol=1e-9)


def test_analyze_ip_cpsd_method(tmp_path: Path) -> None:
    out = run_json(["analyze", "ip", plate_file(tmp_path), *PLATE_OPTIONS,
                    "--com-height", "0.9", "--method", "cpsd"])
    assert out["method"] == "cpsd"
    assert np.all(np.isfinite(out["ip_ratio"]))


def test_analyze_ip_missing_column(tmp_path: Path) -> None:
    result = run(["analyze", "ip", plate_file(tmp_path), "--cop", "COP", "--fx", "Fap (N)",
                  "--fz", "Fvert (N)", "--com-height", "0.9"])
    assert_input_error(result, "plate.txt", "no column 'COP'", "available columns",
                       "'CPap (m)'")


def test_analyze_ip_non_numeric_cell_names_column_and_line(tmp_path: Path) -> None:
    path = plate_file(tmp_path, cells={(55, "CPap (m)"): "abc"})  # row 55 = file line 57
    result = run(["analyze", "ip", path, *PLATE_OPTIONS, "--com-height", "0.9"])
    assert_input_error(result, "plate.txt: column 'CPap (m)', line 57: 'abc' is not a number")


def test_analyze_ip_nan_cell(tmp_path: Path) -> None:
    path = plate_file(tmp_path, cells={(99, "Fap (N)"): "NaN"})
    result = run(["analyze", "ip", path, *PLATE_OPTIONS, "--com-height", "0.9"])
    assert_input_error(result, "column 'Fap (N)', line 101", "not a finite number")


def test_analyze_ip_zero_vertical_force_names_column_and_line(tmp_path: Path) -> None:
    path = plate_file(tmp_path, cells={(40, "Fvert (N)"): "0"})
    result = run(["analyze", "ip", path, *PLATE_OPTIONS, "--com-height", "0.9"])
    assert_input_error(result, "column 'Fvert (N)', line 42", "vertical force is zero")


def test_analyze_ip_record_too_short(tmp_path: Path) -> None:
    result = run(["analyze", "ip", plate_file(tmp_path, n=200), *PLATE_OPTIONS,
                  "--com-height", "0.9"])
    assert_input_error(result, "plate.txt", "record too short for the lowest band")


def test_analyze_ip_wrong_field_count(tmp_path: Path) -> None:
    path = plate_file(tmp_path)
    lines = path.read_text().splitlines()
    lines[9] = lines[9].rsplit("\t", 1)[0]
    path.write_text("\n".join(lines) + "\n")
    result = run(["analyze", "ip", path, *PLATE_OPTIONS, "--com-height", "0.9"])
    assert_input_error(result, "line 10", "expected 4 fields", "found 3")


def test_analyze_ip_needs_a_sampling_rate(tmp_path: Path) -> None:
    samples = plate_samples()
    del samples["time (s)"]
    path = write_table(tmp_path / "no_time.txt", samples)
    result = run(["analyze", "ip", path, *PLATE_OPTIONS, "--com-height", "0.9"])
    assert_input_error(result, "no_time.txt", "--fs")


def test_analyze_ip_rejects_bpf_options_with_cpsd(tmp_path: Path) -> None:
    result = run(["analyze", "ip", plate_file(tmp_path), *PLATE_OPTIONS, "--com-height", "0.9",
                  "--method", "cpsd", "--trim", "0.1"])
    assert_input_error(result, "--trim")


# ----------------------------------------------------------------------------- analyze sway
def test_analyze_sway_of_known_gaussian(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    cov = np.array([[4e-4, 1e-4], [1e-4, 1e-4]])  # m^2
    xy = rng.multivariate_normal([0.01, -0.02], cov, size=20_000)
    path = write_table(tmp_path / "cop.csv", {"cop x (m)": xy[:, 0], "cop y (m)": xy[:, 1]},
                       delimiter=", ")
    out = run_json(["analyze", "sway", path, "--x", "cop x (m)", "--y", "cop y (m)"])
    expected_area = math.pi * -2 * math.log(0.05) * math.sqrt(np.linalg.det(cov))
    assert out["area"] == pytest.approx(expected_area, rel=0.03)
    table = read_table(path)
    exact = prediction_ellipse(table["cop x (m)"], table["cop y (m)"])
    assert out["area"] == pytest.approx(exact.area, rel=1e-12)
    assert out["area_cm2"] == pytest.approx(exact.area * 1e4, rel=1e-12)
    assert out["semi_major"] == pytest.approx(exact.semi_major, rel=1e-12)
    assert out["angle_deg"] == pytest.approx(math.degrees(exact.angle_rad))
    major_axis_angle = 0.5 * math.atan2(2 * cov[0, 1], cov[0, 0] - cov[1, 1])
    assert out["angle_rad"] == pytest.approx(major_axis_angle, abs=0.03)
    assert out["n"] == 20_000 and out["method"] == "chi2"


def test_analyze_sway_units_and_table(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    path = write_table(tmp_path / "cop.txt", {"x": rng.normal(0, 5, 500),
                                              "y": rng.normal(0, 2, 500)}, delimiter="   ")
    out = run_json(["analyze", "sway", path, "--x", "x", "--y", "y", "--units", "mm",
                    "--method", "f"])
    assert out["area_cm2"] == pytest.approx(out["area"] / 100)
    assert out["method"] == "f"
    text = run(["analyze", "sway", path, "--x", "x", "--y", "y", "--units", "mm"])
    assert text.exit_code == 0 and "mm^2" in text.stdout and "deg" in text.stdout


# ----------------------------------------------------------------------------- model ip
def write_json(path: Path, payload: object) -> Path:
    path.write_text(json.dumps(payload))
    return path


def test_model_ip_spec_reproduces_shiozawa_reference(tmp_path: Path) -> None:
    spec = write_json(tmp_path / "spec.json",
                      {**SHIOZAWA_SPEC, "frequency_hz": [1, 2, 3, 4, 5, 6]})
    out = run_json(["model", "ip", "--spec", spec])
    np.testing.assert_array_equal(np.round(out["ip_ratio"], 4), SHIOZAWA_RATIO_1_TO_6_HZ)
    assert out["com_height_m"] == pytest.approx(0.967)
    default_bands = run_json(["model", "ip", "--spec", write_json(tmp_path / "s.json",
                                                                  SHIOZAWA_SPEC)])
    assert len(default_bands["frequency_hz"]) == 38
    assert default_bands["crossover_hz"] == pytest.approx(1.428, abs=1e-3)


def test_model_ip_spec_with_alpha_beta_equals_matrix_R(tmp_path: Path) -> None:
    matrix = run_json(["model", "ip", "--spec", write_json(tmp_path / "a.json", SHIOZAWA_SPEC)])
    spec = {k: v for k, v in SHIOZAWA_SPEC.items() if k != "R"}
    spec.update(alpha=1e6, beta=[0.2, 5])
    diagonal = run_json(["model", "ip", "--spec", write_json(tmp_path / "b.json", spec)])
    np.testing.assert_allclose(diagonal["ip_ratio"], matrix["ip_ratio"], rtol=1e-12)


@pytest.mark.parametrize("preset", ["stance-tip", "kneel-dip", "ankle-hip-dip"])
def test_model_ip_presets_give_full_json(preset: str) -> None:
    out = run_json(["model", "ip", "--preset", preset])
    assert {"frequency_hz", "ip_ratio", "crossover_hz", "hfa_slope", "com_height_m"} <= set(out)
    assert len(out["ip_ratio"]) == 38
    assert all(r is not None for r in out["ip_ratio"])


def test_model_ip_ankle_hip_default_is_the_reference_controller() -> None:
    default = run_json(["model", "ip", "--preset", "ankle-hip-dip"])
    explicit = run_json(["model", "ip", "--preset", "ankle-hip-dip", "--alpha", "1e6",
                         "--beta", "0.2,5", "--sigma", "1.6,1"])
    assert default["ip_ratio"] == explicit["ip_ratio"]
    assert default["model"]["beta"] == [0.2, 5.0]


def test_model_ip_kneel_virtual_normalisation_and_exo() -> None:
    virtual = run_json(["model", "ip", "--preset", "kneel-dip", "--virtual", "--height", "1.7"])
    assert virtual["com_height_m"] == pytest.approx(upright_com_height(1.7))
    with_exo = run_json(["model", "ip", "--preset", "kneel-dip", "--exo"])
    without = run_json(["model", "ip", "--preset", "kneel-dip"])
    assert with_exo["model"]["exo"] == "pd_gravity"
    assert with_exo["ip_ratio"] != without["ip_ratio"]


def test_model_ip_table_output() -> None:
    result = run(["model", "ip", "--preset", "stance-tip", "--fmin", "1", "--fmax", "2",
                  "--band-width", "0.5"])
    assert result.exit_code == 0, result.output
    assert result.stdout.count("\n") == 1 + 1 + 3 + 2  # title, header, 3 bands, CF, HFA


def test_model_ip_non_positive_definite_R() -> None:
    result = run(["model", "ip", "--preset", "ankle-hip-dip", "--beta", "1,-1"])
    assert_input_error(result, "--beta", "not positive definite")


def test_model_ip_unknown_preset() -> None:
    assert_input_error(run(["model", "ip", "--preset", "walking"]), "--preset", "'walking'",
                       "stance-tip")


def test_model_ip_wrong_list_length() -> None:
    result = run(["model", "ip", "--preset", "stance-tip", "--sigma", "1,1"])
    assert_input_error(result, "--sigma", "expected 3 values", "got 2")


def test_model_ip_bad_list() -> None:
    assert_input_error(run(["model", "ip", "--preset", "stance-tip", "--beta", "0.2,x,1"]),
                       "--beta", "'0.2,x,1'")


def test_model_ip_malformed_spec_json(tmp_path: Path) -> None:
    path = tmp_path / "broken.json"
    path.write_text('{"links": [\n')
    assert_input_error(run(["model", "ip", "--spec", path]), "broken.json", "malformed JSON",
                       "line 2")


def test_model_ip_spec_errors_name_the_key(tmp_path: Path) -> None:
    short_noise = write_json(tmp_path / "n.json", {**SHIOZAWA_SPEC, "noise": [1.0]})
    assert_input_error(run(["model", "ip", "--spec", short_noise]), "n.json", "noise",
                       "2 entries")
    bad_link = {**SHIOZAWA_SPEC, "links": [{**SHIOZAWA_SPEC["links"][0], "mass": "heavy"}]}
    assert_input_error(run(["model", "ip", "--spec", write_json(tmp_path / "m.json", bad_link)]),
                       "links[0].mass", "must be a number")
    not_pd = write_json(tmp_path / "r.json", {**SHIOZAWA_SPEC, "R": [[1, 2], [2, 1]]})
    assert_input_error(run(["model", "ip", "--spec", not_pd]), "r.json", "R",
                       "not positive definite")


def test_model_ip_needs_exactly_one_model_source(tmp_path: Path) -> None:
    assert_input_error(run(["model", "ip"]), "--preset", "--spec")
    spec = write_json(tmp_path / "spec.json", SHIOZAWA_SPEC)
    assert_input_error(run(["model", "ip", "--spec", spec, "--mass", "70"]), "--mass")


# ----------------------------------------------------------------------------- fit ip
@pytest.fixture(scope="module")
def published_fit(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if not DOSSANTOS.is_dir():
        pytest.skip(f"reference data folder {DOSSANTOS} is absent")
    summary = json.loads((DOSSANTOS / "bestfit_summary.json").read_text())
    folder = tmp_path_factory.mktemp("fit")
    target = write_json(folder / "target.json", {"frequency_hz": summary["frequency_hz"],
                                                 "ip_ratio": summary["target_ip_ratio"]})
    grid = write_json(folder / "grid.json", summary["grid"])
    return {"target": target, "grid": grid, "folder": folder}


def test_fit_shiozawa_reproduces_published_best_fit(published_fit: dict[str, Path]) -> None:
    grid_out = published_fit["folder"] / "rmse.npy"
    out = run_json(["fit", "ip", "--target", published_fit["target"], "--preset",
                    "ankle-hip-dip", "--param-space", "shiozawa", "--grid", published_fit["grid"],
                    "--grid-out", grid_out])
    assert out["best"]["beta"] == pytest.approx(0.4)
    assert out["best"]["sigma_r"] == pytest.approx(0.6)
    assert out["best"]["omega"] == pytest.approx(-0.9)
    assert out["rmse"] == pytest.approx(0.0500676, rel=1e-4)
    assert out["grid_shape"] == [32, 36, 21]
    assert list(out["axes"]) == ["beta", "sigma_r", "omega"]
    assert out["refined"] is False and len(out["model_ip_ratio"]) == 11
    saved = np.load(grid_out)
    assert saved.shape == (32, 36, 21)
    published = np.loadtxt(DOSSANTOS / "rmse_grid.csv", delimiter=",").reshape(32, 36, 21)
    np.testing.assert_array_equal(np.isnan(saved), np.isnan(published))
    np.testing.assert_allclose(saved, published, rtol=1e-4, equal_nan=True)


def test_fit_grid_out_csv_and_json(published_fit: dict[str, Path]) -> None:
    folder = published_fit["folder"]
    base = ["fit", "ip", "--target", published_fit["target"], "--preset", "ankle-hip-dip",
            "--param-space", "shiozawa", "--beta", "0.3,0.4", "--sigma-r", "0.5,0.6,0.7"]
    assert run([*base, "--grid-out", folder / "g.csv"]).exit_code == 0
    assert run([*base, "--grid-out", folder / "g.json"]).exit_code == 0
    header = (folder / "g.csv").read_text().splitlines()[0]
    assert header.startswith("#") and "[2, 3, 21]" in header and "sigma_r" in header
    from_csv = np.loadtxt(folder / "g.csv", delimiter=",").reshape(2, 3, 21)
    payload = json.loads((folder / "g.json").read_text())
    assert payload["shape"] == [2, 3, 21] and payload["axes"]["beta"] == [0.3, 0.4]
    from_json = np.array([[[math.nan if v is None else v for v in row] for row in plane]
                          for plane in payload["rmse"]])
    np.testing.assert_allclose(from_csv, from_json, rtol=1e-12, equal_nan=True)
    assert np.isnan(from_json).any()  # |omega| near 1 with beta 0.3 is not positive definite


def test_fit_paper_with_grid_file_of_per_joint_lists(tmp_path: Path) -> None:
    target = write_json(tmp_path / "t.json", {"frequency_hz": [1, 2, 3, 4],
                                              "ip_ratio": [1.2, 0.8, None, 0.6]})
    grid = write_json(tmp_path / "g.json", {"alpha": [1e6], "beta": [[0.1, 0.2], [3, 5]],
                                            "sigma": [[1, 1.6], [1]]})
    out = run_json(["fit", "ip", "--target", target, "--preset", "ankle-hip-dip",
                    "--param-space", "paper", "--grid", grid])
    assert out["grid_shape"] == [1, 2, 2, 2, 1]
    assert list(out["axes"]) == ["alpha", "beta1", "beta2", "sigma1", "sigma2"]
    assert len(out["best"]["beta"]) == 2 and out["best"]["sigma"][1] == 1.0
    assert out["target_ip_ratio"][2] is None and out["model_ip_ratio"][2] is not None


def test_fit_non_positive_definite_shiozawa_grid(tmp_path: Path) -> None:
    target = write_json(tmp_path / "t.json", {"frequency_hz": [1, 2, 3],
                                              "ip_ratio": [1.2, 0.8, 0.6]})
    result = run(["fit", "ip", "--target", target, "--preset", "ankle-hip-dip",
                  "--param-space", "shiozawa", "--omega", "5", "--beta", "0.1",
                  "--sigma-r", "1"])
    assert_input_error(result, "--omega", "not positive definite")


def test_fit_input_errors(tmp_path: Path) -> None:
    target = write_json(tmp_path / "t.json", {"frequency_hz": [1, 2], "ip_ratio": [1.0]})
    base = ["fit", "ip", "--preset", "ankle-hip-dip", "--param-space", "shiozawa"]
    assert_input_error(run([*base, "--target", target]), "t.json", "equal length")
    good = write_json(tmp_path / "g.json", {"frequency_hz": [1, 2], "ip_ratio": [1.0, 0.5]})
    bad_grid = write_json(tmp_path / "grid.json", {"gamma": [1, 2]})
    assert_input_error(run([*base, "--target", good, "--grid", bad_grid]), "grid.json",
                       "'gamma'")
    assert_input_error(run([*base, "--target", good, "--sigma", "1"]), "--sigma")
    assert_input_error(run([*base, "--target", good, "--grid-out", tmp_path / "x.txt"]),
                       "--grid-out")
    assert_input_error(run(["fit", "ip", "--target", good, "--preset", "nope",
                            "--param-space", "paper"]), "--preset", "'nope'")


# ----------------------------------------------------------------------------- textio
def test_read_table_delimiters_and_quoted_names(tmp_path: Path) -> None:
    comma = tmp_path / "c.csv"
    comma.write_text('"time (s)", "dominant Fap (N)"\n0, 1.5\n0.01, -2\n')
    spaces = tmp_path / "s.txt"
    spaces.write_text("t   fx\n  0   1.5 \n\n0.01\t-2\n")
    for path in (comma, spaces):
        table = read_table(path)
        assert len(table) == 2 and table.n_rows == 2
        np.testing.assert_array_equal(list(table.values())[1], [1.5, -2.0])
    assert read_table(spaces).line_of(1) == 4  # blank line 3 skipped, numbering kept


def test_read_table_only_parses_requested_columns(tmp_path: Path) -> None:
    path = tmp_path / "t.txt"
    path.write_text("a\tnote\tb\n1\tok\t2\n3\tbad\t4\n")
    table = read_table(path, ["b", "a"], optional=["c"])
    assert set(table) == {"a", "b"} and table["b"].dtype == np.float64
    with pytest.raises(TableError, match=r"column 'note', line 2: 'ok' is not a number"):
        read_table(path)


def test_read_table_fast_path_speed(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    data = rng.normal(size=(6000, 7))
    path = tmp_path / "big.txt"
    names = ["time (s)"] + [f"col {i} (N)" for i in range(6)]
    np.savetxt(path, data, delimiter="\t", header="\t".join(names), comments="", fmt="%.6f")
    best = math.inf
    for _ in range(3):
        start = time.perf_counter()
        table = read_table(path)
        best = min(best, time.perf_counter() - start)
    assert table["col 5 (N)"].shape == (6000,)
    np.testing.assert_allclose(table["time (s)"], data[:, 0], atol=1e-6)
    assert best < 0.05, f"6000 x 7 table took {best * 1e3:.1f} ms"
