"""Per-subject schedules: TOI order per protocol, rests, start offsets, total duration.

Order
-----
Protocols run in the requested order (A then B by default). Within a protocol whose rule is
``randomize = "within-protocol"`` the TOI order is a seeded shuffle (``order="random"``) or a
row of a Williams Latin square (``order="latin"``, :mod:`protocols.latin`); with
``randomize = "fixed"`` the TOIs run as the file lists them.

Seed derivation (``order="random"``)
------------------------------------
For study seed ``N``, subject ``S`` and protocol id ``P`` (e.g. ``stance_A``)::

    key  = SHA-256("exolab-toi-order/v1:{N}:{S}:{P}" as UTF-8), first 8 bytes, big-endian
    rng  = random.Random(key)
    order = list(P's TOI ids in file order); rng.shuffle(order)

So one seed gives one order per (subject, protocol) on every machine, different subjects and
the two gaits draw independent orders, and adding a subject changes nobody else's order.
(``random.Random`` seeded with an int and ``shuffle`` are stable across CPython versions; the
schedule itself is recorded with the session, so a replay never re-derives it.)

Timing
------
Each trial occupies ``countdown_s + duration_s``; ``start_offset_s`` is when its countdown
starts, counted from the start of the first countdown. After each trial comes a rest: the
protocol's ``between_trials_s`` within a protocol, the longer of the two protocols' rests
between protocols, and none after the last trial. The total excludes questionnaires, donning
and familiarisation.
"""

from __future__ import annotations

import hashlib
import json
import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from ._fields import Node
from .errors import ProtocolError
from .loader import load_builtin
from .model import ELEVATIONS, EXO_MODES, GAITS, SCENES, TASKS, WORKPIECES, Protocol
from .subjects import DEFAULT_ID_PATTERN, check_subject_id

SCHEDULE_SCHEMA = "exolab.schedule/1"
SEED_DERIVATION = (
    "random.Random(int.from_bytes(sha256(f'exolab-toi-order/v1:{seed}:{subject}:{protocol_id}')"
    "[:8], 'big')).shuffle(toi_ids)"
)
ORDERS: tuple[str, ...] = ("random", "latin")
Order = Literal["random", "latin"]
_RECORD = "schedule"


def derive_seed(study_seed: int, scope: str, protocol_id: str) -> int:
    """64-bit seed of one (study seed, subject or other scope, protocol) triple (see module doc)."""
    text = f"exolab-toi-order/v1:{study_seed}:{scope}:{protocol_id}"
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "big")


def random_order(protocol: Protocol, study_seed: int, subject: str) -> tuple[int, ...]:
    """The subject's TOI order in ``protocol`` (file order when the rule is ``fixed``)."""
    ids = list(protocol.toi_ids)
    if protocol.randomize == "within-protocol":
        random.Random(derive_seed(study_seed, subject, protocol.id)).shuffle(ids)
    return tuple(ids)


@dataclass(frozen=True)
class ProtocolPlan:
    """One protocol as scheduled for a subject.

    ``sha256`` identifies the exact definition file; ``latin_row`` is the Williams-square row
    (``order="latin"`` only).
    """

    letter: str
    id: str
    sha256: str
    rest_between_trials_s: float
    toi_order: tuple[int, ...]
    latin_row: int | None = None


@dataclass(frozen=True)
class ScheduledTrial:
    """One slot of the schedule (``index`` counts from 1)."""

    index: int
    protocol: str
    toi: int
    case: str
    elevation: str
    scene: str
    task: str
    workpiece: str | None
    exo_mode: str
    start_offset_s: float
    countdown_s: float
    duration_s: float
    rest_after_s: float

    @property
    def end_s(self) -> float:
        """End of the recording (offset from the session start) [s]."""
        return self.start_offset_s + self.countdown_s + self.duration_s


@dataclass(frozen=True)
class Schedule:
    """A subject's frozen session plan; :meth:`to_dict` is what the session records."""

    subject: str
    gait: str
    seed: int
    order: Order
    protocols: tuple[ProtocolPlan, ...]
    trials: tuple[ScheduledTrial, ...]
    id_pattern: str = DEFAULT_ID_PATTERN
    seed_derivation: str = SEED_DERIVATION

    @property
    def total_s(self) -> float:
        """Planned session length: countdowns, trials and rests [s]."""
        return self.trial_time_s + self.rest_time_s

    @property
    def trial_time_s(self) -> float:
        """Sum of countdowns and trials [s]."""
        return sum(t.countdown_s + t.duration_s for t in self.trials)

    @property
    def rest_time_s(self) -> float:
        """Sum of rests [s]."""
        return sum(t.rest_after_s for t in self.trials)

    @property
    def letters(self) -> tuple[str, ...]:
        """Protocol letters in session order."""
        return tuple(p.letter for p in self.protocols)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (``schema`` = :data:`SCHEDULE_SCHEMA`)."""
        return {
            "schema": SCHEDULE_SCHEMA,
            "subject": self.subject,
            "id_pattern": self.id_pattern,
            "gait": self.gait,
            "seed": self.seed,
            "order": self.order,
            "seed_derivation": self.seed_derivation,
            "protocols": [
                {"letter": p.letter, "id": p.id, "sha256": p.sha256,
                 "rest_between_trials_s": p.rest_between_trials_s,
                 "toi_order": list(p.toi_order), "latin_row": p.latin_row}
                for p in self.protocols
            ],
            "trials": [
                {"index": t.index, "protocol": t.protocol, "toi": t.toi, "case": t.case,
                 "elevation": t.elevation, "scene": t.scene, "task": t.task,
                 "workpiece": t.workpiece, "exo_mode": t.exo_mode,
                 "start_offset_s": t.start_offset_s, "countdown_s": t.countdown_s,
                 "duration_s": t.duration_s, "rest_after_s": t.rest_after_s}
                for t in self.trials
            ],
            "total_s": self.total_s,
        }

    def to_json(self) -> str:
        """:meth:`to_dict` as indented JSON."""
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Schedule:
        """Rebuild a recorded schedule, checking its schema, pseudonym and timing."""
        return _schedule_from_dict(dict(data))

    @classmethod
    def from_json(cls, text: str) -> Schedule:
        """Parse :meth:`to_json` output."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ProtocolError(_RECORD, "", f"malformed JSON at line {exc.lineno}: "
                                             f"{exc.msg}") from exc
        return _schedule_from_dict(data)


# =========================================================================== building
def check_protocol_set(protocols: Sequence[Protocol]) -> None:
    """One gait, distinct letters, disjoint TOI ids (markers must name a TOI unambiguously)."""
    if not protocols:
        raise ProtocolError("", "protocols", "no protocol given")
    gaits = {p.gait for p in protocols}
    if len(gaits) > 1:
        raise ProtocolError("", "protocols", f"mixes gaits {', '.join(sorted(gaits))}: a "
                                             "session has one gait")
    letters = [p.letter for p in protocols]
    seen_ids: dict[int, str] = {}
    for i, p in enumerate(protocols):
        if p.letter in letters[:i]:
            raise ProtocolError("", "protocols", f"protocol {p.letter} is listed twice")
        for toi in p.toi_ids:
            if toi in seen_ids:
                raise ProtocolError("", "protocols", f"TOI {toi} is in both {seen_ids[toi]} "
                                                     f"and {p.id}")
            seen_ids[toi] = p.id


def rest_after(protocols: Sequence[Protocol], slots: Sequence[tuple[int, int]], i: int
               ) -> float:
    """Rest after slot ``i`` of ``(protocol index, TOI id)`` slots (see module doc)."""
    if i == len(slots) - 1:
        return 0.0
    here, after = protocols[slots[i][0]], protocols[slots[i + 1][0]]
    if here is after:
        return here.rest.between_trials_s
    return max(here.rest.between_trials_s, after.rest.between_trials_s)


def build_schedule(
    subject: str,
    protocols: Sequence[Protocol],
    *,
    seed: int,
    order: Order = "random",
    toi_orders: Mapping[str, Sequence[int]] | None = None,
    latin_rows: Mapping[str, int] | None = None,
    id_pattern: str = DEFAULT_ID_PATTERN,
) -> Schedule:
    """Schedule ``protocols`` (in the given order) for one subject.

    Parameters
    ----------
    subject
        Pseudonym (checked against ``id_pattern``).
    protocols
        Loaded protocols of one gait, in session order.
    seed
        Study seed (a non-negative integer).
    order
        ``random`` (seeded shuffle per protocol) or ``latin`` (``toi_orders`` required).
    toi_orders
        Explicit TOI order per protocol letter (each a permutation of its TOI ids).
    latin_rows
        Williams-square row per letter, recorded with ``order="latin"``.
    id_pattern
        Pseudonym pattern.
    """
    check_subject_id(subject, id_pattern)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ProtocolError("", "seed", f"{seed!r} is not a non-negative integer")
    if order not in ORDERS:
        raise ProtocolError("", "order", f"{order!r} is not one of {', '.join(ORDERS)}")
    check_protocol_set(protocols)
    if order == "latin" and toi_orders is None:
        raise ProtocolError("", "order", "'latin' needs the study's subject list "
                                         "(protocols.latin.study_plan)")
    plans: list[ProtocolPlan] = []
    slots: list[tuple[int, int]] = []
    for pi, p in enumerate(protocols):
        toi_order = tuple(toi_orders[p.letter]) if toi_orders is not None else random_order(
            p, seed, subject)
        if sorted(toi_order) != sorted(p.toi_ids):
            raise ProtocolError("", f"toi_orders.{p.letter}", f"{list(toi_order)} is not a "
                                f"permutation of {p.id}'s TOIs {list(p.toi_ids)}")
        row = latin_rows.get(p.letter) if latin_rows is not None else None
        plans.append(ProtocolPlan(p.letter, p.id, p.sha256, p.rest.between_trials_s,
                                  toi_order, row))
        slots.extend((pi, toi) for toi in toi_order)
    trials: list[ScheduledTrial] = []
    clock = 0.0
    for i, (pi, toi) in enumerate(slots):
        p = protocols[pi]
        t = p.trial(toi)
        rest = rest_after(protocols, slots, i)
        trials.append(ScheduledTrial(
            index=i + 1, protocol=p.letter, toi=t.id, case=t.case, elevation=t.elevation,
            scene=t.scene, task=t.task, workpiece=t.workpiece, exo_mode=t.exo.mode,
            start_offset_s=clock, countdown_s=t.countdown_s, duration_s=t.duration_s,
            rest_after_s=rest,
        ))
        clock += t.countdown_s + t.duration_s + rest
    return Schedule(subject=subject, gait=protocols[0].gait, seed=seed, order=order,
                    protocols=tuple(plans), trials=tuple(trials), id_pattern=id_pattern)


def parse_letters(letters: str | Sequence[str]) -> tuple[str, ...]:
    """``"A,B"`` or ``["A", "B"]`` -> ``("A", "B")`` (upper case)."""
    items = letters.split(",") if isinstance(letters, str) else list(letters)
    out = tuple(str(x).strip().upper() for x in items if str(x).strip())
    if not out:
        raise ProtocolError("", "protocols", "no protocol given")
    return out


def builtin_protocols(gait: str, letters: str | Sequence[str] = ("A", "B")
                      ) -> tuple[Protocol, ...]:
    """The built-in protocols of ``gait`` in the order of ``letters``."""
    return tuple(load_builtin(gait, letter) for letter in parse_letters(letters))


def subject_schedule(
    subject: str,
    gait: str,
    protocols: str | Sequence[str] = ("A", "B"),
    *,
    seed: int,
    id_pattern: str = DEFAULT_ID_PATTERN,
) -> Schedule:
    """A subject's randomized schedule of the built-in protocols (``order="random"``)."""
    return build_schedule(subject, builtin_protocols(gait, protocols), seed=seed,
                          order="random", id_pattern=id_pattern)


# =========================================================================== reading back
def _schedule_from_dict(data: Any) -> Schedule:
    root = Node(data, _RECORD)
    schema = root.text("schema")
    if schema != SCHEDULE_SCHEMA:
        raise root.error("schema", f"{schema!r} is not {SCHEDULE_SCHEMA!r}")
    pattern = root.text("id_pattern")
    subject = root.text("subject")
    try:
        check_subject_id(subject, pattern)
    except ProtocolError as exc:
        raise root.error("subject", exc.message) from exc
    gait = root.text("gait", choices=GAITS)
    seed = root.integer("seed", low=0)
    order = root.text("order", choices=ORDERS)
    derivation = root.text("seed_derivation")
    plans = tuple(_plan_from(node) for node in root.tables("protocols"))
    trials = tuple(_trial_from(node) for node in root.tables("trials"))
    total = root.number("total_s", low=0.0)
    root.finish()
    schedule = Schedule(subject=subject, gait=gait, seed=seed, order=order, protocols=plans,
                        trials=trials, id_pattern=pattern, seed_derivation=derivation)
    _check_timing(root, schedule, total)
    return schedule


def _plan_from(node: Node) -> ProtocolPlan:
    letter = node.text("letter")
    protocol_id = node.text("id")
    sha = node.text("sha256", "")
    rest = node.number("rest_between_trials_s", low=0.0)
    toi_order = node.integers("toi_order")
    row = node.integer("latin_row", None, low=0)
    node.finish()
    return ProtocolPlan(letter, protocol_id, sha, rest, toi_order, row)


def _trial_from(node: Node) -> ScheduledTrial:
    trial = ScheduledTrial(
        index=node.integer("index", low=1),
        protocol=node.text("protocol"),
        toi=node.integer("toi", low=1),
        case=node.text("case"),
        elevation=node.text("elevation", choices=ELEVATIONS),
        scene=node.text("scene", choices=SCENES),
        task=node.text("task", choices=TASKS),
        workpiece=node.text("workpiece", None, choices=WORKPIECES),
        exo_mode=node.text("exo_mode", choices=EXO_MODES),
        start_offset_s=node.number("start_offset_s", low=0.0),
        countdown_s=node.number("countdown_s", low=0.0),
        duration_s=node.number("duration_s", low=0.0, low_open=True),
        rest_after_s=node.number("rest_after_s", low=0.0),
    )
    node.finish()
    return trial


def _check_timing(root: Node, schedule: Schedule, total: float) -> None:
    """Indexes 1..n, offsets consistent with the slots, the total matching."""
    clock = 0.0
    for i, t in enumerate(schedule.trials):
        if t.index != i + 1:
            raise root.error(f"trials[{i}].index", f"{t.index} is not {i + 1}")
        if abs(t.start_offset_s - clock) > 1e-6:
            raise root.error(f"trials[{i}].start_offset_s", f"{t.start_offset_s:g} does not "
                             f"follow the previous slots ({clock:g} expected)")
        clock += t.countdown_s + t.duration_s + t.rest_after_s
    if abs(total - schedule.total_s) > 1e-6:
        raise root.error("total_s", f"{total:g} is not the sum of the slots "
                                    f"({schedule.total_s:g})")
