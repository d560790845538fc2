"""End to end: a dry-run session on the twins (real Zenoh, CAN, serial), recorded and scored."""

from __future__ import annotations

import json

import numpy as np
import pytest

from replay.score import score_session
from runtime.session import RunOptions, run_session
from scenes_spec import schemas


@pytest.fixture(scope="module")
def twin_session(tmp_path_factory):
    out = tmp_path_factory.mktemp("e2e")
    result = run_session(RunOptions(subject="S03", gait="stance", protocols="A,B", twin=True,
                                    speed="max", seed=4, yes=True, out=out,
                                    trial_seconds=9.0, echo=lambda s: None))
    return result, out


def test_the_dry_run_scores_end_to_end(twin_session) -> None:
    result, out = twin_session
    res = score_session(result.path, out / "score")
    doc = json.loads(res.metrics_path.read_text())
    assert schemas.errors("metrics", doc) == []
    q = doc["session"]["questionnaires"]
    assert q["pre"]["source"] == "simulated" and q["post"]["source"] == "simulated"
    assert q["pre"]["scores"]["jgf"]["fear"] > 0
    trials = doc["trials"]
    assert sorted(t["toi"] for t in trials if t["status"] == "completed") == list(range(1, 9))
    for t in trials:
        assert t["ip"] is not None, t["not_computed"]
        ratio = np.array([np.nan if v is None else v for v in t["ip"]["ip_ratio"]])
        assert np.isfinite(ratio).sum() >= 10
        assert 0.05 < t["sway"]["cop_area_cm2"] < 50
        assert 40 < t["heart"]["mean_bpm"] < 130
        exo = t["exo"]
        if "Exo" in t["case"]:
            assert exo["left"]["rms_nm"] > 0.05, t["case"]
        else:
            assert exo["left"]["rms_nm"] < 0.05, t["case"]
        if t["toi"] >= 5:
            w = t["weld"]
            assert w is not None, t["not_computed"]
            assert w["areas"]["w"] > 0 and 0 < w["accuracy"] <= 1
            assert (out / "score" / w["image"]).is_file()
        else:
            assert t["weld"] is None
        assert t["quality"]["drops"] == 0
    assert res.report_path is not None and res.report_path.is_file()
    assert len(res.figures) >= 6
