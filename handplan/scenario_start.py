"""The start of a scenario on a fresh simulated hand: what planners, controllers and environments begin from.

    hand, episode_start, start = scenario_start(scenario)   # a PlanarHand holding the start, two RUM rows
"""

from __future__ import annotations

import numpy as np

from handplan.sim.hand_params import cannot_hold, load_hand
from handplan.sim.planar_hand import PlanarHand
from handplan.errors import InputError
from handplan.scenario import MAX_SEED


def scenario_start(scenario, hand_params=None, seed: int | None = None):
    """Run the scenario's start on a fresh simulated hand.

    Returns (hand, episode_start_row, start_row): the hand holding the start
    state, the RUM row of the episode's first state (the grasp, before any
    start moves; the context of learned models) and the RUM row of the start.
    `hand_params` replaces the scenario's hand (e.g. perturbed parameters) and
    `seed` the grasp's jitter seed.
    """
    sc = scenario
    if seed is not None and not 0 <= seed <= MAX_SEED:
        raise InputError("seed", None, f"expected a grasp seed in [0, {MAX_SEED}], got {seed}")
    hand = PlanarHand(sc.profile(), sc.hand if hand_params is None else hand_params,
                      seed=sc.start.seed if seed is None else seed, walls=sc.sim_walls())
    if sc.start.kind == "state":
        hand.set_from_observation(np.asarray(sc.start.state, dtype=float))
        row = hand.observe()
        return hand, row, row
    if not hand.grasp():
        raise _grasp_failure(sc, hand, sc.start.seed if seed is None else seed)
    first = hand.observe()
    for i, (g1, g2, n) in enumerate(sc.start.moves):
        for _ in range(n):
            r = hand.step((g1, g2))
            if not r.ok:
                raise InputError(sc.source, f"start.moves[{i}]",
                                 f"the hand failed ({r.reason}) during the start moves")
    return hand, first, hand.observe()


#: other grasp seeds tried when a scenario's grasp fails: do the hand parameters hold the object at all?
_PROBE_SEEDS = 4


def _grasp_failure(sc, hand, seed) -> InputError:
    """Why a scenario's grasp failed: this seed's jitter (another one holds) or the hand itself."""
    reason = hand.failure
    for k in range(1, _PROBE_SEEDS + 1):
        other = (int(seed or 0) + k) % (2**31 - 1)
        if PlanarHand(hand.object, hand.params, seed=other, walls=hand.walls).grasp():
            return InputError(sc.source, "start.grasp.seed", f"the grasp with seed {seed} did not hold "
                                                             f"{hand.object.name} ({reason}); seed {other} does")
    # name the scenario's hand file, unless the caller replaced its parameters
    spec = sc.hand if load_hand(sc.hand) == hand.params else hand.params
    return cannot_hold(spec, hand.object.name, reason, _PROBE_SEEDS + 1)
