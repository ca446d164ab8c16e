"""Plain JSON for summaries and result files: NaN as null, numpy values as Python ones."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def finite(v):
    """`v` with every non-finite float replaced by None (JSON has no NaN), recursively."""
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite(x) for x in v]
    if isinstance(v, np.ndarray):
        return finite(v.tolist())
    if isinstance(v, np.generic):
        return v.item()
    return v


def json_default(v):
    """`json.dump(default=...)` for numpy values and paths; anything else is an error (files)."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


def summary_default(v):
    """`json_default`, then any other value as its text (command summaries on stdout)."""
    try:
        return json_default(v)
    except TypeError:
        return str(v)
