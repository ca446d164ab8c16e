"""A tracked run's file (`handplan track --out run.json`): its figures and every step.

    {"format": "handplan-track", "version": 1, "object": "cyl35", "hand": "blue",
     "figures": {...}, "rows": [[x, y, angle, ...], ...], "actions": [[a1, a2], ...],
     "targets": [...], "predicted": [...], "p_fail": [...], "compute_ms": [...]}

`rows` are the T + 1 observed state rows (the start first; null where the
camera saw nothing), `actions` the T actions applied, `targets` and
`predicted` the controller's intermediate goal and the model's predicted next
position at each step (null where none), `p_fail` the gate's P(fail) of each
applied action, `compute_ms` the controller's time per step.

A run is data too: `load_any` reads it as one episode (`run_episode`), so
`data info`, `train`, `classify` and `view --data` take tracked runs, real
ones included, as they take collections.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handplan.data.transitions import Episode
from handplan.errors import InputError
from handplan.files import open_regular
from handplan.jsonable import finite, summary_default
from handplan.layout import ACTION_DIM, STATE_DIM
from handplan.outputs import atomic_write

RUN_FORMAT = "handplan-track"
RUN_VERSION = 1
#: the per-step arrays, their columns (None: one value per step)
STEP_ARRAYS = {"actions": ACTION_DIM, "targets": 2, "predicted": 2, "p_fail": None, "compute_ms": None}


@dataclass
class TrackedRun:
    object: str | None
    hand: str | None
    figures: dict
    rows: np.ndarray  # (T + 1, D >= 13)
    actions: np.ndarray  # (T, 2)
    targets: np.ndarray  # (T, 2)
    predicted: np.ndarray  # (T, 2)
    p_fail: np.ndarray  # (T,)
    compute_ms: np.ndarray  # (T,)

    @property
    def dropped(self) -> bool:
        return self.figures.get("stop") == "dropped"


def _listed(a: np.ndarray) -> list:
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        return [float(v) if math.isfinite(v) else None for v in a]
    return [_listed(r) for r in a]


def write_run(path, run: TrackedRun) -> None:
    """Write `run` atomically as JSON (non-finite numbers as null)."""
    doc = {"format": RUN_FORMAT, "version": RUN_VERSION, "object": run.object, "hand": run.hand,
           "figures": run.figures, "rows": _listed(run.rows)}
    doc.update({name: _listed(getattr(run, name)) for name in STEP_ARRAYS})
    text = json.dumps(finite(doc), default=summary_default)
    atomic_write(path, lambda f: f.write(text.encode("utf-8")))


def is_run_document(doc) -> bool:
    return isinstance(doc, dict) and doc.get("format") == RUN_FORMAT


def read_run(path) -> TrackedRun:
    """Read and check a run file; InputError naming the file and the field on any problem."""
    source = str(path)
    with open_regular(Path(path), what="track run file") as f:
        try:
            doc = json.loads(f.read().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(source, None, f"not a track run file (not JSON: {exc})") from None
    return run_from_document(doc, source)


def run_from_document(doc, source: str) -> TrackedRun:
    if not is_run_document(doc):
        raise InputError(source, "format", f"expected {RUN_FORMAT!r} (a file of `handplan track --out`)")
    if doc.get("version") != RUN_VERSION:
        raise InputError(source, "version", f"expected {RUN_VERSION}, got {doc.get('version')!r}")
    rows = _array(doc, "rows", source, min_cols=STATE_DIM)
    if len(rows) < 1:
        raise InputError(source, "rows", "expected at least the start row")
    steps = {name: _array(doc, name, source, cols=cols, n=len(rows) - 1) for name, cols in STEP_ARRAYS.items()}
    figures = doc.get("figures", {})
    if not isinstance(figures, dict):
        raise InputError(source, "figures", f"expected a mapping, got {type(figures).__name__}")
    names = {}
    for key in ("object", "hand"):
        value = doc.get(key)
        if value is not None and not isinstance(value, str):
            raise InputError(source, key, f"expected a name, got {value!r}")
        names[key] = value
    return TrackedRun(figures=figures, rows=rows, **names, **steps)


def _array(doc, name, source, *, cols=None, min_cols=None, n=None) -> np.ndarray:
    """doc[name] as floats (null as NaN): one value per entry (`cols` None), or rows of `cols` (or
    at least `min_cols`) columns; `n` entries when given."""
    if name not in doc:
        raise InputError(source, name, "missing")
    matrix = cols is not None or min_cols is not None
    try:
        entries = doc[name]
        a = np.array([[np.nan if v is None else v for v in r] for r in entries] if matrix else
                     [np.nan if v is None else v for v in entries], dtype=float)
    except (TypeError, ValueError):
        raise InputError(source, name, f"expected {'rows of numbers' if matrix else 'numbers'} (or null)") from None
    if matrix and a.ndim == 1 and not a.size:
        a = a.reshape(0, cols or min_cols)
    width_ok = a.ndim == 2 and (a.shape[1] == cols if cols is not None else a.shape[1] >= (min_cols or 0))
    if (matrix and not width_ok) or (not matrix and a.ndim != 1):
        want = f"{cols}" if cols is not None else f"at least {min_cols}" if matrix else ""
        raise InputError(source, name, f"expected {'rows of ' + want + ' columns' if matrix else 'one number a step'}, "
                                       f"got shape {a.shape}")
    if n is not None and len(a) != n:
        raise InputError(source, name, f"expected {n} entries (one per step), got {len(a)}")
    return a


def run_episode(run: TrackedRun) -> Episode:
    """The run as one episode of transitions (row k, action k) -> row k + 1; failed when it dropped."""
    return Episode(states=run.rows[:-1], actions=run.actions, next_states=run.rows[1:], failed=run.dropped)
