"""Per-hand calibration of the real Model T42's servo side (a YAML file).

Each actuator maps its servo's encoder ticks to the normalized actuator angle
the rest of the project speaks (0 fully open, 1 fully closed; the simulator's
`phi`)::

    direction +1:  angle = (ticks - min_ticks) / (max_ticks - min_ticks)
    direction -1:  angle = (max_ticks - ticks) / (max_ticks - min_ticks)

Actuator 1 drives the +x finger, actuator 2 the -x finger (the RUM order).
The file also holds the hand's move offset λ (`unit_angle`: normalized move
per unit action per 10 Hz step), the open angle the hand resets to, the grasp
routine (close by `grasp_step` every `grasp_period` s until |load| reaches
`grasp_load`) and `load_per_unit`, RUM servo load units per Present Current
unit (2.69 mA) of an XM servo. `handplan hand calibrate` writes the ticks;
`handplan/presets/t42_calibration.yaml` is the default (the emulator's hand).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import yaml

from handplan.outputs import atomic_write
from handplan.errors import InputError
from handplan.hardware.safety import ANGLE_LIMITS, MAX_LOAD
from handplan.yamlfile import read_yaml

DEFAULT_NAME = "t42_calibration.yaml"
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
    actuators: tuple[ActuatorCalibration, ActuatorCalibration]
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
    def ids(self) -> tuple[int, int]:
        return self.actuators[0].id, self.actuators[1].id

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("source")
        d["actuators"] = [dataclasses.asdict(a) for a in self.actuators]
        return d


def default_calibration_path() -> Path:
    return Path(str(resources.files("handplan") / "presets" / DEFAULT_NAME))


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
        raise InputError(source, "actuators", "missing (two entries: id, direction, min_ticks, max_ticks)")
    acts = data["actuators"]
    if not isinstance(acts, list) or len(acts) != 2:
        raise InputError(source, "actuators", "expected a list of two actuators (actuator 1, actuator 2)")
    actuators = tuple(_actuator(a, source, f"actuators[{k}]") for k, a in enumerate(acts))
    if actuators[0].id == actuators[1].id:
        raise InputError(source, "actuators[1].id", f"both actuators use servo id {actuators[0].id}")
    lo, hi = ANGLE_LIMITS
    kw = {
        "name": _text(data, "name", source, "t42"),
        "hand": _text(data, "hand", source, "blue"),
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
    text = ("# Model T42 servo calibration (handplan hand calibrate). Normalized actuator angle:\n"
            "#   direction +1: (ticks - min_ticks) / (max_ticks - min_ticks); -1: (max_ticks - ticks) / (...)\n"
            "# actuator 1 drives the +x finger, actuator 2 the -x finger.\n")
    text += yaml.safe_dump(cal.to_dict(), sort_keys=False)
    # a new file moved into place: a symlink at `path` is replaced, its target never half-written
    atomic_write(p, lambda f: f.write(text.encode("utf-8")))
    return p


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
