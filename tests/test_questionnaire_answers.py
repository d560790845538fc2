"""Administering the questionnaires: simulated, from a file, at the console; bad answers."""

from __future__ import annotations

import json

import pytest

from protocols import load_questionnaires
from runtime.questionnaires import AnswersError, administer, console_ask, load_answers


def _likert_ids(qset):
    return [it.id for q in qset.questionnaires for it in q.items if it.scale.kind == "likert"]


def test_simulated_answers_are_seeded_and_scored() -> None:
    pre = load_questionnaires("pre")
    a = administer(pre, source="simulated", seed=5)
    b = administer(pre, source="simulated", seed=5)
    c = administer(pre, source="simulated", seed=6)
    assert a == b and a != c
    jgf = pre.questionnaire("jgf")
    assert a["scores"]["jgf"] == jgf.score(a["answers"]["jgf"])
    assert a["source"] == "simulated" and a["placeholder"] is True


def test_answers_from_a_file_with_choice_by_number(tmp_path) -> None:
    pre = load_questionnaires("pre")
    answers = {i: 3 for i in _likert_ids(pre)}
    path = tmp_path / "answers.json"
    path.write_text(json.dumps({"pre": answers}))
    rec = administer(pre, source="file", answers=load_answers(path)["pre"],
                     answers_file=str(path))
    n_jgf = sum(1 for it in pre.questionnaire("jgf").items if it.scale.kind == "likert")
    assert rec["scores"]["jgf"]["fear"] == 3 * n_jgf


def test_bad_answers_name_the_file_and_item(tmp_path) -> None:
    pre = load_questionnaires("pre")
    ids = _likert_ids(pre)
    answers = {i: 3 for i in ids}
    answers[ids[0]] = 9
    with pytest.raises(AnswersError, match=rf"a.json: pre.{ids[0]}: 9 is not an integer"):
        administer(pre, source="file", answers=answers, answers_file="a.json")
    del answers[ids[0]]
    with pytest.raises(AnswersError, match=rf"pre.{ids[0]}: unanswered"):
        administer(pre, source="file", answers=answers, answers_file="a.json")
    answers[ids[0]] = 1
    answers["nope"] = 1
    with pytest.raises(AnswersError, match="unknown item"):
        administer(pre, source="file", answers=answers, answers_file="a.json")
    bad = tmp_path / "b.json"
    bad.write_text("{not json")
    with pytest.raises(AnswersError, match=r"b\.json: not JSON"):
        load_answers(bad)


def test_console_asks_every_item_until_valid() -> None:
    post = load_questionnaires("post")
    replies = iter([7, 2] + [1] * 500)  # first answer out of range, then valid
    said: list[str] = []

    def prompt(text, type=None, default=None, show_default=True):
        return "ok" if type is None else next(replies)

    rec = administer(post, source="operator", ask=console_ask(said.append, prompt))
    first = post.questionnaires[0].items[0]
    assert rec["answers"][post.questionnaires[0].id][first.id] in (2, first.scale.labels[1])
    assert any("answer 1.." in s for s in said)


def test_run_refuses_a_bad_answers_file_before_starting(tmp_path) -> None:
    from click.testing import CliRunner

    from runtime.cli import cli

    bad = tmp_path / "answers.json"
    bad.write_text('{"during": {}}')
    res = CliRunner().invoke(cli, ["run", "--twin", "--subject", "S01", "--yes", "--out",
                                   str(tmp_path / "s"), "--answers", str(bad)])
    assert res.exit_code == 2
    assert "answers.json: unknown phase(s) during" in res.output
    assert not (tmp_path / "s").exists()
