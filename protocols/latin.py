"""Balanced Latin-square (Williams) counterbalancing of TOI orders across a study's subjects.

Williams design
---------------
For ``n`` conditions the first row is ``0, 1, n-1, 2, n-2, ...`` and row ``i`` adds ``i``
(mod ``n``). For even ``n`` these ``n`` rows form one square in which every condition is once
in every position and every ordered pair of conditions is adjacent exactly once (first-order
carry-over balance). For odd ``n`` one square cannot balance carry-over; its mirror image
(each row reversed) is appended, giving ``2 n`` rows in which every ordered pair is adjacent
exactly twice.

Assignment (``order="latin"``)
------------------------------
Per protocol, ``random.Random(derive_seed(seed, "latin-square", protocol id))`` draws (1) which
TOI plays each symbol of the square and (2) a permutation ``perm`` of the rows. The ``k``-th
subject of the study's list (counting from 0, the list order is the enrolment order) gets row
``perm[k mod R]`` (``R`` rows per square). Every block of ``R`` consecutive subjects therefore
completes a square: with a subject count that is a multiple of ``R`` every TOI is equally often
in every position and follows every other TOI equally often. Appending subjects never changes
earlier assignments. Protocol order stays as requested (A then B by default).

``order="random"`` instead draws each subject's order independently
(:func:`protocols.schedule.random_order`): no balance guarantee, reported by the same check.
"""

from __future__ import annotations

import itertools
import random
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from .errors import ProtocolError
from .model import Protocol
from .schedule import (
    ORDERS,
    Order,
    Schedule,
    build_schedule,
    builtin_protocols,
    check_protocol_set,
    derive_seed,
    random_order,
)
from .subjects import DEFAULT_ID_PATTERN, check_subjects

STUDY_PLAN_SCHEMA = "exolab.study-plan/1"
LATIN_SCOPE = "latin-square"
"""Scope string of the Latin-square seed (not a valid pseudonym, so never a subject's)."""


def williams_rows(n: int) -> tuple[tuple[int, ...], ...]:
    """Rows of the Williams design over symbols ``0..n-1`` (``n`` rows, ``2 n`` for odd n)."""
    if n < 1:
        raise ValueError(f"a Latin square needs at least one condition, got {n}")
    first = [0 if j == 0 else (j + 1) // 2 if j % 2 else n - j // 2 for j in range(n)]
    square = [tuple((s + i) % n for s in first) for i in range(n)]
    if n % 2 == 1 and n > 1:
        square += [tuple(reversed(row)) for row in square]
    return tuple(square)


def rows_per_square(n: int) -> int:
    """Subjects needed for one complete design: ``n`` (even), ``2 n`` (odd, n > 1)."""
    return n if n % 2 == 0 or n == 1 else 2 * n


# =========================================================================== balance check
@dataclass(frozen=True)
class BalanceReport:
    """Position and first-order carry-over counts of one protocol's TOI orders.

    Attributes
    ----------
    letter
        Protocol letter.
    toi_ids
        The protocol's TOIs.
    subjects
        Number of orders checked.
    square_rows
        Rows per complete Williams design (the subject count that balances).
    position_counts
        ``position_counts[toi][p]``: how often ``toi`` is at position ``p`` (from 0).
    carryover_counts
        ``carryover_counts[(a, b)]``: how often ``b`` immediately follows ``a`` (a != b).
    """

    letter: str
    toi_ids: tuple[int, ...]
    subjects: int
    square_rows: int
    position_counts: dict[int, tuple[int, ...]]
    carryover_counts: dict[tuple[int, int], int]

    @property
    def complete_squares(self) -> bool:
        """Whether the subject count is a (non-zero) multiple of the square size."""
        return self.subjects > 0 and self.subjects % self.square_rows == 0

    @property
    def positions_balanced(self) -> bool:
        """Every TOI equally often in every position."""
        values = {c for counts in self.position_counts.values() for c in counts}
        return len(values) == 1

    @property
    def carryover_balanced(self) -> bool:
        """Every TOI follows every other TOI equally often (and at least once)."""
        values = set(self.carryover_counts.values())
        return len(values) == 1 and values != {0}

    def summary(self) -> str:
        """One line: the two checks with their counts."""
        pos = [c for counts in self.position_counts.values() for c in counts]
        car = list(self.carryover_counts.values())
        if self.positions_balanced:
            positions = f"positions balanced (each TOI {pos[0]}x in each position)"
        else:
            positions = f"positions NOT balanced ({min(pos)}-{max(pos)}x per TOI and position)"
        if len(self.toi_ids) < 2:
            carry = "carry-over n/a (one TOI)"
        elif self.carryover_balanced:
            carry = f"carry-over balanced (each TOI follows each other {car[0]}x)"
        else:
            carry = f"carry-over NOT balanced ({min(car)}-{max(car)}x per ordered pair)"
        note = "" if self.complete_squares else (
            f"; {self.subjects} subjects is not a multiple of the square size "
            f"{self.square_rows}")
        return f"{self.letter}: {positions}; {carry}{note}"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (pairs written ``"a>b"``: b follows a)."""
        return {
            "protocol": self.letter,
            "subjects": self.subjects,
            "square_rows": self.square_rows,
            "complete_squares": self.complete_squares,
            "positions_balanced": self.positions_balanced,
            "carryover_balanced": self.carryover_balanced,
            "position_counts": {str(k): list(v) for k, v in self.position_counts.items()},
            "carryover_counts": {f"{a}>{b}": c for (a, b), c in self.carryover_counts.items()},
        }


def check_balance(letter: str, toi_ids: Sequence[int], orders: Sequence[Sequence[int]]
                  ) -> BalanceReport:
    """Count positions and ordered adjacent pairs of ``orders`` (permutations of ``toi_ids``)."""
    ids = tuple(toi_ids)
    n = len(ids)
    positions = {toi: [0] * n for toi in ids}
    pairs = {(a, b): 0 for a in ids for b in ids if a != b}
    for order in orders:
        if sorted(order) != sorted(ids):
            raise ValueError(f"{list(order)} is not a permutation of {list(ids)}")
        for p, toi in enumerate(order):
            positions[toi][p] += 1
        for a, b in itertools.pairwise(order):
            pairs[(a, b)] += 1
    return BalanceReport(letter, ids, len(orders), rows_per_square(n),
                         {k: tuple(v) for k, v in positions.items()}, pairs)


# =========================================================================== study plan
@dataclass(frozen=True)
class ProtocolSquare:
    """A protocol's Williams design in TOI ids and the row permutation of the study."""

    letter: str
    rows: tuple[tuple[int, ...], ...]
    row_permutation: tuple[int, ...]

    def row_of(self, k: int) -> int:
        """Row of the ``k``-th subject (from 0)."""
        return self.row_permutation[k % len(self.rows)]


def protocol_square(protocol: Protocol, seed: int) -> ProtocolSquare:
    """The seeded Williams design of ``protocol`` (see module doc); file order when ``fixed``."""
    ids = list(protocol.toi_ids)
    if protocol.randomize == "fixed":
        return ProtocolSquare(protocol.letter, (tuple(ids),), (0,))
    rng = random.Random(derive_seed(seed, LATIN_SCOPE, protocol.id))
    symbols = rng.sample(ids, len(ids))
    rows = tuple(tuple(symbols[s] for s in row) for row in williams_rows(len(ids)))
    return ProtocolSquare(protocol.letter, rows, tuple(rng.sample(range(len(rows)),
                                                                  len(rows))))


@dataclass(frozen=True)
class StudyPlan:
    """Schedules of every subject of a study plus the balance check per protocol."""

    gait: str
    letters: tuple[str, ...]
    seed: int
    order: Order
    subjects: tuple[str, ...]
    schedules: tuple[Schedule, ...]
    balance: tuple[BalanceReport, ...]
    squares: tuple[ProtocolSquare, ...] = ()

    def schedule(self, subject: str) -> Schedule:
        """The schedule of ``subject`` (KeyError when not in the study)."""
        for s in self.schedules:
            if s.subject == subject:
                return s
        raise KeyError(f"subject {subject!r} is not in the study plan")

    @property
    def balanced(self) -> bool:
        """Every protocol balanced in positions and carry-over."""
        return all(b.positions_balanced and b.carryover_balanced for b in self.balance)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (``schema`` = :data:`STUDY_PLAN_SCHEMA`)."""
        return {
            "schema": STUDY_PLAN_SCHEMA,
            "gait": self.gait,
            "protocols": list(self.letters),
            "seed": self.seed,
            "order": self.order,
            "subjects": list(self.subjects),
            "squares": {sq.letter: {"rows": [list(r) for r in sq.rows],
                                    "row_permutation": list(sq.row_permutation)}
                        for sq in self.squares},
            "balance": [b.to_dict() for b in self.balance],
            "balanced": self.balanced,
            "schedules": [s.to_dict() for s in self.schedules],
        }


def study_plan(
    subjects: Sequence[str],
    gait: str,
    protocols: str | Sequence[str] = ("A", "B"),
    seed: int = 0,
    *,
    order: Order = "latin",
    id_pattern: str = DEFAULT_ID_PATTERN,
    definitions: Sequence[Protocol] | None = None,
) -> StudyPlan:
    """Per-subject schedules of a study, counterbalanced with Williams squares.

    Parameters
    ----------
    subjects
        Pseudonyms in enrolment order (the order decides the Latin-square rows).
    gait
        ``stance`` or ``kneeling``.
    protocols
        Protocol letters in session order (``"A,B"`` or a sequence).
    seed
        Study seed (non-negative integer).
    order
        ``latin`` (Williams rows, see module doc) or ``random`` (independent shuffles).
    id_pattern
        Pseudonym pattern.
    definitions
        Protocols to use instead of the built-in ones of ``gait``/``protocols``.
    """
    if order not in ORDERS:
        raise ProtocolError("", "order", f"{order!r} is not one of {', '.join(ORDERS)}")
    ids = check_subjects(subjects, id_pattern)
    defs = tuple(definitions) if definitions is not None else builtin_protocols(gait,
                                                                                protocols)
    check_protocol_set(defs)
    squares = tuple(protocol_square(p, seed) for p in defs) if order == "latin" else ()
    schedules: list[Schedule] = []
    for k, subject in enumerate(ids):
        if order == "latin":
            rows = {sq.letter: sq.row_of(k) for sq in squares}
            orders = {sq.letter: sq.rows[rows[sq.letter]] for sq in squares}
            schedules.append(build_schedule(subject, defs, seed=seed, order="latin",
                                            toi_orders=orders, latin_rows=rows,
                                            id_pattern=id_pattern))
        else:
            orders = {p.letter: random_order(p, seed, subject) for p in defs}
            schedules.append(build_schedule(subject, defs, seed=seed, order="random",
                                            toi_orders=orders, id_pattern=id_pattern))
    balance = tuple(
        check_balance(p.letter, p.toi_ids,
                      [next(pp.toi_order for pp in s.protocols if pp.letter == p.letter)
                       for s in schedules])
        for p in defs
    )
    return StudyPlan(gait=defs[0].gait, letters=tuple(p.letter for p in defs), seed=seed,
                     order=order, subjects=ids, schedules=tuple(schedules), balance=balance,
                     squares=squares)
