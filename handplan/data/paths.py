"""Validation paths as the evaluation protocol reads them: real states and the actions recorded along them.

    paths = paths_from_file("testpaths_cyl35_d_v0.pkl")     # [EvalPath(states (M, 13), actions (N, 2), name)]
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.ndimage import median_filter, uniform_filter1d

from handplan.data.dataset import load_any
from handplan.data.rum import parse_rum_name, read_validation_paths
from handplan.layout import T42_LAYOUT, StateLayout, wrap_angle

#: the reference smooths real paths over about 2 s (21 steps at 10 Hz) before scoring against them
SMOOTH_WINDOW = 21

@dataclass
class EvalPath:
    """One validation path: states (M, 13), actions (N >= M - 1, 2) (a hand of d fingers: the
    columns of its `layout`, d actions); `success` the file's flag (False where the object dropped
    before the path's end; None when the file has none)."""

    states: np.ndarray
    actions: np.ndarray
    name: str = ""
    success: bool | None = None
    layout: StateLayout = T42_LAYOUT

    @property
    def start(self) -> np.ndarray:
        return self.states[0]


def paths_from_file(path, only: Sequence[int] | None = None) -> list[EvalPath]:
    """Validation paths of a RUM file (or the episodes of any file `load_any` reads)."""
    name = Path(path).name
    parsed = parse_rum_name(path)
    if parsed is not None and parsed.kind == "testpaths":
        vp = read_validation_paths(path)
        out = [EvalPath(np.asarray(s, float), np.asarray(a, float), f"{name}[{i}]", bool(ok))
               for i, (a, s, ok) in enumerate(zip(vp.action_seqs, vp.state_paths, vp.success))]
    else:
        out = []
        for i, ep in enumerate(load_any(path).episodes()):
            width = ep.layout.state_dim  # the RUM 13 on the T42
            states = np.vstack([ep.states[:, :width], ep.next_states[-1:, :width]])
            out.append(EvalPath(states, ep.actions, f"{name}[{i}]", layout=ep.layout))
    if only is not None:
        out = [out[i] for i in only]
    return out


#: at most this many episodes are fingerprinted in a model file (real data has tens; a big sim set is
#: never scored against its own episodes, and its list would bloat the file)
MAX_FINGERPRINTS = 10_000


def start_fingerprint(row) -> str:
    """A short digest of a path's first state: the same recorded path, whatever file or name it came in."""
    r = np.round(np.nan_to_num(np.asarray(row, dtype=float)[:13], nan=-1e300), 6) + 0.0  # -0.0 reads as 0.0
    return hashlib.sha1(r.tobytes()).hexdigest()[:12]


def episode_fingerprints(dataset) -> list[str] | None:
    """The fingerprints of a dataset's episodes (their first states); None past `MAX_FINGERPRINTS`."""
    if dataset.n_episodes > MAX_FINGERPRINTS:
        return None
    return [start_fingerprint(ep.states[0]) for ep in dataset.episodes()]


def starts_trained_on(info: dict, starts) -> list[int]:
    """Indices of the paths whose first states (`starts`, one row each) are among the episodes a model's
    `info` says it was trained on (`trained_on_episodes`)."""
    seen = set(info.get("trained_on_episodes") or ())
    return [i for i, row in enumerate(starts) if start_fingerprint(row) in seen] if seen else []


def smooth_series(v: np.ndarray, window: int, *, angle: bool = False, bridge: bool = True) -> np.ndarray:
    """The one smoother: a series (M,) or (M, c) along its steps (axis 0), a centred moving median
    over `window` steps, then a moving mean (at the ends the nearest value repeats).

    Steps without a value (NaN) stay NaN. For the filters they are bridged linearly (`bridge`: a gap
    shifts no step in time and does not spread over whole windows; what the evaluation scores
    against), or left out (`bridge=False`, 1-D only: the finite steps smoothed as one series; what
    training's targets are). `angle`: the series is an angle (rad), unwrapped for the filters and
    wrapped back. A series too short to smooth (bridged: under 3 steps; left out: under 3 finite
    ones) comes back as it is; a bridged column with no value at all, as NaN throughout.
    """
    v = np.asarray(v, dtype=float)
    if not bridge:
        out = v.copy()
        ok = np.isfinite(v)
        if ok.sum() < 3:
            return out
        w = np.unwrap(v[ok]) if angle else v[ok]
        w = _median_then_mean(w, window)
        out[ok] = wrap_angle(w) if angle else w
        return out
    if window <= 1 or len(v) < 3:
        return v.copy()
    lost = ~np.isfinite(v)
    filled = v.copy()
    cols, lost_cols = filled.reshape(len(v), -1), lost.reshape(len(v), -1)
    for c in range(cols.shape[1]):
        have = np.flatnonzero(~lost_cols[:, c])
        if len(have) == 0:
            return np.full_like(v, np.nan)
        if len(have) < len(v):
            cols[:, c] = np.interp(np.arange(len(v)), have, cols[have, c])
    if angle:
        filled = np.unwrap(filled, axis=0)
    out = _median_then_mean(filled, window)
    if angle:
        out = wrap_angle(out)
    out[lost] = np.nan
    return out


def _median_then_mean(v: np.ndarray, window: int) -> np.ndarray:
    med = median_filter(v, size=(window,) + (1,) * (v.ndim - 1), mode="nearest")
    return uniform_filter1d(med, size=window, axis=0, mode="nearest")


def smooth_positions(xy: np.ndarray, window: int = SMOOTH_WINDOW) -> np.ndarray:
    """(M, 2) positions (or any (M, c) columns) smoothed as the evaluation scores against them
    (`smooth_series`, gaps bridged): a centred moving median, then a moving mean."""
    return smooth_series(xy, window)
