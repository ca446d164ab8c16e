"""One NN ensemble made of the members of several: `joined_ensemble`.

Two NN models of the same features (say one trained on other objects only
and one trained with a new object's paths too) normalise their inputs and
targets each by its own data. Both are affine maps around the nets, so a
member of one can be rewritten, exactly, to work in the other's
normalisation: its first layer absorbs the input map, its output layer the
target map. The members of both then form one ensemble of the usual kind: a
`LearnedModel` over an `NNRegressor` whose prediction is the mean of all the
members and whose spread is theirs (`predict_dist`, `rollout_dist`), saved
and loaded as any NN model file (nothing in the format changes).

A member keeps its own dynamics bit for bit up to rounding (see
`test_combined.py`); what the joined model changes is the box its rollouts
are clipped to (the union of the models' boxes) and the mean, which weighs
every member alike: a model given with m of its members (`members`) weighs
m / (all members) of the whole.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from handplan.dynamics.learned import LearnedModel
from handplan.dynamics.nn import NNRegressor
from handplan.errors import InputError


def member_subset(model: LearnedModel, members: Sequence[int]) -> LearnedModel:
    """`model` with only the ensemble members `members` (indices), the rest of it shared."""
    reg = _nn_of(model, "model")
    idx = [int(m) for m in members]
    if not idx or min(idx) < 0 or max(idx) >= reg.ensemble or len(set(idx)) != len(idx):
        raise InputError("members", None, f"expected distinct member indices in 0..{reg.ensemble - 1}, got {idx}")
    arrays = {name: a[idx] for name, a in reg.arrays().items()}
    config = dict(reg.config(), ensemble=len(idx))
    return LearnedModel(NNRegressor.from_saved(config, arrays), model.features, model.context, dict(model.norm),
                        dict(model.info), layout=model.layout)


def joined_ensemble(models: Sequence[LearnedModel], info: dict | None = None) -> LearnedModel:
    """One ensemble of every member of `models` (NN models of the same features, context, layout and
    hidden sizes, no object inputs), in the normalisation of the last; `info` that of the last, updated
    with `info`."""
    if not models:
        raise InputError("models", None, "expected at least one model to join")
    base = models[-1]
    regs = [_nn_of(m, f"models[{i}]") for i, m in enumerate(models)]
    for i, (m, reg) in enumerate(zip(models, regs)):
        same = (m.features == base.features and m.context == base.context and m.layout == base.layout
                and reg.hidden == regs[-1].hidden and reg.d_in == regs[-1].d_in)
        if not same or m.object_features:
            raise InputError(f"models[{i}]", None, "joined models must share features, context, hand and hidden "
                                                   "sizes, with no object inputs")
    layers = len(regs[-1].hidden) + 1
    weights: list[list[np.ndarray]] = [[] for _ in range(layers)]
    biases: list[list[np.ndarray]] = [[] for _ in range(layers)]
    for m, reg in zip(models, regs):
        W, b = _in_normalisation(m, reg, base.norm)
        for layer in range(len(W)):
            weights[layer].append(W[layer])
            biases[layer].append(b[layer])
    arrays = {f"W{i}": np.concatenate(Ws) for i, Ws in enumerate(weights, start=1)}
    arrays.update({f"b{i}": np.concatenate(bs) for i, bs in enumerate(biases, start=1)})
    config = dict(regs[-1].config(), ensemble=sum(r.ensemble for r in regs))
    norm = dict(base.norm)
    norm["f_low"] = np.min([m.norm["f_low"] for m in models], axis=0)
    norm["f_high"] = np.max([m.norm["f_high"] for m in models], axis=0)
    return LearnedModel(NNRegressor.from_saved(config, arrays), base.features, base.context, norm,
                        dict(base.info, **(info or {})), layout=base.layout)


def _nn_of(model, what: str) -> NNRegressor:
    reg = getattr(model, "regressor", None)
    if not isinstance(model, LearnedModel) or type(model) is not LearnedModel or not isinstance(reg, NNRegressor):
        raise InputError(what, None, "expected an NN model as `handplan train nn` writes it (not transferred, "
                                     "not another regressor)")
    return reg


def _in_normalisation(model: LearnedModel, reg: NNRegressor, norm: dict) -> tuple[list, list]:
    """`reg`'s weights and biases (copies) rewritten to take inputs and give targets in `norm`'s
    normalisation instead of `model`'s: x_own = x * (s / s_own) + (m - m_own) / s_own on the way in,
    y = y_own * (t_own / t) + (n_own - n) / t on the way out."""
    own = model.norm
    arrays = reg.arrays()  # copies
    layers = len(reg.hidden) + 1
    W = [arrays[f"W{i}"] for i in range(1, layers + 1)]
    b = [arrays[f"b{i}"] for i in range(1, layers + 1)]
    shift = (norm["x_mean"] - own["x_mean"]) / own["x_std"]
    b[0] = b[0] + np.einsum("i,mio->mo", shift, W[0])
    W[0] = W[0] * (norm["x_std"] / own["x_std"])[None, :, None]
    ratio = own["y_std"] / norm["y_std"]
    W[-1] = W[-1] * ratio[None, None, :]
    b[-1] = b[-1] * ratio[None, :] + ((own["y_mean"] - norm["y_mean"]) / norm["y_std"])[None, :]
    return W, b
