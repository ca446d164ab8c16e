"""What an environment observes: RUM-layout columns (all 13, or a chosen set), optionally the goal.

Observations are float32 vectors of the chosen columns in RUM units (mm,
rad, m, servo load units), in the layout's order of the names given, then
the goal position (mm) when `goal_in_observation`. Every value is clipped to
the bounds of its column (generous physical limits, `COLUMN_BOUNDS`), so an
observation always lies in the declared space. The units differ by orders of
magnitude (mm against m): agents with neural policies learn faster behind an
observation normaliser (e.g. `gymnasium.wrappers.NormalizeObservation`).
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

from handplan.layout import STATE_COLUMNS

#: (low, high) of each RUM column: positions within 400 mm of the hand frame's origin, markers
#: within 0.5 m, loads beyond any the servos report (the hands fail above about 300)
COLUMN_BOUNDS = {
    "x": (-400.0, 400.0), "y": (-400.0, 400.0), "angle": (-math.pi, math.pi),
    **{c: (-0.5, 0.5) for c in STATE_COLUMNS[3:11]},
    "load1": (-1000.0, 1000.0), "load2": (-1000.0, 1000.0),
}


def column_bounds(name: str) -> tuple[float, float]:
    """(low, high) of a state column of any hand's layout (markers f1x.., loads load1.., the normalized
    actuator angles act1.. of a hand of d fingers)."""
    if name in COLUMN_BOUNDS:
        return COLUMN_BOUNDS[name]
    if name.startswith("load"):
        return (-1000.0, 1000.0)
    if name.startswith("act"):
        return (-1.0, 2.0)
    return (-0.5, 0.5)  # a finger marker (m)


class ObservationLayout:
    """Columns picked from a RUM row (+ the goal), their Box space, and the picking itself."""

    def __init__(self, columns: list[str], goal_in_observation: bool = False, layout_columns=STATE_COLUMNS):
        self.columns = list(columns)
        self.goal_in_observation = bool(goal_in_observation)
        index = {c: i for i, c in enumerate(layout_columns)}
        self._idx = np.array([index[c] for c in self.columns], dtype=int)
        low = [column_bounds(c)[0] for c in self.columns]
        high = [column_bounds(c)[1] for c in self.columns]
        if self.goal_in_observation:
            low += [COLUMN_BOUNDS["x"][0], COLUMN_BOUNDS["y"][0]]
            high += [COLUMN_BOUNDS["x"][1], COLUMN_BOUNDS["y"][1]]
        self.low = np.array(low, dtype=np.float32)
        self.high = np.array(high, dtype=np.float32)
        self.space = spaces.Box(self.low, self.high, dtype=np.float32)

    @property
    def names(self) -> list[str]:
        return self.columns + (["goal_x", "goal_y"] if self.goal_in_observation else [])

    def __call__(self, row: np.ndarray, goal: tuple[float, float]) -> np.ndarray:
        values = np.asarray(row, dtype=float)[self._idx]
        if self.goal_in_observation:
            values = np.concatenate([values, goal])
        # NaN (a column a model does not predict) cannot be clipped into the box: the centre stands in
        values = np.where(np.isfinite(values), values, 0.5 * (self.low + self.high))
        return np.clip(values, self.low, self.high).astype(np.float32)


def parse_columns(value, allowed: list[str] | None = None, layout_columns=STATE_COLUMNS) -> list[str]:
    """`rum` (all 13 columns; a hand of d fingers: all of its layout's), a comma-separated string or a
    list of column names of the hand's layout (`layout_columns`).

    Raises ValueError naming the offending column (callers turn it into an option error).
    """
    if value is None or (isinstance(value, str) and value.strip().lower() == "rum"):
        names = list(layout_columns)
    elif isinstance(value, str):
        names = [c.strip() for c in value.split(",") if c.strip()]
    elif isinstance(value, (list, tuple)) and all(isinstance(c, str) for c in value):
        names = [c.strip() for c in value]
    else:
        raise ValueError(f"expected 'rum', a comma-separated string or a list of column names, got {value!r}")
    if not names:
        raise ValueError("expected at least one column")
    for c in names:
        if c not in layout_columns:
            raise ValueError(f"unknown column {c!r}; expected 'rum' or columns of {', '.join(layout_columns)}")
        if allowed is not None and c not in allowed:
            raise ValueError(f"column {c!r} is not predicted by the model (it predicts {', '.join(allowed)})")
    if len(set(names)) != len(names):
        raise ValueError(f"a column is named twice in {names}")
    return names
