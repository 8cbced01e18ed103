"""The one JSON writer of the package's output files (summary.json, bench.json, compare.json, ...).

Strict JSON, which every reader accepts: a non-finite float (NaN, ±inf: a metric that does not
apply, a diverged rollout) is written as null; NumPy and JAX arrays and scalars as numbers and
lists; anything else by its str(). Written atomically (a temporary file, then a rename), so an
interrupted job never leaves half a file.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plain_json", "write_json"]


def _default(o: Any) -> Any:
    if isinstance(o, np.generic) or hasattr(o, "__array__"):
        return np.asarray(o).tolist()
    return str(o)


def _null_non_finite(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, Mapping):
        return {k: _null_non_finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_null_non_finite(v) for v in o]
    return o


def plain_json(obj: Any) -> Any:
    """obj as plain JSON values (dicts, lists, numbers, strings, None for non-finite floats)."""
    return _null_non_finite(json.loads(json.dumps(obj, default=_default)))


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write obj to path as indented strict JSON (non-finite floats as null), atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(plain_json(obj), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path
