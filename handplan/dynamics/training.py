"""Training recipes: which regressor, which features, from which data.

`train_model("nn", dataset)` is what `handplan train` and the evaluation
harness call. Defaults: features x, y, load1, load2 (plus the angle for
non-circular objects on simulated data; see `default_features`), the
episode's first state as context only on simulated data with enough
episodes (never by default on real data: `REAL_CONTEXT`); on real data
(anything `handplan collect` did not simulate, `is_simulated`: RUM files and
what `collect --real` recorded) also the trajectories
smoothed along each episode (`smooth_trajectories`), the data's mirror image
added (`mirror_augment`) and an ensemble of three 2 x 64 networks
(`REAL_NN_HIDDEN`, `REAL_NN_ENSEMBLE`). Each
choice is recorded in the model file (`info`, the regressor's config), and
prediction does not depend on any of them, so `load_model` needs no flags.

Why smoothing: the real object positions come from a camera tracking
markers; the recorded path holds a position for several steps and then
jumps (about 40 % of the real one-step x deltas of cyl35 are exactly 0), so a
model fit to raw deltas learns the tracker's jitter. The evaluation compares
rollouts with the real path smoothed over about 2 s; training on paths
smoothed the same way (a moving median, then a moving mean, of
`REAL_SMOOTH_WINDOW` steps) is the largest single gain. Only training data
is smoothed; the model file records the window, and prediction is unchanged.

Measured (real leave-one-path-out, median RMSE at H = 100 / 200 averaged over
the eight blue-hand objects; the reference GP's: 2.41 / 4.29 mm):
raw paths with the angle, 2 x 200: 3.42 / 5.18; smoothed: 1.80 / 3.30;
smoothed, no angle: 1.64 / 3.14; plus the mirror image: 1.37 / 2.57; plus
2 x 64: 1.29 / 2.38 (single nets, one seed). The defaults as they are, in
benchmarks/bench_models.py --real-loo: an ensemble of three 2 x 64 nets
1.38 / 2.49, single nets 1.45 / 2.57 and 1.40 / 2.62 for seeds 0 and 1
(`--baseline`, the recipe before: 3.42 / 5.18). Episode-start
context (1.11 / 2.11 -> 1.39 / 2.89 on the cylinders) and input noise made it
worse; smoothing the loads too, wider windows (31, 41), weight decay, other
net sizes and epochs, and a 10-step rollout loss did not help beyond the
seed-to-seed spread. A k-NN on the same data is about as good (1.40 / 2.64).
Those figures are at single horizons; on the reference's buckets (horizons
drawn across 100-199 / 200-399) the defaults' leave-one-path-out ratio to
the reference GP averages 1.02 over the eight objects, and trained on the
other seven objects without ever seeing the tested one, 0.69 (README,
"Real-data accuracy").
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from handplan.data.dataset import Dataset
from handplan.data.paths import episode_fingerprints, smooth_series
from handplan.data.rum import split_hand
from handplan.data.transitions import Episode, new_episode_mask
from handplan.data.transitions import default_features as transition_default_features
from handplan.dynamics.learned import LearnedModel
from handplan.dynamics.multistep import multistep_finetune
from handplan.dynamics.regressor import get_regressor_class
from handplan.errors import InputError
from handplan.layout import COLUMN_INDEX, T42_LAYOUT
from handplan.objects import OBJECT_NAMES, PROFILE_DESCRIPTOR, get_object

#: model kinds of `handplan train` and the regressor each one builds
KINDS = {"nn": "nn", "gp": "gp", "local-gp": "local_gp", "knn": "knn"}


def default_features(object_name: str | None, real: bool = False, fingers: int = 2) -> list[str]:
    """x, y, load1, load2 (a hand of d fingers: load1 .. loadd), plus angle when the object's
    orientation is observable and the data is simulated.

    On real data the angle is left out: every recorded grasp holds the object
    at its own orientation (the tri50 paths span disjoint angle ranges), so
    the absolute angle names the grasp rather than describing the motion, and
    a model extrapolates on a new grasp. Leaving it out took the real
    leave-one-path-out H = 100 median of sqr30 / poly6 / str40 from 2.40 /
    2.87 / 1.98 to 1.79 / 2.34 / 1.35 mm (tri50 2.23 -> 2.71; all smoothed).
    """
    circular = True
    if object_name and not real:
        name = split_hand(str(object_name))[0]
        if name in OBJECT_NAMES:
            circular = get_object(name).circular
    return transition_default_features(circular, fingers)


#: sim-collection strategies (`handplan collect`): data recorded by them is simulated
_SIM_STRATEGIES = ("naive", "shoot", "validation")  # "validation": `collect --validation-paths`
#: moving median-then-mean window (steps) for real training targets: the evaluation's 2 s
REAL_SMOOTH_WINDOW = 21
#: columns smoothed along each episode (the tracked pose; loads are servo readings)
SMOOTHED_COLUMNS = ("x", "y", "angle")


def is_simulated(dataset) -> bool:
    """True for data `handplan collect` simulated: its metadata names a sim strategy and no hand it was
    recorded on (`collect --real`, on the real hand or its emulator, records `collected_on`)."""
    meta = dataset.metadata
    return meta.get("strategy") in _SIM_STRATEGIES and not meta.get("collected_on")


def smooth_trajectories(dataset, window: int = REAL_SMOOTH_WINDOW, columns: Sequence[str] = SMOOTHED_COLUMNS):
    """A copy of `dataset` with `columns` of states and next states smoothed along each episode.

    The transition on which the object dropped keeps its raw next state (a
    moving mean would spread the drop over the steps before it) and is left
    out of the smoothing of the others.
    """
    if window <= 1:
        return dataset
    states, nexts = dataset.states.copy(), dataset.next_states.copy()
    starts = np.flatnonzero(new_episode_mask(dataset.episode))
    for a, b in zip(starts, np.r_[starts[1:], len(dataset)]):
        rows = np.arange(a, b)[~dataset.failed[a:b]]
        for c in columns:
            j = COLUMN_INDEX[c]
            states[a:b, j] = smooth_series(states[a:b, j], window, angle=c == "angle", bridge=False)
            nexts[rows, j] = smooth_series(nexts[rows, j], window, angle=c == "angle", bridge=False)
    return Dataset(states=states, actions=dataset.actions, next_states=nexts, failed=dataset.failed,
                   episode=dataset.episode, metadata=dict(dataset.metadata))


def build_regressor(kind: str, **options):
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


#: episode-start context on real data: off. Leave-one-object-out over the eight blue-hand files (an NN
#: trained on the other seven objects, 42 episodes, so the episode count alone would turn it on), ratio
#: to the reference GP over 100-199 / 200-399 averaged over the objects: 0.97 with the context, 0.69
#: without (at or below the reference in 10 -> 14 of 16 cells); benchmarks/bench_models.py --looo
REAL_CONTEXT = False

#: NN hidden layers on real data: a few thousand noisy transitions per object fit a smaller net better
#: than the reference's 2 x 200 (real leave-one-path-out, H = 100 / 200 mean over the eight blue-hand
#: objects: 1.37 / 2.57 mm with 2 x 200, 1.29 / 2.38 mm with 2 x 64, fitted 3 times faster)
REAL_NN_HIDDEN = (64, 64)
#: NN ensemble members on real data: one small net's leave-one-path-out figures move by 10-20 % with
#: its seed (12 or 14 of the 16 object x horizon cells at or below the reference for seeds 0 and 1);
#: the mean of 3 is steadier (14 of 16) and gives `predict_dist` an uncertainty
REAL_NN_ENSEMBLE = 3

#: rollout steps an nn on real data is fine-tuned on (0: one-step training only). Off: fine-tuning on
#: 30-step rollouts cut the held-out windows' rollout loss by 40 %, but leave-one-object-out over the
#: eight blue-hand files (ratio to the reference GP, 100-199 / 200-399, mean over the objects) moved only
#: from 0.69 to 0.66 (training seed 0; windows every 5 steps, 30 epochs, 4.5x the fit time) and 0.68 to
#: 0.68 (seed 1; every 10 steps, 20 epochs, the `multistep` defaults, 1.7x the fit time);
#: benchmarks/bench_models.py --looo --configs default,ms30 --seed S
REAL_MULTISTEP = 0
#: the longest rollout `--multistep` trains on: the reference's longest bucket ends at 399 steps
MAX_MULTISTEP = 400

#: the mirror image is added by default only to real data of fewer episodes than this: it fills the side
#: of the hand a few paths never visited (one object's five other paths, leave-one-path-out: cyl35
#: H = 100 / 200 1.52 / 3.01 -> 1.39 / 2.31 mm), while the many paths of pooled objects cover both sides
#: and the mirror only blurs the hand's asymmetry. Pooled over the other seven blue-hand objects (42-47
#: paths), without it: leave-one-object-out mean ratio to the reference GP 0.65 / 0.65 against 0.69 /
#: 0.68 with it (training seeds 0 / 1), leave-one-path-out with the others pooled 0.61 against 0.66, in
#: half the fit time (benchmarks/bench_models.py --looo and --lopo-pooled, configs default, no-mirror)
MIRROR_MAX_EPISODES = 20

#: the finger markers' (x, y) columns in the order of their mirror images (finger 1 <-> finger 2)
_MARKER_MIRROR = (("f1x", "f1y", "f2x", "f2y"), ("f3x", "f3y", "f4x", "f4y"))


def mirror_centre(dataset) -> float:
    """The hand's centre line (x, mm): the median, over episodes, of the midpoint of
    the two proximal finger markers in the episode's first state."""
    first = dataset.states[new_episode_mask(dataset.episode)]
    mid = 1000.0 * 0.5 * (first[:, COLUMN_INDEX["f1x"]] + first[:, COLUMN_INDEX["f2x"]])
    mid = mid[np.isfinite(mid)]
    if not len(mid):
        raise InputError("dataset", "f1x, f2x", "no finite finger markers to find the hand's centre line for mirroring")
    return float(np.median(mid))


def _mirror_rows(rows: np.ndarray, centre_mm: float) -> np.ndarray:
    C = COLUMN_INDEX
    out = rows.copy()
    out[:, C["x"]] = 2.0 * centre_mm - rows[:, C["x"]]
    out[:, C["angle"]] = np.nan  # its mirror image depends on the object's symmetry: not modelled
    for a_x, a_y, b_x, b_y in _MARKER_MIRROR:  # markers are in m
        out[:, C[a_x]], out[:, C[b_x]] = 2e-3 * centre_mm - rows[:, C[b_x]], 2e-3 * centre_mm - rows[:, C[a_x]]
        out[:, C[a_y]], out[:, C[b_y]] = rows[:, C[b_y]], rows[:, C[a_y]]
    out[:, C["load1"]], out[:, C["load2"]] = -rows[:, C["load2"]], -rows[:, C["load1"]]
    return out


def mirror_augment(dataset, centre_mm: float | None = None):
    """`dataset` plus its mirror image about the hand's centre line, as new episodes.

    The hand is left-right symmetric: swapping the actuators' actions
    (g1, g2) -> (g2, g1) mirrors the motion, x -> 2c - x, the fingers swap
    and load1 <-> -load2 (checked on the real data: action (-1, 1) moves the
    object +x with loads about (20, -109), action (1, -1) moves it -x with
    about (91, -27)). The angle has no mirror image here (NaN), so a model of
    the angle cannot use it. On the real paths this matters where one path
    alone visits one side of the hand: leave-one-path-out on the cylinders
    then extrapolates, and the mirror of the other side fills the gap
    (cyl35 H = 100 / 200: 1.52 / 3.01 -> 1.39 / 2.31 mm).
    """
    c = mirror_centre(dataset) if centre_mm is None else float(centre_mm)
    mirrored = Dataset(states=_mirror_rows(dataset.states, c), actions=dataset.actions[:, ::-1].copy(),
                       next_states=_mirror_rows(dataset.next_states, c), failed=dataset.failed,
                       episode=dataset.episode, metadata=dict(dataset.metadata))
    both = Dataset.concatenate([dataset, mirrored])
    both.metadata = dict(dataset.metadata)
    return both


#: object-descriptor entries `train_model(object_features=True)` gives a model (see `row_objects`): the size
#: alone. With seven training objects a richer description names the object rather than describing it:
#: real leave-one-object-out, nn, H = 150 / 300 ratio to the reference GP with width, height, sqrt_area,
#: gyration_radius, min_radius, max_radius: cyl30 2.79 / 3.38, cyl45 4.04 / 4.00; with sqrt_area alone
#: 1.42 / 1.53 and 3.28 / 3.39; no object input 1.35 / 1.35 and 3.44 / 3.55 (benchmarks/bench_priors.py)
DEFAULT_OBJECT_FEATURES = ("sqrt_area",)


def row_objects(dataset, source: str = "data") -> np.ndarray:
    """Each row's object name (N,), from the dataset's object or, for concatenated files, from
    `metadata["parts"]` (each part's object and size, in row order)."""
    parts = dataset.metadata.get("parts")
    if parts and sum(int(p.get("transitions", 0)) for p in parts) == len(dataset):
        names = [str(p.get("object")) if p.get("object") else "" for p in parts]
        rows = np.repeat(np.asarray(names, dtype=object), [int(p["transitions"]) for p in parts])
    else:
        rows = np.full(len(dataset), dataset.metadata.get("object") or "", dtype=object)
    if not len(rows) or any(not r for r in rows):
        raise InputError(source, "object", "object features need the object of every training file; "
                                           "one names none")
    return rows


def _object_feature_names(object_features) -> tuple[str, ...]:
    if object_features is True:
        return DEFAULT_OBJECT_FEATURES
    names = tuple(object_features or ())
    bad = [n for n in names if n not in PROFILE_DESCRIPTOR]
    if bad:
        raise InputError("object_features", None, f"unknown descriptor entry {bad[0]!r}; expected names from "
                                                    f"{', '.join(PROFILE_DESCRIPTOR)}")
    return names


def train_model(kind: str, dataset, features: Sequence[str] | None = None, context: bool | None = None, *,
                smooth: int | None = None, mirror: bool | None = None, seed: int = 0, progress=None,
                source: str = "dataset", object_features: bool | Sequence[str] | None = None,
                multistep: int | None = None, should_stop=None, **options):
    """Fit a `LearnedModel` of `kind` on a Dataset.

    context: append the episode's first state to the input; None means none on
    real data (`REAL_CONTEXT`) and, on simulated data, by the number of
    training episodes (`CONTEXT_MIN_EPISODES`).
    smooth: moving-median/mean window (steps) for the training trajectories
    (`smooth_trajectories`); None means `REAL_SMOOTH_WINDOW` on real data and
    none on simulated data (`is_simulated`), 0 or 1 none.
    mirror: add the data's mirror image (`mirror_augment`); None means on
    real data of fewer than `MIRROR_MAX_EPISODES` episodes when the features
    leave out the angle.
    object_features: True (`DEFAULT_OBJECT_FEATURES`) or descriptor names: the
    input also describes each row's object (`row_objects`), so one model
    learns several objects and predicts for a new profile (`with_object`).
    multistep: an nn is then fine-tuned on rollouts of this many steps
    (`handplan.dynamics.multistep`); None means `REAL_MULTISTEP` on real data
    and none on simulated data, 0 none.
    should_stop: an nn ends its training after the epoch at which this is true (a stop signal), with
    info "stopped" set and no fine-tuning.
    """
    real = not is_simulated(dataset)
    object_names = _object_feature_names(object_features)
    objects = row_objects(dataset, source) if object_names else None
    if context is None:
        context = REAL_CONTEXT if real else dataset.n_episodes >= CONTEXT_MIN_EPISODES
    if smooth is None:
        smooth = REAL_SMOOTH_WINDOW if real else 0
    if smooth < 0:
        raise InputError("smooth", None, f"expected a window of 0 (none) or more steps, got {smooth}")
    fingers = dataset.layout.fingers
    feats = list(features) if features else default_features(dataset.metadata.get("object"), real, fingers)
    unknown = [f for f in feats if f not in dataset.layout.columns]
    if unknown:
        raise InputError("features", None, f"unknown column {unknown[0]!r} for a hand of {fingers} fingers; "
                                           f"expected names from {', '.join(dataset.layout.columns)}")
    if kind == "nn" and real:
        if options.get("hidden") is None:
            options["hidden"] = REAL_NN_HIDDEN
        if options.get("ensemble") is None:
            options["ensemble"] = REAL_NN_ENSEMBLE
    if multistep is None:
        multistep = REAL_MULTISTEP if real and kind == "nn" else 0
    if not 0 <= int(multistep) <= MAX_MULTISTEP:
        raise InputError("multistep", None, f"expected 0 (none) to {MAX_MULTISTEP} rollout steps, got {multistep}")
    if multistep and kind != "nn":
        raise InputError("multistep", None, f"multi-step fine-tuning is for nn models, not {kind}")
    reg = build_regressor(kind, **options)
    if mirror is None:
        mirror = real and "angle" not in feats and dataset.n_episodes < MIRROR_MAX_EPISODES and fingers == 2
    if mirror and fingers != 2:
        raise InputError("mirror", None, f"a hand of {fingers} fingers has no mirror image here (the T42's swaps "
                                         "its two fingers)")
    if mirror and "angle" in feats:
        raise InputError("mirror", None, "mirroring cannot be used with the angle feature (its mirror image "
                                         "depends on the object's symmetry)")
    data = smooth_trajectories(dataset, smooth) if smooth > 1 else dataset
    centre = None
    if mirror:
        centre = mirror_centre(data)
        data = mirror_augment(data, centre)
        if objects is not None:  # the mirror image follows the rows; the descriptor is mirror-invariant
            objects = np.concatenate([objects, objects])
    model = LearnedModel.fit(reg, data, feats, feats if context else (), seed=seed, progress=progress,
                             source=source, object_features=object_names, row_objects=objects,
                             should_stop=should_stop if kind == "nn" else None)
    model.info["kind"] = kind
    history = getattr(reg, "history", None) or {}
    if "epochs_run" in history:
        model.info["epochs_run"] = int(history["epochs_run"])
        model.info["stopped_early"] = bool(history.get("stopped_early"))
        if history.get("stopped"):
            model.info["stopped"] = True  # by a stop signal, after epochs_run of its epochs
    if multistep and not model.info.get("stopped"):
        fitted = model.info.get("epochs_run", 0)
        step_progress = None if progress is None else (lambda e, total: progress(fitted + e, fitted + total))
        multistep_finetune(model, data, int(multistep), seed=seed, row_objects=objects, progress=step_progress)
    model.info["smooth_window"] = int(smooth) if smooth > 1 else 0
    model.info["mirror_centre_mm"] = centre
    return model


def applied_choices(model) -> dict:
    """The training choices a `train_model` model was fitted with, defaults resolved (JSON-able):
    features, episode-start context, smoothing window, mirror image, and the regressor's sizes
    (only the kind for a model not learned from data, as the sim)."""
    if not isinstance(model, LearnedModel):
        return {"kind": getattr(model, "kind", type(model).__name__)}
    config = model.regressor.config()
    out = {"kind": model.info.get("kind"), "features": list(model.features), "context": bool(len(model.context)),
           "smooth_window": model.info.get("smooth_window", 0),
           "mirror": model.info.get("mirror_centre_mm") is not None, "transitions": model.info.get("transitions")}
    out.update({k: config[k] for k in ("hidden", "ensemble", "epochs", "k") if k in config})
    tuned = model.info.get("multistep") or {}
    out["multistep"] = 0 if "skipped" in tuned else int(tuned.get("horizon", 0))
    if model.object_features:
        out["object_features"] = list(model.object_features)
    if "prior" in model.info:
        out["prior"] = {"sim": model.info["prior"], "adapted": model.info.get("method")}
    return out


def record_training_data(model, files: Sequence[str], dataset, base=None) -> None:
    """Store in `model.info` the files it was trained on and its episodes' fingerprints (with those of
    the `base` model it was adapted from), so that scoring it on its own training paths can be told."""
    own = episode_fingerprints(dataset)
    inherited = (base.info.get("trained_on_episodes") if base is not None else None) or []
    model.info["data"] = list(files)
    model.info["trained_on_episodes"] = None if own is None else sorted(set(own) | set(inherited))


def dataset_from_paths(paths, metadata: dict | None = None):
    """A Dataset from evaluation paths (states (M, 13), actions (N, 2); a hand of d fingers: its
    layout's columns, d actions): transitions k -> k + 1. The paths must be of one hand."""
    layouts = {p.layout for p in paths}
    if len(layouts) > 1:
        raise InputError("paths", None, "paths of hands of " + " and ".join(
            str(n) for n in sorted(lay.fingers for lay in layouts)) + " fingers: expected one hand's paths")
    layout = layouts.pop() if layouts else T42_LAYOUT
    width = layout.state_dim
    episodes = []
    for i, p in enumerate(paths):
        m = len(p.states)
        if m < 2:
            continue
        episodes.append(Episode(p.states[:-1, :width], np.asarray(p.actions[:m - 1], float), p.states[1:, :width],
                                None, episode_number=i, failed=False, layout=layout))
    if not episodes:
        raise InputError("paths", None, "no path with at least two states to train on")
    metadata = dict(metadata or {})
    if layout != T42_LAYOUT:
        metadata["layout"] = layout.to_dict()
    return Dataset.from_episodes(episodes, metadata)
