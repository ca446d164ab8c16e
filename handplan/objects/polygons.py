"""Polygon algorithms on closed 2D outlines (mm): area, centroid, convexity,
simplicity and convex decomposition.

Concave outlines are split into convex pieces (ear-clipping triangulation,
then Hertel–Mehlhorn merging), which is what pymunk needs for `Poly` shapes.
"""

from __future__ import annotations

import math

import numpy as np

from handplan.layout import wrap_angle


def polygon_area(points) -> float:
    """Signed area (mm^2) of a closed polygon; positive when counter-clockwise."""
    p = np.asarray(points, dtype=float)
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def polygon_centroid(points) -> np.ndarray:
    """Area centroid of a simple polygon (either orientation)."""
    p = np.asarray(points, dtype=float)
    # shift first for accuracy far from the origin
    ref = p.mean(axis=0)
    q = p - ref
    x, y = q[:, 0], q[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = 0.5 * cross.sum()
    if a == 0.0:
        raise ValueError("polygon has zero area")
    cx = ((x + xn) * cross).sum() / (6.0 * a)
    cy = ((y + yn) * cross).sum() / (6.0 * a)
    return np.array([cx, cy]) + ref


def largest_span(points: np.ndarray) -> float:
    """The larger side of the bounding box (mm): the size the tolerances scale with."""
    span = np.ptp(points, axis=0)
    return float(max(span.max(), 1e-12))


def _cross(o, a, b) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def is_convex(points, tol: float = 1e-9) -> bool:
    """True when the polygon is convex and counter-clockwise.

    Collinear vertices are tolerated (turn within `tol`·size²); the polygon
    must turn once only (no star-shaped winding).
    """
    p = np.asarray(points, dtype=float)
    if len(p) < 3 or polygon_area(p) <= 0:
        return False
    eps = tol * largest_span(p) ** 2
    prev, nxt = np.roll(p, 1, axis=0), np.roll(p, -1, axis=0)
    turns = (p[:, 0] - prev[:, 0]) * (nxt[:, 1] - p[:, 1]) - (p[:, 1] - prev[:, 1]) * (nxt[:, 0] - p[:, 0])
    if np.any(turns < -eps):
        return False
    # total turning must be one revolution (rules out a pentagram-like winding)
    e = nxt - p
    ang = np.arctan2(e[:, 1], e[:, 0])
    d = np.diff(np.append(ang, ang[0]))
    d = wrap_angle(d)
    return abs(d.sum() - 2 * np.pi) < 1e-6


def _segments_intersect(p1, p2, p3, p4, eps: float) -> bool:
    """Closed segments p1p2 and p3p4 touch or cross."""
    d1 = _cross(p3, p4, p1)
    d2 = _cross(p3, p4, p2)
    d3 = _cross(p1, p2, p3)
    d4 = _cross(p1, p2, p4)
    if ((d1 > eps and d2 < -eps) or (d1 < -eps and d2 > eps)) and (
        (d3 > eps and d4 < -eps) or (d3 < -eps and d4 > eps)
    ):
        return True

    def on_seg(a, b, c, d):  # c on segment ab, given |cross| <= eps
        return (
            abs(d) <= eps
            and min(a[0], b[0]) - 1e-12 <= c[0] <= max(a[0], b[0]) + 1e-12
            and min(a[1], b[1]) - 1e-12 <= c[1] <= max(a[1], b[1]) + 1e-12
        )

    return (
        on_seg(p3, p4, p1, d1)
        or on_seg(p3, p4, p2, d2)
        or on_seg(p1, p2, p3, d3)
        or on_seg(p1, p2, p4, d4)
    )


def is_simple(points, tol: float = 1e-9) -> bool:
    """True when no two edges of the closed polygon cross, touch or overlap."""
    p = np.asarray(points, dtype=float)
    n = len(p)
    if n < 3:
        return False
    eps = tol * largest_span(p) ** 2
    for i in range(n):
        a, b = p[i], p[(i + 1) % n]
        # adjacent edge folding back onto this one
        c = p[(i + 2) % n]
        if abs(_cross(a, b, c)) <= eps and np.dot(b - a, c - b) < 0:
            return False
        for j in range(i + 2, n):
            if i == 0 and j == n - 1:
                continue  # adjacent through the closing vertex
            if _segments_intersect(a, b, p[j], p[(j + 1) % n], eps):
                return False
    return True


def drop_collinear(points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Remove vertices whose neighbours are collinear with them (straight pass-throughs)."""
    p = np.asarray(points, dtype=float)
    eps = tol * largest_span(p) ** 2
    changed = True
    while changed and len(p) > 3:
        changed = False
        for i in range(len(p)):
            a, b, c = p[i - 1], p[i], p[(i + 1) % len(p)]
            if abs(_cross(a, b, c)) <= eps and np.dot(b - a, c - b) > 0:
                p = np.delete(p, i, axis=0)
                changed = True
                break
    return p


def _ear_clip(p: np.ndarray, eps: float) -> list[tuple[int, int, int]]:
    """Triangulate a simple CCW polygon; returns index triples (CCW).

    At each step the ear whose smallest angle is largest is cut, which keeps
    triangles well shaped and helps the merge step find large convex pieces.
    """
    idx = list(range(len(p)))
    tris: list[tuple[int, int, int]] = []
    while len(idx) > 3:
        m = len(idx)
        q = p[idx]
        best, best_score = None, -1.0
        for k in range(m):
            a, b, c = q[k - 1], q[k], q[(k + 1) % m]
            if _cross(a, b, c) <= eps:
                continue  # reflex or flat
            others = np.delete(q, [(k - 1) % m, k, (k + 1) % m], axis=0)
            if len(others):
                # inside or on the closed triangle?
                d1 = (b[0] - a[0]) * (others[:, 1] - a[1]) - (b[1] - a[1]) * (others[:, 0] - a[0])
                d2 = (c[0] - b[0]) * (others[:, 1] - b[1]) - (c[1] - b[1]) * (others[:, 0] - b[0])
                d3 = (a[0] - c[0]) * (others[:, 1] - c[1]) - (a[1] - c[1]) * (others[:, 0] - c[0])
                if np.any((d1 >= -eps) & (d2 >= -eps) & (d3 >= -eps)):
                    continue
            score = _min_angle(a, b, c)
            if score > best_score:
                best, best_score = k, score
        if best is None:
            raise ValueError("triangulation failed: polygon is not simple")
        tris.append((idx[best - 1], idx[best], idx[(best + 1) % m]))
        del idx[best]
    tris.append((idx[0], idx[1], idx[2]))
    return tris


def _min_angle(a, b, c) -> float:
    out = math.pi
    for o, u, v in ((a, b, c), (b, c, a), (c, a, b)):
        e1, e2 = u - o, v - o
        n = math.hypot(*e1) * math.hypot(*e2)
        if n == 0:
            return 0.0
        cosang = max(-1.0, min(1.0, float(np.dot(e1, e2)) / n))
        out = min(out, math.acos(cosang))
    return out


def _merge(a: list[int], b: list[int], i: int, j: int) -> list[int]:
    """Union of pieces a (with edge i->j) and b (with edge j->i), CCW."""
    ka = a.index(j)
    ra = a[ka:] + a[:ka]  # j ... i
    kb = b.index(i)
    rb = b[kb:] + b[:kb]  # i ... j
    return ra + rb[1:-1]


def _hertel_mehlhorn(p: np.ndarray, tris, eps: float, order: str) -> list[list[int]]:
    pieces: list[list[int] | None] = [list(t) for t in tris]
    n = len(p)

    def is_boundary(i, j):
        return (j - i) % n in (1, n - 1)

    def convex_at(piece, k):
        m = len(piece)
        return _cross(p[piece[k - 1]], p[piece[k]], p[piece[(k + 1) % m]]) >= -eps

    changed = True
    while changed:
        changed = False
        # edge (i, j) directed as it appears in its piece -> piece index
        owner: dict[tuple[int, int], int] = {}
        for pi, pc in enumerate(pieces):
            if pc is None:
                continue
            for k in range(len(pc)):
                owner[(pc[k], pc[(k + 1) % len(pc)])] = pi
        diagonals = [(i, j) for (i, j) in owner if i < j and not is_boundary(i, j) and (j, i) in owner]
        if order == "long":
            diagonals.sort(key=lambda e: -float(np.hypot(*(p[e[0]] - p[e[1]]))))
        elif order == "short":
            diagonals.sort(key=lambda e: float(np.hypot(*(p[e[0]] - p[e[1]]))))
        for i, j in diagonals:
            pa, pb = owner.get((i, j)), owner.get((j, i))
            if pa is None or pb is None or pa == pb:
                continue
            a, b = pieces[pa], pieces[pb]
            if a is None or b is None or i not in a or j not in b:
                continue
            # the edge must still be present in both pieces
            ka, kb = a.index(i), b.index(j)
            if a[(ka + 1) % len(a)] != j or b[(kb + 1) % len(b)] != i:
                continue
            merged = _merge(a, b, i, j)
            if len(set(merged)) != len(merged):
                continue
            if not (convex_at(merged, merged.index(i)) and convex_at(merged, merged.index(j))):
                continue
            pieces[pa] = merged
            pieces[pb] = None
            for k in range(len(merged)):
                owner[(merged[k], merged[(k + 1) % len(merged)])] = pa
            changed = True
    return [pc for pc in pieces if pc is not None]


def convex_decomposition(points, tol: float = 1e-9) -> tuple[np.ndarray, ...]:
    """Split a simple CCW polygon into few convex CCW pieces covering it exactly.

    Ear-clipping triangulation followed by Hertel–Mehlhorn merging (drop every
    diagonal whose removal keeps both neighbours convex); a few merge orders
    are tried and the one with the fewest pieces kept.  Collinear vertices
    inside a piece are removed.
    """
    p = np.asarray(points, dtype=float)
    if is_convex(p, tol):
        return (drop_collinear(p, tol),)
    eps = tol * largest_span(p) ** 2
    tris = _ear_clip(p, eps)
    best = None
    for order in ("long", "short", "index"):
        pieces = _hertel_mehlhorn(p, tris, eps, order)
        if best is None or len(pieces) < len(best):
            best = pieces
    assert best is not None
    out = []
    for pc in best:
        out.append(drop_collinear(p[pc], tol))
    # largest first: a stable, predictable order
    out.sort(key=lambda q: -polygon_area(q))
    return tuple(out)
