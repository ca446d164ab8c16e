"""The RUM state layout and the discrete action set: the project's lingua franca.

| col   | name                            | unit                   |
|-------|---------------------------------|------------------------|
| 0, 1  | x, y object centre, hand frame  | mm                     |
| 2     | angle object orientation        | rad                    |
| 3..10 | f1x f1y .. f4x f4y finger marks | m                      |
| 11,12 | load1, load2 actuator loads     | servo units (signed)   |

Raw files may carry trailing columns; they are kept, never interpreted.

A hand of d fingers (`hand_layout(d)`) has the same columns grown to d:
x, y, angle, the proximal markers f1..fd of fingers 1..d, their distal
markers f(d+1)..f(2d), the loads load1..loadd in actuator order, and, for
d != 2, the normalized actuator angles act1..actd (the T42's layout is the
RUM one, which has none). Actions are in R^d.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from handplan.errors import InputError, short_repr

STATE_COLUMNS: tuple[str, ...] = (
    "x", "y", "angle",
    "f1x", "f1y", "f2x", "f2y", "f3x", "f3y", "f4x", "f4y",
    "load1", "load2",
)
STATE_DIM = len(STATE_COLUMNS)
COLUMN_INDEX = {name: i for i, name in enumerate(STATE_COLUMNS)}
ACTION_DIM = 2

#: the eight actions of the real data, in the order the reference used
DISCRETE_ACTIONS = np.array(
    [(1, 1), (-1, -1), (-1, 1), (1, -1), (1.5, 0), (-1.5, 0), (0, -1.5), (0, 1.5)],
    dtype=float,
)
MAX_FINGERS = 6  # the most fingers a hand may have
ACTION_LIMIT = 1.5  # continuous actions live in [-1.5, 1.5]^2
CONTROL_PERIOD = 0.1  # seconds: steps are 10 Hz


@dataclass(frozen=True)
class StateLayout:
    """The state columns and the action size of a hand of `fingers` fingers (`hand_layout`)."""

    fingers: int
    columns: tuple[str, ...]

    @property
    def state_dim(self) -> int:
        return len(self.columns)

    @property
    def action_dim(self) -> int:
        return self.fingers

    @property
    def markers(self) -> slice:
        """The marker columns f1x .. f(2d)y."""
        return slice(3, 3 + 4 * self.fingers)

    @property
    def loads(self) -> slice:
        """The load columns load1 .. loadd, in actuator order."""
        start = 3 + 4 * self.fingers
        return slice(start, start + self.fingers)

    @property
    def actuator_angles(self) -> slice | None:
        """The actuator angle columns act1 .. actd (None on the T42's RUM layout)."""
        start = 3 + 5 * self.fingers
        return slice(start, start + self.fingers) if self.state_dim > start else None

    def to_dict(self) -> dict:
        """What a data file's metadata says of its layout."""
        return {"fingers": self.fingers, "columns": list(self.columns)}


def hand_layout(fingers: int) -> StateLayout:
    """The state layout of a hand of `fingers` fingers (2: the RUM T42 layout, `STATE_COLUMNS`)."""
    if fingers == 2:
        return T42_LAYOUT
    markers = [f"f{k}{axis}" for k in range(1, 2 * fingers + 1) for axis in "xy"]
    loads = [f"load{k}" for k in range(1, fingers + 1)]
    angles = [f"act{k}" for k in range(1, fingers + 1)]
    return StateLayout(fingers, ("x", "y", "angle", *markers, *loads, *angles))


T42_LAYOUT = StateLayout(2, STATE_COLUMNS)


def layout_from_dict(raw, source: str, field: str = "layout") -> StateLayout:
    """The layout a file's `StateLayout.to_dict()` entry names (None: the T42's RUM layout), checked:
    InputError(source, field.fingers | field.columns) for anything else."""
    if raw is None:
        return T42_LAYOUT
    fingers = raw.get("fingers") if isinstance(raw, dict) else None
    if isinstance(fingers, bool) or not isinstance(fingers, int) or not 2 <= fingers <= MAX_FINGERS:
        raise InputError(source, f"{field}.fingers", f"expected a finger count in [2, {MAX_FINGERS}], "
                                                     f"got {short_repr(fingers)}")
    layout = hand_layout(fingers)
    if raw.get("columns") != list(layout.columns):
        raise InputError(source, f"{field}.columns", f"expected the {fingers}-finger layout "
                                                     f"{', '.join(layout.columns)}; got {short_repr(raw.get('columns'))}")
    return layout


def discrete_actions(fingers: int) -> np.ndarray:
    """The discrete action set of a hand of `fingers` fingers: the RUM's eight for the T42, else every
    actuator in {-1, 0, +1} but all at rest (3^d - 1 actions)."""
    if fingers == 2:
        return DISCRETE_ACTIONS
    return np.array([a for a in itertools.product((-1.0, 0.0, 1.0), repeat=fingers) if any(a)], dtype=float)


def column_indices(names) -> list[int]:
    """Indices of named state columns; raises KeyError naming the unknown one."""
    out = []
    for name in names:
        if name not in COLUMN_INDEX:
            raise KeyError(f"unknown state column {name!r}; expected one of {', '.join(STATE_COLUMNS)}")
        out.append(COLUMN_INDEX[name])
    return out


def wrap_angle(a):
    """Angles (rad, scalar or array) wrapped into [-pi, pi): the one angle wrap of the package
    (a Python float comes back a float, by the same IEEE operations)."""
    if type(a) is float:
        return (a + math.pi) % (2 * math.pi) - math.pi
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def body_angle(a: float) -> float:
    """The angle (rad, in (-pi, pi]) of a body the simulator has turned by `a` in all: the angle
    of its rotation, atan2(sin a, cos a), as the sim's rows report it (one float, for the sim's
    step; `wrap_angle` wraps arrays, and may differ from this in the last bit)."""
    return math.atan2(math.sin(a), math.cos(a))
