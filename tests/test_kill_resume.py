"""A run killed with SIGKILL and resumed ends as the same run uninterrupted.

The run folder's checkpoint, buffer and run state (written after every training) hold
all a running ``learn()`` needs: the envs mid-episode, the planner's warm start and
every random generator. The kill comes mid-rollout, by the process itself at a fixed
step, so the test does not depend on timing.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import textwrap
import threading

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from ptl_agents import PTLAgent
from ptl_agents import config as cfg
from ptl_agents.presets import TINY
from ptl_agents.run_callbacks import IterationCheckpoint, StepLimit
from ptl_agents.run_folders import AGENT_FILE, BUFFER_FILE, RUN_STATE_FILE, prepare_folder, save_run
from ptl_agents.runs import _resume, train_run

ENV = "PTL-Baoding-Big-v0"
TOTAL, KILL_AT = 260, 150
#: The tiny preset with every source of randomness the collection has: the noise on
#: the executed actions and the restarts from pre-drop states with their own noise.
OVERRIDES = [
    "seed=3",
    f"total_timesteps={TOTAL}",
    "collection.action_noise=0.1",
    "collection.pre_drop_restarts=2",
    "collection.pre_drop_restart_steps=3",
    "collection.pre_drop_restart_noise=0.3",
]


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread, as in the killed process (threads may reorder sums)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def run_until_killed(folder: pathlib.Path) -> subprocess.CompletedProcess:
    """The same run in another process, which SIGKILLs itself at step KILL_AT."""
    script = textwrap.dedent(f"""
        import os, signal, torch
        torch.set_num_threads(1)
        from ptl_agents import config as cfg
        from ptl_agents.ptl import PTLAgent
        from ptl_agents.runs import train_run
        planned_step = PTLAgent._mpc_step
        def step(self, *args, **kwargs):
            if self.num_timesteps >= {KILL_AT}:
                os.kill(os.getpid(), signal.SIGKILL)
            return planned_step(self, *args, **kwargs)
        PTLAgent._mpc_step = step
        train_run({ENV!r}, cfg.resolve("tiny", None, {OVERRIDES!r}), {str(folder)!r})
    """)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                          text=True, timeout=600)  # fmt: skip


def model_state(folder: pathlib.Path) -> dict[str, torch.Tensor]:
    return PTLAgent.load(folder / AGENT_FILE).policy.state_dict()


def test_a_killed_run_resumes_to_the_model_of_the_uninterrupted_run(tmp_path):
    config = cfg.resolve("tiny", None, OVERRIDES)
    whole = train_run(ENV, config, tmp_path / "whole")

    killed = tmp_path / "killed"
    process = run_until_killed(killed)
    assert process.returncode == -9, process.stderr[-2000:]
    stopped_at = PTLAgent.load(killed / AGENT_FILE).num_timesteps
    assert 0 < stopped_at < KILL_AT  # a checkpoint of mid-run, not of the end
    lines: list[str] = []
    resumed = train_run(ENV, config, killed, log=lines.append)
    assert lines and "mid-episode, as it stopped" in lines[0]

    assert resumed.num_timesteps == whole.num_timesteps == TOTAL
    assert resumed.n_trainings == whole.n_trainings
    ours, theirs = whole.replay_buffer.transitions(), resumed.replay_buffer.transitions()
    assert set(ours) == set(theirs)
    for key in ours:
        np.testing.assert_array_equal(ours[key], theirs[key], err_msg=key)
    np.testing.assert_array_equal(
        whole.replay_buffer.trajectory_summaries()["length"],
        resumed.replay_buffer.trajectory_summaries()["length"],
    )
    saved_whole, saved_resumed = model_state(tmp_path / "whole"), model_state(killed)
    assert saved_whole.keys() == saved_resumed.keys()
    for name, tensor in saved_whole.items():
        assert torch.equal(tensor, saved_resumed[name]), name


def test_a_run_state_of_another_step_is_not_used_and_the_log_says_why(tmp_path):
    config = cfg.resolve("tiny", None, ["seed=3", "total_timesteps=60"])
    folder = tmp_path / "run"
    agent = train_run(ENV, config, folder)
    assert (folder / RUN_STATE_FILE).exists()
    # a checkpoint from a later step beside the run state of this one (as after a kill
    # between the writes): the stamp does not match
    agent.num_timesteps += 1
    agent.save(folder / AGENT_FILE)
    lines: list[str] = []
    train_run(ENV, {**config, "total_timesteps": 80}, folder, log=lines.append)
    assert "from fresh env resets" in lines[0] and "was saved at" in lines[0]


def test_restore_run_state_names_a_missing_or_foreign_file(tmp_path):
    config = cfg.resolve("tiny", None, ["seed=3", "total_timesteps=30"])
    agent = train_run(ENV, config, tmp_path / "run")
    assert "no run state" in agent.restore_run_state(tmp_path / "missing.pkl")
    foreign = tmp_path / "foreign.pkl"
    foreign.write_bytes(b"not a pickle")
    assert "does not load" in agent.restore_run_state(foreign)
    before = agent.num_timesteps
    assert agent.restore_run_state(tmp_path / "run" / RUN_STATE_FILE) is None
    assert agent.num_timesteps == before
    assert (tmp_path / "run" / BUFFER_FILE).exists()


class Unpicklable(gym.Wrapper):
    """The env with a lock, which does not pickle (as a SubprocVecEnv's pipes do not)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.lock = threading.Lock()


def test_a_run_whose_envs_do_not_pickle_goes_on_without_a_run_state(tmp_path):
    env = DummyVecEnv([lambda: Unpicklable(gym.make(ENV))])
    agent = PTLAgent("MPCPolicy", env, seed=3, device="cpu", **TINY)
    (tmp_path / RUN_STATE_FILE).write_bytes(b"an older run state")
    with pytest.warns(UserWarning, match=f"gets no {RUN_STATE_FILE}.*lock"):
        agent.learn(30, callback=IterationCheckpoint(tmp_path))
    assert agent.num_timesteps == 30  # not stopped by the checkpoint after the training
    assert (tmp_path / AGENT_FILE).exists() and (tmp_path / BUFFER_FILE).exists()
    assert not (tmp_path / RUN_STATE_FILE).exists()  # the older one fits no checkpoint


def test_a_run_state_of_two_envs_continues_on_an_agent_loaded_with_one(tmp_path):
    # random steps in every iteration: the exploration, sized by the envs, is used again
    collection = {**TINY["collection"], "random_steps_per_iteration": 4}
    agent = PTLAgent("MPCPolicy", make_vec_env(ENV, n_envs=2, seed=0), seed=3, device="cpu",
                     **{**TINY, "collection": collection})  # fmt: skip
    agent.learn(4)
    agent.save(tmp_path / AGENT_FILE)
    agent.save_replay_buffer(tmp_path / BUFFER_FILE)
    agent.save_run_state(tmp_path / RUN_STATE_FILE)
    loaded = PTLAgent.load(tmp_path / AGENT_FILE, env=gym.make(ENV))
    loaded.load_replay_buffer(tmp_path / BUFFER_FILE)
    assert loaded.restore_run_state(tmp_path / RUN_STATE_FILE) is None
    loaded.learn(30, reset_num_timesteps=False)
    assert (loaded.n_envs, loaded.num_timesteps) == (2, 34)


def test_a_run_of_two_envs_collects_with_both_and_resumes_with_both(tmp_path):
    config = cfg.resolve("tiny", None, ["seed=3", "total_timesteps=40", "n_envs=2"])
    agent = train_run(ENV, config, tmp_path)
    assert agent.n_envs == 2 and agent.num_timesteps >= 40
    assert agent.replay_buffer.n_envs == 2
    # both envs' steps are in the buffer, and they differ (each env seeded on its own)
    steps = agent.replay_buffer.observations[: agent.replay_buffer.pos]
    assert steps.shape[1] == 2 and not np.allclose(steps[:, 0], steps[:, 1])
    resumed = train_run(ENV, {**config, "total_timesteps": 80}, tmp_path)
    assert resumed.n_envs == 2 and resumed.num_timesteps >= 80
    with pytest.raises(ValueError, match="n_envs"):
        cfg.resolve("tiny", None, ["n_envs=0"])


def test_a_run_started_afresh_drops_the_run_state_of_the_one_before(tmp_path):
    # no checkpoint to continue (removed, or not resumed): the run state is another run's
    config = {"command": "train", **cfg.resolve("tiny")}
    (tmp_path / RUN_STATE_FILE).write_bytes(b"of the run before")
    assert not prepare_folder(tmp_path, config)
    assert not (tmp_path / RUN_STATE_FILE).exists()
    (tmp_path / AGENT_FILE).write_bytes(b"a checkpoint")
    (tmp_path / RUN_STATE_FILE).write_bytes(b"of the run before")
    assert not prepare_folder(tmp_path, config, resume=False)
    assert not (tmp_path / RUN_STATE_FILE).exists()


def test_a_run_stopped_mid_episode_resumes_with_its_noise_process_where_it_was(tmp_path):
    # correlated (Ornstein-Uhlenbeck) noise has a state, which SB3 resets at every learn()
    overrides = ["seed=3", "collection.action_noise=0.1",
                 "experimental.action_noise_correlation=0.9"]  # fmt: skip
    config = cfg.resolve("tiny", None, overrides)
    kwargs = cfg.agent_kwargs(config)
    whole = PTLAgent("MPCPolicy", ENV, seed=3, **kwargs).learn(60)
    stopped = PTLAgent("MPCPolicy", ENV, seed=3, **kwargs)
    stopped.learn(60, callback=StepLimit(35))  # mid-way through the first MPC episode
    assert not stopped._last_episode_starts.any()
    save_run(stopped, tmp_path)
    resumed = _resume(tmp_path, ENV, config)
    resumed.learn(60 - resumed.num_timesteps, reset_num_timesteps=False)
    ours, theirs = whole.replay_buffer.transitions(), resumed.replay_buffer.transitions()
    for key in ours:
        np.testing.assert_array_equal(ours[key], theirs[key], err_msg=key)
