"""Protocol TOML (already parsed into a dict) -> validated :class:`~protocols.model.Protocol`.

The format is described in ``protocols/README.md``; every rule below raises a
:class:`~protocols.errors.ProtocolError` naming the file, the key and the bad value.
"""

from __future__ import annotations

from typing import Any

from ._fields import Node
from .model import (
    DEVICE_NAMES,
    ELEVATIONS,
    EXO_MODES,
    GAIN_RANGES,
    GAITS,
    MODE_GAINS,
    MODES_BY_GAIT,
    PROTOCOL_LETTERS,
    RANDOMIZE_RULES,
    SCENES,
    TASKS,
    TORQUE_LIMIT_MAX_NM,
    WORKPIECES,
    ExoSetting,
    Protocol,
    Rest,
    Trial,
)

SCHEMA_VERSION = 1


def check_schema_version(root: Node) -> int:
    """``schema_version`` (default 1) must be one this code reads."""
    version = root.integer("schema_version", SCHEMA_VERSION, low=1)
    if version != SCHEMA_VERSION:
        raise root.error("schema_version",
                         f"{version} is not supported (this exolab reads {SCHEMA_VERSION})")
    return version


def parse_protocol(data: dict[str, Any], file: str, *, sha256: str = "") -> Protocol:
    """Validate a parsed protocol file and build the :class:`Protocol`."""
    root = Node(data, file)
    version = check_schema_version(root)
    gait = root.text("gait", choices=GAITS)
    letter = root.text("protocol", choices=PROTOCOL_LETTERS)
    protocol_id = root.text("id")
    title = root.text("title")
    description = root.text("description", "")
    source = root.text("source", "")
    randomize = root.text("randomize", choices=RANDOMIZE_RULES)
    rest_node = root.table("rest")
    rest = Rest(rest_node.number("between_trials_s", low=0.0))
    rest_node.finish()
    trials = tuple(parse_trial(node, gait) for node in root.tables("toi"))
    root.finish()
    check_unique(root, trials)
    return Protocol(
        id=protocol_id, gait=gait, letter=letter, title=title, description=description,
        source=source, randomize=randomize, rest=rest, trials=trials, sha256=sha256,
        source_file=file, schema_version=version,
    )


def check_unique(root: Node, trials: tuple[Trial, ...]) -> None:
    """TOI ids and case labels are unique within the protocol."""
    seen_id: dict[int, int] = {}
    seen_case: dict[str, int] = {}
    for i, trial in enumerate(trials):
        if trial.id in seen_id:
            raise root.error(f"toi[{i}].id",
                             f"{trial.id} is already the id of toi[{seen_id[trial.id]}]")
        if trial.case in seen_case:
            raise root.error(f"toi[{i}].case", f"{trial.case!r} is already the case of "
                                               f"toi[{seen_case[trial.case]}]")
        seen_id[trial.id] = i
        seen_case[trial.case] = i


def parse_trial(node: Node, gait: str) -> Trial:
    """One ``[[toi]]`` table."""
    toi_id = node.integer("id", low=1)
    case = node.text("case")
    elevation = node.text("elevation", choices=ELEVATIONS)
    scene = node.text("scene", choices=SCENES)
    task = node.text("task", choices=TASKS)
    workpiece = node.text("workpiece", None, choices=WORKPIECES)
    if task == "welding":
        if scene != "welding":
            raise node.error("scene", f"{scene!r} cannot host task 'welding' (use scene "
                                      "'welding')")
        if workpiece is None:
            raise node.error("workpiece", "required when task is 'welding' (one of "
                                          f"{', '.join(WORKPIECES)})")
    elif workpiece is not None:
        raise node.error("workpiece", f"{workpiece!r} given but task is {task!r} (a workpiece "
                                      "is only used when task is 'welding')")
    duration_s = node.number("duration_s", low=0.0, low_open=True)
    countdown_s = node.number("countdown_s", low=0.0)
    instructions = node.texts("instructions")
    devices = node.texts("devices", choices=DEVICE_NAMES, unique=True)
    exo = parse_exo(node.table("exo"), gait)
    node.finish()
    if "vr" not in devices:
        raise node.error("devices", "'vr' is required (the VR scene sets the condition)")
    if exo.assists and "exo" not in devices:
        raise node.error("devices", f"'exo' is required when the exoskeleton mode is "
                                    f"{exo.mode!r}")
    return Trial(
        id=toi_id, case=case, elevation=elevation, scene=scene, task=task,
        workpiece=workpiece, exo=exo, duration_s=duration_s, countdown_s=countdown_s,
        instructions=instructions, devices=devices,
    )


def parse_exo(node: Node, gait: str) -> ExoSetting:
    """The ``[toi.exo]`` table: mode allowed for the gait, torque limit, the mode's gains."""
    mode = node.text("mode", choices=EXO_MODES)
    allowed = MODES_BY_GAIT[gait]
    if mode not in allowed:
        raise node.error("mode", f"{mode!r} is not allowed for gait {gait} (allowed: "
                                 f"{', '.join(allowed)})")
    limit = node.number("torque_limit_nm", low=0.0, high=TORQUE_LIMIT_MAX_NM, low_open=True)
    gains: dict[str, float] = {}
    for name, (low, high, low_open, high_open) in GAIN_RANGES.items():
        if not node.has(name):
            if name in MODE_GAINS[mode]:
                raise node.error(name, f"required with mode {mode!r}")
            continue
        if name not in MODE_GAINS[mode]:
            raise node.error(name, f"not used with mode {mode!r} (remove it)")
        gains[name] = node.number(name, low=low, high=high, low_open=low_open,
                                  high_open=high_open)
    node.finish()
    return ExoSetting(mode=mode, torque_limit_nm=limit, **gains)
