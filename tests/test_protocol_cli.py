"""Tests of ``exolab protocol`` and ``exolab study`` (runtime.commands.protocol)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from importlib import resources
from pathlib import Path

import click
import pytest
from click.testing import CliRunner, Result

from protocols import Schedule, study_plan, subject_schedule
from runtime.commands import ExolabGroup
from runtime.commands.protocol import PROTOCOL_GROUPS, clock


@click.group(cls=ExolabGroup)
def cli() -> None:
    """The groups under test, registered as runtime.cli will register them."""


for _group in PROTOCOL_GROUPS:
    cli.add_command(_group)


def run(args: Sequence[str]) -> Result:
    return CliRunner().invoke(cli, [str(a) for a in args])


def run_json(args: Sequence[str]) -> dict:
    result = run([*args, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def assert_input_error(result: Result, *fragments: str) -> str:
    """Exit 2, nothing on stdout, one ``exolab: error:`` line naming every fragment."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("exolab: error: ")
    for fragment in fragments:
        assert fragment in lines[0]
    assert "Traceback" not in result.output
    return lines[0]


# =========================================================================== protocol show
def test_show_table() -> None:
    result = run(["protocol", "show", "--subject", "S01", "--gait", "stance", "--seed", "42"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0].startswith("schedule of S01: stance, protocol A then B, order random")
    assert lines[0].endswith("seed 42")
    for header in ("#", "protocol", "TOI", "case", "elevation", "scene/task", "exo mode",
                   "start", "duration", "rest after"):
        assert header in lines[1]
    rows = lines[2:10]
    expected = subject_schedule("S01", "stance", seed=42)
    for row, trial in zip(rows, expected.trials, strict=True):
        cells = row.split()
        assert cells[:3] == [str(trial.index), trial.protocol, str(trial.toi)]
        assert clock(trial.start_offset_s) in row
    assert "welding: butt_straight" in "\n".join(rows[4:])
    assert rows[-1].rstrip().endswith("-")  # no rest after the last trial
    assert lines[10].startswith("total 1:03:40")


def test_show_json_is_the_recordable_schedule() -> None:
    data = run_json(["protocol", "show", "--subject", "S07", "--gait", "kneeling",
                     "--protocols", "b,a", "--seed", "9"])
    schedule = Schedule.from_dict(data)
    assert schedule == subject_schedule("S07", "kneeling", "B,A", seed=9)
    assert [p["letter"] for p in data["protocols"]] == ["B", "A"]


def test_show_latin_uses_the_study_row() -> None:
    data = run_json(["protocol", "show", "--subject", "S03", "--gait", "stance", "--seed", "4",
                     "--order", "latin", "--subjects", "S01..S08"])
    plan = study_plan([f"S{k:02d}" for k in range(1, 9)], "stance", seed=4)
    assert Schedule.from_dict(data) == plan.schedule("S03")
    assert data["order"] == "latin"


def test_show_draws_and_prints_a_seed_when_none_is_given() -> None:
    result = run(["protocol", "show", "--subject", "S01", "--gait", "stance"])
    assert result.exit_code == 0, result.output
    assert "drawn now; pass --seed" in result.stdout.splitlines()[0]
    quiet = run(["protocol", "show", "--subject", "S01", "--gait", "stance", "--json"])
    seed = json.loads(quiet.stdout)["seed"]
    assert f"pass --seed {seed}" in quiet.stderr


@pytest.mark.parametrize(("args", "fragments"), [
    (["--subject", "Max Mustermann"], ("--subject:", "'Max Mustermann' is not a pseudonym",
                                       "never use names or birth dates")),
    (["--subject", "1990-04-01"], ("--subject:", "looks like a date")),
    (["--subject", "S01", "--protocols", "A,C"], ("--protocols: 'C' is not one of A, B",)),
    (["--subject", "S01", "--protocols", "A,A"], ("protocol A is listed twice",)),
    (["--subject", "S01", "--order", "latin"], ("--order latin needs --subjects",)),
    (["--subject", "S01", "--subjects", "S01,S02"], ("--subjects: only with --order latin",)),
    (["--subject", "S09", "--order", "latin", "--subjects", "S01..S04"],
     ("--subject: S09 is not in --subjects",)),
    (["--subject", "S01", "--seed", "-3"], ("--seed",)),
    (["--subject", "S01", "--id-pattern", "("], ("not a valid regular expression",)),
])
def test_show_input_errors(args: list[str], fragments: tuple[str, ...]) -> None:
    result = run(["protocol", "show", "--gait", "stance", "--seed", "1", *args]
                 if "--seed" not in args else ["protocol", "show", "--gait", "stance", *args])
    assert_input_error(result, *fragments)


def test_show_custom_id_pattern() -> None:
    data = run_json(["protocol", "show", "--subject", "P-0001", "--gait", "stance", "--seed",
                     "1", "--id-pattern", r"^P-\d{4}$"])
    assert data["subject"] == "P-0001" and data["id_pattern"] == r"^P-\d{4}$"
    assert Schedule.from_dict(data).subject == "P-0001"


# =========================================================================== protocol validate
def test_validate_builtins() -> None:
    result = run(["protocol", "validate"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert len(lines) == 6 and all(line.startswith("ok  ") for line in lines)
    assert "stance_A" in lines[0] and "placeholder wording" in lines[4]


def test_validate_files_reports_each_and_exits_2(tmp_path: Path) -> None:
    good = tmp_path / "stance_A.toml"
    good.write_text((resources.files("protocols") / "stance_A.toml").read_text())
    bad = tmp_path / "broken.toml"
    bad.write_text(good.read_text().replace('elevation = "HE"', 'elevation = "XE"', 1))
    pre = tmp_path / "pre.toml"
    pre.write_text((resources.files("protocols") / "questionnaires" / "pre.toml").read_text())
    result = run(["protocol", "validate", good, bad, pre])
    assert result.exit_code == 2
    assert result.stdout.splitlines()[0].startswith(f"ok  {good}: protocol stance_A")
    assert result.stdout.splitlines()[1].startswith(f"ok  {pre}: pre questionnaires")
    assert result.stderr.strip() == (f"exolab: error: {bad}: toi[1].elevation: 'XE' is not one "
                                     "of LE, HE")
    data = json.loads(run(["protocol", "validate", good, bad, "--json"]).stdout)
    assert data["ok"] is False
    assert [f["ok"] for f in data["files"]] == [True, False]
    assert run(["protocol", "validate", good]).exit_code == 0


def test_validate_missing_file_is_a_usage_error(tmp_path: Path) -> None:
    assert_input_error(run(["protocol", "validate", tmp_path / "nope.toml"]), "does not exist")


# =========================================================================== study plan
def test_study_plan_table_and_balance() -> None:
    result = run(["study", "plan", "--subjects", "S01..S12", "--gait", "stance", "--seed", "7"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0].startswith("study plan: 12 subjects, stance, protocol A then B, order latin")
    assert lines[1].split() == ["subject", "A", "order", "A", "row", "B", "order", "B", "row",
                                "total"]
    plan = study_plan([f"S{k:02d}" for k in range(1, 13)], "stance", seed=7)
    for line, schedule in zip(lines[2:14], plan.schedules, strict=True):
        a, b = schedule.protocols
        assert line.split() == [schedule.subject, *map(str, a.toi_order), str(a.latin_row),
                                *map(str, b.toi_order), str(b.latin_row), "1:03:40"]
    assert "A: positions balanced (each TOI 3x in each position); carry-over balanced" \
        in result.stdout
    assert lines[-1] == "balanced"


def test_study_plan_unbalanced_count_is_reported() -> None:
    result = run(["study", "plan", "--subjects", "S01..S10", "--gait", "kneeling", "--seed",
                  "7"])
    assert result.exit_code == 0
    assert "10 subjects is not a multiple of the square size 4" in result.stdout
    assert result.stdout.splitlines()[-1].startswith("NOT balanced")


def test_study_plan_json_out_and_subject_file(tmp_path: Path) -> None:
    roster = tmp_path / "subjects.txt"
    roster.write_text("# enrolment order\nS04\nS01\nS02\nS03\n")
    out = tmp_path / "plan.json"
    data = run_json(["study", "plan", "--subjects", roster, "--gait", "stance", "--seed", "3",
                     "--protocols", "A", "--out", out])
    assert data["subjects"] == ["S04", "S01", "S02", "S03"]
    assert data["balanced"] is True
    assert json.loads(out.read_text()) == data
    assert data == json.loads(json.dumps(study_plan(["S04", "S01", "S02", "S03"], "stance",
                                                    "A", seed=3).to_dict()))


def test_study_plan_random_order() -> None:
    data = run_json(["study", "plan", "--subjects", "S01,S02,S03", "--gait", "stance",
                     "--seed", "3", "--order", "random"])
    assert data["order"] == "random" and data["squares"] == {}
    assert Schedule.from_dict(data["schedules"][0]) == subject_schedule("S01", "stance", seed=3)


@pytest.mark.parametrize(("subjects", "fragments"), [
    ("S01,John", ("--subjects:", "'John' is not a pseudonym")),
    ("S01,S01", ("--subjects:", "'S01' is listed twice")),
    ("S01,2001-02-03", ("looks like a date",)),
])
def test_study_plan_refuses_non_pseudonyms(subjects: str, fragments: tuple[str, ...]) -> None:
    result = run(["study", "plan", "--subjects", subjects, "--gait", "stance", "--seed", "1"])
    assert_input_error(result, *fragments)


def test_study_plan_subject_file_with_a_name(tmp_path: Path) -> None:
    roster = tmp_path / "roster.txt"
    roster.write_text("S01\nErika Musterfrau\n")
    result = run(["study", "plan", "--subjects", roster, "--gait", "stance", "--seed", "1"])
    assert_input_error(result, f"--subjects: {roster}: line 2: subject id 'Erika Musterfrau'")


def test_study_plan_needs_a_seed() -> None:
    assert_input_error(run(["study", "plan", "--subjects", "S01", "--gait", "stance"]),
                       "--seed")
