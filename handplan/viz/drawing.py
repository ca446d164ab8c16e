"""What the viewer draws, as plain numpy: finger links, object outlines, goal circles, tree edges.

No rerun here, so the drawing is testable on its own. Every function takes a
batch of RUM rows (N, >= 13) and returns arrays in millimetres, hand frame.
"""

from __future__ import annotations

import math

import numpy as np

#: most vertices an outline is drawn with (built-in circles have 64; 32 look the same at hand scale)
OUTLINE_VERTICES = 32
#: vertices of a goal-tolerance circle
CIRCLE_SEGMENTS = 48


def finger_bases(hand) -> np.ndarray:
    """(d, 2) proximal joint positions (mm) of the hand's fingers, in finger order (the T42: the -x
    finger, then the +x one); fingers on one side share their base (they sit side by side in depth)."""
    cx, cy = hand.palm_center
    half = hand.base_separation / 2.0
    return np.array([[cx + side * half, cy] for side in hand.finger_sides])


def palm_strip(hand) -> np.ndarray:
    """(2, 2) the palm, drawn as a line through both proximal joints, a link width beyond each."""
    bases = finger_bases(hand)
    w = max(f.link_width for f in hand.fingers)
    return np.array([bases[np.argmin(bases[:, 0])] - (w, 0.0), bases[np.argmax(bases[:, 0])] + (w, 0.0)])


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / n


def finger_polylines(rows: np.ndarray, hand) -> np.ndarray:
    """(N, d, 3, 2) each finger as base -> knuckle -> tip (mm), from the rows' markers.

    A marker lies on its link's centre line (f1, f2 proximal, f3, f4 distal;
    -x finger first; a hand of d fingers: f1..fd proximal, f(d+1)..f(2d) distal,
    in finger order), so each link points from its joint through its marker and
    is as long as the hand parameters say. Works for sim and real rows alike;
    a finger whose markers are missing comes out NaN.
    """
    rows = np.asarray(rows, dtype=float)
    d = len(hand.fingers)
    marks = rows[:, 3:3 + 4 * d].reshape(-1, 2 * d, 2) * 1000.0  # m -> mm
    bases = finger_bases(hand)
    out = np.empty((len(rows), d, 3, 2))
    for i, fp in enumerate(hand.fingers):
        base = bases[i]
        knuckle = base + fp.proximal_length * _unit(marks[:, i] - base)
        tip = knuckle + fp.distal_length * _unit(marks[:, d + i] - knuckle)
        out[:, i, 0] = base
        out[:, i, 1] = knuckle
        out[:, i, 2] = tip
    return out


def marker_points(rows: np.ndarray, fingers: int = 2) -> np.ndarray:
    """(N, 4, 2) the finger markers f1..f4 in mm (a hand of d fingers: (N, 2d, 2), f1..f(2d))."""
    return np.asarray(rows, dtype=float)[:, 3:3 + 4 * fingers].reshape(-1, 2 * fingers, 2) * 1000.0


def drawing_outline(profile) -> np.ndarray:
    """(V + 1, 2) a closed outline of the profile in its own frame, at most OUTLINE_VERTICES + 1 points."""
    outline = np.asarray(profile.outline, dtype=float)
    if profile.radius is not None and len(outline) > OUTLINE_VERTICES:
        t = np.arange(OUTLINE_VERTICES) * (2 * math.pi / OUTLINE_VERTICES)
        outline = profile.radius * np.column_stack([np.cos(t), np.sin(t)])
    return np.vstack([outline, outline[:1]])


def outlines_at(outline: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(N, V, 2) a closed outline (V, 2) placed at poses (N, 3): x, y mm, angle rad (NaN angle: 0)."""
    poses = np.asarray(poses, dtype=float)
    a = np.nan_to_num(poses[:, 2], nan=0.0)
    c, s = np.cos(a)[:, None], np.sin(a)[:, None]
    x = outline[None, :, 0] * c - outline[None, :, 1] * s + poses[:, 0:1]
    y = outline[None, :, 0] * s + outline[None, :, 1] * c + poses[:, 1:2]
    return np.stack([x, y], axis=-1)


def headings_at(radius: float, poses: np.ndarray) -> np.ndarray:
    """(N, 2, 2) a line from the object centre to its edge along the object's angle (shows rotation)."""
    poses = np.asarray(poses, dtype=float)
    a = np.nan_to_num(poses[:, 2], nan=0.0)
    tip = poses[:, :2] + radius * np.column_stack([np.cos(a), np.sin(a)])
    return np.stack([poses[:, :2], tip], axis=1)


def circle(centre, radius: float, segments: int = CIRCLE_SEGMENTS) -> np.ndarray:
    """(segments + 1, 2) a closed circle."""
    t = np.linspace(0.0, 2 * math.pi, segments + 1)
    return np.column_stack([centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t)])


def rectangle(x: tuple[float, float], y: tuple[float, float]) -> np.ndarray:
    """(5, 2) a closed axis-aligned rectangle."""
    return np.array([[x[0], y[0]], [x[1], y[0]], [x[1], y[1]], [x[0], y[1]], [x[0], y[0]]], dtype=float)


def closed(polygon) -> np.ndarray:
    p = np.asarray(polygon, dtype=float)
    return np.vstack([p, p[:1]])


def tree_edges(positions: np.ndarray, parent: np.ndarray, valid: np.ndarray,
               limit: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(E, 2, 2) parent -> child segments of a planner tree and (E,) validity of each child.

    `limit` keeps an evenly spaced subset (trees of fast models reach millions of nodes).
    """
    parent = np.asarray(parent, dtype=np.int64)
    child = np.flatnonzero(parent >= 0)
    if limit is not None and len(child) > limit:
        child = child[np.linspace(0, len(child) - 1, limit).astype(np.int64)]
    seg = np.stack([positions[parent[child]], positions[child]], axis=1)
    return seg, np.asarray(valid, dtype=bool)[child]


def coverage(xy: np.ndarray, cell: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Visited cells of the object centre: (K, 2) cell centres (mm) and (K,) visit counts."""
    xy = np.asarray(xy, dtype=float)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if not len(xy):
        return np.empty((0, 2)), np.empty(0, dtype=np.int64)
    cells, counts = np.unique(np.floor(xy / cell).astype(np.int64), axis=0, return_counts=True)
    return (cells + 0.5) * cell, counts
