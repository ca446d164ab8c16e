"""The transfer curve: a base model transferred to a new hand, against the number of new transitions.

On each held-out path of the new hand, the RMSE of the base model transferred with N new
transitions from the other paths (or from other data, never holding the held-out paths), next to
a model trained from scratch on the same N and to a new-hand model trained leave-one-path-out on
all the other paths (`handplan.dynamics.transfer` has the methods).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from handplan.bench.anchors import bucket_label
from handplan.bench.evaluate import RolloutErrors, rollout_errors
from handplan.data.dataset import Dataset
from handplan.data.transitions import new_episode_mask
from handplan.dynamics.training import REAL_SMOOTH_WINDOW, is_simulated, train_model
from handplan.dynamics.transfer import (DEFAULT_METHOD, METHODS, check_base, episode_paths, first_transitions,
                                        transfer)
from handplan.errors import InputError

DEFAULT_BUDGETS = (0, 100, 300, 1000, 3000)


@dataclass
class TransferCurve:
    """Median RMSE (mm) per method, budget and horizon (or horizon bucket) over held-out new-hand paths;
    the frame each adapted model used and the folds skipped, per method and budget."""

    budgets: list[int]
    horizons: list[int]
    buckets: list[tuple[int, int]] = field(default_factory=list)
    errors: dict[str, dict[int, object]] = field(default_factory=dict)  # method -> budget -> RolloutErrors
    reference: object = None  # RolloutErrors of the new-hand model trained on all other paths
    reference_transitions: list[int] = field(default_factory=list)
    skipped: dict[str, dict[int, dict]] = field(default_factory=dict)  # method -> budget -> {folds, why}
    frames: dict[str, dict[int, dict[str, int]]] = field(default_factory=dict)  # method -> budget -> frame -> folds
    folds: int = 0
    #: the sizes the reference (and scratch) models were trained with (the regressor's config)
    reference_config: dict = field(default_factory=dict)

    def add(self, name: str, budget: int, errs) -> None:
        self.errors.setdefault(name, {}).setdefault(budget, RolloutErrors()).extend(errs)

    def skip(self, name: str, budget: int, why: str) -> None:
        row = self.skipped.setdefault(name, {}).setdefault(budget, {"folds": 0, "why": why})
        row["folds"] += 1

    def used_frame(self, name: str, budget: int, model) -> None:
        frame = "mirror" if model.info["frame"]["mirror"] else "none"
        by = self.frames.setdefault(name, {}).setdefault(budget, {})
        by[frame] = by.get(frame, 0) + 1

    @staticmethod
    def _columns(errs) -> dict:
        return {**{bucket_label(b): v for b, v in errs.bucket_median().items()}, **errs.median()}

    def medians(self) -> dict[str, dict[int, dict]]:
        """method -> budget -> {horizon or bucket label ("100-199"): median}."""
        return {name: {n: self._columns(errs) for n, errs in sorted(row.items())} for name, row in self.errors.items()}

    def reference_medians(self) -> dict:
        return self._columns(self.reference) if self.reference is not None else {}

    def summary(self) -> dict:
        return {"units": "median position RMSE, mm; horizons in steps at 10 Hz", "budgets": self.budgets,
                "horizons": self.horizons, "buckets": [list(b) for b in self.buckets], "folds": self.folds,
                "median_rmse": {name: {str(n): {str(h): v for h, v in by_h.items()} for n, by_h in row.items()}
                                for name, row in self.medians().items()},
                "reference_loo": {str(h): v for h, v in self.reference_medians().items()},
                "reference_transitions": self.reference_transitions, "reference_config": self.reference_config,
                "frames": {k: {str(n): v for n, v in row.items()} for k, row in self.frames.items()},
                "skipped": {k: {str(n): why for n, why in v.items()} for k, v in self.skipped.items()}}

    def table(self, column) -> str:
        """A plain-text table at one horizon (int) or bucket (label "100-199"): rows methods, columns
        budgets; then the frames the adapted models used and the folds skipped."""
        meds = self.medians()
        head = f"{'method':>16} | " + " | ".join(f"N={n:<6}" for n in self.budgets)
        lines = [head, "-" * len(head)]
        for name, row in meds.items():
            cells = [f"{row[n][column]:8.2f}" if n in row and column in row[n] else f"{'-':>8}"
                     for n in self.budgets]
            lines.append(f"{name:>16} | " + " | ".join(cells))
        if self.reference is not None:
            ref = self.reference_medians().get(column, float("nan"))
            n_ref = int(np.median(self.reference_transitions)) if self.reference_transitions else 0
            lines.append(f"{'new-hand LOO':>16} | {ref:8.2f}   (trained on all other paths, ~{n_ref} transitions)")
        return "\n".join(lines)

    def notes(self) -> list[str]:
        """The frames used and the folds skipped, one line per method and budget."""
        out = []
        for name, row in self.frames.items():
            out.append(f"{name} frame used: " + ", ".join(
                f"N={n}: " + " ".join(f"{f} {c}/{self.folds}" for f, c in sorted(by.items()))
                for n, by in sorted(row.items())))
        for name, row in self.skipped.items():
            for n, sk in sorted(row.items()):
                out.append(f"{name} at N={n}: skipped {sk['folds']} of {self.folds} folds ({sk['why']})")
        return out


def check_no_held_out(adapt_data, held_out, source: str = "data") -> None:
    """Refuse new-hand data holding a path the curve tests on (most of its states recorded in it)."""
    seen = {row.tobytes() for row in np.round(np.asarray(adapt_data.states[:, :13], float), 9)}
    for j, p in enumerate(held_out):
        rows = np.round(np.asarray(p.states[:-1, :13], float), 9)
        shared = sum(r.tobytes() in seen for r in rows)
        if len(rows) and shared > 0.5 * len(rows):
            raise InputError(source, None, f"holds {shared} of the {len(rows)} states of held-out path {j} of "
                                           "--paths: the curve would adapt on what it tests on")


def _episodes_from(dataset, order: Sequence[int]):
    """The dataset's episodes in `order` (episode positions), as one dataset."""
    block = np.cumsum(new_episode_mask(dataset.episode)) - 1
    parts = [dataset.subset(np.flatnonzero(block == k)) for k in order]
    out = Dataset.concatenate(parts)
    out.metadata = dict(dataset.metadata)
    return out


def transfer_curve(base, paths, budgets: Sequence[int] = DEFAULT_BUDGETS, methods: Sequence[str] = (DEFAULT_METHOD,),
                   *, adapt_data=None, horizons: Sequence[int] = (100,), buckets: Sequence[tuple[int, int]] = (),
                   scratch: bool = True, data_source: str = "data",
                   reference: bool = True, kind: str = "nn", starts_per_path: int = 50, seed: int = 0,
                   frame: str = "auto", residual_kind: str = "nn", threads: int | None = None,
                   train_options: dict | None = None,
                   progress: Callable[[int, int], None] | None = None) -> TransferCurve:
    """Transfer RMSE against the number of new transitions, on each held-out path of the new hand.

    `paths` is a Dataset whose episodes are the new hand's validation paths. For held-out path j
    the new transitions are the first N of `adapt_data` when given, else of the other paths taken
    from path j + 1 on (cyclically); N = 0 is the base model unadapted. `scratch` adds a `kind`
    model trained on the same N, `reference` one trained on all the other paths
    (leave-one-path-out), the figure a transfer is measured against; `train_options` go to their
    `train_model` (e.g. epochs).
    """
    check_base(base, paths.metadata.get("object"))
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise InputError("methods", None, f"unknown method {bad[0]!r}; expected some of {', '.join(METHODS)}")
    held_out = episode_paths(paths)
    n_paths = len(held_out)
    if n_paths < 2:
        raise InputError("paths", None, "a transfer curve needs at least two new-hand paths (one held out)")
    if adapt_data is not None:
        check_no_held_out(adapt_data, held_out, data_source)
    simulated = is_simulated(paths)
    smooth = 0 if simulated else REAL_SMOOTH_WINDOW
    mirror = (not simulated) and "angle" not in base.features
    options = dict({"threads": threads} if kind == "nn" else {}, **(train_options or {}))
    curve = TransferCurve(list(budgets), list(horizons), [tuple(b) for b in buckets], folds=n_paths)
    total, done = n_paths * len(budgets), 0
    for j, held in enumerate(held_out):
        others = _episodes_from(paths, [(j + i) % n_paths for i in range(1, n_paths)])
        pool = others if adapt_data is None else adapt_data

        def errors(model, j=j, held=held):
            return rollout_errors(model, [held], horizons, starts_per_path, seed + j, buckets=buckets)

        if reference:
            ref = train_model(kind, others, base.features, smooth=smooth, mirror=mirror, seed=seed, **options)
            curve.reference_transitions.append(int(ref.info["transitions"] // (2 if mirror else 1)))
            curve.reference_config = {k: v for k, v in ref.regressor.config().items()
                                      if k in ("hidden", "ensemble", "epochs", "k")}
            errs = errors(ref)
            if curve.reference is None:
                curve.reference = errs
            else:
                curve.reference.extend(errs)
        for n in budgets:
            if n == 0:
                for m in methods:
                    curve.add(m, 0, errors(base))
            else:
                sub = first_transitions(pool, n)
                for m in methods:
                    try:
                        model = transfer(base, sub, m, smooth=smooth, symmetric=mirror, frame=frame, seed=seed,
                                         residual_kind=residual_kind, threads=threads)
                        curve.add(m, n, errors(model))
                        curve.used_frame(m, n, model)
                    except InputError as exc:
                        curve.skip(m, n, exc.problem)
                if scratch:
                    try:
                        model = train_model(kind, sub, base.features, context=False, smooth=smooth, mirror=mirror,
                                            seed=seed, **options)
                        curve.add(f"scratch {kind}", n, errors(model))
                    except InputError as exc:
                        curve.skip(f"scratch {kind}", n, exc.problem)
            done += 1
            if progress:
                progress(done, total)
    return curve
