"""The closed loop: observe, decide, apply, log, at 10 Hz.

`run_closed_loop` drives any `Hand` with any `Controller` until the goal is
reached, the object drops, the hand stops (actuator or load limit, a bus or
camera fault, the watchdog: the hand's `stop_reason` says which), the controller has nothing more to do (open loop), the step
cap, lost tracking (the observed position NaN for `lost_limit` steps in a
row: a real camera lost the object) or Ctrl-C. On a real hand the loop holds
the 0.1 s period (`realtime=True`); the sim runs as fast as it can. Whatever
stops it, the hand is released on the way out when the run was interrupted
or failed, and everything recorded so far is returned.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from handplan import stopping
from handplan.control.base import Controller
from handplan.layout import CONTROL_PERIOD

STOPS = ("goal", "dropped", "hand_stopped", "plan_done", "step_cap", "lost_tracking", "interrupted")
#: hand failure categories that mean the object fell (others stop the hand: limits, bus, watchdog...)
DROP_CATEGORIES = ("dropped", "object lost")


@dataclass
class TrackResult:
    controller: str
    rows: np.ndarray  # (T + 1, 13+) observed rows, the start first
    actions: np.ndarray  # (T, 2)
    targets: np.ndarray  # (T, 2) the controller's intermediate goal (NaN where none)
    predicted: np.ndarray  # (T, 2) the model's predicted next position (NaN where none)
    p_fail: np.ndarray  # (T,) the gate's P(fail) of each applied action (NaN without a gate)
    compute_s: np.ndarray  # (T,) controller time per step, s
    stop: str  # one of STOPS
    reason: str | None = None  # the hand's stop reason, or what interrupted it
    fallbacks: int = 0  # MPC solve failures that fell back to the carrot step
    refused: int = 0  # candidate actions refused by the gate over the run
    wall_time: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(len(self.actions))

    @property
    def positions(self) -> np.ndarray:
        return self.rows[:, :2]

    @property
    def reached(self) -> bool:
        return self.stop == "goal"

    @property
    def dropped(self) -> bool:
        return self.stop == "dropped"


def run_closed_loop(hand, controller: Controller, goal, *, max_steps: int, episode_start=None,
                    realtime: bool = False, period: float = CONTROL_PERIOD, lost_limit: int = 10,
                    on_step=None) -> TrackResult:
    """Run `controller` on `hand` (already holding the object at the start).

    `goal` has `satisfied(x, y, angle)` (a scenario's goal region).
    `on_step(step, row, decision, compute_s)` is called after every applied
    action (the rerun logger hooks here). A controller with an
    `observe(prev_row, action, row)` method (one adapting its model online) is
    told every applied step. The hand is released when the run ends by an
    interruption or an exception.
    """
    row = np.asarray(hand.observe(), dtype=float)
    controller.reset(row, episode_start)
    observe = getattr(controller, "observe", None)
    rows, actions, targets, predicted, p_fail, compute = [row], [], [], [], [], []
    fallbacks = refused = 0
    stop, reason = "step_cap", None
    lost = 0
    t_start = time.perf_counter()
    next_tick = time.monotonic()
    try:
        if _at_goal(goal, row):
            stop = "goal"
        else:
            for step in range(max_steps):
                stopping.check_hurry()  # also where a Ctrl-C that a pymunk callback swallowed shows
                if not np.isfinite(row[0]) or not np.isfinite(row[1]):
                    lost += 1
                    if lost >= lost_limit:
                        stop, reason = "lost_tracking", f"object position not seen for {lost} steps"
                        break
                    # hold still until the tracker sees the object again
                    row = _wait(hand, realtime, period, next_tick)
                    next_tick += period
                    continue
                lost = 0
                t0 = time.perf_counter()
                decision = controller.act(row, step)
                dt = time.perf_counter() - t0
                if decision.done:
                    stop = "plan_done"
                    break
                ok = hand.apply(decision.action)
                if realtime:
                    next_tick += period
                    delay = next_tick - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    else:
                        next_tick = time.monotonic()
                prev, row = row, np.asarray(hand.observe(), dtype=float)
                if observe is not None:
                    # an adapting controller learns from the step (its time counts as the controller's)
                    t1 = time.perf_counter()
                    observe(prev, decision.action, row)
                    dt += time.perf_counter() - t1
                rows.append(row)
                actions.append(np.asarray(decision.action, dtype=float))
                targets.append(_xy(decision.target))
                predicted.append(_xy(decision.predicted))
                p_fail.append(math.nan if decision.p_fail is None else decision.p_fail)
                compute.append(dt)
                fallbacks += int(decision.fallback)
                refused += decision.refused
                if on_step is not None:
                    on_step(step, row, decision, dt)
                if not ok or hand.dropped():
                    reason = getattr(hand, "stop_reason", None) or "the hand stopped"
                    category = getattr(hand, "failure_reason", None) or reason.split(":")[0]
                    stop = "dropped" if category in DROP_CATEGORIES else "hand_stopped"
                    break
                if _at_goal(goal, row):
                    stop = "goal"
                    break
    except KeyboardInterrupt as exc:
        stop = "interrupted"
        reason = stopping.signal_name(exc.signum) if isinstance(exc, stopping.StopRequested) else "Ctrl-C"
        hand.release()
    except BaseException:
        hand.release()
        raise
    return TrackResult(
        controller=controller.name, rows=np.array(rows), actions=np.array(actions).reshape(-1, 2),
        targets=np.array(targets).reshape(-1, 2), predicted=np.array(predicted).reshape(-1, 2),
        p_fail=np.array(p_fail, dtype=float), compute_s=np.array(compute, dtype=float), stop=stop,
        reason=reason, fallbacks=fallbacks, refused=refused, wall_time=time.perf_counter() - t_start)


def _at_goal(goal, row) -> bool:
    if not (np.isfinite(row[0]) and np.isfinite(row[1])):
        return False
    a = row[2] if np.isfinite(row[2]) else None
    return goal.satisfied(float(row[0]), float(row[1]), None if a is None else float(a))


def _xy(v) -> np.ndarray:
    return np.full(2, np.nan) if v is None else np.asarray(v, dtype=float)[:2]


def _wait(hand, realtime: bool, period: float, next_tick: float) -> np.ndarray:
    if realtime:
        delay = next_tick + period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return np.asarray(hand.observe(), dtype=float)
