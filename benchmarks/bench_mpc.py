"""MPC solve time: one control step of the CasADi MPC (horizon rollout + Jacobian, Gauss-Newton QP).

Builds the MPC for the cyl35 NN of the control benchmark (trained on 100,000 sim transitions and
cached by benchmarks/bench_control.py; where that file is missing, a smaller one this bench collects
and trains itself, seeded, and caches beside it: 20,000 transitions, 30 epochs, the same 2 x 200 net;
or --model), plans cyl35_slot_left with it, then times `act` along
the plan's states: median, 95th percentile and fastest call (the speed on uncontended cores when
other processes share the machine), against the target of 10 ms per solve, for each horizon and
iteration count asked, with the horizon's Jacobian from the CasADi graph (the baseline, as before)
and from the model's numpy `step_jacobian` (the default), called in alternation on the same
states; the carrot step on the same states is the floor. Then the plan is tracked in closed loop
on the simulated hand (the nominal hand and `--trials` perturbed ones, `--hand-noise`) with both,
for the tracking error and success side by side: the two must solve the same problem.

`--ensemble MODEL` (an NN ensemble, e.g. the 3-member one `--train-ensemble` caches) adds the
spread term (`spread: W` for each W of `--spreads`): solve time, tracking, and the members'
position variance along each step's solution (mm^2, summed over the horizon), against W = 0.

    python benchmarks/bench_mpc.py
    python benchmarks/bench_mpc.py --horizons 10,15,20 --iterations 1,2
    python benchmarks/bench_mpc.py --train-ensemble --spreads 100,1000 --trials 2
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from handplan.dynamics.nn import one_blas_thread
from handplan.stopping import run_script

TARGET_MS = 10.0
ENSEMBLE = "/tmp/handplan_bench/ctl_cyl35_nn3_shoot100k_e60.npz"
CACHED = "/tmp/handplan_bench/ctl_cyl35_nn_shoot100k_e60.npz"
SMALL = (20_000, 30)  # transitions and epochs of the model built when CACHED is missing
SMALL_ENSEMBLE = "/tmp/handplan_bench/ctl_cyl35_nn3_shoot20k_e30.npz"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", help=f"an NN model file (default: {CACHED}, else the small one built and cached "
                                    f"under {Path(CACHED).parent})")
    ap.add_argument("--scenario", default="cyl35_slot_left")
    ap.add_argument("--horizons", default="10,20")
    ap.add_argument("--iterations", default="1,2")
    ap.add_argument("--calls", type=int, default=150)
    ap.add_argument("--trials", type=int, default=2, help="perturbed hands tracked besides the nominal one")
    ap.add_argument("--hand-noise", type=float, default=0.05)
    ap.add_argument("--ensemble", help="an NN ensemble model file: time and track the spread term with it")
    ap.add_argument("--train-ensemble", action="store_true",
                    help=f"train (or reuse) the 3-member ensemble of the control benchmark's data at {ENSEMBLE} (with "
                         f"the small model: on its data, at {SMALL_ENSEMBLE})")
    ap.add_argument("--spreads", default="100,1000", help="comma-separated spread weights (with an ensemble)")
    args = ap.parse_args()

    from handplan.control import make_controller
    from handplan.control.reference import Reference
    from handplan.dynamics import load_model
    from handplan.planners import plan
    from handplan.scenario import load_scenario

    sc = load_scenario(args.scenario)
    if args.model is None:
        args.model = CACHED if Path(CACHED).exists() else str(small_model(sc.profile().name))
    elif not Path(args.model).exists():
        raise SystemExit(f"{args.model} not found: run benchmarks/bench_control.py --scenarios {args.scenario} "
                         f"first, or leave out --model")
    print(f"model {args.model}")
    model = load_model(args.model)
    p = plan(sc, model=args.model, seed=0, time=10)
    ref = Reference.from_plan(p)
    rows = np.array(p.states)
    rows[:, 11:13] = np.nan_to_num(rows[:, 11:13])
    idx = np.linspace(0, len(rows) - 2, args.calls).astype(int)

    def timed(*ctrls):
        """Each controller's call times (ms) along the plan's states, the controllers called in turn."""
        for c in ctrls:
            c.reset(rows[0], rows[0])
        times = [[] for _ in ctrls]
        for k, i in enumerate(idx):
            for c, t in zip(ctrls, times):
                t0 = time.perf_counter()
                c.act(rows[i], k)
                t.append(time.perf_counter() - t0)
        return [np.array(t[5:]) * 1e3 for t in times]

    def line(label, t, target=True):
        ok = ("ok" if np.median(t) <= TARGET_MS else "MISSES TARGET") if target else ""
        print(f"{label:<40}{np.median(t):>10.2f}{np.percentile(t, 95):>9.2f}{t.min():>9.2f}   "
              + (f"<= {TARGET_MS:.0f} ms {ok}" if target else ""))

    def with_horizon(n):
        return sc.__class__(**{**sc.__dict__, "controller": sc.controller.__class__(
            **{**sc.controller.__dict__, "horizon": n})})

    (carrot,) = timed(make_controller("carrot", model, ref, sc))
    print(f"{'controller':<40}{'median ms':>10}{'p95 ms':>9}{'fastest':>9}   target")
    line("carrot (floor)", carrot, target=False)
    today = todays_step_jacobian(load_model(args.model))
    for N in (int(v) for v in args.horizons.split(",")):
        for it in (int(v) for v in args.iterations.split(",")):
            sc_n = with_horizon(N)
            old, before, new = timed(*(make_controller("mpc", m, ref, sc_n, options={"iterations": it, "jacobian": j})
                                       for m, j in ((model, "casadi"), (today, "numpy"), (model, "numpy"))))
            line(f"mpc N={N}, {it} GN it., CasADi", old)
            line(f"mpc N={N}, {it} GN it., numpy, before #26", before)
            line(f"mpc N={N}, {it} GN it., numpy (now)", new)
            print(f"{'':<40}{np.median(old) / np.median(new):>9.1f}x CasADi's, "
                  f"{np.median(before) / np.median(new):.2f}x before #26's speed (median)")
    f0 = rows[idx[10]][[list(today.layout.columns).index(c) for c in model.features]]
    same = max(np.abs(np.asarray(a) - np.asarray(b)).max() for a, b in zip(model.step_jacobian(f0, [1.0, -1.0]),
                                                                          today.step_jacobian(f0, [1.0, -1.0])))
    print(f"step_jacobian now - before #26, max |diff|: {same:.1e}")

    print(f"\nclosed loop on the simulated hand, {args.scenario}, plan of {p.steps} steps, nominal hand and "
          f"{args.trials} perturbed ({args.hand_noise:g}):")
    print(f"{'':<34}{'reached':>8}{'RMSE mm (time)':>16}{'RMSE mm (nearest)':>19}{'solve ms':>10}")
    track_rows(sc, p, args.model, {"casadi (before)": {"jacobian": "casadi"}, "numpy (after)": {"jacobian": "numpy"}},
               args.trials, args.hand_noise)

    float32_one(sc, p, model, args.model, rows, idx, args.trials, args.hand_noise)

    ensemble = args.ensemble
    if args.train_ensemble:
        ensemble = ENSEMBLE if Path(ENSEMBLE).exists() or args.model == CACHED else SMALL_ENSEMBLE
        if not Path(ensemble).exists():
            train_ensemble(ensemble)
    if ensemble is None:
        return
    emodel = load_model(ensemble)
    spreads = [float(v) for v in args.spreads.split(",")]
    print(f"\nspread term, {ensemble} ({emodel.regressor.ensemble} members), N={sc.controller.horizon}:")
    print(f"{'controller':<40}{'median ms':>10}{'p95 ms':>9}{'fastest':>9}   target   members' variance mm^2")
    etoday = todays_step_jacobian(load_model(ensemble))
    settings = [(emodel, w, f"mpc spread={w:g}") for w in [0.0] + spreads] + [
        (etoday, w, f"mpc spread={w:g}, before #26") for w in spreads]
    ctrls = [make_controller("mpc", m, ref, sc, options={"spread": w}) for m, w, _ in settings]
    for c in ctrls:
        c.reset(rows[0], rows[0])
    times = [[] for _ in ctrls]
    variance = [[] for _ in ctrls]
    for k, i in enumerate(idx):
        for c, t, v in zip(ctrls, times, variance):
            t0 = time.perf_counter()
            c.act(rows[i], k)
            t.append(time.perf_counter() - t0)
            d = emodel.rollout_dist(rows[i][None, :13], c.u_guess[None], rows[0][None], raw=True)
            v.append(float(np.trace(d.position_cov()[0, 1:], axis1=1, axis2=2).sum()))
    for (_, w, label), t, v in zip(settings, times, variance):
        t = np.array(t[5:]) * 1e3
        print(f"{label:<40}{np.median(t):>10.2f}{np.percentile(t, 95):>9.2f}{t.min():>9.2f}   "
              f"<= {TARGET_MS:.0f} ms {'ok' if np.median(t) <= TARGET_MS else 'MISSES TARGET'}   {np.mean(v):.4f}")
    print(f"{'':<34}{'reached':>8}{'RMSE mm (time)':>16}{'RMSE mm (nearest)':>19}{'solve ms':>10}")
    track_rows(sc, p, ensemble, {f"spread={w:g}": {"spread": w} for w in [0.0] + spreads}, args.trials,
               args.hand_noise)


def float32_one(sc, p, model, path, rows, idx, trials: int, noise: float) -> None:
    """The NN's single samples and small batches in float32 (`float32_min_rows=1`) beside the default
    (float64 below 32 rows): how far the mean rollout of the plan's actions from its start moves, the
    carrot's and the MPC's step times (in alternation), and both controllers' closed-loop figures on
    the same hands."""
    from handplan.control import make_controller, perturbed_hand, track_scenario
    from handplan.control.reference import Reference
    from handplan.dynamics import load_model
    from handplan.dynamics.nn import NNRegressor
    from handplan.sim.hand_params import load_hand

    f32 = load_model(path)
    f32.regressor = NNRegressor.from_saved({**model.regressor.config(), "float32_min_rows": 1},
                                           model.regressor.arrays())
    start, actions = np.array(p.states[0]), np.array(p.actions)
    a, b = model.rollout(start, actions, start), f32.rollout(start, actions, start)
    gap = np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])
    travel = float(np.sum(np.hypot(*np.diff(a[:, :2], axis=0).T)))
    print(f"\nthe NN in float32 from one row (float32_min_rows=1) beside float64 below 32 rows (the default):")
    print(f"mean rollout of the plan's {len(actions)} actions from its start: max position gap {gap.max():.2e} mm "
          f"(at step {int(gap.argmax())}; the path travels {travel:.0f} mm), mean {gap.mean():.2e} mm")
    ref = Reference.from_plan(p)
    for kind in ("carrot", "mpc"):
        ctrls = [make_controller(kind, m, ref, sc) for m in (model, f32)]
        for c in ctrls:
            c.reset(rows[0], rows[0])
        times = [[], []]
        for k, i in enumerate(idx):
            for c, t in zip(ctrls, times):
                t0 = time.perf_counter()
                c.act(rows[i], k)
                t.append(time.perf_counter() - t0)
        (t64, t32) = (np.array(t[5:]) * 1e3 for t in times)
        print(f"{kind} step (ms), float64 / float32: median {np.median(t64):.2f} / {np.median(t32):.2f}, "
              f"fastest {t64.min():.2f} / {t32.min():.2f}")
    hands = [None] + [perturbed_hand(load_hand(sc.hand), noise, np.random.default_rng(100 + t)) for t in range(trials)]
    print(f"{'':<34}{'reached':>8}{'RMSE mm (time)':>16}{'RMSE mm (nearest)':>19}{'steps':>7}")
    for kind in ("carrot", "mpc"):
        for label, m in (("float64", model), ("float32", f32)):
            figs = [track_scenario(sc, p, kind, model=m, hand_params=h, seed=t)[1] for t, h in enumerate(hands)]
            reached = f"{sum(f['reached'] for f in figs)}/{len(figs)}"
            print(f"{kind + ', ' + label:<34}{reached:>8}{np.mean([f['rmse_time_mm'] for f in figs]):>16.4f}"
                  f"{np.mean([f['rmse_nearest_mm'] for f in figs]):>19.4f}{np.mean([f['steps'] for f in figs]):>7.0f}")


def track_rows(sc, p, model, settings: dict, trials: int, noise: float) -> None:
    """Track plan `p` with the MPC under each of `settings` (label -> options) on the nominal hand and
    `trials` perturbed ones (the same hands for every setting); one line of figures per setting."""
    from handplan.control import perturbed_hand, track_scenario
    from handplan.sim.hand_params import load_hand

    hands = [None] + [perturbed_hand(load_hand(sc.hand), noise, np.random.default_rng(100 + t)) for t in range(trials)]
    for label, opts in settings.items():
        figs = [track_scenario(sc, p, "mpc", model=model, hand_params=h, seed=t, options=opts)[1]
                for t, h in enumerate(hands)]
        reached = sum(f["reached"] for f in figs)
        print(f"{label:<34}{f'{reached}/{len(figs)}':>8}{np.mean([f['rmse_time_mm'] for f in figs]):>16.3f}"
              f"{np.mean([f['rmse_nearest_mm'] for f in figs]):>19.3f}"
              f"{np.mean([f['compute_mean_ms'] for f in figs]):>10.2f}")


def todays_step_jacobian(model):
    """`model` (a LearnedModel of an NN) with `step_jacobian` as it was before issue 26, the baseline:
    each member's Jacobian in turn from the active units' rows gathered, the inputs concatenated and
    the normalisation's chain rule made at every call."""
    import types

    reg = model.regressor

    def member(x, m):
        h, active = x, []
        for W, b in zip(reg._W[:-1], reg._b[:-1]):
            z = h @ W[m] + b[m]
            on = np.flatnonzero(z > 0.0)
            h = np.zeros_like(z)
            h[on] = z[on]
            active.append(on)
        y = h @ reg._W[-1][m] + reg._b[-1][m]
        J = reg._W_t[-1][m]
        for Wt, on in zip(reversed(reg._W_t[:-1]), reversed(active)):
            J = J[:, on] @ Wt[m][on]
        return y, J

    def each_jacobian(X):
        Y, J = np.empty((reg.ensemble, reg.d_out)), np.empty((reg.ensemble, reg.d_out, reg.d_in))
        with one_blas_thread():
            for m in range(reg.ensemble):
                Y[m], J[m] = member(X[m], m)
        return Y, J

    def step_jacobian(self, feats, action, ctx=None, members=False):
        n, k = self.norm, len(self.features)
        f = np.asarray(feats, dtype=float).reshape(-1, k)
        rows = len(f)
        parts = [f, np.broadcast_to(np.asarray(action, dtype=float), (rows, self._action_dim))]
        if len(self.context):
            parts.append(np.broadcast_to(np.asarray(ctx, dtype=float).ravel(), (rows, len(self.context))))
        x = (np.concatenate(parts, axis=1) - n["x_mean"]) / n["x_std"]
        M = reg.ensemble
        y, J = each_jacobian(x if members or M == 1 else np.repeat(x, M, axis=0))
        if not members and M > 1:
            y, J = y.mean(axis=0, keepdims=True), J.mean(axis=0, keepdims=True)
        nxt = f + y * n["y_std"] + n["y_mean"]
        d = J * (n["y_std"][:, None] / n["x_std"][None, :])
        A = d[:, :, :k] + np.eye(k)
        B = d[:, :, k:k + self._action_dim]
        return (nxt, A, B) if members else (nxt[0], A[0], B[0])

    model.step_jacobian = types.MethodType(step_jacobian, model)
    return model


def small_model(obj: str) -> Path:
    """The control benchmark's NN for `obj` on fewer transitions (`SMALL`), collected (seed 0, shoot
    strategy), trained (seed 0) and cached by bench_control's own functions on first use."""
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_control import nn_for

    return nn_for(obj, *SMALL)


def train_ensemble(path: str) -> None:
    """The 3-member 2 x 200 ensemble on the control benchmark's cyl35 data (cached at `path`): 100,000
    transitions, 60 epochs for `ENSEMBLE`, else the small model's `SMALL`."""
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_control import data_for
    from handplan.data.dataset import Dataset
    from handplan.dynamics.training import train_model

    transitions, epochs = (100_000, 60) if path == ENSEMBLE else SMALL
    t0 = time.perf_counter()
    model = train_model("nn", Dataset.load(data_for("cyl35", transitions)), seed=0, epochs=epochs,
                        hidden=(200, 200), ensemble=3)
    model.save(path)
    print(f"  trained the ensemble in {time.perf_counter() - t0:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_mpc"))
