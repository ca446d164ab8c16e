"""Test objects as exact 2D profiles (mm), plus user polygons from YAML.

Every profile is expressed in the object frame: the origin is the area
centroid (what the tracker reports as the object centre) and angle 0 is the
pose drawn here.  Convention: elongated objects stand along +y, so a
"W×H" size means W along x and H along y.

| name   | profile                                                        |
|--------|----------------------------------------------------------------|
| cyl30  | circle Ø30                                                     |
| cyl35  | circle Ø35                                                     |
| cyl45  | circle Ø45                                                     |
| sqr30  | square 30×30                                                   |
| poly10 | regular decagon, circumscribed Ø42, a vertex on +x             |
| poly6  | regular hexagon, circumscribed Ø40, vertices on ±x             |
| tri50  | equilateral triangle, edge 50, apex on +y                      |
| rec60  | rectangle 30 (x) × 60 (y)                                      |
| rec10  | rectangle 10 (x) × 60 (y)                                      |
| str40  | hexagram, circumscribed Ø40, a point on +y (concave)           |
| egg50  | egg 45 wide (x) × 52 tall (y), pointed end on +y               |
| elp40  | ellipse 25 (x) × 40 (y)                                        |
| cre55  | crescent: Ø55 disc minus a Ø45 disc shifted 10 mm along +y;    |
|        | horns point +y, thickest part 15 mm on -y (concave)            |
| sem60  | semicircle Ø60, flat side down (-y)                            |
| cyl19  | circle Ø19.2 (the reference simulation's cylinder)             |

Curved outlines are polygons whose vertices lie on the true curve (so the
polygon is inscribed and the bounding-box extents are exact).  The egg is two
half-ellipses sharing the horizontal semi-axis 22.5 mm and joined at the
widest section (tangent-continuous there): the blunt lower half is 23 mm
tall, the pointed upper half 29 mm, so the widest section sits 23/52 = 44 %
up from the blunt end.

The crescent's circles cross 17.5 mm above the outer centre, so cre55 is
55 wide × 45 tall; its centroid lies 11.7 mm below the outer disc's centre.
Its outline has 36 segments on the outer arc and 16 on the inner (concave)
arc, giving 16 convex pieces, the minimum for that inner arc (each concave
edge needs its own piece).  Polygon areas are within 0.5 % of the true
shapes (cre55 +0.49 %, ellipse and egg −0.29 %, circles and sem60 −0.16 %).

Circles also carry a 64-vertex outline so collision code can treat every
object alike; their pymunk shape is a true `Circle` of `radius`, and `area`
and `contains` use the exact circle.

Concave outlines are split into convex pieces (ear-clipping triangulation,
then Hertel–Mehlhorn merging), which is what pymunk needs for `Poly` shapes.

User objects come from YAML (mm, any orientation, re-centred on the
centroid; clockwise input is reversed)::

    name: peg_l
    polygon: [[0,0],[40,0],[40,10],[10,10],[10,30],[0,30]]
    # or
    circle: {diameter: 25}      # or {radius: 12.5}
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .errors import InputError
from .layout import wrap_angle
from .yamlfile import read_yaml

__all__ = [
    "ObjectProfile",
    "OBJECT_NAMES",
    "REFERENCE_OBJECTS",
    "OBJECT_DESCRIPTIONS",
    "CIRCLE_VERTICES",
    "CRESCENT_OFFSET",
    "get_object",
    "load_object_yaml",
    "polygon_from_points",
    "circle_profile",
    "polygon_area",
    "polygon_centroid",
    "is_convex",
    "is_simple",
    "convex_decomposition",
    "PROFILE_DESCRIPTOR",
    "profile_descriptor",
]

#: vertices of the polygon outline given to circular objects
CIRCLE_VERTICES = 64
#: cre55: shift (mm) of the Ø45 inner disc's centre from the Ø55 outer disc's
CRESCENT_OFFSET = 10.0


# ---------------------------------------------------------------- geometry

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


def _scale(points: np.ndarray) -> float:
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
    eps = tol * _scale(p) ** 2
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
    eps = tol * _scale(p) ** 2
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


def _drop_collinear(points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Remove vertices whose neighbours are collinear with them (straight pass-throughs)."""
    p = np.asarray(points, dtype=float)
    eps = tol * _scale(p) ** 2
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
        return (_drop_collinear(p, tol),)
    eps = tol * _scale(p) ** 2
    tris = _ear_clip(p, eps)
    best = None
    for order in ("long", "short", "index"):
        pieces = _hertel_mehlhorn(p, tris, eps, order)
        if best is None or len(pieces) < len(best):
            best = pieces
    assert best is not None
    out = []
    for pc in best:
        out.append(_drop_collinear(p[pc], tol))
    # largest first: a stable, predictable order
    out.sort(key=lambda q: -polygon_area(q))
    return tuple(out)


# ------------------------------------------------------------------ profile

def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ObjectProfile:
    """A rigid planar object in its own frame (mm; origin = area centroid)."""

    name: str
    outline: np.ndarray  # (N, 2) CCW
    convex_parts: tuple[np.ndarray, ...]  # each (M, 2) convex CCW; union == outline
    radius: float | None  # circles only: pymunk uses a Circle of this radius
    circular: bool  # orientation not observable (circles)

    @property
    def area(self) -> float:
        """Area in mm^2 (exact πr² for circles, the outline's area otherwise)."""
        if self.radius is not None:
            return math.pi * self.radius**2
        return polygon_area(self.outline)

    @property
    def bounding_radius(self) -> float:
        """Largest distance of the shape from the origin (mm)."""
        if self.radius is not None:
            return float(self.radius)
        return float(np.max(np.hypot(self.outline[:, 0], self.outline[:, 1])))

    @property
    def extent(self) -> tuple[float, float]:
        """Width (x) and height (y) of the outline's bounding box at angle 0, mm."""
        span = np.ptp(self.outline, axis=0)
        return float(span[0]), float(span[1])

    def transformed(self, x: float, y: float, angle: float) -> np.ndarray:
        """The outline placed at pose (x, y mm; angle rad, CCW): (N, 2) mm."""
        c, s = math.cos(angle), math.sin(angle)
        rot = np.array([[c, -s], [s, c]])
        return self.outline @ rot.T + np.array([x, y], dtype=float)

    def contains(self, points, tol: float = 1e-9) -> np.ndarray:
        """Which points (K, 2), object frame, lie inside or on the shape."""
        pts = np.asarray(points, dtype=float)
        single = pts.ndim == 1
        pts = np.atleast_2d(pts)
        if self.radius is not None:
            inside = np.hypot(pts[:, 0], pts[:, 1]) <= self.radius * (1 + tol)
        else:
            eps = tol * self.bounding_radius**2
            inside = np.zeros(len(pts), dtype=bool)
            for part in self.convex_parts:
                a = part
                b = np.roll(part, -1, axis=0)
                e = b - a  # (M, 2)
                # cross(e, p - a) >= 0 for every edge
                cr = e[:, 0][None, :] * (pts[:, 1][:, None] - a[:, 1][None, :]) - e[:, 1][None, :] * (
                    pts[:, 0][:, None] - a[:, 0][None, :]
                )
                inside |= np.all(cr >= -eps, axis=1)
        return inside[0] if single else inside

    def __repr__(self) -> str:
        w, h = self.extent
        kind = f"circle r={self.radius:g}" if self.radius is not None else f"{len(self.outline)}-gon"
        return (
            f"ObjectProfile({self.name!r}, {kind}, {w:.1f}x{h:.1f} mm, "
            f"area={self.area:.1f} mm^2, parts={len(self.convex_parts)})"
        )


def circle_profile(name: str, diameter: float) -> ObjectProfile:
    """A circular object of the given diameter (mm)."""
    r = float(diameter) / 2.0
    t = np.arange(CIRCLE_VERTICES) * (2 * math.pi / CIRCLE_VERTICES)
    outline = _readonly(np.column_stack([r * np.cos(t), r * np.sin(t)]))
    return ObjectProfile(name=name, outline=outline, convex_parts=(outline,), radius=r, circular=True)


def polygon_from_points(name: str, points, tol: float = 1e-9) -> ObjectProfile:
    """A polygonal object from a simple polygon (any orientation, any position).

    Raises ValueError for fewer than 3 distinct vertices, zero area or a
    self-intersecting outline; `load_object_yaml` turns those into InputError.
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError("expected a list of [x, y] vertices")
    if not np.all(np.isfinite(p)):
        raise ValueError("vertices must be finite numbers")
    # drop consecutive duplicates, including a repeated closing vertex
    keep = [0]
    for i in range(1, len(p)):
        if not np.array_equal(p[i], p[keep[-1]]):
            keep.append(i)
    p = p[keep]
    if len(p) > 1 and np.array_equal(p[0], p[-1]):
        p = p[:-1]
    if len(p) < 3:
        raise ValueError(f"needs at least 3 distinct vertices, got {len(p)}")
    # all vertices on one line: zero area (checked before simplicity, which
    # such a polygon also fails by folding back on itself)
    centred = p - p.mean(axis=0)
    if np.linalg.svd(centred, compute_uv=False)[-1] <= tol * _scale(p):
        raise ValueError("polygon has zero area")
    if not is_simple(p, tol):
        raise ValueError("polygon is self-intersecting")
    a = polygon_area(p)
    if abs(a) <= tol * _scale(p) ** 2:
        raise ValueError("polygon has zero area")
    if a < 0:
        p = p[::-1]
    p = _drop_collinear(p, tol)
    p = p - polygon_centroid(p)
    outline = _readonly(p)
    parts = tuple(_readonly(q) for q in convex_decomposition(outline, tol))
    return ObjectProfile(name=name, outline=outline, convex_parts=parts, radius=None, circular=False)


# --------------------------------------------------------------- built-ins

def _regular(n: int, circumradius: float, phase: float) -> np.ndarray:
    t = phase + np.arange(n) * (2 * math.pi / n)
    return np.column_stack([circumradius * np.cos(t), circumradius * np.sin(t)])


def _rectangle(w: float, h: float) -> np.ndarray:
    return np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])


def _hexagram(circumradius: float) -> np.ndarray:
    inner = circumradius / math.sqrt(3.0)
    pts = []
    for k in range(6):
        t_out = math.pi / 2 + k * math.pi / 3
        t_in = t_out + math.pi / 6
        pts.append((circumradius * math.cos(t_out), circumradius * math.sin(t_out)))
        pts.append((inner * math.cos(t_in), inner * math.sin(t_in)))
    return np.array(pts)


def _ellipse(a: float, b: float, n: int) -> np.ndarray:
    t = np.arange(n) * (2 * math.pi / n)
    return np.column_stack([a * np.cos(t), b * np.sin(t)])


def _egg(width: float, height: float, lower: float, n: int) -> np.ndarray:
    """Two half-ellipses (semi-axis width/2) of heights `lower` and height-lower."""
    a, upper = width / 2.0, height - lower
    t = np.arange(n) * (2 * math.pi / n)
    b = np.where(np.sin(t) >= 0, upper, lower)
    return np.column_stack([a * np.cos(t), b * np.sin(t)])


def _semicircle(diameter: float, arc_segments: int) -> np.ndarray:
    r = diameter / 2.0
    t = np.arange(arc_segments + 1) * (math.pi / arc_segments)  # 0 .. pi, CCW over the top
    return np.column_stack([r * np.cos(t), r * np.sin(t)])


def _crescent(outer_d: float, inner_d: float, offset: float, outer_segments: int, inner_segments: int) -> np.ndarray:
    """Disc Ø outer_d minus disc Ø inner_d whose centre is `offset` along +y."""
    big, small, d = outer_d / 2.0, inner_d / 2.0, offset
    if not (big - small < d < big + small):
        raise ValueError("crescent offset must make the circles cross")
    # intersection points at y = yi, x = ±xi
    yi = (d * d + big * big - small * small) / (2 * d)
    xi = math.sqrt(big * big - yi * yi)
    t0 = math.atan2(yi, xi)  # right horn tip, seen from the outer centre
    # outer arc CCW from the left tip (pi - t0) down round the bottom to the right tip (t0 + 2pi),
    # with vertices at the leftmost and rightmost points so the width is exact
    end_segments = max(1, round(outer_segments * t0 / (math.pi + 2 * t0)))
    mid_segments = max(2, outer_segments - 2 * end_segments)
    to = np.concatenate([
        np.linspace(math.pi - t0, math.pi, end_segments + 1)[:-1],
        np.linspace(math.pi, 2 * math.pi, mid_segments + 1)[:-1],
        np.linspace(2 * math.pi, 2 * math.pi + t0, end_segments + 1),
    ])
    outer = np.column_stack([big * np.cos(to), big * np.sin(to)])
    # inner arc from the right tip back to the left tip, clockwise round the inner circle's bottom
    s0 = math.atan2(yi - d, xi)  # right tip seen from the inner centre (negative)
    ti = np.linspace(s0, -math.pi - s0, inner_segments + 1)
    inner = np.column_stack([small * np.cos(ti), d + small * np.sin(ti)])
    return np.vstack([outer, inner[1:-1]])


_BUILTIN_SPECS: dict[str, tuple[str, object]] = {
    "cyl30": ("circle Ø30", lambda: circle_profile("cyl30", 30.0)),
    "cyl35": ("circle Ø35", lambda: circle_profile("cyl35", 35.0)),
    "cyl45": ("circle Ø45", lambda: circle_profile("cyl45", 45.0)),
    "sqr30": ("square 30×30", lambda: _rectangle(30.0, 30.0)),
    "poly10": ("regular decagon, circumscribed Ø42", lambda: _regular(10, 21.0, 0.0)),
    "poly6": ("regular hexagon, circumscribed Ø40", lambda: _regular(6, 20.0, 0.0)),
    "tri50": ("equilateral triangle, edge 50", lambda: _regular(3, 50.0 / math.sqrt(3.0), math.pi / 2)),
    "rec60": ("rectangle 30×60", lambda: _rectangle(30.0, 60.0)),
    "rec10": ("rectangle 10×60", lambda: _rectangle(10.0, 60.0)),
    "str40": ("hexagram, circumscribed Ø40", lambda: _hexagram(20.0)),
    "egg50": ("egg 45 wide × 52 tall", lambda: _egg(45.0, 52.0, 23.0, 48)),
    "elp40": ("ellipse 25×40", lambda: _ellipse(12.5, 20.0, 48)),
    "cre55": (
        f"crescent: Ø55 minus Ø45 offset {CRESCENT_OFFSET:g} mm",
        lambda: _crescent(55.0, 45.0, CRESCENT_OFFSET, 36, 16),
    ),
    "sem60": ("semicircle Ø60", lambda: _semicircle(60.0, 32)),
    "cyl19": ("circle Ø19.2 (reference simulation cylinder)", lambda: circle_profile("cyl19", 19.2)),
}

#: the 15 built-in objects: the 14 reference test objects, then cyl19
OBJECT_NAMES: tuple[str, ...] = tuple(_BUILTIN_SPECS)
#: the 14 objects of the reference experiments
REFERENCE_OBJECTS: tuple[str, ...] = OBJECT_NAMES[:14]
#: one-line description of each built-in
OBJECT_DESCRIPTIONS: dict[str, str] = {k: v[0] for k, v in _BUILTIN_SPECS.items()}


@lru_cache(maxsize=None)
def _builtin(name: str) -> ObjectProfile:
    made = _BUILTIN_SPECS[name][1]()
    if isinstance(made, ObjectProfile):
        return made
    return polygon_from_points(name, made)


def _looks_like_path(s: str) -> bool:
    return s.lower().endswith((".yaml", ".yml")) or "/" in s or "\\" in s


def get_object(name_or_path, source: str = "object") -> ObjectProfile:
    """A built-in object by name, or a user object from a YAML file path.

    `source` names where the value came from (e.g. a CLI flag) for errors.
    """
    if isinstance(name_or_path, ObjectProfile):
        return name_or_path
    if isinstance(name_or_path, Path):
        return load_object_yaml(name_or_path)
    s = str(name_or_path).strip()
    if s in _BUILTIN_SPECS:
        return _builtin(s)
    if _looks_like_path(s) or Path(s).is_file():
        return load_object_yaml(s)
    raise InputError(
        source,
        None,
        f"unknown object {s!r}; expected one of {', '.join(OBJECT_NAMES)} or a path to a YAML file",
    )


_YAML_KEYS = ("name", "polygon", "circle")
#: mm: the size (circle diameter, polygon width and height) of an object the hand could hold at all,
#: generously; the widest built-in object is 60 mm
OBJECT_SIZE_RANGE = (1.0, 300.0)
#: vertices of a user polygon (the outline is split into convex pieces at load)
MAX_OBJECT_VERTICES = 500


def _number(v, src: str, field: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(src, field, f"expected a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise InputError(src, field, f"expected a finite number, got {v!r}")
    return f


def load_object_yaml(path) -> ObjectProfile:
    """Read a user object (polygon or circle, mm) from a YAML file."""
    import yaml

    p = Path(path)
    src = str(p)
    if not p.is_file():
        raise InputError(src, None, "object file not found")
    try:
        data = read_yaml(p, what="object file")
    except yaml.YAMLError as e:
        raise InputError(src, None, f"YAML syntax error: {' '.join(str(e).split())}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(src, None, f"cannot read file: {e}") from None
    if not isinstance(data, dict):
        raise InputError(src, None, "expected a mapping with 'name' and one of 'polygon' or 'circle'")
    unknown = [str(k) for k in data if k not in _YAML_KEYS]
    if unknown:
        raise InputError(
            src, unknown[0], f"unknown key; expected only {', '.join(_YAML_KEYS)}"
        )

    name = data.get("name", p.stem)
    if not isinstance(name, str) or not name.strip():
        raise InputError(src, "name", f"expected a non-empty string, got {name!r}")
    name = name.strip()
    if name in _BUILTIN_SPECS:
        raise InputError(src, "name", f"{name!r} is a built-in object; choose another name")

    has_poly, has_circle = "polygon" in data, "circle" in data
    if has_poly == has_circle:
        raise InputError(
            src, "polygon/circle", "expected exactly one of 'polygon' or 'circle'" + (", not both" if has_poly else "")
        )

    if has_circle:
        c = data["circle"]
        if not isinstance(c, dict) or len(c) != 1 or next(iter(c)) not in ("diameter", "radius"):
            raise InputError(src, "circle", "expected a mapping with exactly one of 'diameter' or 'radius' (mm)")
        key = next(iter(c))
        v = _number(c[key], src, f"circle.{key}")
        lo, hi = OBJECT_SIZE_RANGE if key == "diameter" else (OBJECT_SIZE_RANGE[0] / 2, OBJECT_SIZE_RANGE[1] / 2)
        if not lo <= v <= hi:
            raise InputError(src, f"circle.{key}", f"expected a positive number in [{lo:g}, {hi:g}] (mm), got {c[key]!r}")
        return circle_profile(name, v if key == "diameter" else 2 * v)

    verts = data["polygon"]
    if not isinstance(verts, list):
        raise InputError(src, "polygon", "expected a list of [x, y] vertices (mm)")
    if len(verts) > MAX_OBJECT_VERTICES:
        raise InputError(src, "polygon", f"expected at most {MAX_OBJECT_VERTICES} vertices, got {len(verts)}")
    pts = []
    for i, v in enumerate(verts):
        if not isinstance(v, (list, tuple)) or len(v) != 2:
            raise InputError(src, f"polygon[{i}]", f"expected an [x, y] pair, got {v!r}")
        pts.append((_number(v[0], src, f"polygon[{i}][0]"), _number(v[1], src, f"polygon[{i}][1]")))
    if len(pts) < 3:
        raise InputError(src, "polygon", f"expected at least 3 vertices, got {len(pts)}")
    lo, hi = OBJECT_SIZE_RANGE
    size = float(np.max(np.ptp(np.array(pts), axis=0)))
    if not lo <= size <= hi:
        raise InputError(src, "polygon", f"expected an object {lo:g} to {hi:g} mm across (width or height), "
                                         f"got {size:g} mm")
    try:
        return polygon_from_points(name, pts)
    except ValueError as e:
        raise InputError(src, "polygon", str(e)) from None


# ------------------------------------------------------------ descriptor

#: names of `profile_descriptor`'s entries, all in mm
PROFILE_DESCRIPTOR = ("width", "height", "sqrt_area", "gyration_radius", "gyration_x", "gyration_y",
                      "min_radius", "mean_radius", "max_radius")


def _outline_moments(outline: np.ndarray) -> tuple[float, float]:
    """Second moments of area about the centroid's x and y axes (integral of y^2, of x^2), mm^4."""
    x, y = outline[:, 0], outline[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    i_xx = float(((y * y + y * yn + yn * yn) * cross).sum() / 12.0)
    i_yy = float(((x * x + x * xn + xn * xn) * cross).sum() / 12.0)
    return i_xx, i_yy


def _edge_distances(outline: np.ndarray, samples: int = 16) -> np.ndarray:
    """Distances from the centroid of points spread along every edge of the outline."""
    t = np.linspace(0.0, 1.0, samples, endpoint=False)[None, :, None]
    a, b = outline[:, None, :], np.roll(outline, -1, axis=0)[:, None, :]
    pts = (a + t * (b - a)).reshape(-1, 2)
    return np.hypot(pts[:, 0], pts[:, 1])


def profile_descriptor(obj) -> np.ndarray:
    """A few numbers (mm, `PROFILE_DESCRIPTOR`) that describe an object's profile to a model.

    Bounding-box width and height, the square root of the area, the radii of
    gyration (polar, about the x axis's direction spread along x, and along y),
    and the smallest, mean and largest distance of the outline from the
    centroid. Every entry is a length, unchanged by mirroring the object left
    to right (as `training.mirror_augment` mirrors the data), and the same
    for a circle whatever its polygon approximation: a circle's entries are
    exact. `obj` is anything `get_object` takes.
    """
    p = get_object(obj)
    area = p.area
    if p.radius is not None:
        r = float(p.radius)
        return np.array([2 * r, 2 * r, math.sqrt(area), r / math.sqrt(2.0), r / 2.0, r / 2.0, r, r, r])
    i_xx, i_yy = _outline_moments(p.outline)
    width, height = p.extent
    d = _edge_distances(p.outline)
    return np.array([width, height, math.sqrt(area), math.sqrt((i_xx + i_yy) / area),
                     math.sqrt(i_yy / area), math.sqrt(i_xx / area), float(d.min()), float(d.mean()),
                     float(d.max())])
