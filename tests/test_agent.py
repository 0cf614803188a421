"""PTLAgent in the style of SB3's own tests: run, predict, save/load, callbacks, logging."""

import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch
from point_mass import PointMassEnv, point_mass_reward
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from ptl_agents import PTLAgent, TrajectoryReplayBuffer, evaluate_episodes, summarize
from ptl_agents.presets import with_settings

BAODING = "PTL-Baoding-Big-v0"
TINY = dict(
    batch_size=64,
    model={"ensemble_size": 2, "net_arch": [16, 16]},
    fitting={"n_epochs": 2},
    planner={"horizon": 2, "n_samples": 16},
    collection={"n_random_rollouts": 2, "random_rollout_length": 5, "rollouts_per_iteration": 1},
    device="cpu",
)


def tiny_agent(env=BAODING, seed=0, **kwargs):
    """A tiny agent; a group's dict in ``kwargs`` updates TINY's fields of that group."""
    return PTLAgent("MPCPolicy", env, seed=seed, **with_settings(TINY, **kwargs))


def test_run_baoding_collects_random_then_mpc_rollouts():
    agent = tiny_agent().learn(total_timesteps=40)
    assert agent.num_timesteps == 40
    buffer = agent.replay_buffer
    assert isinstance(buffer, TrajectoryReplayBuffer)
    assert buffer.n_valid_steps() == 40  # every step stored once
    s = buffer.trajectory_summaries()
    # the first two are the random rollouts: 5 steps (or fewer if the balls dropped), complete
    assert (s["length"][:2] <= 5).all() and s["complete"][:2].all()
    assert agent.random_rollouts_done >= 2
    assert agent.n_trainings >= 2  # after the random phase and after MPC rollouts
    # the Baoding env reports a score (the balls' distance to their targets after each
    # step): a trajectory's final score is that of its last 5 stored next states
    score_fn, data = gym.make(BAODING).unwrapped.score_fn, buffer.transitions()
    for tid, final in zip(s["id"], s["mean_final_score"], strict=True):
        mine = data["trajectory"] == tid
        last = data["next_obs"][mine][np.argsort(data["step"][mine])][-5:]
        assert final == pytest.approx(np.mean(score_fn(last.astype(np.float64))), rel=1e-4)


def test_run_any_box_env_with_its_reward_fn_and_no_score():
    env = gym.wrappers.TimeLimit(PointMassEnv(), 30)
    agent = tiny_agent(env, termination_penalty=None).learn(total_timesteps=70)
    assert agent.policy.squash_output  # the action box is [-2, 2]
    obs, _ = env.reset(seed=1)
    action, _ = agent.predict(obs)
    assert action.shape == (2,) and np.all(np.abs(action) <= 2.0)
    assert np.abs(agent.replay_buffer.transitions()["action"]).max() <= 1.0  # stored scaled
    s = agent.replay_buffer.trajectory_summaries()
    assert np.isnan(s["mean_final_score"]).all()


def test_missing_reward_fn_is_a_clear_error():
    with pytest.raises(ValueError, match="reward_fn"):
        tiny_agent("Pendulum-v1")

    def pendulum_reward(obs, action, next_obs):
        theta = torch.atan2(obs[..., 1], obs[..., 0])
        return -(theta**2 + 0.1 * obs[..., 2] ** 2 + 0.001 * action[..., 0] ** 2)

    agent = tiny_agent("Pendulum-v1", reward_fn=pendulum_reward)
    assert agent.policy.reward_fn is pendulum_reward


def test_predict_single_and_vectorized_observations():
    agent = tiny_agent()
    env = gym.make(BAODING)
    obs, _ = env.reset(seed=0)
    action, state = agent.predict(obs)
    assert action.shape == (24,) and state.shape == (1, 2, 24)
    batch = np.stack([obs] * 3)
    actions, state3 = agent.predict(batch, state=state)  # batch size changed: new state
    assert actions.shape == (3, 24) and state3.shape == (3, 2, 24)
    with pytest.raises(ValueError, match="mixing Gym API"):
        agent.predict(env.reset(seed=0))
    with pytest.raises(ValueError, match="NaN"):
        agent.predict(np.full_like(obs, np.nan))
    with pytest.raises(ValueError):
        agent.predict(obs[:10])
    with pytest.raises(ValueError, match="episode_start"):
        agent.predict(batch, state=state3, episode_start=[True, False])


def test_state_warm_starts_and_episode_start_resets_rows():
    agent = tiny_agent().learn(total_timesteps=10)
    obs, _ = gym.make(BAODING).reset(seed=0)
    batch = np.stack([obs, obs])
    fresh, state = agent.predict(batch, deterministic=True)
    warm_state = state + 0.5
    warm, _ = agent.predict(batch, state=warm_state, deterministic=True)
    reset, _ = agent.predict(batch, state=warm_state, episode_start=[True, False],
                             deterministic=True)  # fmt: skip
    assert not np.allclose(warm[0], fresh[0])  # the state matters
    np.testing.assert_allclose(reset[0], fresh[0], atol=1e-6)  # row 0 restarted
    np.testing.assert_allclose(reset[1], warm[1], atol=1e-6)


def test_save_load_gives_identical_actions_and_training_state(tmp_path):
    agent = tiny_agent().learn(total_timesteps=30)
    obs, _ = gym.make(BAODING).reset(seed=3)
    agent.predict(obs)  # move the planner's running generator
    expected_det, _ = agent.predict(obs, deterministic=True)
    agent.save(tmp_path / "agent.zip")
    expected_stoch, _ = agent.predict(obs)

    loaded = PTLAgent.load(tmp_path / "agent.zip", env=gym.make(BAODING), device="cpu")
    got_det, _ = loaded.predict(obs, deterministic=True)
    got_stoch, _ = loaded.predict(obs)
    np.testing.assert_array_equal(got_det, expected_det)
    np.testing.assert_array_equal(got_stoch, expected_stoch)  # the generator state was saved
    for key, value in agent.policy.state_dict().items():
        torch.testing.assert_close(loaded.policy.state_dict()[key], value)
    opt_a, opt_b = agent.policy.optimizer.state_dict(), loaded.policy.optimizer.state_dict()
    torch.testing.assert_close(opt_b["state"][0]["exp_avg"], opt_a["state"][0]["exp_avg"])
    assert loaded.n_trainings == agent.n_trainings and loaded.planner_settings.horizon == 2
    assert loaded.settings() == agent.settings()
    assert loaded.policy.n_samples == 16 and loaded.num_timesteps == 30


def test_load_rejects_files_that_are_not_ptl_checkpoints(tmp_path):
    from stable_baselines3 import PPO

    ppo = tmp_path / "ppo.zip"
    PPO("MlpPolicy", "Pendulum-v1", n_steps=64, device="cpu").save(ppo)
    with pytest.raises(ValueError, match="not a PTLAgent checkpoint"):
        PTLAgent.load(ppo)
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="not a PTLAgent checkpoint"):
        PTLAgent.load(junk)
    with pytest.raises(FileNotFoundError):
        PTLAgent.load(tmp_path / "missing.zip")
    # the marker is what is checked
    agent_zip = tmp_path / "agent.zip"
    tiny_agent().save(agent_zip)
    with zipfile.ZipFile(agent_zip) as archive:
        assert json.loads(archive.read("data"))["checkpoint_format"].startswith("ptl_agents")


class StopAt(BaseCallback):
    def __init__(self, steps):
        super().__init__()
        self.steps = steps

    def _on_step(self):
        return self.num_timesteps < self.steps


def test_callback_returning_false_stops_training():
    agent = tiny_agent().learn(total_timesteps=500, callback=StopAt(23))
    assert agent.num_timesteps == 23
    assert agent.replay_buffer.n_valid_steps() == 23


def test_killed_run_resumes_from_checkpoint_without_losing_data(tmp_path):
    checkpoint = CheckpointCallback(15, str(tmp_path), name_prefix="ptl", save_replay_buffer=True)
    agent = tiny_agent()
    agent.learn(total_timesteps=500, callback=[checkpoint, StopAt(37)])  # "killed" at 37
    saved = tmp_path / "ptl_30_steps.zip"
    assert saved.exists()
    resumed = PTLAgent.load(saved, env=gym.make(BAODING), device="cpu")
    resumed.load_replay_buffer(tmp_path / "ptl_replay_buffer_30_steps.pkl")
    assert resumed.num_timesteps == 30
    assert resumed.replay_buffer.n_valid_steps() == 30  # nothing before the checkpoint lost
    resumed.learn(total_timesteps=20, reset_num_timesteps=False)  # SB3: 20 more steps
    assert resumed.num_timesteps == 50 and resumed.replay_buffer.n_valid_steps() == 50
    assert resumed.n_trainings > agent.n_trainings - 2


def test_tensorboard_shows_the_iteration_metrics(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    agent = tiny_agent(tensorboard_log=str(tmp_path), collection={"n_random_rollouts": 10})
    agent.learn(total_timesteps=260, tb_log_name="tiny")
    runs = list(tmp_path.glob("tiny_*"))
    assert len(runs) == 1
    tags = set(EventAccumulator(str(runs[0])).Reload().Tags()["scalars"])
    expected = {
        "train/model_loss",
        "train/model_val_loss",
        "train/datapoints",
        "rollout/total_reward_mean",
        "rollout/total_reward_std",
        "rollout/mean_final_score",
        "rollout/success_rate_reward",
        "rollout/success_rate_score",
        "rollout/drop_free_fraction",
        "rollout/rotation_progress",
        "time/collect_s",
        "time/train_s",
        "time/plan_s",
    }
    assert expected <= tags, expected - tags


def test_same_seed_same_actions_and_weights():
    a = tiny_agent(seed=7).learn(total_timesteps=30)
    b = tiny_agent(seed=7).learn(total_timesteps=30)
    c = tiny_agent(seed=8).learn(total_timesteps=30)
    np.testing.assert_array_equal(a.replay_buffer.actions, b.replay_buffer.actions)
    for key, value in a.policy.state_dict().items():
        torch.testing.assert_close(b.policy.state_dict()[key], value, rtol=0, atol=0)
    assert not np.array_equal(a.replay_buffer.actions[:30], c.replay_buffer.actions[:30])


def test_vectorized_envs_plan_in_one_batch():
    env = make_vec_env(BAODING, n_envs=2, seed=0)
    agent = tiny_agent(env).learn(total_timesteps=40)
    assert agent.num_timesteps == 40 and agent.replay_buffer.n_envs == 2
    ends = agent.replay_buffer.trajectory_summaries()["env_index"]
    assert set(ends.tolist()) == {0, 1}
    actions, state = agent.predict(env.reset())
    assert actions.shape == (2, 24) and state.shape == (2, 2, 24)


def test_works_with_evaluate_policy_and_eval_callback(tmp_path):
    env = gym.wrappers.TimeLimit(PointMassEnv(), 30)
    agent = tiny_agent(env)
    eval_env = gym.wrappers.TimeLimit(PointMassEnv(), 30)
    eval_env.reset(seed=5)  # SB3's resets draw on from here
    mean, std = evaluate_policy(agent, eval_env, n_eval_episodes=2)
    # the same two episodes by hand: deterministic plans, the state carried, reset at starts
    replay = gym.wrappers.TimeLimit(PointMassEnv(), 30)
    replay.reset(seed=5)
    returns = []
    for _ in range(2):
        (obs, _), state, start, total, done = replay.reset(), None, True, 0.0, False
        while not done:
            action, state = agent.predict(obs, state=state, episode_start=np.array([start]),
                                          deterministic=True)  # fmt: skip
            obs, reward, terminated, truncated, _ = replay.step(action)
            total, start, done = total + reward, False, terminated or truncated
        returns.append(total)
    assert returns[0] != returns[1]  # two start states
    assert mean == pytest.approx(np.mean(returns), rel=1e-5)  # SB3 sums float32 rewards
    assert std == pytest.approx(np.std(returns), rel=1e-3, abs=1e-4)
    callback = EvalCallback(eval_env, n_eval_episodes=1, eval_freq=40, log_path=str(tmp_path))
    agent.learn(total_timesteps=80, callback=callback)
    assert np.load(tmp_path / "evaluations.npz")["timesteps"].tolist() == [40, 80]


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="planner.horizon must be a whole number >= 1"):
        tiny_agent(planner={"horizon": 0})
    with pytest.raises(
        ValueError, match=r"planner.kind must be one of \['mppi', 'cem', 'random'\]"
    ):
        tiny_agent(planner={"kind": "ilqr"})
    with pytest.raises(TypeError, match="unexpected keyword argument 'n_samples'"):
        PTLAgent("MPCPolicy", BAODING, n_samples=16)  # the flat keywords are gone
    with pytest.raises(TypeError, match="TrajectoryReplayBuffer"):
        from stable_baselines3.common.buffers import ReplayBuffer

        tiny_agent(replay_buffer_class=ReplayBuffer)


def test_metrics_summary_uses_the_papers_success_rates():
    from ptl_agents.metrics import EpisodeMetrics

    eps = [
        EpisodeMetrics(-10.0, -0.01, 100, False, 0.5),
        EpisodeMetrics(-30.0, -0.05, 40, True, 0.1),
    ]
    s = summarize(eps, reward_threshold=-20.0, score_threshold=-0.02)
    assert s["success_rate_reward"] == 0.5 and s["success_rate_score"] == 0.5
    assert s["drop_free_fraction"] == 0.5 and s["rotation_progress"] == pytest.approx(0.3)
    assert s["total_reward_mean"] == -20.0 and s["mean_final_score"] == pytest.approx(-0.03)
    no_score = summarize([EpisodeMetrics(-1.0, float("nan"), 30, False, float("nan"))])
    assert "mean_final_score" not in no_score and "rotation_progress" not in no_score


def test_episode_totals_give_the_means_of_the_rollouts_since_an_earlier_copy():
    from ptl_agents.metrics import EpisodeMetrics, EpisodeTotals

    totals = EpisodeTotals()
    assert np.isnan(totals.since()["drop_free_fraction"])  # nothing counted yet
    totals.add([EpisodeMetrics(-10.0, -0.01, 100, False, 0.5),
                EpisodeMetrics(-30.0, -0.05, 40, True, 0.1)])  # fmt: skip
    earlier = totals.as_dict()
    assert totals.since() == pytest.approx({
        "episodes": 2.0, "drop_free_fraction": 0.5, "length_mean": 70.0,
        "total_reward_mean": -20.0, "rotation_progress": 0.3,
    })  # fmt: skip
    # a rollout without a rotation counts for everything but the rotation mean
    totals.add([EpisodeMetrics(-1.0, float("nan"), 10, True, float("nan")),
                EpisodeMetrics(-5.0, -0.02, 100, False, 0.9)])  # fmt: skip
    later = totals.since(earlier)
    assert later == pytest.approx({
        "episodes": 2.0, "drop_free_fraction": 0.5, "length_mean": 55.0,
        "total_reward_mean": -3.0, "rotation_progress": 0.9,
    })  # fmt: skip
    assert totals.since()["episodes"] == 4.0
    assert np.isnan(totals.since(totals.as_dict())["length_mean"])


def test_agent_learns_the_point_mass_and_beats_random():
    """The learning test: a few iterations on a cheap env clearly beat the random policy."""
    env = gym.wrappers.TimeLimit(PointMassEnv(), 30)
    agent = PTLAgent("MPCPolicy", env, seed=0, device="cpu", batch_size=128,
                     model={"ensemble_size": 2, "net_arch": [64, 64]}, fitting={"n_epochs": 30},
                     planner={"horizon": 5, "n_samples": 200},
                     collection={"n_random_rollouts": 10, "random_rollout_length": 30,
                                 "rollouts_per_iteration": 2},
                     reward_fn=point_mass_reward)  # fmt: skip
    agent.learn(total_timesteps=10 * 30 + 4 * 2 * 30)
    vec = make_vec_env(lambda: gym.wrappers.TimeLimit(PointMassEnv(), 30), n_envs=1, seed=100)
    learned = summarize(evaluate_episodes(agent, vec, n_episodes=10))

    class RandomPolicy:
        rng = np.random.default_rng(0)

        def predict(self, obs, state=None, episode_start=None, deterministic=False):
            return self.rng.uniform(-2, 2, (len(obs), 2)).astype(np.float32), None

    vec = make_vec_env(lambda: gym.wrappers.TimeLimit(PointMassEnv(), 30), n_envs=1, seed=100)
    random = summarize(evaluate_episodes(RandomPolicy(), vec, n_episodes=10))
    # same start states; the learned agent must do clearly better (rewards are negative)
    assert learned["total_reward_mean"] > 0.5 * random["total_reward_mean"], (learned, random)


def test_saving_is_atomic_and_a_failed_save_keeps_the_old_file(tmp_path, monkeypatch):
    agent = tiny_agent()
    agent.save(tmp_path / "agent")  # SB3 adds the suffix
    agent.save_replay_buffer(tmp_path / "buffer")
    assert (tmp_path / "agent.zip").exists() and (tmp_path / "buffer.pkl").exists()
    before = (tmp_path / "agent.zip").read_bytes()

    import stable_baselines3.common.base_class as base_class

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("killed while writing")

    monkeypatch.setattr(base_class, "save_to_zip_file", crash)
    with pytest.raises(KeyboardInterrupt):
        agent.learn(total_timesteps=5).save(tmp_path / "agent.zip")
    assert (tmp_path / "agent.zip").read_bytes() == before  # the old checkpoint survives
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent.zip", "buffer.pkl"]
    PTLAgent.load(tmp_path / "agent.zip", device="cpu")


def test_a_checkpoint_written_during_learn_carries_the_training_time(tmp_path):
    from stable_baselines3.common.logger import configure

    from ptl_agents.run_callbacks import IterationCheckpoint
    from ptl_agents.run_folders import read_progress

    agent = tiny_agent()
    agent.set_logger(configure(str(tmp_path), ["csv"]))
    agent.learn(total_timesteps=120, callback=IterationCheckpoint(tmp_path))
    checkpoint = PTLAgent.load(tmp_path / "agent.zip", device="cpu")
    # saved mid-learn (at the last rollout start), so with part of the time, not none
    assert 0 < checkpoint.training_seconds <= agent.training_seconds
    minutes = read_progress(tmp_path)["time/training_minutes"]
    assert len(minutes) >= 2 and (np.diff(minutes) > 0).all()
    assert minutes[-1] * 60 <= agent.training_seconds
