"""The task math: eq. 8-11 by hand, batched numpy/torch against env.step, drops, rotation."""

import math
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import random_actions, rollout

from ptl_gym.tasks import BaodingTask, CubeTask


def _baoding_obs(ball1, ball2, t1, t2, wrist=0.0) -> np.ndarray:
    obs = np.zeros(40)
    obs[1] = wrist
    obs[24:27], obs[30:33] = ball1, ball2
    obs[36:38], obs[38:40] = t1, t2
    return obs


def test_baoding_reward_of_hand_built_states_is_eq8():
    task = BaodingTask(drop_heights=(0.05, 0.06))
    obs = _baoding_obs((0.01, 0.02, 0.15), (0.0, -0.01, 0.15), (0.04, 0.06), (0.0, 0.0))
    d1, d2 = 0.05, 0.01  # 3-4-5 triangle and a pure y offset
    reward, done = task.reward_fn(None, None, obs)
    assert reward == pytest.approx(-5 * d1 - 5 * d2)
    assert not done
    assert task.score_fn(obs) == pytest.approx(-(d1 + d2))
    # z does not count: the distance is in xy only
    high = _baoding_obs((0.01, 0.02, 0.3), (0.0, -0.01, 0.15), (0.04, 0.06), (0.0, 0.0))
    assert task.reward_fn(None, None, high)[0] == pytest.approx(reward)
    dropped = _baoding_obs((0.01, 0.02, 0.15), (0.0, -0.01, 0.055), (0.04, 0.06), (0.0, 0.0))
    r_drop, done = task.reward_fn(None, None, dropped)
    assert r_drop == pytest.approx(-5 * d1 - 5 * d2 - 500) and done
    wrist = _baoding_obs(
        (0.01, 0.02, 0.15), (0.0, -0.01, 0.15), (0.04, 0.06), (0.0, 0.0), wrist=0.16
    )
    r_wrist, done = task.reward_fn(None, None, wrist)
    assert r_wrist == pytest.approx(-5 * d1 - 5 * d2 - 500) and not done
    at_threshold = wrist.copy()
    at_threshold[1] = 0.15
    assert task.reward_fn(None, None, at_threshold)[0] == pytest.approx(reward)


def test_cube_reward_of_hand_built_states_is_eq10():
    task = CubeTask(drop_height=0.12)
    obs = np.zeros(39)
    obs[24:27] = (0.0, -0.01, 0.2)
    obs[27:30] = (0.3, 0.0, 0.4)
    obs[36:39] = (0.0, 0.0, 1.5)
    err = math.hypot(0.3, 1.1)
    reward, done = task.reward_fn(None, None, obs)
    assert reward == pytest.approx(-7 * err) and not done
    assert task.score_fn(obs) == pytest.approx(-err)
    obs[26] = 0.1
    reward, done = task.reward_fn(None, None, obs)
    assert reward == pytest.approx(-7 * err - 100) and done


def test_baoding_targets_follow_the_ellipse():
    task = BaodingTask(drop_heights=(0, 0), period=60)
    xz = task.target_palm_xz(0)
    np.testing.assert_allclose(
        xz[0], (0.005 + 0.02 * math.cos(3 * math.pi / 4), 0.055 + 0.036 * math.sin(3 * math.pi / 4))
    )
    np.testing.assert_allclose(
        xz[1], (0.005 + 0.02 * math.cos(-math.pi / 4), 0.055 + 0.036 * math.sin(-math.pi / 4))
    )
    np.testing.assert_allclose(task.target_palm_xz(60), xz, atol=1e-12)
    ccw = task.target_angles(15) - task.target_angles(0)
    cw = BaodingTask(drop_heights=(0, 0), direction="cw").target_angles(15)
    np.testing.assert_allclose(ccw, math.pi / 2)
    np.testing.assert_allclose(cw - task.target_angles(0), -math.pi / 2)


@pytest.mark.parametrize("env_id", ["PTL-Baoding-BigSmall-v0", "PTL-Cube-Small-v0"])
def test_batched_reward_fn_matches_env_step_on_numpy_and_torch(env_id):
    env = gym.make(env_id)
    obs, actions, rewards, terms, infos = rollout(env, random_actions(40, seed=5, scale=0.4))
    assert len(rewards) >= 5
    reward_fn = env.unwrapped.reward_fn
    batch_r, batch_done = reward_fn(obs[:-1], actions, obs[1:])
    np.testing.assert_allclose(batch_r, rewards, rtol=1e-12)
    np.testing.assert_array_equal(batch_done, terms)
    t_obs = torch.as_tensor(obs)
    t_r, t_done = reward_fn(t_obs[:-1], torch.as_tensor(actions), t_obs[1:])
    assert isinstance(t_r, torch.Tensor) and t_done.dtype == torch.bool
    np.testing.assert_allclose(t_r.numpy(), rewards, rtol=1e-12)
    np.testing.assert_array_equal(t_done.numpy(), terms)
    # any leading batch shape, float32 as a planner would use
    grid = t_obs[1:].float().reshape(1, -1, obs.shape[1]).expand(3, -1, -1)
    g_r, _ = reward_fn(None, None, grid)
    assert g_r.shape == (3, len(rewards))
    np.testing.assert_allclose(g_r[2].numpy(), rewards, rtol=1e-4, atol=1e-4)
    scores = env.unwrapped.score_fn(obs[1:])
    np.testing.assert_allclose(scores, [i["score"] for i in infos])
    np.testing.assert_array_equal(
        scores >= env.unwrapped.score_threshold, [i["is_success"] for i in infos]
    )


@pytest.mark.parametrize("env_id", ["PTL-Baoding-Small-v0", "PTL-Cube-Big-v0"])
def test_a_drop_terminates(env_id):
    env = gym.make(env_id)
    _, _, rewards, terms, infos = rollout(env, random_actions(100, seed=0))
    assert terms[-1] and not terms[:-1].any()
    assert infos[-1]["is_drop"]
    assert len(rewards) < 100
    # Baoding: eq. 8's -500; the cube charges -100 for this and every cut-off step
    expected = -500 if "Baoding" in env_id else -100 * (100 - len(rewards) + 1)
    assert infos[-1]["reward_drop"] == expected


def test_task_objects_pickle_and_reach_through_vecenv():
    from stable_baselines3.common.env_util import make_vec_env

    vec = make_vec_env("PTL-Baoding-Small-v0", n_envs=2)
    tasks = vec.get_attr("task")
    assert all(isinstance(t, BaodingTask) for t in tasks)
    task = pickle.loads(pickle.dumps(tasks[0]))
    assert task == tasks[0]


def test_rotation_info_tracks_the_ball_line():
    env = gym.make("PTL-Baoding-Big-v0").unwrapped
    obs, _ = env.reset(seed=0)
    task = env.task
    # Turn the two balls by hand about their midpoint and read the rotation back.
    mid = (obs[24:26] + obs[30:32]) / 2
    turned = obs.copy()
    angle = 0.3
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    turned[24:26] = mid + rot @ (obs[24:26] - mid)
    turned[30:32] = mid + rot @ (obs[30:32] - mid)
    assert task.rotation_increment(obs, turned) == pytest.approx(angle)
    cw = BaodingTask(drop_heights=(0, 0), direction="cw")
    assert cw.rotation_increment(obs, turned) == pytest.approx(-angle)
    # Held still, the balls do not rotate while the targets do.
    for _ in range(30):
        _, _, _, _, info = env.step(np.zeros(24))
    assert abs(info["rotation"]) < 0.05
    assert info["target_rotation"] == pytest.approx(math.pi)
