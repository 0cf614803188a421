"""Scene construction: sizes change the model, rest poses hold, envs are independent."""

import copy

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from conftest import random_actions, rollout

from ptl_gym import hand
from ptl_gym.envs.baoding import BALL_RADIUS_RANGE, BaodingEnv
from ptl_gym.envs.cube import CUBE_SIZE_RANGE, CubeEnv

REST_STEPS = 100  # 10 s of simulated time at 10 Hz


def _hold_still(env) -> tuple[np.ndarray, np.ndarray, bool]:
    """Object positions at rest and after 10 s of zero action, and whether it dropped."""
    obs, _ = env.reset(seed=0)
    start = env.unwrapped.data.qpos[24:].copy()
    dropped = False
    for _ in range(REST_STEPS):
        obs, _, terminated, _, _ = env.step(np.zeros(24, dtype=np.float32))
        dropped |= terminated
    return start, env.unwrapped.data.qpos[24:].copy(), dropped


def _object_positions(env, qpos: np.ndarray) -> np.ndarray:
    if isinstance(env.unwrapped, BaodingEnv):
        return np.concatenate([qpos[0:3], qpos[7:10]])
    return qpos[0:3]


def _assert_rests(env) -> None:
    start, end, dropped = _hold_still(env)
    assert not dropped
    moved = np.abs(_object_positions(env, end) - _object_positions(env, start)).max()
    assert moved < 0.005, f"objects moved {moved:.4f} m in 10 s at rest"
    hand_drift = np.abs(env.unwrapped.data.qpos[:24] - env.unwrapped.rest_qpos[:24]).max()
    assert hand_drift < 0.05


def test_rest_pose_holds_for_every_variant(env_id):
    _assert_rests(gym.make(env_id))


@pytest.mark.parametrize(
    "radii",
    [
        (BALL_RADIUS_RANGE[0],) * 2,
        (BALL_RADIUS_RANGE[1],) * 2,
        (BALL_RADIUS_RANGE[0], BALL_RADIUS_RANGE[1]),
        (BALL_RADIUS_RANGE[1], BALL_RADIUS_RANGE[0]),
    ],
)
def test_rest_pose_holds_at_ball_size_limits(radii):
    _assert_rests(BaodingEnv(ball_radii=radii))


@pytest.mark.parametrize("size", CUBE_SIZE_RANGE)
def test_rest_pose_holds_at_cube_size_limits(size):
    _assert_rests(CubeEnv(cube_size=size))


def test_ball_below_range_would_not_rest():
    # The lower limit is where the little-finger-side ball starts to fall through.
    from ptl_gym.envs.baoding import baoding_scene, default_ball_mass

    r = BALL_RADIUS_RANGE[0] - 0.002
    with pytest.raises(ValueError, match="does not rest in the hand"):
        baoding_scene((r, r), (default_ball_mass(r),) * 2, hand.DEFAULT_PHYSICS)


def test_sizes_change_the_compiled_model():
    big, small = (
        gym.make("PTL-Baoding-Big-v0").unwrapped,
        gym.make("PTL-Baoding-Small-v0").unwrapped,
    )
    g_big, g_small = big.model.geom("ball1_geom").id, small.model.geom("ball1_geom").id
    assert big.model.geom_size[g_big, 0] == pytest.approx(0.028)
    assert small.model.geom_size[g_small, 0] == pytest.approx(0.022)
    b1 = big.model.body("ball1").id
    assert big.model.body_mass[b1] == pytest.approx(0.043)
    assert small.model.body_mass[small.model.body("ball1").id] == pytest.approx(
        0.043 * (0.022 / 0.028) ** 3
    )
    bs = gym.make("PTL-Baoding-BigSmall-v0").unwrapped
    assert bs.model.geom_size[bs.model.geom("ball1_geom").id, 0] == pytest.approx(0.028)
    assert bs.model.geom_size[bs.model.geom("ball2_geom").id, 0] == pytest.approx(0.022)
    cube_big, cube_small = (
        gym.make("PTL-Cube-Big-v0").unwrapped,
        gym.make("PTL-Cube-Small-v0").unwrapped,
    )
    cb, cs = cube_big.model.body("cube").id, cube_small.model.body("cube").id
    assert cube_big.model.body_mass[cb] == pytest.approx(0.05)
    assert cube_small.model.body_mass[cs] == pytest.approx(0.05 * (0.055 / 0.067) ** 3)
    assert (
        cube_small.model.geom_size[cube_small.model.body_geomadr[cs], 0]
        < cube_big.model.geom_size[cube_big.model.body_geomadr[cb], 0]
    )


def test_explicit_physics_options():
    env = BaodingEnv()
    m = env.model
    assert m.opt.timestep == 0.0025 and env.frame_skip == 40
    assert env.dt == pytest.approx(0.1)
    assert m.opt.noslip_iterations == 0
    assert m.actuator_gainprm[0, 0] == 5.0 and m.actuator_biasprm[0, 1] == -5.0
    assert m.actuator_gainprm[5, 0] == 1.0
    palm = m.geom("C_palm0").id
    np.testing.assert_allclose(m.geom_friction[palm], (1.0, 0.005, 0.001))


def test_envs_own_their_models_and_do_not_interact():
    actions = random_actions(30, seed=3, scale=0.3)
    alone_big = rollout(gym.make("PTL-Baoding-Big-v0"), actions)[0]
    alone_small = rollout(gym.make("PTL-Baoding-Small-v0"), actions)[0]
    big, small = gym.make("PTL-Baoding-Big-v0"), gym.make("PTL-Baoding-Small-v0")
    assert big.unwrapped.model is not small.unwrapped.model
    big.reset(seed=0)
    small.reset(seed=0)
    together_big, together_small = [], []
    for a in actions[: len(alone_big) - 1]:
        together_big.append(big.step(a)[0])
    for a in actions[: len(alone_small) - 1]:
        together_small.append(small.step(a)[0])
    np.testing.assert_array_equal(np.array(together_big), alone_big[1:])
    np.testing.assert_array_equal(np.array(together_small), alone_small[1:])
    # Two envs of the same size share the cached scene but not its model.
    other = gym.make("PTL-Baoding-Big-v0")
    assert other.unwrapped.model is not big.unwrapped.model


def test_reset_noise_is_seeded():
    env = gym.make("PTL-Baoding-Big-v0", reset_noise_scale=0.05)
    actions = random_actions(10, seed=1, scale=0.2)
    a = rollout(env, actions, seed=7)[0]
    b = rollout(env, actions, seed=7)[0]
    c = rollout(env, actions, seed=8)[0]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[0], c[0])
    noiseless = rollout(gym.make("PTL-Baoding-Big-v0"), actions, seed=7)[0]
    assert not np.allclose(a[0], noiseless[0])


def test_cube_goal_is_seeded_and_held():
    env = gym.make("PTL-Cube-Big-v0")
    goals = set()
    for seed in range(12):
        obs, _ = env.reset(seed=seed)
        goals.add(tuple(obs[36:39]))
        again, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(obs[36:39], again[36:39])
    assert goals == {(0, 0, -1.5), (0, 0, 1.5), (1.5, 0, 0), (-1.5, 0, 0)}
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        nxt = env.step(np.zeros(24))[0]
        np.testing.assert_array_equal(nxt[36:39], obs[36:39])


def test_missing_assets_give_one_clear_error(monkeypatch):
    monkeypatch.setattr(hand.importlib.util, "find_spec", lambda name: None)
    hand._adroit_files.cache_clear()
    try:
        with pytest.raises(hand.AdroitAssetsError, match="gymnasium-robotics.*version"):
            hand.hand_spec()
    finally:
        monkeypatch.undo()
        hand._adroit_files.cache_clear()


def test_changed_assets_give_one_clear_error(monkeypatch):
    include, assets = hand._adroit_files()
    broken = dict(include)
    broken["adroit_model.xml"] = include["adroit_model.xml"].replace(b'name="WRJ1"', b'name="X"')
    monkeypatch.setattr(hand, "_adroit_files", lambda: (broken, assets))
    with pytest.raises(hand.AdroitAssetsError, match="gymnasium-robotics"):
        hand.compile_scene(hand.hand_spec())


def test_compiled_scene_is_copied_not_shared():
    env = BaodingEnv()
    from ptl_gym.envs.baoding import baoding_scene

    cached = baoding_scene(env.ball_radii, env.ball_masses, env.physics).model
    before = copy.deepcopy(cached.site_pos)
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.zeros(24))
    np.testing.assert_array_equal(cached.site_pos, before)
    assert not np.array_equal(env.model.site_pos, before)
    assert isinstance(env.data, mujoco.MjData)
