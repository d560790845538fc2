"""Named body models and the paper's best-fit controller parameters.

Presets
-------
- ``stance-tip``: ankle-knee-hip triple inverted pendulum, the paper's Table 2 (TIP).
- ``kneel-dip``: knee-hip double inverted pendulum pinned at the knee, Table 2 (DIP).
- ``ankle-hip-dip``: Shiozawa et al. (2021) ankle-hip model with lumped parameters from body
  mass and height (:func:`biomech.anthropometry.ankle_hip_lumped`).

The Table 2 presets are for the paper's reference body (68 kg TIP, 62 kg DIP). With a mass and
height they are scaled geometrically: ``m ~ M``, ``L, c ~ H``, ``j ~ M H^2``, taking
``REFERENCE_HEIGHT_M`` as the reference stature (an assumption: the paper gives none).
"""

from __future__ import annotations

from dataclasses import dataclass

from .anthropometry import COM_HEIGHT_FRACTION, Plane, Sex, ankle_hip_lumped
from .chain import STANDARD_GRAVITY, Link, SerialChain
from .exo import ExoLaw, KneelingBody

PAPER_GRAVITY = 9.8
REFERENCE_HEIGHT_M = 1.75
"""Assumed stature of the Table 2 body (used only to scale those presets)."""

PRESET_NAMES = ("stance-tip", "kneel-dip", "ankle-hip-dip")

_TIP_LINKS = (
    Link("shank", 6.0, 0.6, 0.3, 0.264),
    Link("thigh", 14.0, 0.42, 0.1, 0.1722),
    Link("HAT", 48.0, 0.7, 0.45, 0.441),
)
_DIP_LINKS = (
    Link("thigh", 20.0, 0.568, 0.284, 0.5),
    Link("HAT", 42.0, 0.622, 0.311, 3.5),
)


@dataclass(frozen=True)
class BodyModel:
    """A chain plus the COM height that normalises its IP curve."""

    name: str
    chain: SerialChain
    com_height: float
    knee_index: int | None
    hip_index: int | None

    @property
    def n(self) -> int:
        return self.chain.n


def _scaled(links: tuple[Link, ...], mass_ratio: float, height_ratio: float) -> tuple[Link, ...]:
    return tuple(
        Link(
            lk.name,
            lk.mass * mass_ratio,
            lk.length * height_ratio,
            lk.com * height_ratio,
            lk.inertia * mass_ratio * height_ratio**2,
        )
        for lk in links
    )


def body_model(
    name: str,
    *,
    mass_kg: float | None = None,
    height_m: float | None = None,
    gravity: float | None = None,
    sex: Sex = "M",
    plane: Plane = "sagittal",
) -> BodyModel:
    """Build a preset body model by name (see module docstring).

    ``ankle-hip-dip`` needs ``mass_kg`` and ``height_m`` (defaults 68.7 kg, 1.61 m: the dos
    Santos group means) and uses gravity 9.81 m/s^2 by default, as the published fit does;
    the Table 2 presets default to the paper's 9.8 m/s^2.
    """
    if mass_kg is not None and mass_kg <= 0:
        raise ValueError(f"mass must be positive, got {mass_kg} kg")
    if height_m is not None and height_m <= 0:
        raise ValueError(f"height must be positive, got {height_m} m")
    if name == "ankle-hip-dip":
        p = ankle_hip_lumped(mass_kg or 68.7, height_m or 1.61, sex=sex, plane=plane)
        chain = SerialChain(
            (Link("legs", p.m1, p.L1, p.c1, p.j1), Link("HAT", p.m2, p.L2, p.c2, p.j2)),
            gravity=gravity or STANDARD_GRAVITY,
            joint_names=("ankle", "hip"),
        )
        return BodyModel(name, chain, p.L_COM, knee_index=None, hip_index=1)
    if name in ("stance-tip", "kneel-dip"):
        links = _TIP_LINKS if name == "stance-tip" else _DIP_LINKS
        ref_mass = sum(lk.mass for lk in links)
        mass_ratio = (mass_kg / ref_mass) if mass_kg else 1.0
        height_ratio = (height_m / REFERENCE_HEIGHT_M) if height_m else 1.0
        joints = ("ankle", "knee", "hip") if name == "stance-tip" else ("knee", "hip")
        chain = SerialChain(
            _scaled(links, mass_ratio, height_ratio),
            gravity=gravity or PAPER_GRAVITY,
            joint_names=joints,
        )
        knee, hip = (1, 2) if name == "stance-tip" else (0, 1)
        return BodyModel(name, chain, chain.com_height_upright(), knee_index=knee, hip_index=hip)
    raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESET_NAMES)}")


def upright_com_height(height_m: float | None = None) -> float:
    """Upright-stance COM height [m] for the 'virtual' kneeling CF/HFA normalisation.

    ``0.56 H`` for a subject of height ``H``; the stance TIP preset's COM height otherwise.
    """
    if height_m:
        return COM_HEIGHT_FRACTION * height_m
    return body_model("stance-tip").com_height


# --------------------------------------------------------------------------- controller tables
@dataclass(frozen=True)
class ControllerParams:
    """LQR weight and joint noise of the paper's parametrisation (R = alpha diag(beta))."""

    alpha: float
    beta: tuple[float, ...]
    sigma: tuple[float, ...]


TABLE6_STANCE: dict[int, ControllerParams] = {
    1: ControllerParams(1e6, (0.2, 0.1, 0.3), (1.0, 1.0, 1.0)),
    2: ControllerParams(1e10, (0.3, 0.1, 33.3), (1.0, 1.0, 1.0)),
    3: ControllerParams(1e6, (0.2, 0.1, 0.3), (0.7, 0.3, 1.0)),
    4: ControllerParams(1e6, (0.2, 0.1, 0.3), (0.7, 0.3, 1.0)),
    5: ControllerParams(1e10, (0.2, 0.1, 0.3), (1.0, 1.0, 1.0)),
    6: ControllerParams(1e10, (0.2, 0.1, 0.3), (1.0, 0.7, 0.3)),
    7: ControllerParams(10.0, (0.3, 0.1, 33.3), (1.0, 1.0, 1.0)),
    8: ControllerParams(1e10, (0.2, 0.1, 0.3), (1.0, 1.0, 1.0)),
}
"""The paper's Table 6: best-fit LQR parameters per quiet-stance TOI (ankle, knee, hip)."""

DEFAULT_STIFFNESS_NM_PER_RAD = 50.0
"""Stance stiffness k_r per leg (the paper does not print its value; our default)."""
DEFAULT_PD_GAINS = {"k_p": 40.0, "k_d": 2.0, "gamma": 0.5}
"""Kneeling PD + gravity gains per leg (the paper does not print them; our defaults)."""


def default_exo_law(model: BodyModel, *, on: bool = True) -> ExoLaw:
    """The paper's exoskeleton law for a preset: stiffness for stance, PD + gravity kneeling."""
    if not on or model.knee_index is None:
        return ExoLaw(mode="off")
    if model.name == "kneel-dip":
        thigh, hat = model.chain.links
        body = KneelingBody(thigh.mass, thigh.length, thigh.com, hat.mass, hat.com)
        return ExoLaw(
            mode="pd_gravity",
            knee_index=0,
            hip_index=1,
            body=body,
            gravity=model.chain.gravity,
            **DEFAULT_PD_GAINS,
        )
    return ExoLaw(
        mode="stiffness", knee_index=1, hip_index=2, k_r=DEFAULT_STIFFNESS_NM_PER_RAD
    )
