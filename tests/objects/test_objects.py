"""Object profiles: exact built-in geometry, convex decomposition, user YAML."""

from __future__ import annotations

import math

import numpy as np
import pymunk
import pytest

from handplan.errors import InputError
from handplan.objects import (
    CRESCENT_OFFSET,
    OBJECT_NAMES,
    REFERENCE_OBJECTS,
    ObjectProfile,
    convex_decomposition,
    get_object,
    is_convex,
    load_object_yaml,
    polygon_area,
    polygon_centroid,
    polygon_from_points,
)


def _lens_area(R: float, r: float, d: float) -> float:
    """Area of the intersection of two discs (radii R, r; centres d apart)."""
    a1 = r * r * math.acos((d * d + r * r - R * R) / (2 * d * r))
    a2 = R * R * math.acos((d * d + R * R - r * r) / (2 * d * R))
    a3 = 0.5 * math.sqrt((-d + r + R) * (d + r - R) * (d - r + R) * (d + r + R))
    return a1 + a2 - a3


def _regular_area(n: int, R: float) -> float:
    return 0.5 * n * R * R * math.sin(2 * math.pi / n)


# hexagram of circumradius R: 12 equilateral triangles of edge R/sqrt(3)
# (6 form the inner hexagon, 6 are the points) -> 12 * sqrt(3)/4 * R^2/3 = sqrt(3) R^2
ANALYTIC_AREA = {
    "cyl30": math.pi * 15.0**2,
    "cyl35": math.pi * 17.5**2,
    "cyl45": math.pi * 22.5**2,
    "cyl19": math.pi * 9.6**2,
    "sqr30": 30.0 * 30.0,
    "poly10": _regular_area(10, 21.0),
    "poly6": _regular_area(6, 20.0),
    "tri50": math.sqrt(3) / 4 * 50.0**2,
    "rec60": 30.0 * 60.0,
    "rec10": 10.0 * 60.0,
    "str40": 12 * math.sqrt(3) / 4 * (20.0 / math.sqrt(3)) ** 2,
    # two half-ellipses with semi-axis 22.5 and heights 23 and 29
    "egg50": math.pi * 22.5 * 52.0 / 2,
    "elp40": math.pi * 12.5 * 20.0,
    "cre55": math.pi * 27.5**2 - _lens_area(27.5, 22.5, CRESCENT_OFFSET),
    "sem60": math.pi * 30.0**2 / 2,
}

# bounding box (width along x, height along y) at angle 0, mm
EXTENT = {
    "cyl30": (30, 30),
    "cyl35": (35, 35),
    "cyl45": (45, 45),
    "cyl19": (19.2, 19.2),
    "sqr30": (30, 30),
    "poly10": (42, 42 * math.sin(math.radians(72))),
    "poly6": (40, 40 * math.sqrt(3) / 2),
    "tri50": (50, 50 * math.sqrt(3) / 2),
    "rec60": (30, 60),
    "rec10": (10, 60),
    "str40": (40 * math.sqrt(3) / 2, 40),
    "egg50": (45, 52),
    "elp40": (25, 40),
    # horns end where the circles cross: y = (d^2 + R^2 - r^2) / (2d) above the outer centre
    "cre55": (55, 27.5 + (CRESCENT_OFFSET**2 + 27.5**2 - 22.5**2) / (2 * CRESCENT_OFFSET)),
    "sem60": (60, 30),
}

CONCAVE = {"str40", "cre55"}


def _point_in_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd ray casting, independent of the code under test."""
    x, y = points[:, 0][:, None], points[:, 1][:, None]
    x1, y1 = poly[:, 0][None, :], poly[:, 1][None, :]
    x2, y2 = np.roll(poly[:, 0], -1)[None, :], np.roll(poly[:, 1], -1)[None, :]
    crosses = (y1 > y) != (y2 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
    return np.sum(crosses & (x < xi), axis=1) % 2 == 1


def _reflex_count(poly: np.ndarray) -> int:
    e1 = poly - np.roll(poly, 1, axis=0)
    e2 = np.roll(poly, -1, axis=0) - poly
    return int(np.sum(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0))


def _check_decomposition(obj: ObjectProfile, rng=None):
    outline_area = polygon_area(obj.outline)
    assert outline_area > 0, "outline must be CCW"
    total = 0.0
    for part in obj.convex_parts:
        assert part.ndim == 2 and part.shape[1] == 2 and len(part) >= 3
        assert is_convex(part), part
        assert polygon_area(part) > 0
        total += polygon_area(part)
    assert total == pytest.approx(outline_area, rel=1e-9)
    # union == outline: random points agree with an independent inside test
    rng = rng or np.random.default_rng(0)
    R = obj.bounding_radius
    pts = rng.uniform(-1.1 * R, 1.1 * R, size=(4000, 2))
    ref = _point_in_polygon(pts, obj.outline)
    inside_parts = np.zeros(len(pts), dtype=bool)
    for part in obj.convex_parts:
        inside_parts |= _point_in_polygon(pts, part)
    assert np.array_equal(ref, inside_parts)


def test_names():
    assert len(OBJECT_NAMES) == 15 and len(set(OBJECT_NAMES)) == 15
    assert len(REFERENCE_OBJECTS) == 14 and "cyl19" not in REFERENCE_OBJECTS
    assert set(OBJECT_NAMES) == set(ANALYTIC_AREA) == set(EXTENT)


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_builtin_area_centroid_size(name):
    obj = get_object(name)
    assert obj.name == name
    assert obj.outline.shape[1] == 2
    assert obj.area == pytest.approx(ANALYTIC_AREA[name], rel=0.01)
    assert polygon_area(obj.outline) == pytest.approx(ANALYTIC_AREA[name], rel=0.01)
    size = max(EXTENT[name])
    assert np.linalg.norm(polygon_centroid(obj.outline)) < 1e-6 * size
    w, h = np.ptp(obj.outline, axis=0)
    assert w == pytest.approx(EXTENT[name][0], abs=1e-6)
    assert h == pytest.approx(EXTENT[name][1], abs=1e-6)
    assert obj.extent == pytest.approx(EXTENT[name], abs=1e-6)
    assert obj.bounding_radius == pytest.approx(np.max(np.linalg.norm(obj.outline, axis=1)), abs=1e-9)


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_builtin_convex_parts(name):
    obj = get_object(name)
    _check_decomposition(obj)
    if name in CONCAVE:
        assert len(obj.convex_parts) >= 2
        assert not is_convex(obj.outline)
    else:
        assert len(obj.convex_parts) == 1
        assert is_convex(obj.outline)


def test_circles():
    for name, d in [("cyl30", 30), ("cyl35", 35), ("cyl45", 45), ("cyl19", 19.2)]:
        obj = get_object(name)
        assert obj.radius == pytest.approx(d / 2) and obj.circular
        assert len(obj.outline) >= 48
        assert obj.convex_parts[0] is obj.outline
        assert np.allclose(np.linalg.norm(obj.outline, axis=1), d / 2)
    for name in OBJECT_NAMES:
        if not name.startswith("cyl"):
            obj = get_object(name)
            assert obj.radius is None and not obj.circular


def test_piece_counts_small():
    assert len(get_object("str40").convex_parts) <= 4  # big triangle + 3 points is optimal
    cre = get_object("cre55")
    # every edge of the inner (concave) arc needs its own piece; nothing beyond that
    assert len(cre.convex_parts) <= _reflex_count(cre.outline) + 1


def test_reference_geometry_details():
    # semicircle: flat side 4r/(3pi) below the centroid
    sem = get_object("sem60")
    assert sem.outline[:, 1].min() == pytest.approx(-4 * 30 / (3 * math.pi), rel=2e-3)
    # egg: widest section 4(b2-b1)/(3pi) below the centroid, pointed end up
    egg = get_object("egg50")
    widest_y = egg.outline[np.argmax(egg.outline[:, 0]), 1]
    assert widest_y == pytest.approx(-4 * (29 - 23) / (3 * math.pi), rel=5e-3)
    assert egg.outline[:, 1].max() > -egg.outline[:, 1].min()
    # crescent: horns point +y, thickest (15 mm) at the bottom
    cre = get_object("cre55")
    bottom = cre.outline[:, 1].min()
    on_axis = np.array([[0.0, bottom + 0.1], [0.0, bottom + 14.9], [0.0, bottom + 15.1]])
    assert cre.contains(on_axis).tolist() == [True, True, False]
    tri = get_object("tri50")
    assert np.argmax(tri.outline[:, 1]) == np.argmin(np.abs(tri.outline[:, 0]))


def test_transformed_and_contains():
    obj = get_object("rec60")
    placed = obj.transformed(10.0, -5.0, math.pi / 2)
    assert placed.shape == obj.outline.shape
    w, h = np.ptp(placed, axis=0)
    assert (w, h) == pytest.approx((60, 30))
    assert placed.mean(axis=0) == pytest.approx((10.0, -5.0))
    assert polygon_area(placed) == pytest.approx(1800)
    pts = np.array([[0, 0], [14.9, 29.9], [15.1, 0], [0, 30.1], [15, 30]])
    assert obj.contains(pts).tolist() == [True, True, False, False, True]
    assert bool(obj.contains(np.array([0.0, 0.0])))
    cyl = get_object("cyl30")
    assert cyl.contains(np.array([[14.99, 0], [0, 15.01]])).tolist() == [True, False]
    star = get_object("str40")
    # a point between two star points, inside the circumcircle but outside the star
    assert star.contains(np.array([[17.0 * math.cos(math.radians(60)), 17.0 * math.sin(math.radians(60))]])).tolist() == [False]
    assert star.contains(np.array([[0.0, 19.0]])).tolist() == [True]


def test_profiles_immutable_and_cached():
    obj = get_object("cre55")
    assert get_object("cre55") is obj
    with pytest.raises(ValueError):
        obj.outline[0, 0] = 1.0
    with pytest.raises(Exception):
        obj.name = "x"


def _drop_into_space(obj: ObjectProfile, steps: int = 120):
    space = pymunk.Space()
    space.gravity = (0, -9810.0)  # mm/s^2
    floor = pymunk.Segment(space.static_body, (-200, -60), (200, -60), 1.0)
    floor.friction = 0.8
    space.add(floor)
    body = pymunk.Body()
    shapes = []
    if obj.radius is not None:
        shapes.append(pymunk.Circle(body, obj.radius))
    else:
        for part in obj.convex_parts:
            poly = pymunk.Poly(body, [tuple(v) for v in part])
            # pymunk keeps every vertex: the part is strictly convex (no collinear points)
            assert len(poly.get_vertices()) == len(part)
            shapes.append(poly)
    for s in shapes:
        s.density = 1e-3
        s.friction = 0.8
    space.add(body, *shapes)
    assert body.mass > 0 and body.moment > 0
    assert body.mass == pytest.approx(1e-3 * obj.area, rel=1e-6)
    # pymunk's centre of gravity agrees with the profile's centroid (origin)
    assert np.hypot(*body.center_of_gravity) < 1e-6 * obj.bounding_radius
    for _ in range(steps):
        space.step(1 / 240)
    assert np.all(np.isfinite(body.position)) and math.isfinite(body.angle)
    assert body.position.y > -60  # resting on, not through, the floor


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_pymunk_accepts_parts(name):
    _drop_into_space(get_object(name))


# ------------------------------------------------------------------ user YAML

L_POLY = [[0, 0], [40, 0], [40, 10], [10, 10], [10, 30], [0, 30]]


def _write(tmp_path, text, name="obj.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_yaml_l_shape(tmp_path):
    p = _write(tmp_path, "name: peg_l\npolygon: [[0,0],[40,0],[40,10],[10,10],[10,30],[0,30]]\n")
    obj = load_object_yaml(p)
    assert obj.name == "peg_l" and obj.radius is None and not obj.circular
    assert obj.area == pytest.approx(40 * 10 + 10 * 20)
    assert len(obj.convex_parts) >= 2
    _check_decomposition(obj)
    assert np.linalg.norm(polygon_centroid(obj.outline)) < 1e-9
    # re-centred: original centroid (x 14.1667, y 9.1667) moved to the origin
    cx = (400 * 20 + 200 * 5) / 600
    cy = (400 * 5 + 200 * 20) / 600
    assert obj.outline.min(axis=0) == pytest.approx((-cx, -cy))
    # the same via get_object with a path string
    assert get_object(str(p)).area == pytest.approx(600)
    _drop_into_space(obj)


def test_yaml_clockwise_reversed(tmp_path):
    p = _write(tmp_path, f"name: peg_cw\npolygon: {L_POLY[::-1]}\n")
    obj = load_object_yaml(p)
    assert polygon_area(obj.outline) == pytest.approx(600)
    _check_decomposition(obj)


def test_yaml_circle_and_defaults(tmp_path):
    obj = load_object_yaml(_write(tmp_path, "circle: {diameter: 25}\n", "disc25.yaml"))
    assert obj.name == "disc25" and obj.radius == 12.5 and obj.circular
    assert obj.area == pytest.approx(math.pi * 12.5**2)
    obj = load_object_yaml(_write(tmp_path, "name: d\ncircle: {radius: 5}\n"))
    assert obj.radius == 5
    # closing vertex repeated and collinear points are tolerated
    obj = load_object_yaml(_write(tmp_path, "polygon: [[0,0],[5,0],[10,0],[10,10],[0,10],[0,0]]\n"))
    assert len(obj.outline) == 4 and obj.area == pytest.approx(100)


def test_random_star_polygons_decompose():
    rng = np.random.default_rng(3)
    for trial in range(15):
        n = int(rng.integers(5, 25))
        # one vertex per angular sector: star-shaped about the origin, hence simple
        t = (np.arange(n) + rng.uniform(0.0, 0.8, n)) * (2 * math.pi / n)
        r = rng.uniform(5, 30, n)
        pts = np.column_stack([r * np.cos(t), r * np.sin(t)])
        obj = polygon_from_points(f"star{trial}", pts)
        _check_decomposition(obj, rng)
        # Hertel–Mehlhorn bound: at most 2r + 1 pieces for r reflex vertices
        assert len(obj.convex_parts) <= 2 * _reflex_count(obj.outline) + 1


def test_convex_decomposition_function():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    assert len(convex_decomposition(sq)) == 1
    u = np.array([[0, 0], [3, 0], [3, 3], [2, 3], [2, 1], [1, 1], [1, 3], [0, 3]], dtype=float)
    parts = convex_decomposition(u)
    assert len(parts) == 3
    assert sum(polygon_area(q) for q in parts) == pytest.approx(polygon_area(u))


BAD_YAML = [
    ("syntax", "name: x\npolygon: [[0,0],[1,0]\n", None, "YAML"),
    ("unknown_key", "name: x\npolygon: [[0,0],[1,0],[0,1]]\ncolour: red\n", "colour", "unknown key"),
    ("few_vertices", "polygon: [[0,0],[1,0]]\n", "polygon", "at least 3"),
    ("non_numeric", "polygon: [[0,0],[1,abc],[0,1]]\n", "polygon[1][1]", "number"),
    ("bool_value", "polygon: [[0,0],[1,true],[0,1]]\n", "polygon[1][1]", "number"),
    ("not_pair", "polygon: [[0,0],[1,0,2],[0,1]]\n", "polygon[1]", "pair"),
    ("self_intersecting", "polygon: [[0,0],[10,10],[10,0],[0,10]]\n", "polygon", "self-intersecting"),
    ("zero_area", "polygon: [[0,0],[1,1],[2,2]]\n", "polygon", "zero area"),
    ("both", "polygon: [[0,0],[1,0],[0,1]]\ncircle: {diameter: 3}\n", "polygon/circle", "not both"),
    ("neither", "name: x\n", "polygon/circle", "exactly one"),
    ("bad_circle", "circle: {diameter: -3}\n", "circle.diameter", "positive"),
    ("circle_key", "circle: {size: 3}\n", "circle", "diameter"),
    ("not_mapping", "- 1\n- 2\n", None, "mapping"),
    ("builtin_name", "name: cyl30\ncircle: {diameter: 3}\n", "name", "built-in"),
    ("polygon_not_list", "polygon: 5\n", "polygon", "list"),
    ("huge_circle", "circle: {diameter: 1.0e+9}\n", "circle.diameter", "[1, 300]"),
    ("tiny_circle", "circle: {radius: 1.0e-9}\n", "circle.radius", "[0.5, 150]"),
    ("inf_circle", "circle: {radius: .inf}\n", "circle.radius", "finite"),
    ("huge_polygon", "polygon: [[0,0],[1.0e+6,0],[0,1.0e+6]]\n", "polygon", "1 to 300 mm across"),
    ("speck_polygon", "polygon: [[0,0],[1.0e-6,0],[0,1.0e-6]]\n", "polygon", "1 to 300 mm across"),
    ("many_vertices", "polygon: [" + ", ".join(f"[{i % 7}, {i}]" for i in range(600)) + "]\n", "polygon",
     "at most 500"),
]


@pytest.mark.parametrize("case,text,field,words", BAD_YAML, ids=[c[0] for c in BAD_YAML])
def test_yaml_errors(tmp_path, case, text, field, words):
    p = _write(tmp_path, text, f"{case}.yaml")
    with pytest.raises(InputError) as ei:
        load_object_yaml(p)
    err = ei.value
    msg = str(err)
    assert str(p) in msg and err.source == str(p)
    assert err.field == field
    if field:
        assert field in msg
    assert words.lower() in msg.lower()
    # get_object goes through the same path
    with pytest.raises(InputError):
        get_object(str(p))


def test_missing_file_and_unknown_name(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(InputError) as ei:
        get_object(str(missing))
    assert str(missing) in str(ei.value) and "not found" in str(ei.value)
    with pytest.raises(InputError) as ei:
        load_object_yaml(missing)
    assert str(missing) in str(ei.value)
    with pytest.raises(InputError) as ei:
        get_object("cyl31", source="--object")
    msg = str(ei.value)
    assert msg.startswith("--object")
    assert "cyl31" in msg
    for name in OBJECT_NAMES:
        assert name in msg
