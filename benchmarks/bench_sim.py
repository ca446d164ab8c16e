"""Simulator and collection speed, against the reference's Gazebo (about real time).

Prints: transitions/s of one process stepping the planar hand (grasps
included), the real-time factor (10 transitions/s is real time), and the wall
time of a RUM-sized collection with the given number of workers.

The stepping rates (stepping and observing from a grasp; whole episodes with
their grasps, as a collection runs them) are printed beside a baseline
measured in the same run: `WrapperHand`, the planar hand as it was before it
called Chipmunk straight, every read and write through pymunk's Python
wrappers (kept here, the same model and code otherwise). Both give the same
rows bit for bit (checked here too, with and without tendon friction). The two
are measured in alternation, best of `--rounds`, in wall time and in this
process's CPU time (the figure a shared machine disturbs least), with the
Python calls per transition, which the load does not move at all.

A hand of three fingers (the Model-O, `--hand model_o`) beside the T42's
two: stepping and whole collection episodes per core, d = 2 and d = 3
measured in alternation in the same run (`--fingers-only` runs just that).

    python benchmarks/bench_sim.py                       # 300,000 transitions, 2 workers
    python benchmarks/bench_sim.py --transitions 50000 --workers 1
    python benchmarks/bench_sim.py --fingers-only --rounds 3
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import math
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pymunk

from handplan.collection.sim import CollectionConfig, collect, collection_rate, lateral_actions, run_episode
from handplan.sim.hand_params import PRESETS, _preset, load_hand
from handplan.sim.planar_hand import _FAILURES, _LOAD_SIGN, _MARKER_FRACTION, ACTUATOR_FINGER, PlanarHand
from handplan.hardware import sim_hand
from handplan.layout import STATE_DIM
from handplan.stopping import run_script

_body_angle = pymunk.Body.angle.fget  # pymunk's accessors as plain functions, as the baseline used them
_set_torque = pymunk.Body.torque.fset
GAZEBO_RATE = 10.0  # transitions/s of the reference simulation (about real time)
TARGET_RATE = 1000.0
TARGET_STEP_RATE = 5000.0  # transitions/s per core
TARGET_COLLECTION_S = 300.0


class _RebuiltBefore:
    """A rebuilt grasp (`set_from_observation`) as before issue 26: each tendon's constants looked
    up at every substep of its hold; the object's height measured at every rebuild."""

    def _pulling(self, forces, direction):
        return forces, direction

    def _pull_for(self, plan):
        forces, direction = plan
        p = self.params
        for k, finger in enumerate(p.actuator_fingers):
            fp = p.fingers[finger]
            taken = self._taken_up(finger)
            shift = -direction[k] * self._friction_band(fp)
            pull = taken + forces[k] / fp.tendon_gain + 2.0 * shift
            self.phi[k] = p.open_angle + pull / (p.actuator_travel * fp.spool)
            self._guide[finger] = 0.5 * (pull + taken) + shift

    def _offer_height(self):
        half_height = 0.5 * float(np.ptp(self.object.outline[:, 1]))
        return self.params.grasp_height - max(0.0, half_height - 22.0)


class TodayHand(_RebuiltBefore, PlanarHand):
    """The planar hand as it was before issue 26 (the second baseline): every substep through the
    loop over the tendons of any kind (`_substeps_tendons`), not the two frictionless tendons'
    written-out loop; its rebuilt grasps as `_RebuiltBefore` makes them."""

    def _substeps(self, count, dt):
        self._substeps_tendons(count, dt, self._tendon_table())


class WrapperHand(_RebuiltBefore, PlanarHand):
    """The baseline: the planar hand as it stepped before it called Chipmunk straight (the same
    model, the same rows, the same code otherwise): every read and write through pymunk's Python
    wrappers (`Body.angle`, `Body.torque`, `Space.step`, `local_to_world`, `each_arbiter` and its
    Arbiter and Shapes), the tendon forces and the failure checks on numpy arrays."""

    def __init__(self, obj="cyl35", hand=None, seed=None, **kw):
        # a preset's YAML parsed for every new hand, as it was then
        super().__init__(obj, _preset.__wrapped__(hand) if hand in PRESETS else hand, seed, **kw)

    def _build(self):
        super()._build()
        self._finger_of_shape = {shape: i for i, shapes in enumerate(self._link_shapes) for shape in shapes}

    def _tendon_table(self):
        cache = self._tendon_cache
        if cache is not None and cache[0] is self.params:
            return cache[1]
        rows = tuple(row._replace(proximal=self.links[row.finger][0], distal=self.links[row.finger][1])
                     for row in PlanarHand._tendon_table(self))
        self._tendon_cache = (self.params, rows)
        return rows

    def _pulls(self, table):
        p = self.params
        return [(self.phi[k] - p.open_angle) * p.actuator_travel * row.spool for k, row in enumerate(table)]

    def _taken_up(self, finger):
        row = self._tendon_table()[ACTUATOR_FINGER.index(finger)]
        a_prox = _body_angle(row.proximal)
        return (row.radius_proximal * (row.sign * a_prox - row.rest_proximal)
                + row.radius_distal * (row.sign * (_body_angle(row.distal) - a_prox) - row.rest_distal))

    @staticmethod
    def _row_forces(row, pull, guide, slide):
        finger = row.finger
        a_prox = _body_angle(row.proximal)
        taken = (row.radius_proximal * (row.sign * a_prox - row.rest_proximal)
                 + row.radius_distal * (row.sign * (_body_angle(row.distal) - a_prox) - row.rest_distal))
        if not row.sticky:
            f = row.gain * max(pull - taken, 0.0)
            return f, f
        if slide:
            mid, band = 0.5 * (pull + taken), row.band
            g = mid if pull <= taken else guide[finger]
            guide[finger] = min(max(g, mid - band), mid + band)
        g = guide[finger]
        return row.gain_2q * max(g - taken, 0.0), row.gain_2q * max(pull - g, 0.0)

    def _forces(self, slide=False):
        at_finger, at_servo = np.empty(2), np.empty(2)
        table = self._tendon_table()
        for row, pull in zip(table, self._pulls(table)):
            at_finger[row.finger], at_servo[row.finger] = self._row_forces(row, pull, self._guide, slide)
        return at_finger, at_servo

    def _apply_tendons(self, table=None, pulls=None):
        if table is None:
            table = self._tendon_table()
            pulls = self._pulls(table)
        guide = self._guide
        for (finger, prox, dist, s, rest_p, rest_d, r_p, r_d, gain, sticky, gain_2q, band, _), pull in zip(
                table, pulls):
            a_prox = _body_angle(prox)
            taken = r_p * (s * a_prox - rest_p) + r_d * (s * (_body_angle(dist) - a_prox) - rest_d)
            if sticky:
                mid = 0.5 * (pull + taken)
                g = mid if pull <= taken else guide[finger]
                guide[finger] = g = min(max(g, mid - band), mid + band)
                force = gain_2q * max(g - taken, 0.0)
            else:
                force = gain * max(pull - taken, 0.0)
            sf = s * force
            tau_d = sf * r_d
            _set_torque(prox, sf * r_p - tau_d)
            _set_torque(dist, tau_d)

    def _substeps(self, count, dt):
        for _ in range(count):
            self._apply_tendons()
            self.space.step(dt)

    def _physics(self, duration):
        n = self.params.substeps
        dt = duration / n
        table = self._tendon_table()
        pulls = self._pulls(table)
        apply, step = self._apply_tendons, self.space.step
        for _ in range(n):
            apply(table, pulls)
            step(dt)

    def _load_values(self):
        f = self._forces()[1]
        return [_LOAD_SIGN[k] * self.params.load_scale * f[ACTUATOR_FINGER[k]] for k in range(2)]

    def markers(self):
        out = np.empty((4, 2))
        for i, (prox, dist) in enumerate(self.links):
            fp = self.params.fingers[i]
            out[i] = prox.local_to_world((0.0, _MARKER_FRACTION[0] * fp.proximal_length))
            out[2 + i] = dist.local_to_world((0.0, _MARKER_FRACTION[1] * fp.distal_length))
        return out / 1000.0

    def observe(self):
        row = np.empty(STATE_DIM)
        pos = self.body.position
        row[0], row[1] = pos.x, pos.y
        row[2] = math.atan2(math.sin(self.body.angle), math.cos(self.body.angle))
        row[3:11] = self.markers().ravel()
        row[11:13] = self.loads()
        return row

    def _touching(self):
        touching = [False, False]
        finger_of = self._finger_of_shape

        def visit(arbiter):
            for shape in arbiter.shapes:
                i = finger_of.get(shape)
                if i is not None:
                    touching[i] = True

        self.body.each_arbiter(visit)
        return touching

    def get_state(self):
        parts = []
        for b in self._bodies():
            parts += [b.position.x, b.position.y, b.angle, b.velocity.x, b.velocity.y, b.angular_velocity]
        parts += list(self.phi) + list(self._no_contact) + [self.steps, _FAILURES.index(self.failure)]
        parts += list(self._guide)
        return np.array(parts, dtype=float)

    def set_state(self, state):
        s = np.asarray(state, dtype=float)
        self._build()
        for k, b in enumerate(self._bodies()):
            x, y, a, vx, vy, w = s[6 * k: 6 * k + 6]
            b.angle = a
            b.position = (x, y)
            b.velocity = (vx, vy)
            b.angular_velocity = w
        n = 6 * len(self._bodies())
        self.phi = s[n:n + 2].copy()
        self._no_contact = s[n + 2:n + 4].astype(int)
        self.steps = int(s[n + 4])
        self.failure = _FAILURES[int(s[n + 5])]
        self._guide = s[n + 6:n + 8].copy()

    def _check_failure(self):
        p = self.params
        lo, hi = p.actuator_limits
        if any(v < lo or v > hi for v in self.phi.tolist()):
            self.failure = "actuator_limit"
            return
        if any(abs(v) > p.max_load for v in self._load_values()):
            self.failure = "overload"
            return
        touching = np.array(self._touching())
        self._no_contact = np.where(touching, 0, self._no_contact + 1)
        cx, cy = p.palm_center
        far = math.hypot(self.body.position.x - cx, self.body.position.y - cy) > 250.0
        if far or np.any(self._no_contact >= p.drop_no_contact_steps):
            self.failure = "dropped"


def same_rows(obj: str, steps: int = 200, tendon_friction: float = 0.0, baseline=None) -> bool:
    """Both hands (the baseline `WrapperHand` unless given), one grasp and one action sequence: the
    same rows, bit for bit."""
    blue = load_hand("blue")
    hand_params = dataclasses.replace(blue, fingers=tuple(
        dataclasses.replace(f, tendon_friction=tendon_friction) for f in blue.fingers))
    rows = []
    for cls in (PlanarHand, baseline or WrapperHand):
        hand = cls(obj, hand_params, seed=0)
        hand.grasp()
        out = [hand.observe()]
        for i in range(steps):
            hand.step(((-1, 1), (1, -1), (1, 1), (-1, -1))[(i // 7) % 4])
            out.append(hand.observe())
        rows.append(np.array(out))
    return bool(np.array_equal(rows[0], rows[1], equal_nan=True))


def _stepping(hand, steps):
    """`steps` transitions from the hand's grasp, 100 at a time (each from the grasped state), stepped
    and observed as a collection does: lateral pushes, one way then the other (the T42's (-1, 1),
    (1, -1))."""
    assert hand.grasp()
    start = hand.get_state()
    pushes = tuple(tuple(a) for a in lateral_actions(hand.params))
    done = 0
    while done < steps:
        hand.set_state(start)
        for action in pushes * 50:
            hand.step(action)
            hand.observe()
            done += 1
    return done


def _episodes(hand_class, obj, steps):
    """Collection-like episodes (a fresh hand, its grasp, 100 steps observed) until `steps` transitions."""
    done, seed = 0, 0
    while done < steps:
        hand = hand_class(obj, "blue", seed=seed)
        seed += 1
        if not hand.grasp():
            continue
        for i in range(100):
            ok = hand.step(((-1, 1), (1, -1), (1, 1), (-1, -1))[(i // 10) % 4]).ok
            hand.observe()
            done += 1
            if not ok:
                break
    return done


def _collected(hand_class, obj, transitions):
    """Transitions of `run_episode`, a collection's episodes (a new sim hand, its grasp, the policy's
    steps until a drop or the step cap), until `transitions`; `hand_class` as the sim hand's."""
    planar_hand, sim_hand.PlanarHand = sim_hand.PlanarHand, hand_class
    try:
        done, index = 0, 0
        while done < transitions:
            episode = run_episode(CollectionConfig(object=obj, seed=1), index)
            done += 0 if episode is None else len(episode)
            index += 1
    finally:
        sim_hand.PlanarHand = planar_hand
    return done


def rates(run, rounds, candidates=(PlanarHand, WrapperHand)):
    """{candidate (a hand class, or a hand preset): (best transitions/s of wall time, best of this
    process's CPU time)}, the candidates measured in alternation."""
    best = {candidate: [0.0, 0.0] for candidate in candidates}
    for _ in range(rounds):
        for candidate, b in best.items():
            wall, cpu = time.perf_counter(), time.process_time()
            done = run(candidate)
            b[0] = max(b[0], done / (time.perf_counter() - wall))
            b[1] = max(b[1], done / (time.process_time() - cpu))
    return best


def _hand_episodes(obj, hand, transitions):
    """Transitions of a collection's episodes (`run_episode`) on `hand` until `transitions`."""
    done, index = 0, 0
    while done < transitions:
        episode = run_episode(CollectionConfig(object=obj, hand=hand, seed=1), index)
        done += 0 if episode is None else len(episode)
        index += 1
    return done


def fingers_table(objects, rounds):
    """The sim's rate per core for d = 2 (blue) beside d = 3 (model_o), measured in alternation."""
    hands = ("blue", "model_o")
    print(f"\n{'d = 2 (blue) vs d = 3 (model_o), per core':52s} {'wall tr/s':>12s} {'CPU tr/s':>12s}"
          f"   best of {rounds} alternating rounds")
    for obj in objects:
        for label, run in ((f"stepping + observing, {obj}", lambda h: _stepping(PlanarHand(obj, h, seed=0), 3000)),
                           (f"collection's episodes (run_episode), {obj}", lambda h: _hand_episodes(obj, h, 3000))):
            measured = rates(run, rounds, hands)
            for hand in hands:
                d = load_hand(hand).n_fingers
                wall, cpu = measured[hand]
                ratio = "" if hand == hands[0] else \
                    f"   {wall / measured[hands[0]][0]:.2f}x d = 2's (wall), {cpu / measured[hands[0]][1]:.2f}x (CPU)"
                print(f"{f'  d = {d}, {label}':52s} {wall:12.0f} {cpu:12.0f}{ratio}")


def python_calls_per_step(hand_class, obj, steps=200):
    """Python-level function calls (cProfile's count, C functions included) per stepped and observed
    transition: a figure the machine's load does not move."""
    hand = hand_class(obj, "blue", seed=0)
    profile = cProfile.Profile()
    profile.runcall(_stepping, hand, steps)
    return pstats.Stats(profile).total_calls / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--transitions", type=int, default=300_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--object", default="cyl35")
    ap.add_argument("--rounds", type=int, default=5, help="alternating measurements of the stepping rates")
    ap.add_argument("--fingers-only", action="store_true", help="only the d = 2 vs d = 3 rates")
    args = ap.parse_args()
    if args.fingers_only:
        print(f"load: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (1-minute average)")
        fingers_table(dict.fromkeys((args.object, "cre55")), args.rounds)
        print(f"load: {os.getloadavg()[0]:.1f}")
        return

    print(f"load: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (1-minute average)")
    print(f"{'measure':48s} {'handplan':>12s} {'reference':>12s} {'target':>10s}")
    for obj in (args.object, "str40", "cre55"):
        rate = collection_rate(CollectionConfig(object=obj, seed=1), seconds=4.0)
        print(f"{'collection rate, 1 core, ' + obj + ' (tr/s)':48s} {rate:12.0f} {GAZEBO_RATE:12.0f}"
              f" {TARGET_RATE:10.0f}   {rate / GAZEBO_RATE:.0f}x real time")
    print(f"\n{'per core, best of ' + str(args.rounds) + ' alternating rounds':48s} {'wall tr/s':>12s}"
          f" {'CPU tr/s':>12s}")
    for obj in dict.fromkeys((args.object, "cre55")):
        for label, run in ((f"stepping + observing, {obj}", lambda cls: _stepping(cls(obj, "blue", seed=0), 3000)),
                           (f"100-step episodes with their grasps, {obj}", lambda cls: _episodes(cls, obj, 1000)),
                           (f"collection's episodes (run_episode), {obj}", lambda cls: _collected(cls, obj, 3000))):
            measured = rates(run, args.rounds, (PlanarHand, TodayHand, WrapperHand))
            (fast_wall, fast_cpu) = measured[PlanarHand]
            ok = "meets" if fast_wall >= TARGET_STEP_RATE else "misses"
            print(f"{label:48s} {fast_wall:12.0f} {fast_cpu:12.0f}   target {TARGET_STEP_RATE:.0f} (wall: {ok})")
            for cls, what in ((TodayHand, "before issue 26: the generic tendon loop"),
                              (WrapperHand, "through pymunk wrappers")):
                base_wall, base_cpu = measured[cls]
                print(f"{'  baseline: ' + what:48s} {base_wall:12.0f} {base_cpu:12.0f}"
                      f"   {fast_wall / base_wall:.2f}x (wall), {fast_cpu / base_cpu:.2f}x (CPU) faster")
    calls = {cls: python_calls_per_step(cls, args.object) for cls in (PlanarHand, WrapperHand)}
    print(f"{'Python calls per transition':48s} {calls[PlanarHand]:12.0f} {calls[WrapperHand]:12.0f} (baseline)")
    calls[TodayHand] = python_calls_per_step(TodayHand, args.object)
    print(f"{'  before issue 26':48s} {calls[TodayHand]:12.0f}")
    print(f"same rows as the baselines: {same_rows(args.object) and same_rows(args.object, 200, 1500.0)}, "
          f"{same_rows(args.object, baseline=TodayHand) and same_rows('cre55', baseline=TodayHand)}")
    fingers_table(dict.fromkeys((args.object, "cre55")), args.rounds)

    with tempfile.TemporaryDirectory() as tmp:
        config = CollectionConfig(object=args.object, transitions=args.transitions, seed=0)
        t0 = time.perf_counter()
        collect(config, Path(tmp) / "bench.npz", workers=args.workers)
        seconds = time.perf_counter() - t0
    label = f"\ncollect {args.transitions:,} tr, {args.workers} workers (s)"
    print(f"{label:48s} {seconds:12.1f} {args.transitions / GAZEBO_RATE:12.0f} {TARGET_COLLECTION_S:10.0f}"
          f"   {args.transitions / seconds:.0f} tr/s")
    print(f"load: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_sim"))
