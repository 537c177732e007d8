"""Strict JSON for every file the tools write: a value that is not a finite number (NaN, +-inf: "no value",
e.g. the time to goal when no episode reached the goal) is written as ``null``, so any JSON parser reads it.

``json.dumps(..., allow_nan=False)`` underneath: a non-finite float that slipped through would raise, not
write ``NaN``."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path


def strict(obj):
    """``obj`` with every non-finite float replaced by None (recursively through dicts, lists and tuples;
    numpy scalars and arrays become Python numbers and lists)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    if hasattr(obj, "tolist") and callable(obj.tolist):  # numpy scalar / array, 0-d torch tensor
        return strict(obj.tolist())
    return obj


def dumps(obj, **kwargs) -> str:
    """Strict JSON text of ``obj`` (``null`` for NaN/inf)."""
    return json.dumps(strict(obj), allow_nan=False, **kwargs)


def write_json(path: str | os.PathLike, obj, indent: int | None = 2) -> Path:
    """Write ``obj`` to ``path`` as strict JSON; returns the path."""
    path = Path(path)
    path.write_text(dumps(obj, indent=indent) + "\n")
    return path
