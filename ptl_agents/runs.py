"""One run in one output folder: train or transfer, evaluate, plot, render.

Every run folder holds ``config.yaml`` (the resolved configuration), the agent
(``agent.zip``), its replay buffer (``replay_buffer.pkl``), the per-iteration
metrics (``progress.csv``), the TensorBoard events, and ``results.*`` from the
final evaluation. The CLI and the experiment runner both use these functions.
"""

from __future__ import annotations

import concurrent.futures
import csv
import multiprocessing
import os
import pathlib
import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from ptl_agents import config as cfg
from ptl_agents.evaluation import evaluate_agents, write_results
from ptl_agents.ptl import PTLAgent
from ptl_gym.envs.base import usable_cores

AGENT_FILE, BUFFER_FILE, PROGRESS_FILE = "agent.zip", "replay_buffer.pkl", "progress.csv"


class WallClockLimit(BaseCallback):
    """Stops ``learn()`` once ``minutes`` of wall-clock time have passed."""

    def __init__(self, minutes: float) -> None:
        super().__init__()
        self.deadline = time.monotonic() + 60.0 * minutes

    def _on_step(self) -> bool:
        return time.monotonic() < self.deadline


class IterationCheckpoint(BaseCallback):
    """Saves agent and buffer (atomically) into a folder after every training."""

    def __init__(self, folder: pathlib.Path) -> None:
        super().__init__()
        self.folder = folder
        self._saved_at = -1

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        agent = self.model
        # a rollout starts right after a training: checkpoint the trained model
        if agent.n_trainings > 0 and agent.n_trainings != self._saved_at:
            save_run(agent, self.folder)
            self._saved_at = agent.n_trainings


class StopAfterIterations(BaseCallback):
    """Stops at the first step after the model's ``iterations``-th MPC training.

    One training follows the random rollouts, then one per MPC iteration; the step
    that triggers the stop is stored (one step past the iteration).
    """

    def __init__(self, iterations: int) -> None:
        super().__init__()
        self.iterations = iterations
        self.reached = False

    def _on_rollout_start(self) -> None:
        self.reached = self.model.n_trainings >= 1 + self.iterations

    def _on_step(self) -> bool:
        return not self.reached


def save_run(agent: PTLAgent, folder: pathlib.Path) -> None:
    """The agent and its buffer, each written atomically."""
    agent.save(folder / AGENT_FILE)
    agent.save_replay_buffer(folder / BUFFER_FILE)


def _learn(
    agent: PTLAgent,
    folder: pathlib.Path,
    config: dict[str, Any],
    progress_bar: bool,
    iterations: int | None = None,
) -> None:
    callbacks: list[BaseCallback] = [IterationCheckpoint(folder)]
    if config.get("minutes"):
        callbacks.append(WallClockLimit(config["minutes"]))
    if iterations is not None:
        if agent.n_trainings >= 1 + iterations:
            return
        callbacks.append(StopAfterIterations(iterations))
    remaining = config["total_timesteps"] - agent.num_timesteps
    if remaining > 0:
        agent.learn(remaining, callback=callbacks, reset_num_timesteps=False,
                    progress_bar=progress_bar)  # fmt: skip
    save_run(agent, folder)


def _logger(agent: PTLAgent, folder: pathlib.Path, verbose: bool) -> None:
    formats = ["csv", "tensorboard", *(["stdout"] if verbose else [])]
    agent.set_logger(configure(str(folder), formats))


def train_run(
    env_id: str,
    config: dict[str, Any],
    folder: str | pathlib.Path,
    progress_bar: bool = False,
    verbose: bool = False,
    resume: bool = True,
    iterations: int | None = None,
) -> PTLAgent:
    """Train from scratch on ``env_id`` (continuing a checkpoint in ``folder`` if any).

    ``iterations`` stops after that many MPC iterations (else ``total_timesteps``).
    """
    folder = pathlib.Path(folder)
    cfg.save(config, folder, command="train", env=env_id)
    if resume and (folder / AGENT_FILE).exists():
        agent = _resume(folder, env_id)
    else:
        agent = PTLAgent("MPCPolicy", env_id, seed=config["seed"], **cfg.agent_kwargs(config))
    _logger(agent, folder, verbose)
    _learn(agent, folder, config, progress_bar, iterations)
    return agent


def transfer_run(
    source: str | pathlib.Path,
    env_id: str,
    config: dict[str, Any],
    folder: str | pathlib.Path,
    method: str = "ptl",
    selection: str = "priority",
    source_buffer: str | pathlib.Path | None = None,
    progress_bar: bool = False,
    verbose: bool = False,
    resume: bool = True,
    iterations: int | None = None,
) -> PTLAgent:
    """Transfer ``source`` to ``env_id`` and learn there (continuing a checkpoint if any)."""
    folder = pathlib.Path(folder)
    cfg.save(config, folder, command="transfer", env=env_id, source=str(source),
             method=method, selection=selection,
             source_buffer=None if source_buffer is None else str(source_buffer))  # fmt: skip
    if resume and (folder / AGENT_FILE).exists():
        agent = _resume(folder, env_id)
    else:
        kwargs = cfg.agent_kwargs(config)
        agent = PTLAgent.transfer(source, env_id, method=method, selection=selection,
                                  source_replay_buffer=source_buffer, seed=config["seed"],
                                  **kwargs)  # fmt: skip
    _logger(agent, folder, verbose)
    _learn(agent, folder, config, progress_bar, iterations)
    return agent


def pin_one_thread() -> None:
    """One torch (and OpenMP/MKL) thread in this process, for runs side by side.

    Two runs of two threads each on two cores ran about ten times slower than one
    alone; runs of one thread each, one per core, do not get in each other's way.
    """
    import torch

    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[name] = "1"
    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set once in this process (only allowed before any work)
        pass


def _train_seed(env_id: str, config: dict[str, Any], folder: str) -> dict[str, Any]:
    import ptl_gym  # noqa: F401  (a fresh worker process must register the env ids)

    pin_one_thread()
    agent = train_run(env_id, config, folder)
    return {"seed": config["seed"], "folder": folder, "timesteps": agent.num_timesteps,
            "training_seconds": agent.training_seconds}  # fmt: skip


def run_side_by_side(
    function: Callable[..., Any],
    tasks: Sequence[tuple],
    workers: int | None = None,
    on_done: Callable[[Any], None] | None = None,
) -> list[Any]:
    """``function(*task)`` for every task in fresh processes, ``workers`` at a time.

    Workers default to one per usable core, never more than there are tasks; each
    task should call :func:`pin_one_thread` first (the runners here do), so the
    machine runs as many one-thread jobs as it has cores and no more.
    """
    workers = max(1, min(workers or usable_cores(), len(tasks)))
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
        futures = [pool.submit(function, *task) for task in tasks]
        results = []
        for future in concurrent.futures.as_completed(futures):
            results.append(future.result())
            if on_done is not None:
                on_done(results[-1])
    return results


def train_seeds(
    env_id: str,
    config: dict[str, Any],
    folder: str | pathlib.Path,
    seeds: Sequence[int],
    workers: int | None = None,
) -> list[dict[str, Any]]:
    """Train one run per seed into ``folder/seed<N>``, side by side, one thread each.

    Each run resumes from its checkpoint like :func:`train_run`. Returns one summary
    per seed (folder, timesteps, training seconds), in seed order.
    """
    folder = pathlib.Path(folder)
    if not seeds:
        raise ValueError("train_seeds needs at least one seed")
    tasks = [(env_id, {**config, "seed": int(s)}, str(folder / f"seed{int(s)}")) for s in seeds]
    results = run_side_by_side(_train_seed, tasks, workers)
    return sorted(results, key=lambda r: r["seed"])


def _resume(folder: pathlib.Path, env_id: str) -> PTLAgent:
    agent = PTLAgent.load(folder / AGENT_FILE, env=gym.make(env_id))
    if (folder / BUFFER_FILE).exists():
        agent.load_replay_buffer(folder / BUFFER_FILE)
    return agent


def evaluate_run(
    agent: PTLAgent | str | pathlib.Path,
    env_id: str,
    folder: str | pathlib.Path,
    n_episodes: int,
    label: str,
) -> list[dict[str, Any]]:
    """Evaluate beside the hold pose and write ``results.md/.csv/.json`` into ``folder``."""
    rows = evaluate_agents([agent], env_id, n_episodes=n_episodes, label=label)
    write_results(rows, folder, "results")
    return rows


def read_progress(folder: str | pathlib.Path) -> dict[str, np.ndarray]:
    """The per-iteration metrics of a run as arrays (NaN where not logged)."""
    path = pathlib.Path(folder) / PROGRESS_FILE
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    keys = rows[0].keys() if rows else []
    return {k: np.array([float(r[k]) if r.get(k) not in ("", None) else np.nan for r in rows])
            for k in keys}  # fmt: skip


CURVE_KEYS = (("rollout/total_reward_mean", "rollout reward"),
              ("rollout/mean_final_score", "mean final score"))  # fmt: skip


def plot_curves(
    runs: dict[str, str | pathlib.Path],
    path: str | pathlib.Path,
    keys: tuple[tuple[str, str], ...] = CURVE_KEYS,
    smooth: int = 1,
) -> None:
    """Metrics per iteration of several runs, one panel per key (default: the paper's Fig. 4).

    :param runs: label -> run folder (with ``progress.csv``).
    :param path: the image to write.
    :param keys: (progress.csv column, panel title) pairs.
    :param smooth: width of a trailing moving average (1: raw values).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(keys), figsize=(4.6 * len(keys), 3.6), squeeze=False)
    for label, folder in runs.items():
        progress = read_progress(folder)
        for axis, (key, title) in zip(axes[0], keys, strict=True):
            if key in progress:
                values = progress[key]
                if smooth > 1:
                    kernel = np.ones(smooth) / smooth
                    valid = np.convolve(np.nan_to_num(values), kernel, mode="full")[: len(values)]
                    counts = np.convolve(np.isfinite(values), kernel, mode="full")[: len(values)]
                    values = valid / np.maximum(counts, 1e-9)
                x = progress.get("train/iteration", np.arange(len(values)))
                axis.plot(x, values, label=label)
            axis.set_title(title)
            axis.set_xlabel("iteration")
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def render_video(
    agent: PTLAgent | str | pathlib.Path,
    env_id: str,
    path: str | pathlib.Path,
    steps: int = 100,
    seed: int = 0,
    fps: int = 10,
) -> int:
    """An MP4 of one deterministic rollout; returns the number of frames."""
    import imageio.v2 as imageio

    env = gym.make(env_id, render_mode="rgb_array")
    if not isinstance(agent, PTLAgent):
        agent = PTLAgent.load(agent, env=env)
    obs, _ = env.reset(seed=seed)
    frames, state = [env.render()], None
    for t in range(steps):
        action, state = agent.predict(obs, state=state, episode_start=[t == 0],
                                      deterministic=True)  # fmt: skip
        obs, _, terminated, truncated, _ = env.step(action)
        frames.append(env.render())
        if terminated or truncated:
            break
    env.close()
    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    imageio.mimwrite(path, frames, fps=fps, macro_block_size=1)
    return len(frames)
