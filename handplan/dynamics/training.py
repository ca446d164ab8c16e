"""Training recipes: which regressor, which features, from which data.

`train_model("nn", dataset)` is what `handplan train` and the evaluation
harness call; the defaults follow the reference work (x, y, load1, load2,
plus the angle for non-circular objects; the episode's first state as
context).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from handplan.errors import InputError

#: model kinds of `handplan train` and the regressor each one builds
KINDS = {"nn": "nn", "gp": "gp", "local-gp": "local_gp", "knn": "knn"}


def default_features(object_name: str | None) -> list[str]:
    """x, y, load1, load2, plus angle when the object's orientation is observable."""
    from handplan.data.rum import split_hand
    from handplan.data.transitions import default_features as base
    from handplan.objects import OBJECT_NAMES, get_object

    circular = True
    if object_name:
        name = split_hand(str(object_name))[0]
        if name in OBJECT_NAMES:
            circular = get_object(name).circular
    return base(circular)


def build_regressor(kind: str, **options):
    from handplan.dynamics.regressor import get_regressor_class

    if kind not in KINDS:
        raise InputError("kind", None, f"unknown model kind {kind!r}; expected one of {', '.join(KINDS)}")
    cls = get_regressor_class(KINDS[kind])
    try:
        return cls(**{k: v for k, v in options.items() if v is not None})
    except TypeError as exc:
        raise InputError(kind, None, f"bad option for a {kind} model: {exc}") from None


#: below this many training episodes the episode-start context is left out by default: with few
#: episodes it identifies the episode and a model overfits to it (measured on sim data)
CONTEXT_MIN_EPISODES = 30


def train_model(kind: str, dataset, features: Sequence[str] | None = None, context: bool | None = None, *,
                seed: int = 0, progress=None, source: str = "dataset", **options):
    """Fit a `LearnedModel` of `kind` on a Dataset.

    context: append the episode's first state to the input; None decides by the
    number of training episodes (`CONTEXT_MIN_EPISODES`).
    """
    from handplan.dynamics.model import LearnedModel

    if context is None:
        context = dataset.n_episodes >= CONTEXT_MIN_EPISODES
    feats = list(features) if features else default_features(dataset.metadata.get("object"))
    reg = build_regressor(kind, **options)
    model = LearnedModel.fit(reg, dataset, feats, feats if context else (), seed=seed, progress=progress,
                             source=source)
    model.info["kind"] = kind
    return model


def dataset_from_paths(paths, metadata: dict | None = None):
    """A Dataset from evaluation paths (states (M, 13), actions (N, 2)): transitions k -> k + 1."""
    from handplan.data.dataset import Dataset
    from handplan.data.transitions import Episode

    episodes = []
    for i, p in enumerate(paths):
        m = len(p.states)
        if m < 2:
            continue
        episodes.append(Episode(p.states[:-1, :13], np.asarray(p.actions[:m - 1], float), p.states[1:, :13],
                                None, episode_number=i, failed=False))
    if not episodes:
        raise InputError("paths", None, "no path with at least two states to train on")
    return Dataset.from_episodes(episodes, dict(metadata or {}))
