"""Failure labels: which (state, action) rows led to a drop, as classifier inputs.

Two sources:

- a handplan dataset (or any file `load_any` reads): the transition on which
  an episode failed and the `k_before` transitions before it are labelled
  "fail" (`handplan.data.transitions.fail_labels`): in the simulator a drop
  is only declared `drop_no_contact_steps` (3) steps after the object left a
  finger, and the move that caused it came earlier still, so k = 0 would
  label a state where the object is already gone. Rows are grouped by
  episode, so train/test splits never share an episode;
- a RUM failure-classifier file (`classifier_data_t42_<obj>_d.obj`):
  feature rows and labels (positive = fail) with its own train/test split.
  Its columns are taken as [state features..., action 1, action 2]: 6
  columns are x, y, load1, load2, 7 add the angle (x, y, angle, load1,
  load2); other widths need explicit `features`.

Inputs are the state features (default x, y, load1, load2, plus the angle
for objects that are not circular) followed by the two action columns.

Failures are rare (about one transition in 4,000 in naive sim data), so
classifiers are trained and scored on balanced data: every fail row and an
equal-size random sample of the other rows (`balanced_split`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from handplan.data import rum
from handplan.data.dataset import load_any
from handplan.data.rum import split_hand
from handplan.data.transitions import default_features, fail_labels, feature_indices
from handplan.errors import InputError
from handplan.files import open_regular
from handplan.layout import STATE_COLUMNS
from handplan.objects import get_object

__all__ = [
    "ACTION_INPUTS", "action_inputs", "DEFAULT_K_BEFORE", "FailureData", "LabelledFile", "default_features_for",
    "from_dataset", "from_classifier_data", "load_labelled", "check_contrast", "balanced_split",
    "balance", "merge",
]

#: names of the two action inputs that follow the state features
ACTION_INPUTS = ("a1", "a2")


def action_inputs(fingers: int = 2) -> tuple[str, ...]:
    """The action input names of a hand of `fingers` fingers (one per actuator): a1, a2 on the T42."""
    return ACTION_INPUTS if fingers == 2 else tuple(f"a{k}" for k in range(1, fingers + 1))
#: label the failing transition and this many before it (see the module docstring
#: and benchmarks/bench_failure.py for the measurement behind 5)
DEFAULT_K_BEFORE = 5


@dataclass
class FailureData:
    """Labelled classifier inputs.

    X (N, D): the state `features` then the two actions; y (N,) bool, True =
    fail; groups (N,) int: rows sharing a group (an episode) stay on one side
    of a split.
    """

    X: np.ndarray
    y: np.ndarray
    groups: np.ndarray
    features: list[str]
    object: str | None = None
    source: str = "<memory>"
    k_before: int | None = None
    info: dict = field(default_factory=dict)
    fingers: int = 2  # the hand's: one action input per actuator

    def __post_init__(self):
        self.X = np.asarray(self.X, dtype=float)
        self.y = np.asarray(self.y).astype(bool).reshape(-1)
        self.groups = np.asarray(self.groups, dtype=np.int64).reshape(-1)
        self.features = list(self.features)
        d = len(self.features) + self.fingers
        if self.X.ndim != 2 or self.X.shape[1] != d:
            raise InputError(self.source, "features",
                             f"expected {d} columns ({', '.join(self.inputs)}), got shape {self.X.shape}")
        if len(self.y) != len(self.X) or len(self.groups) != len(self.X):
            raise InputError(self.source, "labels", "one label and one group per row expected")

    def __len__(self) -> int:
        return len(self.X)

    @property
    def inputs(self) -> list[str]:
        return list(self.features) + list(action_inputs(self.fingers))

    @property
    def n_fail(self) -> int:
        return int(self.y.sum())

    @property
    def n_ok(self) -> int:
        return int(len(self.y) - self.y.sum())

    def subset(self, rows) -> "FailureData":
        rows = np.asarray(rows)
        return FailureData(self.X[rows], self.y[rows], self.groups[rows], self.features, self.object,
                           self.source, self.k_before, dict(self.info), self.fingers)


def default_features_for(object_name: str | None, fingers: int = 2) -> list[str]:
    """x, y, load1, load2 (a hand of d fingers: load1 .. loadd), with the angle inserted after y for
    objects that are not circular. Unknown objects are treated as circular (no angle)."""
    circular = True
    if object_name:
        base, _ = split_hand(object_name)
        try:
            circular = bool(get_object(base).circular)
        except InputError:
            circular = True
    return default_features(circular, fingers)


def _check_features(features: Sequence[str], source: str, columns: Sequence[str] = STATE_COLUMNS) -> list[str]:
    features = [f.strip() for f in features]
    bad = [f for f in features if f not in columns]
    if bad:
        raise InputError(source, "features", f"unknown state column {bad[0]!r}; valid ones are {', '.join(columns)}")
    if len(set(features)) != len(features):
        raise InputError(source, "features", "a feature is listed twice")
    if not features:
        raise InputError(source, "features", "expected at least one state feature")
    return features


def from_dataset(dataset, features: Sequence[str] | None = None, k_before: int = DEFAULT_K_BEFORE,
                 source: str | None = None) -> FailureData:
    """Labelled inputs of every transition of a `Dataset` (rows with NaN in
    the features or the action are dropped; a dropped failing row takes its
    label with it)."""
    source = source or str(dataset.metadata.get("source") or "dataset")
    obj = dataset.metadata.get("object")
    if not isinstance(k_before, (int, np.integer)) or isinstance(k_before, bool) or k_before < 0:
        raise InputError("k_before", None, f"expected a count >= 0, got {k_before!r}")
    layout = dataset.layout
    features = (_check_features(features, source, layout.columns) if features
                else default_features_for(obj, layout.fingers))
    labels = fail_labels(dataset, int(k_before))
    idx = feature_indices(features) if layout.fingers == 2 else [layout.columns.index(f) for f in features]
    X = np.hstack([dataset.states[:, idx], dataset.actions])
    keep = np.isfinite(X).all(axis=1)
    info = {"transitions": len(dataset), "episodes": int(dataset.n_episodes), "failed_episodes": int(dataset.failed.sum()),
            "dropped_nan": int((~keep).sum())}
    return FailureData(X[keep], labels[keep], dataset.episode[keep], features, obj, source, int(k_before), info,
                       layout.fingers)


def from_classifier_data(data, features: Sequence[str] | None = None, object_name: str | None = None
                         ) -> tuple[FailureData, FailureData]:
    """(train, test) from a RUM `ClassifierData`; labels > 0 mean fail.
    Rows have no episode information, so each row is its own group."""
    source = data.source
    d = data.train_data.shape[1]
    n_state = d - len(ACTION_INPUTS)
    if features:
        features = _check_features(features, source)
        if len(features) != n_state:
            raise InputError(source, "train_data",
                             f"has {d} columns but the features {','.join(features)} plus 2 actions make "
                             f"{len(features) + 2}")
    elif n_state == 4:
        features = ["x", "y", "load1", "load2"]
    elif n_state == 5:
        features = ["x", "y", "angle", "load1", "load2"]
    else:
        raise InputError(source, "train_data", f"has {d} columns; cannot tell which state features they are "
                                               f"(6 = x,y,load1,load2 + actions, 7 adds angle): pass --features "
                                               f"with {n_state} names")
    parts = []
    offset = 0
    for split in ("train", "test"):
        X = np.asarray(getattr(data, f"{split}_data"), dtype=float)
        y = np.asarray(getattr(data, f"{split}_labels"), dtype=float) > 0
        keep = np.isfinite(X).all(axis=1)
        groups = np.arange(len(X)) + offset
        offset += len(X)
        parts.append(FailureData(X[keep], y[keep], groups[keep], features, object_name, f"{source} ({split})",
                                 None, {"rows": len(X), "dropped_nan": int((~keep).sum())}))
    return parts[0], parts[1]


@dataclass
class LabelledFile:
    """One input file's labelled rows: `data` (all rows), or for a RUM
    classifier file its own `train` and `test` split."""

    path: str
    object: str | None
    data: FailureData | None = None
    train: FailureData | None = None
    test: FailureData | None = None

    @property
    def features(self) -> list[str]:
        return (self.data or self.train).features


def _object_name(parsed) -> str | None:
    if parsed is None:
        return None
    return parsed.object if parsed.hand == "blue" else f"{parsed.object}_{parsed.hand}"


def load_labelled(path, features: Sequence[str] | None = None, k_before: int = DEFAULT_K_BEFORE) -> LabelledFile:
    """Labelled rows of any file handplan reads: a handplan dataset, RUM raw
    episodes or validation paths (through `load_any`), or a RUM classifier file."""
    path = Path(path)
    source = str(path)
    if _is_pickle_classifier_file(path):
        cd = rum.parse_classifier_data(rum.load_pickle(path), source)
        obj = _object_name(rum.parse_rum_name(path))
        train, test = from_classifier_data(cd, features, obj)
        return LabelledFile(source, obj, train=train, test=test)
    dataset = load_any(path)
    data = from_dataset(dataset, features, k_before, source=source)
    return LabelledFile(source, data.object, data=data)


def _is_pickle_classifier_file(path: Path) -> bool:
    parsed = rum.parse_rum_name(path)
    if parsed is not None and parsed.kind == "classifier":
        return True
    if parsed is not None or path.suffix == ".npz":
        return False
    # an unrecognised name: look at the content (pickles start with 0x80 or "(")
    try:
        with open_regular(path, what="data file") as f:
            head = f.read(2)
    except InputError:  # the reader it falls through to says what is wrong
        return False
    if not head or head[:1] not in (b"\x80", b"(", b"]", b"}"):
        return False
    try:
        return rum.rum_kind(rum.load_pickle(path)) == "classifier"
    except InputError:
        return False


def check_contrast(data: FailureData, what: str | None = None) -> None:
    """InputError unless the data has both fail and non-fail rows."""
    where = what or data.source
    k = f" (k_before={data.k_before})" if data.k_before is not None else ""
    if len(data) == 0:
        raise InputError(where, None, "no usable rows (empty, or every row has NaN in the features)")
    if data.n_fail == 0:
        raise InputError(where, "failed", f"no failures in the data: nothing to learn a drop from "
                                          f"({len(data)} rows; collect longer or with --strategy shoot)")
    if data.n_ok == 0:
        raise InputError(where, "failed", f"every row is labelled a failure{k}: nothing to contrast it with"
                                          + (" (lower --k-before)" if data.k_before else ""))


def merge(parts: Sequence[FailureData], what: str) -> FailureData:
    """One FailureData of several with the same inputs; groups are kept apart."""
    parts = list(parts)
    first = parts[0]
    for p in parts[1:]:
        if p.features != first.features:
            raise InputError(p.source, "features",
                             f"mismatched feature sets: {','.join(p.features)} here, {','.join(first.features)} in "
                             f"{first.source} ({what})")
    groups, offset = [], 0
    for p in parts:
        _, g = np.unique(p.groups, return_inverse=True)
        groups.append(g + offset)
        offset += int(g.max()) + 1 if len(g) else 0
    info = {"parts": [p.source for p in parts]}
    ks = {p.k_before for p in parts}
    return FailureData(np.vstack([p.X for p in parts]), np.concatenate([p.y for p in parts]),
                       np.concatenate(groups), first.features, first.object,
                       ", ".join(p.source for p in parts), ks.pop() if len(ks) == 1 else None, info)


def balance(data: FailureData, rng: np.random.Generator, negatives_per_failure: float = 1.0) -> FailureData:
    """Every fail row and a random sample of the others, `negatives_per_failure`
    times as many (all of them when there are fewer); rows keep their order."""
    fail = np.flatnonzero(data.y)
    ok = np.flatnonzero(~data.y)
    n_ok = min(len(ok), int(round(negatives_per_failure * len(fail))))
    if len(fail) > len(ok) and negatives_per_failure <= 1.0:
        # more failures than others: sample the failures down instead
        fail = rng.choice(fail, size=len(ok), replace=False)
        n_ok = len(ok)
    rows = np.sort(np.concatenate([fail, rng.choice(ok, size=n_ok, replace=False)]))
    return data.subset(rows)


def balanced_split(data: FailureData, test_fraction: float = 0.25, seed: int = 0,
                   negatives_per_failure: float = 1.0) -> tuple[FailureData, FailureData]:
    """(train, test), both balanced, split by group (episode).

    Groups with a failure are shuffled and `test_fraction` of them (at least
    one, leaving at least two for training) go to the test side; the other
    groups are split in the same proportion. Each side then keeps all its
    fail rows and an equal number of random non-fail rows from its own groups.
    """
    check_contrast(data)
    if not 0.0 < test_fraction < 1.0:
        raise InputError("test_fraction", None, f"expected a fraction in (0, 1), got {test_fraction}")
    rng = np.random.default_rng(seed)
    fail_groups = np.unique(data.groups[data.y])
    other_groups = np.setdiff1d(np.unique(data.groups), fail_groups)
    if len(fail_groups) < 3:
        raise InputError(data.source, "failed",
                         f"only {len(fail_groups)} episode(s) with a failure; need at least 3 (2 to train, 1 to "
                         "test): collect more data")
    n_test_fail = min(max(1, int(round(test_fraction * len(fail_groups)))), len(fail_groups) - 2)
    test_groups = set(rng.permutation(fail_groups)[:n_test_fail].tolist())
    n_test_other = int(round(test_fraction * len(other_groups)))
    test_groups |= set(rng.permutation(other_groups)[:n_test_other].tolist())
    is_test = np.isin(data.groups, np.fromiter(test_groups, dtype=np.int64, count=len(test_groups)))
    train, test = data.subset(np.flatnonzero(~is_test)), data.subset(np.flatnonzero(is_test))
    for side, name in ((train, "training"), (test, "test")):
        if side.n_ok == 0:
            raise InputError(data.source, "failed", f"the {name} episodes hold only failure rows; "
                                                    "collect more data or lower --k-before")
    return (balance(train, rng, negatives_per_failure), balance(test, rng, 1.0))
