"""Shared fixtures: the reference data folder (skipped with a reason when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DOSSANTOS = SHARED / "reference" / "data" / "dossantos2017"


@pytest.fixture(scope="session")
def dossantos_dir() -> Path:
    """Folder of the dos Santos 2017 reference trials; skips when ../shared is absent."""
    if not DOSSANTOS.is_dir():
        pytest.skip(f"reference data not found at {DOSSANTOS} (../shared is absent)")
    return DOSSANTOS
