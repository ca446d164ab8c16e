"""Neural-network regressor: an MLP (optionally a deep ensemble) trained with
torch on CPU and evaluated with numpy.

Architecture (the reference's): ``d_in -> 200 -> ReLU -> 200 -> ReLU -> d_out``,
linear output; ``hidden`` changes the hidden sizes. With ``ensemble = M > 1``,
M such networks are trained side by side (one stacked torch module, each
member with its own initialisation and its own shuffling of the training
split; with ``bootstrap=True`` each member also trains on a bootstrap
resample of it). ``predict`` is the member mean; ``predict_dist`` adds the
standard deviation across members as the uncertainty.

A single network (``ensemble=1``) claims no uncertainty: its
``capabilities`` (`handplan.dynamics.uncertainty.Capability`) hold only the
CasADi form, and ``predict_dist`` raises a `CapabilityError`. An ensemble
declares a one-step and a rollout uncertainty: ``predict_each`` steps every
member on its own inputs, so that each member rolls out under its own
dynamics (``propagation = "members"``). The nets are trained on the mean
squared error and predict no variance: their spread is epistemic only.

Training (``fit``) is `handplan.dynamics.nn_training.NNTrainer`: float32
torch on CPU, Adam, early stopping on a seeded hold-out split, the batches
cut into shards computed on parallel threads; deterministic for a seed.

Inference (``predict``) never touches torch: the weights live as numpy
arrays with the biases folded into the matrices (activations carry a
constant-one row), evaluated column-wise with preallocated per-thread
buffers; one BLAS thread per Python thread, large batches split over two
threads (see `_OneBlasThread`). Batches of at least ``float32_min_rows``
rows (default 1: every batch, single samples included) are computed in
float32 (results returned as float64), within 1e-5 * (1 + |y|) of the
float64 torch forward; smaller ones in float64, matching it to ~1e-15.
A single sample reads float32 copies of the stacked weights, half the bytes:
on one core of the development machine (ensemble of three 2x200) 12.4
against 22.9 us, the mean of a 374-step rollout within 7e-7 mm of float64's;
a batch of 1,000 rows 0.80 against 1.56 ms for one 2x200 net. A model file
saved before the setting existed keeps float64 below 32 rows
(``float32_min_rows=None`` keeps every prediction in float64). torch is imported only by
the trainer and ``torch_forward``, casadi only inside ``to_casadi`` (which is
float64 always).
"""

from __future__ import annotations

import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

import numpy as np

from handplan.dynamics.nn_training import NNTrainer
from handplan.dynamics.regressor import ProgressFn, register_regressor
from handplan.dynamics.uncertainty import Capability, CapabilityError

_FORMAT = 1
# Columns evaluated per chunk in `predict` for large batches: a chunk's two
# 201-row activations (1.6 MB float32, 3.3 MB float64) stay near the 2.5 MB L2
# of the development machine; on one core 10-15 % faster per row than 4096
# for batches of 9,000-40,000 rows.
_CHUNK = 1024
# Per-thread buffer sets kept for distinct (chunk size, float type) pairs.
_MAX_BUFFER_SETS = 4
_F64 = np.dtype(np.float64)
_F32 = np.dtype(np.float32)
# Default `float32_min_rows`: batches from this size are evaluated in float32 (every batch, single
# samples included: a sample reads half the bytes, 12 against 23 us for the default ensemble).
_F32_MIN_ROWS = 1
# What a model file saved before the setting existed gets: its float64 single samples and small batches.
_F32_MIN_ROWS_BEFORE = 32


def _n_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


class _OneBlasThread:
    """While any `predict` is inside, numpy's BLAS runs one thread.

    Large batches split their rows over two Python threads instead (the
    products release the GIL). A multi-threaded OpenBLAS synchronises its
    threads inside every product, and on a busy machine one descheduled
    thread stalls the call: with another process busy, a batch of 1,000 took
    8-32 ms (median) that way against 1.7-1.9 ms with one BLAS thread, and
    on idle cores the split is faster too (0.98 against 1.11 ms). Batches
    of 2-511 rows run on the calling thread: 0.2-0.5 ms, against 0.15-0.35
    ms with BLAS threads on idle cores but 8-16 ms on busy ones (all these
    figures in float64). The limit is process-wide for the duration of the call (counted, so
    overlapping calls from several threads restore the setting once).
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._count = 0
        self._libs = None
        self._saved: list[int] = []
        self.user_threads = 1  # BLAS threads outside any predict

    def _controllers(self) -> list:
        if self._libs is None:
            try:
                from threadpoolctl import ThreadpoolController

                libs = ThreadpoolController().select(user_api="blas").lib_controllers
                self._libs = [lib for lib in libs if lib.get_num_threads() is not None]
            except Exception:  # threadpoolctl missing or unusable: leave BLAS alone
                self._libs = []
        return self._libs

    def __enter__(self) -> "_OneBlasThread":
        with self._lock:
            if self._count == 0:
                libs = self._controllers()
                self._saved = [lib.get_num_threads() for lib in libs]
                self.user_threads = max(self._saved, default=1)
                for lib in libs:
                    lib.set_num_threads(1)
            self._count += 1
        return self

    def __exit__(self, *exc) -> None:
        with self._lock:
            self._count -= 1
            if self._count == 0:
                for lib, n in zip(self._libs, self._saved):
                    lib.set_num_threads(n)


_ONE_BLAS = _OneBlasThread()


def one_blas_thread() -> _OneBlasThread:
    """The context `predict` runs in (numpy's BLAS held to one thread while inside, counted): a caller
    making many small calls in a row (the MPC's horizon of Jacobians) holds it around all of them,
    so that the thread setting is changed once, not at every call."""
    return _ONE_BLAS


_PREDICT_POOL: ThreadPoolExecutor | None = None
_PREDICT_POOL_LOCK = threading.Lock()
_PAR_MIN_ROWS = 512  # batches from this size are split over two threads


def _predict_pool() -> ThreadPoolExecutor:
    global _PREDICT_POOL
    with _PREDICT_POOL_LOCK:
        if _PREDICT_POOL is None:
            _PREDICT_POOL = ThreadPoolExecutor(1, thread_name_prefix="nn-predict")
        return _PREDICT_POOL


_CORES = _n_cores()


def _as_2d(X: np.ndarray, width: int, what: str) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != width:
        raise ValueError(f"{what} must have shape (N, {width}), got {X.shape}")
    return X


_TORCH_MODULE_CLASS = None


def _torch_module_class():
    """The stacked-ensemble MLP as a torch module (defined on first use so
    that importing this file does not import torch)."""
    global _TORCH_MODULE_CLASS
    if _TORCH_MODULE_CLASS is not None:
        return _TORCH_MODULE_CLASS
    import torch

    class StackedMLP(torch.nn.Module):
        """M independent MLPs evaluated as one: weights (M, fan_in, fan_out),
        biases (M, 1, fan_out); input (B, d_in) or (M, B, d_in), output
        (M, B, d_out)."""

        def __init__(self, weights: list[np.ndarray], biases: list[np.ndarray], dtype):
            super().__init__()
            self.weights = torch.nn.ParameterList(
                torch.nn.Parameter(torch.tensor(W, dtype=dtype)) for W in weights)
            self.biases = torch.nn.ParameterList(
                torch.nn.Parameter(torch.tensor(b[:, None, :], dtype=dtype)) for b in biases)

        def forward(self, x):
            M = self.weights[0].shape[0]
            h = x.expand(M, *x.shape) if x.dim() == 2 else x
            last = len(self.weights) - 1
            for i, (W, b) in enumerate(zip(self.weights, self.biases)):
                h = torch.baddbmm(b, h, W)
                if i < last:
                    h = torch.relu(h)
            return h

    _TORCH_MODULE_CLASS = StackedMLP
    return StackedMLP


@register_regressor("nn")
class NNRegressor:
    """MLP / deep-ensemble regressor on normalised arrays (see module doc).

    Parameters
    ----------
    hidden : hidden layer widths, default the reference's (200, 200).
    ensemble : number of members M (1 = a single network, no uncertainty).
    epochs : maximum training epochs (early stopping usually ends sooner on
        real, noisy data). 100 keeps 300,000 samples at about 70 s on 2 idle
        cores; on a smooth synthetic target epochs 100-150 only took the
        validation MSE from 7.1e-5 to 6.9e-5.
    batch_size, lr : Adam minibatch size and initial learning rate. The
        defaults (1024, 2e-3) rather than the reference's (512, 1e-3): the
        same fit quality from 5,000 to 300,000 samples, and about 30 % less
        time per epoch on 2 cores.
    weight_decay : decoupled (AdamW) weight decay; 0 disables it.
    val_fraction : share of the data held out for early stopping / the
        learning-rate schedule; 0 trains on everything for `epochs` epochs
        and keeps the final weights.
    patience : epochs without validation improvement before a member stops.
    lr_patience, lr_factor, min_lr : ReduceLROnPlateau on the mean
        validation loss.
    bootstrap : members train on bootstrap resamples of the training split
        (otherwise all see the whole split, differing in initialisation and
        shuffling only).
    seed : default seed of `fit` (its `seed` argument overrides it).
    max_seconds : optional wall-clock budget for training; reaching it ends
        training like early stopping (best weights kept). Off by default
        because it makes the result depend on machine speed.
    threads : threads computing the batch shards during fit (at most 2);
        default all available cores. The result does not depend on it.
    float32_min_rows : batches of at least this many rows (>= 1) are
        evaluated in float32 (see `inference_dtype`); None keeps every
        prediction in float64. The default 1 puts single samples in float32
        too (the stacked one-sample path on float32 copies of the weights);
        above 1, a row's prediction can differ at the float32 level (~1e-6)
        between a small and a large batch.
    """

    name = "nn"  # set again by register_regressor

    def __init__(self, hidden: tuple[int, ...] | list[int] = (200, 200), *,
                 ensemble: int = 1, epochs: int = 100, batch_size: int = 1024,
                 lr: float = 2e-3, weight_decay: float = 0.0,
                 val_fraction: float = 0.1, patience: int = 10,
                 lr_patience: int = 4, lr_factor: float = 0.5, min_lr: float = 1e-5,
                 bootstrap: bool = False, seed: int = 0,
                 max_seconds: float | None = None, threads: int | None = None,
                 float32_min_rows: int | None = _F32_MIN_ROWS):
        hidden = tuple(int(h) for h in hidden)
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden must be a non-empty tuple of positive widths, got {hidden}")
        if ensemble < 1:
            raise ValueError("ensemble must be >= 1")
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError("val_fraction must be in [0, 1)")
        if epochs < 1 or batch_size < 1:
            raise ValueError("epochs and batch_size must be >= 1")
        self.hidden = hidden
        self.ensemble = int(ensemble)
        self.epochs = int(epochs)
        self.batch_size = int(batch_size)
        self.lr = float(lr)
        self.weight_decay = float(weight_decay)
        self.val_fraction = float(val_fraction)
        self.patience = int(patience)
        self.lr_patience = int(lr_patience)
        self.lr_factor = float(lr_factor)
        self.min_lr = float(min_lr)
        self.bootstrap = bool(bootstrap)
        self.seed = int(seed)
        self.max_seconds = None if max_seconds is None else float(max_seconds)
        self.threads = None if threads is None else max(1, int(threads))
        if float32_min_rows is not None and int(float32_min_rows) < 1:
            raise ValueError(f"float32_min_rows must be >= 1 or None, got {float32_min_rows}")
        self.float32_min_rows = None if float32_min_rows is None else int(float32_min_rows)

        self.d_in: int | None = None
        self.d_out: int | None = None
        self.history: dict[str, Any] = {}
        self._W: list[np.ndarray] = []  # (M, fan_in, fan_out) float64
        self._b: list[np.ndarray] = []  # (M, fan_out) float64
        self._tls = threading.local()
        self._torch_cache = None

    # ------------------------------------------------------------------ state

    @property
    def fitted(self) -> bool:
        return bool(self._W)

    @property
    def has_uncertainty(self) -> bool:
        """True when `predict_dist` is available (an ensemble of >= 2)."""
        return self.ensemble >= 2

    @property
    def capabilities(self) -> frozenset:
        """The CasADi form and the numpy Jacobian always; one-step and rollout uncertainty for an
        ensemble of >= 2."""
        if self.ensemble >= 2:
            return frozenset({Capability.CASADI, Capability.JACOBIAN, Capability.STEP_UNCERTAINTY,
                              Capability.ROLLOUT_UNCERTAINTY})
        return frozenset({Capability.CASADI, Capability.JACOBIAN})

    #: how a rollout carries the uncertainty: every member rolled out on its own (`predict_each`)
    propagation = "members"
    #: the spread is the members' disagreement only: the nets predict no noise variance
    aleatoric = False

    def _settings(self) -> dict[str, Any]:
        return {
            "hidden": list(self.hidden), "ensemble": self.ensemble, "epochs": self.epochs,
            "batch_size": self.batch_size, "lr": self.lr, "weight_decay": self.weight_decay,
            "val_fraction": self.val_fraction, "patience": self.patience,
            "lr_patience": self.lr_patience, "lr_factor": self.lr_factor, "min_lr": self.min_lr,
            "bootstrap": self.bootstrap, "seed": self.seed, "max_seconds": self.max_seconds,
            "threads": self.threads, "float32_min_rows": self.float32_min_rows,
        }

    def config(self) -> dict:
        return {"format": _FORMAT, **self._settings(), "d_in": self.d_in, "d_out": self.d_out,
                "history": self.history}

    def arrays(self) -> dict[str, np.ndarray]:
        self._require_fitted()
        out = {}
        for i, (W, b) in enumerate(zip(self._W, self._b), start=1):
            out[f"W{i}"] = W.copy()
            out[f"b{i}"] = b.copy()
        return out

    @classmethod
    def from_saved(cls, config: dict, arrays: dict[str, np.ndarray]) -> "NNRegressor":
        if config.get("format", _FORMAT) != _FORMAT:
            raise ValueError(f"unsupported nn regressor format {config.get('format')}")
        settings = {k: config[k] for k in (
            "hidden", "ensemble", "epochs", "batch_size", "lr", "weight_decay", "val_fraction",
            "patience", "lr_patience", "lr_factor", "min_lr", "bootstrap", "seed", "max_seconds",
            "threads", "float32_min_rows")
            if k in config}
        settings.setdefault("float32_min_rows", _F32_MIN_ROWS_BEFORE)
        reg = cls(**settings)
        n_layers = len(reg.hidden) + 1
        weights = [np.asarray(arrays[f"W{i}"], dtype=np.float64) for i in range(1, n_layers + 1)]
        biases = [np.asarray(arrays[f"b{i}"], dtype=np.float64) for i in range(1, n_layers + 1)]
        reg._set_weights(weights, biases)
        for key, val in (("d_in", reg.d_in), ("d_out", reg.d_out)):
            if config.get(key) is not None and config[key] != val:
                raise ValueError(f"config {key}={config[key]} does not match the arrays ({val})")
        reg.history = dict(config.get("history") or {})
        return reg

    def _set_weights(self, weights: list[np.ndarray], biases: list[np.ndarray]) -> None:
        M = self.ensemble
        if len(weights) != len(self.hidden) + 1 or len(biases) != len(weights):
            raise ValueError("number of weight arrays does not match hidden")
        for i, (W, b) in enumerate(zip(weights, biases)):
            if W.ndim != 3 or b.ndim != 2:
                raise ValueError(f"layer {i + 1}: expected weights (ensemble, in, out) and bias (ensemble, out), "
                                 f"got {W.shape} / {b.shape}")
        sizes_in = [weights[0].shape[1]] + list(self.hidden)
        for i, (W, b) in enumerate(zip(weights, biases)):
            fan_out = self.hidden[i] if i < len(self.hidden) else W.shape[2]
            if W.shape != (M, sizes_in[i], fan_out) or b.shape != (M, fan_out):
                raise ValueError(f"layer {i + 1}: weights {W.shape} / bias {b.shape} do not match "
                                 f"ensemble={M}, sizes {sizes_in[i]}->{fan_out}")
        self._W = [np.ascontiguousarray(W, dtype=np.float64) for W in weights]
        self._b = [np.ascontiguousarray(b, dtype=np.float64) for b in biases]
        self._W_t = [np.ascontiguousarray(W.transpose(0, 2, 1)) for W in self._W]  # (M, out, in): the Jacobian's
        self.d_in = int(self._W[0].shape[1])
        self.d_out = int(self._W[-1].shape[2])
        self._build_fast_path()

    def _require_fitted(self) -> None:
        if not self.fitted:
            raise RuntimeError("NNRegressor is not fitted")

    # -------------------------------------------------------------- inference

    def _build_fast_path(self) -> None:
        """Fold biases into the matrices for column-major evaluation.

        Activations are kept as (width + 1, B) with a constant-one last row,
        so every layer of a member is a single matmul:
          hidden layers: (h_out, h_in + 1) @ (h_in + 1, B), then ReLU in place
          output layer:  (B, h_last + 1) @ (h_last + 1, d_out), pre-divided by
                         M so that the member outputs sum to the mean.
        Members run one after another through the same buffers, which keeps
        the working set in cache (a stacked (M, ·, B) evaluation is several
        times slower here once its activations outgrow the caches).
        The float32 copies (see `inference_dtype`) are the hidden layers and
        the undivided output matrices.
        """
        M = self.ensemble
        fold = []  # per member: list of hidden-layer matrices
        fold_out = []  # per member: output matrix, divided by M
        fold_member = []  # per member: output matrix, undivided (per-member outputs)
        for m in range(M):
            layers = []
            for W, b in zip(self._W[:-1], self._b[:-1]):
                layers.append(np.ascontiguousarray(np.c_[W[m].T, b[m]]))  # (out, in+1)
            fold.append(layers)
            W, b = self._W[-1][m], self._b[-1][m]
            fold_out.append(np.ascontiguousarray(np.r_[W, b[None, :]] / M))  # (h+1, d_out)
            fold_member.append(np.ascontiguousarray(np.r_[W, b[None, :]]))  # exact, not W / M * M
        self._fold, self._fold_out, self._fold_member = fold, fold_out, fold_member
        self._fold_out_t = [np.ascontiguousarray(W.T) for W in fold_out]
        self._fold_member_t = [np.ascontiguousarray(W.T) for W in fold_member]
        # one sample: the members side by side, each hidden layer one stacked (M, out, in + 1)
        # product, the output one (d_out, M (h + 1)) product that sums the members too
        self._fold_stacked = [np.ascontiguousarray(np.stack(layers)) for layers in zip(*fold)]
        self._fold_out_stacked = np.ascontiguousarray(np.concatenate(self._fold_out_t, axis=1))
        self._fold_stacked32 = [W.astype(_F32) for W in self._fold_stacked]
        self._fold_out_stacked32 = self._fold_out_stacked.astype(_F32)
        self._fold32 = [[W.astype(_F32) for W in layers] for layers in fold]
        self._fold_member32 = [W.astype(_F32) for W in fold_member]
        self._chunk = _CHUNK
        self._tls = threading.local()
        self._torch_cache = None

    def inference_dtype(self, rows: int) -> np.dtype:
        """The float type `predict` / `predict_members` compute a batch of
        `rows` rows in: float32 from `float32_min_rows` rows on, float64
        below (a single sample in float32 with the default `float32_min_rows=1`)."""
        if self.float32_min_rows is not None and rows >= self.float32_min_rows:
            return _F32
        return _F64

    def _buffers(self, n: int, dtype: np.dtype):
        """Per-thread activation buffers for a chunk of n columns."""
        cache = getattr(self._tls, "bufs", None)
        if cache is None:
            cache = self._tls.bufs = {}
        bufs = cache.get((n, dtype))
        if bufs is None:
            if len(cache) >= _MAX_BUFFER_SETS:
                cache.pop(next(iter(cache)))
            xa = np.ones((self.d_in + 1, n), dtype)
            acts = [np.ones((h + 1, n), dtype) for h in self.hidden]
            zero = np.zeros(n, dtype)  # broadcast row: faster than a scalar in np.maximum
            # float32 outputs are cast into the caller's float64 arrays from here
            tmp = np.empty((n, self.d_out), dtype) if self.ensemble > 1 or dtype != _F64 else None
            bufs = cache[(n, dtype)] = (xa, acts, zero, tmp)
        return bufs

    def _hidden_one(self, x: np.ndarray, m: int) -> np.ndarray:
        """Last hidden activation (with its ones entry) of member m for one
        sample, in this thread's 1-d buffers."""
        bufs = getattr(self._tls, "one", None)
        if bufs is None:
            bufs = self._tls.one = (np.ones(self.d_in + 1), [np.ones(h + 1) for h in self.hidden])
        xa, acts = bufs
        if m == 0:
            xa[:-1] = x
        h = xa
        for Wa, a in zip(self._fold[m], acts):
            np.dot(Wa, h, out=a[:-1])
            np.maximum(a, 0.0, out=a)
            h = a
        return h

    def _stacked_one_buffers(self, dtype: np.dtype):
        """This thread's buffers of the one-sample path in `dtype`, with every view the path writes
        through made once: (input with its ones entry, [(weights, input view, output view, activation)
        per hidden layer], the last activation flat, the output matrix)."""
        cache = getattr(self._tls, "stacked_one", None)
        if cache is None:
            cache = self._tls.stacked_one = {}
        bufs = cache.get(dtype)
        if bufs is None:
            f32 = dtype == _F32
            xa = np.ones(self.d_in + 1, dtype)
            acts = [np.ones((self.ensemble, h + 1), dtype) for h in self.hidden]
            stacked = self._fold_stacked32 if f32 else self._fold_stacked
            layers = [(stacked[0], xa, acts[0][:, :-1], acts[0])]
            for Wa, prev, a in zip(stacked[1:], acts, acts[1:]):
                layers.append((Wa, prev[:, :, None], a[:, :-1, None], a))
            out_w = self._fold_out_stacked32 if f32 else self._fold_out_stacked
            bufs = cache[dtype] = (xa, layers, acts[-1].reshape(-1), out_w, np.zeros((), dtype))
        return bufs

    def _forward_one(self, x: np.ndarray) -> np.ndarray:
        """One sample x (d_in,) -> (d_out,) member mean: the folded evaluation
        with the members stacked (fewest numpy calls: 2 per layer, the output
        product summing the members, whose matrices are divided by M), in
        `inference_dtype(1)`: float32 by default (`float32_min_rows=1`; its weights
        held as contiguous float32 copies; half the bytes read per call)."""
        dtype = self.inference_dtype(1)
        xa, layers, flat, out_w, zero = self._stacked_one_buffers(dtype)
        xa[:-1] = x
        for Wa, h, out, a in layers:
            np.matmul(Wa, h, out=out)
            np.maximum(a, zero, out=a)  # the ones column stays one
        y = np.dot(out_w, flat)
        return y if dtype == _F64 else y.astype(_F64)

    @staticmethod
    def _hidden_chunk(X: np.ndarray, layers: list[np.ndarray], first: bool, bufs) -> np.ndarray:
        """Last hidden activations (h + 1, n) of one member for a chunk; the
        input buffer is filled by the first member only."""
        xa, acts, zero, _ = bufs
        if first:
            xa[:-1] = X.T
        h = xa
        for Wa, a in zip(layers, acts):
            np.matmul(Wa, h, out=a[:-1])
            np.maximum(a, zero, out=a)  # the ones row stays one
            h = a
        return h

    def _forward_chunk(self, X: np.ndarray, out: np.ndarray | None, members: np.ndarray | None,
                       dtype: np.dtype) -> None:
        """X (n, d_in) -> out (n, d_out) member mean, or with `members`
        (M, n, d_out) every member's output (`out` unused); computed in
        `dtype`, written into the float64 out / members."""
        bufs = self._buffers(X.shape[0], dtype)
        tmp = bufs[3]
        M = self.ensemble
        if dtype == _F64:
            for m in range(M):
                h = self._hidden_chunk(X, self._fold[m], m == 0, bufs)
                if members is not None:
                    np.matmul(h.T, self._fold_member[m], out=members[m])
                elif m == 0:
                    np.matmul(h.T, self._fold_out[m], out=out)
                else:
                    np.matmul(h.T, self._fold_out[m], out=tmp)
                    out += tmp
            return
        # float32: every member's output is cast to float64 and the mean
        # taken there, as `predict_members(X).mean(0)` does, so that the
        # mean of `predict_dist` stays equal to `predict`
        fold, fold_member = self._fold32, self._fold_member32
        for m in range(M):
            h = self._hidden_chunk(X, fold[m], m == 0, bufs)
            np.matmul(h.T, fold_member[m], out=tmp)
            if members is not None:
                members[m] = tmp
            elif m == 0:
                out[...] = tmp
            else:
                out += tmp
        if members is None and M > 1:
            out /= M

    def predict(self, X: np.ndarray) -> np.ndarray:
        """(B, d_in) -> (B, d_out) ensemble-mean prediction; a (d_in,) vector
        gives a (d_out,) vector. Pure numpy; float64 results, computed in
        `inference_dtype(B)`."""
        self._require_fitted()
        X = np.asarray(X, dtype=np.float64)
        if X.ndim == 1 and X.shape[0] == self.d_in:
            return self._forward_one(X)
        if X.ndim != 2 or X.shape[1] != self.d_in:
            raise ValueError(f"X must have shape (B, {self.d_in}), got {X.shape}")
        B = X.shape[0]
        if B == 1:
            return self._forward_one(X[0])[None]
        out = np.empty((B, self.d_out))
        self._run_rows(X, out, None)
        return out

    def _rows_serial(self, X: np.ndarray, out: np.ndarray | None, members: np.ndarray | None,
                     dtype: np.dtype) -> None:
        chunk = self._chunk
        for s in range(0, X.shape[0], chunk):
            self._forward_chunk(X[s:s + chunk], None if out is None else out[s:s + chunk],
                                None if members is None else members[:, s:s + chunk], dtype)

    def _run_rows(self, X: np.ndarray, out: np.ndarray | None, members: np.ndarray | None) -> None:
        """Evaluate the rows of X into out (mean) or members, with one BLAS
        thread per Python thread, the rows split over two threads for large
        batches (rows are independent: the split does not change the result).
        The float type is chosen from the whole batch, so it does not depend
        on the split either."""
        B = X.shape[0]
        dtype = self.inference_dtype(B)
        with _ONE_BLAS as blas:
            if B < _PAR_MIN_ROWS or blas.user_threads < 2 or _CORES < 2:
                self._rows_serial(X, out, members, dtype)
                return
            h = B // 2
            job = _predict_pool().submit(
                self._rows_serial, X[h:], None if out is None else out[h:],
                None if members is None else members[:, h:], dtype)
            try:
                self._rows_serial(X[:h], None if out is None else out[:h],
                                  None if members is None else members[:, :h], dtype)
            finally:
                job.result()

    def predict_members(self, X: np.ndarray) -> np.ndarray:
        """(B, d_in) -> (M, B, d_out): every member's prediction (numpy);
        a (d_in,) vector gives (M, d_out)."""
        self._require_fitted()
        X = np.asarray(X, dtype=np.float64)
        if X.ndim == 1 and X.shape[0] == self.d_in:
            if self.inference_dtype(1) == _F32:  # float32 for one sample too: the batch path's
                return self.predict_members(X[None])[:, 0]
            return np.stack([np.dot(self._fold_member_t[m], self._hidden_one(X, m))
                             for m in range(self.ensemble)])
        X = _as_2d(X, self.d_in, "X")
        members = np.empty((self.ensemble, X.shape[0], self.d_out))
        self._run_rows(X, None, members)
        return members

    def _predict_dist(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, d_in) -> mean (B, d_out), std across members (B, d_out), in
        normalised units (population std, ddof=0); (d_in,) -> (d_out,) each."""
        members = self.predict_members(X)
        return members.mean(axis=0), members.std(axis=0)

    def predict_dist(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std across members (see `_predict_dist`); an ensemble's only (a single network
        raises `CapabilityError`: it gives no uncertainty)."""
        if self.ensemble < 2:
            raise CapabilityError("model", None, "a single network (ensemble 1) has no predictive uncertainty: "
                                                 "train an ensemble (--ensemble 3)")
        return self._predict_dist(X)

    def predict_each(self, X: np.ndarray) -> np.ndarray:
        """(M, B, d_in) one input batch per member -> (M, B, d_out), member m on its own rows X[m]
        (float64): what a rollout of every member under its own dynamics steps."""
        self._require_fitted()
        h = np.asarray(X, dtype=np.float64)
        if h.ndim != 3 or h.shape[0] != self.ensemble or h.shape[2] != self.d_in:
            raise ValueError(f"X must have shape ({self.ensemble}, B, {self.d_in}), got {h.shape}")
        last = len(self._W) - 1
        with _ONE_BLAS:
            for i, (W, b) in enumerate(zip(self._W, self._b)):
                h = np.matmul(h, W) + b[:, None, :]
                if i < last:
                    np.maximum(h, 0.0, out=h)
        return h

    def each_jacobian(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, d_in) one input per member -> every member's output (M, d_out) on its own input and
        its Jacobian (M, d_out, d_in) there (float64). A ReLU net is linear where no unit changes
        sign: the Jacobian is the output layer's weights times, for each hidden layer from the
        last, its weights with the inactive units' rows zeroed (reverse order: d_out rows
        throughout, the narrowest side). The members stacked: one product per layer for all of
        them, forward and back (masking in place of gathering the active rows, whose copy of the
        wide layer's matrix cost more than the products it saved)."""
        self._require_fitted()
        X = np.asarray(X, dtype=np.float64)
        if X.shape != (self.ensemble, self.d_in):
            raise ValueError(f"X must have shape ({self.ensemble}, {self.d_in}), got {X.shape}")
        h, masks = X[:, None, :], []
        with _ONE_BLAS:
            for W, b in zip(self._W[:-1], self._b[:-1]):
                z = np.matmul(h, W)
                z += b[:, None, :]
                on = z > 0.0
                h = z * on
                masks.append(on)
            y = np.matmul(h, self._W[-1])[:, 0] + self._b[-1]
            J = self._W_t[-1]
            for Wt, on in zip(reversed(self._W_t[:-1]), reversed(masks)):
                J = np.matmul(J * on, Wt)
        return y, J

    def plain_forward(self, x: np.ndarray) -> np.ndarray:
        """One sample through each member from the saved weights, written plainly (x W + b, ReLU) and
        averaged: what the fast one-sample path must equal (for checking it, not for speed)."""
        arrays, layers = self.arrays(), len(self.hidden) + 1
        outs = []
        for m in range(self.ensemble):
            h = np.asarray(x, dtype=np.float64)
            for i in range(1, layers + 1):
                h = h @ arrays[f"W{i}"][m] + arrays[f"b{i}"][m]
                h = np.maximum(h, 0.0) if i < layers else h
            outs.append(h)
        return np.mean(outs, axis=0)

    def torch_forward(self, X: np.ndarray) -> np.ndarray:
        """The same computation as `predict` through the torch module, in
        float64 (for checking the numpy path)."""
        self._require_fitted()
        import torch

        X = _as_2d(X, self.d_in, "X")
        module = self._torch_cache
        if module is None:
            module = self._torch_cache = _torch_module_class()(self._W, self._b, torch.float64)
        with torch.no_grad():
            return module(torch.from_numpy(X)).mean(dim=0).numpy()

    def torch_module(self):
        """A trainable float32 torch module (`StackedMLP`) holding a copy of the fitted weights, for
        training beyond `fit` (e.g. `handplan.dynamics.multistep`); `load_torch_module` takes them back."""
        self._require_fitted()
        import torch

        return _torch_module_class()(self._W, self._b, torch.float32)

    def load_torch_module(self, module) -> None:
        """Take the weights of a module from `torch_module` (same sizes) as the fitted weights."""
        layers = len(self.hidden) + 1
        params = [p.detach() for p in module.parameters()]
        self._set_weights([params[i].double().numpy().copy() for i in range(layers)],
                          [params[layers + i].double().numpy()[:, 0, :].copy() for i in range(layers)])
        self._torch_cache = None

    def to_casadi(self, kind: str = "SX"):
        """A casadi.Function "nn": x (d_in, 1) -> y (d_out, 1), the member
        mean, built from the numpy weights. `kind` is the symbolic type of
        the graph: "SX" (scalar graph, default) or "MX" (matrix graph,
        cheaper to build for wide or large ensembles). The function accepts
        numeric, SX and MX arguments either way."""
        self._require_fitted()
        import casadi as ca

        sym = {"SX": ca.SX, "MX": ca.MX}[kind]
        x = sym.sym("x", self.d_in)
        M = self.ensemble
        total = 0
        last = len(self._W) - 1
        for m in range(M):
            h = x
            for i, (W, b) in enumerate(zip(self._W, self._b)):
                h = ca.mtimes(ca.DM(W[m].T), h) + ca.DM(b[m])
                if i < last:
                    h = ca.fmax(0, h)
            total = h if m == 0 else total + h
        y = total / M if M > 1 else total
        return ca.Function("nn", [x], [y], ["x"], ["y"])

    # --------------------------------------------------------------- training

    def _init_weights(self, d_in: int, d_out: int, seed: int):
        """PyTorch nn.Linear default init, U(-1/sqrt(fan_in), 1/sqrt(fan_in))
        for weights and biases, drawn per member from numpy generators."""
        sizes = [d_in, *self.hidden, d_out]
        M = self.ensemble
        weights = [np.empty((M, a, b)) for a, b in zip(sizes[:-1], sizes[1:])]
        biases = [np.empty((M, b)) for b in sizes[1:]]
        for m in range(M):
            rng = np.random.default_rng([seed, 1, m])
            for W, b in zip(weights, biases):
                bound = 1.0 / math.sqrt(W.shape[1])
                W[m] = rng.uniform(-bound, bound, size=W.shape[1:])
                b[m] = rng.uniform(-bound, bound, size=b.shape[1:])
        return weights, biases

    def split(self, n: int, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The (train, validation) row indices `fit` uses for n samples."""
        seed = self.seed if seed is None else int(seed)
        n_val = 0
        if self.val_fraction > 0:
            if n < 2:
                raise ValueError(f"need at least 2 samples to fit with a validation split, got {n}")
            n_val = min(max(int(round(n * self.val_fraction)), 1), n - 1)
        elif n < 1:
            raise ValueError("no samples to fit")
        order = np.random.default_rng([seed, 0]).permutation(n)
        return order[n_val:], order[:n_val]

    def fit(self, X: np.ndarray, Y: np.ndarray, *, seed: int | None = None,
            progress: ProgressFn | None = None, should_stop: Callable[[], bool] | None = None) -> "NNRegressor":
        """Train on (N, d_in) -> (N, d_out) normalised arrays (`handplan.dynamics.nn_training.NNTrainer`);
        returns self. `progress(epoch, max_epochs)` is called after every epoch; training ends after the
        epoch at which `should_stop()` is true (a stop signal: the best weights so far are kept)."""
        seed = self.seed if seed is None else int(seed)
        trainer = NNTrainer(self, _torch_module_class(), self.threads or _n_cores())
        weights, biases, history = trainer.fit(X, Y, seed=seed, progress=progress, should_stop=should_stop)
        self._set_weights(weights, biases)
        self.history = history
        return self
