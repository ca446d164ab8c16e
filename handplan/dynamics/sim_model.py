"""`SimModel`: the pymunk hand as a `TransitionModel` (no training)."""

from __future__ import annotations

import json

import numpy as np

from handplan.sim.planar_hand import PlanarHand
from handplan.dynamics.model import checked_actions, checked_rows
from handplan.dynamics.model_files import json_default, write_model
from handplan.errors import InputError, short_repr
from handplan.layout import COLUMN_INDEX, wrap_angle
from handplan.objects import OBJECT_NAMES

_ANGLE = COLUMN_INDEX["angle"]


class SimModel:
    """The pymunk hand as a transition model (no training).

    A RUM row does not hold the whole simulator state (velocities, contact
    history), and a real row does not fit the sim's geometry exactly:
    `predict` and `rollout` rebuild a settled simulator state from each row
    (`PlanarHand.set_from_observation`: the fingers closed on the object at
    its observed pose under the observed loads, then released to rest) and
    report the sim's motion from there, anchored on the row: a predicted row
    is the given row plus the sim's change since the settled state. The
    settled state is a grasp the sim holds at rest, reached from the observed
    pose; what is left between the two (about 7 mm median on the real cyl35
    paths, < 0.1 mm on rows the sim produced itself) is an offset between the
    sim's and the observed geometry, not motion, so a rollout starts at the
    given row itself. `rollout` rebuilds once and then keeps the full state along the
    way. `predict_sim_states` steps full simulator states, as a planner does.
    After a failure (an actuator limit, an overload) a rollout's rows stay
    where the failure left them, after a drop where the sim last held the
    object; `last_failures` says which rollouts of the last call failed and
    how.
    """

    kind = "sim"
    #: deterministic, and no feature space of its own: nothing beyond the mean
    #: (`RolloutDistribution.point` of a rollout is its distribution)
    capabilities = frozenset()
    _CACHE = 64  # settled states kept (the MPC asks about one row many times over)

    def __init__(self, obj="cyl35", hand="blue", walls=()):
        # `walls`: solid obstacles the object meets (a scenario's `walls: solid`), as in its sim
        self.hand = PlanarHand(obj, hand, seed=0, walls=walls)
        self.layout = self.hand.layout
        #: rows (the RUM 13 columns on the T42) and actions (2 on the T42) of the hand's layout
        self._width, self._action_dim = self.layout.state_dim, self.layout.action_dim
        self.object_name = self.hand.object.name
        self.features = list(self.layout.columns)
        self._hand_spec = hand if isinstance(hand, str) else None
        self._settled: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self.last_failures: list[str | None] = []

    def _start(self, row: np.ndarray, moving) -> np.ndarray:
        """Put the hand in the settled state rebuilt from `row`, its actuators `moving` as the signs
        say (+1 pulling in, -1 releasing: where tendon friction leaves the finger forces); returns
        the offset (13,) that anchors the sim's rows on the row (0 where the row has NaN)."""
        row = np.asarray(row[:self._width], dtype=float)
        moving = np.sign(np.asarray(moving, dtype=float).reshape(self._action_dim))
        if not any(f.tendon_friction > 0.0 for f in self.hand.params.fingers):
            moving = np.zeros(self._action_dim)  # it makes no difference: one settled state per row
        key = row.tobytes() + moving.tobytes()
        if key not in self._settled:
            settled = self.hand.set_from_observation(row, moving=moving)
            offset = np.where(np.isfinite(row), row - settled, 0.0)
            offset[_ANGLE] = wrap_angle(offset[_ANGLE])
            if len(self._settled) >= self._CACHE:
                self._settled.pop(next(iter(self._settled)))
            self._settled[key] = (self.hand.get_state(), offset)
        state, offset = self._settled[key]
        # from the snapshot every time, so that a row gives the same answer whether cached or not
        self.hand.set_state(state)
        return offset

    def _anchored(self, rows: np.ndarray, offset: np.ndarray) -> np.ndarray:
        out = rows + offset
        out[..., _ANGLE] = wrap_angle(out[..., _ANGLE])
        return out

    def predict(self, states, actions, episode_start=None) -> np.ndarray:
        s = checked_rows(states, width=self._width)
        a = checked_actions(actions, len(s), self._action_dim)
        out = np.empty((len(s), self._width))
        self.last_failures = []
        for i in range(len(s)):
            offset = self._start(s[i], a[i])  # the hand moving as the action moves it
            self.hand.step(a[i])
            out[i] = self._anchored(self.hand.observe(), offset)
            self.last_failures.append(self.hand.failure)
        return out

    def predict_sim_states(self, sim_states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, S) full simulator states, (B, 2) actions -> next full states (B, S), ok flags (B,)."""
        nxt = np.empty_like(sim_states)
        ok = np.empty(len(sim_states), dtype=bool)
        for i in range(len(sim_states)):
            self.hand.set_state(sim_states[i])
            ok[i] = self.hand.step(actions[i]).ok
            nxt[i] = self.hand.get_state()
        return nxt, ok

    def _rollout(self, start_state, actions: np.ndarray, previous_action=None) -> np.ndarray:
        # without the action before the start, the hand is taken to be moving as its first action says
        if previous_action is not None:
            moving = previous_action
        else:
            moving = actions[0] if len(actions) else np.zeros(self._action_dim)
        offset = self._start(checked_rows(start_state, width=self._width)[0], moving)
        out = np.empty((len(actions) + 1, self._width))
        out[0] = self.hand.observe()
        lag = self.hand.params.drop_no_contact_steps
        for t in range(len(actions)):
            if self.hand.failure is not None:  # failed while settling: nothing moves
                out[t + 1:] = out[t]
                break
            self.hand.step(actions[t])
            out[t + 1] = self.hand.observe()
            if self.hand.failure is not None:
                # a drop is called `lag` steps after the object left a finger, by when it has fallen
                # tens of mm: the rows stay at the last step it can have been held
                keep = max(t + 1 - lag, 0) if self.hand.failure == "dropped" else t + 1
                out[keep + 1:] = out[keep]
                break
        return self._anchored(out, offset)

    def rollout(self, start_state, actions, episode_start=None, previous_action=None) -> np.ndarray:
        """Rows (H + 1, 13) from `start_state` under `actions`; `previous_action`, the action that led
        to the start, says how the actuators were moving (tendon friction); default the first action."""
        out = self._rollout(start_state, checked_actions(actions, dim=self._action_dim), previous_action)
        self.last_failures = [self.hand.failure]
        return out

    def rollout_batch(self, starts, actions, episode_start=None) -> np.ndarray:
        """(B, 13) starts, (B, H, 2) actions -> (B, H + 1, 13)."""
        s = checked_rows(starts, width=self._width)
        a = np.asarray(actions, dtype=float)
        if a.ndim != 3 or a.shape[0] != len(s) or a.shape[2] != self._action_dim:
            raise InputError("actions", None, f"expected shape ({len(s)}, H, {self._action_dim}), got {a.shape}")
        out, failures = [], []
        for i in range(len(s)):
            out.append(self._rollout(s[i], a[i]))
            failures.append(self.hand.failure)
        self.last_failures = failures
        return np.stack(out) if out else np.zeros((0, a.shape[1] + 1, self._width))

    def header(self) -> dict:
        """What rebuilds this model (`from_saved(header, {}, source)`): object, hand, walls, as the
        JSON a model file holds."""
        header = {"kind": self.kind, "object": self.object_name, "hand": self.hand.params.to_dict(),
                  "features": self.features, "walls": [w.tolist() for w in self.hand.walls]}
        return json.loads(json.dumps(header, default=json_default))

    def save(self, path) -> None:
        write_model(path, self.header(), {})

    @classmethod
    def from_saved(cls, header: dict, arrays: dict, source: str) -> "SimModel":
        obj, hand = header.get("object"), header.get("hand")
        if not isinstance(obj, str) or (obj not in OBJECT_NAMES and not obj.endswith((".yaml", ".yml"))):
            raise InputError(source, "object", f"expected one of {', '.join(OBJECT_NAMES)}, got {short_repr(obj)}")
        if not isinstance(hand, (dict, str)):
            raise InputError(source, "hand", f"expected hand parameters (a mapping), got {short_repr(hand)}")
        try:
            walls = tuple(np.asarray(w, dtype=float).reshape(-1, 2) for w in header.get("walls") or ())
        except (TypeError, ValueError):
            raise InputError(source, "walls", "expected a list of polygons of [x, y] points (mm)") from None
        if not all(np.isfinite(w).all() for w in walls):
            raise InputError(source, "walls", "expected finite coordinates (mm)")
        return cls(obj, hand, walls)
