"""How well a run followed its reference: the closed-loop figures of `track` and `compare`.

- time-indexed RMSE: the object at step t against the reference's point t
  (the end point once the reference is over), as the reference work scored
  its tracked paths;
- nearest-point RMSE: each tracked position against the closest point of the
  reference polyline (how far off the path, whatever the pace);
- goal error: the final position against the goal's centre.
"""

from __future__ import annotations

import math

import numpy as np


def time_indexed_rmse(tracked: np.ndarray, reference: np.ndarray) -> float:
    p = _finite(tracked)
    if not len(p):
        return math.nan
    idx = np.minimum(np.arange(len(tracked)), len(reference) - 1)
    ok = np.isfinite(tracked[:, :2]).all(axis=1)
    d = tracked[ok, :2] - reference[idx[ok], :2]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def nearest_point_rmse(tracked: np.ndarray, reference: np.ndarray) -> float:
    p = _finite(tracked)
    if not len(p):
        return math.nan
    return float(np.sqrt(np.mean(distance_to_polyline(p, reference[:, :2]) ** 2)))


def distance_to_polyline(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """(P,) distance of each point to the closest point of the polyline (N, 2)."""
    pts = np.asarray(points, dtype=float)[:, None, :]
    if len(polyline) == 1:
        return np.hypot(*(pts[:, 0, :] - polyline[0]).T)
    a, b = polyline[:-1][None], polyline[1:][None]
    ab = b - a
    denom = np.maximum(np.sum(ab * ab, axis=2), 1e-12)
    t = np.clip(np.sum((pts - a) * ab, axis=2) / denom, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.sqrt(np.min(np.sum((pts - closest) ** 2, axis=2), axis=1))


def goal_error(tracked: np.ndarray, goal) -> float:
    p = _finite(tracked)
    if not len(p):
        return math.nan
    return float(math.hypot(p[-1, 0] - goal.position[0], p[-1, 1] - goal.position[1]))


def collision_steps(tracked_rows: np.ndarray, checker) -> int:
    """Steps where the object's profile overlaps an obstacle (the sim has no walls: this counts them)."""
    if checker is None or checker.empty:
        return 0
    rows = tracked_rows[np.isfinite(tracked_rows[:, :2]).all(axis=1)]
    ang = np.where(np.isfinite(rows[:, 2]), rows[:, 2], 0.0)
    return int(np.sum(checker.collides_many(np.column_stack([rows[:, 0], rows[:, 1], ang]))))


def contact_reason(tracked_rows: np.ndarray, checker) -> str | None:
    """Which obstacles the object's profile touched along a run, for how many steps, and first at
    which one ("touched hole lower wall for 15 steps (from step 366)"); None when it touched none."""
    if checker is None or checker.empty:
        return None
    hits = {}
    for t, row in enumerate(np.asarray(tracked_rows, dtype=float)):
        if not (np.isfinite(row[0]) and np.isfinite(row[1])):
            continue
        k = checker.first_hit(float(row[0]), float(row[1]), float(row[2]) if np.isfinite(row[2]) else 0.0)
        if k is not None:
            hits.setdefault(k, []).append(t)
    if not hits:
        return None
    return "; ".join(f"touched {checker.names[k]} for {len(ts)} step{'s' if len(ts) != 1 else ''} (from step {ts[0]})"
                     for k, ts in sorted(hits.items(), key=lambda kv: kv[1][0]))


def summarize(result, reference: np.ndarray, goal, checker=None) -> dict:
    """The figures of one run (a `TrackResult`) against its reference positions (N + 1, 2). A run
    whose object touched an obstacle failed even at the goal: its `reason` says which, and when."""
    ct = result.compute_s * 1e3
    contact = contact_reason(result.rows, checker)
    reason = result.reason
    if contact is not None:
        reason = (f"reached the goal but {contact}" if result.reached else
                  f"{reason}; {contact}" if reason else contact)
    return {
        "controller": result.controller, "stop": result.stop, "reason": reason,
        "success": bool(result.reached and collision_steps(result.rows, checker) == 0),
        "reached": bool(result.reached), "dropped": bool(result.dropped), "steps": result.steps,
        "rmse_time_mm": time_indexed_rmse(result.rows, reference),
        "rmse_nearest_mm": nearest_point_rmse(result.rows, reference),
        "goal_error_mm": goal_error(result.rows, goal),
        "collision_steps": collision_steps(result.rows, checker),
        "compute_mean_ms": float(ct.mean()) if len(ct) else math.nan,
        "compute_max_ms": float(ct.max()) if len(ct) else math.nan,
        "fallbacks": result.fallbacks, "refused": result.refused,
        "p_fail_max": float(np.nanmax(result.p_fail)) if np.isfinite(result.p_fail).any() else None,
        "wall_time_s": result.wall_time,
    }


def _finite(rows: np.ndarray) -> np.ndarray:
    rows = np.asarray(rows, dtype=float)
    return rows[np.isfinite(rows[:, :2]).all(axis=1), :2]
