"""The eight failure classifiers of the reference work, trained, scored, saved.

Each is a scikit-learn pipeline (StandardScaler, then the model) on
state-action inputs (`handplan.failure.labels`), trained on balanced data.
Its probability of "fail" is calibrated because the gate thresholds it:

    name            model                                          P(fail) from
    gp              GaussianProcessClassifier, c·RBF (one length   Laplace predictive probability
                    scale per input), on a stratified random       (no further calibration)
                    subset of at most 1,000 training rows (exact
                    Laplace GPC costs O(n^3) per optimiser step;
                    no sparse approximation)
    decision-tree   DecisionTreeClassifier(max_depth=8,            sigmoid (Platt) over the leaf
                    min_samples_leaf=3)                            frequencies
    linear-svm      LinearSVC(C=1)                                 sigmoid over the margin
    rbf-svm         SVC(rbf, C=10, gamma="scale")                  sigmoid over the margin
    adaboost        AdaBoost (SAMME), 100 depth-2 trees, rate 0.5  sigmoid over the vote
    random-forest   RandomForest, 100 trees, max_depth=12          sigmoid over the mean vote
    knn             k-NN, k=9 (fewer on tiny data), Euclidean      sigmoid over the neighbour fraction
    nn              MLP 32x32 ReLU, L2 1e-2, L-BFGS                sigmoid over its output

Sigmoid calibration is `CalibratedClassifierCV(method="sigmoid",
ensemble=False)`: the model is fitted on all training rows and the sigmoid
on its 5-fold cross-validated scores, the folds grouped by episode (rows of
one episode are near copies; ungrouped folds would fit an over-confident
sigmoid). Isotonic calibration is available (`calibration="isotonic"`) but
needs more calibration rows than balanced failure sets usually have.

The GP's query cost grows as n^2 (about 0.2 ms per state-action at 1,000
points, 0.05 ms at 500), so on large data it can miss the gate's 0.1 ms
budget; `compare.select` then prefers an equally accurate faster model.

After training, each classifier is converted to numpy arrays
(`handplan.failure.compiled`): that form answers queries (fast, no sklearn
per-call overhead) and is what a classifier file stores.

Classifier files are `.npz` archives read with `allow_pickle=False` (no
pickled objects anywhere, so loading one cannot run code): a JSON header
(format, version, kind, classifier name, features, threshold default,
calibration, training metrics and provenance) plus the model's arrays.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from handplan import __version__
from handplan.data.header_npz import check_finite, read_header_npz
from handplan.errors import InputError
from handplan.failure.compiled import (Calibration, CompiledModel, ModelFormatError, compile_calibration,
                                       compile_estimator, model_from_arrays)
from handplan.failure.labels import FailureData, action_inputs, check_contrast
from handplan.jsonable import json_default
from handplan.layout import MAX_FINGERS, T42_LAYOUT, column_indices, hand_layout
from handplan.outputs import atomic_write

__all__ = [
    "CLASSIFIER_NAMES", "CLASSIFIERS", "ClassifierSpec", "FailureClassifier", "train_classifier",
    "evaluate", "parse_classifier_names", "FILE_FORMAT", "FILE_VERSION", "GP_MAX_POINTS",
    "DEFAULT_THRESHOLD", "query_time",
]

FILE_FORMAT = "handplan-failure-classifier"
FILE_VERSION = 1
#: GP classification is fitted on at most this many random training rows
GP_MAX_POINTS = 1000
DEFAULT_THRESHOLD = 0.5
_CV_FOLDS = 5
_GP_OPTIMISER_STEPS = 40


@dataclass(frozen=True)
class ClassifierSpec:
    name: str
    title: str
    #: the reference's drop-prediction accuracy on its simulated cylinder (its Table 3), percent
    reference_sim: float
    #: the reference's drop-prediction accuracy range over the real objects (its Table 3), percent
    reference_real: tuple[float, float]
    calibration: str  # "sigmoid" or "none"
    calibration_note: str
    build: Callable[[int, int, int], Any]  # (n_train, n_inputs, seed) -> unfitted sklearn estimator


def _gp(n, d, seed):
    from sklearn.gaussian_process import GaussianProcessClassifier
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel

    # anisotropic length scales: the inputs (positions, loads, actions) matter on different scales
    # bounded amplitude: failure data is often separable, and an unbounded amplitude
    # then grows without end while the Laplace mode-finding stops converging
    return GaussianProcessClassifier(ConstantKernel(1.0, (1e-2, 50.0)) * RBF(np.ones(d), (0.1, 50.0)),
                                     optimizer=_bounded_lbfgs, random_state=seed, max_iter_predict=50)


def _bounded_lbfgs(obj_func, initial_theta, bounds):
    """sklearn's default hyperparameter optimiser (L-BFGS-B on the log marginal
    likelihood) with an iteration cap: on separable data it creeps towards
    the bounds for hundreds of iterations without changing the predictions."""
    from scipy.optimize import minimize

    res = minimize(obj_func, initial_theta, method="L-BFGS-B", jac=True, bounds=bounds,
                   options={"maxiter": _GP_OPTIMISER_STEPS})
    return res.x, res.fun


def _tree(n, d, seed):
    from sklearn.tree import DecisionTreeClassifier

    return DecisionTreeClassifier(max_depth=8, min_samples_leaf=3, random_state=seed)


def _linear_svm(n, d, seed):
    from sklearn.svm import LinearSVC

    return LinearSVC(C=1.0, max_iter=20_000, random_state=seed)


def _rbf_svm(n, d, seed):
    from sklearn.svm import SVC

    return SVC(kernel="rbf", C=10.0, gamma="scale")


def _adaboost(n, d, seed):
    from sklearn.ensemble import AdaBoostClassifier
    from sklearn.tree import DecisionTreeClassifier

    return AdaBoostClassifier(DecisionTreeClassifier(max_depth=2), n_estimators=100, learning_rate=0.5,
                              random_state=seed)


def _forest(n, d, seed):
    from sklearn.ensemble import RandomForestClassifier

    return RandomForestClassifier(n_estimators=100, max_depth=12, n_jobs=1, random_state=seed)


def _knn(n, d, seed):
    from sklearn.neighbors import KNeighborsClassifier

    # every calibration fold must still have well over k rows
    k = max(1, min(9, n // 3))
    return KNeighborsClassifier(n_neighbors=k, weights="uniform", algorithm="brute")


def _mlp(n, d, seed):
    from sklearn.neural_network import MLPClassifier

    return MLPClassifier(hidden_layer_sizes=(32, 32), alpha=1e-2, solver="lbfgs", max_iter=3000, random_state=seed)


_PLATT = "sigmoid (Platt) on 5-fold episode-grouped cross-validated scores"
CLASSIFIERS: dict[str, ClassifierSpec] = {s.name: s for s in (
    ClassifierSpec("gp", "Gaussian process", 98.7, (94.5, 97.7), "none",
                   f"none: Laplace GP predictive probability (GP fitted on <= {GP_MAX_POINTS} random training rows)",
                   _gp),
    ClassifierSpec("decision-tree", "Decision tree", 91.2, (77.9, 92.6), "sigmoid",
                   f"{_PLATT} (leaf frequencies are over-confident)", _tree),
    ClassifierSpec("linear-svm", "Linear SVM", 78.7, (62.2, 78.1), "sigmoid",
                   f"{_PLATT} (margins are not probabilities)", _linear_svm),
    ClassifierSpec("rbf-svm", "RBF SVM", 97.5, (91.9, 96.5), "sigmoid",
                   f"{_PLATT} (margins are not probabilities)", _rbf_svm),
    ClassifierSpec("adaboost", "AdaBoost", 91.2, (80.0, 93.5), "sigmoid",
                   f"{_PLATT} (boosted votes crowd the middle)", _adaboost),
    ClassifierSpec("random-forest", "Random forest", 92.5, (73.8, 88.2), "sigmoid",
                   f"{_PLATT} (mean votes rarely reach 0 or 1)", _forest),
    ClassifierSpec("knn", "k-NN", 97.5, (87.5, 95.8), "sigmoid",
                   f"{_PLATT} (neighbour fractions come in steps of 1/k)", _knn),
    ClassifierSpec("nn", "Neural net", 92.5, (78.7, 91.1), "sigmoid",
                   f"{_PLATT} (a small-data MLP is over-confident)", _mlp),
)}
CLASSIFIER_NAMES: tuple[str, ...] = tuple(CLASSIFIERS)


def parse_classifier_names(text: str | None, flag: str = "classifiers") -> list[str]:
    """"all" (or None) -> all eight, else a comma-separated list of names."""
    if not text or text.strip() == "all":
        return list(CLASSIFIER_NAMES)
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in CLASSIFIERS]
    if bad or not names:
        raise InputError(flag, None, f"unknown classifier {bad[0] if bad else text!r}; expected all or a "
                                     f"comma-separated list of {', '.join(CLASSIFIER_NAMES)}")
    return list(dict.fromkeys(names))


# --------------------------------------------------------------------------- the fitted classifier

class FailureClassifier:
    """A trained failure classifier: P(fail | state, action).

    `p_fail(states (B, 13+), actions (B, 2)) -> (B,)` picks `features` from
    RUM-layout states; `p_fail_inputs(X (B, D))` takes the input matrix
    directly (features then actions). `estimator` is the sklearn estimator
    when the classifier was trained in this process (None after `load`).
    """

    def __init__(self, name: str, features: Sequence[str], mean: np.ndarray, scale: np.ndarray,
                 model: CompiledModel, calibration: Calibration, threshold: float = DEFAULT_THRESHOLD,
                 metrics: dict | None = None, info: dict | None = None, estimator: Any = None):
        self.name = name
        self.features = list(features)
        self.mean = np.asarray(mean, float).reshape(-1)
        self.scale = np.asarray(scale, float).reshape(-1)
        self.model = model
        self.calibration = calibration
        self.threshold = float(threshold)
        self.metrics = dict(metrics or {})
        self.info = dict(info or {})
        self.estimator = estimator
        #: the hand's layout (rows of d fingers, d actions; the T42's RUM one unless `info` says otherwise)
        self.layout = hand_layout(self._fingers(self.info.get("fingers", 2)))
        self.action_dim = self.layout.action_dim
        d = len(self.features) + self.action_dim
        if self.mean.shape != (d,) or self.scale.shape != (d,) or model.n_inputs != d:
            raise ModelFormatError(f"{name}: scaler or model width does not match {d} inputs")
        if not np.all(self.scale > 0):
            raise ModelFormatError(f"{name}: scaler has non-positive scales")
        self._idx = np.asarray(column_indices(self.features) if self.layout == T42_LAYOUT
                               else [self.layout.columns.index(f) for f in self.features])

    @staticmethod
    def _fingers(value) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or not 2 <= value <= MAX_FINGERS:
            raise ModelFormatError(f"info.fingers: expected a finger count in [2, {MAX_FINGERS}], got {value!r}")
        return value

    @property
    def inputs(self) -> list[str]:
        return self.features + list(action_inputs(self.action_dim))

    @property
    def object(self) -> str | None:
        return self.info.get("object")

    def inputs_from(self, states, actions) -> np.ndarray:
        """(B, D) input matrix from RUM states (B, 13+) or (13+,) and actions (B, 2) or (2,)."""
        s = np.asarray(states, dtype=float)
        a = np.asarray(actions, dtype=float)
        if s.ndim == 1:
            s = s[None, :]
        if a.ndim == 1:
            a = a[None, :]
        width, m = self.layout.state_dim, self.action_dim
        if s.ndim != 2 or s.shape[1] < width:
            raise InputError("p_fail", "states", f"expected shape (B, {width}), got {np.shape(states)}")
        if a.ndim != 2 or a.shape[1] != m:
            raise InputError("p_fail", "actions", f"expected shape (B, {m}), got {np.shape(actions)}")
        if len(a) != len(s):
            if len(a) == 1:
                a = np.broadcast_to(a, (len(s), m))
            elif len(s) == 1:
                s = np.broadcast_to(s, (len(a), s.shape[1]))
            else:
                raise InputError("p_fail", "actions", f"{len(a)} actions for {len(s)} states")
        X = np.empty((len(s), len(self._idx) + m))
        X[:, :len(self._idx)] = s[:, self._idx]
        X[:, len(self._idx):] = a
        return X

    def p_fail_inputs(self, X: np.ndarray) -> np.ndarray:
        """(B,) P(fail) for an input matrix X (B, D) (features then actions).
        A row with NaN gets P(fail) = 1: a state the tracker lost is not safe."""
        X = np.asarray(X, dtype=float)
        Z = (X - self.mean) / self.scale  # as StandardScaler does (trees compare in float32)
        bad = ~np.isfinite(Z).all(axis=1)
        if bad.any():
            Z = np.where(bad[:, None], 0.0, Z)
        p = self.calibration(self.model.score(Z))
        p = np.clip(p, 0.0, 1.0)
        if bad.any():
            p[bad] = 1.0
        return p

    def p_fail(self, states, actions) -> np.ndarray:
        return self.p_fail_inputs(self.inputs_from(states, actions))

    @property
    def per_step(self) -> bool:
        """Whether `step_drop` is a calibrated per-step probability (the classifier knows the fail
        fraction of its data before balancing and its label window); classifiers trained before
        that was recorded, or on data whose fraction is unknown, give their P(fail) unchanged."""
        return all(self.info.get(k) is not None for k in ("base_rate", "train_fail_rate", "k_before"))

    def step_drop(self, p_fail) -> np.ndarray:
        """P(the object drops on this one step) from the classifier's P(fail).

        P(fail) answers "a drop within the label window" (the failing step and the `k_before`
        before it) on balanced data, so multiplied along a plan it is far too large. It is first
        moved to the fail fraction of the data before balancing (the odds scaled by the ratio of
        the two fractions' odds: Bayes' rule with the prior changed), then spread evenly over the
        window's k_before + 1 steps: 1 - (1 - q)^(1 / (k_before + 1)). The fraction is that of the
        collection's rows, not of a plan's: a plan that keeps to safer states than random
        exploration still gets a conservative figure."""
        p = np.clip(np.asarray(p_fail, dtype=float), 0.0, 1.0)
        if not self.per_step:
            return p
        base, rate = self.info["base_rate"], self.info["train_fail_rate"]
        ratio = (base / (1.0 - base)) / (rate / (1.0 - rate))
        with np.errstate(divide="ignore", invalid="ignore"):
            odds = np.where(p < 1.0, p / np.maximum(1.0 - p, 1e-300), np.inf) * ratio
            q = np.where(np.isinf(odds), 1.0, odds / (1.0 + odds))
        return 1.0 - (1.0 - q) ** (1.0 / (int(self.info["k_before"]) + 1))

    def describe(self) -> str:
        spec = CLASSIFIERS.get(self.name)
        return f"{spec.title if spec else self.name} on {','.join(self.inputs)}"

    # ------------------------------------------------------------------ files

    def header(self) -> dict:
        return {
            "format": FILE_FORMAT, "version": FILE_VERSION, "kind": "failure-classifier",
            "classifier": self.name, "model_kind": self.model.kind, "model_params": self.model.params,
            "features": self.features, "inputs": self.inputs, "threshold": self.threshold,
            "calibration": self.calibration.to_dict(), "metrics": self.metrics, "info": self.info,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }

    def save(self, path) -> Path:
        """Write the classifier file atomically (see the module docstring)."""
        path = Path(path)
        header = self.header()
        header["handplan_version"] = __version__
        try:
            text = json.dumps(header, default=json_default, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise InputError(path, "header", f"cannot be stored as JSON ({exc})") from None
        payload = {"__header__": np.array(text), "scale_mean": self.mean, "scale_std": self.scale}
        payload.update({f"model.{k}": np.asarray(v) for k, v in self.model.arrays.items()})
        payload.update(self.calibration.arrays())
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(path, None, f"cannot create folder {path.parent}: {exc.strerror}") from None
        atomic_write(path, lambda f: np.savez(f, **payload))
        return path

    @classmethod
    def load(cls, path) -> "FailureClassifier":
        """Read a classifier file; InputError naming the file and the field on any problem."""
        source = str(path)
        header, arrays = read_header_npz(path, "failure-classifier")
        check_finite(arrays, source, infinite_ok=("model.threshold",))  # a tree's leaves: +-inf
        if not isinstance(header, dict) or header.get("format") != FILE_FORMAT:
            got = header.get("format") if isinstance(header, dict) else None
            hint = " (a transition model? load it with handplan.dynamics.load_model)" if got else ""
            raise InputError(source, "format", f"expected {FILE_FORMAT!r}, got {got!r}{hint}")
        if header.get("version") != FILE_VERSION:
            raise InputError(source, "version", f"this handplan reads classifier format version {FILE_VERSION}, "
                                                f"the file has {header.get('version')!r}")
        try:
            model_arrays = {k[len("model."):]: v for k, v in arrays.items() if k.startswith("model.")}
            model = model_from_arrays(header["model_kind"], header["model_params"], model_arrays)
            calibration = Calibration.from_saved(header.get("calibration") or {}, arrays)
            features = header["features"]
            if not isinstance(header.get("info") or {}, dict):
                raise ModelFormatError("info: expected a mapping")
            layout = hand_layout(cls._fingers((header.get("info") or {}).get("fingers", 2)))
            unknown = [f for f in features if f not in layout.columns] if isinstance(features, list) else None
            if unknown is None or unknown:
                raise InputError(source, "features", f"expected state columns of a hand of {layout.fingers} fingers "
                                                     f"({', '.join(layout.columns)}), got {features!r}")
            clf = cls(header["classifier"], features, arrays["scale_mean"], arrays["scale_std"], model,
                      calibration, float(header.get("threshold", DEFAULT_THRESHOLD)), header.get("metrics"),
                      header.get("info"))
            # the arrays fit together only if a prediction runs: one at the training mean
            p = clf.p_fail_inputs(clf.mean[None])
        except KeyError as exc:
            raise InputError(source, str(exc.args[0]).strip("'\""), "missing or unknown entry") from None
        except ModelFormatError as exc:
            raise InputError(source, "model", str(exc)) from None
        except (TypeError, ValueError) as exc:
            raise InputError(source, "header", f"malformed ({exc})") from None
        except IndexError as exc:
            raise InputError(source, "model", f"arrays that do not fit together ({exc})") from None
        if not (np.isfinite(p).all() and np.isfinite([calibration.a, calibration.b]).all()):
            raise InputError(source, "calibration", "gives a non-finite failure probability; expected finite a, b")
        if not 0.0 <= clf.threshold <= 1.0:
            raise InputError(source, "threshold", f"expected a probability in [0, 1], got {clf.threshold}")
        return clf


# --------------------------------------------------------------------------- training

def _cv_splits(y: np.ndarray, groups: np.ndarray, seed: int) -> tuple[list, str]:
    """Calibration folds: stratified and grouped by episode when there are
    enough failure episodes, else stratified by row."""
    from sklearn.model_selection import StratifiedGroupKFold, StratifiedKFold

    fail_groups = len(np.unique(groups[y == 1]))
    n_min = int(min(y.sum(), len(y) - y.sum()))
    if fail_groups >= 2:
        k = min(_CV_FOLDS, fail_groups)
        splits = list(StratifiedGroupKFold(n_splits=k, shuffle=True, random_state=seed).split(y, y, groups))
        if all(len(np.unique(y[tr])) == 2 for tr, _ in splits):
            return splits, f"{k}-fold, grouped by episode"
    if n_min < 2:
        raise InputError("training data", "failed", "need at least 2 failure and 2 other rows to calibrate")
    k = min(_CV_FOLDS, n_min)
    return list(StratifiedKFold(n_splits=k, shuffle=True, random_state=seed).split(y, y)), f"{k}-fold by row"


def train_classifier(name: str, train: FailureData, seed: int = 0, calibration: str | None = None,
                     gp_max_points: int = GP_MAX_POINTS, threshold: float = DEFAULT_THRESHOLD) -> FailureClassifier:
    """Fit classifier `name` on (balanced) training data; returns it in numpy form
    with the fitted sklearn estimator in `.estimator`."""
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import StandardScaler
    from threadpoolctl import threadpool_limits

    if name not in CLASSIFIERS:
        raise InputError("classifier", None, f"unknown classifier {name!r}; expected one of {', '.join(CLASSIFIER_NAMES)}")
    check_contrast(train, "training data")
    spec = CLASSIFIERS[name]
    method = calibration or spec.calibration
    if method not in ("none", "sigmoid", "isotonic"):
        raise InputError("calibration", None, f"expected none, sigmoid or isotonic, got {method!r}")
    X, y, groups = train.X, train.y.astype(int), train.groups
    info: dict[str, Any] = {"object": train.object, "k_before": train.k_before, "source": train.source,
                            "train_rows": int(len(y)), "train_failures": int(y.sum()), "seed": int(seed)}
    if train.info.get("base_rate") is not None:
        # what step_drop needs to undo the balancing: the fail fraction before it and in training
        info["base_rate"] = float(train.info["base_rate"])
        info["train_fail_rate"] = float(y.mean())
    if train.fingers != 2:
        info["fingers"] = int(train.fingers)  # a hand of d fingers: its rows and d actions (the T42's: none)
    rng = np.random.default_rng(seed)
    if name == "gp" and len(y) > gp_max_points:
        # exact Laplace GPC costs O(n^3) per optimiser step: a stratified random subset
        rows = _stratified_subset(y, gp_max_points, rng)
        X, y, groups = X[rows], y[rows], groups[rows]
        info["gp_subset"] = int(len(rows))
    est = spec.build(len(y), X.shape[1], seed)
    pipe = Pipeline([("scale", StandardScaler()), ("model", est)])
    t0 = time.perf_counter()
    # one BLAS thread: the matrices are small, and a multi-threaded OpenBLAS on a
    # busy machine spins its threads and runs GP training up to 50 times slower
    with threadpool_limits(1, user_api="blas"), warnings.catch_warnings():
        # optimiser and convergence chatter (GP hyperparameters at bounds, L-BFGS iterations)
        warnings.simplefilter("ignore")
        if method == "none":
            fitted = pipe.fit(X, y)
            final, cal = pipe, Calibration("none")
            info["calibration"] = "none"
        else:
            splits, how = _cv_splits(y, groups, seed)
            fitted = CalibratedClassifierCV(pipe, method=method, cv=splits, ensemble=False).fit(X, y)
            inner = fitted.calibrated_classifiers_[0]
            final, cal = inner.estimator, compile_calibration(inner.calibrators[0])
            info["calibration"] = f"{method}, {how}"
    info["train_seconds"] = round(time.perf_counter() - t0, 3)
    scaler, model = final.named_steps["scale"], final.named_steps["model"]
    compiled = compile_estimator(model)
    clf = FailureClassifier(name, train.features, scaler.mean_, scaler.scale_, compiled, cal, threshold,
                            info=info, estimator=fitted)
    return clf


def _stratified_subset(y: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    fail, ok = np.flatnonzero(y == 1), np.flatnonzero(y == 0)
    n_fail = min(len(fail), max(1, int(round(n * len(fail) / len(y)))))
    n_ok = min(len(ok), n - n_fail)
    return np.sort(np.concatenate([rng.choice(fail, n_fail, replace=False), rng.choice(ok, n_ok, replace=False)]))


def evaluate(clf: FailureClassifier, test: FailureData, threshold: float | None = None) -> dict:
    """Scores on (balanced) held-out data: balanced accuracy, precision and
    recall of "fail", accuracy, Brier score; a row is predicted "fail" when
    P(fail) >= threshold (default the classifier's)."""
    from sklearn.metrics import accuracy_score, balanced_accuracy_score, brier_score_loss, precision_score, recall_score

    if len(test) == 0:
        raise InputError("test data", None, "no rows to evaluate on")
    t = clf.threshold if threshold is None else float(threshold)
    p = clf.p_fail_inputs(test.X)
    pred = p >= t
    y = test.y
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = {
            "balanced_accuracy": float(balanced_accuracy_score(y, pred)) if len(np.unique(y)) == 2
            else float(accuracy_score(y, pred)),
            "precision": float(precision_score(y, pred, zero_division=0)),
            "recall": float(recall_score(y, pred, zero_division=0)),
            "accuracy": float(accuracy_score(y, pred)),
            "brier": float(brier_score_loss(y, p)) if len(y) else math.nan,
        }
    out.update(test_rows=int(len(y)), test_failures=int(y.sum()), threshold=t)
    return out


def query_time(clf: FailureClassifier, batch: int = 8, repeats: int = 300, seed: int = 0) -> float:
    """Seconds per state-action of `clf.p_fail` on batches of `batch` RUM rows
    (median over `repeats` calls)."""
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(batch, clf.layout.state_dim))
    states[:, clf._idx] = clf.mean[:len(clf._idx)] + clf.scale[:len(clf._idx)] * rng.normal(size=(batch, len(clf._idx)))
    actions = rng.uniform(-1.5, 1.5, size=(batch, clf.action_dim))
    for _ in range(5):
        clf.p_fail(states, actions)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        clf.p_fail(states, actions)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) / batch
