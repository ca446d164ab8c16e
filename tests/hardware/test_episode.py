"""The one episode loop (`handplan.hardware.loop`) on the sim hand: what it records and why it ends."""

import numpy as np

from handplan.hardware.loop import HOLD, EpisodeRecord, Ticker, episode_loop
from handplan.hardware.hand import StopReason
from handplan.hardware.sim_hand import SimHand


def grasped(seed=3):
    hand = SimHand("cyl35", seed=seed)
    assert hand.grasp()
    return hand


def test_a_step_cap_records_every_step_and_chains_the_states():
    hand, record = grasped(), EpisodeRecord()
    why = episode_loop(hand, lambda row, step: (0.5, 0.5) if step % 2 else (-0.5, -0.5), max_steps=12,
                       record=record)
    assert why == StopReason("step_cap", "12 steps") and not why.is_failure
    assert len(record) == 12
    np.testing.assert_array_equal(np.array(record.states[1:]), np.array(record.next_states[:-1]))
    np.testing.assert_array_equal(record.actions[0], (-0.5, -0.5))
    np.testing.assert_array_equal(record.next_states[-1], hand.observe())


def test_a_drop_ends_the_episode_with_its_transition_recorded():
    hand, record = grasped(), EpisodeRecord()
    why = episode_loop(hand, lambda row, step: (-1.5, 1.5), max_steps=5000, record=record)
    assert why.is_failure and why == hand.stop_reason
    assert len(record) >= 1 and np.array_equal(record.next_states[-1], hand.observe())


def test_held_ticks_record_nothing_and_count_toward_the_cap():
    hand, record = grasped(), EpisodeRecord()
    seen = []
    why = episode_loop(hand, lambda row, step: HOLD if step < 3 else (0.2, 0.2), max_steps=6, record=record,
                       on_step=lambda step, state, sent, nxt: seen.append(step))
    assert why.kind == "step_cap" and len(record) == 3 and seen == [3, 4, 5]


def test_a_refused_action_ends_the_episode_and_records_nothing_for_it():
    hand, record = grasped(), EpisodeRecord()
    why = episode_loop(hand, lambda row, step: (0.1, 0.1) if step == 0 else (np.nan, 0.0), max_steps=10,
                       record=record)
    assert why.kind == "invalid_action" and len(record) == 1


def test_the_decider_and_the_observer_end_episodes_with_their_own_reasons():
    hand = grasped()
    assert episode_loop(hand, lambda row, step: None, max_steps=10).kind == "actions_done"
    mine = StopReason("lost_tracking", "test")
    assert episode_loop(hand, lambda row, step: mine, max_steps=10) == mine
    record = EpisodeRecord()
    goal = StopReason("goal")
    why = episode_loop(hand, lambda row, step: (0.3, 0.3), max_steps=50, record=record,
                       on_observe=lambda row, late: goal if len(record) == 4 else None)
    # the observer sees the 5th observation before it is recorded: the episode ends after 5 transitions
    assert why == goal and len(record) == 5


def test_the_ticker_keeps_the_period_and_marks_a_missed_tick_late():
    ticker = Ticker(0.2)  # (late means 0.1 s past the tick: a busy machine does not stall that long here)
    ticker.wait()
    assert not ticker.late()
    ticker._tick -= 1.0  # the loop stalled for five periods
    assert ticker.late()
    ticker.wait()
    assert not ticker.late()  # the clock restarted at the stall: the next tick is on time
    assert not Ticker(None).late()
