"""Questionnaire TOML (parsed into a dict) -> validated :class:`~protocols.model.QuestionnaireSet`.

A file holds the instruments of one phase (``pre`` or ``post``): named response scales under
``[scales.<id>]`` and one ``[[questionnaire]]`` per instrument with its ``[[questionnaire.item]]``
entries. See ``protocols/README.md``.
"""

from __future__ import annotations

import re
from typing import Any

from ._fields import Node
from .model import (
    QUESTIONNAIRE_PHASES,
    SCALE_KINDS,
    Item,
    Questionnaire,
    QuestionnaireSet,
    Scale,
)
from .parse_protocol import check_schema_version

ID_RE = re.compile(r"^[A-Za-z0-9_\-]+$")
LIKERT_POINTS = (2, 11)
"""Smallest and largest number of Likert points accepted."""


def checked_id(node: Node, key: str = "id") -> str:
    """An id of letters, digits, ``_`` and ``-`` (it becomes a key of recorded answers)."""
    value = node.text(key)
    if not ID_RE.match(value):
        raise node.error(key, f"{value!r} must use only letters, digits, _ and -")
    return value


def parse_questionnaires(data: dict[str, Any], file: str, *, sha256: str = ""
                         ) -> QuestionnaireSet:
    """Validate a parsed questionnaire file and build the :class:`QuestionnaireSet`."""
    root = Node(data, file)
    version = check_schema_version(root)
    phase = root.text("phase", choices=QUESTIONNAIRE_PHASES)
    title = root.text("title")
    scales = parse_scales(root.table("scales"))
    questionnaires = tuple(parse_questionnaire(node, scales) for node in root.tables(
        "questionnaire"))
    root.finish()
    check_unique_ids(root, questionnaires)
    return QuestionnaireSet(phase=phase, title=title, scales=tuple(scales.values()),
                            questionnaires=questionnaires, sha256=sha256, source_file=file,
                            schema_version=version)


def parse_scales(node: Node) -> dict[str, Scale]:
    """``[scales.<id>]`` tables: kind and labels."""
    if not node.data:
        raise node.error(None, "define at least one response scale")
    scales: dict[str, Scale] = {}
    for scale_id in node.data:
        sub = node.table(scale_id)
        if not ID_RE.match(scale_id):
            raise node.error(scale_id, f"{scale_id!r} must use only letters, digits, _ and -")
        kind = sub.text("kind", choices=SCALE_KINDS)
        labels: tuple[str, ...] = ()
        if kind == "text":
            if sub.has("labels"):
                raise sub.error("labels", "a free-text scale has no labels")
        else:
            labels = sub.texts("labels", unique=True)
            low, high = LIKERT_POINTS if kind == "likert" else (2, 100)
            if not low <= len(labels) <= high:
                raise sub.error("labels", f"{len(labels)} labels: a {kind} scale needs "
                                          f"{low} to {high}")
        sub.finish()
        scales[scale_id] = Scale(scale_id, kind, labels)
    return scales


def parse_questionnaire(node: Node, scales: dict[str, Scale]) -> Questionnaire:
    """One ``[[questionnaire]]`` with its items."""
    qid = checked_id(node)
    name = node.text("name")
    source = node.text("source")
    placeholder = node.boolean("placeholder")
    note = node.text("note", "")
    instructions = node.text("instructions", "")
    scoring = node.text("scoring", choices=("sum", "none"))
    items = tuple(parse_item(sub, scales) for sub in node.tables("item"))
    node.finish()
    if scoring == "sum" and not any(it.scale.kind == "likert" for it in items):
        raise node.error("scoring", "'sum' needs at least one Likert item")
    return Questionnaire(id=qid, name=name, source=source, placeholder=placeholder, note=note,
                         scoring=scoring, items=items, instructions=instructions)


def parse_item(node: Node, scales: dict[str, Scale]) -> Item:
    """One ``[[questionnaire.item]]``: id, text, a defined scale, an optional subscale."""
    item_id = checked_id(node)
    text = node.text("text")
    scale_id = node.text("scale", choices=tuple(scales))
    subscale = node.text("subscale", None)
    node.finish()
    return Item(id=item_id, text=text, scale=scales[scale_id], subscale=subscale)


def check_unique_ids(root: Node, questionnaires: tuple[Questionnaire, ...]) -> None:
    """Questionnaire ids unique; item ids unique across the whole file."""
    seen_q: dict[str, int] = {}
    seen_item: dict[str, str] = {}
    for qi, q in enumerate(questionnaires):
        if q.id in seen_q:
            raise root.error(f"questionnaire[{qi}].id",
                             f"{q.id!r} is already the id of questionnaire[{seen_q[q.id]}]")
        seen_q[q.id] = qi
        for ii, item in enumerate(q.items):
            where = f"questionnaire[{qi}].item[{ii}]"
            if item.id in seen_item:
                raise root.error(f"{where}.id",
                                 f"{item.id!r} is already the id of {seen_item[item.id]}")
            seen_item[item.id] = where
