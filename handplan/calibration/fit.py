"""Fit the sim hand to real paths, and check the fit on held-out paths.

`calibrate` searches the chosen parameters (`parameters.PARAMETERS`) in unit
coordinates with a gradient-free search (`search`: CMA-ES, or bounded
Nelder-Mead for a few parameters), because the contact simulation is not
differentiable; every cost evaluation rolls the sim out over all training
windows in a process pool (`objective.RolloutObjective`), a CMA-ES
generation's candidates together. The budget is a number of cost
evaluations, the starting hand's among them. Before and after, the sim is
scored on the held-out paths with the evaluation protocol
(`handplan.bench.evaluate.rollout_errors`: random start points, RMSE against
the smoothed real path, median per horizon), counting the windows in which
the sim failed.

Real paths must be in the sim's frame (action (-1, 1) moves the object
towards +x): `to_sim_frame` mirrors a mirrored recording (the red hand's)
about its own centre line.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import yaml

from handplan import stopping
from handplan.bench.evaluate import rollout_errors
from handplan.calibration.objective import (DEFAULT_FAILURE_COST, DEFAULT_LOAD_WEIGHT, RolloutObjective,
                                           make_window_sets, previous_actions)
from handplan.calibration.parameters import ParameterSpace, parse_parameters
from handplan.calibration.search import DEFAULT_SIGMA, METHODS, cmaes, nelder_mead, pick_method
from handplan.data.dataset import Dataset, load_any
from handplan.data.rum import split_hand
from handplan.sim.hand_params import HandParams, load_hand
from handplan.dynamics.transfer import HandFrame, episode_paths, hand_centre, lateral_direction
from handplan.errors import InputError
from handplan.files import read_text
from handplan.objects import get_object
from handplan.outputs import atomic_write

DEFAULT_BUDGET = 200
DEFAULT_METHOD = "auto"  # Nelder-Mead for up to 4 parameters, CMA-ES above (`search.pick_method`)
#: window lengths fitted on: 100 steps for the response to each action, 400 for the drift
DEFAULT_WINDOWS = (100, 400)
DEFAULT_HORIZONS = (100, 400)
#: below this many windows a fit says more about the windows than about the hand
MIN_WINDOWS = 3
_PROVENANCE = "# handplan calibrate:"


@dataclass
class CalibrationResult:
    hand: HandParams
    start: HandParams
    object: str
    values: dict[str, float]  # factors (or palm offsets, mm) relative to the starting hand
    readings: dict[str, tuple[float, float]]  # parameter: (start value, calibrated value)
    train: dict[str, dict]  # "before" / "after": window errors on the training paths
    holdout: dict[str, dict[int, float]] = field(default_factory=dict)  # "before" / "after": H -> median RMSE
    #: "before" / "after": H -> [held-out windows where the sim failed, windows]
    holdout_failures: dict[str, dict[int, list[int]]] = field(default_factory=dict)
    #: H -> {"windows", "before", "after"}: median RMSE over the held-out windows neither hand failed in
    holdout_held: dict[int, dict] = field(default_factory=dict)
    evaluations: int = 0
    method: str = ""
    mirrored: bool = False
    history: list[float] = field(default_factory=list)  # best cost after each evaluation
    stopped: bool = False  # a stop signal ended the search early: `hand` is the best found by then

    def summary(self) -> dict:
        return {"object": self.object, "start_hand": self.start.name, "hand": self.hand.name,
                "mirrored": self.mirrored, "evaluations": self.evaluations, "method": self.method,
                "values": self.values, "parameters": {k: {"start": a, "calibrated": b}
                                                      for k, (a, b) in self.readings.items()},
                "train": self.train,
                "holdout_rmse": {k: {str(h): v for h, v in row.items()} for k, row in self.holdout.items()},
                "holdout_sim_failures": {k: {str(h): {"failed": n, "windows": m} for h, (n, m) in row.items()}
                                         for k, row in self.holdout_failures.items()},
                "holdout_rmse_where_held": {str(h): v for h, v in self.holdout_held.items()}}


# --------------------------------------------------------------------------- inputs

def read_paths(files: Sequence[str]):
    """One Dataset of the paths in `files` (episodes as paths); they must be of one object and one hand."""
    if not files:
        raise InputError("paths", None, "give at least one file of real paths")
    parts = [load_any(f) for f in files]
    objects = {_object_of(p) for p in parts}
    if len(objects) > 1 or None in objects:
        named = ", ".join(f"{f}: {_object_of(p) or '?'}" for f, p in zip(files, parts))
        raise InputError("paths", "object", f"the paths must all be of one known object ({named})")
    hands = {_hand_of(p) for p in parts} - {None}
    if len(hands) > 1:
        raise InputError("paths", "hand", f"the paths are of several hands ({', '.join(sorted(hands))}): "
                                            "calibrate one hand at a time")
    data = parts[0] if len(parts) == 1 else Dataset.concatenate(parts)
    data.metadata["object"] = objects.pop()
    data.metadata["calibrated_hand"] = hands.pop() if hands else None
    return data


def _object_of(dataset) -> str | None:
    obj = dataset.metadata.get("object")
    return split_hand(str(obj))[0] if obj else None


def _hand_of(dataset) -> str | None:
    hand = dataset.metadata.get("hand")
    if isinstance(hand, dict):
        return hand.get("name")
    return None


def to_sim_frame(dataset, frame: str = "auto"):
    """`dataset` in the sim's frame, and whether it was mirrored: "auto" mirrors a recording in which
    action (-1, 1) moves the object towards -x, "mirror" always, "none" never."""
    if frame not in ("auto", "mirror", "none"):
        raise InputError("frame", None, f"expected auto, mirror or none, got {frame!r}")
    mirror = frame == "mirror" or (frame == "auto" and lateral_direction(dataset) < 0)
    if not mirror:
        return dataset, False
    c = hand_centre(dataset)
    hf = HandFrame(True, c, c)
    return Dataset(states=hf.to_base_rows(dataset.states), actions=dataset.actions,
                   next_states=hf.to_base_rows(dataset.next_states), failed=dataset.failed,
                   episode=dataset.episode, metadata=dict(dataset.metadata)), True


def split_paths(dataset, holdout: Sequence[int] | None):
    """(training paths, held-out paths) as EvalPaths; default holdout: the last path."""
    paths = episode_paths(dataset)
    if holdout is None:
        holdout = [len(paths) - 1] if len(paths) > 1 else []
    bad = [i for i in holdout if not 0 <= i < len(paths)]
    if bad:
        raise InputError("holdout_paths", None, f"the paths have {len(paths)} paths; no path {bad[0]}")
    train = [p for i, p in enumerate(paths) if i not in holdout]
    if not train:
        raise InputError("holdout_paths", None, "every path is held out: nothing left to fit on")
    return train, [paths[i] for i in holdout]


def calibrated_object(path) -> str | None:
    """The object a hand file was calibrated on (from its `handplan calibrate` header), or None."""
    p = Path(str(path))
    if not p.is_file():
        return None
    for line in read_text(p, what="hand file").splitlines()[:5]:
        if line.startswith(_PROVENANCE):
            for part in line[len(_PROVENANCE):].split(","):
                key, _, value = part.strip().partition(" ")
                if key == "object":
                    return value.strip() or None
    return None


# --------------------------------------------------------------------------- the fit

def holdout_windows(objective: RolloutObjective, hand, paths, horizons=DEFAULT_HORIZONS,
                    starts_per_path: int = 20, seed: int = 0) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per horizon: the sim-vs-real position RMSE (mm) of every held-out window of the evaluation
    protocol, and whether the sim failed in it (dropped the object where the real hand held it, ...);
    the sim rollouts spread over the objective's pool. A failed rollout counts with the positions it
    reached. The same `seed` picks the same windows for any hand."""
    failed: dict[int, list[np.ndarray]] = {}

    def positions(path, idx, h):
        acts = np.stack([path.actions[i:i + h] for i in idx])
        sim, f = objective.rollouts(hand, path.states[idx, :13], acts, previous_actions(path, idx))
        failed.setdefault(h, []).append(f)
        return sim[:, :, :2]

    if not paths:
        return {}
    errs = rollout_errors(None, paths, horizons, starts_per_path, seed, positions=positions)
    return {h: (errs.rmse[h], np.concatenate(failed[h])) for h in sorted(errs.rmse)}


def holdout_summary(before: dict, after: dict) -> tuple[dict, dict, dict]:
    """From `holdout_windows` of the starting and the calibrated hand: the median RMSE per horizon
    ({"before": {H: mm}, "after": ...}), the failed windows ({"before": {H: [failed, windows]}, ...}),
    and the medians over the windows in which neither hand failed ({H: {"windows", "before", "after"}})."""
    def med(v):
        return float(np.median(v)) if len(v) else float("nan")

    rmse = {k: {h: med(e) for h, (e, _) in w.items()} for k, w in (("before", before), ("after", after))}
    fails = {k: {h: [int(f.sum()), len(f)] for h, (_, f) in w.items()} for k, w in (("before", before),
                                                                                    ("after", after))}
    held = {}
    for h in after:
        ok = ~before[h][1] & ~after[h][1]
        held[h] = {"windows": int(ok.sum()), "before": med(before[h][0][ok]), "after": med(after[h][0][ok])}
    return rmse, fails, held


def calibrate(paths, obj, start="blue", parameters=None, *, holdout=(), budget: int = DEFAULT_BUDGET,
              horizon: "int | Sequence[int]" = DEFAULT_WINDOWS, stride: int = 100,
              load_weight: float = DEFAULT_LOAD_WEIGHT, failure_cost: float = DEFAULT_FAILURE_COST,
              eval_horizons: Sequence[int] = DEFAULT_HORIZONS, starts_per_path: int = 20, workers: int = 2,
              executor: str = "local", name: str | None = None, seed: int = 0,
              method: str = DEFAULT_METHOD, sigma: float = DEFAULT_SIGMA, popsize: int | None = None,
              balance: bool = False, progress: Callable[[int, int], None] | None = None) -> CalibrationResult:
    """Fit `parameters` of the `start` hand so that the sim, set to real states of `paths` (EvalPaths,
    in the sim frame) and replaying their actions for `horizon` steps (one or several window lengths;
    windows of H steps start every max(stride, H) steps), follows the real object and loads.

    `holdout`: EvalPaths scored before and after (not fitted on). `budget`: cost evaluations. The
    rollouts run on `executor` (local or ray[=ADDRESS], `workers` at once). A stop signal
    (`handplan.stopping`) ends the search between generations: the result is the best hand so far,
    scored as usual, with `stopped` set.
    """
    obj = get_object(obj, "paths").name if not hasattr(obj, "convex_parts") else obj
    start_hand = load_hand(start)
    space = ParameterSpace(start_hand, tuple(parse_parameters(parameters)))
    if budget < 1:
        raise InputError("budget", None, f"expected a positive number of evaluations, got {budget}")
    if method != "auto" and method not in METHODS:
        raise InputError("method", None, f"expected auto or one of {', '.join(METHODS)}, got {method!r}")
    method = pick_method(method, space.dim)
    if not 0.0 < sigma <= 0.5:
        raise InputError("sigma", None, f"expected a step in (0, 0.5] of the unit box, got {sigma}")
    if popsize is not None and popsize < 2:
        raise InputError("popsize", None, f"expected at least 2 candidates per generation, got {popsize}")
    horizons = [int(horizon)] if np.isscalar(horizon) else [int(h) for h in horizon]
    if not horizons or min(horizons) < 1 or stride < 1:
        raise InputError("windows", None, "expected positive window lengths and stride")
    windows = make_window_sets(paths, horizons, stride)
    n_windows = sum(len(w) for w in windows)
    if n_windows < MIN_WINDOWS or not len(windows[0]):
        raise InputError("paths", None, f"{n_windows} windows of {', '.join(map(str, horizons))} steps in the "
                                          f"training paths; need at least {MIN_WINDOWS} (more or longer paths, "
                                          "or shorter --windows)")
    x0 = space.start_unit()
    best = {"cost": math.inf, "x": x0}
    history: list[float] = []
    with RolloutObjective(obj, windows, load_weight, workers, executor, failure_cost) as objective:
        def cost_batch(xs):
            stopping.check()  # between generations (or simplex steps)
            xs = [np.asarray(x, float) for x in xs][:max(budget - len(history), 0)]
            costs = objective.costs([space.hand(x) for x in xs]) if xs else []
            for x, c in zip(xs, costs):
                if c < best["cost"]:
                    best.update(cost=c, x=x.copy())
                history.append(best["cost"])
            if progress and xs:
                progress(len(history), budget)
            return costs

        before = objective.errors(start_hand, balance)  # the starting hand's cost is the first evaluation
        first = before["cost"]
        best.update(cost=first, x=x0.copy())
        history.append(first)
        hold_before = holdout_windows(objective, start_hand, holdout, eval_horizons, starts_per_path, seed)
        stopped = False
        if budget > 1:
            try:
                with stopping.polled():
                    if method == "cmaes":
                        cmaes(cost_batch, x0, budget, sigma=sigma, popsize=popsize, seed=seed, first_cost=first)
                    else:
                        nelder_mead(cost_batch, x0, budget, step=sigma, first_cost=first)
            except stopping.StopRequested:
                stopped = True  # the best hand so far is the result
        hand = space.hand(best["x"], name or f"{start_hand.name}-calibrated")
        with stopping.polled():  # scored even after a stop (a second signal drops it)
            after = objective.errors(hand)
            hold_after = holdout_windows(objective, hand, holdout, eval_horizons, starts_per_path, seed)
    hold_rmse, hold_fails, hold_held = holdout_summary(hold_before, hold_after)
    start_read, end_read = space.readings(start_hand), space.readings(hand)
    return CalibrationResult(
        hand=hand, start=start_hand, object=str(obj), values=space.values(best["x"]),
        readings={k: (start_read[k], end_read[k]) for k in start_read},
        train={"before": before, "after": after}, holdout=hold_rmse, holdout_failures=hold_fails,
        holdout_held=hold_held, method=method,
        evaluations=len(history), history=history, stopped=stopped)


# --------------------------------------------------------------------------- the hand file

def hand_yaml(hand: HandParams, header: str = "") -> str:
    """A hand file `load_hand` reads back (every field, the fingers one by one)."""
    def plain(v):
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    data = {f.name: plain(getattr(hand, f.name)) for f in dataclasses.fields(hand) if f.name != "fingers"}
    data["fingers"] = [{k: plain(v) for k, v in dataclasses.asdict(f).items()} for f in hand.fingers]
    return header + yaml.safe_dump(data, sort_keys=False)


def save_calibrated_hand(result: CalibrationResult, path, sources: Sequence[str] = ()) -> None:
    """Write the calibrated hand, with a comment header saying what it was fitted on."""
    hold = result.holdout
    fit = ", ".join(f"H={h} {hold['before'][h]:.2f} -> {hold['after'][h]:.2f} mm"
                    for h in hold.get("after", {}) if h in hold.get("before", {}))
    lines = [f"{_PROVENANCE} object {result.object}, start {result.start.name}, "
             f"evaluations {result.evaluations}, mirrored {'yes' if result.mirrored else 'no'}",
             f"# fitted on: {', '.join(str(s) for s in sources) or 'given paths'}"]
    if fit:
        lines.append(f"# held-out sim-vs-real rollout RMSE (median): {fit}")
    lines.append("# factors found: " + ", ".join(f"{k} {v:.4g}" for k, v in result.values.items()))
    text = hand_yaml(result.hand, "\n".join(lines) + "\n")
    atomic_write(path, lambda f: f.write(text.encode()))
