"""The planner's safety margin on the drop height: the tasks, the policy, the CLI."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_pddm_fidelity import TINY, _DropsAfter, tiny

from ptl_agents import PTLAgent
from ptl_agents.cli import planning_overrides
from ptl_agents.config import ConfigError, resolve
from ptl_gym.tasks.baoding import BALL2_POS


def _sunk_ball_state(env: gym.Env, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """The reset observation, and a copy whose ball 2 sits ``depth`` above its drop height."""
    obs, _ = env.reset(seed=0)
    sunk = obs.copy()
    sunk[BALL2_POS.start + 2] = env.unwrapped.task.drop_heights[1] + depth
    return obs, sunk


def test_baoding_margin_counts_a_low_ball_as_dropped_and_zero_is_eq8():
    env = gym.make("PTL-Baoding-Big-v0")
    task = env.unwrapped.task
    obs, sunk = _sunk_ball_state(env, depth=0.03)
    action = np.zeros(env.action_space.shape)
    plain_reward, plain_drop = task.reward_fn(obs, action, sunk)
    assert not plain_drop
    assert task.reward_fn(obs, action, sunk, drop_margin=0.0) == (plain_reward, plain_drop)
    reward, dropped = task.reward_fn(obs, action, sunk, drop_margin=0.05)
    assert dropped and reward == pytest.approx(plain_reward - task.drop_penalty)
    # below the margin only: a ball 3 cm up is no drop at a 2 cm margin
    assert not task.reward_fn(obs, action, sunk, drop_margin=0.02)[1]
    # the env's own step reward is eq. 8 (no margin), through the env's reward_fn too
    next_obs, env_reward, *_ = env.step(action)
    assert env.unwrapped.reward_fn(obs, action, next_obs)[0] == pytest.approx(env_reward)


def test_cube_margin_counts_a_low_cube_as_dropped():
    env = gym.make("PTL-Cube-Big-v0")
    task = env.unwrapped.task
    obs, _ = env.reset(seed=0)
    low = obs.copy()
    low[26] = task.drop_height + 0.01
    action = np.zeros(env.action_space.shape)
    plain_reward, plain_drop = task.reward_fn(obs, action, low)
    reward, dropped = task.reward_fn(obs, action, low, drop_margin=0.02)
    assert not plain_drop and dropped
    assert reward == pytest.approx(plain_reward - task.drop_penalty)


def _baoding_agent(**kwargs) -> PTLAgent:
    return PTLAgent("MPCPolicy", gym.make("PTL-Baoding-Big-v0"), seed=0, **tiny(**kwargs))


def test_policy_plans_with_the_margin_and_only_in_evaluation_when_asked(tmp_path):
    agent = _baoding_agent(termination_penalty=500.0)
    policy = agent.policy
    obs = torch.as_tensor(gym.make("PTL-Baoding-Big-v0").reset(seed=0)[0], dtype=torch.float32)
    actions = torch.zeros(1, 4, policy.horizon, policy.action_dim)
    plain = policy.predicted_returns(obs[None], actions)
    # a margin of a metre: every predicted state counts as a drop from the first step
    everything_drops = policy.predicted_returns(obs[None], actions, drop_margin=1.0)
    assert torch.all(everything_drops <= -500.0 * policy.horizon)
    assert torch.all(plain - everything_drops > 500.0)  # at least one more drop penalty

    agent.set_planning(experimental={"evaluation_drop_margin": 0.04})
    assert policy.drop_margin == 0.0 and policy.evaluation_scoring()["drop_margin"] == 0.04
    agent.save(tmp_path / "agent.zip")
    loaded = PTLAgent.load(tmp_path / "agent.zip")
    assert loaded.policy.drop_margin == 0.0
    assert loaded.policy.evaluation_scoring()["drop_margin"] == 0.04
    # in both modes: the evaluation's own margin gives way to the training one
    loaded.set_planning(experimental={"drop_margin": 0.02, "evaluation_drop_margin": None})
    assert loaded.policy.drop_margin == 0.02
    assert loaded.policy.evaluation_scoring()["drop_margin"] == 0.02


def test_margin_needs_a_reward_fn_that_takes_it_and_a_number_at_least_zero():
    env = gym.wrappers.TimeLimit(_DropsAfter(life=3), 30)
    with pytest.raises(ValueError, match="drop_margin keyword"):
        PTLAgent("MPCPolicy", env, seed=0, **tiny(experimental={"drop_margin": 0.02}))
    agent = PTLAgent("MPCPolicy", env, seed=0, **TINY)
    with pytest.raises(ValueError, match="drop_margin keyword"):
        agent.set_planning(experimental={"evaluation_drop_margin": 0.02})
    assert agent.experimental.evaluation_drop_margin is None  # unchanged
    agent.set_planning(experimental={"drop_margin": 0.0})  # zero plans as before, any reward_fn
    for bad in (-0.01, float("nan")):
        with pytest.raises(ValueError, match="drop_margin must be a finite number >= 0"):
            _baoding_agent(experimental={"drop_margin": bad})


def test_margin_from_the_cli_and_the_config():
    key = "experimental.evaluation_drop_margin"
    assert planning_overrides([f"{key}=0.03"]) == {"experimental": {"evaluation_drop_margin": 0.03}}
    for bad in ("-0.01", "abc"):
        with pytest.raises(ConfigError, match="drop_margin must be a finite number >= 0"):
            planning_overrides([f"{key}={bad}"])
    with pytest.raises(ConfigError, match="drop_margin is now experimental.evaluation_drop_margin"):
        planning_overrides(["drop_margin=0.03"])  # the flat key of before the groups
    config = resolve("tiny", overrides=["experimental.drop_margin=0.03"])
    assert config["experimental"]["drop_margin"] == 0.03
    with pytest.raises(ConfigError, match="drop_margin must be a finite number >= 0"):
        resolve("tiny", overrides=["experimental.drop_margin=-1"])
    config = resolve("tiny", overrides=[f"{key}=0.03"])
    assert config["experimental"]["evaluation_drop_margin"] == 0.03
    with pytest.raises(ConfigError, match="drop_margin is now experimental.drop_margin"):
        resolve("tiny", overrides=["drop_margin=0.03"])
