"""Plain JSON values for written documents (``metrics.json``, ``study.json``, CLI output).

:func:`json_ready` turns numpy scalars and arrays into Python numbers and lists and every
non-finite float into ``None`` (JSON has no NaN), recursively through mappings and sequences.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np


def json_ready(value: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays to Python, NaN/inf to None (null)."""
    if isinstance(value, Mapping):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, np.generic):
        return json_ready(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
