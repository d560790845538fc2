"""Scoring a recorded session: trials by markers, analytic metrics, schema, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from replay.io.fast_mcap import scan
from replay.io.mcap_file import load_session
from replay.io.trials import SessionReadError, read_session
from replay.metrics import com_height_m
from replay.score import score_session
from runtime.cli import cli
from scenes_spec import schemas
from tests.session_factory import SyntheticSpec, expected, write_session


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> tuple[Path, SyntheticSpec]:
    spec = SyntheticSpec()
    path = tmp_path_factory.mktemp("syn") / "S07_stance_synthetic.mcap"
    return write_session(path, spec), spec


@pytest.fixture(scope="module")
def scored(synthetic, tmp_path_factory):
    path, spec = synthetic
    out = tmp_path_factory.mktemp("scored")
    return score_session(path, out, figures=False, report=False), spec


def test_fast_scanner_agrees_with_the_mcap_library(synthetic) -> None:
    path, _ = synthetic
    raw = scan(path)
    ref = load_session(path)
    assert raw.complete and ref.complete
    assert raw.message_counts == {t: len(m) for t, m in ref.messages.items()}
    for topic, msgs in ref.messages.items():
        assert [json.loads(p) for p in raw.topics[topic].payloads] == [m[2] for m in msgs]
        assert raw.topics[topic].log_ns == [m[0] for m in msgs]
    assert raw.metadata["session"]["subject"] == "S07"


def test_trials_are_cut_by_the_markers(synthetic) -> None:
    path, spec = synthetic
    s = read_session(path)
    assert [t.toi for t in s.trials] == list(spec.tois)
    assert all(t.status == "completed" for t in s.trials)
    for t in s.trials:
        assert t.duration_s == pytest.approx(spec.trial_s)
        assert len(t.stream("/forceplate/wrench_100hz")) == round(spec.trial_s * 100)
        assert t.welding == (t.toi >= 5)


def test_metrics_match_the_analytic_values(scored) -> None:
    res, spec = scored
    exp = expected(spec)
    ratio = exp["ip_height_m"] / com_height_m("stance")
    for t in res.metrics["trials"]:
        ip = np.array(t["ip"]["ip_ratio"], dtype=float)
        np.testing.assert_allclose(ip[np.isfinite(ip)], ratio, rtol=1e-6)
        assert t["heart"]["mean_bpm"] == pytest.approx(exp["hr_bpm"], rel=1e-6)
        assert t["exo"]["left"]["rms_nm"] == pytest.approx(exp["torque_rms"][0])
        assert t["exo"]["right"]["mean_nm"] == pytest.approx(spec.torque_nm[1])
        assert t["sway"]["cop_area_cm2"] == pytest.approx(exp["sway_cm2"], rel=0.15)
        assert t["quality"]["gaps"] == 0 and t["quality"]["drops"] == 0
        assert t["quality"]["streams"]["/forceplate/wrench_100hz"]["rate_hz"] == \
            pytest.approx(100.0, rel=1e-3)


def test_metrics_document_is_schema_valid_and_written(scored) -> None:
    res, _ = scored
    doc = json.loads(res.metrics_path.read_text())
    assert schemas.errors("metrics", doc) == []
    assert doc["session"]["trials_completed"] == 4
    rows = (res.out_dir / "trials.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 and rows[0].startswith("subject,gait,session")


def test_schema_rejects_a_broken_document(scored) -> None:
    res, _ = scored
    doc = json.loads(json.dumps(res.metrics))
    doc["trials"][0]["toi"] = 9
    del doc["trials"][1]["sway"]
    problems = schemas.errors("metrics", doc)
    assert any("trials[0].toi" in p for p in problems)
    assert any("trials[1]" in p and "sway" in p for p in problems)


def test_truncated_file_scores_what_it_holds(synthetic, tmp_path) -> None:
    path, spec = synthetic
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    s = read_session(cut)
    assert not s.complete and "cut off" in (s.read_error or "")
    assert 1 <= len(s.trials) <= len(spec.tois)
    assert s.trials[-1].status in ("completed", "interrupted")
    res = score_session(cut, tmp_path / "out", figures=False, report=False)
    assert res.metrics["session"]["complete"] is False
    assert schemas.errors("metrics", res.metrics) == []


def test_interrupted_trial_is_flagged(tmp_path) -> None:
    spec = SyntheticSpec(tois=(1, 2), interrupt_last=True)
    path = write_session(tmp_path / "S08_stance_x.mcap", spec)
    res = score_session(path, tmp_path / "out", figures=False, report=False)
    last = res.metrics["trials"][-1]
    assert last["status"] == "interrupted"
    assert last["quality"]["interrupted"] and last["quality"]["pauses"] == 1


def test_missing_stream_is_not_computed_with_a_reason(tmp_path, synthetic) -> None:
    # drop the heart beats by reading only the other topics
    path, _ = synthetic
    s = read_session(path, topics={"/forceplate/wrench_100hz"})
    from replay.metrics import trial_metrics

    m = trial_metrics(s.trials[0], s)
    assert m["heart"] is None and "/heart/beat" in m["not_computed"]["heart"]
    assert m["exo"] is None and "exo" in m["not_computed"]


def test_not_a_session_gets_a_clear_error(tmp_path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello")
    with pytest.raises(SessionReadError, match="not an MCAP file"):
        read_session(junk)
    from mcap.writer import Writer

    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/chatter", "json", 0)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    with pytest.raises(SessionReadError, match=r"not an exolab session.*chatter"):
        read_session(other)


def test_cli_score_and_errors(synthetic, tmp_path) -> None:
    path, _ = synthetic
    runner = CliRunner()
    res = runner.invoke(cli, ["score", str(path), "--out", str(tmp_path / "o"), "--no-figures",
                              "--json"])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.output)["trials"]
    assert [r["toi"] for r in rows] == [1, 2, 5, 6]
    bad = tmp_path / "bad.mcap"
    shutil.copy(__file__, bad)
    res = runner.invoke(cli, ["score", str(bad), "--out", str(tmp_path / "o2")])
    assert res.exit_code == 2
    assert "bad.mcap: not an MCAP file" in res.output
    assert "Traceback" not in res.output
