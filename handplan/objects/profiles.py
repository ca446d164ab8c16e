"""`ObjectProfile`: a rigid planar object in its own frame, and its two constructors.

Every profile is expressed in the object frame: the origin is the area
centroid (what the tracker reports as the object centre) and angle 0 is the
pose drawn. Circles also carry a 64-vertex outline so collision code can
treat every object alike; their pymunk shape is a true `Circle` of
`radius`, and `area` and `contains` use the exact circle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from handplan.objects.polygons import (
    convex_decomposition,
    drop_collinear,
    is_simple,
    largest_span,
    polygon_area,
    polygon_centroid,
)

#: vertices of the polygon outline given to circular objects
CIRCLE_VERTICES = 64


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
    if np.linalg.svd(centred, compute_uv=False)[-1] <= tol * largest_span(p):
        raise ValueError("polygon has zero area")
    if not is_simple(p, tol):
        raise ValueError("polygon is self-intersecting")
    a = polygon_area(p)
    if abs(a) <= tol * largest_span(p) ** 2:
        raise ValueError("polygon has zero area")
    if a < 0:
        p = p[::-1]
    p = drop_collinear(p, tol)
    p = p - polygon_centroid(p)
    outline = _readonly(p)
    parts = tuple(_readonly(q) for q in convex_decomposition(outline, tol))
    return ObjectProfile(name=name, outline=outline, convex_parts=parts, radius=None, circular=False)
