"""GP and k-NN regressor speed, against the reference's 440 ms per GP prediction.

Synthetic training set shaped like a transition model's: 300,000 points,
d_in = 8 (6 state features on a 3-D manifold + the 2 discrete action columns),
d_out = 4 smooth state deltas plus noise, normalised as `LearnedModel` does.
Prints, for gp, local_gp and knn on one core (BLAS limited to one thread):
the median one-query time, the median time of one 8-action batch (one state,
all 8 discrete actions, as the tracker asks), the fit time, and the held-out
RMSE in units of the target std. Then the diffusion-map eigensolvers.

    python benchmarks/bench_gp.py                 # 300,000 points
    python benchmarks/bench_gp.py --points 50000 --repeats 50
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from threadpoolctl import threadpool_limits

from handplan.dynamics.diffusion import diffusion_map
from handplan.dynamics.gp import LocalGPRegressor, ManifoldGPRegressor
from handplan.dynamics.knn import KNNRegressor
from handplan.layout import DISCRETE_ACTIONS
from handplan.stopping import run_script

REFERENCE_MS = 440.0  # the reference's time per GP prediction
TARGET_ONE_MS = 10.0
TARGET_BATCH_MS = 15.0


def synthetic(n: int, seed: int):
    """Raw (states, actions, deltas): states on a 3-D manifold in 6-D, 8 discrete actions."""
    rng = np.random.default_rng(seed)
    mix = np.random.default_rng(1234).normal(size=(3, 6))
    lat = rng.uniform(-1.0, 1.0, size=(n, 3))
    states = np.tanh(lat @ mix) + 0.02 * rng.normal(size=(n, 6))
    actions = DISCRETE_ACTIONS[rng.integers(0, len(DISCRETE_ACTIONS), n)]
    return states, actions, deltas(states, actions, rng)


def deltas(states, actions, rng=None):
    s, a = states, actions
    out = np.stack([
        0.3 * a[:, 0] * (1 + 0.5 * s[:, 0]) + 0.1 * np.sin(2 * s[:, 1]),
        0.3 * a[:, 1] * (1 - 0.4 * s[:, 2]) + 0.1 * s[:, 3] * s[:, 0],
        0.5 * (a[:, 0] - a[:, 1]) * np.cos(s[:, 4]),
        0.2 * (a[:, 0] + a[:, 1]) + 0.2 * s[:, 5] ** 2,
    ], axis=1)
    if rng is not None:
        out += 0.01 * rng.normal(size=out.shape)
    return out


def timed(fn, inputs, repeats: int) -> tuple[float, float, float]:
    """Median wall, 90th-percentile wall and median CPU time (ms) of fn(x), x cycling through inputs.

    On a shared machine the wall time includes waiting for a core; the CPU
    time is the work itself.
    """
    wall, cpu = [], []
    for r in range(repeats):
        x = inputs[r % len(inputs)]
        t0, c0 = time.perf_counter(), time.process_time()
        fn(x)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)) * 1e3, float(np.percentile(wall, 90)) * 1e3, float(np.median(cpu)) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=300_000)
    ap.add_argument("--repeats", type=int, default=100, help="queries / batches timed (median reported)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    states, actions, Y = synthetic(args.points, args.seed)
    X = np.hstack([states, actions])
    x_mean, x_std, y_mean, y_std = X.mean(0), X.std(0), Y.mean(0), Y.std(0)
    Xn, Yn = (X - x_mean) / x_std, (Y - y_mean) / y_std
    test_s, test_a, _ = synthetic(2000, args.seed + 1)
    Xt = (np.hstack([test_s, test_a]) - x_mean) / x_std
    Yt = (deltas(test_s, test_a) - y_mean) / y_std
    rng = np.random.default_rng(args.seed + 2)
    singles = [Xt[i:i + 1] for i in rng.choice(len(Xt), args.repeats, replace=False)]
    batches = []
    for i in rng.choice(len(test_s), args.repeats, replace=False):
        rows = np.hstack([np.repeat(test_s[i:i + 1], len(DISCRETE_ACTIONS), axis=0), DISCRETE_ACTIONS])
        batches.append((rows - x_mean) / x_std)

    print(f"{args.points:,} training points, d_in = {X.shape[1]}, d_out = {Y.shape[1]}, BLAS on one thread")
    print("times in ms: wall median (wall p90) [CPU median]")
    print(f"{'regressor':24s} {'1 query':>22s} {'8-action batch':>24s} {'fit s':>6s} "
          f"{'RMSE/std':>9s} {'maps/batch':>11s}")
    with threadpool_limits(limits=1):
        runs = [("gp", ManifoldGPRegressor()), ("local_gp", LocalGPRegressor()), ("knn", KNNRegressor()),
                ("gp, no shared columns", ManifoldGPRegressor(shared_columns=[]))]
        fitted = {}
        for name, reg in runs:
            t0 = time.perf_counter()
            reg.fit(Xn, Yn, seed=0)
            fit_s = time.perf_counter() - t0
            fitted[name] = reg
            reg.predict(Xt[:3])  # warm up
            one, one90, one_cpu = timed(reg.predict_dist, singles, args.repeats)
            batch, batch90, batch_cpu = timed(reg.predict_dist, batches, args.repeats)
            rmse = float(np.sqrt(np.mean((reg.predict(Xt[:500]) - Yt[:500]) ** 2)))
            maps = ""
            if isinstance(reg, ManifoldGPRegressor):
                maps = f"{np.mean([reg.neighbourhoods(b).n_maps for b in batches[:20]]):.2f}"
            print(f"{name:24s} {one:7.2f} ({one90:5.1f}) [{one_cpu:5.2f}] {batch:9.2f} ({batch90:5.1f}) "
                  f"[{batch_cpu:5.2f}] {fit_s:6.1f} {rmse:9.4f} {maps:>11s}")
        print(f"{'target':24s} {TARGET_ONE_MS:7.0f} {'':14s} {TARGET_BATCH_MS:9.0f}")
        print(f"{'reference (per GP pred.)':24s} {REFERENCE_MS:7.0f} {'':14s} {8 * REFERENCE_MS:9.0f}")

        gp = fitted["gp"]
        P = gp.X_[gp.neighbourhoods(batches[0]).k1_sets[0]]
        print(f"\ndiffusion map of one shared K1 set ({len(P)} points), ms wall [CPU]:")
        for solver in ("subspace", "eigh"):
            dm = diffusion_map(P, 3, 1, 1.0, solver)
            ms, _, ms_cpu = timed(lambda p: diffusion_map(p, 3, 1, 1.0, solver), [P],
                                  30 if solver == "subspace" else 5)
            print(f"  {solver:9s} {ms:8.2f} [{ms_cpu:7.2f}]   eigenvalues {np.round(dm.lam, 5)}   "
                  f"iterations {dm.iterations}")
        from scipy.sparse.linalg import eigsh

        def arpack(p):  # the float64 textbook route: full kernel, symmetric normalisation, ARPACK
            pc = p - p.mean(0)
            K = np.exp(-((pc[:, None, :] - pc[None]) ** 2).sum(-1) / dm.eps)
            s = 1 / np.sqrt(K.sum(1))
            return eigsh(K * s[:, None] * s[None], k=4, which="LA", v0=np.ones(len(p)))

        ms, _, ms_cpu = timed(arpack, [P], 5)
        print(f"  {'eigsh':9s} {ms:8.2f} [{ms_cpu:7.2f}]   (ARPACK on the float64 kernel built directly)")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_gp"))
