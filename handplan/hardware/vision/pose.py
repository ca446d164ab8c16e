"""The seam between a camera-based pose tracker and the real hand.

A `PoseSource` gives, once per control tick, the part of the RUM row a camera
sees: the object's pose in the hand frame (x, y in mm, angle in rad) and the
four finger markers (m), columns 0..10 of the layout (a hand of d fingers:
its 2d markers, columns 0..4d+2). The servos give the loads (columns 11, 12
on the T42). A lost marker is NaN in its columns, never a stale
value, and `PoseReading.valid` is False with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

#: RUM columns a pose source fills: x, y, angle, f1x..f4y
POSE_COLUMNS = slice(0, 11)


@dataclass
class PoseReading:
    #: (11,) x, y (mm), angle (rad), f1x f1y f2x f2y f3x f3y f4x f4y (m) (a hand of d fingers: (4d + 3,), up to
    #: f(2d)y); NaN where not seen
    values: np.ndarray
    #: False when the object or the hand base was not seen, or a marker jumped
    valid: bool
    #: why the reading is not valid ("base marker lost", "object marker jumped 31 mm", ...)
    reason: str | None = None
    #: capture time (time.monotonic seconds) of the frame the reading came from
    stamp: float = 0.0
    #: per-marker flags for the finger markers (4,) ((2d,)), True where seen this frame
    fingers_seen: np.ndarray = field(default_factory=lambda: np.zeros(4, dtype=bool))


@runtime_checkable
class PoseSource(Protocol):
    def read(self) -> PoseReading:
        """The pose from the newest frame (blocks for at most one frame period)."""

    def close(self) -> None:
        """Release the camera or file."""
