"""Recordings of finished work: a plan, a collection, real validation paths, a model's evaluation;
and the recording a tracking run logs to as it goes (`open_track_recording`).

Each `record_*` opens a recording on a target, logs everything and closes
it, returning the recording's summary (a dict). Data recordings put every
episode (or path) one after the other on the `step` timeline, with its index
on the `episode` timeline.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from handplan.data.dataset import Dataset
from handplan.data.paths import paths_from_file, smooth_positions
from handplan.data.rum import parse_rum_name, read_validation_paths
from handplan.dynamics.on_paths import model_positions
from handplan.dynamics.uncertainty import Capability
from handplan.errors import HandplanError
from handplan.layout import STATE_DIM, T42_LAYOUT, StateLayout
from handplan.objects import get_object
from handplan.sim.hand_params import load_hand
from handplan.viz import entities as E
from handplan.viz import drawing as G
from handplan.viz.recording import open_recording

#: data recordings draw the hand and object on at most this many steps (scalars are kept for every step)
MAX_DRAWN_STEPS = 60_000
#: rows sent per batch in data recordings
BATCH_ROWS = 50_000
#: episode paths and coverage keep every k-th point so that at most this many are drawn
MAX_PATH_POINTS = 100_000


# ---------------------------------------------------------------------------- plan

def record_plan(plan, scenario, target) -> dict:
    """The scenario, the planner's tree, the solution and its predicted states on the step timeline."""
    with open_recording(target, name=f"plan {scenario.name}", hand=scenario.hand, kind="plan",
                        object=scenario.profile()) as rec:
        rec.log_scenario(scenario)
        rec.log_plan(plan, tree=True, replay=True)
        summary = rec.summary()
    summary["tree_nodes"] = 0 if plan.tree is None else len(plan.tree)
    return summary


# ---------------------------------------------------------------------------- episodes and paths

def _episode_rows(episodes, layout: StateLayout = T42_LAYOUT
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[int, int, bool]]]:
    """Rows (states then the final next state) and actions of every episode, one after the other.

    Returns rows (T, 13), actions (T, 2) (a hand of d fingers: its `layout`'s rows, d actions; NaN on
    each episode's last row), episode ids (T,), and per episode (first row, rows, failed)."""
    rows, actions, ids, spans = [], [], [], []
    first = 0
    width, d = layout.state_dim, layout.action_dim
    for i, (states, acts, failed) in enumerate(episodes):
        states = np.asarray(states, dtype=float)[:, :width]
        n = len(states)
        if n == 0:
            continue
        a = np.full((n, d), np.nan)
        k = min(len(acts), n - 1) if n > 1 else 0
        a[:k] = np.asarray(acts, dtype=float)[:k]
        rows.append(states)
        actions.append(a)
        ids.append(np.full(n, i, dtype=np.int64))
        spans.append((first, n, bool(failed)))
        first += n
    if not rows:
        return np.empty((0, width)), np.empty((0, d)), np.empty(0, dtype=np.int64), []
    return np.vstack(rows), np.vstack(actions), np.concatenate(ids), spans


def _log_episodes(rec, rows, actions, ids, spans, label: str, *, predicted=None, predicted_std=None,
                  coverage: bool = False, progress=None) -> None:
    total = len(rows)
    draw_every = max(1, math.ceil(total / MAX_DRAWN_STEPS))
    stride = max(1, math.ceil(total / MAX_PATH_POINTS))
    strips = []
    for first, n, _ in spans:
        xy = rows[first:first + n:stride, :2]
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        if len(xy) > 1:
            strips.append(xy.astype(np.float32))
    if strips:
        rec.log_static_strips(E.DATA_PATHS, strips)
    if coverage:
        cells, counts = G.coverage(rows[:, :2])
        if len(cells):
            shade = np.clip(np.log1p(counts) / max(np.log1p(counts.max()), 1e-9), 0.0, 1.0)
            colours = np.column_stack([60 + 180 * shade, 60 + 60 * shade, 220 - 160 * shade]).astype(np.uint8)
            rec.log_static_points(E.COVERAGE, cells, colours)
    steps = np.arange(total, dtype=np.int64)
    batch = max(draw_every, BATCH_ROWS // draw_every * draw_every)  # whole drawing periods per batch
    for lo in range(0, total, batch):
        sl = slice(lo, min(lo + batch, total))
        rec.send_steps(steps[sl], rows[sl], episode=ids[sl], actions=actions[sl],
                       predicted=None if predicted is None else predicted[sl],
                       predicted_std=None if predicted_std is None else predicted_std[sl],
                       draw_every=draw_every)
        if progress:
            progress(min(lo + batch, total), total)
    texts = [f"{label} {int(ids[first])}: {n} steps{' (dropped)' if failed else ''}" for first, n, failed in spans]
    rec.log_events([s[0] for s in spans], texts, episode=[int(ids[s[0]]) for s in spans])


def record_collection(dataset, target, name: str | None = None, progress=None) -> dict:
    """A collection: every episode (hand, object, loads, actions), all episode paths and the
    workspace coverage (visited 2 mm cells, coloured by visits). progress(done, total) in steps."""
    meta = dataset.metadata
    obj = meta.get("object") or "cyl35"
    hand = meta.get("hand") or "blue"
    layout, episodes = dataset.layout, []
    for ep in dataset.episodes():
        states = np.vstack([ep.states[:, :layout.state_dim], ep.next_states[-1:, :layout.state_dim]])
        episodes.append((states, ep.actions, ep.failed))
    rows, actions, ids, spans = _episode_rows(episodes, layout)
    label = name or f"collect {Path(str(obj)).stem}"
    with open_recording(target, name=label, hand=hand, kind="collect", object=_object_or_none(obj)) as rec:
        _log_episodes(rec, rows, actions, ids, spans, "episode", coverage=True, progress=progress)
        summary = rec.summary()
    summary.update(episodes=len(spans), transitions=int(len(dataset)))
    return summary


def record_validation_paths(path, target, progress=None) -> dict:
    """A RUM validation file (`testpaths_*.pkl`): every path's object, fingers, loads and actions."""
    vp = read_validation_paths(path)
    episodes = [(s, a, not ok) for s, a, ok in zip(vp.state_paths, vp.action_seqs, vp.success)]
    rows, actions, ids, spans = _episode_rows(episodes)
    with open_recording(target, name=f"paths {Path(path).name}", hand=vp.hand, kind="paths",
                        object=_object_or_none(vp.object)) as rec:
        _log_episodes(rec, rows, actions, ids, spans, "path", progress=progress)
        summary = rec.summary()
    summary.update(paths=len(spans), object=vp.object, hand=vp.hand)
    return summary


def _object_or_none(name):
    try:
        return get_object(name)
    except HandplanError:
        return None  # an object the project does not know: centres are drawn, outlines are not


# ---------------------------------------------------------------------------- evaluation

def rollout_period(horizons) -> int:
    """Steps between rollout restarts: the longest requested horizon up to 100, else the shortest."""
    hs = sorted(int(h) for h in horizons)
    short = [h for h in hs if h <= 100]
    return short[-1] if short else hs[0]


def _one_step(model, states, actions, start):
    """Predicted next rows of `states` under `actions`, and std rows when the model has uncertainty."""
    ep_start = np.repeat(start[None], len(states), axis=0)
    if Capability.STEP_UNCERTAINTY in model.capabilities:
        return model.predict_dist(states, actions, ep_start)
    return model.predict(states, actions, ep_start), None


def _evaluation_paths(files):
    """EvalPaths of every file (or EvalPaths given as they are), and the object and hand they name."""
    paths, obj, hand = [], None, None
    for f in files:
        if hasattr(f, "states"):
            paths.append(f)
            continue
        paths.extend(paths_from_file(f))
        parsed = parse_rum_name(f)
        if parsed is not None:
            obj, hand = obj or parsed.object, hand or parsed.hand
        elif obj is None and str(f).endswith(".npz"):
            meta = Dataset.load(f).metadata
            obj, hand = meta.get("object"), meta.get("hand")
    return paths, obj, hand


def record_evaluation(model, files, horizons, target, name: str = "evaluate") -> dict:
    """Predicted vs real on validation paths (files, or EvalPaths): the real path replayed, the
    model's one-step predictions (with their uncertainty where the model has it), and open-loop
    rollouts restarted every `rollout_period(horizons)` steps under the recorded actions, with
    their error against the smoothed real path (errors/rollout): where the model drifts."""
    paths, obj, hand = _evaluation_paths(files)
    period = rollout_period(horizons)
    predict_positions = model_positions(model)
    all_rows, all_actions, all_pred, all_std, all_err, ids, spans, strips = [], [], [], [], [], [], [], []
    first = 0
    for i, path in enumerate(paths):
        states = np.asarray(path.states, dtype=float)[:, :STATE_DIM]
        m = min(len(states), len(path.actions) + 1)
        if m < 2:
            continue
        states = states[:m]
        acts = np.asarray(path.actions, dtype=float)[: m - 1]
        pred = np.full((m, STATE_DIM), np.nan)
        std = np.full((m, 2), np.nan)
        mu, sd = _one_step(model, states[:-1], acts, states[0])
        pred[:-1, : min(mu.shape[1], STATE_DIM)] = mu[:, :STATE_DIM]
        if sd is not None:
            std[:-1] = sd[:, :2]
        ref = smooth_positions(states[:, :2])
        err = np.full(m, np.nan)
        starts = np.arange(0, m - 1, period)
        for h in sorted({min(period, m - 1 - s) for s in starts}):
            idx = np.array([s for s in starts if min(period, m - 1 - s) == h])
            pos = predict_positions(path, idx, h)  # (B, h, 2)
            for s, p in zip(idx, pos):
                err[s + 1: s + h + 1] = np.hypot(*(p - ref[s + 1: s + h + 1]).T)
                if np.isnan(err[s]):
                    err[s] = 0.0  # a restart; where an earlier rollout ends here, its last error is kept
                strips.append(np.vstack([states[s, :2], p]).astype(np.float32))
        actions = np.full((m, 2), np.nan)
        actions[: m - 1] = acts
        all_rows.append(states)
        all_actions.append(actions)
        all_pred.append(pred)
        all_std.append(std)
        all_err.append(err)
        ids.append(np.full(m, i, dtype=np.int64))
        spans.append((first, m, False))
        first += m
    with open_recording(target, name=name, hand=hand, kind="evaluate", object=_object_or_none(obj) if obj else None) \
            as rec:
        if spans:
            rows = np.vstack(all_rows)
            std = np.vstack(all_std)
            ids = np.concatenate(ids)
            _log_episodes(rec, rows, np.vstack(all_actions), ids, spans, "path",
                          predicted=np.vstack(all_pred), predicted_std=std if np.isfinite(std).any() else None)
            rec.send_scalars(E.ROLLOUT_ERROR, np.arange(len(rows)), np.concatenate(all_err), episode=ids)
            if strips:
                rec.log_static_strips(E.ROLLOUTS, strips)
        summary = rec.summary()
    summary.update(paths=len(spans), rollout_period=period, rollouts=len(strips))
    return summary


# ---------------------------------------------------------------------------- tracking (live)

def open_track_recording(target: str, scenario, plan, label: str | None = None):
    """A rerun recording of one tracking run (scene and plan logged), and the runner's `on_step`
    hook that logs every step to it (the caller closes the recording)."""
    rec = open_recording(target, name=label or f"track {scenario.name}", hand=load_hand(scenario.hand),
                         kind="track", object=scenario.profile())
    rec.log_scenario(scenario)
    rec.log_plan(plan, tree=False)

    def on_step(step, row, d, dt):
        rec.log_step(step, row, action=d.action, reference=d.target, predicted=d.predicted,
                     predicted_std=d.predicted_std, p_fail=d.p_fail, compute_ms=dt * 1e3)

    return rec, on_step
