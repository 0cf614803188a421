"""The paper-format evaluation: rows, the hold-pose reference, written files."""

import json

import numpy as np
import pytest
import torch

from ptl_agents import PTLAgent
from ptl_agents.evaluation import COLUMNS, HoldPosePolicy, evaluate_agents, write_results
from ptl_agents.metrics import evaluate_episodes, summarize

TINY = dict(batch_size=32, model={"ensemble_size": 2, "net_arch": [8, 8]},
            fitting={"n_epochs": 1}, planner={"horizon": 2, "n_samples": 8},
            collection={"n_random_rollouts": 1, "random_rollout_length": 5,
                        "rollouts_per_iteration": 1}, device="cpu")  # fmt: skip


def test_rows_aggregate_over_seeds_and_include_the_hold_pose(tmp_path):
    agents = []
    for seed in (0, 1):
        agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=seed, **TINY)
        agents.append(agent.learn(total_timesteps=12))
    agents[1].save(tmp_path / "seed1.zip")
    rows = evaluate_agents([agents[0], tmp_path / "seed1.zip"], "PTL-Baoding-Big-v0",
                           n_episodes=1, label="tiny")  # fmt: skip
    assert [r["label"] for r in rows] == ["tiny", "hold pose (zero action)"]
    assert rows[0]["seeds"] == 2 and rows[1]["seeds"] == 1
    assert rows[0]["datapoints"] == 12
    # the seeds' mean training time, the saved one's read back from its file
    minutes = [agent.training_seconds / 60 for agent in agents]
    assert min(minutes) > 0 and rows[0]["training_time_min"] == pytest.approx(np.mean(minutes))
    hold = rows[1]
    # the hold pose never drops the balls and does not rotate them
    assert hold["drop_free_fraction"] == 1.0 and abs(hold["rotation_progress"]) < 0.05
    assert hold["reward_std"] == 0.0 and set(COLUMNS) <= set(hold)
    write_results(rows, tmp_path, "table")
    assert json.loads((tmp_path / "table.json").read_text())[0]["label"] == "tiny"
    assert "± " in (tmp_path / "table.md").read_text()
    assert (tmp_path / "table.csv").read_text().startswith("label,seeds,reward")


def test_hold_pose_matches_a_zero_action_rollout():
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env("PTL-Baoding-Big-v0", n_envs=1, seed=3)
    episodes = evaluate_episodes(HoldPosePolicy(24), env, n_episodes=1)
    env = make_vec_env("PTL-Baoding-Big-v0", n_envs=1, seed=3)
    obs, total, done = env.reset(), 0.0, False
    while not done:
        obs, reward, dones, _ = env.step(np.zeros((1, 24), dtype=np.float32))
        total, done = total + float(reward[0]), bool(dones[0])
    assert summarize(episodes)["total_reward_mean"] == total


def test_deterministic_agent_episodes_differ_yet_repeat_exactly():
    """A noise-free reset and deterministic planning used to repeat one episode K times."""
    from stable_baselines3.common.env_util import make_vec_env

    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, **TINY).learn(total_timesteps=12)

    def evaluate():
        env = make_vec_env("PTL-Baoding-Big-v0", n_envs=1, seed=3)
        return [e.total_reward for e in evaluate_episodes(agent, env, n_episodes=3)]

    first = evaluate()
    assert len(set(first)) == 3  # three distinct episodes from the same start state
    assert evaluate() == first  # and the evaluation is reproducible
    assert agent.policy.planner.deterministic_episode == 0  # restored afterwards
    # its first episode is what plain deterministic predict calls give
    env = make_vec_env("PTL-Baoding-Big-v0", n_envs=1, seed=3)
    obs, state, starts, total, done = env.reset(), None, np.ones(1, bool), 0.0, False
    while not done:
        action, state = agent.predict(obs, state=state, episode_start=starts, deterministic=True)
        obs, reward, dones, _ = env.step(action)
        total, done, starts = total + float(reward[0]), bool(dones[0]), dones
    assert total == first[0]


def test_an_evaluation_in_parts_gives_the_episodes_of_one_run():
    """first_episode=k resumes the sequence: its start states and its planner noise."""
    import pytest

    from ptl_agents.evaluation import policy_episodes, row_from_episodes

    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, **TINY).learn(total_timesteps=12)
    whole, thresholds, _ = policy_episodes(agent, "PTL-Baoding-Big-v0", 3, seed=5)
    parts = [policy_episodes(agent, "PTL-Baoding-Big-v0", 1, seed=5, first_episode=k)[0][0]
             for k in range(3)]  # fmt: skip
    assert parts == whole and len({e.total_reward for e in whole}) == 3
    joined = row_from_episodes(parts, "agent", *thresholds, policy=agent)
    assert joined["episodes"] == 3 and joined["datapoints"] == 12
    with pytest.raises(ValueError, match="first_episode must be a whole number"):
        policy_episodes(agent, "PTL-Baoding-Big-v0", 1, seed=5, first_episode=-1)
    with pytest.raises(ValueError, match="at least one episode"):
        row_from_episodes([], "agent", None, None)


def test_evaluation_episodes_start_from_distinct_noisy_resets_by_default():
    from ptl_agents.evaluation import EVAL_RESET_NOISE, format_table, hold_pose_row

    assert EVAL_RESET_NOISE > 0
    noisy = hold_pose_row("PTL-Baoding-Big-v0", n_episodes=3)
    still = hold_pose_row("PTL-Baoding-Big-v0", n_episodes=3, reset_noise=0.0)
    assert noisy["episodes"] == 3 and noisy["reward_episode_std"] > 0  # three episodes
    assert still["reward_episode_std"] == 0.0  # one episode, three times
    assert noisy["drop_free_fraction"] == 1.0  # the noise leaves the task as it was
    table = format_table([noisy])
    assert "± " not in table  # no spread over seeds is shown for one seed
    assert "| hold pose (zero action) | 1 | 3 |" in table


def test_verdict_says_plainly_whether_each_agent_beats_the_hold_pose():
    from ptl_agents.evaluation import HOLD_POSE_LABEL, caption, verdict

    def row(label, reward, drop_free, seeds=1):
        return {"label": label, "seeds": seeds, "episodes": 10.0 * seeds, "reward": reward,
                "drop_free_fraction": drop_free, "rotation_progress": 0.1}  # fmt: skip

    rows = [row("ptl", -505.0, 0.0, 3), row("good", -20.0, 1.0), row(HOLD_POSE_LABEL, -61.0, 1.0)]
    lines = verdict(rows)
    assert lines[0].startswith("ptl: does not beat the hold pose (reward -505.0 vs -61.0")
    assert lines[1].startswith("good: beats the hold pose")
    assert len(lines) == 2  # no verdict on the hold pose itself
    text = caption(rows, "PTL-Baoding-Small-v0", "Preset quick.")
    assert "10 deterministic episodes per agent" in text and "mean ± std over seeds" in text
    assert verdict(rows[:2]) == []  # nothing to compare with


def test_set_planning_changes_the_plan_not_the_model(tmp_path):
    import pytest

    from ptl_agents.cli import planning_overrides
    from ptl_agents.config import ConfigError

    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, **TINY).learn(total_timesteps=12)
    obs = agent.env.reset()
    weights = {k: v.clone() for k, v in agent.policy.dynamics.state_dict().items()}
    before, _ = agent.predict(obs, deterministic=True)
    agent.predict(obs)  # moves the running noise stream on
    old_planner, stream = agent.policy.planner, agent.policy.planner.generator.get_state()
    with pytest.raises(ValueError, match=r"planner.kwargs has unknown keys \['sigmaa'\]"):
        agent.set_planning({"kwargs": {"sigmaa": 0.5}})
    with pytest.raises(ValueError, match="planner.n_samples must be a whole number"):
        agent.set_planning({"n_samples": 0})
    with pytest.raises(ValueError, match="planner.risk_aversion must be a finite number >= 0"):
        agent.set_planning({"risk_aversion": float("nan")})
    with pytest.raises(ValueError, match="the planner's horizon .* cannot change"):
        agent.set_planning({"horizon": 3})
    assert agent.policy.planner is old_planner and agent.policy.risk_aversion == 0.0
    assert torch.equal(old_planner.generator.get_state(), stream)
    agent.set_planning({"n_samples": 16, "kwargs": {"sigma": 0.05}, "risk_aversion": 1.0})
    assert agent.policy.planner is not old_planner
    assert agent.policy.planner.seed == old_planner.seed  # the deterministic noise is kept
    assert torch.equal(agent.policy.planner.generator.get_state(), stream)  # and the stream
    after, _ = agent.predict(obs, deterministic=True)
    assert agent.policy.planner.sigma == 0.05 and agent.policy.risk_aversion == 1.0
    assert not np.allclose(after, before)
    for key, value in agent.policy.dynamics.state_dict().items():
        assert torch.equal(value, weights[key])
    agent.save(tmp_path / "agent.zip")
    loaded = PTLAgent.load(tmp_path / "agent.zip")
    assert loaded.planner_settings.n_samples == 16 and loaded.policy.planner.sigma == 0.05
    assert loaded.policy.risk_aversion == 1.0 and loaded.settings() == agent.settings()
    assert planning_overrides(["n_samples=64", "kwargs.sigma=0.5"]) == {
        "evaluation_planner": {"n_samples": 64, "kwargs": {"sigma": 0.5}}}  # fmt: skip
    assert planning_overrides(["evaluation_planner.n_samples=64"]) == {
        "evaluation_planner": {"n_samples": 64}}  # fmt: skip
    with pytest.raises(ConfigError, match="cannot change the planner's horizon"):
        planning_overrides(["horizon=3"])
    with pytest.raises(ConfigError, match="--plan sets the evaluation planner's n_samples"):
        planning_overrides(["sigma=0.3"])
    with pytest.raises(ConfigError, match="planner_kwargs is now kwargs.<name>"):
        planning_overrides(["planner_kwargs.sigma=0.3"])
    key = "experimental.evaluation_drop_risk_weight"
    assert planning_overrides([f"{key}=0"]) == {"experimental": {"evaluation_drop_risk_weight": 0}}
    for bad in ("n_samples=abc", "n_samples=true", "n_samples=", "risk_aversion=-1",
                f"{key}=-0.1", f"{key}=nan"):  # fmt: skip
        with pytest.raises(ConfigError, match=r"--plan: .*\w+ must be a"):
            planning_overrides([bad])


def test_the_evaluation_planner_changes_evaluation_not_training(tmp_path):
    import pytest

    from ptl_agents.cli import planning_overrides
    from ptl_agents.config import ConfigError, resolve

    overlay = {"n_samples": 16, "kwargs": {"sigma": 0.05}, "risk_aversion": 1.0}
    safe = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, evaluation_planner=overlay,
                    **TINY).learn(total_timesteps=12)  # fmt: skip
    plain = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, **TINY).learn(total_timesteps=12)
    # training planned with the base settings: the same data and the same model
    np.testing.assert_array_equal(safe.replay_buffer.actions, plain.replay_buffer.actions)
    for key, value in safe.policy.dynamics.state_dict().items():
        assert torch.equal(value, plain.policy.dynamics.state_dict()[key])
    obs = plain.env.reset()
    as_trained, _ = plain.predict(obs, deterministic=True)
    evaluated, _ = safe.predict(obs, deterministic=True)
    assert not np.allclose(evaluated, as_trained)
    plain.set_planning(overlay)  # the same fields in both modes
    np.testing.assert_allclose(plain.predict(obs, deterministic=True)[0], evaluated)
    assert safe.policy.planner.sigma == 0.9 and safe.policy.n_samples == 8  # base kept
    safe.save(tmp_path / "safe.zip")
    loaded = PTLAgent.load(tmp_path / "safe.zip")
    assert loaded.evaluation_planner == loaded.planner_settings.overlay(overlay)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], evaluated)
    # fields given for the training planner apply to evaluation too; the evaluation
    # planner keeps its other differences
    loaded.set_planning({"risk_aversion": 0.5, "kwargs": {"kappa": 5.0}})
    assert loaded.evaluation_planner.changes_from(loaded.planner_settings) == {
        "n_samples": 16, "kwargs": {"sigma": 0.05}}  # fmt: skip
    assert loaded.policy.risk_aversion == 0.5 and loaded.policy.planner.kappa == 5.0
    loaded.set_planning(evaluation_planner={"kwargs": {"sigma": 0.2}})
    assert loaded.policy._deterministic_planner[0].sigma == 0.2
    assert loaded.policy.planner.sigma == 0.9
    assert loaded.policy_kwargs["evaluation_planner"]["kwargs"]["sigma"] == 0.2
    before = loaded.evaluation_planner
    with pytest.raises(ValueError, match="evaluation_planner.kwargs has unknown keys"):
        loaded.set_planning(evaluation_planner={"kwargs": {"sigmaa": 1.0}})
    assert loaded.evaluation_planner == before
    for bad, match in (
        ({"horizon": 3}, "evaluation_planner.horizon must be the training planner's"),
        ({"n_samples": 0}, "evaluation_planner.n_samples must be a whole number"),
        ({"risk_aversion": -1.0}, "evaluation_planner.risk_aversion must be a finite number"),
        ({"sigma": 0.3}, "unknown setting evaluation_planner.sigma"),
    ):
        with pytest.raises(ValueError, match=match):
            PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", evaluation_planner=bad, **TINY)
    # replaced whole: None plans as trained again
    safe.set_planning(evaluation_planner=None)
    np.testing.assert_allclose(safe.predict(obs, deterministic=True)[0], as_trained)
    assert safe.policy_kwargs["evaluation_planner"] is None and safe.evaluation_planner is None
    assert planning_overrides(["evaluation_planner=null"]) == {"as_trained": True}
    config = resolve("cpu", overrides=["evaluation_planner.kwargs.kappa=7"])
    assert config["evaluation_planner"]["kwargs"] == {"kappa": 7, "include_mean": True}
    # a mapping merges into the preset's, one level down too; null clears it
    config = resolve("cpu", overrides=["evaluation_planner={kwargs: {beta: 0.5}}"])
    assert config["evaluation_planner"] == {
        "risk_aversion": 1.0,
        "kwargs": {"kappa": 10.0, "include_mean": True, "beta": 0.5},
    }
    cleared = resolve("cpu", overrides=["evaluation_planner=null"])
    assert cleared["evaluation_planner"] is None
    for bad in ("evaluation_planner.kwargs=5", "evaluation_planner.risk_aversion=true"):
        with pytest.raises(ConfigError, match="bad value for evaluation_planner"):
            resolve("cpu", overrides=[bad])
    with pytest.raises(ConfigError, match=r"evaluation_planner.kwargs has unknown keys \['kapa'\]"):
        resolve("cpu", overrides=["evaluation_planner.kwargs.kapa=7"])
    with pytest.raises(ConfigError, match="evaluation_planner.horizon must be the training"):
        resolve("cpu", overrides=["evaluation_planner.horizon=3"])
    with pytest.raises(ConfigError, match="deterministic_planning is now evaluation_planner"):
        resolve("cpu", overrides=["deterministic_planning.planner_kwargs.kappa=7"])


def test_the_progress_bar_counts_every_episode_and_changes_no_row(monkeypatch):
    from ptl_agents import evaluation

    advanced = []

    class Recorder:
        """rich.progress.Progress as the bar sees it, counting the advances."""

        def __init__(self, *columns, **kwargs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def add_task(self, description, total):
            advanced.append((description, total))
            return 0

        def advance(self, task):
            advanced.append(task)

    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, **TINY).learn(total_timesteps=12)
    quiet = evaluate_agents([agent], "PTL-Baoding-Big-v0", n_episodes=2, label="tiny")
    monkeypatch.setattr("rich.progress.Progress", Recorder)
    shown = evaluation.evaluate_agents([agent], "PTL-Baoding-Big-v0", n_episodes=2,
                                       label="tiny", progress_bar=True)  # fmt: skip
    assert advanced[0] == ("evaluating tiny on PTL-Baoding-Big-v0", 4)  # 2 agent + 2 hold pose
    assert advanced[1:] == [0, 0, 0, 0]
    assert shown == quiet
