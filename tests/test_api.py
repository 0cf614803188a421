"""Gymnasium/SB3 conformance, spaces, registration metadata and input checks."""

import gymnasium as gym
import numpy as np
import pytest
from conftest import ALL_IDS
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from ptl_gym.envs.baoding import BALL_RADIUS_RANGE, BaodingEnv
from ptl_gym.envs.cube import CUBE_SIZE_RANGE, CubeEnv


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_gymnasium_and_sb3_check_env(env_id):
    env = gym.make(env_id)
    with pytest.warns(UserWarning, match="infinity"):  # unbounded obs is the documented space
        gym_check_env(env.unwrapped)
    sb3_check_env(env, warn=True)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_spaces_and_registration(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(seed=0)
    baoding = "Baoding" in env_id
    assert obs.shape == ((40,) if baoding else (39,))
    assert obs.dtype == np.float64
    assert env.observation_space.shape == obs.shape
    assert env.action_space.shape == (24,)
    assert env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    assert env.spec.max_episode_steps == 100
    assert env.spec.reward_threshold == (-20.0 if baoding else -250.0)
    unwrapped = env.unwrapped
    assert unwrapped.score_threshold == (-0.02 if baoding else -0.5)
    assert unwrapped.hand_obs_indices == tuple(range(24))
    assert unwrapped.task.hand_obs_indices == tuple(range(24))
    _, _, _, _, info = env.step(np.zeros(24, dtype=np.float32))
    for key in ("score", "is_drop", "is_success"):
        assert key in info
    if baoding:
        assert {"rotation", "target_rotation", "reward_distance_1", "reward_wrist"} <= set(info)


def test_make_without_prior_import():
    import subprocess
    import sys

    code = (
        "import gymnasium as gym; env = gym.make('ptl_gym:PTL-Baoding-Small-v0'); "
        "o, _ = env.reset(seed=0); print(o.shape)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().endswith("(40,)")


def test_truncates_after_100_steps():
    env = gym.make("PTL-Baoding-Big-v0")
    env.reset(seed=0)
    for t in range(100):
        _, _, terminated, truncated, _ = env.step(np.zeros(24, dtype=np.float32))
        assert not terminated
        assert truncated == (t == 99)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros(23), "shape"),
        (np.zeros((1, 24)), "shape"),
        (np.full(24, np.nan), "finite"),
        (np.r_[np.zeros(23), np.inf], "finite"),
    ],
)
@pytest.mark.parametrize("env_id", ["PTL-Baoding-Big-v0", "PTL-Cube-Big-v0"])
def test_bad_actions_raise(env_id, bad, match):
    env = gym.make(env_id)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(bad)


def test_out_of_range_actions_are_clipped():
    a, b = gym.make("PTL-Baoding-Big-v0"), gym.make("PTL-Baoding-Big-v0")
    a.reset(seed=0)
    b.reset(seed=0)
    action = np.linspace(-3, 3, 24)
    obs_a = a.step(action)[0]
    obs_b = b.step(np.clip(action, -1, 1))[0]
    np.testing.assert_array_equal(obs_a, obs_b)


def test_step_before_reset_raises():
    env = BaodingEnv()
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(24))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"ball_radii": (0.028,)}, "two radii"),
        ({"ball_radii": (BALL_RADIUS_RANGE[0] - 0.001, 0.028)}, r"\[0.021, 0.036\]"),
        ({"ball_radii": (0.028, BALL_RADIUS_RANGE[1] + 0.001)}, r"\[0.021, 0.036\]"),
        ({"ball_radii": (np.nan, 0.028)}, "outside the allowed range"),
        ({"ball_masses": (0.043, -1.0)}, "ball_masses"),
        ({"direction": "up"}, "direction"),
        ({"period": 0}, "period"),
        ({"reset_noise_scale": -0.1}, "reset_noise_scale"),
        ({"render_mode": "ascii"}, "render_mode"),
    ],
)
def test_bad_baoding_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BaodingEnv(**kwargs)


@pytest.mark.parametrize(
    "size", [CUBE_SIZE_RANGE[0] - 0.001, CUBE_SIZE_RANGE[1] + 0.001, float("inf")]
)
def test_bad_cube_size_raises(size):
    with pytest.raises(ValueError, match=r"\[0.045, 0.08\]"):
        CubeEnv(cube_size=size)


def test_human_render_without_display_says_why(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="needs a display"):
        BaodingEnv(render_mode="human")


@pytest.mark.parametrize("env_id", ["PTL-Baoding-Small-v0", "PTL-Cube-Small-v0"])
def test_rgb_array_render_shows_the_scene(env_id):
    env = gym.make(env_id, render_mode="rgb_array", width=96, height=80)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (80, 96, 3) and frame.dtype == np.uint8
    assert frame.std() > 10  # not a blank image
    env.close()
