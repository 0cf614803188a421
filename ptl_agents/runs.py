"""One run in one output folder: train or transfer, evaluate, plot, render.

Every run folder holds ``config.yaml`` (the resolved configuration), the agent
(``agent.zip``), its replay buffer (``replay_buffer.npz``, plain arrays), the per-iteration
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
import yaml
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from ptl_agents import config as cfg
from ptl_agents.buffers import TrajectoryReplayBuffer
from ptl_agents.evaluation import evaluate_agents, write_results
from ptl_agents.ptl import PTLAgent
from ptl_agents.transfer import SOURCE_NETWORK_KEYS
from ptl_gym.envs.base import usable_cores

AGENT_FILE, BUFFER_FILE, PROGRESS_FILE = "agent.zip", "replay_buffer.npz", "progress.csv"
#: Where :class:`Snapshots` keeps the copies of a run's agent, beside the checkpoint.
SNAPSHOT_FOLDER = "snapshots"
#: Where runs before 2026-12-15 kept their buffer (a pickle; read with a warning).
LEGACY_BUFFER_FILE = "replay_buffer.pkl"
CONFIG_FILE = "config.yaml"
#: The files a run writes into its folder (besides TensorBoard's events.out.tfevents.*),
#: the only ones ``overwrite=True`` removes: a run folder may hold the user's own files.
RUN_FILES = (AGENT_FILE, BUFFER_FILE, LEGACY_BUFFER_FILE, PROGRESS_FILE, CONFIG_FILE,
             "results.md", "results.csv", "results.json")  # fmt: skip
#: Keys (dotted paths) a continued run may change: how long it runs and how it is
#: evaluated (a resumed agent takes the new ``evaluation_planner`` and evaluation drop
#: terms). Any other difference would describe an agent other than the checkpoint's.
CONTINUABLE_KEYS = ("total_timesteps", "minutes", "eval_episodes", "evaluation_planner",
                    "experimental.evaluation_drop_risk_weight",
                    "experimental.evaluation_drop_margin", "snapshot_minutes")  # fmt: skip


class RunConflict(cfg.ConfigError):
    """A run folder holds a run that the new configuration does not describe."""


class WallClockLimit(BaseCallback):
    """Stops ``learn()`` once ``minutes`` of wall-clock time have passed.

    It also stops early where the agent's next training is a periodic fresh fit
    (``fitting.refit_every``) that would not end before the deadline, judged by the last
    fresh fit's length: a fit begun just before the deadline ran several minutes past it
    (docs/results.md, "`cpu_float32`'s training levers plus fresh fits, on bfloat16
    cores"), and what the budget buys must fit in the budget.
    """

    def __init__(self, minutes: float) -> None:
        super().__init__()
        self.seconds = 60.0 * minutes
        self.deadline = time.monotonic() + self.seconds

    def _on_training_start(self) -> None:
        # the budget counts the whole run: a resumed run has only what is left of it
        spent = float(getattr(self.model, "training_seconds", 0.0))
        self.deadline = time.monotonic() + self.seconds - spent

    def _on_step(self) -> bool:
        left = self.deadline - time.monotonic()
        if left <= 0:
            return False
        agent = self.model
        if getattr(agent, "next_training_is_fresh_fit", False):
            return getattr(agent, "last_fresh_fit_seconds", 0.0) < left
        return True


class StepLimit(BaseCallback):
    """Stops ``learn()`` at the step where the agent has taken ``steps`` env steps in all
    (counted over the whole run, so a resumed ``learn()`` stops at the same total)."""

    def __init__(self, steps: int) -> None:
        super().__init__()
        self.steps = int(steps)

    def _on_step(self) -> bool:
        return self.model.num_timesteps < self.steps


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
            agent.bank_training_time()  # the checkpoint carries the time so far
            save_run(agent, self.folder)
            self._saved_at = agent.n_trainings


class Snapshots(BaseCallback):
    """Keeps a copy of the agent every ``minutes`` of the run's training time.

    ``folder/snapshots/min<MMM>.zip`` (atomically written, never overwritten) at the
    first training that ends past each multiple of ``minutes``, counted over the whole
    run (a resumed run continues the series), so the agents of a curve can be
    evaluated afterwards, without the evaluation's time in the run's minutes.
    """

    def __init__(self, folder: pathlib.Path, minutes: float) -> None:
        super().__init__()
        if not minutes > 0:
            raise ValueError(f"snapshot minutes must be > 0, got {minutes}")
        self.folder = pathlib.Path(folder) / SNAPSHOT_FOLDER
        self.minutes = float(minutes)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        agent = self.model
        if agent.n_trainings == 0:
            return
        agent.bank_training_time()
        mark = int(agent.training_seconds // (60.0 * self.minutes)) * self.minutes
        path = self.folder / f"min{mark:g}.zip"
        if mark > 0 and not path.exists():
            self.folder.mkdir(parents=True, exist_ok=True)
            agent.save(path)


def snapshot_files(folder: str | pathlib.Path) -> list[tuple[float, pathlib.Path]]:
    """``(minutes, path)`` of a run's snapshots, in order of minutes."""
    found = []
    for path in (pathlib.Path(folder) / SNAPSHOT_FOLDER).glob("min*.zip"):
        found.append((float(path.stem[3:]), path))
    return sorted(found)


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
        from stable_baselines3.common.logger import CSVOutputFormat

        for output in logger.output_formats:
            if isinstance(output, CSVOutputFormat):
                output.file.write(earlier if earlier.endswith("\n") else earlier + "\n")
                output.file.flush()
                # the writer extends this header (and pads the old rows) when keys appear
                output.keys = next(csv.reader([earlier.splitlines()[0]]))
    agent.set_logger(logger)


def _flat_paths(config: dict[str, Any]) -> dict[str, Any]:
    """A config's keys with each group's fields as dotted paths (``planner.n_samples``);
    the evaluation planner's overlay stays whole."""
    flat: dict[str, Any] = {}
    for key, value in config.items():
        if key in cfg.GROUP_KEYS and key != "evaluation_planner" and isinstance(value, dict):
            flat.update({f"{key}.{name}": item for name, item in value.items()})
        else:
            flat[key] = value
    return flat


def config_differences(saved: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """``key: old -> new`` for every key but :data:`CONTINUABLE_KEYS` that differs; a
    saved config of before the settings groups is read grouped."""
    # compare like with like: the saved side went through YAML (tuples became lists)
    new = yaml.safe_load(yaml.safe_dump(new, sort_keys=False))
    sides = []
    for config in (saved, new):
        try:
            config = cfg.normalized(config)
        except cfg.ConfigError:
            pass  # compared as it is: whatever differs is listed
        sides.append(_flat_paths(config))
    saved, new = sides
    missing = object()
    keys = [k for k in (*saved, *(k for k in new if k not in saved))
            if k not in CONTINUABLE_KEYS]  # fmt: skip
    return [f"{k}: {saved.get(k, '(unset)')!r} -> {new.get(k, '(unset)')!r}" for k in keys
            if saved.get(k, missing) != new.get(k, missing)]  # fmt: skip


def clear_run(folder: pathlib.Path) -> None:
    """Remove the files a run writes (:data:`RUN_FILES`, its events), nothing else."""
    for name in RUN_FILES:
        (folder / name).unlink(missing_ok=True)
    for events in folder.glob("events.out.tfevents.*"):
        events.unlink()


def prepare_folder(
    folder: pathlib.Path, record: dict[str, Any], resume: bool = True, overwrite: bool = False
) -> bool:
    """Check ``folder`` against the run ``record`` describes, write its ``config.yaml``.

    Returns True when there is a checkpoint to continue. A checkpoint whose saved
    config differs from ``record`` in anything but :data:`CONTINUABLE_KEYS` raises
    :class:`RunConflict` before anything is written, so ``config.yaml`` always
    describes the agent beside it; ``overwrite`` removes the old run first.
    """
    if overwrite:
        clear_run(folder)
    continuing = resume and (folder / AGENT_FILE).exists()
    if continuing:
        config_path = folder / CONFIG_FILE
        if not config_path.exists():
            raise RunConflict(
                f"{folder}/ holds {AGENT_FILE} but no {CONFIG_FILE} to check the new "
                f"configuration against; start afresh with --overwrite or use another output"
            )
        saved = yaml.safe_load(config_path.read_text()) or {}
        differences = config_differences(saved, record)
        if differences:
            raise RunConflict(
                f"{folder}/ holds a run with another configuration ({'; '.join(differences)}); "
                f"start afresh with --overwrite, or use another output folder"
            )
    cfg.save(record, folder)
    return continuing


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
        agent = PTLAgent("MPCPolicy", env_id, seed=config["seed"], **cfg.agent_kwargs(config))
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
) -> PTLAgent:
    """Transfer ``source`` to ``env_id`` and learn there (continuing a checkpoint if any).

    Resuming, ``overwrite`` and ``log`` work as in :func:`train_run`.
    """
    folder = pathlib.Path(folder)
    buffer = None if source_buffer is None else str(source_buffer)
    record = {"command": "transfer", "env": env_id, "source": str(source), "method": method,
              "selection": selection, "source_buffer": buffer, **config}  # fmt: skip
    resumed = prepare_folder(folder, record, resume, overwrite)
    if resumed:
        agent = _resume(folder, env_id, config, log)
    else:
        kwargs = cfg.agent_kwargs(config)
        if method != "scratch":
            # the source's networks are reused: their shape is the source's, not the preset's
            kwargs["model"] = {k: v for k, v in kwargs.get("model", {}).items()
                               if k not in SOURCE_NETWORK_KEYS}  # fmt: skip
        agent = PTLAgent.transfer(source, env_id, {"method": method, "selection": selection},
                                  source_replay_buffer=source_buffer, seed=config["seed"],
                                  **kwargs)  # fmt: skip
    _logger(agent, folder, verbose, resumed)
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


def _train_seed(
    env_id: str, config: dict[str, Any], folder: str, overwrite: bool = False
) -> dict[str, Any]:
    import ptl_gym  # noqa: F401  (a fresh worker process must register the env ids)

    pin_one_thread()
    agent = train_run(env_id, config, folder, overwrite=overwrite, log=print)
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


def buffer_file(folder: str | pathlib.Path) -> pathlib.Path | None:
    """The run folder's replay buffer: ``replay_buffer.npz``, else a legacy pickle, else None."""
    for name in (BUFFER_FILE, LEGACY_BUFFER_FILE):
        path = pathlib.Path(folder) / name
        if path.exists():
            return path
    return None


def agent_buffer_file(agent_path: str | pathlib.Path) -> pathlib.Path | None:
    """The replay buffer that goes with an agent's checkpoint: ``<stem>.replay_buffer.npz``
    beside it (a merged agent's), else, for a run folder's ``agent.zip``, the folder's."""
    agent_path = pathlib.Path(agent_path)
    own = agent_path.with_name(f"{agent_path.stem}.{BUFFER_FILE}")
    if own.exists():
        return own
    return buffer_file(agent_path.parent) if agent_path.name == AGENT_FILE else None


def merge_runs(
    agent_paths: Sequence[str | pathlib.Path],
    output: str | pathlib.Path,
    log: Callable[[str], None] | None = None,
) -> PTLAgent:
    """Merge agents (:func:`~ptl_agents.merge_agents`) into ``output`` and their data into
    ``<stem>.replay_buffer.npz`` beside it, the data a transfer from it selects from.

    The buffer is written only when every agent has one (:func:`agent_buffer_file`);
    both files are written atomically, so an existing file is replaced only whole.
    """
    from ptl_agents.checkpoints import _atomic_file, merge_agents, read_replay_buffer

    output = pathlib.Path(output)
    merged = merge_agents([pathlib.Path(p) for p in agent_paths])
    buffers = [agent_buffer_file(p) for p in agent_paths]
    joined = None
    if all(b is not None for b in buffers):
        space = merged.observation_space, merged.action_space
        joined = TrajectoryReplayBuffer.concatenate(
            [read_replay_buffer(b, *space, "cpu") for b in buffers]
        )
    elif log is not None:
        missing = [str(p) for p, b in zip(agent_paths, buffers, strict=True) if b is None]
        log(f"no replay buffer beside {', '.join(missing)}: the merged agent has no source "
            f"data for a transfer's selection")  # fmt: skip
    output.parent.mkdir(parents=True, exist_ok=True)
    merged.save(output)
    if joined is not None:
        target = output.with_name(f"{output.stem}.{BUFFER_FILE}")
        with _atomic_file(target, ".npz") as handle:
            joined.save_arrays(handle, compact=True)
        if log is not None:
            log(f"wrote {target}: {len(joined.valid_trajectory_ids())} trajectories, "
                f"{joined.size()} steps from {len(buffers)} runs")  # fmt: skip
    return merged


def _resume(
    folder: pathlib.Path,
    env_id: str,
    config: dict[str, Any],
    log: Callable[[str], None] | None = None,
) -> PTLAgent:
    agent = PTLAgent.load(folder / AGENT_FILE, env=gym.make(env_id))
    # the evaluation settings may change between a run and its continuation
    overlay = config.get("evaluation_planner")
    evaluation = None if not overlay else agent.planner_settings.overlay(overlay)
    drop_terms = {k: v for k, v in (config.get("experimental") or {}).items()
                  if k in ("evaluation_drop_risk_weight", "evaluation_drop_margin")}  # fmt: skip
    agent.set_planning(evaluation_planner=evaluation, experimental=drop_terms or None)
    buffer = buffer_file(folder)
    if buffer is not None:
        agent.load_replay_buffer(buffer)
    if log is not None:
        log(f"resuming run in {folder}/ at {agent.num_timesteps:,} steps")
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
