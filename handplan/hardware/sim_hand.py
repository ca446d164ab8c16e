"""`SimHand`: the pymunk planar hand behind the `Hand` protocol."""

from __future__ import annotations

import numpy as np

from handplan.dynamics.planar_hand import PlanarHand


class SimHand:
    """A simulated Model T42 holding one object.

    `failure_reason` tells why an episode ended ("dropped", "actuator_limit",
    "overload") and `sim` gives the planar hand itself to code that needs the
    full simulator state (planners using the sim as propagator).
    """

    def __init__(self, obj="cyl35", hand=None, seed: int | None = None):
        self._obj, self._hand = obj, hand
        self.sim = PlanarHand(obj, hand, seed=seed)
        self.object_name = self.sim.object.name

    @classmethod
    def holding(cls, planar_hand: PlanarHand) -> "SimHand":
        """A SimHand around a planar hand that already holds its object (e.g. a scenario's start)."""
        hand = cls.__new__(cls)
        hand._obj, hand._hand = planar_hand.object, planar_hand.params
        hand.sim = planar_hand
        hand.object_name = planar_hand.object.name
        return hand

    @property
    def params(self):
        return self.sim.params

    def reset(self, seed: int | None = None) -> None:
        rng = self.sim.rng if seed is None else np.random.default_rng(seed)
        self.sim = PlanarHand(self.sim.object, self.sim.params, seed=None, walls=self.sim.walls)
        self.sim.rng = rng

    def grasp(self) -> bool:
        return self.sim.grasp()

    def observe(self) -> np.ndarray:
        return self.sim.observe()

    def apply(self, action) -> bool:
        return self.sim.step(action).ok

    def dropped(self) -> bool:
        return self.sim.dropped

    @property
    def failure_reason(self) -> str | None:
        return self.sim.failure

    @property
    def stop_reason(self) -> str | None:
        """Why the hand stopped, as every `Hand` says it ("category: detail"): which actuator passed
        its limit or its load limit, and by how much."""
        failure = self.sim.failure
        if failure not in ("actuator_limit", "overload"):
            return failure
        p = self.sim.params
        if failure == "overload":
            loads = np.abs(self.sim.loads())
            k = int(np.argmax(loads))
            return f"overload: actuator {k + 1} load {loads[k]:.0f} > {p.max_load:g}"
        lo, hi = p.actuator_limits
        k = int(np.argmax(np.maximum(lo - self.sim.phi, self.sim.phi - hi)))
        return f"actuator_limit: actuator {k + 1} at {self.sim.phi[k]:.3f}, outside [{lo:g}, {hi:g}]"

    def release(self) -> None:
        # the simulated hand needs no safe state; opening the actuators ends the episode
        self.sim.phi[:] = self.sim.params.open_angle

    def __enter__(self) -> "SimHand":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
