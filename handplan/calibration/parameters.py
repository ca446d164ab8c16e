"""The sim hand's parameters a calibration may move, with their bounds.

Most parameters are one number applied to both fingers alike, so the
differences between the fingers of the starting hand are kept; the
`*_ratio` ones move those differences. Each is a *factor* on the starting
value (searched on a log scale) or an *offset* in the field's unit (mm for
the palm, rad for the rest angle, mN for tendon friction). The optimizer
works in unit coordinates, t in [0, 1] per parameter, which map onto the
bounds.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from handplan.sim.hand_params import FingerParams, HandParams
from handplan.errors import InputError


@dataclass(frozen=True)
class Parameter:
    name: str
    doc: str
    low: float  # factor or offset bounds
    high: float
    apply: Callable[[HandParams, float], HandParams]
    read: Callable[[HandParams], float]  # the value reported (the -x finger's where per finger)
    offset: bool = False  # an additive offset (mm) rather than a factor

    def from_unit(self, t: float) -> float:
        """The factor (or offset) at unit coordinate t."""
        t = min(max(float(t), 0.0), 1.0)
        if self.offset:
            return self.low + t * (self.high - self.low)
        return math.exp(math.log(self.low) + t * (math.log(self.high) - math.log(self.low)))

    def to_unit(self, v: float) -> float:
        if self.offset:
            return (v - self.low) / (self.high - self.low)
        return (math.log(v) - math.log(self.low)) / (math.log(self.high) - math.log(self.low))


def _fingers(hand: HandParams, change: Callable[[FingerParams], dict]) -> HandParams:
    return dataclasses.replace(hand, fingers=tuple(dataclasses.replace(f, **change(f)) for f in hand.fingers))


def _finger_factor(field: str, index: int | None = None):
    """Scale a finger field (one entry of a pair when `index` is given) on both fingers."""

    def apply(hand: HandParams, k: float) -> HandParams:
        def change(f):
            v = getattr(f, field)
            if index is None:
                return {field: tuple(x * k for x in v) if isinstance(v, tuple) else v * k}
            return {field: tuple(x * k if i == index else x for i, x in enumerate(v))}

        return _fingers(hand, change)

    def read(hand: HandParams) -> float:
        v = getattr(hand.fingers[0], field)
        return float(v[index] if index is not None else (v[0] if isinstance(v, tuple) else v))

    return apply, read


def _finger_ratio(field: str):
    """Scale a finger field by sqrt(k) on actuator 1's finger (+x) and 1/sqrt(k) on actuator 2's (-x):
    their ratio moves by k, their geometric mean stays."""

    def apply(hand: HandParams, k: float) -> HandParams:
        def scaled(f, r):
            v = getattr(f, field)
            return dataclasses.replace(f, **{field: tuple(x * r for x in v) if isinstance(v, tuple) else v * r})

        minus_x, plus_x = hand.fingers
        return dataclasses.replace(hand, fingers=(scaled(minus_x, k ** -0.5), scaled(plus_x, k ** 0.5)))

    def read(hand: HandParams) -> float:
        a, b = (getattr(f, field) for f in hand.fingers)
        return float(b[0] / a[0] if isinstance(a, tuple) else b / a)

    return apply, read


def _rest_offset(index: int):
    """Shift a joint's spring rest angle (rad) on both fingers."""

    def apply(hand: HandParams, d: float) -> HandParams:
        return _fingers(hand, lambda f: {"rest_angles": tuple(x + d if i == index else x
                                                              for i, x in enumerate(f.rest_angles))})

    return apply, lambda hand: float(hand.fingers[0].rest_angles[index])


def _finger_offset(field: str, floor: float = 0.0):
    """Add to a finger field on both fingers (at least `floor`)."""
    return (lambda hand, d: _fingers(hand, lambda f: {field: max(getattr(f, field) + d, floor)}),
            lambda hand: float(getattr(hand.fingers[0], field)))


def _gravity_factor():
    return (lambda hand, k: dataclasses.replace(hand, gravity=tuple(g * k for g in hand.gravity)),
            lambda hand: float(np.hypot(*hand.gravity)))


def _hand_factor(field: str):
    return (lambda hand, k: dataclasses.replace(hand, **{field: getattr(hand, field) * k}),
            lambda hand: float(getattr(hand, field)))


def _palm_offset(axis: int):
    def apply(hand: HandParams, d: float) -> HandParams:
        c = list(hand.palm_center)
        c[axis] += d
        return dataclasses.replace(hand, palm_center=tuple(c))

    return apply, lambda hand: float(hand.palm_center[axis])


def _param(name, doc, low, high, pair, offset=False) -> Parameter:
    return Parameter(name, doc, low, high, pair[0], pair[1], offset)


PARAMETERS: dict[str, Parameter] = {p.name: p for p in (
    _param("stiffness_proximal", "proximal joint spring K1 (factor)", 1 / 3, 3.0, _finger_factor("stiffness", 0)),
    _param("stiffness_distal", "distal joint spring K2 (factor)", 1 / 3, 3.0, _finger_factor("stiffness", 1)),
    _param("damping", "joint damping, both joints (factor)", 0.25, 4.0, _finger_factor("damping")),
    _param("distribution", "tendon moment arm at the distal joint, R2 of R = [R1, R2] (factor)", 0.5, 2.0,
           _finger_factor("tendon_radii", 1)),
    _param("tendon_gain", "tendon gain Q, force per stretch (factor)", 0.2, 10.0, _finger_factor("tendon_gain")),
    _param("unit_angle", "unit angle lambda, actuator move per unit action (factor)", 1 / 3, 3.0,
           _hand_factor("unit_angle")),
    _param("friction", "finger pad friction (factor)", 0.5, 3.0, _finger_factor("pad_friction")),
    _param("proximal_length", "proximal link length (factor, within 10 %)", 0.9, 1.1,
           _finger_factor("proximal_length")),
    _param("distal_length", "distal link length (factor, within 10 %)", 0.9, 1.1, _finger_factor("distal_length")),
    _param("link_width", "link width: where the pads sit off the markers' line (factor)", 0.7, 2.5,
           _finger_factor("link_width")),
    _param("base_separation", "distance between the proximal joints (factor, within 10 %)", 0.9, 1.1,
           _hand_factor("base_separation")),
    _param("palm_x", "palm centre x in the data's frame (offset, mm)", -15.0, 15.0, _palm_offset(0), offset=True),
    _param("palm_y", "palm centre y in the data's frame (offset, mm)", -15.0, 15.0, _palm_offset(1), offset=True),
    _param("load_scale", "servo load units per tendon force (factor)", 0.25, 4.0, _hand_factor("load_scale")),
    _param("tendon_friction", "tendon friction in its guides (offset, mN): the lag after each reversal",
           0.0, 3000.0, _finger_offset("tendon_friction"), offset=True),
    _param("rest_proximal", "proximal spring rest angle (offset, rad): where the fingers sit unloaded",
           -0.3, 0.5, _rest_offset(0), offset=True),
    _param("gravity", "gravity in the hand's plane (factor): the hand's tilt from facing down", 0.05, 1.5,
           _gravity_factor()),
    # the two fingers of one hand differ (spools, springs, tendons, pads): the ratios fit that
    _param("spool_ratio", "tendon pull per actuator move, actuator 1's finger over actuator 2's (factor)",
           0.7, 1 / 0.7, _finger_ratio("spool")),
    _param("tendon_gain_ratio", "tendon gain Q, actuator 1's finger over actuator 2's (factor)", 0.5, 2.0,
           _finger_ratio("tendon_gain")),
    _param("stiffness_ratio", "joint springs, actuator 1's finger over actuator 2's (factor)", 0.5, 2.0,
           _finger_ratio("stiffness")),
    _param("friction_ratio", "pad friction, actuator 1's finger over actuator 2's (factor)", 0.5, 2.0,
           _finger_ratio("pad_friction")),
)}
DEFAULT_PARAMETERS = tuple(PARAMETERS)


def parse_parameters(spec: str | Sequence[str] | None) -> list[Parameter]:
    """Parameters by name ("all" or None: every one), in the registry's order."""
    if spec is None or spec == "all":
        return [PARAMETERS[n] for n in DEFAULT_PARAMETERS]
    names = [s.strip() for s in (spec.split(",") if isinstance(spec, str) else spec) if s.strip()]
    unknown = [n for n in names if n not in PARAMETERS]
    if unknown:
        raise InputError("params", None, f"unknown parameter {unknown[0]!r}; expected some of "
                                           f"{', '.join(PARAMETERS)} (or all)")
    if not names:
        raise InputError("params", None, "name at least one parameter")
    return [PARAMETERS[n] for n in PARAMETERS if n in names]


@dataclass(frozen=True)
class ParameterSpace:
    """The searched parameters around a starting hand: unit vectors <-> hands."""

    start: HandParams
    parameters: tuple[Parameter, ...]

    @property
    def dim(self) -> int:
        return len(self.parameters)

    def values(self, t: np.ndarray) -> dict[str, float]:
        """Factors / offsets at unit coordinates t."""
        return {p.name: p.from_unit(x) for p, x in zip(self.parameters, t)}

    def hand(self, t: np.ndarray, name: str | None = None) -> HandParams:
        hand = self.start
        for p, x in zip(self.parameters, t):
            hand = p.apply(hand, p.from_unit(x))
        return dataclasses.replace(hand, name=name) if name else hand

    def start_unit(self) -> np.ndarray:
        """Unit coordinates of the starting hand itself (factor 1, offset 0)."""
        return np.array([p.to_unit(0.0 if p.offset else 1.0) for p in self.parameters])

    def readings(self, hand: HandParams) -> dict[str, float]:
        """The physical value of every searched parameter in `hand`."""
        return {p.name: p.read(hand) for p in self.parameters}
