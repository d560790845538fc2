"""de Leva lumped parameters reproduce the published fit's lumped_params."""

from __future__ import annotations

import json

import pytest

from biomech.anthropometry import ankle_hip_lumped
from biomech.presets import body_model


def test_lumped_params_match_published(dossantos_dir):
    ref = json.loads((dossantos_dir / "bestfit_summary.json").read_text())["lumped_params"]
    ours = ankle_hip_lumped(68.7, 1.61).as_dict()
    for key, value in ref.items():
        assert ours[key] == pytest.approx(value, rel=1e-12), key


def test_frontal_plane_and_pose_change_inertia_only_sensibly():
    sag = ankle_hip_lumped(70.0, 1.75)
    frt = ankle_hip_lumped(70.0, 1.75, plane="frontal")
    tpose = ankle_hip_lumped(70.0, 1.75, plane="frontal", pose="T")
    assert sag.m1 == frt.m1 and sag.m2 == frt.m2 and sag.c2 == frt.c2
    assert frt.j2 > sag.j2  # arms beside the trunk add m w^2
    assert tpose.j2 > frt.j2  # abducted arms are further out
    assert tpose.c2 > sag.c2  # arms raised to shoulder height


def test_scaling_and_errors():
    a = ankle_hip_lumped(60.0, 1.6)
    b = ankle_hip_lumped(120.0, 1.6)
    assert b.m1 == pytest.approx(2 * a.m1) and b.c1 == pytest.approx(a.c1)
    with pytest.raises(ValueError):
        ankle_hip_lumped(-1.0, 1.7)
    with pytest.raises(ValueError, match="unknown preset"):
        body_model("standing")
