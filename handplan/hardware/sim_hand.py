"""`SimHand`: the pymunk planar hand behind the `Hand` protocol."""

from __future__ import annotations

import numpy as np

from handplan.sim.planar_hand import PlanarHand
from handplan.hardware.hand import Applied, HandStatus, StopReason, action_to_send
from handplan.layout import ACTION_LIMIT


class SimHand:
    """A simulated hand holding one object.

    `stop_reason` tells why an episode ended (kinds "dropped", "actuator_limit",
    "overload", "invalid_action", with which actuator and by how much) and `sim`
    gives the planar hand itself to code that needs the full simulator state
    (planners using the sim as propagator). The sim never pauses.
    """

    paused = False
    pause_reason = None

    def __init__(self, obj="cyl35", hand=None, seed: int | None = None):
        self.sim = PlanarHand(obj, hand, seed=seed)
        self.object_name = self.sim.object.name
        self._refused: StopReason | None = None

    @classmethod
    def holding(cls, planar_hand: PlanarHand) -> "SimHand":
        """A SimHand around a planar hand that already holds its object (e.g. a scenario's start)."""
        hand = cls.__new__(cls)
        hand.sim = planar_hand
        hand.object_name = planar_hand.object.name
        hand._refused = None
        return hand

    @property
    def params(self):
        return self.sim.params

    def reset(self, seed: int | None = None) -> None:
        rng = self.sim.rng if seed is None else np.random.default_rng(seed)
        self.sim = PlanarHand(self.sim.object, self.sim.params, seed=None, walls=self.sim.walls)
        self.sim.rng = rng
        self._refused = None

    def grasp(self) -> bool:
        return self.sim.grasp()

    def observe(self) -> np.ndarray:
        return self.sim.observe()

    def apply(self, action) -> Applied:
        d = len(self.sim.phi)
        if self.stop_reason is not None:
            return Applied(np.zeros(d), False, False)
        a = action_to_send(action, d, ACTION_LIMIT)
        if a is None:
            self._refused = StopReason("invalid_action", f"{action!r}, expected {d} finite numbers")
            return Applied(np.zeros(d), False, False)
        return Applied(a, True, self.sim.step(a).ok)

    def dropped(self) -> bool:
        return self.stop_reason is not None

    @property
    def stop_reason(self) -> StopReason | None:
        """Why the hand stopped: which actuator passed its limit or its load limit, and by how much."""
        if self._refused is not None:
            return self._refused
        failure = self.sim.failure
        if failure is None:
            return None
        p = self.sim.params
        if failure == "overload":
            loads = np.abs(self.sim.loads())
            k = int(np.argmax(loads))
            return StopReason("overload", f"actuator {k + 1} load {loads[k]:.0f} > {p.max_load:g}")
        if failure == "actuator_limit":
            lo, hi = p.actuator_limits
            k = int(np.argmax(np.maximum(lo - self.sim.phi, self.sim.phi - hi)))
            return StopReason("actuator_limit", f"actuator {k + 1} at {self.sim.phi[k]:.3f}, outside [{lo:g}, {hi:g}]")
        return StopReason(failure, "the fingers lost the object")

    def status(self) -> HandStatus:
        return HandStatus(self.sim.phi.copy(), np.asarray(self.sim.loads(), dtype=float),
                          np.full(len(self.sim.phi), np.nan))

    @property
    def last_status(self) -> HandStatus:
        return self.status()  # the sim's reading costs nothing

    def release(self) -> None:
        # the simulated hand needs no safe state; opening the actuators ends the episode
        self.sim.phi[:] = self.sim.params.open_angle

    def __enter__(self) -> "SimHand":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
