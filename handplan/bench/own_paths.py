"""A new object's own few paths, added so that they never make the model worse than without them.

Pooling K recorded paths of a new object with every other object's paths
usually helps, but not always: on some objects the pooled model rolls out
worse than the zero-shot one (trained on the other objects only), and a
user who recorded paths cannot tell which case is theirs. `guarded_model`
decides by the object's own data, held out: each own path is cut at
`HEAD_FRACTION` of its length; a pooled model trained with the heads and the
zero-shot model are rolled out on the tails (horizons drawn in
`VALIDATION_BUCKET`), and the pooled model (then retrained on the whole own
paths) is kept only when it does better there. The zero-shot model is the
fallback, so the choice costs one more fit than pooling.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from handplan import stopping
from handplan.bench.evaluate import rollout_errors
from handplan.data.paths import EvalPath
from handplan.dynamics.training import dataset_from_paths, train_model

#: each own path's share trained on while choosing; the rest scores the candidates
HEAD_FRACTION = 0.7
#: the horizons (steps) the candidates are compared at on the tails
VALIDATION_BUCKET = (50, 150)
#: rollouts per tail
VALIDATION_STARTS = 30


@dataclass
class OwnPathsChoice:
    """What `guarded_model` chose and why: the median tail RMSE (mm) of each candidate."""

    chosen: str  # "pooled" or "zero-shot"
    zero_shot_mm: float
    pooled_mm: float
    tails: int

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def split_path(path: EvalPath, fraction: float = HEAD_FRACTION) -> tuple[EvalPath, EvalPath]:
    """(head, tail) of a path cut at `fraction` of its states; the tail starts where the head ends."""
    cut = max(2, int(round(fraction * len(path.states))))
    head = EvalPath(path.states[:cut], path.actions[:cut - 1], f"{path.name} head", path.success)
    tail = EvalPath(path.states[cut - 1:], path.actions[cut - 1:], f"{path.name} tail", path.success)
    return head, tail


def tail_error(model, tails: Sequence[EvalPath], seed: int) -> float:
    """Median position RMSE (mm) of rollouts on the tails, horizons drawn in `VALIDATION_BUCKET`."""
    errs = rollout_errors(model, list(tails), (), VALIDATION_STARTS, seed, buckets=(VALIDATION_BUCKET,))
    v = errs.bucket_rmse.get(VALIDATION_BUCKET, np.empty(0))
    return float(np.median(v)) if len(v) else float("inf")


def guarded_model(kind: str, others: Sequence[EvalPath], own: Sequence[EvalPath], metadata: dict, *, seed: int = 0,
                  zero_shot=None, pooled=None, **options):
    """(model, OwnPathsChoice): the pooled model of `others` + `own` if, held out on the own paths'
    tails, it rolls out better than the zero-shot model of `others` alone; else the zero-shot model.
    `zero_shot` and `pooled`, when given, are those models already trained (the same data and seed)."""
    if zero_shot is None:
        zero_shot = train_model(kind, dataset_from_paths(list(others), metadata), seed=seed, **options)
    if not own:
        return zero_shot, OwnPathsChoice("zero-shot", float("nan"), float("nan"), 0)
    _check_stop()
    heads, tails = zip(*(split_path(p) for p in own))
    trial = train_model(kind, dataset_from_paths(list(others) + list(heads), metadata), seed=seed, **options)
    _check_stop()
    z, p = tail_error(zero_shot, tails, seed), tail_error(trial, tails, seed)
    if not p < z:
        return zero_shot, OwnPathsChoice("zero-shot", z, p, len(tails))
    if pooled is None:
        pooled = train_model(kind, dataset_from_paths(list(others) + list(own), metadata), seed=seed, **options)
    return pooled, OwnPathsChoice("pooled", z, p, len(tails))


def _check_stop() -> None:
    """A stop signal between the fits ends the choice: a model chosen from fits cut short would say
    nothing true about the own paths, so none is kept."""
    if stopping.stop_requested():
        raise stopping.StopRequested(stopping.last_signal(), kept="nothing: the choice between the zero-shot "
                                                                  "and the pooled model was not made")
