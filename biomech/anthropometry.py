"""Segment tables and lumped link parameters from body mass and height.

The segment inertial parameters are those of de Leva (1996, J Biomech 29:1223, Table 4),
the adjusted Zatsiorsky-Seluyanov values for young adults (reference statures 1735 mm female,
1741 mm male). Per segment the table holds: length [mm at the reference stature], mass [% of
body mass], COM position [% of segment length from the end that is *proximal in the chain*
(the lower end for legs and trunk, the shoulder for arm segments)], and radii of gyration
about the COM [% of segment length] in the frontal and sagittal planes.

:func:`ankle_hip_lumped` builds the two-link ankle-hip model of Shiozawa et al. (2021):
link 1 = both shanks + both thighs (ankle to hip), link 2 = trunk + head + both arms (hip up);
COM and inertia by the parallel-axis theorem; ``L_COM = 0.56 H`` normalises the IP curve.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Sex = Literal["M", "F"]
Plane = Literal["sagittal", "frontal"]
Pose = Literal["I", "T"]

REFERENCE_STATURE_MM = {"F": 1735.0, "M": 1741.0}
COM_HEIGHT_FRACTION = 0.56
"""zCOM = 0.56 x body height, the normalisation of human IP curves."""


@dataclass(frozen=True)
class SegmentRow:
    """One row of the segment table (female, male pairs)."""

    length_mm: tuple[float, float]
    mass_pct: tuple[float, float]
    com_pct: tuple[float, float]
    gyration_frontal_pct: tuple[float, float]
    gyration_sagittal_pct: tuple[float, float]


# de Leva 1996 Table 4; COM percentages re-referenced to the chain's proximal end.
DE_LEVA: dict[str, SegmentRow] = {
    "upper_arm": SegmentRow(
        (275.1, 281.7), (2.55, 2.71), (57.54, 57.72), (27.8, 28.5), (26.0, 26.9)
    ),
    "forearm": SegmentRow((264.3, 268.9), (1.38, 1.62), (45.59, 45.74), (26.1, 27.6), (25.7, 26.5)),
    "hand": SegmentRow((78.0, 86.2), (0.56, 0.61), (74.74, 79.00), (53.1, 62.8), (45.4, 51.3)),
    "thigh": SegmentRow((368.5, 422.2), (14.78, 14.16), (63.88, 59.05), (36.9, 32.9), (36.4, 32.9)),
    "head": SegmentRow((243.7, 242.9), (6.68, 6.94), (51.59, 49.98), (27.1, 30.3), (29.5, 31.5)),
    "trunk": SegmentRow((614.8, 603.3), (42.57, 43.46), (50.36, 48.62), (30.7, 32.8), (29.2, 30.6)),
    "shank": SegmentRow((438.6, 440.3), (4.81, 4.33), (56.48, 56.05), (26.7, 25.1), (26.3, 24.6)),
}

SHOULDER_HEIGHT_MM = {"F": 497.9, "M": 515.5}
"""Shoulder joint centre above the hip joint centre at the reference stature [mm]."""
SHOULDER_HALF_WIDTH_FRACTION = {"F": 0.23 / 2, "M": 0.22 / 2}
"""Half shoulder width as a fraction of stature (NASA man-systems standards), frontal plane."""


@dataclass(frozen=True)
class Segment:
    """A body segment scaled to a subject."""

    mass: float  # kg
    length: float  # m
    com: float  # m from the chain-proximal end
    inertia: float  # kg m^2 about its COM


@dataclass(frozen=True)
class LumpedParams:
    """Two-link lumped parameters (the keys of the published fit's ``lumped_params``)."""

    m1: float
    m2: float
    c1: float
    c2: float
    j1: float
    j2: float
    L1: float
    L2: float
    L_COM: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


def scale_segment(
    name: str, mass_kg: float, height_m: float, sex: Sex = "M", plane: Plane = "sagittal"
) -> Segment:
    """Scale one de Leva segment to a subject of ``mass_kg`` and ``height_m``.

    ``m = pct_m/100 * mass``, ``L = length_mm / stature_ref * H``, ``c = pct_c/100 * L`` and
    ``j = m (L pct_r/100)^2``.
    """
    if mass_kg <= 0 or height_m <= 0:
        raise ValueError(f"body mass and height must be positive, got {mass_kg} kg, {height_m} m")
    if sex not in ("M", "F"):
        raise ValueError(f"sex must be 'M' or 'F', got {sex!r}")
    row = DE_LEVA[name]
    i = 0 if sex == "F" else 1
    mass = row.mass_pct[i] / 100.0 * mass_kg
    length = row.length_mm[i] / REFERENCE_STATURE_MM[sex] * height_m
    gyr = (row.gyration_sagittal_pct if plane == "sagittal" else row.gyration_frontal_pct)[i]
    return Segment(
        mass=mass,
        length=length,
        com=row.com_pct[i] / 100.0 * length,
        inertia=mass * (length * gyr / 100.0) ** 2,
    )


def ankle_hip_lumped(
    mass_kg: float,
    height_m: float,
    *,
    sex: Sex = "M",
    plane: Plane = "sagittal",
    pose: Pose = "I",
) -> LumpedParams:
    """Lumped ankle-hip double-pendulum parameters for a subject.

    Link 1 (ankle-hip): ``m1 = 2 (m_shank + m_thigh)``, ``L1 = L_shank + L_thigh``,
    ``c1 = [m_s c_s + m_t (L_s + c_t)] / (m_s + m_t)`` and
    ``j1 = 2 sum_i [j_i + m_i (d_i - c1)^2]`` (parallel-axis theorem).

    Link 2 (hip up): trunk + head + two arms; ``L2 = L_trunk + L_head``. In pose ``"I"`` the arms
    hang from the shoulder (``l_sh`` above the hip), in pose ``"T"`` they are abducted at
    shoulder height. In the frontal plane the arm COMs sit ``w_sh`` (half shoulder width)
    to the side, which adds ``m w^2`` (pose I) or shifts the arm segments outwards (pose T).
    """
    seg = {name: scale_segment(name, mass_kg, height_m, sex, plane) for name in DE_LEVA}
    shank, thigh = seg["shank"], seg["thigh"]
    trunk, head = seg["trunk"], seg["head"]
    arms = [seg["upper_arm"], seg["forearm"], seg["hand"]]

    m1 = 2.0 * (shank.mass + thigh.mass)
    link1_parts = [(shank, shank.com), (thigh, shank.length + thigh.com)]
    c1 = sum(2.0 * s.mass * d for s, d in link1_parts) / m1
    j1 = sum(2.0 * (s.inertia + s.mass * (d - c1) ** 2) for s, d in link1_parts)

    shoulder = SHOULDER_HEIGHT_MM[sex] / REFERENCE_STATURE_MM[sex] * height_m
    half_width = SHOULDER_HALF_WIDTH_FRACTION[sex] * height_m if plane == "frontal" else 0.0

    # (segment, count, vertical position of its COM above the hip, lateral offset)
    parts: list[tuple[Segment, float, float, float]] = [
        (trunk, 1.0, trunk.com, 0.0),
        (head, 1.0, trunk.length + head.com, 0.0),
    ]
    if pose == "I":
        below = 0.0
        for arm in arms:
            parts.append((arm, 2.0, shoulder - below - arm.com, half_width))
            below += arm.length
    elif pose == "T":
        outward = 0.0
        for arm in arms:
            lateral = half_width + outward + arm.com if plane == "frontal" else 0.0
            parts.append((arm, 2.0, shoulder, lateral))
            outward += arm.length
    else:
        raise ValueError(f"pose must be 'I' or 'T', got {pose!r}")

    m2 = sum(count * s.mass for s, count, _, _ in parts)
    c2 = sum(count * s.mass * z for s, count, z, _ in parts) / m2
    j2 = sum(
        count * (s.inertia + s.mass * ((z - c2) ** 2 + lateral**2))
        for s, count, z, lateral in parts
    )
    return LumpedParams(
        m1=m1,
        m2=m2,
        c1=c1,
        c2=c2,
        j1=j1,
        j2=j2,
        L1=shank.length + thigh.length,
        L2=trunk.length + head.length,
        L_COM=COM_HEIGHT_FRACTION * height_m,
    )
