"""MC returns and the Q-vs-return gap of a recorded evaluation episode."""

import numpy as np

from ira.evaluation import complete_steps, discounted_returns, value_gap


def test_discounted_returns_by_hand():
    r = np.array([1.0, 2.0, 3.0])
    # G2 = 3, G1 = 2 + 0.5 * 3 = 3.5, G0 = 1 + 0.5 * 3.5 = 2.75; a 0 discount cuts the sum
    assert np.allclose(discounted_returns(r, np.ones(3), 0.5), [2.75, 3.5, 3.0])
    assert np.allclose(discounted_returns(r, np.array([1.0, 0.0, 1.0]), 0.5), [2.0, 2.0, 3.0])


def test_complete_steps_leaves_out_the_truncated_tail():
    # 0.99^299 = 0.0495 <= 0.05 < 0.99^298: the last 299 steps of 500 are left out
    assert complete_steps(np.ones(500), 0.99) == 201
    assert complete_steps(np.ones(100), 0.99) == 0  # every return is cut short
    assert complete_steps(np.r_[np.ones(99), 0.0], 0.99) == 100  # ended by termination
    assert complete_steps(np.ones(5), 0.5, tail_weight=0.25) == 3  # 0.5^2 = 0.25


def test_value_gap_averages_the_complete_steps_only():
    q = np.array([4.0, 6.0, 8.0, 100.0, 100.0])
    g = np.array([3.0, 5.0, 4.0, 0.0, 0.0])
    gap = value_gap(q, g, np.ones(5), 0.5, tail_weight=0.25)  # the first 3 steps
    assert gap == {"q": 6.0, "mc_return": 4.0, "gap": 2.0, "steps": 3.0}
    assert value_gap(q, g, np.ones(5), 0.99) is None
