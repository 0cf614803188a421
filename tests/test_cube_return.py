"""The cube's episode return charges a drop for the steps it cuts off (or once, as eq. 10)."""

import gymnasium as gym
import numpy as np
import pytest

import ptl_gym  # noqa: F401


def _drop_episode(charge: str, max_steps: int | None = None):
    kwargs = {"drop_charge": charge}
    if max_steps is not None:
        kwargs.update(max_episode_steps=max_steps, episode_steps=max_steps)
    env = gym.make("PTL-Cube-Big-v0", **kwargs)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    rewards, drop_terms = [], []
    while True:
        _, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 24).astype(np.float32))
        rewards.append(reward)
        drop_terms.append(info["reward_drop"])
        if terminated or truncated:
            return np.array(rewards), np.array(drop_terms), terminated


@pytest.mark.parametrize("max_steps", [None, 60])
def test_a_drop_costs_the_penalty_for_every_step_it_cuts_off(max_steps):
    rewards, drops, terminated = _drop_episode("remaining", max_steps)
    once_rewards, once_drops, _ = _drop_episode("once", max_steps)
    assert terminated and len(rewards) < (max_steps or 100)  # random actions drop the cube
    steps = max_steps or 100
    t = len(rewards)  # the drop happened at step t of the episode
    assert drops[-1] == -100.0 * (steps - t + 1) and (drops[:-1] == 0).all()
    assert once_drops[-1] == -100.0  # the paper's eq. 10 as written
    # the same episode otherwise: only the dropping step's reward differs
    np.testing.assert_array_equal(rewards[:-1], once_rewards[:-1])
    assert rewards[-1] - once_rewards[-1] == pytest.approx(-100.0 * (steps - t))


def test_holding_now_beats_dropping_at_once():
    env = gym.make("PTL-Cube-Big-v0")
    env.reset(seed=0)
    hold_return = sum(env.step(np.zeros(24, dtype=np.float32))[1] for _ in range(100))
    rewards, _, _ = _drop_episode("remaining")
    assert rewards.sum() < hold_return


def test_bad_drop_charge_is_refused():
    with pytest.raises(ValueError, match="drop_charge must be one of"):
        gym.make("PTL-Cube-Big-v0", drop_charge="never")


@pytest.mark.parametrize("env_id", ["PTL-Cube-Big-v0", "PTL-Baoding-Big-v0"])
def test_info_says_why_an_episode_ended(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    *_, info = env.step(np.zeros(24, dtype=np.float32))
    assert info["termination_reason"] is None  # held: the episode goes on
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(100):
        _, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 24).astype(np.float32))
        if terminated or truncated:
            break
    assert terminated and info["termination_reason"] == "drop" and info["is_drop"]
