"""Study tables from per-trial rows: aggregation, descriptives, tests, writers."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from scipy import stats as sps

from replay.stats import rm_anova
from replay.study_tables import (
    CSV_COLUMNS,
    TOI_CASES,
    StudyTableError,
    aggregate,
    build_study_tables,
    load_rows_csv,
    render_study_text,
    render_text,
    write_all_csv,
    write_csv,
)


def _row(subject: str, toi: int, gait: str = "stance", status: str = "completed", **metrics):
    return {"subject": subject, "gait": gait, "session": f"{subject}-{gait}",
            "protocol": "A" if toi <= 4 else "B", "toi": toi, "case": TOI_CASES[toi],
            "status": status, **metrics}


def _study(n_subjects: int = 4, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(1, n_subjects + 1):
        for toi in range(1, 9):
            m = {"cf_hz": 3.0 + 0.1 * toi + rng.normal(0, 0.2),
                 "hfa_slope": -0.05 + rng.normal(0, 0.01),
                 "cop_sway_area_cm2": 30 + 2 * toi + rng.normal(0, 4) + s,
                 "acc_area_cm2_s4": 20 + rng.normal(0, 5)}
            if toi >= 5:
                m.update(hr_mean_bpm=75 + s + rng.normal(0, 2), weld_accuracy=rng.uniform(),
                         weld_precision=rng.uniform(), weld_completion_pct=rng.uniform(50, 100))
            rows.append(_row(f"S{s}", toi, **m))
    return rows


def test_cells_and_tests_match_hand_and_scipy():
    rows = _study(5)
    st = build_study_tables(rows)
    table = st.tables["stance"]["ellipses"]
    sway = next(r for r in table.rows if r.metric == "cop_sway_area_cm2")
    by = {(r["subject"], r["toi"]): r["cop_sway_area_cm2"] for r in rows}
    subjects = [f"S{s}" for s in range(1, 6)]
    for cell in sway.cells:
        x = np.array([by[(s, cell.toi)] for s in subjects])
        assert cell.n == 5 and cell.n_missing == 0
        assert cell.mean == pytest.approx(x.mean())
        assert cell.sd == pytest.approx(x.std(ddof=1))
        assert cell.se == pytest.approx(x.std(ddof=1) / math.sqrt(5))
        assert cell.case == TOI_CASES[cell.toi]
    assert [t.scope for t in sway.tests] == ["TOI 1-8", "TOI 1-4", "TOI 5-8"]
    for t in sway.tests:
        groups = [[by[(s, toi)] for s in subjects] for toi in t.tois]
        ref = sps.f_oneway(*groups)
        assert t.one_way.f == pytest.approx(ref.statistic)
        assert t.one_way.p == pytest.approx(ref.pvalue)
        rm = rm_anova(np.array(groups).T)
        assert t.rm.f == pytest.approx(rm.f) and t.rm.p_gg == pytest.approx(rm.p_gg)
        assert t.rm.df1 == len(t.tois) - 1 and t.rm.df2 == 4 * (len(t.tois) - 1)


def test_redo_trials_are_averaged_and_interrupted_ignored():
    rows = [
        _row("S1", 5, hr_mean_bpm=70.0),
        _row("S1", 5, hr_mean_bpm=80.0),  # a redo: averaged with the first
        _row("S1", 5, status="interrupted", hr_mean_bpm=200.0),
        _row("S1", 6, hr_mean_bpm=None),
        _row("S1", 6, hr_mean_bpm=90.0),  # the finite one only
        _row("S2", 5, hr_mean_bpm=60.0),
    ]
    values, _, info = aggregate(rows)
    assert values["stance"]["S1"][5]["hr_mean_bpm"] == pytest.approx(75.0)
    assert values["stance"]["S1"][6]["hr_mean_bpm"] == pytest.approx(90.0)
    assert info["n_skipped"] == 1 and info["n_completed"] == 5
    assert {"gait": "stance", "subject": "S1", "toi": 5, "n_trials": 2} in info["averaged"]
    hr = build_study_tables(rows).tables["stance"]["heart_rate"]
    assert hr.per_subject["hr_mean_bpm"]["S1"] == {5: 75.0, 6: 90.0, 7: None, 8: None}
    toi5 = hr.rows[0].cells[0]
    assert toi5.n == 2 and toi5.mean == pytest.approx(67.5)
    toi6 = hr.rows[0].cells[1]
    assert toi6.n == 1 and toi6.n_missing == 1 and toi6.sd is None


def test_hfa_is_tabulated_as_magnitude():
    rows = [_row("S1", 1, hfa_slope=-0.1), _row("S2", 1, hfa_slope=-0.3),
            _row("S1", 2, hfa_slope=-0.2), _row("S2", 2, hfa_slope=-0.2)]
    ip = build_study_tables(rows).tables["stance"]["ip_descriptors"]
    hfa = next(r for r in ip.rows if r.metric == "hfa_slope")
    assert hfa.absolute and hfa.label == "|HFA|"
    assert hfa.cells[0].mean == pytest.approx(0.2)
    assert hfa.cells[0].sd == pytest.approx(math.sqrt(0.02))


def test_too_few_subjects_give_reasons_not_errors():
    rows = [_row("S1", t, weld_accuracy=0.1 * t) for t in range(5, 9)]
    weld = build_study_tables(rows).tables["stance"]["weld"]
    acc = weld.rows[0]
    test = acc.tests[0]
    assert test.rm.f is None
    assert test.rm.reason == "RM ANOVA needs >= 2 subjects with every condition (got 1)"
    assert test.one_way.f is None and "more values than groups" in test.one_way.reason
    empty = build_study_tables(rows, gaits=["stance", "kneeling"]).tables["kneeling"]["weld"]
    assert empty.subjects == [] and empty.rows[0].cells[0].n == 0
    rm = empty.rows[0].tests[0].rm
    assert rm.reason.startswith("RM ANOVA needs >= 2 subjects") and rm.n_excluded == 0


def test_rm_anova_excludes_subjects_missing_a_toi():
    rows = _study(4)
    rows = [r for r in rows if not (r["subject"] == "S3" and r["toi"] == 7)]
    hr = build_study_tables(rows).tables["stance"]["heart_rate"]
    rm = hr.rows[0].tests[0].rm
    assert rm.n_subjects == 3 and rm.excluded == ["S3"]
    assert hr.rows[0].cells[2].n == 3 and hr.rows[0].cells[2].n_missing == 1


def test_gaits_are_separate_and_subjects_sorted_naturally():
    rows = [_row(s, 1, gait=g, cf_hz=v) for s, g, v in
            [("S10", "stance", 3.0), ("S2", "stance", 4.0), ("S8", "kneeling", 5.0)]]
    st = build_study_tables(rows)
    assert set(st.tables) == {"stance", "kneeling"}
    assert st.tables["stance"]["ip_descriptors"].subjects == ["S2", "S10"]
    assert st.tables["kneeling"]["ip_descriptors"].rows[0].cells[0].mean == 5.0


@pytest.mark.parametrize(("change", "message"), [
    ({"gait": "walking"}, "gait must be one of"),
    ({"toi": 9}, "TOI must be an integer 1-8"),
    ({"toi": 2.5}, "TOI must be an integer 1-8"),
    ({"status": "done"}, "status must be one of"),
    ({"cf_hz": "fast"}, "'cf_hz': expected a number"),
    ({"subject": ""}, "missing 'subject'"),
])
def test_bad_rows_are_named(change, message):
    rows = [_row("S1", 1, cf_hz=3.0), {**_row("S2", 1, cf_hz=3.0), **change}]
    with pytest.raises(StudyTableError, match=message) as info:
        build_study_tables(rows)
    assert "row 1" in str(info.value)


def test_csv_input_strings_round_trip(tmp_path):
    rows = _study(3)
    path = tmp_path / "trials.csv"
    keys = [*rows[0], "hr_mean_bpm", "weld_accuracy", "weld_precision",
            "weld_completion_pct"]
    keys = list(dict.fromkeys(keys))
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, restval="")
        w.writeheader()
        w.writerows(rows)
    from_csv = build_study_tables(load_rows_csv(path)).to_dict()
    direct = build_study_tables(rows).to_dict()
    a = from_csv["tables"]["stance"]["ellipses"]["rows"][1]["cells"][3]
    b = direct["tables"]["stance"]["ellipses"]["rows"][1]["cells"][3]
    assert a["mean"] == pytest.approx(b["mean"], rel=1e-12)


def test_writers(tmp_path):
    st = build_study_tables(_study(4))
    json.dumps(st.to_dict())
    hr = st.tables["stance"]["heart_rate"]
    path = write_csv(hr, tmp_path / "hr.csv")
    with open(path, newline="") as fh:
        recs = list(csv.DictReader(fh))
    assert tuple(recs[0]) == CSV_COLUMNS
    kinds = [r["kind"] for r in recs]
    assert kinds.count("cell") == 4 and kinds.count("subject") == 16 and kinds.count("test") == 2
    cell = next(r for r in recs if r["kind"] == "cell" and r["toi"] == "6")
    assert float(cell["mean"]) == pytest.approx(hr.rows[0].cells[1].mean)
    rm = next(r for r in recs if r["test"] == "rm_anova")
    assert float(rm["p_gg"]) == pytest.approx(hr.rows[0].tests[0].rm.p_gg)
    paths = write_all_csv(st, tmp_path / "all")
    assert sorted(p.name for p in paths) == sorted(
        f"stance_{n}.csv" for n in ("ip_descriptors", "ellipses", "heart_rate", "weld"))
    text = render_text(st.tables["stance"]["weld"])
    assert "Welding performance" in text and "+-" in text and "eps_GG" in text
    assert "LE+Exo Weld" in render_study_text(st)
