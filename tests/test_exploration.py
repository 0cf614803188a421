"""PDDM's velocity exploration."""

import numpy as np
import pytest

from ptl_agents.exploration import VelocityExploration


def test_actions_move_smoothly_within_limits_and_turn_back():
    explore = VelocityExploration(24, n_envs=3, seed=0)
    actions = [explore(episode_start=np.ones(3, bool))]
    actions += [explore() for _ in range(200)]
    a = np.array(actions)
    assert a.shape == (201, 3, 24)
    assert a.min() >= -1 and a.max() <= 1
    steps = np.abs(np.diff(a, axis=0))
    assert steps.max() <= 0.15 + 1e-12
    # away from the bounds every coordinate moves by at least vel_min each step
    inside = (np.abs(a[:-1]) < 0.85) & (np.abs(a[1:]) < 0.85)
    assert steps[inside].min() >= 0.05 - 1e-12
    # coordinates do not stick at a bound for long
    at_bound = np.abs(a) >= 1.0
    assert at_bound.mean() < 0.2
    # a velocity drawn at step 2k is used for steps 2k and 2k+1 (PDDM's counter)
    d = np.diff(a, axis=0)
    n = (len(d) - 1) // 2
    held = np.isclose(d[1 : 1 + 2 * n : 2], d[2 : 2 + 2 * n : 2])
    fresh = np.isclose(d[2 : 2 * n : 2], d[3 : 2 * n + 1 : 2])
    assert held.mean() > 0.7  # equal unless a bound clipped the move
    assert fresh.mean() < 0.1


def test_seeded_and_episode_start_resets_rows():
    a, b = VelocityExploration(4, 2, seed=5), VelocityExploration(4, 2, seed=5)
    first = [a(np.ones(2, bool))] + [a() for _ in range(5)]
    second = [b(np.ones(2, bool))] + [b() for _ in range(5)]
    np.testing.assert_array_equal(first, second)
    before = a()
    after = a(np.array([True, False]))
    assert np.abs(after[1] - before[1]).max() <= 0.15 + 1e-12
    assert not np.allclose(after[0], before[0])


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="vel_min"):
        VelocityExploration(4, vel_min=0.2, vel_max=0.1)
    with pytest.raises(ValueError, match="hold"):
        VelocityExploration(4, hold=0)
