"""User objects read from YAML (mm, any orientation, re-centred on the
centroid; clockwise input is reversed)::

    name: peg_l
    polygon: [[0,0],[40,0],[40,10],[10,10],[10,30],[0,30]]
    # or
    circle: {diameter: 25}      # or {radius: 12.5}
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from handplan.errors import InputError
from handplan.objects.profiles import ObjectProfile, circle_profile, polygon_from_points
from handplan.objects.shapes import OBJECT_NAMES
from handplan.yamlfile import read_yaml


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
    if name in OBJECT_NAMES:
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
