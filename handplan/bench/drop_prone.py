"""The drop-prone benchmark: does planning and control that know where the model is unsure, and the
failure gate, keep the object in the hand where a plan on the model's mean is risky?

The scenarios are `scenarios/drop_prone/` (`handplan.scenario.drop_prone_scenarios`): ends of the
grasp's reach, the hand opened high, a narrow gap, a tight deep pocket, orientation goals of an
elongated object, concave objects, regions the sim data rarely visits. For each object:

- a learned NN ensemble (`ensemble` members of `hidden` units) trained on a fixed, modest sim
  dataset (`transitions` shoot transitions, `seed`), its variance scale fitted so that the 90 %
  position regions hold over `calibration_bucket` steps (the horizon the tracker's feedback leaves
  the planner's belief, `feedback`) on `calibration_paths` sim validation paths, each run on a
  hand perturbed by `calibration_noise` (the runs' hands are perturbed too);
- a failure classifier (the gate) trained on sim data: a long-hold collection (`gate_transitions`,
  actions held 40-200 steps, where drops are common) pooled with the shoot data (when it has any
  drop), the best of `gate_classifiers` by balanced accuracy on a held-out split.

Both are cached under a folder (the file names carry every setting), so a rerun only plans and runs.

Rows (`ROWS`), each a plan kind and a `handplan compare` controller name: the mean plan (today's
planner on the ensemble's mean) tracked by the carrot, with and without the gate; the robust plan
(`planner.robust`: chance constraints on the belief; with `plan_gate` the planner also refuses what
the gate refuses and reports its P(drop) along the path) tracked by the carrot, and by MPPI rolling
each sample through one ensemble member (`members: sample`) with the gate. A robust plan that is not
exact did not meet its bounds within the budget and is not run (its runs fail as "not run"): a plan
that only gets near the goal is tracked on to it straight, through whatever lies between. Every run
is one of `handplan.bench.compare`'s (`run_compare` with the plans given): the sim hand's parameters
perturbed by `hand_noise`, the grasp jittered, the same hands for every row.
Figures per row over every scenario: success (goal reached, no drop, no obstacle touched), drops,
runs that touched an obstacle, hand stops, runs not made, planning time.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handplan import stopping
from handplan.bench.compare import run_compare
from handplan.bench.evaluate import rollout_errors
from handplan.collection.sim import CollectionConfig, collect, replay_paths, validation_action_sequences
from handplan.control.metrics import distance_to_polyline
from handplan.control.session import perturbed_hand
from handplan.data.dataset import Dataset
from handplan.data.paths import EvalPath
from handplan.dynamics.loading import load_model
from handplan.dynamics.training import train_model
from handplan.errors import InputError
from handplan.failure.compare import compare_classifiers, prepare_splits, select
from handplan.failure.gate import FailureGate
from handplan.failure.labels import load_labelled
from handplan.planners import plan
from handplan.scenario import GateSpec, RobustSpec
from handplan.sim.hand_params import load_hand

__all__ = ["Row", "ROWS", "ABLATION_ROWS", "DropProneConfig", "DEFAULT_ROBUST", "DEFAULT_CACHE", "benchmark_scenario", "ensemble_for", "gate_for",
           "make_plans", "plan_task", "run_cell", "summarize", "format_table", "format_cells", "tracking_deviation",
           "plan_spread", "fit_feedback"]


@dataclass(frozen=True)
class Row:
    """One configuration of the benchmark: how the plans are made and which controller tracks them."""

    label: str
    plan: str  # "mean" | "robust"
    controller: str  # a `handplan compare` controller name (with +gate)
    options: dict = field(default_factory=dict)  # the controller's options


ROWS = (
    Row("mean plan + carrot", "mean", "carrot"),
    Row("mean plan + carrot + gate", "mean", "carrot+gate"),
    Row("robust plan + carrot", "robust", "carrot"),
    Row("robust plan + MPPI members=sample + gate", "robust", "mppi+gate", {"members": "sample"}),
)
#: the carrot rows without the trackers' default clearance (`control.base.CLEARANCE`): what it adds
ABLATION_ROWS = (
    Row("mean plan + carrot, clearance 0", "mean", "carrot", {"clearance": 0.0}),
    Row("robust plan + carrot, clearance 0", "robust", "carrot", {"clearance": 0.0}),
)

#: the robust planner's bounds: at most 5 % P(touch) per state, 90 % P(goal), the belief restarting
#: from its mean every 9 steps (the tracker sees the object: `fit_feedback` over the carrot's
#: closed-loop deviations from mean plans of 17 scenarios on perturbed hands,
#: `benchmarks/bench_feedback.py`; 8-15 with each object's scenarios left out; 20 before, which was
#: 2-4 times too wide). No bound on P(drop): the gate's P(fail)
#: is a classifier's trained on balanced data (as many failing rows as others), not a per-step
#: probability, and multiplied along a plan it sank P(no drop) to 0.70 within the first 71 steps from
#: the grasp (cyl35_open_high; no plan found in 30 s with `drop: 0.3`)
DEFAULT_ROBUST = RobustSpec(collision=0.05, goal=0.9, drop=None, feedback=9)


#: where the benchmark's models, gates and data are cached (every drop-prone benchmark's `--cache` default)
DEFAULT_CACHE = Path("/tmp/handplan_bench/drop_prone")


@dataclass(frozen=True)
class DropProneConfig:
    """What the models and the gate are trained on (every field is in the cached files' names)."""

    transitions: int = 20_000  # shoot transitions per object, for the ensemble
    seed: int = 0
    epochs: int = 60
    hidden: tuple[int, ...] = (200, 200)
    ensemble: int = 3
    calibration_paths: int = 30  # sim validation paths the variance scale is fitted on
    calibration_bucket: tuple[int, int] = (10, 30)  # rollout horizons (steps) it is fitted over
    #: the validation paths are run on hands perturbed this much (as the runs' hands are): the belief
    #: must cover the hand a plan meets, not only the hand the data came from
    calibration_noise: float = 0.1
    gate_transitions: int = 40_000  # long-hold transitions per object, for the gate
    gate_classifiers: tuple[str, ...] = ("random-forest", "knn", "adaboost")
    workers: int = 2  # collection processes

    def tag(self) -> str:
        """What the trained nets depend on."""
        return f"s{self.seed}_nn{self.ensemble}x{'-'.join(map(str, self.hidden))}_e{self.epochs}"

    def calibration_tag(self) -> str:
        """What the variance scale depends on besides the nets."""
        return (f"cal{self.calibration_paths}-{self.calibration_bucket[0]}-{self.calibration_bucket[1]}"
                f"_n{self.calibration_noise:g}")


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def shoot_data(obj: str, cache: Path, config: DropProneConfig) -> Path:
    path = cache / f"{obj}_shoot_{config.transitions}_s{config.seed}.npz"
    if not path.exists():
        t0 = time.perf_counter()
        collect(CollectionConfig(object=obj, transitions=config.transitions, seed=config.seed, strategy="shoot"),
                path, workers=config.workers)
        _log(f"  collected {path.name} in {time.perf_counter() - t0:.0f} s")
    return path


def ensemble_for(obj: str, cache: Path, config: DropProneConfig) -> Path:
    """The object's NN ensemble, trained on its shoot data, its variance scale fitted on sim validation
    paths run on perturbed hands (both cached: the nets, then the calibrated copy)."""
    cache.mkdir(parents=True, exist_ok=True)
    trained = cache / f"{obj}_ensemble_{config.transitions}_{config.tag()}.npz"
    path = cache / f"{obj}_ensemble_{config.transitions}_{config.tag()}_{config.calibration_tag()}.npz"
    if path.exists():
        return path
    if not trained.exists():
        data = Dataset.load(shoot_data(obj, cache, config))
        t0 = time.perf_counter()
        model = train_model("nn", data, seed=config.seed, epochs=config.epochs, hidden=tuple(config.hidden),
                            ensemble=config.ensemble)
        model.save(trained)
        _log(f"  trained {trained.name} in {time.perf_counter() - t0:.0f} s")
    model = load_model(trained)
    model.info["variance_scale"] = 1.0
    scale = calibration_errors(model, obj, config).fit_variance_scale()
    if not (math.isfinite(scale) and scale > 0):
        raise InputError(str(path), "variance_scale", f"the fitted variance scale is {scale!r}; expected a positive "
                                                      "number (too few calibration windows?)")
    model.info["variance_scale"] = float(scale)
    model.save(path)
    _log(f"  calibrated {path.name}: variance scale {scale:.3g}")
    return path


def calibration_errors(model, obj: str, config: DropProneConfig):
    """`model`'s rollouts (with their predicted regions) over the calibration bucket on
    `calibration_paths` sim validation paths, each replayed on its own hand perturbed by
    `calibration_noise` (seeded: the same hands for every model of the object)."""
    rng = np.random.default_rng([123, config.seed])
    base = load_hand("blue")
    paths = []
    for i, actions in enumerate(validation_action_sequences(config.calibration_paths, seed=123 + config.seed)):
        hand = perturbed_hand(base, config.calibration_noise, rng) if config.calibration_noise > 0 else base
        for e in replay_paths(obj, hand, [actions], seed=1000 * (123 + config.seed) + i):
            paths.append(EvalPath(np.vstack([e.states, e.next_states[-1:]]), e.actions, f"val{i}"))
    return rollout_errors(model, paths, horizons=(config.calibration_bucket[1],), starts_per_path=50,
                          seed=config.seed, buckets=[tuple(config.calibration_bucket)], uncertainty=True)


def gate_for(obj: str, cache: Path, config: DropProneConfig) -> Path:
    """The object's failure classifier, trained on long-hold sim data pooled with the shoot data (cached)."""
    cache.mkdir(parents=True, exist_ok=True)
    names = "-".join(config.gate_classifiers)
    path = cache / f"{obj}_gate_{config.gate_transitions}_{config.transitions}_s{config.seed}_{names}.npz"
    if path.exists() and FailureGate.load(path).per_step:  # one cached before it knew its per-step P(drop): retrain
        return path
    holds = cache / f"{obj}_hold40-200_{config.gate_transitions}_s{config.seed}.npz"
    if not holds.exists():
        collect(CollectionConfig(object=obj, transitions=config.gate_transitions, seed=config.seed + 1,
                                 hold_steps=(40, 200)), holds, workers=config.workers)
    t0 = time.perf_counter()
    files = [load_labelled(holds)]
    shoot = shoot_data(obj, cache, config)
    if Dataset.load(shoot).failed.any():  # a short shoot collection may hold no drop at all
        files.append(load_labelled(shoot))
    split = prepare_splits(files, seed=config.seed)[0]
    best = select(compare_classifiers(split, list(config.gate_classifiers), seed=config.seed, timing=False))
    best.save(path)
    _log(f"  trained {path.name}: {best.name}, balanced accuracy {100 * best.metrics['balanced_accuracy']:.1f} % "
         f"on {len(split.test)} held-out rows ({split.test.n_fail} failing), {time.perf_counter() - t0:.0f} s")
    return path


def benchmark_scenario(sc, model: Path, gate: Path):
    """The scenario with the benchmark's model (plans, controllers) and gate."""
    return dataclasses.replace(sc, model=str(model), gate=GateSpec(file=Path(gate)))


def make_plans(sc, kind: str, paths: int, robust: RobustSpec = DEFAULT_ROBUST, plan_time: float | None = None,
               seed: int | None = None, plan_gate: bool = False, executor=None) -> list:
    """`paths` plans of the scenario with its model (seeds seed, seed + 1, ...; default the scenario's):
    `kind` "mean" plans on the model's mean (today's planner), "robust" in belief space under `robust`.
    `plan_gate`: the planner also refuses the actions the scenario's gate refuses (and a robust plan
    accumulates its P(drop)). With an `executor` the plans are made in its workers."""
    if kind not in ("mean", "robust"):
        raise InputError("plan", None, f"expected mean or robust, got {kind!r}")
    first = sc.planner.seed if seed is None else seed
    setup = _PlanSetup(sc, kind, robust, plan_time, plan_gate)
    tasks = [first + k for k in range(paths)]
    if executor is None:
        return [plan_task(setup, t) for t in tasks]
    return list(executor.map(plan_task, tasks, shared=setup))


@dataclass(frozen=True)
class _PlanSetup:
    scenario: object
    kind: str
    robust: RobustSpec
    plan_time: float | None
    plan_gate: bool


def plan_task(setup: _PlanSetup, seed: int):
    """One plan of `make_plans` (an executor task)."""
    sc = setup.scenario
    if setup.kind == "robust":
        sc = dataclasses.replace(sc, planner=dataclasses.replace(sc.planner, robust=setup.robust))
    return plan(sc, seed=seed, time=setup.plan_time, gate="scenario" if setup.plan_gate else None,
                handle_interrupt=False)


#: the stop of a run not made: its robust plan did not meet the bounds
NOT_RUN = "not_run"


def run_cell(sc, row: Row, plans: list, trials: int, hand_noise: float = 0.1, seed: int = 0, executor=None) -> dict:
    """One cell: the row's controller on each of `plans` (made for `sc`, see `make_plans`), `trials` runs of
    each on perturbed hands (`run_compare`; plan k's hands drawn from seed 1000 * `seed` + k, the same
    in every row). A robust plan that is not exact did not meet its bounds, so it is not run: its
    trials count as failures, "not run" (neither drops nor contacts). Returns the cell's figures (and
    each run's stop and reason)."""
    kind = row.controller.split("+")[0]
    if row.options:
        sc = dataclasses.replace(sc, controller=dataclasses.replace(sc.controller, type=kind,
                                                                    options=dict(row.options)))
    runs = []
    for k, p in enumerate(plans):
        if row.plan == "robust" and not p.exact:
            runs += [{"success": False, "reached": False, "dropped": False, "stop": NOT_RUN,
                      "reason": f"the robust plan is {p.status}: it did not meet its bounds"}] * trials
            continue
        res = run_compare([sc], [row.controller], trials=trials, paths=1, model=sc.model,
                          gate_file=None if sc.gate is None else str(sc.gate.file), hand_noise=hand_noise,
                          seed=1000 * seed + k, executor=executor, plans={sc.name: [p]})
        if res.stopped:  # a cell cut short is no cell: the caller keeps the ones that finished
            stopping.check()
        runs += res.runs
    return {"scenario": sc.name, "row": row.label, "runs": len(runs),
            "success": int(sum(bool(r["success"]) for r in runs)),
            "reached": int(sum(bool(r["reached"]) for r in runs)),
            "drops": int(sum(bool(r["dropped"]) for r in runs)),
            "contacts": int(sum(int(r.get("collision_steps", 0)) > 0 for r in runs)),
            "hand_stops": int(sum(r["stop"] == "hand_stopped" for r in runs)),
            "not_run": int(sum(r["stop"] == NOT_RUN for r in runs)),
            "plans_exact": int(sum(bool(p.exact) for p in plans)), "plans": len(plans),
            "plan_time_s": float(np.mean([p.solve_time for p in plans])),
            "stops": [str(r["stop"]) for r in runs],
            "reasons": [r.get("reason") for r in runs]}


def summarize(cells: list[dict], rows=ROWS) -> list[dict]:
    """Per row, over every scenario: runs, success %, drops, runs touching an obstacle, planning time."""
    out = []
    for row in rows:
        cs = [c for c in cells if c["row"] == row.label]
        runs = sum(c["runs"] for c in cs)
        if not runs:
            continue
        out.append({"row": row.label, "scenarios": len(cs), "runs": runs,
                    "success_pct": 100.0 * sum(c["success"] for c in cs) / runs,
                    "drops": sum(c["drops"] for c in cs), "contacts": sum(c["contacts"] for c in cs),
                    "hand_stops": sum(c["hand_stops"] for c in cs),
                    "not_run": sum(c.get("not_run", 0) for c in cs),
                    "plans_exact": f"{sum(c['plans_exact'] for c in cs)}/{sum(c['plans'] for c in cs)}",
                    "plan_time_s": float(np.mean([c["plan_time_s"] for c in cs]))})
    return out


def format_table(summary: list[dict]) -> str:
    head = ("| configuration | runs | success % | drops | obstacle contacts | hand stops | not run (no exact plan) "
            "| exact plans | plan time (s) |")
    lines = [head, "|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(f"| {s['row']} | {s['runs']} | {s['success_pct']:.0f} | {s['drops']} | {s['contacts']} | "
                     f"{s['hand_stops']} | {s['not_run']} | {s['plans_exact']} | {s['plan_time_s']:.1f} |")
    return "\n".join(lines) + "\n"


def format_cells(cells: list[dict], rows=ROWS) -> str:
    """Per scenario: success / drops / contacts of each row."""
    names = list(dict.fromkeys(c["scenario"] for c in cells))
    short = {r.label: f"R{i + 1}" for i, r in enumerate(rows)}
    head = "| scenario | " + " | ".join(f"{short[r.label]} ok/drop/touch" for r in rows) + " |"
    lines = ["  ".join(f"{v} = {k}" for k, v in short.items()), head, "|---|" + "---|" * len(rows)]
    for n in names:
        cs = {c["row"]: c for c in cells if c["scenario"] == n}
        vals = [f"{cs[r.label]['success']}/{cs[r.label]['drops']}/{cs[r.label]['contacts']} of {cs[r.label]['runs']}"
                if r.label in cs else "-" for r in rows]
        lines.append(f"| {n} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


#: the share of the tracked positions the belief's region should hold (the chance constraint's scale)
FEEDBACK_QUANTILE = 0.9
#: the 1-D normal quantile of that two-sided region (1.645 standard deviations)
FEEDBACK_Z = 1.6449


def tracking_deviation(tracks, plan, quantile: float = FEEDBACK_QUANTILE) -> float:
    """The `quantile` of the distance (mm) from every tracked position of `tracks` (runs' (n, 2)
    positions) to the plan's path: how far off the plan the tracker lets the object go."""
    d = np.concatenate([distance_to_polyline(np.asarray(t, dtype=float)[:, :2], plan.positions) for t in tracks])
    return float(np.quantile(d[np.isfinite(d)], quantile))


def plan_spread(model, plan, horizon: int = 30, every: int = 5) -> np.ndarray:
    """(horizon + 1,) the model's calibrated position spread after L = 0..horizon steps along the plan:
    FEEDBACK_Z times the per-axis RMS standard deviation of `rollout_dist` from the plan's state at
    every `every`-th step under the plan's actions, the median over those starts (mm). What the
    robust planner's belief holds `L` steps after it last restarted from its mean."""
    starts = np.arange(0, len(plan.actions) - horizon, every)
    if not len(starts):
        raise InputError("plan", None, f"expected a plan of more than {horizon} steps, got {len(plan.actions)}")
    actions = np.stack([plan.actions[i:i + horizon] for i in starts])
    cov = model.rollout_dist(plan.states[starts], actions).position_cov()
    return FEEDBACK_Z * np.sqrt(np.median(np.trace(cov, axis1=2, axis2=3) / 2.0, axis=0))


def fit_feedback(measured: list[tuple[float, np.ndarray]]) -> int:
    """The restart interval L (steps, >= 1) whose spread matches the tracking deviations: of
    (deviation, `plan_spread`) pairs, the L with the mean log ratio spread / deviation nearest 0 (one L
    for every plan: the tracker's and the model's, not the task's)."""
    if not measured:
        raise InputError("feedback", None, "expected at least one measured plan")
    logs = np.array([np.log(np.maximum(s[1:], 1e-9) / max(d, 1e-9)) for d, s in measured])
    return int(np.argmin(np.abs(logs.mean(axis=0)))) + 1
