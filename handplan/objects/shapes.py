"""The built-in test objects as exact 2D profiles (mm).

Each profile's origin is its area centroid and angle 0 is the pose drawn
here. Convention: elongated objects stand along +y, so a "W×H" size means
W along x and H along y.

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
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from handplan.objects.profiles import ObjectProfile, circle_profile, polygon_from_points

#: cre55: shift (mm) of the Ø45 inner disc's centre from the Ø55 outer disc's
CRESCENT_OFFSET = 10.0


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
def builtin_object(name: str) -> ObjectProfile:
    """The built-in object `name` (one of `OBJECT_NAMES`), built once."""
    made = _BUILTIN_SPECS[name][1]()
    if isinstance(made, ObjectProfile):
        return made
    return polygon_from_points(name, made)
