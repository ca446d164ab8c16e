"""Episodes on the real hand: when one has ended, and what is wrong with a step.

The sim knows when the object dropped; the real hand only sees it. An
`EndDetector` reads every observation (and the `RealHand`'s own stop) and
names the end within two control steps of it:

- the object marker not seen for `lost_steps` (2) observations in a row
- the object seen outside the grasp region (`GraspRegion`)
- every load collapsed below `LOAD_COLLAPSE` of the grasp load (nothing held)
- the hand's own stops: an actuator limit, an overload, a bus or servo fault,
  the camera gone, the servos too hot (`RealHand.paused`)

Ends are `StopReason`s, of the one set of kinds every hand uses
(`handplan.hardware.hand`): a drop kind or a limit makes the episode's last
transition a failure (as `SimHand` marks them).

`observation_flags` tells what is wrong with one observation as
`handplan.data.transitions.STEP_FLAGS` bits: late, missing (no servo
reading), marker lost. A flagged step keeps its NaN; nothing is filled in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from handplan.data.transitions import STEP_FLAGS
from handplan.errors import InputError
from handplan.hardware.hand import StopReason
from handplan.layout import T42_LAYOUT, StateLayout

#: every |load| below this fraction of the grasp load: the fingers hold nothing
LOAD_COLLAPSE = 0.15
#: observations in a row without the object marker that end an episode
LOST_STEPS = 2


@dataclass(frozen=True)
class GraspRegion:
    """Where a held object's centre can be (hand frame, mm); outside it, the object has left the grasp."""

    x: tuple[float, float]
    y: tuple[float, float]

    def contains(self, x: float, y: float) -> bool:
        return self.x[0] <= x <= self.x[1] and self.y[0] <= y <= self.y[1]

    @classmethod
    def around(cls, palm_center) -> "GraspRegion":
        """The default region: 90 mm either side of the palm centre, 40..160 mm above it
        (the sim's held objects stay well inside; a dropped one leaves within a step or two)."""
        cx, cy = (float(v) for v in palm_center)
        return cls((cx - 90.0, cx + 90.0), (cy + 40.0, cy + 160.0))

    @classmethod
    def parse(cls, text: str, source: str = "grasp_region") -> "GraspRegion":
        parts = [p.strip() for p in str(text).split(",")]
        try:
            x0, x1, y0, y1 = (float(p) for p in parts)
        except ValueError:
            raise InputError(source, None, f"expected XMIN,XMAX,YMIN,YMAX in mm, got {text!r}") from None
        if not (x0 < x1 and y0 < y1) or not all(math.isfinite(v) for v in (x0, x1, y0, y1)):
            raise InputError(source, None, f"expected XMIN < XMAX and YMIN < YMAX, got {text!r}")
        return cls((x0, x1), (y0, y1))

    def __str__(self) -> str:
        return f"x {self.x[0]:g}..{self.x[1]:g} mm, y {self.y[0]:g}..{self.y[1]:g} mm"


class EndDetector:
    """Names the end of an episode from the observations; `check` once per observed row."""

    def __init__(self, region: GraspRegion, grasp_load: float, lost_steps: int = LOST_STEPS,
                 layout: StateLayout = T42_LAYOUT):
        self.region = region
        self.layout = layout  # the rows' columns (a hand of d fingers has d loads)
        self.collapse = LOAD_COLLAPSE * float(grasp_load)
        self.lost_steps = int(lost_steps)
        self._lost = 0

    def start(self) -> None:
        self._lost = 0

    def check(self, row: np.ndarray, hand_reason: StopReason | None = None,
              paused: str | None = None) -> StopReason | None:
        """Why the episode is over after observing `row`, or None.

        hand_reason: the hand's own stop (`RealHand.stop_reason`); paused: why
        the hand holds still for the servos to cool (`RealHand.pause_reason`).
        """
        if hand_reason is not None:
            return hand_reason
        if paused is not None:
            return StopReason("temperature", paused)
        x, y = float(row[0]), float(row[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            self._lost += 1
            if self._lost >= self.lost_steps:
                return StopReason("object_lost", f"the object marker was not seen for {self._lost} steps")
        else:
            self._lost = 0
            if not self.region.contains(x, y):
                return StopReason("outside_region", f"the object at ({x:.0f}, {y:.0f}) mm left the grasp region ({self.region})")
        loads = np.asarray(row[self.layout.loads], dtype=float)
        if np.all(np.isfinite(loads)) and np.all(np.abs(loads) < self.collapse):
            return StopReason("loads_collapsed", f"|loads| {', '.join(f'{abs(v):.0f}' for v in loads)} "
                                                 f"< {self.collapse:.0f}")
        return None


def observation_flags(row: np.ndarray, late: bool, layout: StateLayout = T42_LAYOUT) -> int:
    """`STEP_FLAGS` bits of one observed row (of `layout`'s columns)."""
    flags = STEP_FLAGS["late"] if late else 0
    if not np.all(np.isfinite(row[layout.loads])):
        flags |= STEP_FLAGS["missing"]
    if not np.all(np.isfinite(row[:layout.markers.stop])):
        flags |= STEP_FLAGS["marker_lost"]
    return flags


def object_in_region(row: np.ndarray, region: GraspRegion) -> bool:
    x, y = float(row[0]), float(row[1])
    return math.isfinite(x) and math.isfinite(y) and region.contains(x, y)
