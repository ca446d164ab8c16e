"""Episodes and transitions: the unit every learner and classifier consumes.

An `Episode` is one grasp, run until the object dropped or the run stopped:
row k is the transition `(states[k], actions[k]) -> next_states[k]`. A
`Dataset` (see `handplan.data.dataset`) is many episodes flattened into
transition rows with an episode id per row; the helpers here work on both.

States are rows in their hand's layout (`handplan.layout`: the RUM one for
the T42, `hand_layout(d)` for a hand of d fingers); raw files may carry
extra trailing columns, which episodes keep and never interpret. Readers keep NaN
(lost markers) as they are; `drop_nan_transitions` removes them on request.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Iterable, Sequence

import numpy as np

from handplan.errors import InputError
from handplan.layout import ACTION_DIM, CONTROL_PERIOD, STATE_COLUMNS, STATE_DIM, T42_LAYOUT, StateLayout, \
    column_indices

#: bits of `Episode.step_flags`: a step recorded on the real hand that is not what it seems
STEP_FLAGS = {
    "late": 1,  # the observation came more than half a control period after its tick
    "missing": 2,  # the servos' reading failed: loads are NaN
    "marker_lost": 4,  # the camera did not see a marker (or one jumped): its columns are NaN
}

if TYPE_CHECKING:  # only for annotations: dataset.py imports this module
    from handplan.data.dataset import Dataset


@dataclass
class Episode:
    """One grasp as N consecutive transitions.

    states:       (N, D) float, D >= 13, RUM layout then any unknown columns
                  (a hand of d fingers: D >= `layout.state_dim`)
    actions:      (N, d) float, d = 2 on the T42
    next_states:  (N, D) float
    time_stamps:  (N,) float, seconds
    episode_number: the id the source gave this episode
    failed:       the episode ended with the object dropping, so its last
                  transition (row N-1) is the failure
    step_flags:   (N,) uint8 or None: what went wrong on each step of a recorded
                  episode (`STEP_FLAGS`: late, missing, marker lost); None for
                  episodes that cannot go wrong that way (the sim)
    layout:       the hand's state layout (the T42's RUM one by default)
    """

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    time_stamps: np.ndarray | None = None  # None: synthesised at 10 Hz from 0
    episode_number: int = 0
    failed: bool = False
    step_flags: np.ndarray | None = None
    layout: StateLayout = T42_LAYOUT

    def __post_init__(self):
        source = f"episode {self.episode_number}"
        width = self.layout.state_dim
        self.states = float_matrix(self.states, source, "states", min_cols=width)
        n = len(self.states)
        self.next_states = float_matrix(self.next_states, source, "next_states", min_cols=width, rows=n)
        self.actions = float_matrix(self.actions, source, "actions", cols=self.layout.action_dim, rows=n)
        if self.time_stamps is None:
            self.time_stamps = np.arange(n, dtype=float) * CONTROL_PERIOD
        self.time_stamps = np.asarray(self.time_stamps, dtype=float).reshape(-1)
        if len(self.time_stamps) != n:
            raise InputError(source, "time_stamps", f"expected shape ({n},), got ({len(self.time_stamps)},)")
        self.episode_number = int(self.episode_number)
        self.failed = bool(self.failed)
        if self.step_flags is not None:
            self.step_flags = np.asarray(self.step_flags).reshape(-1).astype(np.uint8)
            if len(self.step_flags) != n:
                raise InputError(source, "step_flags", f"expected shape ({n},), got ({len(self.step_flags)},)")

    def head(self, n: int) -> "Episode":
        """The first `n` transitions, not failed (a run that ends inside an episode keeps its start)."""
        flags = None if self.step_flags is None else self.step_flags[:n]
        return replace(self, states=self.states[:n], actions=self.actions[:n], next_states=self.next_states[:n],
                       time_stamps=self.time_stamps[:n], failed=False, step_flags=flags)

    def __len__(self) -> int:
        return len(self.states)


def real_array(value) -> np.ndarray:
    """`value` as a float array; TypeError for complex numbers (casting them
    would silently drop the imaginary part), TypeError/ValueError for
    anything else that is not numbers."""
    arr = np.asarray(value)
    if arr.dtype.kind == "c":
        raise TypeError("complex numbers, expected real ones")
    return arr.astype(float, copy=False)


def float_matrix(value, source: str, field: str, *, cols: int | None = None,
                 min_cols: int | None = None, rows: int | None = None) -> np.ndarray:
    """`value` as a 2-D float array with exactly `cols` or at least `min_cols`
    columns (and `rows` rows if given), or an InputError(source, field)
    saying what shape was expected. An empty sequence is a (0, cols) array."""
    want_cols = str(cols) if cols is not None else f"{min_cols}+"
    want_rows = "N" if rows is None else str(rows)
    try:
        arr = real_array(value)
    except (TypeError, ValueError) as exc:
        raise InputError(source, field, f"expected a numeric array of shape ({want_rows}, {want_cols}) ({exc})") from None
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, cols or min_cols or 0)
    if (arr.ndim != 2 or (cols is not None and arr.shape[1] != cols)
            or (min_cols is not None and arr.shape[1] < min_cols)
            or (rows is not None and arr.shape[0] != rows)):
        raise InputError(source, field, f"expected shape ({want_rows}, {want_cols}), got {arr.shape}")
    return arr


def episode_to_transitions(episodes: Iterable[Episode], columns: int = STATE_DIM,
                           actions: int = ACTION_DIM) -> dict[str, np.ndarray]:
    """Flatten episodes into transition arrays.

    Returns a dict of `states (N, columns)`, `actions (N, actions)`,
    `next_states (N, columns)`, `failed (N,) bool` (True only on the last
    row of a failed episode) and `episode (N,) int64` (the episode numbers).
    Columns past `columns` are dropped (the handplan dataset keeps the 13
    RUM columns).
    """
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("states", "actions", "next_states", "failed", "episode")}
    for ep in episodes:
        n = len(ep)
        failed = np.zeros(n, dtype=bool)
        if ep.failed and n:
            failed[-1] = True
        parts["states"].append(ep.states[:, :columns])
        parts["actions"].append(ep.actions)
        parts["next_states"].append(ep.next_states[:, :columns])
        parts["failed"].append(failed)
        parts["episode"].append(np.full(n, ep.episode_number, dtype=np.int64))
    empty = {
        "states": np.zeros((0, columns)), "actions": np.zeros((0, actions)),
        "next_states": np.zeros((0, columns)), "failed": np.zeros(0, dtype=bool),
        "episode": np.zeros(0, dtype=np.int64),
    }
    return {k: (np.concatenate(v) if v else empty[k]) for k, v in parts.items()}


def new_episode_mask(episode: np.ndarray) -> np.ndarray:
    """(N,) bool: row i of an (N,) episode-id array starts a new episode block."""
    episode = np.asarray(episode)
    if len(episode) == 0:
        return np.zeros(0, dtype=bool)
    return np.r_[True, episode[1:] != episode[:-1]]


def episode_starts(episode: np.ndarray) -> np.ndarray:
    """(N,) int: for each row of an (N,) episode-id array, the index of its
    episode's first row."""
    new = new_episode_mask(episode)
    # block number of each row, then that block's first index
    return np.flatnonzero(new)[np.cumsum(new) - 1]


def initial_state_context(dataset: "Dataset") -> np.ndarray:
    """(N, 13): for every transition the first state of its episode.

    The initial grasp state tells a model where this particular grasp sits on
    the object; the reference found it essential for real-hand data.
    """
    return dataset.states[episode_starts(dataset.episode)]


def select_features(states: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """(N, len(names)) columns of RUM-layout `states` (N, 13+) picked by name."""
    idx = feature_indices(names)
    states = np.asarray(states)
    if states.ndim != 2 or states.shape[1] < STATE_DIM:
        raise InputError("features", None, f"expected states of shape (N, {STATE_DIM}+), got {states.shape}")
    return states[:, idx]


def default_features(circular: bool, fingers: int = 2) -> list[str]:
    """The features the reference models used: position and loads (one per
    actuator of a hand of `fingers` fingers), plus the angle for objects whose
    orientation is observable (not circular)."""
    names = ["x", "y", *(f"load{k}" for k in range(1, fingers + 1))]
    if not circular:
        names.insert(2, "angle")
    return names


def fail_labels(dataset: "Dataset", k_before: int = 0) -> np.ndarray:
    """(N,) bool: the failing transitions and the `k_before` steps before each,
    within the same episode (a classifier learns to see a drop coming)."""
    if k_before < 0:
        raise InputError("fail_labels", "k_before", f"expected a count >= 0, got {k_before}")
    labels = dataset.failed.copy()
    starts = episode_starts(dataset.episode)
    for i in np.flatnonzero(dataset.failed):
        labels[max(starts[i], i - k_before): i + 1] = True
    return labels


def drop_nan_transitions(data, columns: Sequence[str] | None = None):
    """Remove transitions with NaN in the given state columns (both state and
    next state) or in the action.

    `data` is a `Dataset` or an `Episode`; `columns` are layout names (default:
    all 13 RUM columns; trailing unknown columns are never checked). Returns
    `(cleaned, n_dropped)` with `cleaned` of the same type. A dropped failing
    row takes its failure label with it: the row cannot be learned from.
    """
    idx = list(range(STATE_DIM)) if columns is None else feature_indices(columns)
    bad = (np.isnan(data.states[:, idx]).any(axis=1) | np.isnan(data.next_states[:, idx]).any(axis=1)
           | np.isnan(data.actions).any(axis=1))
    n_bad = int(bad.sum())
    if n_bad == 0:
        return data, 0
    keep = ~bad
    if isinstance(data, Episode):
        failed = data.failed and bool(keep[-1])
        return replace(data, states=data.states[keep], actions=data.actions[keep],
                       next_states=data.next_states[keep], time_stamps=data.time_stamps[keep],
                       failed=failed), n_bad
    return data.subset(keep), n_bad


def feature_indices(names: Sequence[str]) -> list[int]:
    """`layout.column_indices`, but an unknown name is an InputError naming it
    and listing the valid ones."""
    if isinstance(names, str):  # one name, not a sequence of letters
        names = [names]
    try:
        return column_indices(names)
    except KeyError:
        bad = next(n for n in names if n not in STATE_COLUMNS)
        raise InputError("features", str(bad), f"unknown feature; valid ones are {', '.join(STATE_COLUMNS)}") from None
