"""Multi-step fine-tuning: train a one-step NN model further on its own rollouts.

A `LearnedModel` learns one-step deltas, but it is judged (and used by the
planners and the tracker) on rollouts of 100-400 steps, where a small bias per
step compounds. `multistep_finetune` starts from the one-step weights and
minimises the error of `horizon`-step rollouts along the training episodes,
backpropagating through the rollout: each step's prediction is the next
step's input, clipped to the model's feature box as in `rollout_batch`.

Each ensemble member is rolled out on its own (members stay independent, so
the spread across them keeps meaning something). The error of each feature is
scaled by that feature's standard deviation in the training states, so
positions and loads weigh alike. A seeded tenth of the windows is held out:
training stops when their rollout error has not improved for `patience`
epochs, and the best weights are kept, the one-step weights included (so
fine-tuning never leaves a model worse on the held-out windows than it found
it).
"""

from __future__ import annotations

import time

import numpy as np

from handplan.data.transitions import new_episode_mask
from handplan.dynamics.learned import usable_rows

#: rollout steps per training window
MULTISTEP_HORIZON = 30
#: steps between the starts of consecutive windows of an episode
MULTISTEP_STRIDE = 10
MULTISTEP_EPOCHS = 20
MULTISTEP_LR = 3e-4
MULTISTEP_BATCH = 256
MULTISTEP_PATIENCE = 4
#: share of the windows held out for early stopping
MULTISTEP_VAL_FRACTION = 0.1


def window_starts(episode: np.ndarray, usable: np.ndarray, horizon: int, stride: int) -> np.ndarray:
    """Row indices t such that rows t .. t + horizon - 1 are usable and in one episode block; of each
    run of consecutive such starts, every `stride`-th from the run's first."""
    n = len(episode)
    if n < horizon:
        return np.empty(0, dtype=int)
    bad = np.r_[0, np.cumsum(~usable)]  # bad[j] = unusable rows before j
    block = np.cumsum(new_episode_mask(episode))
    t = np.arange(n - horizon + 1)
    ok = (bad[t + horizon] - bad[t] == 0) & (block[t] == block[t + horizon - 1])
    starts = np.flatnonzero(ok)
    if not len(starts):
        return starts
    # thin to every stride-th start, counted from each run's beginning
    run_start = np.r_[True, np.diff(starts) != 1]
    run_id = np.cumsum(run_start) - 1
    offset = starts - starts[run_start][run_id]
    return starts[offset % stride == 0]


def rollout_windows(model, dataset, horizon: int, stride: int, row_objects=None):
    """Training windows of `dataset` for `model`: the first features (W, k), the actions (W, H, d),
    the inputs after the action (W, e; context and object descriptor, constant along an episode)
    and the target features of the next H states (W, H, k)."""
    k = len(model.features)
    X, Y = model.training_arrays(dataset, row_objects)
    _, usable = usable_rows(dataset, X, Y)
    t0 = window_starts(dataset.episode, usable, horizon, stride)
    steps = t0[:, None] + np.arange(horizon)[None, :]
    a = model.layout.action_dim
    targets = dataset.next_states[:, model.feature_columns][steps]
    return X[t0, :k], X[steps, k:k + a], X[t0, k + a:], targets


def multistep_finetune(model, dataset, horizon: int = MULTISTEP_HORIZON, *, stride: int = MULTISTEP_STRIDE,
                       epochs: int = MULTISTEP_EPOCHS, lr: float = MULTISTEP_LR, batch: int = MULTISTEP_BATCH,
                       patience: int = MULTISTEP_PATIENCE, seed: int = 0, row_objects=None, progress=None):
    """Fine-tune `model` (a `LearnedModel` with an nn regressor) on `horizon`-step rollouts of
    `dataset` (the data it was fitted on, after smoothing and augmentation) in place; returns it.

    With too few windows (fewer than 20) the model is returned unchanged and says so in its info."""
    import torch

    reg = model.regressor
    f0, acts, extra, targets = rollout_windows(model, dataset, horizon, stride, row_objects)
    info = {"horizon": int(horizon), "windows": int(len(f0))}
    if len(f0) < 20:
        model.info["multistep"] = dict(info, skipped="too few windows")
        return model
    n = model.norm
    k = len(model.features)
    angle = np.array([f == "angle" for f in model.features])
    rng = np.random.default_rng([seed, 7])
    order = rng.permutation(len(f0))
    n_val = max(1, int(round(MULTISTEP_VAL_FRACTION * len(f0))))
    va, tr = order[:n_val], order[n_val:]

    t_start = time.perf_counter()
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one intra-op thread, as the nn's own fit (see handplan.dynamics.nn)
    try:
        def tensor(a):
            return torch.as_tensor(np.asarray(a, dtype=np.float32))

        xm, xs = tensor(n["x_mean"]), tensor(n["x_std"])
        ym, ys = tensor(n["y_mean"]), tensor(n["y_std"])
        low, high = tensor(n["f_low"]), tensor(n["f_high"])
        scale = tensor(n["x_std"][:k])
        is_angle = torch.as_tensor(angle)
        data = [tensor(a) for a in (f0, acts, extra, targets)]
        module = reg.torch_module()
        params = list(module.parameters())
        opt = torch.optim.Adam(params, lr=lr)
        M = reg.ensemble

        def loss_of(idx) -> torch.Tensor:
            f, a, e, y = (d[idx] for d in data)
            feats = f.expand(M, *f.shape)  # (M, B, k): every member rolls out on its own
            total = 0.0
            for t in range(horizon):
                parts = [feats, a[:, t].expand(M, *a[:, t].shape)]
                if e.shape[1]:
                    parts.append(e.expand(M, *e.shape))
                x = (torch.cat(parts, dim=2) - xm) / xs
                feats = torch.clamp(feats + module(x) * ys + ym, low, high)
                d = feats - y[:, t]
                if angle.any():
                    d = torch.where(is_angle, torch.atan2(torch.sin(d), torch.cos(d)), d)
                total = total + ((d / scale) ** 2).mean()
            return total / horizon

        def val_loss() -> float:
            with torch.no_grad():
                chunks = [va[s:s + 4096] for s in range(0, len(va), 4096)]
                return float(sum(loss_of(torch.as_tensor(c)) * len(c) for c in chunks) / len(va))

        best = [p.detach().clone() for p in params]
        best_val = first_val = val_loss()
        best_epoch, epoch = 0, 0
        for epoch in range(1, epochs + 1):
            perm = rng.permutation(tr)
            for s in range(0, len(perm), batch):
                opt.zero_grad()
                loss_of(torch.as_tensor(perm[s:s + batch])).backward()
                opt.step()
            v = val_loss()
            if v < best_val * (1.0 - 1e-4):
                best_val, best_epoch = v, epoch
                best = [p.detach().clone() for p in params]
            if progress is not None:
                progress(epoch, epochs)
            if epoch - best_epoch >= patience:
                break
        with torch.no_grad():
            for p, b in zip(params, best):
                p.copy_(b)
        reg.load_torch_module(module)
    finally:
        torch.set_num_threads(prev_threads)
    model.info["multistep"] = dict(info, epochs_run=int(epoch), best_epoch=int(best_epoch),
                                   val_loss_before=round(first_val, 6), val_loss_after=round(best_val, 6),
                                   seconds=round(time.perf_counter() - t_start, 2))
    return model
