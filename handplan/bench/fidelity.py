"""How faithfully the planar hand reproduces the real one, action by action.

For each of the 8 discrete actions: the mean per-step change of the object's
x, y and of both loads, on the real validation paths (every step taken under
that action) and in the simulator (from fresh grasps, each action held for a
number of steps). Signs and magnitudes of these are what a planner relies on.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handplan.data.rum import read_validation_paths
from handplan.sim.planar_hand import PlanarHand
from handplan.layout import COLUMN_INDEX, DISCRETE_ACTIONS

EFFECT_COLUMNS = ("x", "y", "load1", "load2")
_COLS = [COLUMN_INDEX[c] for c in EFFECT_COLUMNS]


@dataclass
class ActionEffects:
    """Per-action mean change per step; rows follow DISCRETE_ACTIONS, NaN where unseen."""

    mean: np.ndarray  # (8, 4): d x, d y (mm/step), d load1, d load2 (units/step)
    count: np.ndarray  # (8,) steps averaged


def real_action_effects(files) -> ActionEffects:
    """Mean per-step effects over every step of the given RUM validation files."""
    deltas, acts = [], []
    for f in files:
        paths = read_validation_paths(Path(f))
        for actions, states in zip(paths.action_seqs, paths.state_paths):
            n = len(states) - 1
            deltas.append(np.diff(states[:, _COLS], axis=0))
            acts.append(actions[:n])
    return _effects(np.vstack(acts), np.vstack(deltas))


def sim_action_effects(obj: str = "cyl35", hand="blue", steps: int = 100, grasps: int = 3,
                       seed: int = 0) -> ActionEffects:
    """Mean per-step effects in the simulator: each action held `steps` steps after a grasp."""
    deltas, acts = [], []
    for g in range(grasps):
        sim = PlanarHand(obj, hand, seed=seed + g)
        if not sim.grasp():
            continue
        start = sim.get_state()
        for action in DISCRETE_ACTIONS:
            sim.set_state(start)
            rows = [sim.observe()]
            for _ in range(steps):
                ok = sim.step(action).ok
                if not ok:
                    break
                rows.append(sim.observe())
            rows = np.array(rows)[:, _COLS]
            deltas.append(np.diff(rows, axis=0))
            acts.append(np.repeat(action[None], len(rows) - 1, axis=0))
    return _effects(np.vstack(acts), np.vstack(deltas))


def _effects(actions: np.ndarray, deltas: np.ndarray) -> ActionEffects:
    mean = np.full((len(DISCRETE_ACTIONS), len(EFFECT_COLUMNS)), np.nan)
    count = np.zeros(len(DISCRETE_ACTIONS), dtype=int)
    for i, a in enumerate(DISCRETE_ACTIONS):
        rows = np.all(np.isclose(actions, a), axis=1)
        count[i] = int(rows.sum())
        if count[i]:
            mean[i] = np.nanmean(deltas[rows], axis=0)
    return ActionEffects(mean, count)


def format_table(real: ActionEffects, sim: ActionEffects) -> str:
    """A markdown table of real vs sim per-step effects."""
    head = "| action | real steps | " + " | ".join(f"real d{c} | sim d{c}" for c in EFFECT_COLUMNS) + " |"
    lines = [head, "|" + "---|" * (2 + 2 * len(EFFECT_COLUMNS))]
    for i, a in enumerate(DISCRETE_ACTIONS):
        cells = [f"({a[0]:g},{a[1]:g})", str(real.count[i])]
        for j in range(len(EFFECT_COLUMNS)):
            cells += [_fmt(real.mean[i, j]), _fmt(sim.mean[i, j])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _fmt(v: float) -> str:
    return "-" if np.isnan(v) else f"{v:+.3f}"
