"""What the planner needs from a transition model, for each kind of model.

The planner's state is the object's pose (x, y, angle); what it propagates
is the model's own state, a flat vector:

- the pymunk hand (`SimModel`): the full simulator state (`get_state()`:
  bodies, velocities, actuators, counters), stepped exactly;
- a learned model (`LearnedModel`: NN, GP, ...): its feature vector, stepped
  with `predict_features` and the start state's context.

Each adapter offers `step` (one 0.1 s step of one state), `lookahead` (hold
each of C candidate actions for a few steps, batched where the model
allows: the steering heuristic's one call), `pose` and `rows` (RUM rows
for the plan file).

A restored simulator state (`set_state`) is exact but cold: pymunk keeps
the solver's warm start (cached contact and joint impulses) in the space,
where no state vector reaches, so a step from a restored state differs a
little from the same step continuing (about 0.01 mm, growing where contacts
slip). The sim adapter therefore continues the live simulation whenever a
propagation goes on from the step it just made, runs the steering's
look-ahead on a second hand so as not to disturb it, and says which steps
started from a restored state (`restored_last`): a replay that restores at
the same steps (`verify_plan`) reproduces the plan exactly.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from handplan.dynamics.loading import load_model
from handplan.dynamics import SimModel
from handplan.sim.planar_hand import PlanarHand
from handplan.dynamics.uncertainty import Capability
from handplan.errors import InputError
from handplan.layout import body_angle
from handplan.planners.space import grip_pair, load_signs
from handplan.sim.hand_params import load_hand



# ---------------------------------------------------------------------------- adapters

class SimAdapter:
    """The pymunk hand: the model state is the full simulator state."""

    kind = "sim"
    has_angle = True
    has_hidden = True

    def __init__(self, model):
        self.model = model
        self.hand = model.hand
        self.size = self.hand.state_size
        self.fingers = self.hand.params.n_fingers
        self.signs = load_signs(self.hand.params)
        self._obj = 6 * 2 * self.fingers  # the object follows the 2d finger links in PlanarHand.get_state()
        #: the table key of the state the hand holds right now (no restore needed), or None
        self.held = None
        self.calls = 0  # one-step predictions made (steps and look-ahead steps)
        self.restores = 0  # exact restores (set_state) before a step
        self.lookahead_steps = 0
        #: whether the last `step` started from a restored (cold) state rather than the live one
        self.restored_last = False
        self._cold = True  # the hand holds a restored state, not yet stepped
        self._scout = None  # a second hand for the look-ahead, built on first use

    def initial(self, hand, episode_row, start_row) -> np.ndarray:
        self.held = None
        self._cold = True
        return hand.get_state()

    def pose(self, ms) -> tuple[float, float, float]:
        k = self._obj
        a = float(ms[k + 2])
        return float(ms[k]), float(ms[k + 1]), body_angle(a)

    def step(self, ms: np.ndarray, action: np.ndarray, key: int | None = None) -> tuple[np.ndarray, bool]:
        """One step of `ms` (the state stored under table key `key`); the caller sets `held` afterwards."""
        hand = self.hand
        if key is None or key != self.held:
            hand.set_state(ms)
            self.restores += 1
            self._cold = True
        self.restored_last = self._cold
        ok = hand.step(action).ok
        self._cold = False
        self.held = None
        self.calls += 1
        return hand.get_state(), ok

    def position_cov(self, ms: np.ndarray) -> None:
        """No position covariance: the simulator is deterministic."""
        return None

    def hidden(self, ms: np.ndarray) -> tuple[float, float]:
        """(load1, load2) of `ms`, which the hand must hold (right after `step`); a hand of d fingers:
        its two sides' (`grip_pair`)."""
        return grip_pair(self.hand.loads(), self.signs)

    def lookahead(self, ms: np.ndarray, actions: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """(C, 2) positions after holding each action `steps` steps, (C,) ok flags.

        A heuristic, so the candidates start from a quick restore (bodies and
        actuators set in the existing space) instead of `set_state`'s exact
        rebuild, which costs as much as a step. They run on a second hand: the
        live one keeps its state, and the step that follows continues it.
        """
        if self._scout is None:
            live = self.hand
            self._scout = PlanarHand(live.object, live.params, seed=0, walls=live.walls)
            self._scout.set_state(ms)
        hand = self._scout
        pos = np.empty((len(actions), 2))
        ok = np.ones(len(actions), dtype=bool)
        for i, a in enumerate(actions):
            self._quick_restore(ms)
            for _ in range(steps):
                if not hand.step(a).ok:
                    ok[i] = False
                    break
            p = hand.body.position
            pos[i] = (p.x, p.y)
        self.calls += len(actions) * steps
        self.lookahead_steps += len(actions) * steps
        return pos, ok

    def _quick_restore(self, ms: np.ndarray) -> None:
        hand = self._scout
        try:
            bodies = hand._bodies()
            n, d = 6 * len(bodies), self.fingers
            for k, b in enumerate(bodies):
                x, y, a, vx, vy, w = ms[6 * k: 6 * k + 6]
                b.angle = a
                b.position = (x, y)
                b.velocity = (vx, vy)
                b.angular_velocity = w
            hand.phi = np.array(ms[n:n + d], dtype=float)
            hand._no_contact = ms[n + d:n + d + 2].astype(int)
            hand.steps = int(ms[n + d + 2])
            hand.failure = None
            space = hand.space
            for b in bodies:
                space.reindex_shapes_for_body(b)
        except AttributeError:  # a hand without these internals: restore exactly
            hand.set_state(ms)

    def row(self, ms: np.ndarray, key: int | None = None) -> np.ndarray:
        if key is None or key != self.held:
            self.hand.set_state(ms)
            self.held = key
            self._cold = True
        return self.hand.observe()

    def rows(self, mstates: np.ndarray) -> np.ndarray:
        out = np.empty((len(mstates), self.hand.layout.state_dim))
        for i, ms in enumerate(mstates):
            self.hand.set_state(ms)
            out[i] = self.hand.observe()
        self.held = None
        self._cold = True
        return out


class LearnedAdapter:
    """A learned model: the model state is its feature vector."""

    kind = "learned"

    restored_last = False  # no simulator state to restore

    def __init__(self, model, signs: tuple[float, ...] = (1.0, -1.0), max_load: float | None = None):
        self.model = model
        #: a predicted actuator load above this is an invalid step, as the hand's overload is the sim's
        self.max_load = None if max_load is None else float(max_load)
        feats = list(model.features)
        for need in ("x", "y"):
            if need not in feats:
                raise InputError("model", None, f"a planning model must predict the object position; its features "
                                                f"({', '.join(feats)}) lack {need!r}")
        self.features = feats
        self.size = len(feats)
        self.layout = model.layout
        index = {c: i for i, c in enumerate(self.layout.columns)}
        self._width = self.layout.state_dim
        self._angle_col = index["angle"]
        self._fidx = np.array([index[f] for f in feats])
        self._cidx = np.array([index[f] for f in model.context], dtype=int)
        self.ix, self.iy = feats.index("x"), feats.index("y")
        self.ia = feats.index("angle") if "angle" in feats else None
        self.has_angle = self.ia is not None
        loads = [f"load{k}" for k in range(1, self.layout.fingers + 1)]
        self.il = [feats.index(c) for c in loads] if set(loads) <= set(feats) else None
        self.signs = tuple(signs)
        self.has_hidden = self.il is not None
        self.ctx = None
        self._angle0 = 0.0
        self._predict = model.predict_features
        self.calls = 0  # one-step predictions (a batched look-ahead counts each candidate)
        self.lookahead_steps = 0
        self.restores = 0

    def initial(self, hand, episode_row, start_row) -> np.ndarray:
        if len(self._cidx):
            self.ctx = np.asarray(episode_row, dtype=float)[self._cidx][None, :].copy()
        a = float(start_row[self._angle_col])
        self._angle0 = a if math.isfinite(a) else 0.0
        return np.asarray(start_row, dtype=float)[self._fidx].copy()

    def pose(self, ms) -> tuple[float, float, float]:
        a = float(ms[self.ia]) if self.ia is not None else self._angle0
        return float(ms[self.ix]), float(ms[self.iy]), a

    held = None

    def position_cov(self, ms: np.ndarray) -> None:
        """No position covariance: planning on the mean (`BeliefAdapter` plans on the belief)."""
        return None

    def hidden(self, ms: np.ndarray) -> tuple[float, float]:
        if self.il is None:
            return 0.0, 0.0
        if len(self.il) == 2:
            return float(ms[self.il[0]]), float(ms[self.il[1]])
        return grip_pair(ms[self.il], self.signs)

    def step(self, ms: np.ndarray, action: np.ndarray, key: int | None = None) -> tuple[np.ndarray, bool]:
        self.calls += 1
        nxt = self._predict(ms[None, :], action[None, :], self.ctx)[0]
        return nxt, self.within_load(nxt)

    def within_load(self, features: np.ndarray) -> bool:
        """Whether every actuator load of `features` (one state's, or (M, k) members') is within the
        hand's `max_load` (a NaN load is not; nothing to test without loads or a limit)."""
        if self.max_load is None or self.il is None:
            return True
        return bool(np.all(np.abs(np.asarray(features)[..., self.il]) <= self.max_load))

    def lookahead(self, ms: np.ndarray, actions: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
        f = np.repeat(ms[None, :], len(actions), axis=0)
        for _ in range(steps):
            f = self._predict(f, actions, self.ctx)
        self.calls += len(actions) * steps
        self.lookahead_steps += len(actions) * steps
        pos = f[:, [self.ix, self.iy]]
        return pos, np.isfinite(pos).all(axis=1)

    def row(self, ms: np.ndarray, key: int | None = None) -> np.ndarray:
        out = np.full(self._width, np.nan)
        out[self._fidx] = ms
        if self.ia is None:
            out[self._angle_col] = self._angle0
        return out

    def rows(self, mstates: np.ndarray) -> np.ndarray:
        out = np.full((len(mstates), self._width), np.nan)
        out[:, self._fidx] = mstates
        if self.ia is None:
            out[:, self._angle_col] = self._angle0
        return out


# ---------------------------------------------------------------------------- resolving a model

def resolve_model(spec, scenario):
    """(adapter, model label) for `spec`: None (the scenario's), "sim", a model path or a model object."""
    if spec is None:
        spec = scenario.model
    label = None
    if isinstance(spec, (str, Path)):
        s = str(spec)
        if s == "sim":
            model = SimModel(scenario.profile(), scenario.hand, walls=scenario.sim_walls())
            label = "sim"
        else:
            model = load_model(s)
            label = str(s)
    else:
        model = spec
        label = getattr(spec, "kind", type(spec).__name__)
    hand = load_hand(scenario.hand)
    if isinstance(model, SimModel) or getattr(model, "kind", None) == "sim":
        if model.hand.object.name != scenario.profile().name:
            raise InputError(label, None, f"this is the simulator of {model.hand.object.name}, but the scenario's "
                                          f"object is {scenario.profile().name}")
        return SimAdapter(model), label
    if model.layout.fingers != hand.n_fingers:
        raise InputError(label, None, f"this model is of a hand of {model.layout.fingers} fingers, but the "
                                      f"scenario's hand {scenario.hand} has {hand.n_fingers}")
    if Capability.FEATURE_STEP in model.capabilities:
        return LearnedAdapter(model, load_signs(hand), max_load=hand.max_load), label
    raise InputError(label, None, "the planner needs a SimModel or a learned model (with predict_features)")
