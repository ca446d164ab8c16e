"""The blue preset against the real blue hand's validation paths."""

import numpy as np
import pytest

from handplan.bench.fidelity import format_table, real_action_effects, sim_action_effects
from handplan.data.rum import read_validation_paths
from handplan.sim.planar_hand import PlanarHand
from handplan.layout import DISCRETE_ACTIONS

LATERAL = {(-1.0, 1.0): +1, (1.0, -1.0): -1}
#: below this mean change per step (load units) the real data shows no direction
LOAD_NOISE = 0.1


@pytest.fixture(scope="module")
def blue_files(rum_dir):
    files = sorted(f for f in rum_dir.glob("testpaths_*_d_v0.pkl") if "_red" not in f.name)
    if not files:
        pytest.skip(f"no blue-hand validation files in {rum_dir}")
    return files


@pytest.fixture(scope="module")
def effects(blue_files):
    return real_action_effects(blue_files), sim_action_effects("cyl35", "blue", steps=100, grasps=2)


def test_lateral_actions_move_like_the_real_hand(effects):
    real, sim = effects
    print("\n" + format_table(real, sim))
    for i, a in enumerate(map(tuple, DISCRETE_ACTIONS)):
        if a not in LATERAL:
            continue
        assert np.sign(real.mean[i, 0]) == LATERAL[a]  # the real data says so
        assert np.sign(sim.mean[i, 0]) == LATERAL[a]
        ratio = sim.mean[i, 0] / real.mean[i, 0]
        assert 1 / 3 <= ratio <= 3, f"{a}: sim lateral speed {sim.mean[i, 0]:.3f} vs real {real.mean[i, 0]:.3f}"


def test_load_changes_have_the_real_signs(effects):
    real, sim = effects
    checked = 0
    for i, a in enumerate(DISCRETE_ACTIONS):
        for j, col in ((2, "load1"), (3, "load2")):
            if real.count[i] == 0 or abs(real.mean[i, j]) < LOAD_NOISE:
                continue  # action unseen in the real data, or no clear direction there
            checked += 1
            assert np.sign(sim.mean[i, j]) == np.sign(real.mean[i, j]), \
                f"{tuple(a)} {col}: sim {sim.mean[i, j]:+.3f} vs real {real.mean[i, j]:+.3f}"
    assert checked >= 10


def test_grasp_and_workspace_overlap_the_real_paths(blue_files):
    paths = read_validation_paths([f for f in blue_files if "cyl35" in f.name][0])
    real = np.vstack(paths.state_paths)[:, :2]
    starts = np.array([s[0, :2] for s in paths.state_paths])
    lo, hi = np.nanmin(real, axis=0), np.nanmax(real, axis=0)

    hand = PlanarHand("cyl35", "blue", seed=0)
    assert hand.grasp()
    start = hand.observe()[:2]
    assert np.all(np.abs(start - starts.mean(axis=0)) < 6.0), f"sim grasp at {start}, real at {starts.mean(0)}"
    snapshot = hand.get_state()
    reached = [start]
    for action in ((-1, 1), (1, -1)):
        hand.set_state(snapshot)
        for _ in range(1000):
            if not hand.step(action).ok:
                break
            reached.append(hand.observe()[:2])
    reached = np.array(reached)
    s_lo, s_hi = reached.min(axis=0), reached.max(axis=0)
    overlap = np.clip(np.minimum(hi, s_hi) - np.maximum(lo, s_lo), 0, None)
    # the sim's lateral reach covers most of the real paths' x extent, within their y band
    assert overlap[0] >= 0.7 * (hi[0] - lo[0]), (s_lo, s_hi, lo, hi)
    assert overlap[1] >= 0.5 * (s_hi[1] - s_lo[1]), (s_lo, s_hi, lo, hi)
