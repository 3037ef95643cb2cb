"""Event trigger (2.79), spec 02b 5."""

import pytest

from gridswarm.agents.trigger import EventTrigger, psi

GAINS = dict(v=1e2, w=1e3, p=10.0, q=0.0)


def test_psi_weights_each_quantity():
    assert psi(GAINS, (1.0, 1.0, 0.5, 0.3), (1.0, 1.0, 0.5, 0.3)) == 0.0
    assert psi(GAINS, (1.01, 0.999, 0.4, 9.0), (1.0, 1.0, 0.5, 0.3)) == pytest.approx(1.0 + 1.0 + 1.0)


def test_fires_first_then_above_threshold_only():
    tr = EventTrigger(GAINS)
    assert tr.fire(0.0, 1.0, 1.0, 0.5, 0.3)  # first message at activation
    assert not tr.fire(0.01, 1.005, 1.0, 0.5, 0.3)  # psi = 0.5
    assert not tr.fire(0.02, 1.0099, 1.0, 0.5, 0.3)  # psi = 0.99
    assert tr.fire(0.03, 1.011, 1.0, 0.5, 0.3)  # psi = 1.1
    assert tr.last == (1.011, 1.0, 0.5, 0.3) and tr.t_last == 0.03
    assert not tr.fire(0.04, 1.015, 1.0, 0.5, 0.3)  # measured against the new last-sent values


def test_dwell():
    tr = EventTrigger(GAINS, dwell_s=0.05)
    assert tr.fire(0.0, 1.0, 1.0, 0.5, 0.3)
    assert not tr.fire(0.03, 1.5, 1.0, 0.5, 0.3)  # psi = 50 but within the dwell time
    assert tr.fire(0.05, 1.5, 1.0, 0.5, 0.3)
