"""Hand parameters of the planar hands (the Model T42, the Model-O): presets and user YAML files.

A hand has d >= 2 fingers (`fingers`), each on one side of the palm (`finger_sides`: -1 the -x
side, +1 the +x side, both sides used) and each pulled by one actuator (`actuator_fingers`:
actuator k drives finger `actuator_fingers[k]`). The defaults are the T42's: finger 0 on -x,
finger 1 on +x, actuator 1 on the +x finger.

Units inside the simulator are mm, kg and s, so forces are in mN and torques in
mN·mm. The YAML files use the same units; every field is documented in
`handplan/presets/blue.yaml`. Every number must be finite and inside its
field's range (`HAND_RANGES`, `FINGER_RANGES`); a hand whose grasp keeps
failing is reported by `cannot_hold`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import yaml

from handplan.outputs import atomic_write
from handplan.errors import InputError, shown
from handplan.layout import MAX_FINGERS
from handplan.yamlfile import load_yaml, read_yaml

PRESETS = ("blue", "red", "model_o")


@dataclass(frozen=True)
class FingerParams:
    """One finger: two links, two spring joints, one tendon."""

    proximal_length: float = 62.5  # mm
    distal_length: float = 48.0  # mm
    link_width: float = 14.0  # mm
    link_mass: tuple[float, float] = (0.015, 0.010)  # kg
    stiffness: tuple[float, float] = (15000.0, 30000.0)  # mN·mm/rad, proximal and distal joint
    damping: tuple[float, float] = (1500.0, 1000.0)  # mN·mm·s/rad
    rest_angles: tuple[float, float] = (-0.15, 0.0)  # rad; negative proximal = splayed outward
    joint_limits: tuple[tuple[float, float], tuple[float, float]] = ((-0.4, 1.7), (-0.05, 1.6))  # rad
    tendon_radii: tuple[float, float] = (10.0, 5.0)  # mm: the tendon's moment arm at each joint (R)
    tendon_gain: float = 2000.0  # mN per mm of tendon stretch (Q)
    pad_friction: float = 1.2
    spool: float = 1.0  # this finger's tendon pull per actuator travel, relative to the hand's (spool radius)
    tendon_friction: float = 0.0  # mN: friction of the tendon in its guides; servo and finger forces differ by up to this


@dataclass(frozen=True)
class HandParams:
    name: str = "blue"
    base_separation: float = 62.0  # mm between the proximal joint axes
    palm_center: tuple[float, float] = (30.0, 25.0)  # hand-frame position of the palm centre (mm)
    fingers: tuple[FingerParams, ...] = (FingerParams(), FingerParams())  # the T42's: (-x finger, +x finger)
    finger_sides: tuple[float, ...] = (-1.0, 1.0)  # per finger: the palm side of its base (-1: -x, +1: +x)
    actuator_fingers: tuple[int, ...] = (1, 0)  # actuator k pulls finger actuator_fingers[k]
    actuator_travel: float = 40.0  # mm of tendon pulled over the normalized actuator range [0, 1]
    unit_angle: float = 3.5e-4  # λ: normalized actuator move per unit action per step
    open_angle: float = 0.3  # normalized actuator angle of the open hand (tendons just taut)
    actuator_limits: tuple[float, float] = (0.02, 0.9)  # normalized angle; outside it the hand stops
    load_scale: float = 0.025  # servo load units per mN of tendon force
    max_load: float = 280.0  # a move above this load is a failure
    grasp_load: float = 100.0  # the grasp routine closes each actuator until |load| reaches this
    grasp_height: float = 81.0  # mm above the palm centre where the object is offered for a grasp
    object_density: float = 4.0e-5  # kg per mm² of profile area
    object_friction: float = 0.9
    gravity: tuple[float, float] = (0.0, 9810.0)  # mm/s² in the hand frame (+y: out of the hand)
    substeps: int = 20  # physics steps per 10 Hz control step
    solver_iterations: int = 15
    drop_no_contact_steps: int = 3  # control steps without contact on a finger before "dropped"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def n_fingers(self) -> int:
        """d: the number of fingers, of actuators, of loads and of action entries."""
        return len(self.fingers)


_FINGER_FIELDS = {f.name for f in dataclasses.fields(FingerParams)}
_HAND_FIELDS = {f.name for f in dataclasses.fields(HandParams)}

#: (low, high, unit) of every number, inclusive; for pairs, of each entry. Far wider than any
#: printed T42 and every hand `handplan calibrate` can write (see handplan/calibration/parameters.py),
#: narrow enough that the physics stays finite and every step ends
FINGER_RANGES: dict[str, tuple[float, float, str]] = {
    "proximal_length": (5.0, 500.0, "mm"),
    "distal_length": (5.0, 500.0, "mm"),
    "link_width": (1.0, 100.0, "mm"),
    "link_mass": (1e-4, 10.0, "kg"),
    "stiffness": (10.0, 1e7, "mN·mm/rad"),
    "damping": (0.0, 1e6, "mN·mm·s/rad"),
    "rest_angles": (-math.pi, math.pi, "rad"),
    "joint_limits": (-math.pi, math.pi, "rad"),
    "tendon_radii": (0.1, 100.0, "mm"),
    "tendon_gain": (1.0, 1e6, "mN/mm"),
    "pad_friction": (0.01, 10.0, "friction coefficient"),
    "spool": (0.01, 100.0, "relative pull"),
    "tendon_friction": (0.0, 1e5, "mN"),
}
HAND_RANGES: dict[str, tuple[float, float, str]] = {
    "base_separation": (10.0, 300.0, "mm"),
    "palm_center": (-1000.0, 1000.0, "mm"),
    "actuator_travel": (1.0, 1000.0, "mm"),
    "unit_angle": (1e-6, 0.1, "normalized move per unit action"),
    "open_angle": (0.0, 1.0, "normalized angle"),
    "actuator_limits": (0.0, 1.0, "normalized angle"),
    "load_scale": (1e-6, 10.0, "load units per mN"),
    "max_load": (1.0, 1e5, "servo load units"),
    "grasp_load": (0.1, 1e5, "servo load units"),
    "grasp_height": (1.0, 500.0, "mm"),
    "object_density": (1e-7, 1e-2, "kg/mm²"),
    "object_friction": (0.0, 10.0, "friction coefficient"),
    "gravity": (-1e5, 1e5, "mm/s²"),
    "substeps": (1, 500, "physics steps per control step"),
    "solver_iterations": (1, 500, "iterations"),
    "drop_no_contact_steps": (1, 1000, "control steps"),
}


def _in_range(value, lo, hi, unit, source, path, integer=False):
    """A number (an integer where `integer`) inside [lo, hi], else InputError naming the range."""
    what = "an integer" if integer else "a number"
    expected = f"expected {what} in [{lo:g}, {hi:g}] ({unit})"
    if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
        raise InputError(source, path, f"{expected}, got {shown(value, 40)}")
    if not (math.isfinite(value) and lo <= value <= hi):
        raise InputError(source, path, f"{expected}, got {shown(value, 40)}")
    return int(value) if integer else float(value)


def _values(value, source, path, shape, bounds):
    """Nested lists of numbers of `shape` (tuple of lengths) as tuples of floats, each inside `bounds`."""
    if not isinstance(value, (list, tuple)) or len(value) != shape[0]:
        dims = "x".join(str(n) for n in shape)
        raise InputError(source, path, f"expected a {dims} list of numbers, got {shown(value, 40)}")
    if len(shape) == 1:
        return tuple(_in_range(v, *bounds, source, f"{path}[{i}]") for i, v in enumerate(value))
    return tuple(_values(v, source, f"{path}[{i}]", shape[1:], bounds) for i, v in enumerate(value))


def _finger_from_dict(data: dict, source: str, prefix: str, base: FingerParams) -> FingerParams:
    if not isinstance(data, dict):
        raise InputError(source, prefix, f"expected a mapping, got {type(data).__name__}")
    unknown = sorted(str(k) for k in data if k not in _FINGER_FIELDS)
    if unknown:
        raise InputError(source, f"{prefix}.{unknown[0]}",
                         f"unknown key; expected one of {', '.join(sorted(_FINGER_FIELDS))}")
    values = {}
    for key, value in data.items():
        path = f"{prefix}.{key}"
        default = getattr(base, key)
        bounds = FINGER_RANGES[key]
        if key == "joint_limits":
            values[key] = _values(value, source, path, (2, 2), bounds)
        elif isinstance(default, tuple):
            values[key] = _values(value, source, path, (len(default),), bounds)
        else:
            values[key] = _in_range(value, *bounds, source, path)
    finger = dataclasses.replace(base, **values)
    _check_finger(finger, source, prefix)
    return finger


def _check_finger(f: FingerParams, source: str, prefix: str) -> None:
    for (lo, hi), name in zip(f.joint_limits, ("proximal", "distal")):
        if not lo < hi:
            raise InputError(source, f"{prefix}.joint_limits", f"{name} limits must be [low, high] with low < high")


def hand_from_dict(data: dict, source: str = "<hand>") -> HandParams:
    """Build HandParams from a mapping; missing keys take the blue preset's values.

    `finger` applies to every finger, `fingers: [{...}, {...}, ...]` sets them one by one
    (the T42's -x finger first); a hand of other than two fingers also names each finger's
    palm side (`finger_sides`) and each actuator's finger (`actuator_fingers`). Every number
    must lie in its field's range (`HAND_RANGES`, `FINGER_RANGES`).
    """
    if not isinstance(data, dict):
        raise InputError(source, None, "expected a YAML mapping of hand parameters")
    base = HandParams()
    allowed = _HAND_FIELDS | {"finger"}
    unknown = sorted(str(k) for k in data if k not in allowed)
    if unknown:
        raise InputError(source, unknown[0], f"unknown key; expected one of {', '.join(sorted(allowed))}")
    values: dict = {}
    count = len(base.fingers)
    if "fingers" in data:
        raw = data["fingers"]
        if not isinstance(raw, list) or not 2 <= len(raw) <= MAX_FINGERS:
            raise InputError(source, "fingers", f"expected a list of 2 to {MAX_FINGERS} finger mappings "
                                                "(the T42's: -x finger, +x finger)")
        count = len(raw)
    elif isinstance(data.get("finger_sides"), list):
        count = len(data["finger_sides"])
    fingers = [base.fingers[min(i, len(base.fingers) - 1)] for i in range(count)]
    if "finger" in data:
        common = _finger_from_dict(data["finger"], source, "finger", base.fingers[0])
        fingers = [common] * count
    if "fingers" in data:
        fingers = [_finger_from_dict(r, source, f"fingers[{i}]", fingers[i]) for i, r in enumerate(data["fingers"])]
    values["fingers"] = tuple(fingers)
    for key, value in data.items():
        if key in ("finger", "fingers"):
            continue
        default = getattr(base, key)
        if key == "name":
            if not isinstance(value, str) or not value.strip():
                raise InputError(source, key, "expected a non-empty string")
            values[key] = value
        elif key == "finger_sides":
            values[key] = _sides(value, source, count)
        elif key == "actuator_fingers":
            values[key] = _actuator_fingers(value, source, count)
        elif isinstance(default, tuple):
            values[key] = _values(value, source, key, (len(default),), HAND_RANGES[key])
        else:
            values[key] = _in_range(value, *HAND_RANGES[key], source, key, integer=isinstance(default, int))
    hand = dataclasses.replace(base, **values)
    _check_hand(hand, source)
    return hand


def _sides(value, source: str, count: int) -> tuple[float, ...]:
    """Each finger's palm side, -1 or +1, both sides used."""
    if not isinstance(value, list) or len(value) != count or \
            any(isinstance(v, bool) or v not in (-1, 1) for v in value):
        raise InputError(source, "finger_sides", f"expected a list of {count} sides, each -1 (the -x side of the "
                                                 f"palm) or 1 (+x), got {shown(value, 40)}")
    if len(set(value)) < 2:
        raise InputError(source, "finger_sides", "expected fingers on both sides of the palm (an object is held "
                                                 "between them)")
    return tuple(float(v) for v in value)


def _actuator_fingers(value, source: str, count: int) -> tuple[int, ...]:
    """Actuator k's finger, each finger pulled by one actuator."""
    if not isinstance(value, list) or sorted(value) != list(range(count)) or \
            any(isinstance(v, bool) or not isinstance(v, int) for v in value):
        raise InputError(source, "actuator_fingers", f"expected a list of the finger indices 0..{count - 1}, each "
                                                     f"once (actuator k pulls the finger at entry k), got "
                                                     f"{shown(value, 40)}")
    return tuple(value)


def _check_hand(h: HandParams, source: str) -> None:
    for key in ("finger_sides", "actuator_fingers"):
        if len(getattr(h, key)) != h.n_fingers:
            raise InputError(source, key, f"expected {h.n_fingers} entries, one per finger (the hand has "
                                          f"{h.n_fingers} fingers)")
    lo, hi = h.actuator_limits
    if not lo < hi:
        raise InputError(source, "actuator_limits", "expected [low, high] with 0 <= low < high <= 1")
    if not lo < h.open_angle < hi:
        raise InputError(source, "open_angle", f"expected a value inside actuator_limits {list(h.actuator_limits)}")
    if h.grasp_load >= h.max_load:
        raise InputError(source, "grasp_load", f"must be below max_load ({h.max_load})")


#: what a failed grasp says about the hand: the failure, and the fields most likely at fault
_GRASP_FAILURES = {
    "dropped": ("the object slipped out", ("grasp_load", "finger.tendon_gain", "finger.pad_friction",
                                           "object_friction", "grasp_height", "base_separation", "gravity")),
    "actuator_limit": ("the fingers closed to the actuator limit before reaching the grasp load",
                       ("grasp_load", "actuator_limits", "open_angle", "actuator_travel", "finger.spool",
                        "load_scale", "finger.tendon_gain")),
    "overload": ("the load passed max_load while closing",
                 ("max_load", "grasp_load", "load_scale", "finger.stiffness", "finger.tendon_gain")),
}


def changed_fields(hand: HandParams, reference: HandParams) -> list[str]:
    """The fields (`finger.` ones named once for every finger) where `hand` differs from `reference`."""
    if hand.n_fingers != reference.n_fingers:
        return [f.name for f in dataclasses.fields(HandParams) if f.name != "name"]
    out = [f.name for f in dataclasses.fields(HandParams)
           if f.name not in ("name", "fingers") and getattr(hand, f.name) != getattr(reference, f.name)]
    for f in dataclasses.fields(FingerParams):
        if any(getattr(a, f.name) != getattr(b, f.name) for a, b in zip(hand.fingers, reference.fingers)):
            out.append(f"finger.{f.name}")
    return out


def two_finger_hand(spec, flag: str, what: str) -> HandParams:
    """The hand `spec` names, or a one-line InputError on `flag` if it has other than two fingers: `what`
    (a tool) works with the T42 only so far."""
    hand = load_hand(spec)
    if hand.n_fingers != 2:
        raise InputError(flag, None, f"{hand.name} has {hand.n_fingers} fingers: {what} works with the two-finger "
                                     "T42 so far")
    return hand


def cannot_hold(spec, obj: str, reason: str | None, tries: int) -> InputError:
    """The error for a hand whose grasp keeps failing: its parameters cannot hold the object.

    Names the hand file, how the grasp failed, the fields most likely at
    fault, and those that differ from the nearest preset.
    """
    hand = load_hand(spec)
    what, suspects = _GRASP_FAILURES.get(reason or "", ("the grasp failed", ()))
    # a partial file starts from the built-in defaults; a full one most likely from a preset
    references = [(f"the {p} preset", load_hand(p)) for p in PRESETS] + [("the defaults", HandParams())]
    label, nearest = min(references, key=lambda r: len(changed_fields(hand, r[1])))
    changed = changed_fields(hand, nearest)
    likely = [f for f in suspects if f in changed] or list(suspects)
    source = f"hand {spec}" if spec in PRESETS else spec if isinstance(spec, (str, Path)) else "hand parameters"
    text = (f"the hand parameters cannot hold {obj}: {tries} grasp{'s' if tries > 1 else ''} in a row failed "
            f"({reason or 'failed'}: {what})")
    if likely:
        text += f"; check {', '.join(likely)}"
    if changed:
        listed = ", ".join(changed[:8]) + (", ..." if len(changed) > 8 else "")
        text += f" (changed from {label}: {listed})"
    return InputError(str(source), None, text)


def load_hand(spec: str | Path | dict | HandParams | None = None) -> HandParams:
    """A preset name (`blue`, `red`, `model_o`), a YAML file path, a mapping, or HandParams (None: blue)."""
    if spec is None:
        spec = "blue"
    if isinstance(spec, HandParams):
        return spec
    if isinstance(spec, dict):
        return hand_from_dict(spec)
    text_spec = str(spec)
    if text_spec in PRESETS:
        return _preset(text_spec)
    path = Path(text_spec)
    if not path.suffix and not path.exists():
        raise InputError("hand", None, f"unknown hand {text_spec!r}; expected a preset ({', '.join(PRESETS)}) or a YAML file")
    if not path.is_file():
        raise InputError(path, None, "hand file not found")
    try:
        data = read_yaml(path, what="hand file")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, None, f"cannot read the hand file: {getattr(exc, 'strerror', None) or exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark else None
        raise InputError(path, where, "not valid YAML") from None
    return hand_from_dict(data, str(path))


@functools.cache
def _preset(name: str) -> HandParams:
    """A preset, read once per process: parsing its YAML took most of a new planar hand's time
    (a collection makes one per episode). HandParams are frozen, so one object serves all."""
    text = resources.files("handplan").joinpath("presets", f"{name}.yaml").read_text()
    return hand_from_dict(load_yaml(text), f"preset {name}")


def save_hand(hand: HandParams, path: str | Path) -> None:
    data = hand.to_dict()

    def plain(v):
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    data = plain(data)
    data.pop("fingers")
    data["fingers"] = [plain(dataclasses.asdict(f)) for f in hand.fingers]
    text = yaml.safe_dump(data, sort_keys=False)
    atomic_write(path, lambda f: f.write(text.encode("utf-8")))  # replaces a symlink, never writes through it


__all__ = ["FingerParams", "HandParams", "PRESETS", "HAND_RANGES", "FINGER_RANGES", "hand_from_dict", "load_hand",
           "save_hand", "changed_fields", "cannot_hold", "two_finger_hand"]
