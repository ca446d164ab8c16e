"""Follow-the-carrot, as the reference tracked its plans.

The intermediate goal (the carrot) sits `lookahead` points ahead of where the
object has got to along the reference path and moves forward as the object
advances; past the path's end it is the goal's centre. Each step the model
predicts the next position for every action of the discrete set, the gate
(when given) removes those whose drop probability reaches its threshold, and
the action landing closest to the carrot is applied. When the gate refuses
them all, the least risky one is taken (and counted).

Where no action of the set brings the object closer in one step (not in the
reference: the fingers' response lags, or the object must first move away
from the carrot), the one-step choice is a local minimum: it swaps between
actions that undo each other and the object stays put until the step cap.
There each action is judged instead by its rollout held for `lookahead`
steps (the carrot's own horizon; plans hold their actions for 5-30 steps),
by how close it passes to the carrot; `lookaheads` counts those steps.

A model can also be wrong about a state and keep promising progress the
object does not make (on a concave object's pocket, the grasp the sim
rebuilds from the row is not the hand's): an action that, `MISS_LIMIT`
times in a row, brought the object less than half as much closer to the
carrot as predicted is set aside, and the next best tried, until the object
advances along the path (`misses` per action).

Where the plan's path stands still for a while (the plan changes the grasp
there, the loads, before the object moves on) a perturbed hand may hold the
object a little off that stretch, where no action comes nearer the carrot
and the carrot, tied to the object's progress, never moves (not in the
reference either): after `reference.STALL_STEPS` steps behind the plan's schedule
without progress along the path, the object moving less than
`reference.STILL_MM` over them (stuck, not slow), the carrot moves on along the
plan, a point a step (never past the schedule), until the object advances
and its progress takes over again (`moved_on` counts those steps).

`spread` (not in the reference; 0 by default) makes the carrot prefer actions
the model is sure of: each candidate's distance to the carrot is increased by
`spread` times its predicted position spread (the ensemble members' std of
the next position, mm; a model with no one-step uncertainty adds nothing),
so that of two actions landing about as close, the one whose outcome the
members agree on wins.

`clearance` (not in the reference; `base.CLEARANCE`, 1 mm, by default; 0 turns
it off) keeps the carrot off the scenario's obstacles: an action whose
predicted next pose brings the object's profile within `clearance` mm of an
obstacle is set aside (as the gate sets aside risky ones), so a tracker
thrown off the path toward a wall does not follow the carrot into it. Once
the object is already that near, only the actions predicted to touch are set
aside; when every action is, the rule gives way (`ClearanceRule`;
`kept_clear` counts the steps it changed the choice).

`load` (a share of the hand's `max_load`, `LOAD_GUARD` = 0.95 by default; 0
turns it off): once an actuator's observed load reaches it, the actions that
close that actuator further are set aside (`LoadGuard`; `guarded` counts the
steps it changed the choice), so the carrot backs off before the hand's own
overload stop. The learned models see the limit too late to plan around it.

`paced` (the default; not in the reference, whose carrot is `paced: false`)
keeps the carrot from running ahead of the plan's schedule: the carrot's base
is the lesser of the object's progress and the step count, so an object ahead
of time is held back to the plan's pace (which is what the time-indexed
tracking error scores), as the MPC and MPPI are held by default.
"""

from __future__ import annotations

import numpy as np

from handplan.control.base import CLEARANCE, LOAD_GUARD, ClearanceRule, Decision, KeepsRules, LoadGuard
from handplan.control.predictor import StepPredictor
from handplan.control.reference import Pace, PacedController, Reference
from handplan.layout import discrete_actions


#: promised-but-undelivered steps in a row after which an action is set aside until the object advances
MISS_LIMIT = 5


class CarrotController(PacedController, KeepsRules):
    name = "carrot"

    def __init__(self, predictor: StepPredictor, reference: Reference, lookahead: int = 10, gate=None,
                 goal=None, actions: np.ndarray | None = None, paced: bool = True, spread: float = 0.0,
                 clearance: float = CLEARANCE, profile=None, obstacles=(), max_load: float | None = None,
                 load: float = LOAD_GUARD):
        self.paced = bool(paced)
        self.load_guard = LoadGuard(predictor.layout, max_load, load)
        self.spread = float(spread)
        self.clearance_rule = ClearanceRule(profile, obstacles, clearance)
        self.predictor = predictor
        self.reference = reference
        self.lookahead = int(lookahead)
        self.gate = gate
        self.goal_centre = None if goal is None else np.asarray(goal.position, dtype=float)
        # the discrete set of the model's hand by default: the RUM's eight on the T42
        self.actions = np.asarray(discrete_actions(predictor.layout.fingers) if actions is None else actions,
                                  dtype=float)
        self.pace = Pace(reference, paced)
        self.lookaheads = 0  # steps chosen by the held rollouts (no single step came closer)
        self.misses = np.zeros(len(self.actions), dtype=int)  # per action: promised progress not delivered
        self._last = None

    def reset(self, row, episode_start=None) -> None:
        self.pace = Pace(self.reference, self.paced)
        self.lookaheads = 0
        self.reset_rules()
        self.misses[:] = 0
        self._last = None
        self.predictor.set_episode_start(episode_start if episode_start is not None else row)

    def carrot(self, row, step: int = 0) -> np.ndarray:
        # the object's progress, held to the plan's schedule when paced, moving on where it stalled
        i = self.pace.update(row[:2], step)
        if i + self.lookahead > self.reference.last and self.goal_centre is not None:
            return self.goal_centre
        return self.reference.point(i + self.lookahead)

    def act(self, row, step: int) -> Decision:
        before = self.progress.index
        target = self.carrot(row, step)
        self._judge_last(row, step, advanced=self.progress.index > before)
        decision = self.choose(row, target)
        k = int(np.flatnonzero(np.all(self.actions == decision.action, axis=1))[0])
        self._last = (step, np.asarray(row[:2], dtype=float), k, decision.predicted, np.asarray(target, dtype=float))
        return decision

    def _judge_last(self, row, step: int, advanced: bool) -> None:
        """Count a miss for the last step's action when the model said it would bring the object
        closer to the carrot and it did not, by half as much; advancing along the path forgives them
        all. (The MPC's fallback acts now and then: only a step right after its own is judged.)"""
        last, self._last = self._last, None
        if advanced:
            self.misses[:] = 0
            return
        if last is None or last[0] != step - 1 or not np.all(np.isfinite(row[:2])):
            return
        _, prev, k, predicted, target = last
        promised = np.hypot(*(prev - target)) - np.hypot(*(predicted - target))
        delivered = np.hypot(*(prev - target)) - np.hypot(*(np.asarray(row[:2]) - target))
        if promised > 0 and not delivered > 0.5 * promised:
            self.misses[k] += 1
        else:
            self.misses[k] = 0

    def choose(self, row, target) -> Decision:
        """The gated action among the set whose predicted next position is closest to `target`."""
        pos, std = self.predictor.next_positions(row, self.actions, with_std=True)
        d = np.hypot(pos[:, 0] - target[0], pos[:, 1] - target[1])
        distrusted = self.misses >= MISS_LIMIT
        if distrusted.all():
            self.misses[:] = 0
        elif distrusted.any():
            # the model keeps promising these actions here and the object does not follow: others first
            d = np.where(distrusted, np.inf, d)
        now = float(np.hypot(row[0] - target[0], row[1] - target[1]))
        if self.lookahead > 1 and np.isfinite(now) and not (np.nanmin(d) < now):
            # no action brings the object closer in one step: judge each held for `lookahead` steps
            held = np.repeat(self.actions[:, None, :], self.lookahead, axis=1)
            roll = self.predictor.rollout_positions(row, held)
            d = np.min(np.hypot(roll[..., 0] - target[0], roll[..., 1] - target[1]), axis=1)
            self.lookaheads += 1
        if self.spread and std is not None:
            # after the look-ahead test, which asks whether any action comes closer at all
            d = d + self.spread * np.nan_to_num(np.hypot(std[:, 0], std[:, 1]), nan=0.0)
        d = self.clearance_rule.apply(row, pos, d)
        pf = None
        refused = 0
        if self.gate is not None:
            rows = np.repeat(np.asarray(row, dtype=float)[None, :], len(self.actions), axis=0)
            pf = np.asarray(self.gate.p_fail(rows, self.actions), dtype=float)
            bad = ~(pf < self.gate.threshold)
            refused = int(bad.sum())
            if refused == len(d):
                d = pf  # nothing allowed: the least risky action
            else:
                d = np.where(bad, np.inf, d)
        over = self.load_guard.over(row)
        if over is not None:
            closing = LoadGuard.closes(self.actions, over)
            if not closing.all():
                guarded = np.where(closing, np.inf, d)
                self.load_guard.guarded += int(np.argmin(guarded) != np.argmin(d))
                d = guarded
        k = int(np.argmin(d))
        return Decision(self.actions[k].copy(), target=np.asarray(target, dtype=float), predicted=pos[k],
                        predicted_std=None if std is None else std[k],
                        p_fail=None if pf is None else float(pf[k]), refused=refused)
