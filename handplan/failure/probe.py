"""Ground truth for the gate: which actions actually drop the object in the sim.

`probe_actions` runs exploration episodes on the planar hand (the same
policy as `handplan.collection.sim`), saves the full simulator state at
probe points (every `stride` steps, and every one of the last
`near_failure` steps before a drop), and from each probe point applies each
candidate action, held for `horizon` steps, from the restored state. A
(state, action) pair "fails" when the hand reports a failure (drop,
actuator limit, overload) within the horizon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handplan.collection.sim import ActionPolicy, CollectionConfig, episode_seed
from handplan.sim.planar_hand import PlanarHand
from handplan.layout import DISCRETE_ACTIONS, STATE_DIM

__all__ = ["ProbeResult", "probe_actions"]


@dataclass
class ProbeResult:
    """M = probe points x candidate actions rows.

    states (M, 13) RUM rows at the probe point, actions (M, 2), failed (M,)
    bool, reason (M,) str ("" when it did not fail), in_grasp (M,) bool:
    the object touched both fingers at the probe point, episode (M,) and
    steps_before_drop (M,) int: how many steps later the exploration episode
    itself failed (-1 if it did not).
    """

    states: np.ndarray
    actions: np.ndarray
    failed: np.ndarray
    reason: np.ndarray
    in_grasp: np.ndarray
    episode: np.ndarray
    steps_before_drop: np.ndarray

    def __len__(self) -> int:
        return len(self.states)

    def subset(self, rows) -> "ProbeResult":
        return ProbeResult(*(getattr(self, f)[rows] for f in
                             ("states", "actions", "failed", "reason", "in_grasp", "episode", "steps_before_drop")))


def probe_actions(obj="cyl35", hand="blue", *, episodes: int = 4, seed: int = 0, actions=DISCRETE_ACTIONS,
                  horizon: int = 5, stride: int = 50, near_failure: int = 12, max_steps: int = 1500,
                  hold_steps: tuple[int, int] = (1, 30), strategy: str = "naive") -> ProbeResult:
    """Probe `actions` (K, 2) from states along `episodes` exploration episodes."""
    actions = np.asarray(actions, dtype=float).reshape(-1, 2)
    config = CollectionConfig(object=str(obj) if isinstance(obj, str) else "cyl35", hand=hand, strategy=strategy,
                              max_episode_steps=max_steps, hold_steps=tuple(hold_steps))
    rows: dict[str, list] = {k: [] for k in ("states", "actions", "failed", "reason", "in_grasp", "episode", "before")}
    prober = None
    for e in range(episodes):
        hand_seed, policy_seed = episode_seed(seed, e).spawn(2)
        sim = PlanarHand(obj, hand, seed=int(np.random.default_rng(hand_seed).integers(2**31)))
        if prober is None:
            prober = PlanarHand(sim.object, sim.params, seed=0)
        policy = ActionPolicy(config, np.random.default_rng(policy_seed))
        if not sim.grasp():
            continue
        observed, snaps, grasped = [], [], []
        for _ in range(max_steps):
            observed.append(sim.observe())
            snaps.append(sim.get_state())
            grasped.append(bool(sim.contacts().all()))
            if not sim.step(policy()).ok:
                break
        n = len(observed)
        dropped = sim.dropped
        picks = set(range(0, n, stride))
        if dropped:
            picks |= set(range(max(0, n - near_failure), n))
        for i in sorted(picks):
            for a in actions:
                prober.set_state(snaps[i])
                reason = ""
                for _ in range(horizon):
                    r = prober.step(a)
                    if not r.ok:
                        reason = r.reason or "failed"
                        break
                rows["states"].append(observed[i])
                rows["actions"].append(a)
                rows["failed"].append(bool(reason))
                rows["reason"].append(reason)
                rows["in_grasp"].append(grasped[i])
                rows["episode"].append(e)
                rows["before"].append(n - 1 - i if dropped else -1)
    if not rows["states"]:
        empty = np.zeros(0)
        return ProbeResult(np.zeros((0, STATE_DIM)), np.zeros((0, 2)), empty.astype(bool), empty.astype(str),
                           empty.astype(bool), empty.astype(int), empty.astype(int))
    return ProbeResult(np.array(rows["states"]), np.array(rows["actions"]), np.array(rows["failed"]),
                       np.array(rows["reason"]), np.array(rows["in_grasp"]), np.array(rows["episode"]),
                       np.array(rows["before"]))
