"""NN regressor speed, against the reference's 2.8 ms per NN prediction.

Prints, on ONE core (numpy's BLAS held to one thread with threadpoolctl, the
same as OMP_NUM_THREADS=1): the one-sample predict time and the time of a
batch of 1,000, each in float64 and float32 (median and fastest of many
calls), with the precision `predict` picks by default for each, and how far
float32 lands from float64; beside the one-sample time, in the same run and
in alternation, the baseline: the members evaluated one by one, as before
they were stacked (and how far both land from a plain reference forward of
the saved weights); then the batch of 1,000 on all cores (the
two-thread split) when the machine has two; the torch forward of one sample
for comparison; and the wall time of training on a RUM-sized synthetic set
(300,000 samples, d_in=8, d_out=4, a smooth target) with the default
settings, together with the validation loss it reached.

    python benchmarks/bench_nn.py                    # defaults, 300,000 samples
    python benchmarks/bench_nn.py --samples 50000 --ensemble 5
    python benchmarks/bench_nn.py --no-train         # inference timings only
    python benchmarks/bench_nn.py --no-train --ensemble 3 --hidden 64,64   # the real-data default net
    OMP_NUM_THREADS=1 python benchmarks/bench_nn.py --no-train   # one core throughout

The machine may be shared: the fastest call shows the speed on an
uncontended core, the median what a caller typically got.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from threadpoolctl import threadpool_info, threadpool_limits

from handplan.dynamics.nn import NNRegressor, _n_cores
from handplan.stopping import run_script

REFERENCE_MS = 2.8  # reference: per NN prediction
TARGET_ONE_MS = 0.02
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


def interleaved_call_times(fns: dict, arg, calls: int, rounds: int = 10) -> dict:
    """{name: (median, fastest) seconds per call}, the functions timed in turn, `calls // rounds`
    calls at a time, so that a busy machine slows them alike."""
    times = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            for _ in range(20):
                fn(arg)
            for _ in range(max(1, calls // rounds)):
                t0 = time.perf_counter()
                fn(arg)
                times[name].append(time.perf_counter() - t0)
    return {name: (float(np.median(t)), float(np.min(t))) for name, t in times.items()}


def per_member_one_step(reg: NNRegressor):
    """The baseline one-sample path: the members one after another (2 numpy calls per layer and
    member, then one product and sum per member), as `predict` evaluated one sample before the
    members were stacked."""

    def step(x):
        x = np.asarray(x, dtype=np.float64)[0]
        y = np.dot(reg._fold_out_t[0], reg._hidden_one(x, 0))
        for m in range(1, reg.ensemble):
            y += np.dot(reg._fold_out_t[m], reg._hidden_one(x, m))
        return y

    return step


def todays_stacked_one_step(reg: NNRegressor):
    """The baseline one-sample path of before the float32 option: the members stacked, float64, the
    views into the buffers cut on every call (as `predict` evaluated one sample then)."""
    xa = np.ones(reg.d_in + 1)
    acts = [np.ones((reg.ensemble, h + 1)) for h in reg.hidden]

    def step(x):
        x = np.asarray(x, dtype=np.float64)[0]
        xa[:-1] = x
        first = acts[0]
        np.matmul(reg._fold_stacked[0], xa, out=first[:, :-1])
        np.maximum(first, 0.0, out=first)
        h = first
        for Wa, a in zip(reg._fold_stacked[1:], acts[1:]):
            np.matmul(Wa, h[:, :, None], out=a[:, :-1, None])
            np.maximum(a, 0.0, out=a)
            h = a
        return np.dot(reg._fold_out_stacked, h.reshape(-1))

    return step


def sgemm_gflops(rows: int, width: int, calls: int = 200) -> float:
    """This core's float32 matrix-product rate (GFLOP/s, fastest call) on the batch's widest layer:
    (width, width + 1) @ (width + 1, rows), what bounds a large batch from below."""
    A = np.random.default_rng(0).standard_normal((width, width + 1)).astype(np.float32)
    B = np.random.default_rng(1).standard_normal((width + 1, rows)).astype(np.float32)
    C = np.empty((width, rows), np.float32)
    _, fastest = call_times(lambda _: np.matmul(A, B, out=C), None, calls)
    return 2.0 * width * (width + 1) * rows / fastest / 1e9


def batch_gflop(reg: NNRegressor, rows: int) -> float:
    sizes = [reg.d_in, *reg.hidden, reg.d_out]
    return 2.0 * rows * reg.ensemble * sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:])) / 1e9


def untrained(ensemble: int, hidden=(200, 200)) -> NNRegressor:
    """A regressor with initial weights (timings do not depend on the values)."""
    reg = NNRegressor(hidden=hidden, ensemble=ensemble)
    W, b = reg._init_weights(D_IN, D_OUT, seed=0)
    reg._set_weights(W, b)
    return reg


def with_float32_from(reg: NNRegressor, rows: int | None) -> NNRegressor:
    """The same network with another `float32_min_rows` (None: float64 throughout)."""
    return NNRegressor.from_saved({**reg.config(), "float32_min_rows": rows}, reg.arrays())


def one_step_float32(reg: NNRegressor):
    """One sample through the float32 column path (what `predict` would do for one sample in
    float32; it keeps float64 for single samples)."""
    out = np.empty((1, reg.d_out))

    def step(x):
        reg._forward_chunk(x, out, None, np.dtype(np.float32))
        return out

    return step


def blas_threads() -> int:
    return max((lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"), default=1)


def row(label: str, value: str, reference: str = "", target: str = "", note: str = "") -> None:
    print(f"{label:46s} {value:>12s} {reference:>11s} {target:>10s}   {note}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=300_000)
    ap.add_argument("--ensemble", type=int, default=1)
    ap.add_argument("--hidden", default="200,200", help="hidden widths, e.g. 64,64 (the real-data default)")
    ap.add_argument("--calls", type=int, default=20_000, help="calls for the one-sample median")
    ap.add_argument("--threads", type=int, default=None, help="torch threads in fit (default: all cores)")
    ap.add_argument("--no-train", action="store_true")
    args = ap.parse_args()
    hidden = tuple(int(h) for h in args.hidden.split(","))

    print(f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (1-minute average); hidden {hidden}")
    print(f"{'measure':46s} {'handplan':>12s} {'reference':>11s} {'target':>10s}")
    train_result = None
    if not args.no_train:
        X, Y = synthetic(args.samples)
        reg = NNRegressor(hidden=hidden, ensemble=args.ensemble, threads=args.threads)
        load0 = os.getloadavg()[0]
        t0, c0 = time.perf_counter(), time.process_time()
        reg.fit(X, Y, seed=0)
        train_s = time.perf_counter() - t0
        cpu_ratio = (time.process_time() - c0) / train_s
        Xt, Yt = synthetic(20_000, seed=1)
        test_mse = float(np.mean((reg.predict(Xt) - Yt) ** 2))
        train_result = (train_s, reg.history, test_mse, cpu_ratio, load0)
    else:
        reg = untrained(args.ensemble, hidden)

    x1 = np.random.default_rng(1).standard_normal((1, D_IN))
    xb = np.random.default_rng(2).standard_normal((1000, D_IN))
    f64 = with_float32_from(reg, None)
    f32 = with_float32_from(reg, 2)
    batch_calls = max(200, args.calls // 50)
    m = f", ensemble {args.ensemble}" if args.ensemble > 1 else ""
    ref_one, ref_batch = f"{REFERENCE_MS * 1e3:.0f}", f"{REFERENCE_MS * 1e3:.0f}"
    cores, threads = _n_cores(), blas_threads()
    print(f"-- one core (BLAS held to 1 thread; cores available {cores}, BLAS threads otherwise {threads}); "
          f"predict's default: float32 from {reg.float32_min_rows} row(s)")
    one_f32 = with_float32_from(reg, 1)
    one_f64 = with_float32_from(reg, 32)  # the default before: float64 below 32 rows
    with threadpool_limits(limits=1, user_api="blas"):
        one = interleaved_call_times({"stacked": one_f64.predict, "float32 one": one_f32.predict,
                                      "today": todays_stacked_one_step(reg),
                                      "per member": per_member_one_step(reg)}, x1, args.calls)
        one64 = one["stacked"]
        one32 = call_times(one_step_float32(f32), x1, args.calls)
        b32 = call_times(f32.predict, xb, batch_calls)
        b64 = call_times(f64.predict, xb, batch_calls)
        gflops = sgemm_gflops(1000, max(reg.hidden))
    default = {1: reg.inference_dtype(1).name, 1000: reg.inference_dtype(1000).name}
    for label, (med, fastest), path in (
            ("float64", one64, "predict's path with float32_min_rows=32 (the default before; old model files)"),
            ("float32", one["float32 one"], "predict's path by default (float32_min_rows=1: float32 stacked "
                                            "weights)"),
            ("float32", one32, "float32 column path (the batches'), for comparison")):
        ok = "meets" if med <= TARGET_ONE_MS * 1e-3 else "misses"
        row(f"predict 1 sample, 1 core, {label}{m} (us)", f"{med * 1e6:.1f}", ref_one, f"{TARGET_ONE_MS * 1e3:.0f}",
            f"fastest call {fastest * 1e6:.1f}; median {ok} the target; {path}")
    today_med, today_fastest = one["today"]
    row("  baseline: today's stacked float64 path (us)", f"{today_med * 1e6:.1f}", "", "",
        f"fastest call {today_fastest * 1e6:.1f}; float64 now {today_med / one64[0]:.2f}x, float32 "
        f"{today_med / one['float32 one'][0]:.2f}x faster (median); float64 now - today max |diff| "
        f"{np.abs(one_f64.predict(x1) - todays_stacked_one_step(reg)(x1)).max():.1e}")
    xs = np.random.default_rng(3).standard_normal((200, D_IN))
    gap32 = max(np.abs(one_f32.predict(x) - one_f64.predict(x)).max() for x in xs)
    row("  float32 - float64, 1 sample, max |diff|", f"{gap32:.1e}", "", "",
        "over 200 samples of std 1 (normalised outputs)")
    base_med, base_fastest = one["per member"]
    gap = np.abs(one_f64.predict(x1) - per_member_one_step(reg)(x1)).max()
    ref_gap = np.abs(one_f64.predict(x1[0]) - reg.plain_forward(x1[0])).max()
    row("  baseline: members one by one, float64 (us)", f"{base_med * 1e6:.1f}", "", "",
        f"fastest call {base_fastest * 1e6:.1f}; stacked {base_med / one64[0]:.2f}x faster (median); "
        f"max |diff| {gap:.1e}, to the plain reference {ref_gap:.1e}")
    for label, (med, fastest) in (("float32", b32), ("float64", b64)):
        ok = "meets" if med <= TARGET_BATCH_MS * 1e-3 else "misses"
        path = "predict's path" if label == default[1000] else "float32_min_rows=None"
        row(f"predict batch of 1,000, 1 core, {label}{m} (ms)", f"{med * 1e3:.3f}", ref_batch,
            f"{TARGET_BATCH_MS:.1f}", f"fastest call {fastest * 1e3:.3f}; median {ok} the target; "
                                      f"{med / 1000 * 1e6:.2f} us per sample; {path}")
    floor = batch_gflop(reg, 1000) / gflops
    arch = next((lib.get("architecture") for lib in threadpool_info() if lib["user_api"] == "blas"), None)
    row("  floor: the batch's flops at this core's sgemm rate (ms)", f"{floor * 1e3:.3f}", "", "",
        f"{batch_gflop(reg, 1000) * 1e3:.0f} MFLOP at {gflops:.0f} GFLOP/s (fastest {max(reg.hidden)}-wide "
        f"product; OpenBLAS kernels: {arch})")
    yb32, yb64 = f32.predict(xb), f64.predict(xb)
    row("  float32 - float64 on the batch, max |diff|", f"{np.abs(yb32 - yb64).max():.1e}", "", "",
        f"relative to 1 + |y|: {np.max(np.abs(yb32 - yb64) / (1 + np.abs(yb64))):.1e} (normalised outputs)")
    print("-- all cores")
    if cores >= 2 and threads >= 2:
        b32_all = call_times(f32.predict, xb, batch_calls)
        row(f"predict batch of 1,000, 2 threads, float32{m} (ms)", f"{b32_all[0] * 1e3:.3f}", ref_batch, "",
            f"fastest call {b32_all[1] * 1e3:.3f}; the rows split over two threads (one BLAS thread each)")
    else:
        row("predict batch of 1,000, 2 threads", "n/a", "", "",
            f"{cores} core(s), {threads} BLAS thread(s): predict stays on one thread (e.g. OMP_NUM_THREADS=1)")
    torch_one, _ = call_times(reg.torch_forward, x1, max(500, args.calls // 10))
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
    sys.exit(run_script(main, "bench_nn"))
