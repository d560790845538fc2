"""JSON Schemas (draft 2020-12) of exolab's wire payloads, with a loader and validators.

Each ``<name>.json`` in this folder has ``$id`` = ``BASE_URI + <name>.json`` and may refer to
its siblings by relative ``$ref`` (``"vr_state.json"``). :func:`bundle_schema` returns a
self-contained copy (the referenced schemas embedded under ``$defs`` with their own
``$id``, the 2020-12 bundling rule), e.g. for an MCAP channel schema.
"""

from __future__ import annotations

import copy
import json
from functools import cache
from pathlib import Path
from typing import Any

from jsonschema import Draft202012Validator
from referencing import Registry, Resource
from referencing.jsonschema import DRAFT202012

SCHEMA_DIR = Path(__file__).resolve().parent
BASE_URI = "https://exolab.example/schemas/"


class PayloadError(ValueError):
    """A payload does not match its schema; ``errors`` lists every problem."""

    def __init__(self, name: str, errors: list[str]) -> None:
        super().__init__(f"{name}: " + "; ".join(errors))
        self.name = name
        self.errors = errors


def schema_names() -> list[str]:
    """Names of every schema in this folder (file stems)."""
    return sorted(p.stem for p in SCHEMA_DIR.glob("*.json"))


@cache
def _raw(name: str) -> dict[str, Any]:
    path = SCHEMA_DIR / f"{name}.json"
    if not path.is_file():
        raise KeyError(f"no schema {name!r}; known: {', '.join(schema_names())}")
    return json.loads(path.read_text(encoding="utf-8"))


def load_schema(name: str) -> dict[str, Any]:
    """The schema ``name`` as stored (a fresh copy; may hold relative ``$ref``)."""
    return copy.deepcopy(_raw(name))


@cache
def _registry() -> Registry:
    resources = [(BASE_URI + f"{n}.json", Resource.from_contents(_raw(n), DRAFT202012))
                 for n in schema_names()]
    return Registry().with_resources(resources)


@cache
def _validator(name: str) -> Draft202012Validator:
    schema = _raw(name)
    Draft202012Validator.check_schema(schema)
    return Draft202012Validator(schema, registry=_registry())


def _refs(node: Any) -> set[str]:
    found: set[str] = set()
    if isinstance(node, dict):
        ref = node.get("$ref")
        if isinstance(ref, str) and ref.endswith(".json") and "/" not in ref:
            found.add(ref[:-5])
        for value in node.values():
            found |= _refs(value)
    elif isinstance(node, list):
        for value in node:
            found |= _refs(value)
    return found


def bundle_schema(name: str) -> dict[str, Any]:
    """A self-contained copy of schema ``name``: every referenced sibling under ``$defs``."""
    schema = load_schema(name)
    todo, done = list(_refs(schema)), {name}
    defs = schema.setdefault("$defs", {})
    while todo:
        ref = todo.pop()
        if ref in done:
            continue
        done.add(ref)
        sub = load_schema(ref)
        sub.pop("$schema", None)
        defs[ref] = sub
        todo.extend(_refs(sub))
    if not defs:
        del schema["$defs"]
    return schema


def errors(name: str, payload: Any) -> list[str]:
    """Every schema violation of ``payload`` as ``"<json path>: <message>"`` (empty if valid)."""
    out = []
    for err in sorted(_validator(name).iter_errors(payload), key=lambda e: list(e.path)):
        path = "$" + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err.path)
        out.append(f"{path}: {err.message}")
    return out


def validate(name: str, payload: Any) -> None:
    """Raise :class:`PayloadError` when ``payload`` does not match schema ``name``."""
    problems = errors(name, payload)
    if problems:
        raise PayloadError(name, problems)


def is_valid(name: str, payload: Any) -> bool:
    """True when ``payload`` matches schema ``name``."""
    return _validator(name).is_valid(payload)
