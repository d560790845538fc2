"""``exolab study score``: sessions scored in parallel, paper tables with ANOVAs, Table 6."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from replay.study import score_study
from runtime.cli import cli
from tests.session_factory import SyntheticSpec, write_session


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("study")
    out = []
    for k, (hr, sy) in enumerate([(0.8, 0.002), (0.75, 0.003), (0.7, 0.0025)]):
        marker = {"kind": "questionnaire", "phase": "pre", "source": "simulated",
                  "placeholder": True, "answers": {}, "scores": {"jgf": {"fear": 30 + k}}}
        spec = SyntheticSpec(subject=f"S0{k + 1}", tois=(1, 2, 5, 6), trial_s=10.0,
                             ibi_s=hr, sy_m=sy, seed=10 + k, extra_markers=[marker])
        out.append(write_session(d / f"S0{k + 1}_stance_x.mcap", spec))
    return out


def test_study_tables_fits_and_report(sessions, tmp_path) -> None:
    res = score_study(sessions, tmp_path, workers=2)
    assert not res.failures
    summary = json.loads((tmp_path / "study.json").read_text())
    assert [s["ok"] for s in summary["sessions"]] == [True] * 3
    tables = {t["name"]: t for t in res.tables["gaits"]["stance"]["tables"]}
    assert {"stance_ip_descriptors", "stance_ellipses", "stance_heart_rate",
            "stance_weld"} <= set(tables)
    # heart rate table: per-subject rows carry each subject's exact rate
    hr_rows = {r[0]: r[1:] for r in tables["stance_heart_rate"]["rows"]}
    assert any(cell.startswith("75") for cell in hr_rows["S01 hr_mean_bpm"])
    assert any("RM" in n or "GG" in n for n in tables["stance_ellipses"]["notes"])
    assert (tmp_path / "tables" / "stance_ellipses.csv").is_file()
    assert {r["toi"] for r in res.fits} == {1, 2, 5, 6}
    assert (tmp_path / "tables" / "stance_table6_fits.csv").is_file()
    q = res.tables["gaits"]["all"]["tables"][0]
    assert q["columns"][1:4] == ["S01 (stance)", "S02 (stance)", "S03 (stance)"]
    assert q["rows"] == [["jgf fear", "30", "31", "32", "31.0 +- 1.0 (3)"]]
    assert (tmp_path / "tables" / "questionnaires.csv").is_file()
    assert res.report_path is not None and res.report_path.is_file()
    html = res.report_path.read_text()
    assert "Table 6" in html or "alpha" in html


def test_a_bad_session_is_reported_not_fatal(sessions, tmp_path) -> None:
    bad = tmp_path / "S09_stance_bad.mcap"
    bad.write_bytes(b"not mcap")
    res = score_study([*sessions[:2], bad], tmp_path / "o", workers=1, fit=False,
                      report=False)
    assert [o.ok for o in res.outcomes] == [True, True, False]
    assert "not an MCAP file" in (res.failures[0].error or "")


def test_dask_local_cluster_gives_the_same_rows(sessions, tmp_path) -> None:
    pytest.importorskip("distributed")
    a = score_study(sessions[:2], tmp_path / "pool", workers=2, fit=False, report=False)
    b = score_study(sessions[:2], tmp_path / "dask", scheduler="local", fit=False,
                    report=False)
    assert [o.rows for o in a.outcomes] == [o.rows for o in b.outcomes]


def test_cli_study_score_on_a_folder(sessions, tmp_path) -> None:
    res = CliRunner().invoke(cli, ["study", "score", str(sessions[0].parent), "--out",
                                   str(tmp_path / "cli"), "--no-fit", "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert "3/3 sessions scored" in res.output
    res = CliRunner().invoke(cli, ["study", "score", str(tmp_path / "nothing"), "--out",
                                   str(tmp_path / "cli2")])
    assert res.exit_code == 2 and "no such file or folder" in res.output
