"""Env snapshots, and training rollouts restarted from the states before real drops."""

import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch
from point_mass import PointMassEnv, point_mass_reward
from test_pddm_fidelity import tiny

import ptl_gym  # noqa: F401  (registers the env ids)
from ptl_agents import PTLAgent
from ptl_agents.config import ConfigError, agent_kwargs, resolve
from ptl_agents.restarts import PreDropStates, check_lookback
from ptl_gym.envs import HandSnapshot

BAODING = "PTL-Baoding-Big-v0"


@pytest.mark.parametrize("env_id", [BAODING, "PTL-Cube-Big-v0"])
def test_a_restored_snapshot_continues_the_episode_bit_for_bit(env_id):
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, size=(14, 24))
    original = gym.make(env_id, reset_noise_scale=0.02)
    original.reset(seed=3)
    for a in actions[:6]:
        original.step(a)
    # through pickle, as a process-based vector env would pass it
    snapshot = pickle.loads(pickle.dumps(original.unwrapped.snapshot()))
    expected = [original.step(a) for a in actions[6:]]

    restored = gym.make(env_id)  # another reset noise and seed: the snapshot overrides both
    restored.reset(seed=11)
    obs, _ = restored.reset(options={"snapshot": snapshot})
    assert snapshot.step == 6 and restored.unwrapped._step_count == 6
    np.testing.assert_array_equal(obs, restored.unwrapped._last_obs)
    for a, (e_obs, e_reward, e_term, _, e_info) in zip(actions[6:], expected, strict=True):
        r_obs, r_reward, r_term, _, r_info = restored.step(a)
        np.testing.assert_array_equal(r_obs, e_obs)
        assert (r_reward, r_term) == (e_reward, e_term)
        for key in ("rotation", "target_rotation", "goal", "score"):
            assert r_info.get(key) == e_info.get(key)


def test_a_snapshot_is_refused_by_another_env_and_before_reset():
    baoding, cube = gym.make(BAODING), gym.make("PTL-Cube-Big-v0")
    with pytest.raises(gym.error.ResetNeeded):
        baoding.unwrapped.snapshot()
    cube.reset(seed=0)
    with pytest.raises(ValueError, match="snapshot is of a CubeEnv.*same env and scene"):
        baoding.reset(options={"snapshot": cube.unwrapped.snapshot()})
    with pytest.raises(TypeError, match="must be a HandSnapshot"):
        baoding.reset(options={"snapshot": {"step": 3}})
    baoding.reset(seed=0)
    good = baoding.unwrapped.snapshot()
    broken = HandSnapshot(good.env_class, np.full_like(good.physics, np.nan), 3, good.task_state)
    with pytest.raises(ValueError, match="not finite"):
        baoding.reset(options={"snapshot": broken})


def test_the_pool_keeps_the_states_within_the_lookback_of_each_drop():
    pool = PreDropStates(n_envs=2, lookback=(2, 4), seed=0)
    done, no = np.array([True, False]), np.zeros(2, dtype=bool)
    for t in range(6):  # env 0 drops with its 6th step; env 1 runs on
        pool.record([("a", t), ("b", t)])
        added = pool.end_step(done if t == 5 else no, done if t == 5 else no)
    assert added == 1 and len(pool) == 1
    # the states 4, 3 and 2 steps before the drop: the 6th step started from t = 5
    assert sorted(pool._pool[0]) == [("a", 2), ("a", 3), ("a", 4)]
    drawn = pool.draw(50)
    assert set(drawn) == {("a", 2), ("a", 3), ("a", 4)}
    # an episode that ends by truncation, or drops sooner than the nearest lookback, adds none
    pool.record([("a", 0), ("b", 6)])
    assert pool.end_step(np.array([False, True]), no) == 0
    pool.record([("a", 1), ("b", 0)])
    assert pool.end_step(np.array([False, True]), np.array([False, True])) == 0
    assert len(pool) == 1
    again = PreDropStates(n_envs=1, lookback=(1, 1), seed=5)
    with pytest.raises(RuntimeError, match="not dropped"):
        again.draw(1)


@pytest.mark.parametrize("bad", [(0, 3), (4, 2), (1.5, 3), (True, 2), 3, "38"])
def test_bad_lookbacks_are_refused(bad):
    with pytest.raises(ValueError, match="pre_drop_lookback"):
        check_lookback(bad)


def _restarting_agent(seed: int = 0, **kwargs) -> PTLAgent:
    env = gym.make(BAODING)
    restarts = {"pre_drop_restarts": 2, "pre_drop_lookback": (1, 3), "pre_drop_restart_steps": 4}
    collection = {**restarts, **kwargs.pop("collection", {})}
    return PTLAgent("MPCPolicy", env, seed=seed, **tiny(collection=collection, **kwargs))


def test_restarts_start_where_the_rollouts_were_before_a_drop(monkeypatch):
    drawn = []
    original_draw = PreDropStates.draw

    def recording_draw(self, n):
        snapshots = original_draw(self, n)
        drawn.extend(snapshots)
        return snapshots

    monkeypatch.setattr(PreDropStates, "draw", recording_draw)
    agent = _restarting_agent()
    agent.learn(total_timesteps=160)
    assert agent.restart_rollouts_done == len(drawn) > 0
    buffer = agent.replay_buffer
    summaries = buffer.trajectory_summaries()
    firsts = {int(t): buffer.trajectory_steps(int(t))["obs"][0] for t in summaries["id"]}
    lengths = dict(zip(summaries["id"].tolist(), summaries["length"].tolist(), strict=True))
    probe = gym.make(BAODING)
    for snapshot in drawn:
        obs, _ = probe.reset(options={"snapshot": snapshot})
        stored = obs.astype(buffer.observations.dtype)
        matches = [t for t, first in firsts.items() if np.array_equal(first, stored)]
        assert matches, "no stored trajectory starts at a restart's state"
        assert all(lengths[t] <= 4 for t in matches)
    # every step taken is stored, the restarts' included
    assert int(summaries["length"].sum()) == agent.num_timesteps


@pytest.mark.parametrize("restart_noise", [None, 0.3])
def test_restarting_runs_are_reproducible_and_differ_from_plain_ones(restart_noise):
    def trained(**kwargs):
        collection = {"pre_drop_restart_noise": restart_noise, **kwargs}
        agent = _restarting_agent(seed=4, collection=collection)
        agent.learn(total_timesteps=120)
        params = torch.cat([p.detach().flatten() for p in agent.policy.dynamics.parameters()])
        return agent.restart_rollouts_done, params

    done, first = trained()
    again, second = trained()
    assert done == again > 0
    torch.testing.assert_close(first, second, rtol=0, atol=0)
    none, plain = trained(pre_drop_restarts=0)
    assert none == 0 and not torch.allclose(plain, first)


@pytest.mark.parametrize("restart_noise", [0.0, 0.5])
def test_the_restarts_act_with_their_own_noise(monkeypatch, restart_noise):
    agent = _restarting_agent(collection={"action_noise": 0.2,
                                          "pre_drop_restart_noise": restart_noise})  # fmt: skip
    original_plan = agent.policy.plan

    def zero_plan(obs, state, starts, deterministic=False):
        actions, state = original_plan(obs, state, starts, deterministic=deterministic)
        return torch.zeros_like(actions), state

    monkeypatch.setattr(agent.policy, "plan", zero_plan)
    taken = {"restart": [], "rollout": []}
    original_step = agent._step_env

    def recording_step(actions, callback, **kwargs):
        if kwargs.get("record_pre_drop"):  # an MPC step, not a random one
            kind = "rollout" if kwargs.get("episode_statistics", True) else "restart"
            taken[kind].append(np.array(actions))
        return original_step(actions, callback, **kwargs)

    monkeypatch.setattr(agent, "_step_env", recording_step)
    agent.learn(total_timesteps=250)
    restart, rollout = (np.concatenate(taken[k]) for k in ("restart", "rollout"))
    assert len(restart) > 10 and len(rollout) > 10
    # the plan is zero, so what was taken is the noise alone
    assert 0.15 < rollout.std() < 0.25
    if restart_noise == 0:
        assert np.all(restart == 0)
    else:  # N(0, 0.5) clipped to [-1, 1] has std 0.46
        assert 0.4 < restart.std() < 0.52 and np.abs(restart).max() <= 1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"pre_drop_restart_noise": -0.1}, "pre_drop_restart_noise"),
        ({"pre_drop_restart_noise": float("nan")}, "pre_drop_restart_noise"),
        ({"pre_drop_restart_noise": True}, "pre_drop_restart_noise"),
        ({"pre_drop_restarts": -1}, "pre_drop_restarts must be a whole number >= 0"),
        ({"pre_drop_restarts": 1.5}, "pre_drop_restarts must be a whole number >= 0"),
        ({"pre_drop_restart_steps": 0}, "pre_drop_restart_steps must be a whole number >= 1"),
        ({"pre_drop_lookback": (3, 1)}, "pre_drop_lookback"),
    ],
)
def test_agent_refuses_bad_restart_settings(kwargs, match):
    with pytest.raises(ValueError, match=f"collection.{match}"):
        _restarting_agent(collection=kwargs)


def test_restarts_need_an_env_with_snapshots():
    env = gym.wrappers.TimeLimit(PointMassEnv(), 30)
    with pytest.raises(ValueError, match="snapshot"):
        PTLAgent("MPCPolicy", env, reward_fn=point_mass_reward,
                 **tiny(collection={"pre_drop_restarts": 1}))  # fmt: skip


def test_save_and_load_keep_the_settings_and_not_the_states(tmp_path):
    agent = _restarting_agent()
    agent.learn(total_timesteps=120)
    assert len(agent._pre_drop_states) > 0
    agent.save(tmp_path / "agent.zip")
    loaded = PTLAgent.load(tmp_path / "agent.zip", env=gym.make(BAODING))
    assert (loaded.collection.pre_drop_restarts, loaded.collection.pre_drop_lookback) == (2, (1, 3))
    assert loaded.restart_rollouts_done == agent.restart_rollouts_done
    assert loaded._pre_drop_states is not None and len(loaded._pre_drop_states) == 0


def test_a_config_sets_the_restarts_and_refuses_bad_ones():
    config = resolve(
        "tiny",
        overrides=[
            "collection.pre_drop_restarts=3",
            "collection.pre_drop_lookback=[2, 6]",
            "collection.pre_drop_restart_noise=0.3",
        ],
    )
    collection = agent_kwargs(config)["collection"]
    assert collection["pre_drop_restarts"] == 3 and collection["pre_drop_lookback"] == [2, 6]
    assert collection["pre_drop_restart_noise"] == 0.3
    for bad in (
        "collection.pre_drop_restarts=-1",
        "collection.pre_drop_lookback=[5, 2]",
        "collection.pre_drop_restart_steps=0",
        "collection.pre_drop_restart_noise=-1",
    ):
        with pytest.raises(ConfigError, match=f"bad value for {bad.split('=')[0]}"):
            resolve("tiny", overrides=[bad])
    with pytest.raises(ConfigError, match="pre_drop_restarts is now collection.pre_drop_restarts"):
        resolve("tiny", overrides=["pre_drop_restarts=3"])
