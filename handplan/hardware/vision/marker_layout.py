"""The ArUco marker layout of the hand: which markers exist, their sizes and heights, where the hand frame sits.

A marker layout YAML (every key optional)::

    dictionary: DICT_4X4_50
    base:   {id: 0, size: 40.0, height: 0.0}
    object: {id: 1, size: 20.0, height: 0.0}
    fingers: {ids: [2, 3, 4, 5], size: 12.0, height: 0.0}   # or a list of four {id, size, height, offset}
    base_pose: [30.0, -15.0, 0.0]      # base marker centre (mm) and x-axis angle (rad) in the hand frame
    object_marker: [0.0, 0.0, 0.0]     # object marker centre (mm) and angle (rad) in the object frame
    max_jump_mm: 10.0                  # per frame, object and finger markers
    max_jump_rad: 0.35                 # per frame, object angle
    max_base_jump_mm: 5.0              # per frame, base marker relative to the camera
    max_misfit_px: 1.5                 # a marker this far off the joint fit is left out

A hand of d fingers has 2d finger markers, f1..f(2d): the proximal links' in
finger order, then the distal links' (`handplan.layout`), so `fingers` lists
2d of them (`MarkerLayout.for_fingers(d)` is the default of d fingers). A
finger marker may sit away from the link point its columns report, on a tab
fixed to the link: its `offset` [dx, dy] (mm) is where the marker's centre is
from that point, in the marker's own axes (its y axis along the link towards
the fingertip, its x axis across it, towards +x on an upright -x finger); the
tracker reports the point, centre - Rot(marker angle)·offset.

The Model-O's default (`for_fingers(3)`): in the plane its two -x fingers, the
front (finger 1: f1, f4) and the back one (finger 3: f3, f6), lie almost on
one another, so markers on both links would coincide and the front finger
would hide the back one's. The front finger and the thumb (f2, f5) carry
theirs on the links as the T42 does (proximal at 0.7 of the link, distal at
0.25); the back finger's stand on tabs 16 mm outward of its links (clear of
the front finger's outline when the two are aligned) and at other places
along them: 25 mm towards the palm for the proximal marker, 24 mm towards the
fingertip for the distal one. Both fingers turn about one base, so the two
proximal markers stay at least 25 mm apart however the fingers flex, and the
distal ones apart unless the two fingers are flexed very differently.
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

#: the T42's finger markers (a hand of d fingers has f1..f(2d): `MarkerLayout.finger_names`)
FINGER_NAMES = ("f1", "f2", "f3", "f4")
MARKER_NAMES = ("base", "object") + FINGER_NAMES
#: the Model-O's back finger (finger 3): its markers' offsets from its links' marker points (proximal, distal)
MODEL_O_BACK_OFFSETS = ((-16.0, -25.0), (-16.0, 24.0))


@dataclass(frozen=True)
class MarkerSpec:
    id: int
    #: side of the black square, mm
    size: float
    #: height of the marker's plane above the base marker's, mm (towards the camera)
    height: float = 0.0
    #: where the marker's centre is from the point its columns report, mm, in the marker's own axes (a finger
    #: marker on a tab; see the module docstring)
    offset: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class MarkerLayout:
    """Which markers exist, how big they are and where the hand frame sits."""

    dictionary: str = "DICT_4X4_50"
    base: MarkerSpec = MarkerSpec(0, 40.0)
    object: MarkerSpec = MarkerSpec(1, 20.0)
    #: f1..f(2d), the proximal links' then the distal links' (the T42's f1..f4: -x proximal, +x proximal,
    #: -x distal, +x distal)
    fingers: tuple[MarkerSpec, ...] = (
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

    @classmethod
    def for_fingers(cls, fingers: int) -> "MarkerLayout":
        """The default layout of a hand of `fingers` fingers: ids 2.. for f1..f(2d), 12 mm; the T42's for 2,
        the Model-O's for 3 (its back finger's markers on tabs, `MODEL_O_BACK_OFFSETS`)."""
        if fingers == 2:
            return cls()
        specs = [MarkerSpec(2 + k, 12.0) for k in range(2 * fingers)]
        if fingers == 3:
            for part, offset in enumerate(MODEL_O_BACK_OFFSETS):
                k = part * 3 + 2
                specs[k] = replace(specs[k], offset=offset)
        return cls(fingers=tuple(specs))

    @property
    def n_fingers(self) -> int:
        return len(self.fingers) // 2

    @property
    def finger_names(self) -> tuple[str, ...]:
        """f1..f(2d)."""
        return FINGER_NAMES if len(self.fingers) == 4 else tuple(f"f{k + 1}" for k in range(len(self.fingers)))

    @property
    def names(self) -> tuple[str, ...]:
        """Every marker: base, object, f1..f(2d)."""
        return ("base", "object") + self.finger_names

    @property
    def width(self) -> int:
        """The row columns a tracker of this layout fills: x, y, angle and two per finger marker."""
        return 3 + 2 * len(self.fingers)

    def spec(self, name: str) -> MarkerSpec:
        if name == "base":
            return self.base
        if name == "object":
            return self.object
        return self.fingers[self.finger_names.index(name)]

    def ids(self) -> dict[str, int]:
        return {name: self.spec(name).id for name in self.names}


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
    if len(layout.fingers) < 4 or len(layout.fingers) % 2:
        raise InputError(source, "fingers", f"expected two markers per finger (f1..f4, f1..f6, ...), got "
                                            f"{len(layout.fingers)}")
    seen: dict[int, str] = {}
    for name in layout.names:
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
        if len(spec.offset) != 2 or not all(math.isfinite(v) for v in spec.offset):
            raise InputError(source, f"{name}.offset", f"must be [dx, dy] in mm, got {spec.offset!r}")
    for key in ("max_jump_mm", "max_jump_rad", "max_base_jump_mm", "max_misfit_px"):
        value = getattr(layout, key)
        if not value > 0:
            raise InputError(source, key, f"must be positive, got {value}")
    return layout


def load_marker_layout(path: str | Path, fingers: int = 2) -> MarkerLayout:
    """Read a marker layout YAML (see the module docstring; keys it leaves out are those of the default of
    `fingers` fingers); unknown keys are errors."""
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
    return layout_from_dict(data, src, fingers)


def layout_from_dict(data: dict, source: str = "marker layout", fingers: int = 2) -> MarkerLayout:
    default = MarkerLayout.for_fingers(fingers)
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
    allowed = ("id", "size", "height") + (("offset",) if key.startswith("fingers") else ())
    unknown = sorted(set(value) - set(allowed))
    if unknown:
        raise InputError(source, f"{key}.{unknown[0]}", f"unknown key; expected {', '.join(allowed)}")
    offset = default.offset
    if "offset" in value:
        raw = value["offset"]
        if not (isinstance(raw, (list, tuple)) and len(raw) == 2):
            raise InputError(source, f"{key}.offset", f"expected [dx_mm, dy_mm], got {raw!r}")
        offset = tuple(_float(v, source, f"{key}.offset") for v in raw)
    return MarkerSpec(
        _int(value["id"], source, f"{key}.id") if "id" in value else default.id,
        _float(value["size"], source, f"{key}.size") if "size" in value else default.size,
        _float(value["height"], source, f"{key}.height") if "height" in value else default.height,
        offset,
    )


def _fingers_from(value, default, source):
    n = len(default)
    count = "four" if n == 4 else str(n)
    names = f"f1..f{n}"
    if isinstance(value, list):
        if len(value) != n:
            raise InputError(source, "fingers", f"expected {count} markers ({names}), got {len(value)}")
        return tuple(_spec_from(v, d, source, f"fingers[{i}]") for i, (v, d) in enumerate(zip(value, default)))
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"ids", "size", "height"})
        if unknown:
            raise InputError(source, f"fingers.{unknown[0]}", "unknown key; expected ids, size, height")
        ids = value.get("ids", [d.id for d in default])
        if not (isinstance(ids, list) and len(ids) == n):
            raise InputError(source, "fingers.ids", f"expected {count} ids ({names}), got {ids!r}")
        size = _float(value["size"], source, "fingers.size") if "size" in value else default[0].size
        height = _float(value["height"], source, "fingers.height") if "height" in value else default[0].height
        return tuple(MarkerSpec(_int(i, source, "fingers.ids"), size, height, d.offset) for i, d in zip(ids, default))
    raise InputError(source, "fingers", f"expected {{ids, size, height}} or a list of {count} markers, got {value!r}")


def square_corners(size: float) -> np.ndarray:
    """(4, 2) a marker's corners in its own frame (mm), in ArUco's order:
    top-left, top-right, bottom-right, bottom-left (x right, y up)."""
    h = size / 2.0
    return np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
