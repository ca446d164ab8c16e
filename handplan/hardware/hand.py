"""The `Hand` protocol every hand (simulated or real) implements.

Controllers and collectors see only this: they never reach into a simulator
or a servo bus. A hand is a context manager; leaving the `with` block, by any
path, leaves it safe (for a real hand: torque released, gripper open).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Hand(Protocol):
    #: name of the object being manipulated, e.g. "cyl35"
    object_name: str

    def reset(self, seed: int | None = None) -> None:
        """Open the hand and prepare for a new grasp (the sim re-offers the object)."""

    def grasp(self) -> bool:
        """Close until the grasp load is reached; True when the object is held."""

    def observe(self) -> np.ndarray:
        """The current state as one (13,) RUM-layout row."""

    def apply(self, action) -> bool:
        """Apply one 10 Hz action (γ1, γ2); False when the hand stopped (drop, limit)."""

    def dropped(self) -> bool:
        """True once the object is lost or a safety limit ended the episode."""

    def release(self) -> None:
        """Open the gripper / release torque."""

    def __enter__(self) -> "Hand": ...

    def __exit__(self, *exc) -> None: ...
