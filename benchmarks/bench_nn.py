"""NN regressor speed, against the reference's 2.8 ms per NN prediction.

Prints: one-sample predict time (numpy fast path, median of many calls), the
time of a batch of 1,000, the torch forward of one sample for comparison,
and the wall time of training on a RUM-sized synthetic set (300,000 samples,
d_in=8, d_out=4, a smooth target) with the default settings, together with
the validation loss it reached.

    python benchmarks/bench_nn.py                    # defaults, 300,000 samples
    python benchmarks/bench_nn.py --samples 50000 --ensemble 5
    python benchmarks/bench_nn.py --no-train         # inference timings only
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from handplan.dynamics.nn import NNRegressor, _n_cores

REFERENCE_MS = 2.8  # reference: per NN prediction
TARGET_ONE_MS = 0.05
TARGET_BATCH_MS = 1.0
TARGET_TRAIN_S = 180.0
D_IN, D_OUT = 8, 4


def synthetic(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Normalised inputs and a smooth, normalised 4-d target of 4 random projections."""
    X = np.random.default_rng(seed).standard_normal((n, D_IN))
    A = np.random.default_rng(123).standard_normal((D_IN, 4)) * (1.5 / np.sqrt(D_IN))
    Z = X @ A
    Y = np.c_[np.sin(2 * Z[:, 0]) + 0.5 * Z[:, 1],
              Z[:, 1] * Z[:, 2],
              np.tanh(Z[:, 3]) + 0.2 * Z[:, 0] ** 2,
              np.cos(Z[:, 1] + Z[:, 3])]
    return X, (Y - Y.mean(axis=0)) / Y.std(axis=0)


def call_times(fn, arg, calls: int) -> tuple[float, float]:
    """(median, fastest) seconds per call; the fastest shows the speed on
    uncontended cores when other processes share the machine."""
    for _ in range(min(calls, 50)):  # warm up buffers and caches
        fn(arg)
    times = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        fn(arg)
        times[i] = time.perf_counter() - t0
    return float(np.median(times)), float(times.min())


def untrained(ensemble: int) -> NNRegressor:
    """A regressor with initial weights (timings do not depend on the values)."""
    reg = NNRegressor(ensemble=ensemble)
    W, b = reg._init_weights(D_IN, D_OUT, seed=0)
    reg._set_weights(W, b)
    return reg


def row(label: str, value: str, reference: str = "", target: str = "", note: str = "") -> None:
    print(f"{label:46s} {value:>12s} {reference:>11s} {target:>10s}   {note}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=300_000)
    ap.add_argument("--ensemble", type=int, default=1)
    ap.add_argument("--calls", type=int, default=20_000, help="calls for the one-sample median")
    ap.add_argument("--threads", type=int, default=None, help="torch threads in fit (default: all cores)")
    ap.add_argument("--no-train", action="store_true")
    args = ap.parse_args()

    print(f"{'measure':46s} {'handplan':>12s} {'reference':>11s} {'target':>10s}")
    train_result = None
    if not args.no_train:
        X, Y = synthetic(args.samples)
        reg = NNRegressor(ensemble=args.ensemble, threads=args.threads)
        load0 = os.getloadavg()[0]
        t0, c0 = time.perf_counter(), time.process_time()
        reg.fit(X, Y, seed=0)
        train_s = time.perf_counter() - t0
        cpu_ratio = (time.process_time() - c0) / train_s
        Xt, Yt = synthetic(20_000, seed=1)
        test_mse = float(np.mean((reg.predict(Xt) - Yt) ** 2))
        train_result = (train_s, reg.history, test_mse, cpu_ratio, load0)
    else:
        reg = untrained(args.ensemble)

    x1 = np.random.default_rng(1).standard_normal((1, D_IN))
    xb = np.random.default_rng(2).standard_normal((1000, D_IN))
    one, one_min = call_times(reg.predict, x1, args.calls)
    batch, batch_min = call_times(reg.predict, xb, max(200, args.calls // 50))
    torch_one, _ = call_times(reg.torch_forward, x1, max(500, args.calls // 10))
    m = f", ensemble {args.ensemble}" if args.ensemble > 1 else ""
    row(f"predict 1 sample, numpy{m} (us)", f"{one * 1e6:.1f}", f"{REFERENCE_MS * 1e3:.0f}",
        f"{TARGET_ONE_MS * 1e3:.0f}", f"{REFERENCE_MS / one / 1e3:.0f}x faster than reference; "
        f"fastest call {one_min * 1e6:.1f}")
    row(f"predict batch of 1,000, numpy{m} (ms)", f"{batch * 1e3:.3f}", f"{REFERENCE_MS * 1e3:.0f}",
        f"{TARGET_BATCH_MS:.1f}", f"{batch / 1000 * 1e6:.2f} us per sample (reference: 1,000 x 2.8 ms); "
        f"fastest call {batch_min * 1e3:.3f}")
    row(f"torch forward 1 sample{m} (us)", f"{torch_one * 1e6:.1f}", "", "",
        "float64 module incl. tensor conversion")
    if train_result is not None:
        train_s, hist, test_mse, cpu_ratio, load0 = train_result
        threads = args.threads or _n_cores()
        row(f"train {args.samples:,} samples{m} (s)", f"{train_s:.1f}", "", f"{TARGET_TRAIN_S:.0f}",
            f"{hist['epochs_run']} epochs, {'early stop' if hist['stopped_early'] else 'max epochs'}, "
            f"{train_s / hist['epochs_run']:.2f} s/epoch")
        row("  fit threads / cpu seconds per wall second", f"{min(threads, 2)} / {cpu_ratio:.2f}", "", "",
            f"load average {load0:.2f} at start; a ratio near 1 means the cores were shared")
        row("  best validation MSE (normalised)", f"{hist['best_val_loss']:.2e}", "", "",
            f"held-out test MSE {test_mse:.2e} (target variance 1)")


if __name__ == "__main__":
    main()
