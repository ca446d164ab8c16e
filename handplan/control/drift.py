"""A simulated hand whose parameters change mid-run: the test bed of online adaptation.

    drift = parse_drift("60:-0.5")            # both tendon gains halved from the 60th action on
    hand = drifting_hand(planar_hand, drift)  # a `Hand` around a planar hand holding its object

`Drift` names the step, the relative change and what changes (tendon
gains, joint springs, dampers, frictions; per finger or both). The change
is made in place (`PlanarHand.retune`), so the grasp carries on.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from handplan.sim.planar_hand import ACTUATOR_FINGER
from handplan.errors import InputError
from handplan.hardware.hand import Applied
from handplan.hardware.sim_hand import SimHand

#: what a drift changes: tendon gain (a stretched tendon is softer), joint springs, dampers, pad
#: friction (worn pads; "friction" also scales the object's). A trailing 1 or 2 limits it to the
#: finger of that actuator (tendon1: actuator 1's tendon only).
DRIFT_PARAMS = ("tendon", "stiffness", "damping", "friction")
_FINGER_FIELD = {"tendon": "tendon_gain", "stiffness": "stiffness", "damping": "damping", "friction": "pad_friction"}


@dataclass(frozen=True)
class Drift:
    """At applied action `step` (0 = the first) the parameters named in `params` are scaled by 1 + `fraction`."""

    step: int
    fraction: float
    params: tuple[str, ...] = ("tendon",)

    def label(self) -> str:
        return f"{self.step}:{self.fraction:g}:{','.join(self.params)}"


def parse_drift(text, source: str = "drift") -> Drift:
    """`STEP:FRACTION[:PARAM,...]`, e.g. `40:-0.3` (both tendon gains 30 % lower from step 40),
    `40:-0.3:tendon,friction` or `40:-0.5:tendon1` (actuator 1's tendon only)."""
    if isinstance(text, Drift):
        return text
    parts = str(text).split(":")
    expected = (f"STEP:FRACTION[:PARAM,...] with PARAM one of {', '.join(DRIFT_PARAMS)} (optionally ending in "
                f"1 or 2: that actuator's finger only), e.g. 40:-0.3")
    if len(parts) not in (2, 3):
        raise InputError(source, None, f"expected {expected}; got {text!r}")
    try:
        step, fraction = int(parts[0]), float(parts[1])
    except ValueError:
        raise InputError(source, None, f"expected {expected}; got {text!r}") from None
    if step < 0:
        raise InputError(source, "STEP", f"expected a step >= 0, got {step}")
    if not (math.isfinite(fraction) and fraction > -1.0):
        raise InputError(source, "FRACTION", f"expected a fraction above -1 (a scale 1 + FRACTION > 0), got {fraction}")
    params = tuple(p.strip() for p in parts[2].split(",") if p.strip()) if len(parts) == 3 else ("tendon",)
    unknown = [p for p in params if _drift_param(p) is None]
    if unknown or not params:
        raise InputError(source, "PARAM", f"unknown {', '.join(unknown) or '(none)'}; expected {expected}")
    return Drift(step, fraction, params)


def _drift_param(name: str) -> tuple[str, tuple[int, ...]] | None:
    """(parameter, the fingers it changes) of a drift PARAM name, None when unknown."""
    if name in DRIFT_PARAMS:
        return name, (0, 1)
    if name[:-1] in DRIFT_PARAMS and name[-1:] in ("1", "2"):
        return name[:-1], (ACTUATOR_FINGER[int(name[-1]) - 1],)
    return None


def drifted_hand(params, drift: Drift):
    """`params` with what `drift` names scaled by 1 + drift.fraction."""
    s = 1.0 + drift.fraction
    fingers = [dict() for _ in params.fingers]
    object_friction = params.object_friction
    for name in drift.params:
        what, which = _drift_param(name)
        if what == "friction" and which == (0, 1):
            object_friction = params.object_friction * s
        field = _FINGER_FIELD[what]
        for i in which:
            v = getattr(params.fingers[i], field)
            fingers[i][field] = tuple(x * s for x in v) if isinstance(v, tuple) else v * s
    return dataclasses.replace(params, object_friction=object_friction, fingers=tuple(
        dataclasses.replace(fp, **values) for fp, values in zip(params.fingers, fingers)))


class DriftingSimHand(SimHand):
    """A SimHand whose parameters change once, just before its `drift.step`-th applied action.

    The change is made in place (`PlanarHand.retune`): the bodies, contacts and solver state carry
    on, so the grasp holds and only the physics from then on differs (a drift of 0 changes nothing).
    """

    @classmethod
    def holding(cls, planar_hand, drift: Drift) -> "DriftingSimHand":
        hand = super().holding(planar_hand)
        hand.drift, hand.nominal = drift, planar_hand.params
        hand.applied, hand.drifted = 0, False
        return hand

    def reset(self, seed: int | None = None) -> None:
        self.sim.retune(self.nominal)
        super().reset(seed)
        self.applied, self.drifted = 0, False

    def apply(self, action) -> Applied:
        if self.applied == self.drift.step and not self.drifted:
            self.sim.retune(drifted_hand(self.nominal, self.drift))
            self.drifted = True
        self.applied += 1
        return super().apply(action)


def drifting_hand(planar_hand, drift: Drift):
    """A `Hand` around `planar_hand` (holding its object) whose parameters drift as `drift` says."""
    return DriftingSimHand.holding(planar_hand, drift)
