"""The `Hand` protocol as the sim implements it: the action sent, one set of stop kinds, status."""

import numpy as np
import pytest

from handplan.hardware.hand import DROP_KINDS, FAILURE_KINDS, STOP_KINDS, Applied, Hand, HandStatus, StopReason
from handplan.hardware.sim_hand import SimHand
from handplan.layout import ACTION_LIMIT


@pytest.fixture
def hand():
    h = SimHand("cyl35", seed=3)
    assert h.grasp()
    return h


def test_the_sim_hand_is_a_hand(hand):
    assert isinstance(hand, Hand)
    assert hand.stop_reason is None and not hand.paused and hand.pause_reason is None


def test_apply_returns_the_action_sent_clipped_to_the_actuators_range(hand):
    asked = np.array([0.5, -0.25])
    sent = hand.apply(asked)
    assert isinstance(sent, Applied) and sent.ok and not sent.held
    np.testing.assert_array_equal(sent.action, asked)
    sent = hand.apply((4.0, -2.0))
    np.testing.assert_array_equal(sent.action, (ACTION_LIMIT, -ACTION_LIMIT))


def test_clipping_sends_what_the_sim_would_have_done_with_the_clipped_action():
    a, b = SimHand("cyl35", seed=5), SimHand("cyl35", seed=5)
    assert a.grasp() and b.grasp()
    a.apply((9.0, 0.0))
    b.apply((ACTION_LIMIT, 0.0))
    np.testing.assert_array_equal(a.observe(), b.observe())


@pytest.mark.parametrize("bad", [(np.nan, 0.0), (1.0, 2.0, 3.0), "left"])
def test_an_invalid_action_stops_the_hand_with_its_kind(hand, bad):
    before = hand.observe()
    sent = hand.apply(bad)
    assert not sent.ok and hand.dropped()
    assert hand.stop_reason.kind == "invalid_action" and not hand.stop_reason.is_failure
    np.testing.assert_array_equal(sent.action, (0.0, 0.0))
    np.testing.assert_array_equal(hand.observe(), before)  # nothing moved
    assert not hand.apply((0.0, 0.0)).ok  # stopped stays stopped until reset
    hand.reset()
    assert hand.stop_reason is None


def test_a_drop_is_a_typed_stop_reason_of_the_drop_kinds(hand):
    while hand.apply((-1.5, 1.5)).ok:  # push sideways until the hand stops
        pass
    why = hand.stop_reason
    assert why.kind in FAILURE_KINDS and why.is_failure and why.detail
    assert why.is_drop == (why.kind in DROP_KINDS)
    assert StopReason.parse(str(why)) == why  # as written to files, read back


def test_status_reports_the_actuators(hand):
    status = hand.status()
    assert isinstance(status, HandStatus)
    np.testing.assert_array_equal(status.angles, hand.sim.phi)
    np.testing.assert_allclose(status.loads, hand.observe()[11:13])
    assert status.temperatures.shape == (2,) and np.all(np.isnan(status.temperatures))


def test_every_kind_is_one_of_the_set():
    with pytest.raises(ValueError, match="unknown stop kind"):
        StopReason("object lost")
    assert len(set(STOP_KINDS)) == len(STOP_KINDS)
    assert str(StopReason("step_cap")) == "step_cap"
