"""The ArUco marker layout of the hand: which markers exist, their sizes and heights, where the hand frame sits.

A marker layout YAML (every key optional)::

    dictionary: DICT_4X4_50
    base:   {id: 0, size: 40.0, height: 0.0}
    object: {id: 1, size: 20.0, height: 0.0}
    fingers: {ids: [2, 3, 4, 5], size: 12.0, height: 0.0}   # or a list of four {id, size, height}
    base_pose: [30.0, -15.0, 0.0]      # base marker centre (mm) and x-axis angle (rad) in the hand frame
    object_marker: [0.0, 0.0, 0.0]     # object marker centre (mm) and angle (rad) in the object frame
    max_jump_mm: 10.0                  # per frame, object and finger markers
    max_jump_rad: 0.35                 # per frame, object angle
    max_base_jump_mm: 5.0              # per frame, base marker relative to the camera
    max_misfit_px: 1.5                 # a marker this far off the joint fit is left out
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import yaml

from handplan.errors import InputError
from handplan.hardware.vision.camera import import_cv2
from handplan.yamlfile import read_yaml

FINGER_NAMES = ("f1", "f2", "f3", "f4")
MARKER_NAMES = ("base", "object") + FINGER_NAMES


@dataclass(frozen=True)
class MarkerSpec:
    id: int
    #: side of the black square, mm
    size: float
    #: height of the marker's plane above the base marker's, mm (towards the camera)
    height: float = 0.0


@dataclass(frozen=True)
class MarkerLayout:
    """Which markers exist, how big they are and where the hand frame sits."""

    dictionary: str = "DICT_4X4_50"
    base: MarkerSpec = MarkerSpec(0, 40.0)
    object: MarkerSpec = MarkerSpec(1, 20.0)
    #: f1..f4: -x proximal, +x proximal, -x distal, +x distal
    fingers: tuple[MarkerSpec, MarkerSpec, MarkerSpec, MarkerSpec] = (
        MarkerSpec(2, 12.0), MarkerSpec(3, 12.0), MarkerSpec(4, 12.0), MarkerSpec(5, 12.0))
    #: base marker centre (mm) and x-axis angle (rad) in the hand frame
    base_pose: tuple[float, float, float] = (30.0, -15.0, 0.0)
    #: object marker centre (mm) and angle (rad) in the object frame
    object_marker: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_jump_mm: float = 10.0
    max_jump_rad: float = 0.35
    max_base_jump_mm: float = 5.0
    #: a marker with a corner this far (px) from the joint fit of all markers is left out
    max_misfit_px: float = 1.5

    def spec(self, name: str) -> MarkerSpec:
        if name == "base":
            return self.base
        if name == "object":
            return self.object
        return self.fingers[FINGER_NAMES.index(name)]

    def ids(self) -> dict[str, int]:
        return {name: self.spec(name).id for name in MARKER_NAMES}


def aruco_dictionary(name: str, source: str = "marker layout"):
    """The OpenCV ArUco dictionary of that name (DICT_4X4_50, ...)."""
    cv2 = import_cv2()
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        known = ", ".join(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n.upper() == n)
        raise InputError(source, "dictionary", f"unknown ArUco dictionary {name!r}; expected one of {known}")
    return cv2.aruco.getPredefinedDictionary(code)


def validate_layout(layout: MarkerLayout, source: str = "marker layout") -> MarkerLayout:
    """Check ids (distinct, in the dictionary), sizes and thresholds; returns the layout."""
    dictionary = aruco_dictionary(layout.dictionary, source)
    count = dictionary.bytesList.shape[0]
    seen: dict[int, str] = {}
    for name in MARKER_NAMES:
        spec = layout.spec(name)
        if not (0 <= spec.id < count):
            raise InputError(source, f"{name}.id", f"{layout.dictionary} has ids 0..{count - 1}, got {spec.id}")
        if spec.id in seen:
            raise InputError(source, f"{name}.id", f"id {spec.id} is already the {seen[spec.id]} marker's")
        seen[spec.id] = name
        if not (spec.size > 0 and math.isfinite(spec.size)):
            raise InputError(source, f"{name}.size", f"must be a positive size in mm, got {spec.size}")
        if not math.isfinite(spec.height):
            raise InputError(source, f"{name}.height", f"must be a finite height in mm, got {spec.height}")
    for key in ("max_jump_mm", "max_jump_rad", "max_base_jump_mm", "max_misfit_px"):
        value = getattr(layout, key)
        if not value > 0:
            raise InputError(source, key, f"must be positive, got {value}")
    return layout


def load_marker_layout(path: str | Path) -> MarkerLayout:
    """Read a marker layout YAML (see the module docstring); unknown keys are errors."""
    src = str(path)
    path = Path(path)
    if not path.is_file():
        raise InputError(src, None, "marker layout file not found")
    try:
        data = read_yaml(path, what="marker layout file") or {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise InputError(src, None, f"cannot read the marker layout ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise InputError(src, None, "expected a mapping of layout keys")
    return layout_from_dict(data, src)


def layout_from_dict(data: dict, source: str = "marker layout") -> MarkerLayout:
    default = MarkerLayout()
    known = {"dictionary", "base", "object", "fingers", "base_pose", "object_marker",
             "max_jump_mm", "max_jump_rad", "max_base_jump_mm", "max_misfit_px"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise InputError(source, unknown[0], f"unknown key; expected one of {', '.join(sorted(known))}")
    kw: dict = {}
    if "dictionary" in data:
        if not isinstance(data["dictionary"], str):
            raise InputError(source, "dictionary", f"expected a name like DICT_4X4_50, got {data['dictionary']!r}")
        kw["dictionary"] = data["dictionary"]
    for name in ("base", "object"):
        if name in data:
            kw[name] = _spec_from(data[name], getattr(default, name), source, name)
    if "fingers" in data:
        kw["fingers"] = _fingers_from(data["fingers"], default.fingers, source)
    for key in ("base_pose", "object_marker"):
        if key in data:
            kw[key] = _triple(data[key], source, key)
    for key in ("max_jump_mm", "max_jump_rad", "max_base_jump_mm", "max_misfit_px"):
        if key in data:
            kw[key] = _float(data[key], source, key)
    return validate_layout(replace(default, **kw), source)


def _float(value, source, key) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(source, key, f"expected a number, got {value!r}")
    return float(value)


def _int(value, source, key) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(source, key, f"expected an integer id, got {value!r}")
    return value


def _triple(value, source, key) -> tuple[float, float, float]:
    if not (isinstance(value, (list, tuple)) and len(value) == 3):
        raise InputError(source, key, f"expected [x_mm, y_mm, angle_rad], got {value!r}")
    return tuple(_float(v, source, key) for v in value)


def _spec_from(value, default: MarkerSpec, source, key) -> MarkerSpec:
    if not isinstance(value, dict):
        raise InputError(source, key, f"expected a mapping {{id, size, height}}, got {value!r}")
    unknown = sorted(set(value) - {"id", "size", "height"})
    if unknown:
        raise InputError(source, f"{key}.{unknown[0]}", "unknown key; expected id, size, height")
    return MarkerSpec(
        _int(value["id"], source, f"{key}.id") if "id" in value else default.id,
        _float(value["size"], source, f"{key}.size") if "size" in value else default.size,
        _float(value["height"], source, f"{key}.height") if "height" in value else default.height,
    )


def _fingers_from(value, default, source):
    if isinstance(value, list):
        if len(value) != 4:
            raise InputError(source, "fingers", f"expected four markers (f1..f4), got {len(value)}")
        return tuple(_spec_from(v, d, source, f"fingers[{i}]") for i, (v, d) in enumerate(zip(value, default)))
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"ids", "size", "height"})
        if unknown:
            raise InputError(source, f"fingers.{unknown[0]}", "unknown key; expected ids, size, height")
        ids = value.get("ids", [d.id for d in default])
        if not (isinstance(ids, list) and len(ids) == 4):
            raise InputError(source, "fingers.ids", f"expected four ids (f1..f4), got {ids!r}")
        size = _float(value["size"], source, "fingers.size") if "size" in value else default[0].size
        height = _float(value["height"], source, "fingers.height") if "height" in value else default[0].height
        return tuple(MarkerSpec(_int(i, source, "fingers.ids"), size, height) for i in ids)
    raise InputError(source, "fingers", f"expected {{ids, size, height}} or a list of four markers, got {value!r}")


def square_corners(size: float) -> np.ndarray:
    """(4, 2) a marker's corners in its own frame (mm), in ArUco's order:
    top-left, top-right, bottom-right, bottom-left (x right, y up)."""
    h = size / 2.0
    return np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
