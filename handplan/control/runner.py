"""The closed loop: observe, decide, apply, log, at 10 Hz (the one episode loop, `handplan.hardware.loop`).

`run_closed_loop` drives any `Hand` with any `Controller` until the goal is
reached, the object drops, the hand stops (actuator or load limit, a bus or
camera fault, the watchdog: the hand's `stop_reason` says which), the controller has nothing more to do (open loop), the step
cap, lost tracking (the observed position NaN for `lost_limit` steps in a
row: a real camera lost the object) or Ctrl-C. On a real hand the loop holds
the 0.1 s period (`realtime=True`); the sim runs as fast as it can. Whatever
stops it, the hand is released on the way out when the run was interrupted
or failed, and everything recorded so far is returned.

A run that ends at the step cap says why in its `reason`: given the
reference it followed, how far along the path the object got, how far from
the goal it is, and whether it had stopped advancing (for how many steps, and
how little it moved meanwhile) or was at the goal's position with the wrong
orientation.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from handplan import stopping
from handplan.control.base import Controller
from handplan.control.reference import Progress
from handplan.data.run_file import TrackedRun
from handplan.hardware.loop import HOLD, EpisodeRecord, episode_loop
from handplan.hardware.hand import StopReason
from handplan.layout import CONTROL_PERIOD

#: steps without progress along the path after which a run at the step cap is called stalled
STALL_STEPS = 20

STOPS = ("goal", "dropped", "hand_stopped", "plan_done", "step_cap", "lost_tracking", "interrupted")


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

    def to_run(self, figures: dict, object_name: str | None = None, hand: str | None = None) -> TrackedRun:
        """The run as its file's content (`handplan.data.run_file`)."""
        return TrackedRun(object=object_name, hand=hand, figures=figures, rows=self.rows, actions=self.actions,
                          targets=self.targets, predicted=self.predicted, p_fail=self.p_fail,
                          compute_ms=np.asarray(self.compute_s, dtype=float) * 1e3)


def run_closed_loop(hand, controller: Controller, goal, *, max_steps: int, episode_start=None,
                    realtime: bool = False, period: float = CONTROL_PERIOD, lost_limit: int = 10,
                    on_step=None, reference=None) -> TrackResult:
    """Run `controller` on `hand` (already holding the object at the start), in the one episode loop.

    `goal` has `satisfied(x, y, angle)` (a scenario's goal region).
    `on_step(step, row, decision, compute_s)` is called after every applied
    action (the rerun logger hooks here). A controller with an
    `observe(prev_row, action, row)` method (one adapting its model online) is
    told every applied step. The hand is released when the run ends by an
    interruption or an exception. With the `reference` (a `Reference`) it
    followed, a run ending at the step cap says where it got stuck. A real
    hand that holds still for its servos' heat is waited out (its own limit
    on the pause ends the run).
    """
    first = np.asarray(hand.observe(), dtype=float)
    controller.reset(first, episode_start)
    observe = getattr(controller, "observe", None)
    record = EpisodeRecord()
    targets, predicted, p_fail, compute = [], [], [], []
    counts = {"fallbacks": 0, "refused": 0, "lost": 0}
    watch = None if reference is None else _ProgressWatch(reference)
    pending = {}  # the decision whose action is under way, and its compute time

    def act(row, step):
        if not np.isfinite(row[0]) or not np.isfinite(row[1]):
            counts["lost"] += 1
            if counts["lost"] >= lost_limit:
                return StopReason("lost_tracking", f"object position not seen for {counts['lost']} steps")
            return HOLD  # hold still until the tracker sees the object again
        counts["lost"] = 0
        t0 = time.perf_counter()
        decision = controller.act(row, step)
        pending["decision"], pending["dt"] = decision, time.perf_counter() - t0
        return None if decision.done else decision.action

    def after_step(step, prev, sent, row):
        decision, dt = pending["decision"], pending["dt"]
        if observe is not None:
            # an adapting controller learns from the step (its time counts as the controller's)
            t1 = time.perf_counter()
            observe(prev, sent.action, row)
            dt += time.perf_counter() - t1
        if watch is not None:
            watch.update(row, step)
        targets.append(_xy(decision.target))
        predicted.append(_xy(decision.predicted))
        p_fail.append(math.nan if decision.p_fail is None else decision.p_fail)
        compute.append(dt)
        counts["fallbacks"] += int(decision.fallback)
        counts["refused"] += decision.refused
        if on_step is not None:
            on_step(step, row, decision, dt)

    def at_goal(row, late):
        return StopReason("goal") if _at_goal(goal, row) else None

    t_start = time.perf_counter()
    try:
        why = episode_loop(hand, act, max_steps=max_steps, period=period if realtime else None, record=record,
                          on_observe=at_goal, on_step=after_step, wait_out_pauses=True)
        stop, reason = _stop_of(why)
        if stop == "step_cap":
            reason = _step_cap_reason(goal, [first, *record.next_states], watch)
    except KeyboardInterrupt as exc:
        stop = "interrupted"
        reason = stopping.signal_name(exc.signum) if isinstance(exc, stopping.StopRequested) else "Ctrl-C"
        hand.release()
    except BaseException:
        hand.release()
        raise
    n = len(compute)  # the steps logged in full (an interruption may land between recording and logging)
    action_dim = len(record.actions[0]) if n else 2  # d actions a step on a hand of d fingers
    return TrackResult(
        controller=controller.name, rows=np.array([first, *record.next_states[:n]]),
        actions=np.array(record.actions[:n], dtype=float).reshape(-1, action_dim),
        targets=np.array(targets[:n]).reshape(-1, 2), predicted=np.array(predicted[:n]).reshape(-1, 2),
        p_fail=np.array(p_fail[:n], dtype=float), compute_s=np.array(compute[:n], dtype=float), stop=stop,
        reason=reason, fallbacks=counts["fallbacks"], refused=counts["refused"],
        wall_time=time.perf_counter() - t_start)


def _stop_of(why: StopReason) -> tuple[str, str | None]:
    """The run's stop (one of STOPS) and its reason, from the episode's end."""
    if why.kind in ("goal", "step_cap", "lost_tracking", "interrupted"):
        return why.kind, why.detail or None
    if why.kind == "actions_done":
        return "plan_done", None
    return ("dropped" if why.is_drop else "hand_stopped"), str(why)


class _ProgressWatch:
    """How far along the reference the object has got, and the last step it advanced."""

    def __init__(self, reference):
        self.reference = reference
        self.progress = Progress(reference)
        self.best, self.advanced_at = 0, -1

    def update(self, row, step: int) -> None:
        if np.isfinite(row[0]) and np.isfinite(row[1]):
            i = self.progress.update(row[:2])
            if i > self.best:
                self.best, self.advanced_at = i, step


def _step_cap_reason(goal, rows: list, watch: _ProgressWatch | None) -> str | None:
    """Why a run used up its steps, in one line (None when nothing is known: no finite position)."""
    seen = [r for r in rows if np.isfinite(r[0]) and np.isfinite(r[1])]
    if not seen:
        return None
    last = seen[-1]
    err, ang = goal.error(float(last[0]), float(last[1]), float(last[2]) if np.isfinite(last[2]) else None)
    if err <= goal.tolerance and ang is not None:
        return (f"at the goal's position ({err:.1f} mm) but {ang:.2f} rad off its orientation "
                f"(tolerance {goal.angle_tolerance:g} rad)")
    where = f"{err:.1f} mm from the goal"
    if watch is None:
        return where
    pct = 100.0 * watch.best / max(watch.reference.last, 1)
    steps = len(rows) - 1
    idle = steps - 1 - watch.advanced_at
    if idle < STALL_STEPS:
        return f"still advancing at {pct:.0f} % of the path, {where}"
    span = min(idle, 100, len(seen) - 1)
    moved = float(np.hypot(*(np.asarray(seen[-1][:2]) - np.asarray(seen[-1 - span][:2]))))
    return (f"stalled at {pct:.0f} % of the path, {where}: no progress along the path for {idle} steps "
            f"(the object moved {moved:.2f} mm over the last {span})")


def _at_goal(goal, row) -> bool:
    if not (np.isfinite(row[0]) and np.isfinite(row[1])):
        return False
    a = row[2] if np.isfinite(row[2]) else None
    return goal.satisfied(float(row[0]), float(row[1]), None if a is None else float(a))


def _xy(v) -> np.ndarray:
    return np.full(2, np.nan) if v is None else np.asarray(v, dtype=float)[:2]
