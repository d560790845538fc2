"""Administer the pre- and post-session questionnaires and record the answers as a marker.

Where the answers come from (one ``source`` per phase, recorded with them):

* ``operator``: asked item by item at the console (Likert 1..n with the scale's labels, a
  choice by number, free text), the default of an attended session;
* ``file``: ``--answers FILE.json``, ``{"pre": {"<item id>": value, ...}, "post": {...}}``
  (Likert values 1..n, choice values a label or its 1-based number, text as text), validated
  with one-line errors naming the file and item;
* ``simulated``: dry runs on twins without a file draw answers from a seeded generator (the
  session's seed), so the replay's questionnaire table has data; flagged as simulated;
* ``not_administered``: an unattended session on real devices without a file.

The marker (``kind = "questionnaire"``) holds ``phase``, ``source``, the questionnaire-set
hash, every answer by item id and the per-instrument subscale sums
(:meth:`protocols.model.Questionnaire.score`).
"""

from __future__ import annotations

import json
import random
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from protocols.model import Item, QuestionnaireSet

Ask = Callable[[str, Item], Any]


class AnswersError(ValueError):
    """An answers file problem: ``<file>: <phase>.<item>: <message>``."""


def load_answers(path: Path) -> dict[str, dict[str, Any]]:
    """Read an answers file (see the module docstring); raises :class:`AnswersError`."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise AnswersError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise AnswersError(f"{path}: not JSON: {exc}") from None
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise AnswersError(f"{path}: expected {{\"pre\": {{item: value}}, \"post\": {{...}}}}")
    unknown = set(data) - {"pre", "post"}
    if unknown:
        raise AnswersError(f"{path}: unknown phase(s) {', '.join(sorted(unknown))}")
    return data


def _coerce(item: Item, value: Any, where: str) -> Any:
    scale = item.scale
    if scale.kind == "likert":
        if isinstance(value, bool) or not isinstance(value, int) or \
                not 1 <= value <= scale.points:
            raise AnswersError(f"{where}: {value!r} is not an integer in 1..{scale.points}")
        return value
    if scale.kind == "choice":
        if isinstance(value, int) and not isinstance(value, bool) and \
                1 <= value <= len(scale.labels):
            return scale.labels[value - 1]
        if value in scale.labels:
            return value
        raise AnswersError(f"{where}: {value!r} is not one of {list(scale.labels)}")
    return "" if value is None else str(value)


def _simulated(item: Item, rng: random.Random) -> Any:
    scale = item.scale
    if scale.kind == "likert":
        return rng.randint(1, scale.points)
    if scale.kind == "choice":
        return rng.choice(list(scale.labels))
    return ""


def administer(qset: QuestionnaireSet, *, source: str, answers: Mapping[str, Any] | None = None,
               answers_file: str = "", seed: int = 0, ask: Ask | None = None
               ) -> dict[str, Any]:
    """Collect one phase's answers; returns the marker fields (without ``kind``)."""
    collected: dict[str, dict[str, Any]] = {}
    rng = random.Random(f"exolab-questionnaire/v1:{seed}:{qset.phase}")
    for q in qset.questionnaires:
        got: dict[str, Any] = {}
        for it in q.items:
            where = f"{answers_file}: {qset.phase}.{it.id}"
            if source == "file":
                if answers is None or it.id not in answers:
                    if it.scale.kind == "text":
                        continue
                    raise AnswersError(f"{where}: unanswered")
                got[it.id] = _coerce(it, answers[it.id], where)
            elif source == "simulated":
                got[it.id] = _simulated(it, rng)
            elif source == "operator":
                assert ask is not None
                got[it.id] = _coerce(it, ask(q.instructions, it), f"console: {it.id}")
        collected[q.id] = got
    if source == "file" and answers is not None:
        known = {it.id for q in qset.questionnaires for it in q.items}
        extra = sorted(set(answers) - known)
        if extra:
            raise AnswersError(f"{answers_file}: {qset.phase}: unknown item(s) "
                               f"{', '.join(extra)}")
    scores = {}
    if source != "not_administered":
        for q in qset.questionnaires:
            if q.scoring == "sum":
                likert = {k: v for k, v in collected[q.id].items()
                          if q.item(k).scale.kind == "likert"}
                scores[q.id] = q.score(likert)
    return {"phase": qset.phase, "source": source, "sha256": qset.sha256,
            "placeholder": any(q.placeholder for q in qset.questionnaires),
            "answers": collected if source != "not_administered" else {}, "scores": scores}


def console_ask(echo: Callable[[str], None], prompt: Callable[..., Any]) -> Ask:
    """An :data:`Ask` for the console: shows the scale and reads one valid answer."""
    shown: set[str] = set()

    def ask(instructions: str, item: Item) -> Any:
        if instructions and instructions not in shown:
            echo(instructions)
            shown.add(instructions)
        scale = item.scale
        if scale.kind == "text":
            return prompt(f"{item.text}", default="", show_default=False)
        options = "  ".join(f"{i}={label}" for i, label in enumerate(scale.labels, start=1))
        echo(f"  {options}")
        while True:
            value = prompt(f"{item.text}", type=int)
            if 1 <= value <= len(scale.labels):
                return value
            echo(f"  answer 1..{len(scale.labels)}")

    return ask
