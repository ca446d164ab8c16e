"""The simulator as a prior for a new object: sim data of its profile, a model of it, adapted to real paths.

`sim_prior_model(obj, real)` collects `transitions` simulated transitions of
the object's profile on the pymunk hand (`handplan.collection.sim`, naive
strategy), trains an nn on them in the features the real data has (x, y,
load1, load2), and adapts that model to the real transitions with
`handplan.dynamics.transfer.transfer` (the sim and the real rows differ in
frame and gains, which the alignment absorbs; fine-tuning then trains the
network further on the real rows). With no real data the sim model itself is
returned. The result records how much sim data it took and how long.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from handplan.collection.sim import CollectionConfig, collect
from handplan.data.dataset import Dataset
from handplan.dynamics.training import train_model
from handplan.dynamics.transfer import transfer
from handplan.errors import InputError
from handplan.objects import get_object

#: sim transitions collected by default (about 11 s on one worker at ~2,800 transitions/s)
SIM_PRIOR_TRANSITIONS = 30_000
#: how the sim model is adapted to the real paths (`transfer` methods)
PRIOR_METHODS = ("align", "align+finetune", "finetune")
DEFAULT_PRIOR_METHOD = "align+finetune"
#: state columns of the sim model: the ones every real file has
PRIOR_FEATURES = ("x", "y", "load1", "load2")
#: sim datasets collected in this process, kept for the next request of the same object (a few MB each)
_SIM_CACHE: dict[str, object] = {}
_SIM_CACHE_SIZE = 4


def sim_data(obj, transitions: int = SIM_PRIOR_TRANSITIONS, *, hand="blue", out: str | Path | None = None,
             seed: int = 0, workers: int = 1, progress=None):
    """Sim transitions of `obj`'s profile: read from `out` when it holds them, else collected (into `out`;
    `progress(done, total)` in transitions while collecting)."""
    name = get_object(obj, "object").name
    if out is not None and Path(out).is_file():
        data = Dataset.load(out)
        if data.metadata.get("object") != name:
            raise InputError(out, "object", f"holds sim data of {data.metadata.get('object')!r}, not {name!r}")
        return data
    config = CollectionConfig(object=str(obj), hand=hand, transitions=int(transitions), seed=seed)
    config.validate()
    if out is not None:
        return collect(config, out, workers=workers, progress=progress)
    key = json.dumps([name, hand, int(transitions), int(seed)], sort_keys=True, default=str)
    if key not in _SIM_CACHE:  # cross-validation folds of one object share its sim data
        with tempfile.TemporaryDirectory(prefix="handplan-sim-prior-") as tmp:
            _SIM_CACHE[key] = collect(config, Path(tmp) / "sim.npz", workers=workers, progress=progress)
        while len(_SIM_CACHE) > _SIM_CACHE_SIZE:
            _SIM_CACHE.pop(next(iter(_SIM_CACHE)))
    return _SIM_CACHE[key]


def sim_prior_model(obj, real=None, *, transitions: int = SIM_PRIOR_TRANSITIONS, method: str = DEFAULT_PRIOR_METHOD,
                    hand="blue", sim_out: str | Path | None = None, seed: int = 0, workers: int = 1,
                    progress=None, sim_progress=None, **nn_options):
    """An nn of the sim of `obj`, adapted to the real Dataset `real` (None: the sim model alone).
    `progress(done, total)`: the training's epochs; `sim_progress`: the sim collection's transitions."""
    if method not in PRIOR_METHODS:
        raise InputError("prior_method", None, f"expected one of {', '.join(PRIOR_METHODS)}, got {method!r}")
    t0 = time.perf_counter()
    sim = sim_data(obj, transitions, hand=hand, out=sim_out, seed=seed, workers=workers, progress=sim_progress)
    t1 = time.perf_counter()
    model = train_model("nn", sim, list(PRIOR_FEATURES), seed=seed, progress=progress, source="sim prior",
                        **nn_options)
    t2 = time.perf_counter()
    prior = {"sim_transitions": len(sim), "sim_seconds": round(t1 - t0, 2), "sim_train_seconds": round(t2 - t1, 2)}
    if real is None:
        model.info["prior"] = dict(prior, method=None)
        return model
    real.metadata["object"] = sim.metadata.get("object")  # the profile the sim was given is the real object's
    model = transfer(model, real, method, seed=seed, progress=progress, source="data")
    model.info["prior"] = dict(prior, method=method, adapt_seconds=round(time.perf_counter() - t2, 2))
    return model
