"""Per-hand calibration of a real hand's servo side (a YAML file): the Model T42's two servos, the
Model-O's three.

Each actuator maps its servo's encoder ticks to the normalized actuator angle
the rest of the project speaks (0 fully open, 1 fully closed; the simulator's
`phi`)::

    direction +1:  angle = (ticks - min_ticks) / (max_ticks - min_ticks)
    direction -1:  angle = (max_ticks - ticks) / (max_ticks - min_ticks)

On the T42 actuator 1 drives the +x finger, actuator 2 the -x finger (the RUM
order); on a hand of d fingers actuator k drives the finger its sim preset
(`hand`) names (`HandParams.actuator_fingers`; the Model-O's: the thumb, then
the front and back fingers of the pair), and the file has d actuators. The file also holds the hand's move offset λ (`unit_angle`: normalized move
per unit action per 10 Hz step), the open angle the hand resets to, the grasp
routine (close by `grasp_step` every `grasp_period` s until |load| reaches
`grasp_load`) and `load_per_unit`, RUM servo load units per Present Current
unit (2.69 mA) of an XM servo. `handplan hand calibrate` writes the ticks;
`handplan/presets/t42_calibration.yaml` is the default (the emulator's hand),
`model_o_calibration.yaml` the Model-O's (`default_calibration_path("model_o")`).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import yaml

from handplan.outputs import atomic_write
from handplan.errors import InputError
from handplan.hardware.safety import ANGLE_LIMITS, MAX_LOAD
from handplan.layout import MAX_FINGERS
from handplan.sim.hand_params import HandParams, load_hand
from handplan.yamlfile import read_yaml

DEFAULT_NAME = "t42_calibration.yaml"
#: the packaged calibration of a hand of that many fingers (the emulator's hand of that kind)
DEFAULT_BY_FINGERS = {2: DEFAULT_NAME, 3: "model_o_calibration.yaml"}
_TICK_RANGE = (0, 4095)
MIN_SPAN = 100  # ticks: a smaller open-to-closed span is a calibration mistake


@dataclass(frozen=True)
class ActuatorCalibration:
    id: int  # servo id on the bus
    direction: int  # +1: ticks grow as the finger closes; -1: they shrink
    min_ticks: int
    max_ticks: int

    @property
    def span(self) -> int:
        return self.max_ticks - self.min_ticks

    def to_angle(self, ticks: float) -> float:
        """Encoder ticks -> normalized actuator angle (0 open, 1 closed)."""
        frac = (float(ticks) - self.min_ticks) / self.span
        return frac if self.direction > 0 else 1.0 - frac

    def to_ticks(self, angle: float) -> int:
        """Normalized actuator angle -> the nearest encoder tick."""
        frac = float(angle) if self.direction > 0 else 1.0 - float(angle)
        return int(round(self.min_ticks + frac * self.span))


@dataclass(frozen=True)
class HandCalibration:
    actuators: tuple[ActuatorCalibration, ...]  # one per actuator, in actuator order (d of a d-finger hand)
    name: str = "t42"
    hand: str = "blue"  # the simulator preset this hand resembles (the emulator simulates it)
    unit_angle: float = 0.00035  # λ
    open_angle: float = 0.3
    grasp_load: float = 100.0
    grasp_step: float = 0.004
    grasp_period: float = 0.1
    load_per_unit: float = 1.0
    source: str = "<built-in>"

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(a.id for a in self.actuators)

    @property
    def fingers(self) -> int:
        """The hand's finger count: one actuator per finger."""
        return len(self.actuators)

    @property
    def load_signs(self) -> tuple[float, ...]:
        """Per actuator, the sign that makes its pull read as the RUM data and the sim report it: the palm
        side of the finger it drives (+1 on a +x finger; the T42's (1, -1), the Model-O's (1, -1, -1))."""
        return _load_signs(self.hand, self.fingers)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("source")
        d["actuators"] = [dataclasses.asdict(a) for a in self.actuators]
        return d


def default_calibration_path(hand: str | HandParams | None = None) -> Path:
    """The packaged calibration for `hand` (a preset name or file; None: the T42's): the one of its finger count."""
    fingers = 2 if hand is None else load_hand(hand).n_fingers
    name = DEFAULT_BY_FINGERS.get(fingers)
    if name is None:
        raise InputError("calibration", None, f"no packaged calibration for a hand of {fingers} fingers: write one "
                                              "with `handplan hand calibrate` and pass it with --calibration")
    return Path(str(resources.files("handplan") / "presets" / name))


def calibration_for(calibration: str | Path | HandCalibration | None, hand=None,
                    name: str = "calibration") -> HandCalibration:
    """The calibration to drive `hand` with (a preset name or hand file; None: any): `calibration` when
    given (a file or a loaded one), which must have one actuator per finger of `hand`, else the packaged
    one of `hand`'s finger count. One-line InputError naming the parameter `name` for a mismatch (the
    CLI shows its flag)."""
    if calibration is None:
        return load_calibration(default_calibration_path(hand))
    cal = calibration if isinstance(calibration, HandCalibration) else load_calibration(calibration)
    if hand is not None:
        params = load_hand(hand)
        if params.n_fingers != cal.fingers:
            raise InputError(name, None, f"{cal.source} has {cal.fingers} actuators but the hand {params.name} has "
                                         f"{params.n_fingers} fingers: give a calibration of that hand")
    return cal


def load_calibration(path: str | Path | None = None) -> HandCalibration:
    """Read and validate a calibration file (None: the default); InputError names file and field."""
    p = Path(path) if path is not None else default_calibration_path()
    src = str(p)
    if not p.is_file():
        raise InputError(src, None, "calibration file not found (write one with `handplan hand calibrate`)")
    try:
        data = read_yaml(p, what="calibration file")
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise InputError(src, None, f"not valid YAML{where}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(src, None, f"cannot read: {exc}") from None
    return calibration_from_dict(data, src)


def calibration_from_dict(data, source: str = "<dict>") -> HandCalibration:
    if not isinstance(data, dict):
        raise InputError(source, None, "expected a mapping of calibration fields")
    known = {f.name for f in dataclasses.fields(HandCalibration)} - {"source"}
    for key in data:
        if key not in known:
            raise InputError(source, str(key), f"unknown field; expected one of {', '.join(sorted(known))}")
    if "actuators" not in data:
        raise InputError(source, "actuators", "missing (one entry per actuator: id, direction, min_ticks, max_ticks)")
    acts = data["actuators"]
    if not isinstance(acts, list) or not 2 <= len(acts) <= MAX_FINGERS:
        raise InputError(source, "actuators", f"expected a list of 2 to {MAX_FINGERS} actuators (actuator 1, "
                                              "actuator 2, ...: one per finger)")
    actuators = tuple(_actuator(a, source, f"actuators[{k}]") for k, a in enumerate(acts))
    for k, a in enumerate(actuators):
        first = next(j for j, b in enumerate(actuators) if b.id == a.id)
        if first != k:
            both = "both actuators" if len(actuators) == 2 else f"actuators {first + 1} and {k + 1}"
            raise InputError(source, f"actuators[{k}].id", f"{both} use servo id {a.id}")
    hand = _text(data, "hand", source, "blue")
    try:
        fingers = load_hand(hand).n_fingers
    except InputError as exc:
        raise InputError(source, "hand", str(exc)) from None
    if fingers != len(actuators):
        raise InputError(source, "actuators", f"{len(actuators)} actuators, but the hand {hand} has {fingers} fingers "
                                              "(one actuator per finger; `hand:` names the sim preset it resembles)")
    lo, hi = ANGLE_LIMITS
    kw = {
        "name": _text(data, "name", source, "t42"),
        "hand": hand,
        "unit_angle": _number(data, "unit_angle", source, 0.00035, (1e-6, 0.05)),
        "open_angle": _number(data, "open_angle", source, 0.3, (lo, hi)),
        "grasp_load": _number(data, "grasp_load", source, 100.0, (1.0, MAX_LOAD)),
        "grasp_step": _number(data, "grasp_step", source, 0.004, (1e-5, 0.05)),
        "grasp_period": _number(data, "grasp_period", source, 0.1, (0.01, 1.0)),
        "load_per_unit": _number(data, "load_per_unit", source, 1.0, (1e-3, 100.0)),
    }
    return HandCalibration(actuators=actuators, source=source, **kw)


def save_calibration(cal: HandCalibration, path: str | Path) -> Path:
    p = Path(path)
    kind = "Model T42" if cal.fingers == 2 else f"{cal.hand} ({cal.fingers} servos)"
    which = ("# actuator 1 drives the +x finger, actuator 2 the -x finger.\n" if cal.fingers == 2 else
             f"# actuator k drives the finger the hand {cal.hand} says (its actuator_fingers).\n")
    text = (f"# {kind} servo calibration (handplan hand calibrate). Normalized actuator angle:\n"
            "#   direction +1: (ticks - min_ticks) / (max_ticks - min_ticks); -1: (max_ticks - ticks) / (...)\n"
            + which)
    text += yaml.safe_dump(cal.to_dict(), sort_keys=False)
    # a new file moved into place: a symlink at `path` is replaced, its target never half-written
    atomic_write(p, lambda f: f.write(text.encode("utf-8")))
    return p


@functools.lru_cache(maxsize=16)
def _load_signs(hand: str, fingers: int) -> tuple[float, ...]:
    params = load_hand(hand)
    if params.n_fingers != fingers:
        raise InputError("calibration", "actuators", f"{fingers} actuators, but the hand {hand} has "
                                                     f"{params.n_fingers} fingers")
    return tuple(float(params.finger_sides[f]) for f in params.actuator_fingers)


def _actuator(a, source: str, where: str) -> ActuatorCalibration:
    if not isinstance(a, dict):
        raise InputError(source, where, "expected a mapping with id, direction, min_ticks, max_ticks")
    for key in a:
        if key not in ("id", "direction", "min_ticks", "max_ticks"):
            raise InputError(source, f"{where}.{key}", "unknown field; expected id, direction, min_ticks, max_ticks")
    vals = {}
    for key in ("id", "direction", "min_ticks", "max_ticks"):
        if key not in a:
            raise InputError(source, f"{where}.{key}", "missing")
        v = a[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise InputError(source, f"{where}.{key}", f"expected an integer, got {v!r}")
        vals[key] = v
    if not 0 <= vals["id"] <= 252:
        raise InputError(source, f"{where}.id", f"servo ids are 0..252, got {vals['id']}")
    if vals["direction"] not in (1, -1):
        raise InputError(source, f"{where}.direction", f"expected 1 or -1, got {vals['direction']}")
    for key in ("min_ticks", "max_ticks"):
        if not _TICK_RANGE[0] <= vals[key] <= _TICK_RANGE[1]:
            raise InputError(source, f"{where}.{key}", f"expected 0..4095 encoder ticks, got {vals[key]}")
    if vals["max_ticks"] - vals["min_ticks"] < MIN_SPAN:
        raise InputError(source, f"{where}.max_ticks",
                         f"must exceed min_ticks by at least {MIN_SPAN} ticks "
                         f"(got {vals['min_ticks']}..{vals['max_ticks']})")
    return ActuatorCalibration(**vals)


def _number(data: dict, key: str, source: str, default: float, bounds: tuple[float, float]) -> float:
    if key not in data:
        return default
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(source, key, f"expected a number, got {v!r}")
    lo, hi = bounds
    if not lo <= float(v) <= hi:
        raise InputError(source, key, f"expected {lo:g}..{hi:g}, got {v!r}")
    return float(v)


def _text(data: dict, key: str, source: str, default: str) -> str:
    v = data.get(key, default)
    if not isinstance(v, str) or not v:
        raise InputError(source, key, f"expected a non-empty string, got {v!r}")
    return v
