"""Compact JSON for bus payloads and MCAP records: one encoder for the whole runtime.

Every payload the runtime writes (bus samples, markers, recorder records, command replies)
is compact UTF-8 JSON (``separators=(",", ":")``, ASCII only, so a payload never contains a
raw newline: :mod:`runtime.bus` joins batched samples with ``b"\\n"``). JSON has no NaN or
infinity: a non-finite float becomes ``null`` (:func:`finite`). NumPy scalars and arrays,
bytes (base64) and paths are converted by :func:`default`.

:func:`dumps` is on the hot path (one call per device sample, ~14 000 per second in a fast
dry run), so it reuses one C encoder built once instead of building a fresh
``json.JSONEncoder`` per call as ``json.dumps(obj, separators=..., default=...)`` does; the
output is identical.
"""

from __future__ import annotations

import base64
import dataclasses
import enum
import json
import math
from collections.abc import Mapping
from json import encoder as _encoder
from pathlib import Path
from typing import Any

__all__ = ["default", "dumps", "finite", "plain"]


def default(value: Any) -> Any:
    """``json`` fallback: NumPy scalars/arrays, bytes (base64 text), paths; else TypeError."""
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, bytes | bytearray):
        return base64.b64encode(bytes(value)).decode()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def finite(value: Any) -> Any:
    """``value`` with every NaN or infinite float replaced by ``None`` (recursively)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value


def plain(value: Any) -> Any:
    """Plain JSON-ready data: dataclasses as dicts, enums by lower-case name, NaN as None."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, enum.Enum):
        return value.name.lower()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    return value


_STRICT = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=default,
                           check_circular=False)
_C_ENCODER = None
if _encoder.c_make_encoder is not None:  # CPython: build the C encoder once, reuse it
    _C_ENCODER = _encoder.c_make_encoder(
        None, default, _encoder.encode_basestring_ascii, None, ":", ",", False, False, False)


def dumps(obj: Any) -> bytes:
    """Compact JSON bytes of ``obj``; non-finite floats become ``null``."""
    try:
        if _C_ENCODER is not None and isinstance(obj, dict):
            return "".join(_C_ENCODER(obj, 0)).encode()
        return _STRICT.encode(obj).encode()
    except ValueError:  # NaN or infinity somewhere (JSON has none)
        return _STRICT.encode(finite(obj)).encode()
