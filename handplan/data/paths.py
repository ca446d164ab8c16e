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
from handplan.layout import T42_LAYOUT, StateLayout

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


def smooth_positions(xy: np.ndarray, window: int = SMOOTH_WINDOW) -> np.ndarray:
    """(M, 2) positions smoothed by a centred moving median, then a moving mean.

    Steps without a position (NaN: the tracker lost a marker) are bridged linearly for the filters, so
    they do not spread over whole windows, and stay NaN in the result: they are not scored."""
    if window <= 1 or len(xy) < 3:
        return xy.copy()
    lost = ~np.isfinite(xy)
    filled = xy.copy()
    for c in range(xy.shape[1]):
        have = np.flatnonzero(~lost[:, c])
        if len(have) == 0:
            return np.full_like(xy, np.nan)
        if len(have) < len(xy):
            filled[:, c] = np.interp(np.arange(len(xy)), have, xy[have, c])
    med = median_filter(filled, size=(window, 1), mode="nearest")
    out = uniform_filter1d(med, size=window, axis=0, mode="nearest")
    out[lost] = np.nan
    return out
