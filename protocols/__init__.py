"""Protocol definitions as data: the paper's TOIs, rests, exoskeleton modes and questionnaires.

Built-in TOML files (package data): ``stance_A``, ``stance_B``, ``kneeling_A``, ``kneeling_B``
and ``questionnaires/pre``, ``questionnaires/post``; the format is in ``protocols/README.md``.

- :mod:`protocols.model`: frozen dataclasses (:class:`Protocol`, :class:`Trial` alias
  :data:`TOI`, :class:`Rest`, :class:`ExoSetting`, :class:`Questionnaire`, :class:`Item`).
- :mod:`protocols.loader`: :func:`load_builtin`, :func:`load_file`,
  :func:`load_questionnaires`; every problem is a one-line :class:`ProtocolError`.
- :mod:`protocols.schedule`: a subject's seeded TOI order, rests and offsets
  (:class:`Schedule`, JSON round trip).
- :mod:`protocols.latin`: Williams-square counterbalancing across a study
  (:func:`study_plan`).
- :mod:`protocols.subjects`: pseudonym checks (no names or birth dates anywhere).

Imports only ``scenes_spec`` of exolab.
"""

from __future__ import annotations

from .errors import ProtocolError
from .latin import BalanceReport, StudyPlan, check_balance, study_plan, williams_rows
from .loader import (
    builtin_protocol_names,
    load_builtin,
    load_definition,
    load_file,
    load_questionnaire_file,
    load_questionnaires,
)
from .model import (
    TOI,
    ExoSetting,
    Item,
    Protocol,
    Questionnaire,
    QuestionnaireSet,
    Rest,
    Scale,
    Trial,
)
from .schedule import (
    SEED_DERIVATION,
    Schedule,
    ScheduledTrial,
    build_schedule,
    derive_seed,
    random_order,
    subject_schedule,
)
from .subjects import DEFAULT_ID_PATTERN, check_subject_id, parse_subject_list

__all__ = [
    "DEFAULT_ID_PATTERN",
    "SEED_DERIVATION",
    "TOI",
    "BalanceReport",
    "ExoSetting",
    "Item",
    "Protocol",
    "ProtocolError",
    "Questionnaire",
    "QuestionnaireSet",
    "Rest",
    "Scale",
    "Schedule",
    "ScheduledTrial",
    "StudyPlan",
    "Trial",
    "build_schedule",
    "builtin_protocol_names",
    "check_balance",
    "check_subject_id",
    "derive_seed",
    "load_builtin",
    "load_definition",
    "load_file",
    "load_questionnaire_file",
    "load_questionnaires",
    "parse_subject_list",
    "random_order",
    "study_plan",
    "subject_schedule",
    "williams_rows",
]
