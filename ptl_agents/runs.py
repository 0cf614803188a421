"""One run in one output folder: train or transfer, evaluate, plot, render.

Every run folder holds ``config.yaml`` (the resolved configuration), the agent
(``agent.zip``), its replay buffer (``replay_buffer.npz``, plain arrays), the per-iteration
metrics (``progress.csv``), the TensorBoard events, and ``results.*`` from the
final evaluation. The CLI and the experiment runner both use these functions.

The folder's layout and the rules for continuing a run are
:mod:`ptl_agents.run_folders`, the callbacks ``learn()`` takes
:mod:`ptl_agents.run_callbacks`, runs side by side :mod:`ptl_agents.side_by_side` and
merging runs :mod:`ptl_agents.merging`.
"""

from __future__ import annotations

import csv
import pathlib
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import CSVOutputFormat, configure
from stable_baselines3.common.type_aliases import GymEnv

from ptl_agents import config as cfg
from ptl_agents.evaluation import evaluate_agents, write_results
from ptl_agents.merging import merge_runs  # noqa: F401  (re-exported, see below)
from ptl_agents.ptl import PTLAgent
from ptl_agents.run_callbacks import (
    IterationCheckpoint,
    Snapshots,
    StopAfterIterations,
    WallClockLimit,
)
from ptl_agents.run_folders import (  # noqa: F401  (re-exported, see below)
    AGENT_FILE,
    BUFFER_FILE,
    PROGRESS_FILE,
    RUN_STATE_FILE,
    agent_buffer_file,
    buffer_file,
    prepare_folder,
    read_progress,
    save_run,
)
from ptl_agents.settings import TransferSettings
from ptl_agents.side_by_side import pin_one_thread, run_side_by_side
from ptl_agents.transfer import SOURCE_NETWORK_KEYS
from ptl_gym.envs.base import usable_cores  # noqa: F401  (re-exported, see below)

# The ptl command imports merge_runs, BUFFER_FILE, agent_buffer_file and usable_cores
# from this module, where they lived before the run folder, the callbacks, merging and
# side-by-side runs got modules of their own.


def _learn(
    agent: PTLAgent,
    folder: pathlib.Path,
    config: dict[str, Any],
    progress_bar: bool,
    iterations: int | None = None,
) -> None:
    callbacks: list[BaseCallback] = [IterationCheckpoint(folder)]
    if config.get("snapshot_minutes"):
        callbacks.append(Snapshots(folder, config["snapshot_minutes"]))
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


def _logger(agent: PTLAgent, folder: pathlib.Path, verbose: bool, resumed: bool = False) -> None:
    path = folder / PROGRESS_FILE
    # SB3's CSV writer truncates the file: keep a resumed run's earlier rows (only
    # then: rows without a checkpoint belong to no agent)
    earlier = path.read_text() if resumed and path.exists() else ""
    formats = ["csv", "tensorboard", *(["stdout"] if verbose else [])]
    logger = configure(str(folder), formats)
    if earlier.strip():
        for output in logger.output_formats:
            if isinstance(output, CSVOutputFormat):
                output.file.write(earlier if earlier.endswith("\n") else earlier + "\n")
                output.file.flush()
                # the writer extends this header (and pads the old rows) when keys appear
                output.keys = next(csv.reader([earlier.splitlines()[0]]))
    agent.set_logger(logger)


def run_env(env_id: str, config: dict[str, Any]) -> GymEnv | str:
    """What a run's agent steps: the env id, or with ``n_envs`` > 1 a vectorized env of
    that many copies, stepped together so that one plan serves all of them (the agent
    seeds them from its seed, as SB3 does)."""
    n_envs = int(config.get("n_envs") or 1)
    return env_id if n_envs == 1 else make_vec_env(env_id, n_envs=n_envs)


def train_run(
    env_id: str,
    config: dict[str, Any],
    folder: str | pathlib.Path,
    progress_bar: bool = False,
    verbose: bool = False,
    resume: bool = True,
    iterations: int | None = None,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
) -> PTLAgent:
    """Train from scratch on ``env_id`` (continuing a checkpoint in ``folder`` if any).

    ``iterations`` stops after that many MPC iterations (else ``total_timesteps``).
    A checkpoint is continued only if its saved config matches (see
    :func:`prepare_folder`); ``overwrite`` starts afresh; ``log`` gets a line saying
    that a run is resumed.
    """
    folder = pathlib.Path(folder)
    resumed = prepare_folder(
        folder, {"command": "train", "env": env_id, **config}, resume, overwrite
    )
    if resumed:
        agent = _resume(folder, env_id, config, log)
    else:
        agent = PTLAgent("MPCPolicy", run_env(env_id, config), seed=config["seed"],
                         **cfg.agent_kwargs(config))  # fmt: skip
    _logger(agent, folder, verbose, resumed)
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
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
    source_members: Sequence[int] | None = None,
) -> PTLAgent:
    """Transfer ``source`` to ``env_id`` and learn there (continuing a checkpoint if any).

    ``source_members``: the source's members the target is built on
    (:class:`~ptl_agents.settings.TransferSettings`), None for all. Resuming,
    ``overwrite`` and ``log`` work as in :func:`train_run`.
    """
    folder = pathlib.Path(folder)
    buffer = None if source_buffer is None else str(source_buffer)
    record = {"command": "transfer", "env": env_id, "source": str(source), "method": method,
              "selection": selection, "source_buffer": buffer, **config}  # fmt: skip
    transfer: dict[str, Any] = {"method": method, "selection": selection}
    if source_members is not None:  # absent otherwise, so older run folders still resume
        checked = TransferSettings(source_members=source_members).source_members
        record["source_members"] = transfer["source_members"] = list(checked)
    resumed = prepare_folder(folder, record, resume, overwrite)
    if resumed:
        agent = _resume(folder, env_id, config, log)
    else:
        kwargs = cfg.agent_kwargs(config)
        if method != "scratch":
            # the source's networks are reused: their shape is the source's, not the preset's
            kwargs["model"] = {k: v for k, v in kwargs.get("model", {}).items()
                               if k not in SOURCE_NETWORK_KEYS}  # fmt: skip
        agent = PTLAgent.transfer(source, run_env(env_id, config), transfer,
                                  source_replay_buffer=source_buffer, seed=config["seed"],
                                  **kwargs)  # fmt: skip
    _logger(agent, folder, verbose, resumed)
    _learn(agent, folder, config, progress_bar, iterations)
    return agent


def _train_seed(
    env_id: str, config: dict[str, Any], folder: str, overwrite: bool = False
) -> dict[str, Any]:
    import ptl_gym  # noqa: F401  (a fresh worker process must register the env ids)

    pin_one_thread()
    agent = train_run(env_id, config, folder, overwrite=overwrite, log=print)
    return {"seed": config["seed"], "folder": folder, "timesteps": agent.num_timesteps,
            "training_seconds": agent.training_seconds}  # fmt: skip


def train_seeds(
    env_id: str,
    config: dict[str, Any],
    folder: str | pathlib.Path,
    seeds: Sequence[int],
    workers: int | None = None,
    overwrite: bool = False,
) -> list[dict[str, Any]]:
    """Train one run per seed into ``folder/seed<N>``, side by side, one thread each.

    Each run resumes from its checkpoint like :func:`train_run` (``overwrite``: each
    starts afresh). Returns one summary per seed (folder, timesteps, training
    seconds), in seed order.
    """
    folder = pathlib.Path(folder)
    if not seeds:
        raise ValueError("train_seeds needs at least one seed")
    tasks = [(env_id, {**config, "seed": int(s)}, str(folder / f"seed{int(s)}"), overwrite)
             for s in seeds]  # fmt: skip
    results = run_side_by_side(_train_seed, tasks, workers)
    return sorted(results, key=lambda r: r["seed"])


def _resume(
    folder: pathlib.Path,
    env_id: str,
    config: dict[str, Any],
    log: Callable[[str], None] | None = None,
) -> PTLAgent:
    env = run_env(env_id, config)
    agent = PTLAgent.load(folder / AGENT_FILE, env=gym.make(env) if isinstance(env, str) else env)
    # the evaluation settings may change between a run and its continuation
    overlay = config.get("evaluation_planner")
    evaluation = None if not overlay else agent.planner_settings.overlay(overlay)
    drop_terms = {k: v for k, v in (config.get("experimental") or {}).items()
                  if k in ("evaluation_drop_risk_weight", "evaluation_drop_margin")}  # fmt: skip
    agent.set_planning(evaluation_planner=evaluation, experimental=drop_terms or None)
    buffer = buffer_file(folder)
    if buffer is not None:
        agent.load_replay_buffer(buffer)
    not_restored = agent.restore_run_state(folder / RUN_STATE_FILE)
    if log is not None:
        how = ("mid-episode, as it stopped" if not_restored is None
               else f"from fresh env resets: {not_restored}")  # fmt: skip
        log(f"resuming run in {folder}/ at {agent.num_timesteps:,} steps, {how}")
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


CURVE_KEYS = (("rollout/total_reward_mean", "rollout reward"),
              ("rollout/mean_final_score", "mean final score"),
              ("rollout/drop_free_fraction", "drop-free fraction"))  # fmt: skip
#: The evaluation-table column that gives a curve's reference level (e.g. the hold pose).
CURVE_COLUMNS = {"rollout/total_reward_mean": "reward",
                 "rollout/mean_final_score": "mean_final_score",
                 "rollout/drop_free_fraction": "drop_free_fraction"}  # fmt: skip


def plot_curves(
    runs: dict[str, str | pathlib.Path],
    path: str | pathlib.Path,
    keys: tuple[tuple[str, str], ...] = CURVE_KEYS,
    smooth: int = 5,
    references: dict[str, dict[str, Any]] | None = None,
) -> None:
    """Training-rollout metrics per iteration of several runs, one panel per key.

    Each run is drawn raw (thin) and as a trailing moving average (thick); the
    ``references`` (label -> evaluation row, e.g. the hold pose's) are dashed levels.

    :param runs: label -> run folder (with ``progress.csv``).
    :param path: the image to write.
    :param keys: (progress.csv column, panel title) pairs.
    :param smooth: width of the trailing moving average in iterations (1: none).
    :param references: rows of :mod:`ptl_agents.evaluation` to draw as levels.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(keys), figsize=(4.6 * len(keys), 3.6), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, folder) in enumerate(runs.items()):
        progress = read_progress(folder)
        colour = colours[i % len(colours)]
        for axis, (key, _) in zip(axes[0], keys, strict=True):
            if key not in progress:
                continue
            raw = progress[key]
            x = progress.get("train/iteration", np.arange(len(raw)))
            axis.plot(x, raw, color=colour, alpha=0.3, linewidth=0.8)
            kernel = np.ones(max(1, smooth)) / max(1, smooth)
            valid = np.convolve(np.nan_to_num(raw), kernel, mode="full")[: len(raw)]
            counts = np.convolve(np.isfinite(raw), kernel, mode="full")[: len(raw)]
            average = valid / np.maximum(counts, 1e-9)
            name = f"{label} ({smooth}-iteration mean)" if smooth > 1 else label
            axis.plot(x, average, color=colour, linewidth=2, label=name)
    for j, (ref_label, row) in enumerate((references or {}).items()):
        for axis, (key, _) in zip(axes[0], keys, strict=True):
            column = CURVE_COLUMNS.get(key)
            if column in row and np.isfinite(row[column]):
                axis.axhline(row[column], color="grey", linestyle=("--", ":")[j % 2],
                             label=f"{ref_label} (evaluation)")  # fmt: skip
    for axis, (_, title) in zip(axes[0], keys, strict=True):
        axis.set_title(f"training rollouts: {title}")
        axis.set_xlabel("iteration (one model training each)")
        axis.set_ylabel(title)
    axes[0][0].legend(fontsize=7)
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
    progress_bar: bool = False,
) -> int:
    """An MP4 of one deterministic rollout; returns the number of frames.

    :param progress_bar: show a progress bar over the steps (rich).
    """
    import imageio.v2 as imageio

    from ptl_agents.evaluation import episode_progress

    env = gym.make(env_id, render_mode="rgb_array")
    if not isinstance(agent, PTLAgent):
        agent = PTLAgent.load(agent, env=env)
    obs, _ = env.reset(seed=seed)
    frames, state = [env.render()], None
    with episode_progress(steps, f"rendering {env_id}", progress_bar) as advance:
        for t in range(steps):
            action, state = agent.predict(obs, state=state, episode_start=[t == 0],
                                          deterministic=True)  # fmt: skip
            obs, _, terminated, truncated, _ = env.step(action)
            frames.append(env.render())
            advance()
            if terminated or truncated:
                break
    env.close()
    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    imageio.mimwrite(path, frames, fps=fps, macro_block_size=1)
    return len(frames)
