"""Fitted failure classifiers as plain arrays, evaluated in numpy.

A scikit-learn estimator is convenient to train but slow to query one batch
at a time (every call validates its input, about 100 µs and more) and can
only be stored as a pickle, which is code. Once trained, each classifier is
converted here to the arrays its `predict_proba` needs:

    kind            arrays                                       score
    gp              Laplace GPC: training inputs, y - pi, W^1/2,  P(fail), Williams & Barber
                    Cholesky factor, kernel amplitude/length      erf approximation (as sklearn)
    trees           decision tree / random forest nodes, packed   mean leaf P(fail)
    boosted-trees   AdaBoost (SAMME) trees and their weights      weighted vote in [-1, 1]
    linear          linear SVM weights                            w·z + b
    rbf-svm         support vectors, dual coefficients, gamma     sum a_i k(sv_i, z) + b
    knn             training inputs and labels, k                 fraction of fail neighbours
    mlp             layer weights (ReLU hidden, logistic out)     P(fail)

followed by a calibration map from score to probability ("none",
"sigmoid": Platt's 1 / (1 + exp(a·s + b)), "isotonic": piecewise linear).
The numpy evaluation reproduces the sklearn estimator's `predict_proba`
(tests check 1e-6); the arrays go into an `.npz` loaded with
`allow_pickle=False`, so a classifier file can never run code.

Every function here works on *scaled* inputs Z (B, D); scaling, feature
selection and the file belong to `handplan.failure.classifier`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.linalg import solve_triangular
from scipy.special import erf, expit

__all__ = ["CompiledModel", "Calibration", "compile_estimator", "compile_calibration", "MODEL_KINDS"]

# Williams & Barber's approximation of the logistic sigmoid by five error
# functions (the constants sklearn's GaussianProcessClassifier uses)
_GP_LAMBDAS = np.array([0.41, 0.4, 0.37, 0.44, 0.39])[:, None]
_GP_COEFS = np.array([-1854.8214151, 3516.89893646, 221.29346712, 128.12323805, -2010.49422654])[:, None]


class ModelFormatError(ValueError):
    """The arrays of a stored model are inconsistent (shapes, indices)."""


def _need(arrays: dict, name: str, ndim: int, dtype_kind: str = "f") -> np.ndarray:
    if name not in arrays:
        raise ModelFormatError(f"missing array {name!r}")
    a = np.asarray(arrays[name])
    if a.ndim != ndim:
        raise ModelFormatError(f"array {name!r} should have {ndim} dimension(s), has shape {a.shape}")
    if dtype_kind == "f" and a.dtype.kind not in "fiu":
        raise ModelFormatError(f"array {name!r} should hold numbers, has dtype {a.dtype}")
    if dtype_kind == "i" and a.dtype.kind not in "iu":
        raise ModelFormatError(f"array {name!r} should hold integers, has dtype {a.dtype}")
    return a.astype(np.int64 if dtype_kind == "i" else np.float64, copy=False)


class CompiledModel:
    """Base: `score(Z) -> (B,)` for scaled inputs Z of shape (B, n_inputs)."""

    kind = "base"

    def __init__(self, params: dict, arrays: dict[str, np.ndarray]):
        self.params = dict(params)
        self.arrays = dict(arrays)

    @property
    def n_inputs(self) -> int:
        return int(self.params["n_inputs"])

    def score(self, Z: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def size(self) -> int:
        """Number of stored numbers (a rough measure of model size)."""
        return int(sum(np.asarray(a).size for a in self.arrays.values()))


# --------------------------------------------------------------------------- models

class GPModel(CompiledModel):
    """Binary Laplace GP classification with a constant x anisotropic RBF kernel."""

    kind = "gp"

    def __init__(self, params, arrays):
        super().__init__(params, arrays)
        self.X = _need(arrays, "X_train", 2)
        n, d = self.X.shape
        self.alpha = _need(arrays, "y_minus_pi", 1)
        self.w_sr = _need(arrays, "W_sr", 1)
        self.L = _need(arrays, "L", 2)
        self.length = _need(arrays, "length_scale", 1)
        self.amplitude = float(params["amplitude"])
        if (self.alpha.shape != (n,) or self.w_sr.shape != (n,) or self.L.shape != (n, n)
                or self.length.shape not in ((1,), (d,)) or d != self.n_inputs):
            raise ModelFormatError("gp arrays have inconsistent shapes")
        self._Xs = self.X / self.length
        self._Xs_sq = (self._Xs ** 2).sum(axis=1)
        # L^-1 diag(W^1/2), once: the latent variance is then one matrix product
        # per query (B = I + W^1/2 K W^1/2 has eigenvalues >= 1, so L is well conditioned)
        self._M = solve_triangular(self.L, np.diag(self.w_sr), lower=True, check_finite=False)

    def score(self, Z):
        Zs = Z / self.length
        d2 = self._Xs_sq[:, None] - 2.0 * self._Xs @ Zs.T + (Zs ** 2).sum(axis=1)[None, :]
        np.maximum(d2, 0.0, out=d2)
        K = self.amplitude * np.exp(-0.5 * d2)  # (n, B)
        mean = K.T @ self.alpha
        v = self._M @ K
        var = self.amplitude - np.einsum("ij,ij->j", v, v)
        var = np.maximum(var, 1e-12)
        alpha = 1.0 / (2.0 * var)
        gamma = _GP_LAMBDAS * mean
        integrals = (np.sqrt(np.pi / alpha) * erf(gamma * np.sqrt(alpha / (alpha + _GP_LAMBDAS ** 2)))
                     / (2.0 * np.sqrt(var * 2.0 * np.pi)))
        return (_GP_COEFS * integrals).sum(axis=0) + 0.5 * _GP_COEFS.sum()

    @classmethod
    def from_sklearn(cls, gpc) -> "GPModel":
        base = getattr(gpc, "base_estimator_", gpc)
        kernel = base.kernel_
        amplitude, length = _constant_rbf(kernel)
        X = np.asarray(base.X_train_, dtype=float)
        arrays = {
            "X_train": X,
            "y_minus_pi": np.asarray(base.y_train_, float) - np.asarray(base.pi_, float),
            "W_sr": np.asarray(base.W_sr_, float),
            "L": np.asarray(base.L_, float),
            "length_scale": np.atleast_1d(np.asarray(length, float)),
        }
        return cls({"n_inputs": X.shape[1], "amplitude": float(amplitude)}, arrays)


def _constant_rbf(kernel) -> tuple[float, Any]:
    """(amplitude, length_scale) of a `ConstantKernel * RBF` or a bare RBF kernel."""
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Product

    if isinstance(kernel, RBF):
        return 1.0, kernel.length_scale
    if isinstance(kernel, Product):
        a, b = kernel.k1, kernel.k2
        if isinstance(a, ConstantKernel) and isinstance(b, RBF):
            return a.constant_value, b.length_scale
        if isinstance(b, ConstantKernel) and isinstance(a, RBF):
            return b.constant_value, a.length_scale
    raise TypeError(f"only ConstantKernel * RBF GP kernels can be compiled, got {kernel}")


class TreesModel(CompiledModel):
    """One or many decision trees packed into flat node arrays, traversed for
    all trees at once; the score is the mean over trees of the leaf's P(fail).

    Leaves point to themselves, so a fixed number of steps (the deepest
    tree's depth) reaches every leaf. Inputs are compared in float32, as
    sklearn's trees do.
    """

    kind = "trees"

    def __init__(self, params, arrays):
        super().__init__(params, arrays)
        self.feature = _need(arrays, "feature", 1, "i")
        self.threshold = _need(arrays, "threshold", 1)
        self.left = _need(arrays, "left", 1, "i")
        self.right = _need(arrays, "right", 1, "i")
        self.value = _need(arrays, "value", 1)
        self.roots = _need(arrays, "roots", 1, "i")
        self.depth = int(params["depth"])
        n = len(self.feature)
        if not all(len(a) == n for a in (self.threshold, self.left, self.right, self.value)):
            raise ModelFormatError("tree node arrays have different lengths")
        for name, idx in (("left", self.left), ("right", self.right), ("roots", self.roots)):
            if len(idx) and (idx.min() < 0 or idx.max() >= n):
                raise ModelFormatError(f"tree array {name!r} points outside the {n} nodes")
        if n and (self.feature.min() < 0 or self.feature.max() >= self.n_inputs):
            raise ModelFormatError("tree splits on a feature the model does not have")
        if not 0 <= self.depth <= 10_000 or not len(self.roots):
            raise ModelFormatError("bad tree depth or no trees")

    def leaves(self, Z: np.ndarray) -> np.ndarray:
        """(B, T) leaf index of each input in each tree."""
        Z32 = np.asarray(Z, dtype=np.float32).astype(np.float64)
        B = len(Z32)
        node = np.broadcast_to(self.roots, (B, len(self.roots))).copy()
        rows = np.arange(B)[:, None]
        for _ in range(self.depth):
            go_left = Z32[rows, self.feature[node]] <= self.threshold[node]
            node = np.where(go_left, self.left[node], self.right[node])
        return node

    def score(self, Z):
        return self.value[self.leaves(Z)].mean(axis=1)

    @classmethod
    def from_sklearn(cls, est) -> "TreesModel":
        trees = getattr(est, "estimators_", None)
        if trees is None:
            trees = [est]
        packed = _pack_trees([t.tree_ for t in trees], fail_index=_fail_index(est))
        packed.pop("vote")
        params = {"n_inputs": int(est.n_features_in_), "depth": packed.pop("depth")}
        return cls(params, packed)


def _fail_index(est) -> int:
    classes = [int(c) for c in np.asarray(est.classes_).tolist()]
    if sorted(classes) != [0, 1]:
        raise TypeError(f"expected a binary classifier with classes (0, 1), got {classes}")
    return classes.index(1)


def _pack_trees(trees, fail_index: int) -> dict:
    feature, threshold, left, right, value, vote, roots = [], [], [], [], [], [], []
    depth, offset = 0, 0
    for t in trees:
        n = t.node_count
        leaf = t.children_left[:n] == -1
        own = np.arange(n) + offset
        f = np.where(leaf, 0, t.feature[:n]).astype(np.int64)
        thr = np.where(leaf, np.inf, t.threshold[:n])
        lft = np.where(leaf, own, t.children_left[:n] + offset)
        rgt = np.where(leaf, own, t.children_right[:n] + offset)
        v = np.asarray(t.value[:n, 0, :], dtype=float)  # (n, 2) class weights or fractions
        total = v.sum(axis=1)
        p_fail = np.divide(v[:, fail_index], total, out=np.zeros(n), where=total > 0)
        # sklearn predicts argmax of the class values (first class on ties)
        predicts_fail = (np.argmax(v, axis=1) == fail_index)
        feature.append(f); threshold.append(thr); left.append(lft); right.append(rgt)
        value.append(p_fail); vote.append(np.where(predicts_fail, 1.0, -1.0)); roots.append(offset)
        depth = max(depth, int(t.max_depth))
        offset += n
    return {
        "feature": np.concatenate(feature), "threshold": np.concatenate(threshold),
        "left": np.concatenate(left), "right": np.concatenate(right),
        "value": np.concatenate(value), "vote": np.concatenate(vote),
        "roots": np.asarray(roots, dtype=np.int64), "depth": depth,
    }


class BoostedTreesModel(TreesModel):
    """AdaBoost (SAMME, two classes): sum_t c_t · (+1 if tree t predicts fail
    else -1), c_t = 2 w_t / sum(w); equals sklearn's `decision_function`."""

    kind = "boosted-trees"

    def __init__(self, params, arrays):
        # a boosted model keeps the trees' votes (+1 fail, -1 not) in "value"
        super().__init__(params, arrays)
        self.weights = _need(arrays, "tree_weights", 1)
        if len(self.weights) != len(self.roots):
            raise ModelFormatError("one weight per boosted tree expected")

    def score(self, Z):
        return self.value[self.leaves(Z)] @ self.weights

    @classmethod
    def from_sklearn(cls, est) -> "BoostedTreesModel":
        trees = list(est.estimators_)
        weights = np.asarray(est.estimator_weights_, dtype=float)
        total = weights.sum()
        packed = _pack_trees([t.tree_ for t in trees], fail_index=_fail_index(est))
        # the sign convention of sklearn's binary decision function: positive means classes_[1]
        sign = 1.0 if _fail_index(est) == 1 else -1.0
        packed["value"] = packed.pop("vote")
        packed["tree_weights"] = sign * 2.0 * weights[:len(trees)] / total
        params = {"n_inputs": int(est.n_features_in_), "depth": packed.pop("depth")}
        return cls(params, packed)


class LinearModel(CompiledModel):
    kind = "linear"

    def __init__(self, params, arrays):
        super().__init__(params, arrays)
        self.w = _need(arrays, "coef", 1)
        self.b = float(params["intercept"])
        if self.w.shape != (self.n_inputs,):
            raise ModelFormatError("linear weights do not match the inputs")

    def score(self, Z):
        return Z @ self.w + self.b

    @classmethod
    def from_sklearn(cls, est) -> "LinearModel":
        coef = np.asarray(est.coef_, float).reshape(-1)
        return cls({"n_inputs": len(coef), "intercept": float(np.ravel(est.intercept_)[0])}, {"coef": coef})


class RBFSVMModel(CompiledModel):
    kind = "rbf-svm"

    def __init__(self, params, arrays):
        super().__init__(params, arrays)
        self.sv = _need(arrays, "support_vectors", 2)
        self.coef = _need(arrays, "dual_coef", 1)
        self.gamma = float(params["gamma"])
        self.b = float(params["intercept"])
        if self.sv.shape[1:] != (self.n_inputs,) or self.coef.shape != (len(self.sv),):
            raise ModelFormatError("support vectors and dual coefficients do not match")
        self._sv_sq = (self.sv ** 2).sum(axis=1)

    def score(self, Z):
        d2 = (Z ** 2).sum(axis=1)[:, None] - 2.0 * Z @ self.sv.T + self._sv_sq[None, :]
        np.maximum(d2, 0.0, out=d2)
        return np.exp(-self.gamma * d2) @ self.coef + self.b

    @classmethod
    def from_sklearn(cls, est) -> "RBFSVMModel":
        if est.kernel != "rbf":
            raise TypeError(f"expected an RBF-kernel SVC, got kernel {est.kernel!r}")
        sv = np.asarray(est.support_vectors_, float)
        params = {"n_inputs": sv.shape[1], "gamma": float(est._gamma), "intercept": float(est.intercept_[0])}
        return cls(params, {"support_vectors": sv, "dual_coef": np.asarray(est.dual_coef_, float).reshape(-1)})


class KNNModel(CompiledModel):
    """Uniform-weight k nearest neighbours (Euclidean): fraction of fail neighbours."""

    kind = "knn"

    def __init__(self, params, arrays):
        super().__init__(params, arrays)
        self.X = _need(arrays, "X_train", 2)
        self.y = _need(arrays, "is_fail", 1)
        self.k = int(params["k"])
        if self.X.shape[1:] != (self.n_inputs,) or self.y.shape != (len(self.X),) or not 1 <= self.k <= len(self.X):
            raise ModelFormatError("knn arrays or k inconsistent")
        self._X_sq = (self.X ** 2).sum(axis=1)

    def score(self, Z):
        d2 = (Z ** 2).sum(axis=1)[:, None] - 2.0 * Z @ self.X.T + self._X_sq[None, :]
        nearest = np.argpartition(d2, self.k - 1, axis=1)[:, :self.k]
        return self.y[nearest].mean(axis=1)

    @classmethod
    def from_sklearn(cls, est) -> "KNNModel":
        if est.weights != "uniform":
            raise TypeError("only uniform-weight k-NN can be compiled")
        if est.effective_metric_ != "euclidean":
            raise TypeError(f"only Euclidean k-NN can be compiled, got {est.effective_metric_!r}")
        X = np.asarray(est._fit_X, float)
        fail = _fail_index(est)
        is_fail = (np.asarray(est._y) == fail).astype(float)
        return cls({"n_inputs": X.shape[1], "k": int(est.n_neighbors)}, {"X_train": X, "is_fail": is_fail})


class MLPModel(CompiledModel):
    kind = "mlp"
    _ACTIVATIONS = {
        "relu": lambda h: np.maximum(h, 0.0),
        "tanh": np.tanh,
        "logistic": expit,
        "identity": lambda h: h,
    }

    def __init__(self, params, arrays):
        super().__init__(params, arrays)
        n_layers = int(params["n_layers"])
        if not 1 <= n_layers <= 100:
            raise ModelFormatError("bad layer count")
        self.W = [_need(arrays, f"W{i}", 2) for i in range(n_layers)]
        self.b = [_need(arrays, f"b{i}", 1) for i in range(n_layers)]
        width = self.n_inputs
        for W, b in zip(self.W, self.b):
            if W.shape[0] != width or b.shape != (W.shape[1],):
                raise ModelFormatError("layer shapes do not chain")
            width = W.shape[1]
        if width != 1:
            raise ModelFormatError("the last layer must have one output")
        if params["activation"] not in self._ACTIVATIONS:
            raise ModelFormatError(f"unknown activation {params['activation']!r}")
        self._act = self._ACTIVATIONS[params["activation"]]

    def score(self, Z):
        h = Z
        for W, b in zip(self.W[:-1], self.b[:-1]):
            h = self._act(h @ W + b)
        return expit(h @ self.W[-1] + self.b[-1])[:, 0]

    @classmethod
    def from_sklearn(cls, est) -> "MLPModel":
        if est.out_activation_ != "logistic" or _fail_index(est) != 1:
            raise TypeError("expected a binary MLPClassifier")
        arrays = {}
        for i, (W, b) in enumerate(zip(est.coefs_, est.intercepts_)):
            arrays[f"W{i}"], arrays[f"b{i}"] = np.asarray(W, float), np.asarray(b, float)
        params = {"n_inputs": int(est.coefs_[0].shape[0]), "n_layers": len(est.coefs_), "activation": est.activation}
        return cls(params, arrays)


MODEL_KINDS: dict[str, type[CompiledModel]] = {
    m.kind: m for m in (GPModel, TreesModel, BoostedTreesModel, LinearModel, RBFSVMModel, KNNModel, MLPModel)
}


def compile_estimator(est) -> CompiledModel:
    """The numpy form of a fitted (unscaled-input) sklearn estimator whose
    score the calibration maps to P(fail)."""
    from sklearn.ensemble import AdaBoostClassifier, RandomForestClassifier
    from sklearn.gaussian_process import GaussianProcessClassifier
    from sklearn.neighbors import KNeighborsClassifier
    from sklearn.neural_network import MLPClassifier
    from sklearn.svm import SVC, LinearSVC
    from sklearn.tree import DecisionTreeClassifier

    if isinstance(est, GaussianProcessClassifier):
        return GPModel.from_sklearn(est)
    if isinstance(est, (DecisionTreeClassifier, RandomForestClassifier)):
        return TreesModel.from_sklearn(est)
    if isinstance(est, AdaBoostClassifier):
        return BoostedTreesModel.from_sklearn(est)
    if isinstance(est, LinearSVC):
        return LinearModel.from_sklearn(est)
    if isinstance(est, SVC):
        return RBFSVMModel.from_sklearn(est)
    if isinstance(est, KNeighborsClassifier):
        return KNNModel.from_sklearn(est)
    if isinstance(est, MLPClassifier):
        return MLPModel.from_sklearn(est)
    raise TypeError(f"no numpy form for {type(est).__name__}")


def model_from_arrays(kind: str, params: dict, arrays: dict) -> CompiledModel:
    if kind not in MODEL_KINDS:
        raise ModelFormatError(f"unknown model kind {kind!r}; expected one of {', '.join(MODEL_KINDS)}")
    try:
        return MODEL_KINDS[kind](params, arrays)
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, ModelFormatError):
            raise
        raise ModelFormatError(f"{kind} model: {exc}") from None


# --------------------------------------------------------------------------- calibration

class Calibration:
    """score -> P(fail): "none" (the score already is a probability),
    "sigmoid" (Platt: 1 / (1 + exp(a·s + b))) or "isotonic" (a monotone
    piecewise-linear map, clipped at its ends)."""

    METHODS = ("none", "sigmoid", "isotonic")

    def __init__(self, method: str = "none", a: float = 0.0, b: float = 0.0,
                 x: np.ndarray | None = None, y: np.ndarray | None = None):
        if method not in self.METHODS:
            raise ModelFormatError(f"unknown calibration {method!r}; expected one of {', '.join(self.METHODS)}")
        self.method, self.a, self.b = method, float(a), float(b)
        self.x = np.zeros(0) if x is None else np.asarray(x, float).reshape(-1)
        self.y = np.zeros(0) if y is None else np.asarray(y, float).reshape(-1)
        if method == "isotonic" and (len(self.x) == 0 or self.x.shape != self.y.shape or np.any(np.diff(self.x) < 0)):
            raise ModelFormatError("isotonic calibration needs increasing x and one y per x")

    def __call__(self, s: np.ndarray) -> np.ndarray:
        if self.method == "sigmoid":
            return expit(-(self.a * s + self.b))
        if self.method == "isotonic":
            return np.interp(s, self.x, self.y)
        return np.clip(s, 0.0, 1.0)

    def to_dict(self) -> dict:
        return {"method": self.method, "a": self.a, "b": self.b}

    def arrays(self) -> dict[str, np.ndarray]:
        return {"calibration_x": self.x, "calibration_y": self.y} if self.method == "isotonic" else {}

    @classmethod
    def from_saved(cls, d: dict, arrays: dict) -> "Calibration":
        if d.get("method") == "isotonic":
            return cls("isotonic", x=_need(arrays, "calibration_x", 1), y=_need(arrays, "calibration_y", 1))
        return cls(d.get("method", "none"), d.get("a", 0.0), d.get("b", 0.0))

    def describe(self) -> str:
        return {"none": "none (model probability)", "sigmoid": f"sigmoid (Platt, a={self.a:.3g}, b={self.b:.3g})",
                "isotonic": f"isotonic ({len(self.x)} knots)"}[self.method]


def compile_calibration(calibrator) -> Calibration:
    """A fitted sklearn calibrator (`_SigmoidCalibration` or `IsotonicRegression`) as a `Calibration`."""
    from sklearn.isotonic import IsotonicRegression

    if isinstance(calibrator, IsotonicRegression):
        return Calibration("isotonic", x=calibrator.X_thresholds_, y=calibrator.y_thresholds_)
    if hasattr(calibrator, "a_") and hasattr(calibrator, "b_"):
        return Calibration("sigmoid", a=float(np.ravel(calibrator.a_)[0]), b=float(np.ravel(calibrator.b_)[0]))
    raise TypeError(f"no numpy form for calibrator {type(calibrator).__name__}")
