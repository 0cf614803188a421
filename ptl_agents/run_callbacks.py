"""The callbacks a run's ``learn()`` takes: budgets, checkpoints and snapshots.

:class:`WallClockLimit` and :class:`StepLimit` end a run at its budget,
:class:`StopAfterIterations` after a number of MPC iterations;
:class:`IterationCheckpoint` saves the run after every training so that it can be
continued, and :class:`Snapshots` keeps copies of the agent along the way
(:func:`snapshot_files` lists them).
"""

from __future__ import annotations

import pathlib
import time

from stable_baselines3.common.callbacks import BaseCallback

from ptl_agents.run_folders import SNAPSHOT_FOLDER, save_run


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
