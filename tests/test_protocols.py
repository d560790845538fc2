"""Tests of the protocol layer: built-in TOML files, validation errors, schedules, Latin squares."""

from __future__ import annotations

import hashlib
import itertools
import json
import random
import re
from collections.abc import Callable
from importlib import resources
from pathlib import Path

import pytest

from protocols import (
    ProtocolError,
    Schedule,
    build_schedule,
    check_balance,
    check_subject_id,
    derive_seed,
    load_builtin,
    load_definition,
    load_file,
    load_questionnaire_file,
    load_questionnaires,
    parse_subject_list,
    random_order,
    study_plan,
    subject_schedule,
    williams_rows,
)
from protocols.latin import rows_per_square
from protocols.model import DEVICE_NAMES, MODES_BY_GAIT, Protocol
from protocols.subjects import read_subject_file

BUILTINS = [("stance", "A"), ("stance", "B"), ("kneeling", "A"), ("kneeling", "B")]
CASES = {
    "A": {1: "LE", 2: "HE", 3: "LE+Exo", 4: "HE+Exo"},
    "B": {5: "LE Weld", 6: "HE Weld", 7: "LE+Exo Weld", 8: "HE+Exo Weld"},
}


def builtin_text(name: str) -> str:
    return (resources.files("protocols") / name).read_text(encoding="utf-8")


def edit_toi(text: str, index: int, old: str, new: str) -> str:
    """Replace ``old`` by ``new`` inside the ``index``-th ``[[toi]]`` block (must occur)."""
    head, *blocks = text.split("[[toi]]")
    assert old in blocks[index], f"{old!r} not in toi[{index}]"
    blocks[index] = blocks[index].replace(old, new, 1)
    return "[[toi]]".join([head, *blocks])


def edit_head(text: str, old: str, new: str) -> str:
    head, rest = text.split("[[toi]]", 1)
    assert old in head
    return head.replace(old, new, 1) + "[[toi]]" + rest


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def protocol_with(n: int, tmp_path: Path, *, randomize: str = "within-protocol",
                  first_id: int = 1, letter: str = "A") -> Protocol:
    """A minimal valid stance protocol with ``n`` TOIs."""
    blocks = [
        f"""[[toi]]
id = {first_id + i}
case = "C{i}"
elevation = "LE"
scene = "balance"
task = "none"
duration_s = 60
countdown_s = 5
devices = ["forceplate", "vr", "exo"]
instructions = ["Stand still."]
[toi.exo]
mode = "off"
torque_limit_nm = 35
"""
        for i in range(n)
    ]
    text = (f'id = "test_{n}"\ngait = "stance"\nprotocol = "{letter}"\ntitle = "t"\n'
            f'randomize = "{randomize}"\n[rest]\nbetween_trials_s = 120\n' + "\n".join(blocks))
    return load_file(write(tmp_path, f"p{n}{letter}.toml", text))


# =========================================================================== built-in files
@pytest.mark.parametrize(("gait", "letter"), BUILTINS)
def test_builtin_protocols_load_with_the_papers_conditions(gait: str, letter: str) -> None:
    p = load_builtin(gait, letter)
    assert (p.id, p.gait, p.letter) == (f"{gait}_{letter}", gait, letter)
    assert p.randomize == "within-protocol"
    assert p.rest.between_trials_s == (300.0 if letter == "A" else 600.0)
    assert {t.id: t.case for t in p.trials} == CASES[letter]
    assert len(p.sha256) == 64
    assist = "stiffness" if gait == "stance" else "pd_gravity"
    for t in p.trials:
        assert t.duration_s == 60.0 and t.countdown_s == 5.0
        assert t.elevation == ("LE" if "LE" in t.case else "HE")
        assert t.exo.mode == (assist if "Exo" in t.case else "off")
        assert t.exo.torque_limit_nm == 35.0
        assert set(t.devices) == set(DEVICE_NAMES)
        assert t.instructions and all(s.endswith(".") for s in t.instructions)
        if letter == "B":
            assert (t.scene, t.task, t.workpiece) == ("welding", "welding", "butt_straight")
        else:
            assert (t.scene, t.task, t.workpiece) == ("balance", "none", None)
        if t.exo.mode == "stiffness":
            assert t.exo.gains() == {"k_r_nm_per_rad": 50.0}
        if t.exo.mode == "pd_gravity":
            assert t.exo.gains() == {"k_p_nm_per_rad": 40.0, "k_d_nm_s_per_rad": 2.0,
                                     "gamma": 0.5}
    assert p.trial(p.toi_ids[0]) is p.trials[0]
    with pytest.raises(KeyError):
        p.trial(99)


def test_builtin_letter_is_case_insensitive_and_unknowns_are_errors() -> None:
    assert load_builtin("stance", "a") == load_builtin("stance", "A")
    with pytest.raises(ProtocolError, match=r"^gait: 'walking' is not one of stance, kneeling"):
        load_builtin("walking", "A")
    with pytest.raises(ProtocolError, match=r"^protocol: 'C' is not one of A, B$"):
        load_builtin("stance", "C")


def test_builtin_questionnaires() -> None:
    pre = load_questionnaires("pre")
    assert pre.phase == "pre"
    assert [q.id for q in pre.questionnaires] == ["jgf", "ca"]
    jgf, ca = pre.questionnaires
    assert jgf.placeholder and ca.placeholder
    assert "Geer" in jgf.source and "Cohen" in ca.source
    assert all(it.scale.kind == "likert" and it.scale.points == 5 for it in jgf.items + ca.items)
    assert {it.subscale for it in ca.items} == {"anxiety", "avoidance"}
    assert ca.score({it.id: 2 for it in ca.items}) == {"anxiety": 16, "avoidance": 16}
    assert jgf.score({it.id: 5 for it in jgf.items}) == {"fear": 5 * len(jgf.items)}
    with pytest.raises(ValueError, match="unanswered"):
        jgf.score({})
    with pytest.raises(ValueError, match=r"6 is not in 1\.\.5"):
        jgf.score({it.id: 6 for it in jgf.items})
    post = load_questionnaires("post")
    assert [q.id for q in post.questionnaires] == ["vr", "procedure", "exo", "conditions"]
    likert = [it for q in post.questionnaires for it in q.items if it.scale.kind == "likert"]
    assert likert and all(it.scale.points == 5 for it in likert)
    conditions = post.questionnaire("conditions")
    assert conditions.item("cog_stressful").scale.labels == ("LE", "HE", "LE+Exo", "HE+Exo")
    assert post.questionnaire("exo").item("exo_comfort").scale.id == "agree5"


def test_load_definition_tells_the_kinds_apart(tmp_path: Path) -> None:
    p = write(tmp_path, "stance_A.toml", builtin_text("stance_A.toml"))
    q = write(tmp_path, "pre.toml", builtin_text("questionnaires/pre.toml"))
    assert isinstance(load_definition(p), Protocol)
    assert load_definition(q).phase == "pre"
    assert load_questionnaire_file(q) == load_definition(q)
    with pytest.raises(ProtocolError, match="questionnaire file, not a protocol"):
        load_file(q)
    with pytest.raises(ProtocolError, match="protocol file, not a questionnaire"):
        load_questionnaire_file(p)
    with pytest.raises(ProtocolError, match="neither a protocol"):
        load_definition(write(tmp_path, "empty.toml", "title = 'x'\n"))


# =========================================================================== validation errors
def _a(i: int, old: str, new: str) -> Callable[[str], str]:
    return lambda text: edit_toi(text, i, old, new)


def _head(old: str, new: str) -> Callable[[str], str]:
    return lambda text: edit_head(text, old, new)


INVALID = [
    ("stance_A.toml", _a(2, 'elevation = "LE"', 'elevation = "XE"'),
     "toi[2].elevation: 'XE' is not one of LE, HE"),
    ("stance_A.toml", _a(3, "id = 4", "id = 1"), "toi[3].id: 1 is already the id of toi[0]"),
    ("stance_A.toml", _a(3, 'case = "HE+Exo"', 'case = "LE"'),
     "toi[3].case: 'LE' is already the case of toi[0]"),
    ("stance_A.toml", _a(1, "duration_s = 60.0", "duration_s = -5"),
     "toi[1].duration_s: -5 is not > 0"),
    ("stance_A.toml", _a(1, "duration_s = 60.0", "duration_s = 0"),
     "toi[1].duration_s: 0 is not > 0"),
    ("stance_A.toml", _a(0, "countdown_s = 5.0", "countdown_s = -1"),
     "toi[0].countdown_s: -1 is not >= 0"),
    ("stance_A.toml", _a(0, "duration_s = 60.0", 'duration_s = "sixty"'),
     "toi[0].duration_s: expected a number, got a string 'sixty'"),
    ("stance_A.toml", _a(0, "duration_s = 60.0", "duration_s = true"),
     "toi[0].duration_s: expected a number, got a boolean true"),
    ("stance_A.toml", _a(0, "duration_s = 60.0", "duration_s = nan"),
     "toi[0].duration_s: nan is not a finite number"),
    ("stance_A.toml", _a(2, 'mode = "stiffness"', 'mode = "pd_gravity"'),
     "toi[2].exo.mode: 'pd_gravity' is not allowed for gait stance (allowed: off, stiffness)"),
    ("kneeling_A.toml", _a(2, 'mode = "pd_gravity"', 'mode = "stiffness"'),
     "toi[2].exo.mode: 'stiffness' is not allowed for gait kneeling (allowed: off, pd_gravity)"),
    ("stance_A.toml", _a(2, 'mode = "stiffness"', 'mode = "turbo"'),
     "toi[2].exo.mode: 'turbo' is not one of off, stiffness, pd_gravity"),
    ("stance_A.toml", _a(2, "torque_limit_nm = 35.0", "torque_limit_nm = 50"),
     "toi[2].exo.torque_limit_nm: 50 is not in (0, 35]"),
    ("stance_A.toml", _a(0, "torque_limit_nm = 35.0", "torque_limit_nm = 0"),
     "toi[0].exo.torque_limit_nm: 0 is not in (0, 35]"),
    ("stance_A.toml", _a(2, "k_r_nm_per_rad = 50.0", "k_r_nm_per_rad = 500"),
     "toi[2].exo.k_r_nm_per_rad: 500 is not in (0, 200]"),
    ("stance_A.toml", _a(2, "k_r_nm_per_rad = 50.0\n", ""),
     "toi[2].exo.k_r_nm_per_rad: required with mode 'stiffness'"),
    ("stance_A.toml", _a(0, "torque_limit_nm = 35.0", "torque_limit_nm = 35.0\nk_r_nm_per_rad = 5"),
     "toi[0].exo.k_r_nm_per_rad: not used with mode 'off' (remove it)"),
    ("stance_A.toml", _a(2, "k_r_nm_per_rad = 50.0", "k_r_nm_per_rad = 50.0\ngamma = 0.5"),
     "toi[2].exo.gamma: not used with mode 'stiffness' (remove it)"),
    ("kneeling_A.toml", _a(2, "gamma = 0.5", "gamma = 1.0"),
     "toi[2].exo.gamma: 1 is not in (0, 1)"),
    ("kneeling_A.toml", _a(3, "k_d_nm_s_per_rad = 2.0", "k_d_nm_s_per_rad = 20"),
     "toi[3].exo.k_d_nm_s_per_rad: 20 is not in [0, 10]"),
    ("stance_B.toml", _a(0, 'workpiece = "butt_straight"\n', ""),
     "toi[0].workpiece: required when task is 'welding' (one of butt_straight, fillet_l, "
     "arc_curved)"),
    ("stance_B.toml", _a(1, 'workpiece = "butt_straight"', 'workpiece = "tee"'),
     "toi[1].workpiece: 'tee' is not one of butt_straight, fillet_l, arc_curved"),
    ("stance_B.toml", _a(1, 'scene = "welding"', 'scene = "balance"'),
     "toi[1].scene: 'balance' cannot host task 'welding' (use scene 'welding')"),
    ("stance_A.toml", _a(0, 'task = "none"', 'task = "none"\nworkpiece = "fillet_l"'),
     "toi[0].workpiece: 'fillet_l' given but task is 'none' (a workpiece is only used when "
     "task is 'welding')"),
    ("stance_A.toml", _a(0, 'case = "LE"\n', ""), "toi[0].case: required key is missing"),
    ("stance_A.toml", _a(0, '"vr"]', '"vr", "eeg"]'),
     "toi[0].devices[5]: 'eeg' is not one of forceplate, imu, heart, exo, vr"),
    ("stance_A.toml", _a(0, '"vr"]', '"vr", "imu"]'), "toi[0].devices[5]: 'imu' is listed twice"),
    ("stance_A.toml", _a(2, '"exo", ', ""),
     "toi[2].devices: 'exo' is required when the exoskeleton mode is 'stiffness'"),
    ("stance_A.toml", _a(0, ', "vr"]', "]"),
     "toi[0].devices: 'vr' is required (the VR scene sets the condition)"),
    ("stance_A.toml", _a(0, "instructions = [", "instructions = [\n    '',"),
     "toi[0].instructions[0]: must not be empty"),
    ("stance_A.toml", _head('randomize = "within-protocol"', 'randomize = "shuffle"'),
     "randomize: 'shuffle' is not one of within-protocol, fixed"),
    ("stance_A.toml", _head("between_trials_s = 300.0", "between_trials_s = -300"),
     "rest.between_trials_s: -300 is not >= 0"),
    ("stance_A.toml", _head('gait = "stance"', 'gait = "walking"'),
     "gait: 'walking' is not one of stance, kneeling"),
    ("stance_A.toml", _head("schema_version = 1", "schema_version = 2"),
     "schema_version: 2 is not supported (this exolab reads 1)"),
]


@pytest.mark.parametrize(("name", "edit", "expected"), INVALID,
                         ids=[case[2].split(":")[0] + f"-{i}" for i, case in enumerate(INVALID)])
def test_invalid_protocol_gives_one_line_error(tmp_path: Path, name: str,
                                               edit: Callable[[str], str], expected: str) -> None:
    path = write(tmp_path, name, edit(builtin_text(name)))
    with pytest.raises(ProtocolError) as info:
        load_file(path)
    message = str(info.value)
    assert message == f"{path}: {expected}"
    assert "\n" not in message
    assert info.value.file == str(path)


def test_unknown_key_names_the_known_ones(tmp_path: Path) -> None:
    path = write(tmp_path, "stance_A.toml",
                 edit_toi(builtin_text("stance_A.toml"), 0, 'elevation = "LE"',
                          'elevaton = "LE"\nelevation = "LE"'))
    with pytest.raises(ProtocolError, match=r"toi\[0\]\.elevaton: unknown key \(expected one "
                                            r"of: case, countdown_s, devices, "):
        load_file(path)


def test_toml_syntax_and_read_errors(tmp_path: Path) -> None:
    path = write(tmp_path, "bad.toml", 'id = "x"\ngait = \n')
    with pytest.raises(ProtocolError, match=r"bad\.toml: invalid TOML: .*line 2"):
        load_file(path)
    with pytest.raises(ProtocolError, match="cannot read the file"):
        load_file(tmp_path / "missing.toml")
    (tmp_path / "latin1.toml").write_bytes(b'title = "\xe9"\n')
    with pytest.raises(ProtocolError, match="not UTF-8"):
        load_file(tmp_path / "latin1.toml")


QUESTIONNAIRE_INVALID = [
    ('scale = "jgf_fear5"', 'scale = "fear7"',
     "questionnaire[0].item[0].scale: 'fear7' is not one of jgf_fear5, ca_anxiety5, "
     "ca_avoidance5"),
    ('id = "jgf_02"', 'id = "jgf_01"',
     "questionnaire[0].item[1].id: 'jgf_01' is already the id of questionnaire[0].item[0]"),
    ('labels = ["none", "a little", "some", "much", "very much"]', 'labels = ["only"]',
     "scales.jgf_fear5.labels: 1 labels: a likert scale needs 2 to 11"),
    ("placeholder = true", 'placeholder = "yes"',
     "questionnaire[0].placeholder: expected true or false, got a string 'yes'"),
    ('phase = "pre"', 'phase = "during"', "phase: 'during' is not one of pre, post"),
    ('id = "jgf_03"', 'id = "jgf 03"',
     "questionnaire[0].item[2].id: 'jgf 03' must use only letters, digits, _ and -"),
]


@pytest.mark.parametrize(("old", "new", "expected"), QUESTIONNAIRE_INVALID)
def test_invalid_questionnaire_gives_one_line_error(tmp_path: Path, old: str, new: str,
                                                    expected: str) -> None:
    text = builtin_text("questionnaires/pre.toml")
    assert old in text
    path = write(tmp_path, "pre.toml", text.replace(old, new, 1))
    with pytest.raises(ProtocolError) as info:
        load_questionnaire_file(path)
    assert str(info.value) == f"{path}: {expected}"


def test_modes_by_gait_cover_the_papers_laws() -> None:
    assert MODES_BY_GAIT == {"stance": ("off", "stiffness"), "kneeling": ("off", "pd_gravity")}


# =========================================================================== schedules
def test_seed_derivation_is_the_documented_one() -> None:
    text = "exolab-toi-order/v1:42:S01:stance_A"
    expected = int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big")
    assert derive_seed(42, "S01", "stance_A") == expected
    ids = [1, 2, 3, 4]
    random.Random(expected).shuffle(ids)
    assert random_order(load_builtin("stance", "A"), 42, "S01") == tuple(ids)


def test_same_seed_same_order_different_seeds_and_subjects_differ() -> None:
    a = subject_schedule("S01", "stance", "A,B", seed=42)
    assert a == subject_schedule("S01", "stance", "A,B", seed=42)
    proto = load_builtin("stance", "A")
    by_seed = {random_order(proto, seed, "S01") for seed in range(20)}
    by_subject = {random_order(proto, 42, f"S{k:02d}") for k in range(1, 21)}
    assert len(by_seed) > 5 and len(by_subject) > 5
    kneel = load_builtin("kneeling", "A")
    assert any(random_order(proto, s, "S01") != random_order(kneel, s, "S01") for s in range(5))


def test_every_permutation_appears_over_500_seeds() -> None:
    proto = load_builtin("stance", "B")
    counts: dict[tuple[int, ...], int] = {}
    for seed in range(500):
        order = random_order(proto, seed, "S07")
        counts[order] = counts.get(order, 0) + 1
    assert set(counts) == set(itertools.permutations((5, 6, 7, 8)))
    expected = 500 / 24
    chi2 = sum((c - expected) ** 2 / expected for c in counts.values())
    assert chi2 < 49.7  # 99.9 % quantile of chi-square with 23 degrees of freedom


def test_rests_offsets_and_total_duration() -> None:
    s = subject_schedule("S01", "stance", "A,B", seed=3)
    assert [t.protocol for t in s.trials] == ["A"] * 4 + ["B"] * 4
    assert [t.rest_after_s for t in s.trials] == [300.0] * 3 + [600.0] + [600.0] * 3 + [0.0]
    clock = 0.0
    for t in s.trials:
        assert t.start_offset_s == clock
        clock = t.end_s + t.rest_after_s
    assert s.total_s == 8 * 65 + 3 * 300 + 600 + 3 * 600 == 3820
    assert s.trial_time_s == 520 and s.rest_time_s == 3300
    assert [t.index for t in s.trials] == list(range(1, 9))

    reverse = subject_schedule("S01", "kneeling", "B,A", seed=3)
    assert [t.protocol for t in reverse.trials] == ["B"] * 4 + ["A"] * 4
    assert [t.rest_after_s for t in reverse.trials] == [600.0] * 4 + [300.0] * 3 + [0.0]
    only_a = subject_schedule("S02", "stance", "A", seed=3)
    assert only_a.total_s == 4 * 65 + 3 * 300
    assert only_a.trials[-1].rest_after_s == 0.0


def test_fixed_rule_keeps_file_order(tmp_path: Path) -> None:
    proto = protocol_with(4, tmp_path, randomize="fixed")
    assert all(random_order(proto, seed, "S01") == (1, 2, 3, 4) for seed in range(10))


def test_schedule_json_round_trip() -> None:
    s = subject_schedule("S05", "kneeling", "A,B", seed=11)
    data = json.loads(s.to_json())
    assert data["schema"] == "exolab.schedule/1"
    assert data["total_s"] == s.total_s
    assert data["protocols"][0]["sha256"] == load_builtin("kneeling", "A").sha256
    assert Schedule.from_json(s.to_json()) == s
    assert Schedule.from_dict(s.to_dict()) == s
    welding = [t for t in data["trials"] if t["task"] == "welding"]
    assert {t["workpiece"] for t in welding} == {"butt_straight"}


@pytest.mark.parametrize(("mutate", "message"), [
    (lambda d: d.update(total_s=1.0), "total_s: 1 is not the sum of the slots"),
    (lambda d: d.update(subject="Jane Doe"), "subject: subject id 'Jane Doe' is not a pseudonym"),
    (lambda d: d.update(schema="other/1"), "schema: 'other/1' is not"),
    (lambda d: d.update(extra=1), "extra: unknown key"),
    (lambda d: d["trials"][2].update(start_offset_s=5.0), "trials[2].start_offset_s: 5 does not"),
    (lambda d: d["trials"][1].update(exo_mode="max"), "trials[1].exo_mode: 'max' is not one of"),
])
def test_schedule_from_dict_rejects_tampering(mutate: Callable[[dict], None], message: str
                                              ) -> None:
    data = subject_schedule("S05", "stance", "A,B", seed=1).to_dict()
    mutate(data)
    with pytest.raises(ProtocolError) as info:
        Schedule.from_dict(data)
    assert str(info.value).startswith(f"schedule: {message}")


def test_schedule_rejects_bad_protocol_sets_and_seeds(tmp_path: Path) -> None:
    a, b = load_builtin("stance", "A"), load_builtin("kneeling", "B")
    with pytest.raises(ProtocolError, match="mixes gaits kneeling, stance"):
        build_schedule("S01", [a, b], seed=1)
    with pytest.raises(ProtocolError, match="protocol A is listed twice"):
        build_schedule("S01", [a, a], seed=1)
    other = protocol_with(2, tmp_path, letter="B")
    with pytest.raises(ProtocolError, match="TOI 1 is in both stance_A and test_2"):
        build_schedule("S01", [a, other], seed=1)
    with pytest.raises(ProtocolError, match="-1 is not a non-negative integer"):
        build_schedule("S01", [a], seed=-1)
    with pytest.raises(ProtocolError, match="is not a permutation"):
        build_schedule("S01", [a], seed=1, toi_orders={"A": [1, 2, 3]})
    with pytest.raises(ProtocolError, match="needs the study's subject list"):
        build_schedule("S01", [a], seed=1, order="latin")


# =========================================================================== pseudonyms
@pytest.mark.parametrize("bad", ["Alice", "alice smith", "S1", "S0001", "s01", "S01 ", "",
                                 "1990-01-31", "31.01.1990", "19900131"])
def test_non_pseudonyms_are_refused(bad: str) -> None:
    with pytest.raises(ProtocolError, match="pseudonym"):
        check_subject_id(bad)


def test_pseudonyms_ranges_files_and_custom_patterns(tmp_path: Path) -> None:
    assert check_subject_id("S01") == "S01" and check_subject_id("S123") == "S123"
    assert parse_subject_list("S01..S03, S10") == ("S01", "S02", "S03", "S10")
    assert parse_subject_list("S08..10") == ("S08", "S09", "S10")
    assert check_subject_id("P-0042", r"^P-\d{4}$") == "P-0042"
    with pytest.raises(ProtocolError, match="looks like a date"):
        check_subject_id("1990-01-31", r".*")
    with pytest.raises(ProtocolError, match="not a valid regular expression"):
        check_subject_id("S01", "(")
    with pytest.raises(ProtocolError, match="listed twice"):
        parse_subject_list("S01,S01")
    with pytest.raises(ProtocolError, match="runs backwards"):
        parse_subject_list("S05..S01")
    good = write(tmp_path, "ok.txt", "# study X\nS01\n\nS02  # second\n")
    assert read_subject_file(good) == ("S01", "S02")
    bad = write(tmp_path, "bad.txt", "S01\nS02\nMax Mustermann\n")
    with pytest.raises(ProtocolError) as info:
        read_subject_file(bad)
    assert str(info.value).startswith(f"{bad}: line 3: subject id 'Max Mustermann' is not")


# =========================================================================== Latin squares
def _is_latin(square: tuple[tuple[int, ...], ...], n: int) -> bool:
    symbols = set(range(n))
    return (all(set(row) == symbols for row in square)
            and all({row[c] for row in square} == symbols for c in range(n)))


def _pair_counts(rows: tuple[tuple[int, ...], ...]) -> dict[tuple[int, int], int]:
    counts: dict[tuple[int, int], int] = {}
    for row in rows:
        for a, b in itertools.pairwise(row):
            counts[(a, b)] = counts.get((a, b), 0) + 1
    return counts


@pytest.mark.parametrize("n", [2, 4, 6, 8])
def test_williams_even_n_one_square_each_pair_once(n: int) -> None:
    rows = williams_rows(n)
    assert len(rows) == n == rows_per_square(n)
    assert _is_latin(rows, n)
    counts = _pair_counts(rows)
    assert len(counts) == n * (n - 1) and set(counts.values()) == {1}


@pytest.mark.parametrize("n", [3, 5, 7])
def test_williams_odd_n_two_squares_each_pair_twice(n: int) -> None:
    rows = williams_rows(n)
    assert len(rows) == 2 * n == rows_per_square(n)
    first, second = rows[:n], rows[n:]
    assert _is_latin(first, n) and _is_latin(second, n)
    assert set(_pair_counts(first).values()) != {1}  # one square alone is not balanced
    counts = _pair_counts(rows)
    assert len(counts) == n * (n - 1) and set(counts.values()) == {2}


def test_williams_four_is_the_textbook_square() -> None:
    assert williams_rows(4) == ((0, 1, 3, 2), (1, 2, 0, 3), (2, 3, 1, 0), (3, 0, 2, 1))


@pytest.mark.parametrize("count", [4, 8, 12])
def test_study_plan_latin_is_balanced_for_multiples_of_the_square(count: int) -> None:
    subjects = [f"S{k:02d}" for k in range(1, count + 1)]
    plan = study_plan(subjects, "stance", "A,B", seed=5)
    assert plan.balanced
    for report in plan.balance:
        assert report.complete_squares
        assert set(c for v in report.position_counts.values() for c in v) == {count // 4}
        assert set(report.carryover_counts.values()) == {count // 4}
    assert [s.subject for s in plan.schedules] == subjects
    assert all(s.order == "latin" for s in plan.schedules)


def test_study_plan_incomplete_square_is_reported_unbalanced() -> None:
    plan = study_plan([f"S{k:02d}" for k in range(1, 11)], "kneeling", "A,B", seed=5)
    assert not plan.balanced
    assert all(not r.complete_squares for r in plan.balance)
    assert "10 subjects is not a multiple of the square size 4" in plan.balance[0].summary()


@pytest.mark.parametrize(("n", "count"), [(3, 6), (3, 12), (5, 10)])
def test_study_plan_odd_condition_counts(tmp_path: Path, n: int, count: int) -> None:
    proto = protocol_with(n, tmp_path)
    plan = study_plan([f"S{k:02d}" for k in range(1, count + 1)], "stance", seed=9,
                      definitions=[proto])
    (report,) = plan.balance
    assert report.square_rows == 2 * n
    assert plan.balanced


def test_latin_assignment_is_stable_and_seeded() -> None:
    subjects = [f"S{k:02d}" for k in range(1, 9)]
    plan = study_plan(subjects, "stance", seed=5)
    longer = study_plan([*subjects, "S09", "S10"], "stance", seed=5)
    assert longer.schedules[:8] == plan.schedules
    other = study_plan(subjects, "stance", seed=6)
    assert [s.protocols for s in other.schedules] != [s.protocols for s in plan.schedules]
    assert all(s.protocols[0].latin_row is not None for s in plan.schedules)
    assert plan.schedule("S03").subject == "S03"
    data = json.loads(json.dumps(plan.to_dict()))
    assert data["balanced"] is True and len(data["schedules"]) == 8
    assert Schedule.from_dict(data["schedules"][2]) == plan.schedules[2]


def test_random_study_plan_is_checked_too() -> None:
    plan = study_plan([f"S{k:02d}" for k in range(1, 13)], "stance", seed=5, order="random")
    assert all(s.order == "random" for s in plan.schedules)
    assert plan.schedules[0] == subject_schedule("S01", "stance", seed=5)
    assert len(plan.balance) == 2


def test_check_balance_counts() -> None:
    report = check_balance("A", (1, 2), [(1, 2), (2, 1)])
    assert report.position_counts == {1: (1, 1), 2: (1, 1)}
    assert report.carryover_counts == {(1, 2): 1, (2, 1): 1}
    assert report.positions_balanced and report.carryover_balanced
    lopsided = check_balance("A", (1, 2), [(1, 2), (1, 2)])
    assert not lopsided.positions_balanced and not lopsided.carryover_balanced
    with pytest.raises(ValueError, match="not a permutation"):
        check_balance("A", (1, 2), [(1, 1)])


def test_protocols_imports_only_scenes_spec() -> None:
    root = Path(resources.files("protocols"))  # type: ignore[arg-type]
    ours = {"biomech", "devices", "replay", "runtime"}
    for path in root.glob("*.py"):
        for line in path.read_text(encoding="utf-8").splitlines():
            match = re.match(r"\s*(?:from|import)\s+([a-z_]+)", line)
            if match:
                assert match[1] not in ours, f"{path.name}: {line.strip()}"
