"""The `Hand` protocol every hand (simulated, emulated or real) implements.

Controllers, collectors and the episode loop see only this: they never reach
into a simulator or a servo bus. A hand is a context manager; leaving the
`with` block, by any path, leaves it safe (for a real hand: torque released,
gripper open).

Why a hand stopped is a `StopReason`: a kind from one set (`STOP_KINDS`) and
a free detail. The kinds say what callers act on: `DROP_KINDS` (the object
was lost), `LIMIT_KINDS` (an actuator or load limit: the last step is a
failure too, as in the sim) and `FAULT_KINDS` (the hand or its sensing
stopped; not the object's doing). The episode loop adds its own ends
(`LOOP_KINDS`: the goal, the step cap, ...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

#: the object was lost: it fell, the camera lost it, it left the grasp region, the loads collapsed
DROP_KINDS = ("dropped", "object_lost", "outside_region", "loads_collapsed")
#: a safety limit ended the episode: an actuator angle or a load
LIMIT_KINDS = ("actuator_limit", "overload")
#: the hand or its sensing stopped (a fault, a refusal, the heat), not the object's doing
FAULT_KINDS = ("bus", "servo_fault", "camera", "watchdog", "overheated", "temperature", "not_ready",
               "invalid_action", "reset_failed", "grasp_failed")
#: ends the episode loop names itself
LOOP_KINDS = ("goal", "step_cap", "actions_done", "lost_tracking", "interrupted")
STOP_KINDS = DROP_KINDS + LIMIT_KINDS + FAULT_KINDS + LOOP_KINDS
#: ends whose last transition is a failure (what a failure classifier learns)
FAILURE_KINDS = DROP_KINDS + LIMIT_KINDS


@dataclass(frozen=True)
class StopReason:
    """Why an episode or a hand stopped: `kind` (one of `STOP_KINDS`) and what happened, in words."""

    kind: str
    detail: str = ""

    def __post_init__(self):
        if self.kind not in STOP_KINDS:
            raise ValueError(f"unknown stop kind {self.kind!r}; expected one of {', '.join(STOP_KINDS)}")

    @property
    def is_drop(self) -> bool:
        return self.kind in DROP_KINDS

    @property
    def is_failure(self) -> bool:
        return self.kind in FAILURE_KINDS

    @property
    def is_fault(self) -> bool:
        return self.kind in FAULT_KINDS

    @classmethod
    def parse(cls, text: str) -> "StopReason":
        """A reason as written in a file ("kind: detail"); ValueError for a kind not of the set."""
        kind, _, detail = str(text).partition(":")
        return cls(kind.strip(), detail.strip())

    def __str__(self) -> str:
        return f"{self.kind}: {self.detail}" if self.detail else self.kind


@dataclass(frozen=True)
class Applied:
    """What `Hand.apply` did.

    action: what the actuators were sent (clipped to their range; zeros when nothing was sent).
    sent: whether it reached them (False: refused, faulted, or held still).
    ok: whether the hand goes on (False: it stopped, its `stop_reason` says why; a move that ended in a
    drop or at a limit was sent and is not ok).
    """

    action: np.ndarray
    sent: bool
    ok: bool

    @property
    def held(self) -> bool:
        """The hand holds still instead (a real hand paused for its servos' heat): the action never ran."""
        return self.ok and not self.sent


def action_to_send(action, d: int, limit: float) -> np.ndarray | None:
    """`action` as the d floats to send, clipped to ±limit (an action inside is sent as given), or None when
    it is not d finite numbers (a hand refuses it: "invalid_action").

    Checked on Python floats: numpy's checks cost more than the rest of a sim step's bookkeeping.
    """
    try:
        a = np.asarray(action, dtype=float)
    except (TypeError, ValueError):
        return None
    if a.size != d:
        return None
    a = a.reshape(d)
    values = a.tolist()
    if not all(math.isfinite(v) for v in values):
        return None
    return np.clip(a, -limit, limit) if max(map(abs, values)) > limit else a


@dataclass(frozen=True)
class HandStatus:
    """One reading of the actuators, in actuator order (a sim's temperatures are NaN)."""

    angles: np.ndarray  # (d,) normalized actuator angles
    loads: np.ndarray  # (d,) RUM load units
    temperatures: np.ndarray  # (d,) °C


@runtime_checkable
class Hand(Protocol):
    #: name of the object being manipulated, e.g. "cyl35"
    object_name: str
    #: why the hand stopped, None while it goes on
    stop_reason: StopReason | None

    def reset(self, seed: int | None = None) -> None:
        """Open the hand and prepare for a new grasp (the sim re-offers the object)."""

    def grasp(self) -> bool:
        """Close until the grasp load is reached; True when the object is held."""

    def observe(self) -> np.ndarray:
        """The current state as one RUM-layout row."""

    def apply(self, action) -> Applied:
        """Apply one 10 Hz action (γ1, ..., γd) and say what was sent."""

    def dropped(self) -> bool:
        """True once the hand stopped (the object lost, a limit, a fault): `stop_reason` says why."""

    @property
    def paused(self) -> bool:
        """True while the hand holds still (a real hand's servos cooling); `pause_reason` says why."""

    @property
    def pause_reason(self) -> str | None: ...

    def status(self) -> HandStatus:
        """A fresh reading of the actuators."""

    @property
    def last_status(self) -> HandStatus | None:
        """The latest reading made (by `observe`/`apply`), None before the first."""

    def release(self) -> None:
        """Open the gripper / release torque."""

    def __enter__(self) -> "Hand": ...

    def __exit__(self, *exc) -> None: ...
