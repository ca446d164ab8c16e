"""The RUM state layout and the discrete action set: the project's lingua franca.

| col   | name                            | unit                   |
|-------|---------------------------------|------------------------|
| 0, 1  | x, y object centre, hand frame  | mm                     |
| 2     | angle object orientation        | rad                    |
| 3..10 | f1x f1y .. f4x f4y finger marks | m                      |
| 11,12 | load1, load2 actuator loads     | servo units (signed)   |

Raw files may carry trailing columns; they are kept, never interpreted.
"""

from __future__ import annotations

import numpy as np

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
ACTION_LIMIT = 1.5  # continuous actions live in [-1.5, 1.5]^2
CONTROL_PERIOD = 0.1  # seconds: steps are 10 Hz


def column_indices(names) -> list[int]:
    """Indices of named state columns; raises KeyError naming the unknown one."""
    out = []
    for name in names:
        if name not in COLUMN_INDEX:
            raise KeyError(f"unknown state column {name!r}; expected one of {', '.join(STATE_COLUMNS)}")
        out.append(COLUMN_INDEX[name])
    return out


def wrap_angle(a):
    """Angles (rad, scalar or array) wrapped into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
