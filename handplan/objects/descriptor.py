"""The profile descriptor: a few lengths (mm) that describe an object's profile to a model."""

from __future__ import annotations

import math

import numpy as np

from handplan.objects.lookup import get_object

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
