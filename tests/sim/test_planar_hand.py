"""The pymunk planar hand: grasps, holds, moves the way the real hand does."""

import gc
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pymunk
import pytest

from handplan.sim.hand_params import load_hand
from handplan.sim.planar_hand import PlanarHand
from handplan.layout import STATE_DIM
from handplan.objects import OBJECT_NAMES


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_every_object_is_grasped_and_held_for_30_s(name):
    hand = PlanarHand(name, "blue", seed=1)
    assert hand.grasp(), f"{name}: grasp failed ({hand.failure})"
    positions = []
    for step in range(300):  # 30 s at 10 Hz, actuators still
        result = hand.step((0.0, 0.0))
        assert result.ok, f"{name}: dropped after {step} stall steps ({result.reason})"
        positions.append(hand.observe()[:2])
    assert np.all(hand.contacts())
    # a thin object may tip into a steadier pose after release; after 10 s it stays put
    creep = np.hypot(*(positions[-1] - positions[100]))
    assert creep < 1.0, f"{name} crept {creep:.2f} mm in the last 20 s"


def _held(hand, action, steps):
    rows = [hand.observe()]
    for _ in range(steps):
        assert hand.step(action).ok
        rows.append(hand.observe())
    return np.array(rows)


def test_lateral_actions_move_the_object_in_opposite_directions():
    hand = PlanarHand("cyl35", "blue", seed=0)
    assert hand.grasp()
    start = hand.get_state()
    right = _held(hand, (-1, 1), 100)
    hand.set_state(start)
    left = _held(hand, (1, -1), 100)
    assert right[-1, 0] - right[0, 0] > 3.0
    assert left[-1, 0] - left[0, 0] < -3.0


def test_a_solid_wall_stops_the_object_and_the_hand_jams_against_it():
    # a wall 3 mm right of the grasped cylinder: pushing right jams it there until the load limit
    free = PlanarHand("cyl35", "blue", seed=0)
    assert free.grasp()
    x0 = free.observe()[0]
    walled = PlanarHand("cyl35", "blue", seed=0, walls=[[[x0 + 20.5, 60], [x0 + 60, 60], [x0 + 60, 140],
                                                          [x0 + 20.5, 140]]])
    assert walled.grasp()
    moved_free, moved_walled = _held(free, (-1, 1), 150), _held(walled, (-1, 1), 150)
    assert moved_free[-1, 0] - x0 > 10.0
    assert moved_walled[:, 0].max() - x0 < 3.5
    # the wall survives a state restore (the space is rebuilt)
    walled.set_state(walled.get_state())
    assert len(walled.walls) == 1 and _held(walled, (-1, 1), 5)[:, 0].max() - x0 < 3.5
    for _ in range(400):
        if not walled.step((-1, 1)).ok:
            break
    assert walled.failure == "overload"


def test_loads_rise_when_closing_and_fall_when_opening():
    hand = PlanarHand("poly10", "blue", seed=0)
    assert hand.grasp()
    start = hand.get_state()
    closing = _held(hand, (1, 1), 50)
    assert closing[-1, 11] > closing[0, 11] + 5  # load1 is positive, grows in magnitude
    assert closing[-1, 12] < closing[0, 12] - 5  # load2 is negative, grows in magnitude
    hand.set_state(start)
    opening = _held(hand, (-1, -1), 30)
    assert abs(opening[-1, 11]) < abs(opening[0, 11])
    assert abs(opening[-1, 12]) < abs(opening[0, 12])


def test_observation_layout_and_units():
    hand = PlanarHand("sqr30", "blue", seed=0)
    assert hand.grasp()
    row = hand.observe()
    assert row.shape == (STATE_DIM,)
    assert 0 < row[1] < 200  # object centre in mm
    assert np.all(np.abs(row[3:11]) < 0.3)  # finger markers in metres
    assert -np.pi <= row[2] <= np.pi
    assert row[11] > 0 > row[12]  # signed loads like the real servos'


def test_failure_rules_end_the_episode():
    hand = PlanarHand("cyl35", "blue", seed=0)
    assert hand.grasp()
    start = hand.get_state()
    reasons = set()
    for action in ((1, 1), (-1, -1)):
        hand.set_state(start)
        for _ in range(2000):
            result = hand.step(action)
            if not result.ok:
                reasons.add(result.reason)
                break
        assert hand.dropped
        assert not hand.step((0, 0)).ok  # an ended episode stays ended
    assert reasons == {"overload", "dropped"}


def test_same_seed_same_trajectory_and_state_restore_is_exact():
    rng = np.random.default_rng(5)
    actions = rng.choice([-1.0, 0.0, 1.0], size=(60, 2))

    def run(seed):
        hand = PlanarHand("tri50", "blue", seed=seed)
        hand.grasp()
        return hand, np.array([hand.observe()] + [(hand.step(a), hand.observe())[1] for a in actions])

    h1, a = run(3)
    _, b = run(3)
    np.testing.assert_array_equal(a, b)
    _, c = run(4)
    assert not np.allclose(a[0, :2], c[0, :2])  # the seed changes where the object is offered

    snapshot = h1.get_state()
    outs = []
    for _ in range(2):
        h1.set_state(snapshot)
        outs.append(np.array([(h1.step(a), h1.observe())[1] for a in actions[:20]]))
    np.testing.assert_array_equal(outs[0], outs[1])


def test_presets_differ_like_two_prints_of_one_design():
    blue, red = load_hand("blue"), load_hand("red")
    for fb, fr in zip(blue.fingers, red.fingers):
        for key in ("proximal_length", "distal_length"):
            rel = abs(getattr(fr, key) / getattr(fb, key) - 1)
            assert 0 < rel <= 0.03
        assert fr.stiffness != fb.stiffness
    hb, hr = PlanarHand("cyl35", "blue", seed=0), PlanarHand("cyl35", "red", seed=0)
    assert hb.grasp() and hr.grasp()
    assert not np.allclose(hb.observe(), hr.observe())



def _with_tendon_friction(mn: float):
    import dataclasses

    blue = load_hand("blue")
    return dataclasses.replace(blue, fingers=tuple(dataclasses.replace(f, tendon_friction=mn) for f in blue.fingers))


def _x_moves_after_a_reversal(hand_params, pushes=100, after=(20, 100)):
    hand = PlanarHand("cyl35", hand_params, seed=0)
    assert hand.grasp()
    _held(hand, (1.0, -1.0), pushes)
    x0 = hand.observe()[0]
    rows = _held(hand, (-1.0, 1.0), after[1])
    return rows[after[0], 0] - x0, rows[after[1], 0] - rows[after[1] - 20, 0]


def test_tendon_friction_delays_the_fingers_after_a_reversal_and_shows_in_the_loads():
    early_free, late_free = _x_moves_after_a_reversal(_with_tendon_friction(0.0))
    early, late = _x_moves_after_a_reversal(_with_tendon_friction(1500.0))
    assert early_free > 1.0
    assert early < 0.2 * early_free  # the tendons stick in their guides until the forces differ enough
    assert late == pytest.approx(late_free, rel=0.2)  # then the hand moves at its usual pace
    # the servo feels more than the finger gets while pulling in, less while paying out
    hand = PlanarHand("cyl35", _with_tendon_friction(1500.0), seed=0)
    assert hand.grasp()
    _held(hand, (1.0, 1.0), 30)
    pulling = np.abs(hand.loads()) / hand.params.load_scale - hand.tendon_forces()[[1, 0]]
    _held(hand, (-1.0, -1.0), 80)  # 54 steps to cross the friction band, the fingers held still
    paying_out = np.abs(hand.loads()) / hand.params.load_scale - hand.tendon_forces()[[1, 0]]
    assert np.all(pulling == pytest.approx(1500.0, rel=0.02)) and np.all(paying_out == pytest.approx(-1500.0, rel=0.02))
    snap = hand.get_state()
    hand.set_state(snap)
    assert np.array_equal(hand.get_state(), snap)  # the tendons' places in their guides are state


def test_a_row_is_rebuilt_with_the_tendons_where_the_motion_left_them():
    hand = PlanarHand("cyl35", _with_tendon_friction(1500.0), seed=0)
    assert hand.grasp()
    row = hand.observe()
    for moving, sign in (((1, 1), 1.0), ((-1, -1), -1.0), ((0, 0), 0.0)):
        rebuilt = hand.set_from_observation(row, settle=False, moving=moving)
        assert rebuilt[11:13] == pytest.approx(row[11:13], abs=0.5)  # the servos read the row's loads
        gap = np.abs(rebuilt[11:13]) / hand.params.load_scale - hand.tendon_forces()[[1, 0]]
        assert gap == pytest.approx(np.full(2, sign * 1500.0), abs=1.0)


class _ModelHand(PlanarHand):
    """The tendon model stepped and observed the plain way, through pymunk's own objects: every
    substep, the forces of `_forces` (the tendon law behind the loads and `tendon_forces`) turned
    into the joint torques of the README, τ_distal = R_d·f, τ_proximal = R_p·f - τ_distal, the
    reaction of the distal joint, set by `Body.torque` and stepped by `Space.step`; the markers by
    `local_to_world`, the contacts by `each_arbiter` and the arbiters' shapes."""

    def _substeps(self, count, dt):
        for _ in range(count):
            forces = self._forces(slide=True)[0]
            for i, (prox, dist) in enumerate(self.links):
                fp = self.params.fingers[i]
                s = (-1.0, 1.0)[i] * forces[i]
                prox.torque = s * fp.tendon_radii[0] - s * fp.tendon_radii[1]
                dist.torque = s * fp.tendon_radii[1]
            self.space.step(dt)

    def _load_values(self):
        at_servo = self._forces()[1]
        return [sign * self.params.load_scale * at_servo[finger] for sign, finger in ((1.0, 1), (-1.0, 0))]

    def _marker_values(self):
        out = []
        for link, fraction in ((0, 0.7), (1, 0.25)):  # proximal markers (-x, +x), then distal
            for pair, fp in zip(self.links, self.params.fingers):
                v = pair[link].local_to_world((0.0, fraction * (fp.proximal_length, fp.distal_length)[link]))
                out += [v.x / 1000.0, v.y / 1000.0]
        return out

    def observe(self):
        pos, angle = self.body.position, self.body.angle
        return np.array([pos.x, pos.y, np.arctan2(np.sin(angle), np.cos(angle)), *self._marker_values(),
                         *self._load_values()])

    def _touching(self):
        touching = [False, False]

        def visit(arbiter):
            for shape in arbiter.shapes:
                for i, pair in enumerate(self.links):
                    touching[i] |= shape.body in pair

        self.body.each_arbiter(visit)
        return touching


@pytest.mark.parametrize("friction", [0.0, 1500.0])
def test_the_substep_loop_steps_the_tendon_model_exactly(friction):
    params = _with_tendon_friction(friction)
    fast = PlanarHand("poly6", params, seed=2)
    assert fast.grasp()
    plain = _ModelHand("poly6", params, seed=2)
    plain.set_state(fast.get_state())
    fast.set_state(fast.get_state())  # both from a fresh space
    actions = ((-1, 1), (-1, 1), (1, 1), (1, -1), (1, -1), (-1, -1), (1.5, 0), (0, -1.5))
    for k in range(60):
        a = actions[(k // 3) % len(actions)]
        assert fast.step(a).ok == plain.step(a).ok
        np.testing.assert_array_equal(fast.observe(), plain.observe())
    np.testing.assert_array_equal(fast.get_state(), plain.get_state())
    assert fast.failure is None


@pytest.mark.parametrize("obj, friction", [("cre55", 0.0), ("cyl35", 1500.0)])
def test_whole_episodes_are_the_plain_ways_bit_for_bit(obj, friction):
    # grasp, continuous actions, then opening until the object drops: every row, contact and the end
    params = _with_tendon_friction(friction)
    rng = np.random.default_rng(1)
    actions = np.vstack([np.repeat(rng.uniform(-1.5, 1.5, size=(10, 2)), 5, axis=0), np.tile((-1.0, -1.0), (200, 1))])
    runs = []
    for hand in (PlanarHand(obj, params, seed=4), _ModelHand(obj, params, seed=4)):
        assert hand.grasp()
        rows, touching = [hand.observe()], [hand.contacts()]
        for a in actions:
            ok = hand.step(a).ok
            rows.append(hand.observe())
            touching.append(hand.contacts())
            if not ok:
                break
        runs.append((np.array(rows), np.array(touching), hand.get_state(), hand.failure))
    (rows, touching, state, failure), (plain_rows, plain_touching, plain_state, plain_failure) = runs
    assert failure == plain_failure == "dropped"
    np.testing.assert_array_equal(rows, plain_rows)
    np.testing.assert_array_equal(touching, plain_touching)
    np.testing.assert_array_equal(state, plain_state)
    assert touching[0].all() and not touching[-1].all()


def test_steps_go_around_pymunks_python_code():
    # the substeps, the failure checks, the observation and the state's save and restore call
    # Chipmunk straight: pymunk's Python wrappers (a call per read, write and arbiter) cost most of a
    # step; only the first step after a rebuilt space goes through Space.step, for its body checks
    hand = PlanarHand("cyl35", "blue", seed=0)
    assert hand.grasp()
    package = str(Path(pymunk.__file__).parent)

    def pymunk_calls(run):
        calls = Counter()

        def count(frame, event, arg):
            if event == "call" and frame.f_code.co_filename.startswith(package):
                calls[frame.f_code.co_name] += 1

        gc.collect()  # earlier hands' spaces are freed by the collector, through pymunk's finalizers
        gc.disable()
        sys.setprofile(count)
        try:
            run()
        finally:
            sys.setprofile(None)
            gc.enable()
        return calls

    def steps():
        for _ in range(10):
            assert hand.step((1, -1)).ok
            hand.observe()
            hand.get_state()

    assert pymunk_calls(steps) == Counter()
    state = hand.get_state()
    hand.set_state(state)
    after_rebuild = pymunk_calls(steps)
    assert after_rebuild["step"] == 1 and set(after_rebuild) <= {"step", "add", "body_type", "mass", "moment"}
