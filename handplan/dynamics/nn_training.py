"""Training an `NNRegressor` (`handplan.dynamics.nn`): `NNTrainer`, one fit of its members.

  * float32 torch on CPU, Adam (decoupled weight decay, i.e. AdamW, when
    ``weight_decay > 0``), mean-squared error on the normalised targets;
  * a seeded hold-out split (the regressor's ``split``) for early stopping:
    each member keeps its best-validation weights and training ends once no
    member has improved for ``patience`` epochs (or at ``epochs``);
  * ReduceLROnPlateau on the ensemble-mean validation loss;
  * parallel over the cores by batch shards, not by torch's intra-op
    threads: each minibatch is cut into 2 fixed shards whose gradients are
    computed on separate Python threads (torch releases the GIL; one intra-op
    thread during fit) and summed in a fixed order. Intra-op threading
    synchronises its threads inside every op, and one descheduled thread
    stalls them all: on the 2-core development machine, with another process
    busy, 2-thread intra-op training ran 50-100x slower than 1 thread, while
    the sharded fit slows down to about one core's speed; on idle cores
    both take about 0.7 s per epoch of 270,000 samples;
  * deterministic for a seed, whatever the number of threads: numpy
    generators seeded from ``(seed, member)`` drive initialisation (the
    regressor's ``_init_weights``) and shuffling, the shards depend on the
    batch sizes only, torch runs with deterministic algorithms.

torch is imported in `NNTrainer.fit` (importing this module does not import it).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from handplan.dynamics.regressor import ProgressFn

# Every training batch (and the validation set) is cut into this many shards
# whose gradients are computed on separate threads and summed in a fixed
# order; the number of threads actually used does not change the result.
SHARDS = 2
_MIN_SHARD = 64  # rows: smaller batches are not split


def shards(start: int, stop: int) -> list[tuple[int, int]]:
    """Row ranges [a, b) of the shards of rows start..stop (depends on the
    sizes only, never on the threads available)."""
    n = stop - start
    k = max(1, min(SHARDS, n // _MIN_SHARD))
    edges = [start + (n * i) // k for i in range(k + 1)]
    return list(zip(edges[:-1], edges[1:]))


@dataclass
class _Best:
    """Each member's best validation loss so far, the epoch it came at, and its weights then."""

    params: list  # torch tensors, one per parameter, all members stacked
    val: np.ndarray
    epoch: np.ndarray


@dataclass
class _Curves:
    train: list[float] = field(default_factory=list)
    val: list[float] = field(default_factory=list)
    lr: list[float] = field(default_factory=list)


class NNTrainer:
    """One training run of `regressor`'s M members on (N, d_in) -> (N, d_out) normalised arrays.

    regressor:    the `NNRegressor` (its settings, `split` and `_init_weights`, which subclasses
                  change: a block split, fine-tuning from the weights it holds)
    module_class: the stacked-ensemble torch module, built from (weights, biases, dtype)
    threads:      threads computing the batch shards (at most `SHARDS` are used)

    `fit` returns the best weights (M, fan_in, fan_out) and biases (M, fan_out), float64, and the
    training history; the regressor takes them (`NNRegressor.fit`).
    """

    def __init__(self, regressor, module_class: Callable, threads: int):
        self.reg = regressor
        self.module_class = module_class
        self.workers = min(max(1, int(threads)), SHARDS)
        self.pool: ThreadPoolExecutor | None = None

    # ---- the run

    def fit(self, X: np.ndarray, Y: np.ndarray, *, seed: int, progress: ProgressFn | None = None,
            should_stop: Callable[[], bool] | None = None) -> tuple[list[np.ndarray], list[np.ndarray], dict]:
        """Train; `progress(epoch, max_epochs)` after every epoch; training ends after the epoch at
        which `should_stop()` is true (a stop signal: the best weights so far are kept)."""
        import torch

        self.torch = torch
        X, Y = self._checked(X, Y)
        reg = self.reg
        N, d_in = X.shape
        self.d_out = Y.shape[1]
        self.M = reg.ensemble
        tr_idx, va_idx = reg.split(N, seed)
        self.n_tr, self.n_val = tr_idx.size, va_idx.size
        self.member_rngs = [np.random.default_rng([seed, 2, m]) for m in range(self.M)]
        if reg.bootstrap:
            self.member_sets = [rng.integers(0, self.n_tr, self.n_tr) for rng in self.member_rngs]
        else:
            self.member_sets = [np.arange(self.n_tr) for _ in range(self.M)]

        prev_threads = torch.get_num_threads()
        prev_det = torch.are_deterministic_algorithms_enabled()
        prev_warn = torch.is_deterministic_algorithms_warn_only_enabled()
        self.pool = ThreadPoolExecutor(self.workers - 1, thread_name_prefix="nn-fit") if self.workers > 1 else None
        t0 = time.perf_counter()
        try:
            # one intra-op thread: cores are used by running batch shards in parallel instead
            torch.set_num_threads(1)
            torch.use_deterministic_algorithms(True, warn_only=True)
            self.Xtr = torch.from_numpy(X[tr_idx].astype(np.float32))
            self.Ytr = torch.from_numpy(Y[tr_idx].astype(np.float32))
            self.Xva = torch.from_numpy(X[va_idx].astype(np.float32))
            self.Yva = torch.from_numpy(Y[va_idx].astype(np.float32))
            self._build(d_in, seed)
            epoch, ended = self._epochs(t0, progress, should_stop)
            final = self.best.params if self.n_val else [p.detach() for p in self.params]
            n_layers = len(reg.hidden) + 1
            weights = [final[i].double().numpy().copy() for i in range(n_layers)]
            biases = [final[n_layers + i].double().numpy()[:, 0, :].copy() for i in range(n_layers)]
        finally:
            if self.pool is not None:
                self.pool.shutdown()
                self.pool = None
            torch.set_num_threads(prev_threads)
            torch.use_deterministic_algorithms(prev_det, warn_only=prev_warn)
        return weights, biases, self._history(epoch, ended, seed, t0)

    @staticmethod
    def _checked(X, Y) -> tuple[np.ndarray, np.ndarray]:
        X = np.asarray(X, dtype=np.float64)
        Y = np.asarray(Y, dtype=np.float64)
        if X.ndim != 2 or Y.ndim != 2 or X.shape[0] != Y.shape[0]:
            raise ValueError(f"X (N, d_in) and Y (N, d_out) expected, got {X.shape}, {Y.shape}")
        if not (np.isfinite(X).all() and np.isfinite(Y).all()):
            raise ValueError("X and Y must be finite")
        return X, Y

    def _build(self, d_in: int, seed: int) -> None:
        """The module from the regressor's initial weights, its optimiser and schedule."""
        torch, reg = self.torch, self.reg
        weights, biases = reg._init_weights(d_in, self.d_out, seed)
        self.module = self.module_class(weights, biases, torch.float32)
        self.params = list(self.module.parameters())
        self.opt = (torch.optim.AdamW(self.params, lr=reg.lr, weight_decay=reg.weight_decay)
                    if reg.weight_decay > 0 else torch.optim.Adam(self.params, lr=reg.lr))
        self.sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
            self.opt, mode="min", factor=reg.lr_factor, patience=reg.lr_patience, min_lr=reg.min_lr)
        self.best = _Best([p.detach().clone() for p in self.params], np.full(self.M, np.inf),
                          np.zeros(self.M, dtype=int))
        self.curves = _Curves()

    def _epochs(self, t0: float, progress, should_stop) -> tuple[int, str | None]:
        """Train epoch after epoch until the last, early stopping, the time budget or a stop;
        returns the last epoch run and why it ended before `epochs` (None: it did not)."""
        reg = self.reg
        epoch = 0
        for epoch in range(1, reg.epochs + 1):
            self._train_epoch()
            if self.n_val:
                self._validate(epoch)
            if progress is not None:
                progress(epoch, reg.epochs)
            last = epoch == reg.epochs
            if self.n_val and (epoch - self.best.epoch).min() >= reg.patience:
                return epoch, None if last else "stopped_early"
            if reg.max_seconds is not None and time.perf_counter() - t0 > reg.max_seconds:
                return epoch, None if last else "timed_out"
            if should_stop is not None and should_stop():
                return epoch, None if last else "stopped"
        return epoch, None

    # ---- one epoch

    def _run(self, fn, jobs):
        """fn(*job) for every job, in order; shard 0 on this thread, the rest on the pool (or all
        here with one worker)."""
        if self.pool is None or len(jobs) == 1:
            return [fn(*job) for job in jobs]
        futures = [self.pool.submit(fn, *job) for job in jobs[1:]]
        return [fn(*jobs[0])] + [f.result() for f in futures]

    def _shard_grad(self, xb, yb, scale):
        sse = (self.module(xb) - yb).square().sum(dim=(1, 2))  # (M,)
        grads = self.torch.autograd.grad(sse.sum() * scale, self.params)
        return grads, sse.detach()

    def _shard_sse(self, xb, yb):
        with self.torch.no_grad():  # grad mode is per thread
            return (self.module(xb) - yb).square().sum(dim=(1, 2)).double()

    def _train_epoch(self) -> None:
        """One pass over the training split, each member in its own order, minibatch by minibatch."""
        torch, n_tr, d_out, M = self.torch, self.n_tr, self.d_out, self.M
        bs = self.reg.batch_size
        perms = np.stack([s[rng.permutation(n_tr)] for s, rng in zip(self.member_sets, self.member_rngs)])
        pt = torch.from_numpy(perms)
        Xe, Ye = self.Xtr[pt], self.Ytr[pt]  # (M, n_tr, ·), each member in its own order
        run_sse = torch.zeros(M, dtype=torch.float64)
        for s in range(0, n_tr, bs):
            e = min(s + bs, n_tr)
            scale = 1.0 / ((e - s) * d_out)  # shard losses sum to the batch mean
            res = self._run(self._shard_grad, [(Xe[:, a:b], Ye[:, a:b], scale) for a, b in shards(s, e)])
            for i, p in enumerate(self.params):
                g = res[0][0][i]
                for other in res[1:]:
                    g = g + other[0][i]
                p.grad = g
            self.opt.step()
            for _, sse in res:
                run_sse += sse
        self.curves.train.append(float(run_sse.sum()) / (n_tr * d_out * M))
        self.curves.lr.append(float(self.opt.param_groups[0]["lr"]))

    def _validate(self, epoch: int) -> None:
        """The validation loss per member; a member that improved keeps its weights; the schedule steps."""
        n_val, best = self.n_val, self.best
        sses = self._run(self._shard_sse, [(self.Xva[a:b], self.Yva[a:b]) for a, b in shards(0, n_val)])
        val = (sum(sses[1:], sses[0]) / (n_val * self.d_out)).numpy()
        self.curves.val.append(float(val.mean()))
        improved = val < best.val * (1.0 - 1e-4)
        for m in np.flatnonzero(improved):
            for b, p in zip(best.params, self.params):
                b[m].copy_(p.detach()[m])
        best.val = np.where(improved, val, best.val)
        best.epoch = np.where(improved, epoch, best.epoch)
        self.sched.step(float(val.mean()))

    def _history(self, epoch: int, ended: str | None, seed: int, t0: float) -> dict[str, Any]:
        n_val, best, curves = self.n_val, self.best, self.curves
        return {
            "epochs_run": epoch,
            "stopped_early": ended == "stopped_early",
            "timed_out": ended == "timed_out",
            "stopped": ended == "stopped",
            "best_val_loss": float(best.val.mean()) if n_val else None,
            "member_best_val_loss": [float(v) for v in best.val] if n_val else None,
            "best_epoch": [int(e) for e in best.epoch] if n_val else None,
            "final_train_loss": curves.train[-1] if curves.train else None,
            "train_loss": curves.train,
            "val_loss": curves.val,
            "lr": curves.lr,
            "n_train": int(self.n_tr),
            "n_val": int(n_val),
            "seed": seed,
            "fit_seconds": time.perf_counter() - t0,
        }
