"""The T42's golden rows: what the planar T42 and its collection produced before the hand of d fingers.

`golden_arrays()` steps the sim the ways every T42 figure rests on: collection episodes (both
presets, cyl35 and cre55, naive and shoot, discrete and continuous actions), a hand with tendon
friction stepped and saved, a row rebuilt from an observation, and the sha256 of two whole
`collect` runs. `tests/test_t42_golden.py`
checks today's code gives the stored arrays bit for bit. Regenerate only for a change meant to
move the T42's rows (and say so in the commit):

    python tests/golden/t42_golden.py      # writes tests/golden/t42_golden.npz
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
import tempfile
from pathlib import Path

import numpy as np

from handplan.collection.sim import CollectionConfig, collect, run_episode
from handplan.data.dataset import ARRAYS
from handplan.sim.hand_params import load_hand
from handplan.sim.planar_hand import PlanarHand

GOLDEN = Path(__file__).with_name("t42_golden.npz")
#: (object, hand, strategy, actions) of the collection episodes
EPISODES = (("cyl35", "blue", "naive", "discrete"), ("cre55", "blue", "shoot", "discrete"),
            ("cyl35", "red", "shoot", "continuous"), ("cre55", "red", "naive", "continuous"))
STEPS = 120  # per episode: enough to cross several held actions, small enough to store
COLLECTED = 2000  # transitions of each whole collection hashed


def golden_arrays() -> dict[str, np.ndarray]:
    out = {}
    for obj, hand, strategy, actions in EPISODES:
        config = CollectionConfig(object=obj, hand=hand, strategy=strategy, actions=actions, seed=3,
                                  max_episode_steps=STEPS)
        for index in range(2):
            episode = run_episode(config, index)
            key = f"{obj}_{hand}_{strategy}_{actions}_{index}"
            out[key + "_next_states"] = episode.next_states
            out[key + "_actions"] = episode.actions
    blue = load_hand("blue")
    sticky = dataclasses.replace(blue, fingers=tuple(dataclasses.replace(f, tendon_friction=1500.0)
                                                     for f in blue.fingers))
    hand = PlanarHand("poly6", sticky, seed=2)
    hand.grasp()
    rows = [hand.observe()]
    for k in range(80):
        hand.step(((-1, 1), (1, 1), (1, -1), (-1, -1), (1.5, 0), (0, -1.5))[(k // 5) % 6])
        rows.append(hand.observe())
    out["friction_rows"] = np.array(rows)
    out["friction_state"] = hand.get_state()
    rebuilt = PlanarHand("cyl35", "blue", seed=0)
    out["rebuilt_row"] = rebuilt.set_from_observation(out["cyl35_blue_naive_discrete_0_next_states"][-1])
    return out


def collection_digests(folder: Path) -> dict[str, np.ndarray]:
    """sha256 of the arrays `collect` writes for cyl35 and cre55 (fixed seeds, a shoot run with continuous
    actions among them): every row of a whole run, in a few bytes."""
    out = {}
    for obj, strategy, actions in (("cyl35", "naive", "discrete"), ("cre55", "shoot", "continuous")):
        config = CollectionConfig(object=obj, strategy=strategy, actions=actions, transitions=COLLECTED, seed=11)
        data = collect(config, folder / f"{obj}.npz", workers=1)
        digest = hashlib.sha256()
        for name in ARRAYS:
            digest.update(np.ascontiguousarray(getattr(data, name)).tobytes())
        out[f"collect_{obj}_sha256"] = np.array(digest.hexdigest())
    return out


if __name__ == "__main__":
    arrays = golden_arrays()
    with tempfile.TemporaryDirectory() as tmp:
        arrays.update(collection_digests(Path(tmp)))
    np.savez_compressed(GOLDEN, **arrays)
    print(f"wrote {GOLDEN}: {len(arrays)} arrays, {sum(a.size for a in arrays.values())} numbers")
    sys.exit(0)
