"""Does a task lie where a learned model was trained? Warnings for goals and plans beyond its data.

A learned model only knows the states its training data visited; a goal or
a plan outside their range is extrapolation, where a model can send the
controller anywhere (a model trained on data that never went below
y = 101 mm does not know how to reach a goal at y = 97 mm). The range is the
model's own (`LearnedModel.training_range`); models without one (the
simulator) cover everything.
"""

from __future__ import annotations

import numpy as np

from handplan.dynamics.learned import LearnedModel

#: mm a position may lie beyond the training range before it counts as outside
SLACK_MM = 0.5


def _position_range(model):
    rng = model.training_range() if isinstance(model, LearnedModel) else None
    if not rng or "x" not in rng or "y" not in rng:
        return None
    return np.array(rng["x"], dtype=float), np.array(rng["y"], dtype=float)


def _outside(xy: np.ndarray, xr: np.ndarray, yr: np.ndarray) -> np.ndarray:
    x, y = xy[:, 0], xy[:, 1]
    return ((x < xr[0] - SLACK_MM) | (x > xr[1] + SLACK_MM) | (y < yr[0] - SLACK_MM) | (y > yr[1] + SLACK_MM)) & \
        np.isfinite(xy).all(axis=1)


def coverage_warnings(model, goal=None, path=None) -> list[str]:
    """Warnings (one line each) when `goal` (x, y) or points of `path` ((N, 2) positions, mm) lie
    outside the model's training data; none for a model that does not say where it was trained."""
    ranges = _position_range(model)
    if ranges is None:
        return []
    xr, yr = ranges
    where = f"x {xr[0]:.1f} to {xr[1]:.1f} mm, y {yr[0]:.1f} to {yr[1]:.1f} mm"
    advice = ("collect data that gets there (`handplan collect --strategy shoot`, more transitions) "
              "and train again")
    out = []
    if goal is not None and _outside(np.asarray(goal, dtype=float).reshape(1, 2), xr, yr)[0]:
        gx, gy = np.asarray(goal, dtype=float)[:2]
        out.append(f"the goal ({gx:.1f}, {gy:.1f}) mm lies outside the model's training data ({where}): "
                   f"it has never seen the object there; {advice}")
    if path is not None and len(path):
        off = _outside(np.asarray(path, dtype=float)[:, :2], xr, yr)
        if off.any():
            out.append(f"{int(off.sum())} of {len(off)} points of the plan lie outside the model's training data "
                       f"({where}): its predictions there are guesses")
    return out
