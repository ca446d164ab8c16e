"""A new object's own few paths, added so that they never make the model worse than without them.

Pooling K recorded paths of a new object with every other object's paths
usually helps, but not always: on some objects the pooled model rolls out
worse than the zero-shot one (trained on the other objects only), and a
user who recorded paths cannot tell which case is theirs.

`own_paths_model` (what `handplan train nn --own` does) combines rather than
chooses: one NN ensemble of the zero-shot model's members and some of the
pooled model's (`handplan.dynamics.combined.joined_ensemble`: the mean of
their predictions, the spread of all of them), the pooled share growing
with the own paths (`POOLED_SHARE`: 1/4 for one or two paths, the pooled
model whole from five). The combination is kept only when it rolls out
better than the zero-shot model on the own paths' held-out tails by at
least `MARGIN` (each own path cut at `HEAD_FRACTION`; a pooled model trained
with the heads stands in for the pooled one there); otherwise the zero-shot
model. Both settings were chosen leave-one-object-out over the eight blue
objects (README, "A new object's few own paths"): with one or two paths the
tails are short and were fooled by the pooled model, so it gets a small
share; the margin keeps a combination that wins on the tails by noise only
from replacing the zero-shot model.

`guarded_model` is the rule before it (the pooled model whole, or the
zero-shot one, whichever does better on the tails), kept for comparison.
Kinds without ensemble members (gp, knn) can only be taken whole: for them
`own_paths_model` is the guarded choice with the margin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from handplan import stopping
from handplan.bench.evaluate import rollout_errors
from handplan.data.paths import EvalPath
from handplan.dynamics.combined import joined_ensemble, member_subset
from handplan.dynamics.training import dataset_from_paths, train_model

#: each own path's share trained on while choosing; the rest scores the candidates
HEAD_FRACTION = 0.7
#: the horizons (steps) the candidates are compared at on the tails
VALIDATION_BUCKET = (50, 150)
#: rollouts per tail
VALIDATION_STARTS = 30
#: the pooled model's share of `own_paths_model`'s ensemble by the number of own paths (more paths: the
#: last entry), as its members' share of all the members. Chosen leave-one-object-out over the eight blue
#: objects among 0, 1/4, 2/5, 1/2, 3/5, 3/4 and 1 (benchmarks/bench_own_paths.py; README): 1/4 for K = 1
#: and 2 (larger shares, kept by the tails, lost on the remaining paths: up to 2.9 % with 1/2, 17 % with
#: the pooled model whole), the pooled model whole for K = 5; the same shares whichever object was left
#: out of the choice. 3 and 4 paths were not measured: they take the half-way 1/2
POOLED_SHARE = {1: 0.25, 2: 0.25, 3: 0.5, 4: 0.5, 5: 1.0}
#: the combination must beat the zero-shot model on the tails by this fraction of its error. Every margin
#: from 0.01 to 0.05 left no (object, K) cell worse than zero-shot over the eight objects (0: cyl35 K = 2,
#: whose tails the combination won by 0.9 %, 3.5 % worse); 0.03 is the middle of that range
MARGIN = 0.03


@dataclass
class OwnPathsChoice:
    """What `guarded_model` or `own_paths_model` chose and why: the median tail RMSE (mm) of the
    zero-shot model and of the candidate (the pooled model, or the combination), and the candidate."""

    chosen: str  # "zero-shot", "pooled" (the pooled model whole) or "combined" (zero-shot + pooled members)
    zero_shot_mm: float
    pooled_mm: float  # the candidate's: the pooled model's, or the combination's
    tails: int
    pooled_share: float = 1.0  # the candidate's share of pooled members
    members: tuple = ()  # (zero-shot, pooled) members of the candidate; () for a kind without members
    margin: float = 0.0  # the fraction of the zero-shot tail error the candidate had to win by

    def to_dict(self) -> dict:
        rule = (f"the candidate is kept if its tail RMSE is below {1 - self.margin:.2f} x the zero-shot model's"
                if self.tails else "no own paths: the zero-shot model")
        return {**self.__dict__, "members": list(self.members), "rule": rule}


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
                  zero_shot=None, pooled=None, trial=None, **options):
    """(model, OwnPathsChoice): the pooled model of `others` + `own` if, held out on the own paths'
    tails, it rolls out better than the zero-shot model of `others` alone; else the zero-shot model.
    `zero_shot`, `pooled` and `trial` (`trial_model`), when given, are those models already trained
    (the same data and seed). The rule before `own_paths_model`, kept for comparison."""
    if zero_shot is None:
        zero_shot = _trained(kind, others, metadata, seed, options)
    if not own:
        return zero_shot, OwnPathsChoice("zero-shot", float("nan"), float("nan"), 0)
    tails, trial = _tails_and_trial(kind, others, own, metadata, seed, trial, options)
    z, p = tail_error(zero_shot, tails, seed), tail_error(trial, tails, seed)
    if not p < z:
        return zero_shot, OwnPathsChoice("zero-shot", z, p, len(tails))
    if pooled is None:
        pooled = _trained(kind, list(others) + list(own), metadata, seed, options)
    return pooled, OwnPathsChoice("pooled", z, p, len(tails))


def member_counts(share: float, members: int) -> tuple[int, int]:
    """(zero-shot, pooled) member counts, each at most `members`, whose pooled share is nearest `share`
    (ties: more members); the pooled model alone for a share of 1."""
    if share >= 1.0:
        return 0, members
    pairs = [(z, p) for z in range(1, members + 1) for p in range(1, members + 1)]
    return min(pairs, key=lambda zp: (abs(zp[1] / sum(zp) - share), -sum(zp)))


def pooled_share(k: int) -> float:
    """`POOLED_SHARE` for k own paths (k >= 1)."""
    return POOLED_SHARE[min(max(1, int(k)), max(POOLED_SHARE))]


def combined(zero_shot, pooled, counts: tuple[int, int]):
    """The ensemble of the first counts[0] members of `zero_shot` and the first counts[1] of `pooled`."""
    nz, npl = counts
    if nz == 0:
        return pooled if npl == pooled.regressor.ensemble else member_subset(pooled, range(npl))
    parts = {"zero_shot": {"members": nz, "transitions": zero_shot.info.get("transitions")},
             "pooled": {"members": npl, "transitions": pooled.info.get("transitions")}}
    return joined_ensemble([member_subset(zero_shot, range(nz)), member_subset(pooled, range(npl))],
                           info={"combined_from": parts})


def own_paths_model(kind: str, others: Sequence[EvalPath], own: Sequence[EvalPath], metadata: dict, *,
                    seed: int = 0, zero_shot=None, pooled=None, trial=None, margin: float = MARGIN, **options):
    """(model, OwnPathsChoice): the zero-shot model of `others` combined with the pooled model of
    `others` + `own` (`POOLED_SHARE` of the members pooled; a kind without members: the pooled model
    whole) when, held out on the own paths' tails, the combination rolls out better than the zero-shot
    model by at least `margin` of its error; else the zero-shot model. `zero_shot`, `pooled` and `trial`
    (`trial_model`), when given, are those models already trained (the same data and seed)."""
    if zero_shot is None:
        zero_shot = _trained(kind, others, metadata, seed, options)
    if not own:
        return zero_shot, OwnPathsChoice("zero-shot", float("nan"), float("nan"), 0, margin=margin)
    tails, trial = _tails_and_trial(kind, others, own, metadata, seed, trial, options)
    with_members = kind == "nn"  # an ensemble of members (one net is an ensemble of one)
    counts = (member_counts(pooled_share(len(own)), min(zero_shot.regressor.ensemble, trial.regressor.ensemble))
              if with_members else (0, 0))
    candidate = combined(zero_shot, trial, counts) if with_members else trial
    z, c = tail_error(zero_shot, tails, seed), tail_error(candidate, tails, seed)
    chosen = ("pooled" if counts[0] == 0 else "combined") if c < (1.0 - margin) * z else "zero-shot"
    choice = OwnPathsChoice(chosen, z, c, len(tails), counts[1] / sum(counts) if with_members else 1.0,
                            counts if with_members else (), margin)
    if chosen == "zero-shot":
        return zero_shot, choice
    if pooled is None:
        pooled = _trained(kind, list(others) + list(own), metadata, seed, options)
    model = combined(zero_shot, pooled, counts) if with_members else pooled
    return model, choice


def trial_model(kind: str, others: Sequence[EvalPath], own: Sequence[EvalPath], metadata: dict, *, seed: int = 0,
                **options):
    """The pooled model trained with only the heads of the own paths (`split_path`): what the choice
    scores on their tails."""
    heads = [split_path(p)[0] for p in own]
    return _trained(kind, list(others) + heads, metadata, seed, options)


def _trained(kind: str, paths: Sequence[EvalPath], metadata: dict, seed: int, options: dict):
    """A model of `kind` trained on `paths`."""
    return train_model(kind, dataset_from_paths(list(paths), metadata), seed=seed, **options)


def _tails_and_trial(kind: str, others, own, metadata: dict, seed: int, trial, options: dict):
    """(the own paths' tails, the pooled model of their heads: `trial`, or trained now), between stop
    checks."""
    _check_stop()
    tails = [split_path(p)[1] for p in own]
    if trial is None:
        trial = trial_model(kind, others, own, metadata, seed=seed, **options)
    _check_stop()
    return tails, trial


def _check_stop() -> None:
    """A stop signal between the fits ends the choice: a model chosen from fits cut short would say
    nothing true about the own paths, so none is kept."""
    if stopping.stop_requested():
        raise stopping.StopRequested(stopping.last_signal(), kept="nothing: the choice between the zero-shot "
                                                                  "and the pooled model was not made")
