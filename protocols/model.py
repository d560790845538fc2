"""Protocol and questionnaire definitions as frozen dataclasses, plus their vocabulary.

Every quantity carries its unit in its name (``duration_s``, ``torque_limit_nm``,
``k_r_nm_per_rad``). The loader (:mod:`protocols.loader`) builds these objects from TOML and
validates them; nothing here reads files.

Vocabulary
----------
- gait: ``stance`` (quiet stance) or ``kneeling`` (on both knees).
- elevation: ``LE`` (low, a small platform) or ``HE`` (high, atop a 30-storey building).
- scene: ``balance`` (the plain construction-site scene) or ``welding`` (the welding scene).
- task: ``none`` or ``welding`` (with a workpiece id from :data:`WORKPIECES`).
- exoskeleton mode: ``off`` (worn, zero torque), ``stiffness`` (stance only,
  ``tau = -k_r theta``) or ``pd_gravity`` (kneeling only, PD + gravity compensation).

The elevation and workpiece ids are the VR scene's vocabulary; they belong in ``scenes_spec``
once the scene contract defines them, and are kept here until then.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

from scenes_spec.keys import DEVICES
from scenes_spec.workpieces import WORKPIECES as _SCENE_WORKPIECES

Gait = Literal["stance", "kneeling"]
Elevation = Literal["LE", "HE"]
Scene = Literal["balance", "welding"]
Task = Literal["none", "welding"]
ExoMode = Literal["off", "stiffness", "pd_gravity"]
Randomize = Literal["within-protocol", "fixed"]
ScaleKind = Literal["likert", "choice", "text"]

GAITS: tuple[str, ...] = ("stance", "kneeling")
PROTOCOL_LETTERS: tuple[str, ...] = ("A", "B")
ELEVATIONS: tuple[str, ...] = ("LE", "HE")
SCENES: tuple[str, ...] = ("balance", "welding")
TASKS: tuple[str, ...] = ("none", "welding")
WORKPIECES: tuple[str, ...] = tuple(_SCENE_WORKPIECES)
"""Workpiece ids of the VR contract (``scenes_spec.workpieces``)."""
EXO_MODES: tuple[str, ...] = ("off", "stiffness", "pd_gravity")
MODES_BY_GAIT: Mapping[str, tuple[str, ...]] = {
    "stance": ("off", "stiffness"),
    "kneeling": ("off", "pd_gravity"),
}
"""Exoskeleton modes allowed per gait: the paper's stiffness law is for quiet stance, the
PD + gravity-compensation law for kneeling."""
RANDOMIZE_RULES: tuple[str, ...] = ("within-protocol", "fixed")
"""``within-protocol``: the TOI order is drawn per subject within each protocol (the paper);
``fixed``: the TOIs run in the order the file lists them."""
DEVICE_NAMES: tuple[str, ...] = tuple(DEVICES)
QUESTIONNAIRE_PHASES: tuple[str, ...] = ("pre", "post")
SCALE_KINDS: tuple[str, ...] = ("likert", "choice", "text")

TORQUE_LIMIT_MAX_NM = 35.0
"""Peak torque of the paper's actuator per leg [N m]: a protocol may ask for less, never more."""
GAIN_RANGES: Mapping[str, tuple[float, float, bool, bool]] = {
    "k_r_nm_per_rad": (0.0, 200.0, True, False),
    "k_p_nm_per_rad": (0.0, 200.0, True, False),
    "k_d_nm_s_per_rad": (0.0, 10.0, False, False),
    "gamma": (0.0, 1.0, True, True),
}
"""Plausibility ranges of the gains, ``(low, high, low_open, high_open)``: k_r and k_p in
(0, 200] N m/rad, k_d in [0, 10] N m s/rad, gamma in (0, 1) (the paper's range). They catch
typos (a gain in the wrong unit); the torque limit and the controller's clamps are the safety
layer."""
MODE_GAINS: Mapping[str, tuple[str, ...]] = {
    "off": (),
    "stiffness": ("k_r_nm_per_rad",),
    "pd_gravity": ("k_p_nm_per_rad", "k_d_nm_s_per_rad", "gamma"),
}
"""The gains each mode needs (and the only ones it accepts)."""


@dataclass(frozen=True)
class ExoSetting:
    """Knee-exoskeleton setting of one trial (gains per leg).

    Attributes
    ----------
    mode
        ``off`` (device worn, zero torque), ``stiffness`` or ``pd_gravity``.
    torque_limit_nm
        Host-side torque clamp per leg, ``0 < limit <= 35`` N m.
    k_r_nm_per_rad
        Stiffness ``k_r`` (mode ``stiffness``).
    k_p_nm_per_rad, k_d_nm_s_per_rad, gamma
        PD gains and the gravity-assistance weight in (0, 1) (mode ``pd_gravity``).
    """

    mode: ExoMode
    torque_limit_nm: float
    k_r_nm_per_rad: float | None = None
    k_p_nm_per_rad: float | None = None
    k_d_nm_s_per_rad: float | None = None
    gamma: float | None = None

    @property
    def assists(self) -> bool:
        """True when the device applies torque (any mode but ``off``)."""
        return self.mode != "off"

    def gains(self) -> dict[str, float]:
        """The gains of the mode, by name (empty for ``off``)."""
        return {name: getattr(self, name) for name in MODE_GAINS[self.mode]}


@dataclass(frozen=True)
class Trial:
    """One test of interest (TOI): a 60 s balance or welding trial under one condition.

    Attributes
    ----------
    id
        TOI number, unique within a protocol (the paper: 1-4 in A, 5-8 in B).
    case
        Condition label as in the paper's tables, e.g. ``"LE+Exo Weld"``.
    elevation, scene, task
        Virtual elevation, VR scene and task.
    workpiece
        Welding workpiece id when ``task == "welding"``, else None.
    exo
        Exoskeleton setting.
    duration_s, countdown_s
        Recorded trial length and the countdown before it [s].
    instructions
        Plain sentences shown to the operator before the trial.
    devices
        Device services that must be present (names of ``scenes_spec.keys.DEVICES``).
    """

    id: int
    case: str
    elevation: Elevation
    scene: Scene
    task: Task
    workpiece: str | None
    exo: ExoSetting
    duration_s: float
    countdown_s: float
    instructions: tuple[str, ...]
    devices: tuple[str, ...]

    @property
    def slot_s(self) -> float:
        """Countdown plus trial [s]."""
        return self.countdown_s + self.duration_s


TOI = Trial
"""The paper's name for a trial."""


@dataclass(frozen=True)
class Rest:
    """Rest rule of a protocol: seated rest between two of its trials [s]."""

    between_trials_s: float


@dataclass(frozen=True)
class Protocol:
    """A protocol of one gait: its TOIs, rests and randomization rule.

    Attributes
    ----------
    id
        ``<gait>_<letter>``, e.g. ``stance_A``.
    gait, letter
        ``stance``/``kneeling`` and ``A``/``B``.
    title, description, source
        Human-readable text; ``source`` cites where the protocol comes from.
    randomize
        ``within-protocol`` or ``fixed`` (see :data:`RANDOMIZE_RULES`).
    rest
        Rest between trials.
    trials
        TOIs in the order the file lists them.
    sha256
        SHA-256 of the file's bytes (recorded with each schedule).
    source_file
        Name the file was loaded from (for messages).
    """

    id: str
    gait: Gait
    letter: str
    title: str
    description: str
    source: str
    randomize: Randomize
    rest: Rest
    trials: tuple[Trial, ...]
    sha256: str = ""
    source_file: str = ""
    schema_version: int = 1

    @property
    def toi_ids(self) -> tuple[int, ...]:
        """TOI ids in file order."""
        return tuple(t.id for t in self.trials)

    def trial(self, toi_id: int) -> Trial:
        """The TOI with id ``toi_id`` (KeyError when absent)."""
        for t in self.trials:
            if t.id == toi_id:
                return t
        raise KeyError(f"{self.id} has no TOI {toi_id} (TOIs: {self.toi_ids})")


@dataclass(frozen=True)
class Scale:
    """Response format of questionnaire items.

    ``likert``: ``labels`` are the anchors of the points 1..n (``points = len(labels)``);
    ``choice``: ``labels`` are the options, one is chosen; ``text``: free text, no labels.
    """

    id: str
    kind: ScaleKind
    labels: tuple[str, ...] = ()

    @property
    def points(self) -> int:
        """Number of Likert points (0 for other kinds)."""
        return len(self.labels) if self.kind == "likert" else 0


@dataclass(frozen=True)
class Item:
    """One questionnaire item: its text, response scale and the subscale it counts towards."""

    id: str
    text: str
    scale: Scale
    subscale: str | None = None


@dataclass(frozen=True)
class Questionnaire:
    """One instrument (e.g. the James Geer Fear Survey) and its items.

    Attributes
    ----------
    id, name, source
        Short id, full name and the citation of the instrument.
    placeholder
        True when the item wording is ours (paraphrased or a short version), to be replaced
        by the published instrument before scores are compared with the literature.
    note
        How this version relates to the original (items, response format, scoring).
    instructions
        What the respondent is told before the items.
    scoring
        ``sum`` (Likert items summed per subscale) or ``none``.
    items
        Items in presentation order.
    """

    id: str
    name: str
    source: str
    placeholder: bool
    note: str
    scoring: Literal["sum", "none"]
    items: tuple[Item, ...]
    instructions: str = ""

    def item(self, item_id: str) -> Item:
        """The item with id ``item_id`` (KeyError when absent)."""
        for it in self.items:
            if it.id == item_id:
                return it
        raise KeyError(f"questionnaire {self.id} has no item {item_id!r}")

    def score(self, answers: Mapping[str, int]) -> dict[str, int]:
        """Sum of the Likert answers per subscale (items without a subscale count as ``total``).

        Raises
        ------
        ValueError
            When an answer names no Likert item of this questionnaire or is out of 1..points,
            or when a Likert item is unanswered.
        """
        likert = {it.id: it for it in self.items if it.scale.kind == "likert"}
        for item_id in answers:
            if item_id not in likert:
                raise ValueError(f"{self.id}: {item_id!r} is not a Likert item")
        totals: dict[str, int] = {}
        for it in likert.values():
            if it.id not in answers:
                raise ValueError(f"{self.id}: item {it.id!r} is unanswered")
            value = answers[it.id]
            if isinstance(value, bool) or not isinstance(value, int) or not (
                1 <= value <= it.scale.points
            ):
                raise ValueError(f"{self.id}: {it.id}: {value!r} is not in 1..{it.scale.points}")
            key = it.subscale or "total"
            totals[key] = totals.get(key, 0) + value
        return totals


@dataclass(frozen=True)
class QuestionnaireSet:
    """The instruments of one phase (``pre``: before the first trial; ``post``: after the last)."""

    phase: Literal["pre", "post"]
    title: str
    scales: tuple[Scale, ...]
    questionnaires: tuple[Questionnaire, ...] = field(default_factory=tuple)
    sha256: str = ""
    source_file: str = ""
    schema_version: int = 1

    def questionnaire(self, questionnaire_id: str) -> Questionnaire:
        """The instrument with id ``questionnaire_id`` (KeyError when absent)."""
        for q in self.questionnaires:
            if q.id == questionnaire_id:
                return q
        raise KeyError(f"{self.phase} questionnaires have no {questionnaire_id!r}")
