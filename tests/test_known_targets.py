"""Known targets: BaodingTask predicts the simulator's future targets exactly.

The planner scores a predicted rollout against ``targets_xy(target_phase(obs_0) +
phase_step(k), wrist_k)``; here that is checked against the real env's observations
while the wrist swings over its range.
"""

import dataclasses
import math
import pickle

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

import ptl_gym  # noqa: F401
from ptl_gym.envs.baoding import TARGET_PALM_HEIGHT, palm_kinematics
from ptl_gym.tasks import BaodingTask

STEPS = 30
MAX_AHEAD = 7
CASES = [
    ("PTL-Baoding-Big-v0", "ccw"),
    ("PTL-Baoding-Small-v0", "ccw"),
    ("PTL-Baoding-Big-v0", "cw"),
]


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _wrist_swinging_actions(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.5, 0.5, size=(STEPS, 24))
    # Full-scale wrist commands held for 4 steps, so both wrist joints sweep their range
    # (the rate limit moves a target at most 0.3 rad per step).
    blocks = rng.choice([-1.0, 1.0], size=(math.ceil(STEPS / 4), 2))
    actions[:, :2] = np.repeat(blocks, 4, axis=0)[:STEPS]
    return actions.astype(np.float32)


def _observations(env_id: str, direction: str, seed: int = 0) -> tuple[gym.Env, np.ndarray]:
    env = gym.make(env_id, reset_noise_scale=0.05, direction=direction)
    obs, _ = env.reset(seed=seed)
    observations = [obs]
    # No stop on a drop: the targets follow the palm whatever the balls do.
    for action in _wrist_swinging_actions(seed):
        observations.append(env.step(action)[0])
    return env, np.array(observations)


def _pairs() -> tuple[np.ndarray, np.ndarray]:
    """Every (t, k) with k in 1..MAX_AHEAD and t + k within the rollout."""
    t, k = np.meshgrid(np.arange(STEPS + 1), np.arange(1, MAX_AHEAD + 1), indexing="ij")
    keep = t + k <= STEPS
    return t[keep], k[keep]


@pytest.fixture(scope="module", params=CASES, ids=[f"{e}-{d}" for e, d in CASES])
def rollout(request):
    env_id, direction = request.param
    env, obs = _observations(env_id, direction)
    yield env.unwrapped, obs
    env.close()


def test_the_rollout_moves_the_wrist(rollout):
    _, obs = rollout
    # without a swinging wrist the exactness checks below would prove little
    assert np.ptp(obs[:, 0]) > 0.3 and np.ptp(obs[:, 1]) > 0.3


def test_palm_pose_is_mujocos(rollout):
    env, obs = rollout
    rot, pos = env.task.palm_kinematics.palm_pose(obs[-1, 0:2])
    palm = env.model.body("palm").id
    np.testing.assert_allclose(rot, env.data.xmat[palm].reshape(3, 3), rtol=0, atol=1e-12)
    np.testing.assert_allclose(pos, env.data.xpos[palm], rtol=0, atol=1e-12)


def test_target_phase_is_the_commanded_angle(rollout):
    env, obs = rollout
    phase = env.task.target_phase(obs)
    assert phase.shape == (STEPS + 1,) and phase.dtype == np.float64
    commanded = np.array([env.task.target_angles(t)[0] for t in range(STEPS + 1)])
    np.testing.assert_allclose(_wrap(phase - commanded), 0.0, rtol=0, atol=1e-9)


def test_future_targets_are_exact_in_float64(rollout):
    env, obs = rollout
    task = env.task
    t, k = _pairs()
    phase = task.target_phase(obs[t]) + task.phase_step(k)
    predicted = task.targets_xy(phase, obs[t + k, 0:2])
    assert predicted.shape == (len(t), 4) and predicted.dtype == np.float64
    np.testing.assert_allclose(predicted, obs[t + k, 36:40], rtol=0, atol=1e-9)
    later = task.target_phase(obs[t + k])
    np.testing.assert_allclose(_wrap(phase - later), 0.0, rtol=0, atol=1e-9)
    # the same exactness needs the later wrist: the present one is visibly wrong
    stale = task.targets_xy(phase, obs[t, 0:2])
    assert np.abs(stale - obs[t + k, 36:40]).max() > 1e-3


def test_future_targets_in_torch_float32(rollout):
    env, obs = rollout
    task = env.task
    t, k = _pairs()
    obs32 = torch.as_tensor(obs, dtype=torch.float32)
    phase = task.target_phase(obs32[t]) + task.phase_step(torch.as_tensor(k))
    assert phase.dtype == torch.float32
    predicted = task.targets_xy(phase, obs32[t + k, 0:2])
    assert predicted.dtype == torch.float32 and predicted.shape == (len(t), 4)
    np.testing.assert_allclose(predicted.numpy(), obs[t + k, 36:40], rtol=0, atol=1e-5)
    later = task.target_phase(obs32[t + k]).double().numpy()
    np.testing.assert_allclose(_wrap(phase.double().numpy() - later), 0.0, rtol=0, atol=1e-5)


def test_targets_xy_broadcasts_phase_against_wrist(rollout):
    env, obs = rollout
    task = env.task
    phase0 = task.target_phase(obs[0])
    phases = phase0 + task.phase_step(np.arange(MAX_AHEAD + 1))[:, None]  # (8, 1)
    grid = task.targets_xy(phases, obs[:, 0:2])  # (8, 31, 4)
    assert grid.shape == (MAX_AHEAD + 1, STEPS + 1, 4)
    for i in range(MAX_AHEAD + 1):
        for j in (0, STEPS // 2, STEPS):
            one = task.targets_xy(phases[i, 0], obs[j, 0:2])
            np.testing.assert_allclose(grid[i, j], one, rtol=0, atol=1e-15)
    # a torch phase with a numpy wrist gives torch
    mixed = task.targets_xy(torch.as_tensor(phases[:, 0]), obs[0, 0:2])
    assert isinstance(mixed, torch.Tensor)
    np.testing.assert_allclose(mixed.numpy(), grid[:, 0], rtol=0, atol=1e-15)


def test_simulate_targets_match_known_targets(rollout):
    env, obs = rollout
    task = env.task
    actions = np.random.default_rng(1).uniform(-1, 1, size=(3, MAX_AHEAD, 24))
    future = env.simulate(actions, n_threads=1)  # (3, 7, 40), from the rollout's last state
    phase = task.target_phase(obs[-1]) + task.phase_step(np.arange(1, MAX_AHEAD + 1))
    predicted = task.targets_xy(phase, future[..., 0:2])
    np.testing.assert_allclose(predicted, future[..., 36:40], rtol=0, atol=1e-9)


def test_env_task_pickles_with_its_kinematics(rollout):
    env, obs = rollout
    task = env.task
    assert task.known_targets_available
    copy = pickle.loads(pickle.dumps(task))
    assert copy == task and copy.palm_kinematics == task.palm_kinematics
    assert hash(copy) == hash(task)
    np.testing.assert_array_equal(copy.target_phase(obs), task.target_phase(obs))


def test_phase_step_follows_direction_and_period():
    ccw = BaodingTask(drop_heights=(0, 0), period=60)
    cw = BaodingTask(drop_heights=(0, 0), direction="cw", period=40)
    for k in (1, 7, 60):
        expected = ccw.target_angles(k)[0] - ccw.target_angles(0)[0]
        assert ccw.phase_step(k) == pytest.approx(expected, abs=1e-12)
        expected = cw.target_angles(k)[0] - cw.target_angles(0)[0]
        assert cw.phase_step(k) == pytest.approx(expected, abs=1e-12)
    assert cw.phase_step(10) == pytest.approx(-math.pi / 2)


def test_task_without_kinematics_says_it_needs_the_env_task():
    task = BaodingTask(drop_heights=(0, 0))
    assert not task.known_targets_available
    with pytest.raises(RuntimeError, match="env-built task"):
        task.target_phase(np.zeros(40))
    with pytest.raises(RuntimeError, match="env-built task"):
        task.targets_xy(np.zeros(()), np.zeros(2))
    with pytest.raises(TypeError, match="PalmKinematics"):
        BaodingTask(drop_heights=(0, 0), palm_kinematics=((0.0, 0.0, 0.0),))


def test_env_kinematics_are_the_wrist_chain(rollout):
    env, _ = rollout
    kin = env.task.palm_kinematics
    # world -> hand_mount (fixed) -> wrist (WRJ1) -> palm (WRJ0), driven by obs[0], obs[1]
    assert [len(b.hinges) for b in kin.chain] == [0, 1, 1]
    assert [h.obs_index for b in kin.chain for h in b.hinges] == [0, 1]
    names = [env.model.joint(i).name for i in env.model.actuator_trnid[:2, 0]]
    assert names == ["WRJ1", "WRJ0"]
    assert kin.target_palm_y == TARGET_PALM_HEIGHT
    bad_hinge = dataclasses.replace(kin.chain[1].hinges[0], obs_index=5)
    bad_body = dataclasses.replace(kin.chain[1], hinges=(bad_hinge,))
    with pytest.raises(ValueError, match="obs\\[5\\]"):
        dataclasses.replace(kin, chain=(kin.chain[0], bad_body, kin.chain[2]))


_CHAIN_XML = """
<mujoco>
  <worldbody>
    <body name="mount" pos="0.1 -0.2 0.3" quat="0.9 0.1 -0.3 0.2">
      <body name="a" pos="0.02 0.05 0.4" quat="0.8 0 0.6 0">
        <joint name="j0" type="hinge" axis="1 2 0.5" pos="0.01 -0.03 0.02" ref="0.3"/>
        <geom size="0.01"/>
        <body name="b" pos="-0.01 0.02 0.05">
          <joint name="j1" type="hinge" axis="0 0 1" pos="0.04 0 -0.01" ref="-0.2"/>
          <geom size="0.01"/>
          <site name="target1" pos="0.01 -0.07 0.02"/>
          <site name="target2" pos="-0.02 -0.07 0.05"/>
          SLIDE
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_extracted_kinematics_match_mujoco_on_a_general_chain():
    """Anchors off the origin, non-zero refs, tilted axes and frames: all as MuJoCo does."""
    model = mujoco.MjModel.from_xml_string(_CHAIN_XML.replace("SLIDE", ""))
    data = mujoco.MjData(model)
    # obs order swapped against qpos order: j1 is obs[0], j0 is obs[1]
    kin = palm_kinematics(model, hand_qpos=[1, 0])
    task = BaodingTask(drop_heights=(0, 0), palm_kinematics=kin)
    rng = np.random.default_rng(0)
    wrist = rng.uniform(-1.0, 1.0, size=(20, 2))
    rot, pos = kin.palm_pose(wrist)
    body = model.body("b").id
    sites = [model.site("target1").id, model.site("target2").id]
    for i, (w1, w0) in enumerate(wrist):
        data.qpos[:] = (w0, w1)
        phase = rng.uniform(-np.pi, np.pi)
        angles = np.array([phase, phase + np.pi])  # target 2 half a turn on
        (cx, cz), (rx, rz) = task.ellipse_center, task.ellipse_radii
        xz = np.stack([cx + rx * np.cos(angles), cz + rz * np.sin(angles)], axis=-1)
        for site, (x, z) in zip(sites, xz, strict=True):
            model.site_pos[site] = (x, kin.target_palm_y, z)
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(rot[i], data.xmat[body].reshape(3, 3), rtol=0, atol=1e-12)
        np.testing.assert_allclose(pos[i], data.xpos[body], rtol=0, atol=1e-12)
        obs = np.zeros(40)
        obs[0:2] = wrist[i]
        obs[36:38], obs[38:40] = data.site_xpos[sites[0], :2], data.site_xpos[sites[1], :2]
        assert _wrap(task.target_phase(obs) - phase) == pytest.approx(0.0, abs=1e-9)
        np.testing.assert_allclose(task.targets_xy(phase, wrist[i]), obs[36:40], atol=1e-12)


def test_extraction_rejects_a_chain_it_cannot_describe():
    slide = '<joint name="s" type="slide" axis="1 0 0"/>'
    nested = _CHAIN_XML.replace("SLIDE", "").replace(
        '<body name="b" pos="-0.01 0.02 0.05">', f'<body name="b" pos="-0.01 0.02 0.05">{slide}'
    )
    model = mujoco.MjModel.from_xml_string(nested)
    with pytest.raises(ValueError, match="not a hinge"):
        palm_kinematics(model, hand_qpos=[0, 1, 2])
    model = mujoco.MjModel.from_xml_string(_CHAIN_XML.replace("SLIDE", ""))
    with pytest.raises(ValueError, match="not a hinge on an observed"):
        palm_kinematics(model, hand_qpos=[0])


def test_known_target_states_write_the_real_future_targets_into_a_planned_trajectory():
    env = gym.make("PTL-Baoding-Big-v0", reset_noise_scale=0.05)
    obs, _ = env.reset(seed=4)
    observed = [obs]
    for action in _wrist_swinging_actions(4)[:MAX_AHEAD]:
        observed.append(env.step(action.astype(np.float32))[0])
    real = torch.as_tensor(np.stack(observed), dtype=torch.float32)  # (H + 1, 40)
    # as a planner holds it: (H + 1, E, B, N, 40), the model's targets wrong
    trajectory = real[:, None, None, None].expand(-1, 3, 1, 5, -1).clone()
    trajectory[1:, ..., 36:40] += torch.randn(trajectory[1:, ..., 36:40].shape) * 0.01
    task = env.unwrapped.task
    out = task.known_target_states(trajectory)
    assert out is trajectory  # in place
    expected = real[:, None, None, None, 36:40].expand(-1, 3, 1, 5, -1)
    torch.testing.assert_close(out[..., 36:40], expected, atol=1e-5, rtol=0)
    unchanged = real[:, None, None, None, :36].expand(-1, 3, 1, 5, -1)
    torch.testing.assert_close(out[..., :36], unchanged)


def _swapped_state(env, perm_steps: int) -> None:
    data, model = env.data, env.model
    j1, j2 = model.joint("ball1_free"), model.joint("ball2_free")
    for adr, width, vec in ((j1.qposadr[0], 7, data.qpos), (j1.dofadr[0], 6, data.qvel)):
        other = j2.qposadr[0] if vec is data.qpos else j2.dofadr[0]
        a, b = vec[adr : adr + width].copy(), vec[other : other + width].copy()
        vec[adr : adr + width], vec[other : other + width] = b, a
    env._step_count += perm_steps  # target 2 is half a turn ahead of target 1
    env._place_targets()
    mujoco.mj_forward(model, data)


def test_ball_swap_maps_a_real_transition_to_another_real_transition():
    env = gym.make("PTL-Baoding-Big-v0", reset_noise_scale=0.05).unwrapped
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        env.step(rng.uniform(-0.5, 0.5, 24).astype(np.float32))
    (perm,) = env.task.observation_symmetries()
    saved = (env.data.qpos.copy(), env.data.qvel.copy(), env.data.act.copy(),
             env.data.ctrl.copy(), env._step_count)  # fmt: skip
    obs = env._get_obs()
    action = rng.uniform(-0.5, 0.5, 24).astype(np.float32)
    next_obs = env.step(action)[0]
    env.data.qpos[:], env.data.qvel[:], env.data.act[:], env.data.ctrl[:] = saved[:4]
    env._step_count = saved[4]
    _swapped_state(env, env.task.period // 2)
    np.testing.assert_allclose(env._get_obs(), obs[perm], atol=1e-12)
    np.testing.assert_allclose(env.step(action)[0], next_obs[perm], atol=1e-9)
    assert sorted(perm) == list(range(40)) and (perm != np.arange(40)).sum() == 16


@pytest.mark.parametrize("env_id", ["PTL-Baoding-BigSmall-v0", "PTL-Cube-Big-v0"])
def test_no_swap_symmetry_for_unequal_balls_or_the_cube(env_id):
    task = gym.make(env_id).unwrapped.task
    assert list(getattr(task, "observation_symmetries", list)()) == []
