"""The planar hand: d tendon-driven, spring-jointed fingers in pymunk (the Model T42, d = 2; the
Model-O, d = 3).

Frame and units: the hand frame of the RUM data (x to the right, y out of the
palm), millimetres, kilograms, seconds; forces in mN. The object is held
between the fingers' distal links.

Underactuation follows the reference model: each tendon carries a force
f = Q·φ, φ the tendon's stretch (actuator pull minus the length the finger's
joints take up, R·(q - q_rest)), and drives its two joints with torques
τ = R·f - K·(q - q_rest) - D·q̇, R the tendon's moment arms at the two joints
(the 2d x d distribution matrix, one column per tendon). The springs and
dampers are pymunk constraints; the tendon torques are applied every
physics substep.

Each finger stands on one side of the palm (`HandParams.finger_sides`) and
flexes towards the other; fingers on one side sit side by side in depth
(the Model-O's two fingers opposing its thumb), so they pass each other in
the plane and all touch the object. Actuator k pulls finger
`HandParams.actuator_fingers[k]`. On the T42, as on the real hand, actuator
1 drives the +x finger and actuator 2 the -x finger: action (-1, 1) moves
the object towards +x. Loads are signed like the real servos' (positive on
a +x finger's actuator, negative on a -x finger's when pulling). Markers
f1..fd are the fingers' proximal links, f(d+1)..f(2d) their distal links
(the T42's f1..f4: -x proximal, +x proximal, -x distal, +x distal). The
object counts as dropped once one side of the palm has had no finger on it
for `drop_no_contact_steps` steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pymunk
from pymunk._chipmunk import ffi as _ffi
from pymunk._chipmunk import lib as _cp

from handplan.sim.hand_params import HandParams, load_hand
from handplan.errors import InputError
from handplan.layout import body_angle, hand_layout
from handplan.objects import get_object

# collision categories
_PALM, _LINK, _OBJECT, _WALL = 0b0001, 0b0010, 0b0100, 0b1000
#: the T42's: actuator k drives finger ACTUATOR_FINGER[k] (finger 0 is the -x finger); a hand's own
#: are its `HandParams.actuator_fingers`
ACTUATOR_FINGER = HandParams().actuator_fingers
#: the T42's load signs, per actuator: its finger's palm side (a -x finger's servo is mirrored)
_LOAD_SIGN = tuple(HandParams().finger_sides[f] for f in ACTUATOR_FINGER)
#: marker positions as fractions along (proximal, distal) link length
_MARKER_FRACTION = (0.7, 0.25)
_GRASP_RATE = 0.004  # normalized closing per control step during the grasp
_GRASP_MAX_STEPS = 400
_SETTLE_STEPS = 10
#: rebuilding a state from a row: control steps the fingers close on the held object, then
#: control steps the released object settles (see `set_from_observation`)
_REBUILD_HOLD_STEPS = 5
_REBUILD_SETTLE_STEPS = 15
_TALL_HALF_HEIGHT = 22.0  # mm: objects taller than twice this are offered lower
# Chipmunk's C functions called straight through pymunk's cffi module: the substep loop and the
# per-step reads skip pymunk's Python wrappers (a Python call per read or write, Space.step's
# bookkeeping), most of a step's time otherwise. The same C calls in the same order: the same rows.
_cp_angle = _cp.cpBodyGetAngle
_cp_set_torque = _cp.cpBodySetTorque
_cp_step = _cp.cpSpaceStep
_cp_local_to_world = _cp.cpBodyLocalToWorld
_cp_position = _cp.cpBodyGetPosition
_cp_velocity = _cp.cpBodyGetVelocity
_cp_angular_velocity = _cp.cpBodyGetAngularVelocity
_cp_set_angle = _cp.cpBodySetAngle
_cp_set_position = _cp.cpBodySetPosition
_cp_set_velocity = _cp.cpBodySetVelocity
_cp_set_angular_velocity = _cp.cpBodySetAngularVelocity
_cp_arbiter_bodies = _cp.cpArbiterGetBodies
_cp_each_arbiter = _cp.cpBodyEachArbiter


@dataclass
class StepResult:
    ok: bool
    reason: str | None = None  # why the episode ended: "dropped", "actuator_limit", "overload"


class PlanarHand:
    """A pymunk hand of d fingers (the Model T42 by default) holding one object.

    Typical use::

        hand = PlanarHand("cyl35", "blue", seed=0)
        hand.grasp()
        ok = hand.step((-1, 1))
        row = hand.observe()          # (13,) RUM layout; a hand of d fingers: in `hand.layout`
        snap = hand.get_state(); ...; hand.set_state(snap)
    """

    def __init__(self, obj="cyl35", hand: str | HandParams | dict | None = None, seed: int | None = None,
                 control_period: float = 0.1, walls=()):
        self.object = obj if hasattr(obj, "convex_parts") else get_object(str(obj))
        self._half_height = 0.5 * float(np.ptp(self.object.outline[:, 1]))  # mm (every rebuild asks)
        self.params = load_hand(hand)
        self.layout = hand_layout(self.params.n_fingers)
        self._observes_actuators = self.layout.actuator_angles is not None  # not the T42's RUM rows
        self.control_period = control_period
        # solid obstacles (convex polygons, mm, hand frame) that the object bumps into
        self.walls = tuple(np.asarray(w, dtype=float).reshape(-1, 2) for w in walls)
        self.rng = np.random.default_rng(seed)
        self._build()

    # --- construction -------------------------------------------------------

    def _build(self) -> None:
        p = self.params
        space = pymunk.Space()
        space.gravity = p.gravity
        space.iterations = p.solver_iterations
        space.damping = 1.0
        self.space = space
        cx, cy = p.palm_center
        self._palm_shape = pymunk.Segment(space.static_body, (cx - p.base_separation, cy - 2.0),
                                          (cx + p.base_separation, cy - 2.0), 2.0)
        self._palm_shape.friction = 0.5
        self._palm_shape.filter = pymunk.ShapeFilter(categories=_PALM, mask=_OBJECT)
        space.add(self._palm_shape)
        for poly in self.walls:
            # the object meets the walls; the fingers pass them (they work above the task's plane)
            wall = pymunk.Poly(space.static_body, [tuple(v) for v in poly])
            wall.friction = p.object_friction
            wall.filter = pymunk.ShapeFilter(categories=_WALL, mask=_OBJECT)
            space.add(wall)

        self.links: list[tuple[pymunk.Body, pymunk.Body]] = []
        self._link_shapes: list[list[pymunk.Shape]] = []
        self._bases: list[tuple[float, float]] = []
        for side, fp in zip(p.finger_sides, p.fingers):
            base = (cx + side * p.base_separation / 2.0, cy)
            sign = side  # flexion: clockwise on the -x side, counter-clockwise on the +x side
            group = 1 if side < 0 else 2  # fingers on one side sit side by side in depth: they pass each other
            a_prox = sign * fp.rest_angles[0]
            a_dist = a_prox + sign * fp.rest_angles[1]
            prox = self._make_link(fp.proximal_length, fp.link_width, fp.link_mass[0], fp.pad_friction, group)
            prox.angle = a_prox  # angle first: pymunk rotates a body about its centre of gravity
            prox.position = base
            tip = prox.local_to_world((0.0, fp.proximal_length))
            dist = self._make_link(fp.distal_length, fp.link_width, fp.link_mass[1], fp.pad_friction, group)
            dist.angle = a_dist
            dist.position = tip
            space.add(prox, *prox.shapes, dist, *dist.shapes)
            self._bases.append(base)
            self.links.append((prox, dist))
            self._link_shapes.append(list(prox.shapes) + list(dist.shapes))

        self._constraints: list[pymunk.Constraint] = []
        self._add_constraints()
        self.body = self._make_object()
        space.add(self.body, *self.body.shapes)
        d = p.n_fingers
        self.phi = np.full(d, self.params.open_angle)  # normalized actuator angles, actuator order
        self._guide = np.zeros(d)  # mm: where each tendon sits in its guide (finger order; with friction)
        self._no_contact = np.zeros(2, dtype=int)  # per palm side (-x, +x): steps without a finger on the object
        # the fingers of each palm side, for the drop rule (None on a hand of one finger a side)
        self._side_fingers = None if d == 2 else tuple(
            tuple(i for i, s in enumerate(p.finger_sides) if s == side) for side in (-1.0, 1.0))
        self.steps = 0
        self.failure: str | None = None
        self._tendon_cache = None  # (params, table) of `_tendon_table`, for these bodies
        self._bodies_added = True  # until the next step (see `_substeps`)
        # the finger of each link's Chipmunk body; a link's shapes are its finger's (see `contacts`)
        self._finger_of_body = {link._body: i for i, pair in enumerate(self.links) for link in pair}
        self._arbiter_scratch = (self._finger_of_body, _ffi.new("cpBody *[1]"), _ffi.new("cpBody *[1]"))
        # each marker's link and place on it (local coordinates), in `markers` order
        self._marker_points = []
        for part, fraction in enumerate(_MARKER_FRACTION):  # the proximal markers, then the distal
            for (prox, dist), fp in zip(self.links, p.fingers):
                link, length = (prox, fp.proximal_length) if part == 0 else (dist, fp.distal_length)
                self._marker_points.append((link._body, (0.0, fraction * length)))

    @staticmethod
    def _make_link(length, width, mass, friction, group) -> pymunk.Body:
        body = pymunk.Body(mass, pymunk.moment_for_box(mass, (width, length)))
        # a box from the joint (local origin) along +y; the body's centre of gravity at mid-length
        body.center_of_gravity = (0.0, length / 2.0)
        hw = width / 2.0
        shape = pymunk.Poly(body, [(-hw, 0.0), (hw, 0.0), (hw, length), (-hw, length)], radius=1.0)
        shape.friction = friction
        shape.filter = pymunk.ShapeFilter(group=group, categories=_LINK, mask=_LINK | _OBJECT)
        return body

    def _add_constraints(self) -> None:
        """Joints, springs and limits, anchored in local coordinates."""
        static = self.space.static_body
        made = []
        for (prox, dist), fp, base, sign in zip(self.links, self.params.fingers, self._bases,
                                                self.params.finger_sides):
            made.append(pymunk.PivotJoint(static, prox, base, (0.0, 0.0)))
            made.append(pymunk.PivotJoint(prox, dist, (0.0, fp.proximal_length), (0.0, 0.0)))
            for j, (parent, child) in enumerate(((static, prox), (prox, dist))):
                lo, hi = fp.joint_limits[j]
                made.append(pymunk.DampedRotarySpring(parent, child, sign * fp.rest_angles[j],
                                                      fp.stiffness[j], fp.damping[j]))
                made.append(pymunk.RotaryLimitJoint(parent, child, min(sign * lo, sign * hi),
                                                    max(sign * lo, sign * hi)))
        self._constraints = made
        self.space.add(*made)

    def _make_object(self) -> pymunk.Body:
        p, obj = self.params, self.object
        mass = p.object_density * obj.area
        if obj.radius is not None:
            moment = pymunk.moment_for_circle(mass, 0.0, obj.radius)
        else:
            moment = sum(
                pymunk.moment_for_poly(mass * _area(part) / obj.area, [tuple(v) for v in part])
                for part in obj.convex_parts
            )
        body = pymunk.Body(mass, moment)
        if obj.radius is not None:
            shapes = [pymunk.Circle(body, obj.radius)]
        else:
            shapes = [pymunk.Poly(body, [tuple(v) for v in part]) for part in obj.convex_parts]
        for s in shapes:
            s.friction = p.object_friction
            s.filter = pymunk.ShapeFilter(categories=_OBJECT)
        cx, cy = p.palm_center
        body.position = (cx, cy + self._offer_height())
        self._object_shapes = shapes
        self._object_mass, self._object_moment = mass, moment
        return body

    def _offer_height(self) -> float:
        """Height above the palm centre where the grasp routine offers the object.

        Tall objects are offered lower so that the fingertips close around their
        middle, not their lower end (from which they would squeeze out).
        """
        return self.params.grasp_height - max(0.0, self._half_height - _TALL_HALF_HEIGHT)

    # --- tendon mechanics ---------------------------------------------------

    def joint_angles(self) -> np.ndarray:
        """(d, 2) joint flexion angles q: rows the fingers (the T42's -x, +x), columns proximal, distal."""
        q = np.empty((self.params.n_fingers, 2))
        for i, (prox, dist) in enumerate(self.links):
            s = self.params.finger_sides[i]
            q[i, 0] = s * prox.angle
            q[i, 1] = s * (dist.angle - prox.angle)
        return q

    def _taken_up(self, finger: int) -> float:
        """Tendon length (mm) finger `finger`'s joints take up relative to the rest pose."""
        return _taken_up(self._tendon_table()[self.params.actuator_fingers.index(finger)])

    @staticmethod
    def _friction_band(fp) -> float:
        """Half-width (mm) of the band a tendon sticks in: its guide moves once the forces either side
        differ by more than the friction, each half of the tendon having gain 2 Q."""
        return fp.tendon_friction / (4.0 * fp.tendon_gain)

    def _tendon_table(self) -> tuple[_TendonRow, ...]:
        """Per actuator, what a tendon update reads: made again when the bodies or the parameters
        change, so the substep loop looks nothing up."""
        cache = self._tendon_cache
        if cache is not None and cache[0] is self.params:
            return cache[1]
        rows = []
        for finger in self.params.actuator_fingers:
            fp = self.params.fingers[finger]
            prox, dist = self.links[finger]
            rows.append(_TendonRow(finger, prox._body, dist._body, self.params.finger_sides[finger], fp.rest_angles[0],
                                   fp.rest_angles[1], fp.tendon_radii[0], fp.tendon_radii[1], fp.tendon_gain,
                                   fp.tendon_friction > 0.0, 2.0 * fp.tendon_gain, self._friction_band(fp), fp.spool))
        self._tendon_cache = (self.params, tuple(rows))
        return self._tendon_cache[1]

    def _pulls(self, table) -> list[float]:
        """Per actuator, the tendon length (mm) its servo has pulled in."""
        p = self.params
        return [(phi - p.open_angle) * p.actuator_travel * row.spool for phi, row in zip(self.phi.tolist(), table)]

    def _forces(self, slide: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(d,) tendon forces (mN) at the fingers and (d,) at the servos, in finger order. `slide`
        (once per physics substep): first move each tendon through its guide where the forces either
        side differ by more than its friction; within the friction band it sticks (the hysteresis of
        a tendon-driven finger)."""
        at_finger, at_servo = np.empty(self.params.n_fingers), np.empty(self.params.n_fingers)
        table = self._tendon_table()
        for row, pull in zip(table, self._pulls(table)):
            at_finger[row.finger], at_servo[row.finger] = _tendon_forces(row, pull, self._guide, slide)
        return at_finger, at_servo

    def tendon_forces(self) -> np.ndarray:
        """(d,) tendon forces (mN) on the fingers, in finger order (the T42's: -x finger, +x finger)."""
        return self._forces()[0]

    def _substeps(self, count: int, dt: float) -> None:
        """`count` physics substeps of `dt` s with the actuators held where `phi` puts them; before
        each, the tendons slide in their guides and set the joint torques. Each tendon's pulled-in
        length is worked out once, not every substep.

        `_tendon_forces` written out inline and Chipmunk called straight: this runs every substep,
        where the calls and pymunk's wrappers would cost most of a step; `test_planar_hand` checks
        the rows are the tendon model's stepped the plain way, bit for bit."""
        table = self._tendon_table()
        if len(table) == 2 and not (table[0].sticky or table[1].sticky):
            self._substeps_two_free(count, dt, table)
        else:
            self._substeps_tendons(count, dt, table)

    def _substeps_tendons(self, count: int, dt: float, table) -> None:
        """`_substeps` for any tendons, with or without friction."""
        tendons = [row + (pull,) for row, pull in zip(table, self._pulls(table))]
        guide = self._guide.tolist()
        space = self.space._space
        for _ in range(count):
            for finger, prox, dist, s, rest_p, rest_d, r_p, r_d, gain, sticky, gain_2q, band, _, pull in tendons:
                a_prox = _cp_angle(prox)
                taken = r_p * (s * a_prox - rest_p) + r_d * (s * (_cp_angle(dist) - a_prox) - rest_d)
                # max and min as conditionals, with the builtins' choice on ties and NaN
                if sticky:
                    mid = 0.5 * (pull + taken)
                    g = mid if pull <= taken else guide[finger]  # a slack tendon is free
                    lo, hi = mid - band, mid + band
                    g = lo if lo > g else g
                    guide[finger] = g = hi if hi < g else g
                    stretch, gain = g - taken, gain_2q  # each half of the tendon has gain 2 Q
                else:
                    stretch = pull - taken
                force = gain * (0.0 if stretch < 0.0 else stretch)
                sf = s * force
                tau_d = sf * r_d
                _cp_set_torque(prox, sf * r_p - tau_d)  # the distal joint's reaction acts on the proximal link
                _cp_set_torque(dist, tau_d)
            if self._bodies_added:
                # pymunk's Space.step once after bodies were added, for its checks of them; else
                # straight into Chipmunk (this hand adds, removes and calls back nothing while stepping)
                self.space.step(dt)
                self._bodies_added = False
            else:
                _cp_step(space, dt)
        self._guide[:] = guide

    def _substeps_two_free(self, count: int, dt: float, table) -> None:
        """`_substeps` for two tendons without friction in their guides (the T42's presets): the
        same arithmetic in the same order, the loop over the tendons written out and their
        constants held in locals (a cre55 substep: 5.3 against 5.6 us, of which Chipmunk's own
        step is 3.8)."""
        (_, prox1, dist1, s1, rest_p1, rest_d1, r_p1, r_d1, gain1, *_), \
            (_, prox2, dist2, s2, rest_p2, rest_d2, r_p2, r_d2, gain2, *_) = table
        pull1, pull2 = self._pulls(table)
        angle, set_torque = _cp_angle, _cp_set_torque
        space = self.space._space
        for _ in range(count):
            a_prox = angle(prox1)
            stretch = pull1 - (r_p1 * (s1 * a_prox - rest_p1) + r_d1 * (s1 * (angle(dist1) - a_prox) - rest_d1))
            sf = s1 * (gain1 * (0.0 if stretch < 0.0 else stretch))
            tau_d = sf * r_d1
            set_torque(prox1, sf * r_p1 - tau_d)
            set_torque(dist1, tau_d)
            a_prox = angle(prox2)
            stretch = pull2 - (r_p2 * (s2 * a_prox - rest_p2) + r_d2 * (s2 * (angle(dist2) - a_prox) - rest_d2))
            sf = s2 * (gain2 * (0.0 if stretch < 0.0 else stretch))
            tau_d = sf * r_d2
            set_torque(prox2, sf * r_p2 - tau_d)
            set_torque(dist2, tau_d)
            if self._bodies_added:  # see `_substeps`
                self.space.step(dt)
                self._bodies_added = False
            else:
                _cp_step(space, dt)

    def _physics(self, duration: float) -> None:
        """`duration` s of physics with the actuators held where `phi` puts them."""
        n = self.params.substeps
        self._substeps(n, duration / n)

    # --- observation --------------------------------------------------------

    def loads(self) -> np.ndarray:
        """(d,) signed servo loads in actuator order (load1, load2, ...): the servos feel the tendon forces
        on their side of the guides."""
        return np.array(self._load_values())

    def _load_values(self) -> list[float]:
        table, scale, guide = self._tendon_table(), self.params.load_scale, self._guide
        return [row.sign * scale * _tendon_forces(row, pull, guide, False)[1]
                for row, pull in zip(table, self._pulls(table))]

    def markers(self) -> np.ndarray:
        """(2d, 2) finger marker positions in m: the proximal links', then the distal links' (the T42's:
        -x proximal, +x proximal, -x distal, +x distal)."""
        return np.array(self._marker_values()).reshape(-1, 2)

    def _marker_values(self) -> list[float]:
        out = []
        for body, point in self._marker_points:
            v = _cp_local_to_world(body, point)
            out += (v.x / 1000.0, v.y / 1000.0)
        return out

    def observe(self) -> np.ndarray:
        """The state row in `self.layout`: (13,) the RUM layout on the T42."""
        body = self.body._body
        pos, angle = _cp_position(body), _cp_angle(body)
        if not self._observes_actuators:
            return np.array([pos.x, pos.y, body_angle(angle),
                             *self._marker_values(), *self._load_values()])
        return np.array([pos.x, pos.y, body_angle(angle),
                         *self._marker_values(), *self._load_values(), *self.phi.tolist()])

    def contacts(self) -> np.ndarray:
        """(d,) bool: is the object touching finger i's links (the T42's: -x, +x)."""
        return np.array(self._touching())

    def _touching(self) -> list[bool]:
        touching = [False] * self.params.n_fingers
        finger_of, body_a, body_b = self._arbiter_scratch
        visit = _ffi.new_handle((finger_of, body_a, body_b, touching))
        _cp_each_arbiter(self.body._body, _mark_touching_finger, visit)
        return touching

    # --- control --------------------------------------------------------------

    def grasp(self, max_steps: int = _GRASP_MAX_STEPS) -> bool:
        """Close every actuator until each reaches the grasp load, as the real hand does.

        The object is held in place (kinematic) while the fingers close, then
        released and left to settle. Returns True when the hand holds it.
        """
        p = self.params
        jitter = self.rng.uniform(-1.5, 1.5, size=2) if self.rng is not None else np.zeros(2)
        self.offer_object(jitter)
        self.phi[:] = p.open_angle
        for _ in range(max_steps):
            closing = np.abs(self.loads()) < p.grasp_load
            if not closing.any():
                break
            self.phi = self.phi + _GRASP_RATE * closing
            if self.phi.max() > p.actuator_limits[1]:
                break
            self._physics(self.control_period)
        self.let_go()
        for _ in range(_SETTLE_STEPS):
            self._physics(self.control_period)
        self.steps = 0
        self.failure = None
        self._no_contact[:] = 0
        self._check_failure()
        return self.failure is None

    def offer_object(self, jitter=(0.0, 0.0)) -> None:
        """Hold the object still (kinematic) where the grasp routine offers it, shifted by `jitter` mm."""
        cx, cy = self.params.palm_center
        self.body.body_type = pymunk.Body.KINEMATIC
        self.body.position = (cx + jitter[0], cy + self._offer_height() + jitter[1])
        self.body.velocity = (0.0, 0.0)
        self.body.angle = 0.0
        self.body.angular_velocity = 0.0

    def let_go(self) -> None:
        """Hand the offered object over to the physics (dynamic again)."""
        self.body.body_type = pymunk.Body.DYNAMIC
        self.body.mass = self._object_mass
        self.body.moment = self._object_moment

    @property
    def object_held_still(self) -> bool:
        """True while the object is being offered (kinematic)."""
        return self.body.body_type == pymunk.Body.KINEMATIC

    def advance(self, duration: float) -> None:
        """Run the physics for `duration` s with the actuators where `phi` puts them.

        For real-time coupling (the servo emulator sets `phi` from its servos'
        positions): fixed substeps of the control step's size, the remainder
        carried to the next call. No failure checks, no step count.
        """
        dt = self.control_period / self.params.substeps
        self._advance_debt = getattr(self, "_advance_debt", 0.0) + max(0.0, float(duration))
        while self._advance_debt >= dt:
            self._substeps(1, dt)
            self._advance_debt -= dt

    def step(self, action) -> StepResult:
        """Apply action γ = (γ1, .., γd) for one 10 Hz step: each actuator moves by λ·γi."""
        if self.failure is not None:
            return StepResult(False, self.failure)
        a = np.asarray(action, dtype=float).reshape(self.params.n_fingers)
        self.phi = self.phi + self.params.unit_angle * a
        self._physics(self.control_period)
        self.steps += 1
        self._check_failure()
        return StepResult(self.failure is None, self.failure)

    def _check_failure(self) -> None:
        p = self.params
        lo, hi = p.actuator_limits
        if any(v < lo or v > hi for v in self.phi.tolist()):
            self.failure = "actuator_limit"
            return
        if any(abs(v) > p.max_load for v in self._load_values()):
            self.failure = "overload"
            return
        held = self._touching()
        if self._side_fingers is not None:  # a side is held while any of its fingers touches
            held = [any(held[i] for i in fingers) for fingers in self._side_fingers]
        no_contact = [0 if touching else n + 1 for touching, n in zip(held, self._no_contact.tolist())]
        self._no_contact = np.array(no_contact)
        cx, cy = p.palm_center
        pos = _cp_position(self.body._body)
        far = math.hypot(pos.x - cx, pos.y - cy) > 250.0
        if far or max(no_contact) >= p.drop_no_contact_steps:
            self.failure = "dropped"

    @property
    def dropped(self) -> bool:
        return self.failure is not None

    # --- state save/restore ---------------------------------------------------

    def _bodies(self) -> list[pymunk.Body]:
        return [b for pair in self.links for b in pair] + [self.body]

    def get_state(self) -> np.ndarray:
        """The full simulator state as a flat float vector (bodies, actuators, counters)."""
        parts = []
        for b in self._bodies():
            body = b._body
            pos, vel = _cp_position(body), _cp_velocity(body)
            parts += [pos.x, pos.y, _cp_angle(body), vel.x, vel.y, _cp_angular_velocity(body)]
        parts += list(self.phi) + list(self._no_contact) + [self.steps, _FAILURES.index(self.failure)]
        parts += list(self._guide)
        return np.array(parts, dtype=float)

    def retune(self, params: HandParams) -> None:
        """New tendon gains, joint springs and dampers, and frictions, in the running hand.

        The tendon gains are read every substep from `self.params`; the springs and the contact
        frictions live in pymunk and are set here. Nothing is rebuilt: a rebuild would lose the
        solver's warm start, a 0.1-1 mm jolt of the held object. Geometry, masses and the actuator
        settings cannot change this way.
        """
        import dataclasses

        old = self.params
        kept = dataclasses.replace(params, fingers=tuple(
            dataclasses.replace(fp, tendon_gain=o.tendon_gain, stiffness=o.stiffness, damping=o.damping,
                                pad_friction=o.pad_friction) for fp, o in zip(params.fingers, old.fingers)),
            object_friction=old.object_friction)
        if kept != old:
            raise ValueError("only tendon gains, joint springs and dampers, and frictions change in a running hand")
        for fp, (prox, dist) in zip(params.fingers, self.links):
            for c in self.space.constraints:
                if isinstance(c, pymunk.DampedRotarySpring) and c.b in (prox, dist):
                    j = 0 if c.b is prox else 1
                    c.stiffness, c.damping = fp.stiffness[j], fp.damping[j]
            for shape in list(prox.shapes) + list(dist.shapes):
                shape.friction = fp.pad_friction
        for shape in self.body.shapes:
            shape.friction = params.object_friction
        self.params = params

    def set_state(self, state: np.ndarray) -> None:
        """Restore a `get_state()` vector exactly."""
        s = np.asarray(state, dtype=float)
        if s.shape != (self.state_size,):
            raise ValueError(f"simulator state must have shape ({self.state_size},), got {s.shape}")
        # a fresh space: no cached contacts, constraint impulses or index history, so
        # the next step depends on `state` alone
        self._build()
        for k, b in enumerate(self._bodies()):
            x, y, a, vx, vy, w = s[6 * k: 6 * k + 6].tolist()
            body = b._body
            _cp_set_angle(body, a)  # angle first: Chipmunk rotates a body about its centre of gravity
            _cp_set_position(body, (x, y))
            _cp_set_velocity(body, (vx, vy))
            _cp_set_angular_velocity(body, w)
        n, d = 6 * len(self._bodies()), self.params.n_fingers
        self.phi = s[n:n + d].copy()
        self._no_contact = s[n + d:n + d + 2].astype(int)
        self.steps = int(s[n + d + 2])
        self.failure = _FAILURES[int(s[n + d + 3])]
        self._guide = s[n + d + 4:n + 2 * d + 4].copy()

    def set_from_observation(self, row: np.ndarray, settle: bool = True, moving=None) -> np.ndarray:
        """Rebuild a resting simulator state from a RUM row; returns the rebuilt state's row.

        Link angles come from the finger markers (each lies on its link's centre
        line), the object pose from x, y, angle, the actuator angles from the
        loads (tendon force -> stretch -> pull). Velocities are zero.

        A row the sim did not produce at rest does not fit the sim's geometry:
        a real hand's markers are not on the sim's link axes nor its pads where
        the sim's are, so the object placed at its observed pose overlaps the
        sim's fingers by up to ~25 mm (pymunk then shoots it out on the first
        step) or hangs clear of them. With `settle` the state is made
        consistent the way the grasp routine makes its own: the object is held
        still at the observed pose while the fingers close on it under the
        observed tendon forces (the actuators follow the fingers so that the
        tendon forces stay at the observed loads), then released and left to
        settle with the actuators fixed, the failure checks running. When the
        sim cannot hold the object under the observed pair of loads (servo
        loads carry gearbox friction, so a real pair need not balance in the
        sim), both tendons are set to their mean and it tries once more; a
        grip the sim cannot hold either way ends as "dropped". The object
        comes to rest a few mm from the observed pose; the returned row says
        where. For a row this hand produced at rest both ways give the row
        back (within 0.1 mm).

        A row of a hand of d fingers (`self.layout`) carries its actuator angles too; the loads
        decide them here all the same, as on the T42 (the angles a row says need not hold the
        object in this sim).

        `moving` (d,), per actuator: +1 if it was pulling in (closing) when the
        row was taken, -1 releasing, 0 unknown. With tendon friction the
        servo's load is then the finger's force plus, minus or (0) equal to
        the friction, and the tendon sits at that edge of its friction band.
        """
        p, layout = self.params, self.layout
        d = p.n_fingers
        row = np.asarray(row, dtype=float)
        direction = np.zeros(d) if moving is None else np.sign(np.asarray(moving, dtype=float).reshape(d))
        if row.ndim != 1 or len(row) < layout.state_dim or not np.all(np.isfinite(row[:2])):
            raise InputError("state", "x, y", f"expected a state row of {layout.state_dim}+ columns with a finite "
                                              f"object position, got {np.array2string(row[:2], precision=3)}")

        def close_and_release(forces):
            self.body.body_type = pymunk.Body.KINEMATIC
            dt = self.control_period / p.substeps
            plan = self._pulling(forces, direction)
            for _ in range(_REBUILD_HOLD_STEPS * p.substeps):
                self._pull_for(plan)
                self._substeps(1, dt)
            self._pull_for(plan)
            self.let_go()
            for _ in range(_REBUILD_SETTLE_STEPS):
                self._physics(self.control_period)
                self._check_failure()
                if self.failure is not None:
                    break

        self._build()
        marks = row[layout.markers].reshape(2 * d, 2) * 1000.0
        for i, ((prox, dist), fp, base) in enumerate(zip(self.links, p.fingers, self._bases)):
            if np.all(np.isfinite(marks[[i, d + i]])):
                r = marks[i] - np.asarray(base)
                prox.angle = math.atan2(-r[0], r[1])  # angle first, see set_state
                prox.position = base
                tip = prox.local_to_world((0.0, fp.proximal_length))
                e = marks[d + i] - np.asarray(tip)
                dist.angle = math.atan2(-e[0], e[1])
                dist.position = tip
        self.body.angle = float(row[2]) if np.isfinite(row[2]) else 0.0
        self.body.position = (float(row[0]), float(row[1]))
        forces = np.array([abs(v) / p.load_scale if np.isfinite(v) else 0.0 for v in row[layout.loads]])
        self._pull_for(self._pulling(forces, direction))
        self.space.reindex_shapes_for_body(self.body)
        for prox, dist in self.links:
            self.space.reindex_shapes_for_body(prox)
            self.space.reindex_shapes_for_body(dist)
        if settle:
            start = self.get_state()
            close_and_release(forces)
            if self.failure is not None and forces.max() > forces.min():
                # servo loads carry gearbox friction: a pair the sim's grip cannot balance is
                # tried again with both tendons at their mean
                self.set_state(start)
                close_and_release(np.full(d, forces.mean()))
        self.steps = 0
        return self.observe()

    def _pulling(self, forces: np.ndarray, direction: np.ndarray) -> list[tuple]:
        """What `_pull_for` needs of tendon forces `forces` (mN, per actuator) for the bodies there
        are, worked out once: per actuator (actuator, finger, its tendon's row, force / gain,
        2 shift, shift, travel x spool), the shift the edge of the friction band that `direction`
        (+1 pulling in, -1 releasing, 0 unknown, per actuator) says: pulling, the servo feels more
        than the finger gets; releasing, less."""
        p, table, plan = self.params, self._tendon_table(), []
        for k, finger in enumerate(p.actuator_fingers):
            fp = p.fingers[finger]
            shift = -direction[k] * self._friction_band(fp)
            plan.append((k, finger, table[p.actuator_fingers.index(finger)], forces[k] / fp.tendon_gain,
                         2.0 * shift, shift, p.actuator_travel * fp.spool))
        return plan

    def _pull_for(self, plan: list[tuple]) -> None:
        """The actuator angles at which the servos feel the forces of `plan` (`_pulling`), the
        fingers as they are; each tendon at its edge of its friction band."""
        phi, guide, open_angle = self.phi, self._guide, self.params.open_angle
        for k, finger, tendon, per_gain, two_shift, shift, travel_spool in plan:
            taken = _taken_up(tendon)
            pull = taken + per_gain + two_shift
            phi[k] = open_angle + pull / travel_spool
            guide[finger] = 0.5 * (pull + taken) + shift

    @property
    def state_size(self) -> int:
        d = self.params.n_fingers
        return 6 * (2 * d + 1) + 2 * d + 4


_FAILURES = (None, "dropped", "actuator_limit", "overload")

class _TendonRow(NamedTuple):
    """What a tendon update reads for one actuator (a row of `PlanarHand._tendon_table`)."""

    finger: int
    proximal: object  # the links' Chipmunk bodies (cffi pointers)
    distal: object
    sign: float  # flexion sign of the finger
    rest_proximal: float  # rad
    rest_distal: float
    radius_proximal: float  # moment arms, mm
    radius_distal: float
    gain: float  # Q, mN/mm
    sticky: bool  # has friction in its guides
    gain_2q: float  # 2 Q: the gain of each half of a tendon with friction
    band: float  # mm: half-width of its friction band
    spool: float


def _taken_up(row: _TendonRow) -> float:
    """Tendon length (mm) the joints of the row's finger take up relative to the rest pose."""
    a_prox = _cp_angle(row.proximal)
    return (row.radius_proximal * (row.sign * a_prox - row.rest_proximal)
            + row.radius_distal * (row.sign * (_cp_angle(row.distal) - a_prox) - row.rest_distal))


def _tendon_forces(row: _TendonRow, pull: float, guide: np.ndarray, slide: bool) -> tuple[float, float]:
    """A tendon's forces (mN) at its finger and at its servo, f = Q·φ; with friction the tendon's
    two halves (gain 2 Q each) meet at its guide position `guide[finger]`, which `slide` moves."""
    finger = row.finger
    taken = _taken_up(row)
    if not row.sticky:
        f = row.gain * max(pull - taken, 0.0)
        return f, f
    if slide:
        mid, band = 0.5 * (pull + taken), row.band
        g = mid if pull <= taken else guide[finger]  # a slack tendon is free
        guide[finger] = min(max(g, mid - band), mid + band)
    g = guide[finger]
    return row.gain_2q * max(g - taken, 0.0), row.gain_2q * max(pull - g, 0.0)


@_ffi.callback("void(cpBody *, cpArbiter *, void *)")
def _mark_touching_finger(body, arbiter, data) -> None:
    """cpBodyEachArbiter's visit for `PlanarHand._touching`: the finger whose link is in the arbiter
    touches. A Chipmunk callback, not pymunk's `each_arbiter`, which builds an Arbiter and its
    Shapes for every visit."""
    finger_of, body_a, body_b, touching = _ffi.from_handle(data)
    _cp_arbiter_bodies(arbiter, body_a, body_b)
    for other in (body_a[0], body_b[0]):
        finger = finger_of.get(other)
        if finger is not None:
            touching[finger] = True


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
