"""Simulator and collection speed, against the reference's Gazebo (about real time).

Prints: transitions/s of one process stepping the planar hand (grasps
included), the real-time factor (10 transitions/s is real time), and the wall
time of a RUM-sized collection with the given number of workers.

The stepping rate is printed beside a baseline measured in the same run:
`PerSubstepHand`, the planar hand's tendon and failure-check code as it was
before its substep loop was restructured (kept here, the same model). Both
give the same rows bit for bit (checked here too, with and without tendon
friction). The two are measured in alternation, best of `--rounds`, so a
busy machine slows both alike.

    python benchmarks/bench_sim.py                       # 300,000 transitions, 2 workers
    python benchmarks/bench_sim.py --transitions 50000 --workers 1
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from handplan.data.collection import CollectionConfig, collect, collection_rate
from handplan.dynamics.hand_params import load_hand
from handplan.dynamics.planar_hand import _FLEX_SIGN, _LOAD_SIGN, ACTUATOR_FINGER, PlanarHand
from handplan.stopping import run_script

GAZEBO_RATE = 10.0  # transitions/s of the reference simulation (about real time)
TARGET_RATE = 1000.0
TARGET_COLLECTION_S = 300.0


class PerSubstepHand(PlanarHand):
    """The baseline: the planar hand's tendon code as it stepped before its substep loop was
    restructured (the same model, the same rows): every substep each tendon's ends recomputed
    from the parameters, the forces gathered in arrays, the torques written through pymunk's
    attributes; the failure checks on numpy arrays."""

    def _taken_up(self, finger):
        fp = self.params.fingers[finger]
        prox, dist = self.links[finger]
        s = _FLEX_SIGN[finger]
        q1 = s * prox.angle - fp.rest_angles[0]
        q2 = s * (dist.angle - prox.angle) - fp.rest_angles[1]
        return fp.tendon_radii[0] * q1 + fp.tendon_radii[1] * q2

    def _tendon_ends(self, k):
        p = self.params
        finger = ACTUATOR_FINGER[k]
        pull = (self.phi[k] - p.open_angle) * p.actuator_travel * p.fingers[finger].spool
        return pull, self._taken_up(finger)

    def _forces(self, slide=False):
        at_finger, at_servo = np.empty(2), np.empty(2)
        for k, finger in enumerate(ACTUATOR_FINGER):
            fp = self.params.fingers[finger]
            pull, taken = self._tendon_ends(k)
            if fp.tendon_friction <= 0.0:
                at_finger[finger] = at_servo[finger] = fp.tendon_gain * max(pull - taken, 0.0)
                continue
            if slide:
                mid, band = 0.5 * (pull + taken), self._friction_band(fp)
                guide = mid if pull <= taken else self._guide[finger]
                self._guide[finger] = min(max(guide, mid - band), mid + band)
            at_finger[finger] = 2.0 * fp.tendon_gain * max(self._guide[finger] - taken, 0.0)
            at_servo[finger] = 2.0 * fp.tendon_gain * max(pull - self._guide[finger], 0.0)
        return at_finger, at_servo

    def _apply_tendons(self, table=None, pulls=None):
        forces = self._forces(slide=True)[0]
        for i, (prox, dist) in enumerate(self.links):
            fp = self.params.fingers[i]
            s = _FLEX_SIGN[i] * forces[i]
            tau_p = s * fp.tendon_radii[0]
            tau_d = s * fp.tendon_radii[1]
            prox.torque = tau_p - tau_d
            dist.torque = tau_d

    def _physics(self, duration):
        n = self.params.substeps
        dt = duration / n
        for _ in range(n):
            self._apply_tendons()
            self.space.step(dt)

    def loads(self):
        f = self._forces()[1]
        return np.array([_LOAD_SIGN[k] * self.params.load_scale * f[ACTUATOR_FINGER[k]] for k in range(2)])

    def contacts(self):
        touching = [False, False]

        def visit(arbiter):
            for shape in arbiter.shapes:
                for i in range(2):
                    if shape in self._link_shapes[i]:
                        touching[i] = True

        self.body.each_arbiter(visit)
        return np.array(touching)

    def _check_failure(self):
        p = self.params
        lo, hi = p.actuator_limits
        if np.any(self.phi < lo) or np.any(self.phi > hi):
            self.failure = "actuator_limit"
            return
        if np.any(np.abs(self.loads()) > p.max_load):
            self.failure = "overload"
            return
        touching = self.contacts()
        self._no_contact = np.where(touching, 0, self._no_contact + 1)
        cx, cy = p.palm_center
        far = math.hypot(self.body.position.x - cx, self.body.position.y - cy) > 250.0
        if far or np.any(self._no_contact >= p.drop_no_contact_steps):
            self.failure = "dropped"


def same_rows(obj: str, steps: int = 200, tendon_friction: float = 0.0) -> bool:
    """Both hands, one grasp and one action sequence: the same rows, bit for bit."""
    blue = load_hand("blue")
    hand_params = dataclasses.replace(blue, fingers=tuple(
        dataclasses.replace(f, tendon_friction=tendon_friction) for f in blue.fingers))
    rows = []
    for cls in (PlanarHand, PerSubstepHand):
        hand = cls(obj, hand_params, seed=0)
        hand.grasp()
        out = [hand.observe()]
        for i in range(steps):
            hand.step(((-1, 1), (1, -1), (1, 1), (-1, -1))[(i // 7) % 4])
            out.append(hand.observe())
        rows.append(np.array(out))
    return bool(np.array_equal(rows[0], rows[1], equal_nan=True))


def step_rate(obj: str, steps: int = 3000, hand_class=PlanarHand) -> float:
    hand = hand_class(obj, "blue", seed=0)
    hand.grasp()
    start = hand.get_state()
    t0 = time.perf_counter()
    done = 0
    while done < steps:
        hand.set_state(start)
        for action in ((-1, 1), (1, -1)) * 50:
            hand.step(action)
            done += 1
    return done / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--transitions", type=int, default=300_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--object", default="cyl35")
    ap.add_argument("--rounds", type=int, default=3, help="alternating measurements of the stepping rates")
    args = ap.parse_args()

    print(f"{'measure':44s} {'handplan':>12s} {'reference':>12s} {'target':>10s}")
    for obj in (args.object, "str40", "cre55"):
        rate = collection_rate(CollectionConfig(object=obj, seed=1), seconds=4.0)
        print(f"{'collection rate, 1 core, ' + obj + ' (tr/s)':44s} {rate:12.0f} {GAZEBO_RATE:12.0f} {TARGET_RATE:10.0f}"
              f"   {rate / GAZEBO_RATE:.0f}x real time")
    rates = {PlanarHand: 0.0, PerSubstepHand: 0.0}
    for _ in range(args.rounds):
        for cls in rates:
            rates[cls] = max(rates[cls], step_rate(args.object, hand_class=cls))
    fast, base = rates[PlanarHand], rates[PerSubstepHand]
    print(f"{'stepping only, 1 core (tr/s)':44s} {fast:12.0f} {GAZEBO_RATE:12.0f}")
    print(f"{'  baseline: tendons per substep (tr/s)':44s} {base:12.0f}"
          f"   {fast / base:.2f}x faster; same rows: {same_rows(args.object) and same_rows(args.object, 200, 1500.0)}")

    with tempfile.TemporaryDirectory() as tmp:
        config = CollectionConfig(object=args.object, transitions=args.transitions, seed=0)
        t0 = time.perf_counter()
        collect(config, Path(tmp) / "bench.npz", workers=args.workers)
        seconds = time.perf_counter() - t0
    label = f"collect {args.transitions:,} tr, {args.workers} workers (s)"
    print(f"{label:44s} {seconds:12.1f} {args.transitions / GAZEBO_RATE:12.0f} {TARGET_COLLECTION_S:10.0f}"
          f"   {args.transitions / seconds:.0f} tr/s")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_sim"))
