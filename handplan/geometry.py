"""Collision of the object's profile with obstacle polygons (mm, hand frame).

Every obstacle is kept as convex pieces; the object too (circles as true
circles). A pose collides when the profile placed there touches or overlaps
any piece: closed sets, so touching counts. The single-pose test runs once
per planner state, so it is written for that: a pure-Python broad phase
(each piece's bounding box grown by the object's bounding radius) rejects
most poses in about a microsecond, and only poses near a piece pay for the
exact test (circle-polygon distance, or separating axes between convex
polygons).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["CollisionChecker", "convex_overlap", "circle_polygon_overlap"]


def _edges_normals(poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals (M, 2) and offsets (M,) of a CCW convex polygon: n·p <= d inside."""
    e = np.roll(poly, -1, axis=0) - poly
    n = np.column_stack([e[:, 1], -e[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return n, np.einsum("ij,ij->i", n, poly)


def grow_convex(poly: np.ndarray, margin: float) -> np.ndarray:
    """The convex CCW polygon with every edge pushed out by `margin` (mitred corners: it contains
    the polygon's Minkowski sum with a disc of that radius, so keeping off it keeps the margin)."""
    if margin <= 0:
        return np.asarray(poly, float)
    n, d = _edges_normals(np.asarray(poly, float))
    d = d + margin
    # vertex k joins edge k-1 and edge k
    n0, d0 = np.roll(n, 1, axis=0), np.roll(d, 1)
    det = n0[:, 0] * n[:, 1] - n0[:, 1] * n[:, 0]
    x = (d0 * n[:, 1] - d * n0[:, 1]) / det
    y = (n0[:, 0] * d - n[:, 0] * d0) / det
    return np.column_stack([x, y])


def convex_overlap(a: np.ndarray, b: np.ndarray, eps: float = 1e-9) -> bool:
    """Do two convex CCW polygons touch or overlap? (separating axis theorem)"""
    for p in (a, b):
        n, _ = _edges_normals(p)
        pa = a @ n.T
        pb = b @ n.T
        if np.any(pa.min(axis=0) > pb.max(axis=0) + eps) or np.any(pb.min(axis=0) > pa.max(axis=0) + eps):
            return False
    return True


def circle_polygon_overlap(cx: float, cy: float, r: float, poly: np.ndarray, normals=None, offsets=None,
                           eps: float = 1e-9) -> bool:
    """Does the closed disc (cx, cy, r) touch or overlap the convex CCW polygon?"""
    if normals is None:
        normals, offsets = _edges_normals(poly)
    s = normals[:, 0] * cx + normals[:, 1] * cy - offsets
    if s.max() <= 0.0:
        return True  # centre inside
    if s.max() > r + eps:
        return False  # separated by one edge's line
    # closest point on the boundary
    a = poly
    e = np.roll(poly, -1, axis=0) - a
    t = ((cx - a[:, 0]) * e[:, 0] + (cy - a[:, 1]) * e[:, 1]) / np.einsum("ij,ij->i", e, e)
    t = np.clip(t, 0.0, 1.0)
    dx = a[:, 0] + t * e[:, 0] - cx
    dy = a[:, 1] + t * e[:, 1] - cy
    return float(np.min(dx * dx + dy * dy)) <= (r + eps) ** 2


def _circle_poly_py(cx: float, cy: float, r: float, verts, normals, eps: float = 1e-9) -> bool:
    """`circle_polygon_overlap` in plain Python for small polygons (verts, normals: tuples of (x, y, d))."""
    worst = -math.inf
    for nx, ny, d in normals:
        v = nx * cx + ny * cy - d
        if v > r + eps:
            return False  # separated by this edge's line
        if v > worst:
            worst = v
    if worst <= 0.0:
        return True  # centre inside
    rr = (r + eps) ** 2
    m = len(verts)
    for i in range(m):
        ax, ay = verts[i]
        bx, by = verts[(i + 1) % m]
        ex, ey = bx - ax, by - ay
        t = ((cx - ax) * ex + (cy - ay) * ey) / (ex * ex + ey * ey)
        t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
        dx, dy = ax + t * ex - cx, ay + t * ey - cy
        if dx * dx + dy * dy <= rr:
            return True
    return False


def _circle_poly_many(cx: np.ndarray, cy: np.ndarray, r: float, pc, eps: float = 1e-9) -> np.ndarray:
    """`_circle_poly_py` of S discs (cx, cy, r) against one piece, (S,) bool: the same arithmetic."""
    n, d = pc.normals, pc.offsets
    v = n[None, :, 0] * cx[:, None] + n[None, :, 1] * cy[:, None] - d[None, :]  # (S, M)
    apart = np.any(v > r + eps, axis=1)
    inside = v.max(axis=1) <= 0.0
    a, e = pc.poly, pc.edges
    t = ((cx[:, None] - a[None, :, 0]) * e[None, :, 0] + (cy[:, None] - a[None, :, 1]) * e[None, :, 1]) / (
        e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1])[None, :]
    t = np.clip(t, 0.0, 1.0)
    dx = a[None, :, 0] + t * e[None, :, 0] - cx[:, None]
    dy = a[None, :, 1] + t * e[None, :, 1] - cy[:, None]
    close = np.any(dx * dx + dy * dy <= (r + eps) ** 2, axis=1)
    return ~apart & (inside | close)


class _Piece:
    """One convex obstacle piece with what the tests need precomputed."""

    def __init__(self, index: int, poly: np.ndarray, grow: float):
        self.index = index
        self.poly = np.asarray(poly, float)
        n, d = _edges_normals(self.poly)
        self.normals = n
        self.offsets = d
        self.edges = np.roll(self.poly, -1, axis=0) - self.poly
        self.verts_py = [tuple(map(float, v)) for v in self.poly]
        self.normals_py = [(float(a), float(b), float(c)) for (a, b), c in zip(n, d)]
        lo, hi = self.poly.min(axis=0), self.poly.max(axis=0)
        self.box = (float(lo[0]) - grow, float(lo[1]) - grow, float(hi[0]) + grow, float(hi[1]) + grow)


class CollisionChecker:
    """`collides(x, y, angle)`: does the object at that pose touch an obstacle (or come closer to
    one than `clearance` mm)?

    Per obstacle piece: the bounding box grown by the object's bounding radius
    (pure Python), then the object's bounding circle against the piece; a
    circle object stops there. Other shapes: if the object's inscribed circle
    already touches the piece it collides; otherwise the exact separating-axis
    test of each convex part of the placed profile against the piece.
    """

    def __init__(self, profile, obstacles, clearance: float = 0.0):
        self.profile = profile
        self.radius = float(profile.bounding_radius)
        self.circle = profile.radius is not None
        self.clearance = float(clearance)
        self.names = [getattr(ob, "name", None) or f"obstacle {k + 1}" for k, ob in enumerate(obstacles)]
        # a clearance grows the obstacles: the object keeps that far from the real ones
        self._pieces = [_Piece(k, grow_convex(part, self.clearance), self.radius)
                        for k, ob in enumerate(obstacles) for part in ob.parts]
        self._object_parts = []
        for part in profile.convex_parts:
            part = np.asarray(part, float)
            self._object_parts.append((part, _edges_normals(part)[0]))
        # the largest circle about the origin inside the outline (0 when the origin is outside it)
        inner = 0.0
        if not self.circle:
            pts = np.asarray(profile.outline, float)
            e = np.roll(pts, -1, axis=0) - pts
            t = np.clip(-np.einsum("ij,ij->i", pts, e) / np.einsum("ij,ij->i", e, e), 0.0, 1.0)
            closest = pts + t[:, None] * e
            inner = float(np.min(np.hypot(closest[:, 0], closest[:, 1])))
            if not bool(profile.contains(np.zeros(2))):
                inner = 0.0
        self.inner_radius = inner

    @property
    def empty(self) -> bool:
        return not self._pieces

    def first_hit(self, x: float, y: float, angle: float = 0.0) -> int | None:
        """Index of the first obstacle the profile at (x, y, angle) touches, or None."""
        placed = None
        for pc in self._pieces:
            x0, y0, x1, y1 = pc.box
            if x < x0 or x > x1 or y < y0 or y > y1:
                continue
            if not _circle_poly_py(x, y, self.radius, pc.verts_py, pc.normals_py):
                continue
            if self.circle:
                return pc.index
            if self.inner_radius > 0.0 and _circle_poly_py(x, y, self.inner_radius, pc.verts_py, pc.normals_py):
                return pc.index
            if placed is None:
                c, s = math.cos(angle), math.sin(angle)
                rot = np.array([[c, s], [-s, c]])  # row vectors: p @ rot == R p
                shift = np.array([x, y])
                placed = [(op @ rot + shift, on @ rot) for op, on in self._object_parts]
            for pts, normals in placed:
                if _sat(pts, normals, pc.poly, pc.normals):
                    return pc.index
        return None

    def collides(self, x: float, y: float, angle: float = 0.0) -> bool:
        return self.first_hit(x, y, angle) is not None

    def near(self, x: float, y: float, margin: float) -> bool:
        """Whether the object centred at (x, y) could touch a piece if it moved up to `margin` mm
        (the broad phase's boxes grown by the margin): False rules a collision out."""
        for pc in self._pieces:
            x0, y0, x1, y1 = pc.box
            if x0 - margin <= x <= x1 + margin and y0 - margin <= y <= y1 + margin:
                return True
        return False

    def collides_at(self, xs, ys, angle: float = 0.0) -> np.ndarray:
        """(S,) bool: `collides(xs[i], ys[i], angle)` for S positions at one angle (the draws of a
        position belief), the same tests in one batch per obstacle piece: the grown boxes, the
        bounding and inscribed circles, then separating axes of the profile's parts placed once at
        `angle` and shifted to each position."""
        xs = np.asarray(xs, dtype=float).reshape(-1)
        ys = np.asarray(ys, dtype=float).reshape(-1)
        hit = np.zeros(len(xs), dtype=bool)
        placed = None
        for pc in self._pieces:
            x0, y0, x1, y1 = pc.box
            idx = np.flatnonzero(~hit & (xs >= x0) & (xs <= x1) & (ys >= y0) & (ys <= y1))
            if len(idx):
                idx = idx[_circle_poly_many(xs[idx], ys[idx], self.radius, pc)]
            if not len(idx):
                continue
            if self.circle:
                hit[idx] = True
                continue
            if self.inner_radius > 0.0:
                inner = _circle_poly_many(xs[idx], ys[idx], self.inner_radius, pc)
                hit[idx[inner]] = True
                idx = idx[~inner]
                if not len(idx):
                    continue
            if placed is None:
                c, s = math.cos(angle), math.sin(angle)
                rot = np.array([[c, s], [-s, c]])  # row vectors: p @ rot == R p
                placed = [(op @ rot, on @ rot) for op, on in self._object_parts]
            shift = np.column_stack([xs[idx], ys[idx]])
            over = np.zeros(len(idx), dtype=bool)
            for pts, normals in placed:
                axes = np.concatenate([normals, pc.normals])
                pa = (pts[None, :, :] + shift[:, None, :]) @ axes.T  # (S, P, A)
                pb = pc.poly @ axes.T
                apart = (np.any(pa.min(axis=1) > pb.max(axis=0) + 1e-9, axis=1)
                         | np.any(pb.min(axis=0) > pa.max(axis=1) + 1e-9, axis=1))
                over |= ~apart
            hit[idx[over]] = True
        return hit

    def collides_many(self, poses) -> np.ndarray:
        """(B,) bool for (B, 2|3) poses (angle 0 when absent or NaN)."""
        p = np.atleast_2d(np.asarray(poses, dtype=float))
        out = np.zeros(len(p), dtype=bool)
        for i, row in enumerate(p):
            a = float(row[2]) if p.shape[1] > 2 and math.isfinite(row[2]) else 0.0
            out[i] = self.collides(float(row[0]), float(row[1]), a)
        return out


def _sat(a: np.ndarray, na: np.ndarray, b: np.ndarray, nb: np.ndarray, eps: float = 1e-9) -> bool:
    """Separating axes with precomputed normals: do convex a and b touch or overlap?"""
    axes = np.concatenate([na, nb])
    pa = a @ axes.T
    pb = b @ axes.T
    return not (np.any(pa.min(axis=0) > pb.max(axis=0) + eps) or np.any(pb.min(axis=0) > pa.max(axis=0) + eps))
