"""The one episode loop: observe, decide, apply, wait for the tick, observe, record, until an end.

Collection on the sim, collection on the real hand and closed-loop tracking
all run their episodes here, on any `Hand`:

    reason = episode_loop(hand, act, max_steps=1000, period=0.1, record=record)

- `act(row, step)` decides from the latest observation: an action, `HOLD`
  (apply nothing this tick and look again: a tracker that lost the object
  waits for it), None (nothing more to do: "actions_done") or a `StopReason`
  (the decider ends the episode itself).
- `apply` says what was sent. A transition (state, the action sent, the
  next state, the state's time stamp, whether the observation was late) is
  recorded for every action that reached the actuators, the one that ended
  in a drop or at a limit included; an action refused or faulted before
  moving ends the episode with nothing recorded for it.
- `on_observe(row, late)` sees every observation, the first included,
  before it is recorded, and may end the episode (the goal reached, an end
  the camera sees) after its transition is recorded.
- `on_step(step, state, sent, next_row)` runs after each recorded
  transition (the tracker's logs, an adapting model, progress).
- A hand that holds still (a real hand's servos too hot) ends the episode
  ("temperature") unless `wait_out_pauses`, when the loop holds too.

With a `period` the loop keeps the hand's control period (10 Hz): it sleeps
to each tick, and a tick missed by more than half a period marks the next
observation late and restarts the clock there (a stall is not made up by
rushing). Without one (the sim) it runs as fast as it can. The loop checks
for a hurried stop (a second Ctrl-C) at every step; an interruption
propagates to the caller with what was recorded already in `record`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from handplan import stopping
from handplan.hardware.hand import StopReason

#: `act` returns this to apply nothing this tick and observe again
HOLD = object()
#: an observation this far past its tick (a fraction of the period) is late
LATE_FRACTION = 0.5


@dataclass
class EpisodeRecord:
    """The transitions of one episode, appended as they happen (kept when the episode is cut short)."""

    states: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    next_states: list = field(default_factory=list)
    stamps: list = field(default_factory=list)  # time.time() of each transition's state
    late: list = field(default_factory=list)  # whether each next state was observed late

    def __len__(self) -> int:
        return len(self.states)

    def append(self, state, action, next_state, stamp: float, late: bool) -> None:
        self.states.append(state)
        self.actions.append(action)
        self.next_states.append(next_state)
        self.stamps.append(stamp)
        self.late.append(late)


class Ticker:
    """The control period's clock: `wait()` sleeps to the next tick, `late()` says whether it was missed."""

    def __init__(self, period: float | None):
        self.period = period
        self._tick = time.monotonic()

    def wait(self) -> None:
        if self.period is None:
            return
        self._tick += self.period
        delay = self._tick - time.monotonic()
        if delay > 0:
            time.sleep(delay)

    def late(self) -> bool:
        """After the observation that follows `wait()`: True when it came more than LATE_FRACTION of a
        period after its tick (the clock then restarts from now)."""
        if self.period is None:
            return False
        now = time.monotonic()
        if now - self._tick > LATE_FRACTION * self.period:
            self._tick = now
            return True
        return False


def episode_loop(hand, act: Callable, *, max_steps: int, period: float | None = None,
                record: EpisodeRecord | None = None, on_observe: Callable | None = None,
                on_step: Callable | None = None, wait_out_pauses: bool = False) -> StopReason:
    """Run one episode on `hand` (holding its object) until an end; why it ended.

    `max_steps` caps the control ticks (held ones included). The transitions go to `record`.
    """
    record = EpisodeRecord() if record is None else record
    ticker = Ticker(period)
    state = np.asarray(hand.observe(), dtype=float)
    stamp = time.time()
    reason = hand.stop_reason or (on_observe(state, False) if on_observe is not None else None)
    step = 0
    while reason is None:
        if step >= max_steps:
            return StopReason("step_cap", f"{max_steps} steps")
        stopping.check_hurry()  # also where a Ctrl-C that a pymunk callback swallowed shows
        decision = act(state, step)
        step += 1
        if decision is None:
            return StopReason("actions_done", "nothing more to do")
        if isinstance(decision, StopReason):
            return decision
        if decision is not HOLD:
            sent = hand.apply(decision)
            if sent.held and not wait_out_pauses:
                return StopReason("temperature", hand.pause_reason or "the hand holds still")
            if not sent.sent and not sent.held:
                return hand.stop_reason or StopReason("not_ready", "the hand refused the move")
        ticker.wait()
        nxt = np.asarray(hand.observe(), dtype=float)
        t_next, late = time.time(), ticker.late()
        seen = hand.stop_reason or (on_observe(nxt, late) if on_observe is not None else None)
        if decision is not HOLD and not sent.held:
            record.append(state, sent.action, nxt, stamp, late)
            if on_step is not None:
                on_step(step - 1, state, sent, nxt)
            if not sent.ok:
                return hand.stop_reason or StopReason("not_ready", "the hand stopped")
        # (held: nothing moved, no transition)
        reason, state, stamp = seen, nxt, t_next
    return reason
