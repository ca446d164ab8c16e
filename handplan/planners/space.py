"""The layout of the OMPL planning state, shared by the problem and handplan's own SST.

    [x, y, angle * angle_scale, load1 * load_scale, load2 * load_scale, key * KEY_SCALE]

(see `handplan.planners.problem` for what each coordinate means). On a hand of d fingers the two
load coordinates are the hand's two sides (`grip_pair`).
"""

from __future__ import annotations

from typing import Sequence

KEY_SCALE = 1e-9
KEY_MAX = 100_000_000
KEY = 5  # index of the key coordinate in the OMPL state
LOAD_SCALE = 0.2  # mm of planning distance per servo load unit
LOAD_BOUND = 400.0  # |load| bound of the state space


def load_signs(params) -> tuple[float, ...]:
    """Each actuator's load sign on a hand (`HandParams`): its finger's palm side (+1: it pulls positive)."""
    return tuple(float(params.finger_sides[f]) for f in params.actuator_fingers)


def grip_pair(loads: Sequence[float], signs: Sequence[float]) -> tuple[float, float]:
    """The planning state's two load coordinates from a hand's d loads: on the T42 (load1, load2)
    themselves; on a hand of d fingers the mean load of the actuators pulling positive and of those
    pulling negative (the two sides the object is squeezed between)."""
    if len(loads) == 2:
        return float(loads[0]), float(loads[1])
    pos = [float(v) for v, s in zip(loads, signs) if s > 0]
    neg = [float(v) for v, s in zip(loads, signs) if s < 0]
    return sum(pos) / len(pos), sum(neg) / len(neg)
