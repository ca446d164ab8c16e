"""How far the sim is from the real paths: rollouts from real states, in parallel.

A window is a stretch of a real path: the sim is set to the real state at
its start and replays the recorded actions for H steps (`SimModel.rollout`:
the state rebuilt from the real row and settled, the sim's motion from there
anchored on the real row). Its error is the RMSE of the object position
against the real path smoothed as the evaluation smooths it (mm), combined
with the RMSE of the two loads (smoothed the same way) times `load_weight`
(mm per load unit): sqrt(pos^2 + (w * load)^2). The cost of a hand is the
mean over windows, each capped at `WINDOW_CAP` mm, plus `failure_cost` mm
for each window in which the sim failed (dropped the object, ...) where the
real hand did not; a failed rollout is scored with the positions it reached
(`SimModel` holds them where the sim last held the object). With windows of
several lengths (short ones for the step response, long ones for the
drift), the cost is the mean of each length's cost.

Rollouts run on an executor (`handplan.executor`: a local process pool or Ray, `workers` at
once), split into chunks of windows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from handplan.data.paths import smooth_positions
from handplan.dynamics import SimModel
from handplan.executor import get_executor
from handplan.layout import COLUMN_INDEX

WINDOW_CAP = 50.0  # mm
#: mm per load unit: a 50-unit load error weighs like 1 mm of position. Over 400 steps the real
#: loads drift by some 70 units in ways no parameter of the sim follows (the load error there stays
#: between 60 and 95 units whatever one parameter does); weighed more, that part outweighs the
#: position error the fit is for
DEFAULT_LOAD_WEIGHT = 0.02
#: mm added for a window in which the sim fails (drops the object, ...) where the real hand did not
DEFAULT_FAILURE_COST = 0.0
_LOADS = [COLUMN_INDEX["load1"], COLUMN_INDEX["load2"]]


#: what the hand did before a path's first row: the grasp, both actuators pulling in
GRASP_ACTION = (1.0, 1.0)


def previous_actions(path, idx) -> np.ndarray:
    """(B, 2) the action that led to each start row `idx` of a path (the grasp's before row 0)."""
    idx = np.asarray(idx, dtype=int)
    acts = np.asarray(path.actions, dtype=float)
    return np.where((idx > 0)[:, None], acts[np.maximum(idx - 1, 0)], np.asarray(GRASP_ACTION))


@dataclass
class Windows:
    """Rollout windows over real paths: start rows (W, 13), actions (W, H, 2), and the smoothed
    real positions (W, H, 2) and loads (W, H, 2) after each step; `previous` (W, 2), the action
    before each start (how the actuators were moving: tendon friction)."""

    starts: np.ndarray
    actions: np.ndarray
    positions: np.ndarray
    loads: np.ndarray
    path_index: np.ndarray  # (W,) which path each window is on
    previous: np.ndarray

    def __len__(self) -> int:
        return len(self.starts)

    @property
    def horizon(self) -> int:
        return self.actions.shape[1]

    def take(self, rows) -> "Windows":
        return Windows(self.starts[rows], self.actions[rows], self.positions[rows], self.loads[rows],
                       self.path_index[rows], self.previous[rows])


def make_windows(paths: Sequence, horizon: int, stride: int) -> Windows:
    """Windows of `horizon` steps every `stride` steps along each path (`EvalPath`s)."""
    starts, actions, pos, loads, which, before = [], [], [], [], [], []
    for k, path in enumerate(paths):
        ref = smooth_positions(path.states[:, :2])
        load_ref = smooth_positions(path.states[:, _LOADS])
        last = min(len(path.states) - 1, len(path.actions)) - horizon
        for i in range(0, last + 1, stride):
            if not np.isfinite(path.states[i, :13]).all():
                continue
            starts.append(path.states[i, :13])
            actions.append(path.actions[i:i + horizon])
            pos.append(ref[i + 1:i + horizon + 1])
            loads.append(load_ref[i + 1:i + horizon + 1])
            which.append(k)
            before.append(previous_actions(path, [i])[0])
    if not starts:
        return Windows(np.zeros((0, 13)), np.zeros((0, horizon, 2)), np.zeros((0, horizon, 2)),
                       np.zeros((0, horizon, 2)), np.zeros(0, int), np.zeros((0, 2)))
    return Windows(np.array(starts), np.array(actions), np.array(pos), np.array(loads), np.array(which),
                   np.array(before))


def simulate_windows(obj, hand, starts: np.ndarray, actions: np.ndarray,
                     previous: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sim x, y, load1, load2 after each step of each window (W, H, 4), from the window's real start
    (`SimModel.rollout`: a settled state rebuilt from the real row, its motion anchored on the row;
    `previous` (W, 2): the actions that led to the starts), and whether the sim failed (dropped the
    object, ...) in each window (W,)."""
    model = SimModel(obj, hand)
    out = np.empty((len(starts), actions.shape[1], 4))
    failed = np.zeros(len(starts), dtype=bool)
    cols = [0, 1, *_LOADS]
    for i in range(len(starts)):
        before = None if previous is None else previous[i]
        out[i] = model.rollout(starts[i], actions[i], previous_action=before)[1:, cols]
        failed[i] = model.last_failures[0] is not None
    return out, failed


def _simulate_job(job):
    return simulate_windows(*job)


def window_errors(sim: np.ndarray, windows: Windows, load_weight: float) -> tuple[np.ndarray, np.ndarray]:
    """Per window: position RMSE (mm) and load RMSE (units)."""
    pos = np.sqrt(np.nanmean(np.sum((sim[:, :, :2] - windows.positions) ** 2, axis=2), axis=1))
    load = np.sqrt(np.nanmean(np.sum((sim[:, :, 2:] - windows.loads) ** 2, axis=2), axis=1))
    pos = np.where(np.isfinite(pos), pos, WINDOW_CAP)
    load = np.where(np.isfinite(load), load, WINDOW_CAP / max(load_weight, 1e-9))
    return pos, load


def window_cost(pos: np.ndarray, load: np.ndarray, load_weight: float, failed: np.ndarray | None = None,
                failure_cost: float = 0.0) -> float:
    """Mean over windows of the capped combined error, plus `failure_cost` (mm) per failed window."""
    err = np.minimum(np.sqrt(pos ** 2 + (load_weight * load) ** 2), WINDOW_CAP)
    if failed is not None:
        err = err + failure_cost * failed
    return float(np.mean(err))


def make_window_sets(paths: Sequence, horizons: Sequence[int], stride: int) -> list[Windows]:
    """One set of windows per horizon; windows of H steps start every max(stride, H) steps."""
    return [make_windows(paths, h, max(stride, h)) for h in horizons]


class RolloutObjective:
    """The cost of hands on sets of windows, rollouts spread over an executor's workers.

    Use as a context manager (the executor is closed on exit); `workers=1` on `local` runs in this
    process.
    """

    def __init__(self, obj, windows: "Windows | Sequence[Windows]", load_weight: float = DEFAULT_LOAD_WEIGHT,
                 workers: int = 2, executor: str = "local", failure_cost: float = DEFAULT_FAILURE_COST):
        self.obj = obj
        sets = [windows] if isinstance(windows, Windows) else list(windows)
        self.sets = [w for w in sets if len(w)]
        self.load_weight = float(load_weight)
        self.failure_cost = float(failure_cost)
        self.workers = max(1, int(workers))
        self.executor_spec = executor
        self._executor = None
        self.evaluations = 0
        self.weights = np.ones(len(self.sets))  # per window length (see `errors(balance=True)`)

    def __enter__(self) -> "RolloutObjective":
        self._executor = get_executor(self.executor_spec, self.workers)
        return self

    def __exit__(self, *exc) -> None:
        if self._executor is not None:
            self._executor.close()
            self._executor = None

    def _map(self, jobs: list) -> list:
        if self._executor is None:
            return [_simulate_job(j) for j in jobs]
        return list(self._executor.map(_simulate_job, jobs))

    def _jobs(self, hands: Sequence) -> list[tuple]:
        """(hand index, set index, rows, job) for every chunk: enough chunks to keep every worker busy."""
        steps = [len(w) * w.horizon for w in self.sets]
        per_set = [max(1, round(2 * self.workers * s / max(sum(steps), 1) / max(len(hands), 1))) for s in steps]
        out = []
        for i, h in enumerate(hands):
            for k, (w, n) in enumerate(zip(self.sets, per_set)):
                for c in np.array_split(np.arange(len(w)), min(n, len(w))):
                    if len(c):
                        out.append((i, k, c, (self.obj, h, w.starts[c], w.actions[c], w.previous[c])))
        return out

    def simulate(self, hands: Sequence) -> list[list[tuple[np.ndarray, np.ndarray]]]:
        """Rollouts (W, H, 4) and failure flags (W,) of every hand over each window set."""
        jobs = self._jobs(hands)
        results = self._map([j[3] for j in jobs])
        out = [[[] for _ in self.sets] for _ in hands]
        for (i, k, _, _), r in zip(jobs, results):
            out[i][k].append(r)
        return [[(np.concatenate([r[0] for r in parts]), np.concatenate([r[1] for r in parts]))
                 for parts in per_hand] for per_hand in out]

    def rollouts(self, hand, starts: np.ndarray, actions: np.ndarray,
                 previous: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Rollouts (B, H, 4) of one hand from any starts (B, 13) under actions (B, H, 2) (`previous`
        (B, 2): the actions that led to the starts), on the pool, and the failure flags (B,)."""
        chunks = [c for c in np.array_split(np.arange(len(starts)), 2 * self.workers) if len(c)]
        results = self._map([(self.obj, hand, starts[c], actions[c], None if previous is None else previous[c])
                             for c in chunks])
        return np.concatenate([r[0] for r in results]), np.concatenate([r[1] for r in results])

    def costs(self, hands: Sequence) -> list[float]:
        out = []
        for sims in self.simulate(hands):
            parts = [window_cost(*window_errors(sim, w, self.load_weight), self.load_weight, failed,
                                 self.failure_cost) for (sim, failed), w in zip(sims, self.sets)]
            out.append(float(np.mean(self.weights * np.array(parts))))
        self.evaluations += len(hands)
        return out

    def errors(self, hand, balance: bool = False) -> dict:
        """Median position and load RMSE over the windows of each length, the windows where the sim
        failed, and the cost, for one hand. `balance`: from now on weigh each window length by this
        hand's cost on it (its own cost stays the same), so that a relative gain on the short
        windows counts as much as one on the long windows, whose errors are larger."""
        sims = self.simulate([hand])[0]
        out = {}
        costs = []
        for (sim, failed), w in zip(sims, self.sets):
            pos, load = window_errors(sim, w, self.load_weight)
            costs.append(window_cost(pos, load, self.load_weight, failed, self.failure_cost))
            out[f"H{w.horizon}"] = {"position_rmse_mm": float(np.median(pos)), "load_rmse": float(np.median(load)),
                                   "windows": len(w), "sim_failed": int(failed.sum())}
        costs = np.array(costs)
        if balance and np.all(costs > 0):
            self.weights = costs.mean() / costs
        first = out[f"H{self.sets[0].horizon}"]
        return {"position_rmse_mm": first["position_rmse_mm"], "load_rmse": first["load_rmse"],
                "cost": float(np.mean(self.weights * costs)), "by_window": out}
