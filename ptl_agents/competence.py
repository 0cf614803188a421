"""Time to competence: when a run's training rollouts first met :data:`COMPETENCE`,
and whether an agent evaluated on held-out episodes is competent at its task.

:func:`time_to_competence` reads it from a run's per-iteration metrics;
:func:`competence_lines` writes a table's rows of it and the sentence comparing PTL
with scratch. :func:`is_competent` is the bar of an evaluation row
(:data:`HELD_OUT_COMPETENCE`), which the benchmarks judge snapshots by.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

#: Time to competence: the training rollouts' drop-free fraction and rotation progress,
#: episode-weighted over a moving window of MPC iterations, must reach these.
COMPETENCE = {"drop_free_fraction": 0.8, "rotation_progress": 0.5, "window": 2}

#: Competent on held-out episodes, by task: the balls kept and turned half way, or the
#: cube kept and turned to its goal (final score >= ST) in half the episodes; both with
#: a mean reward above the hold pose's (see :func:`is_competent`).
HELD_OUT_COMPETENCE: dict[str, dict[str, float]] = {
    "baoding": {"drop_free_fraction": COMPETENCE["drop_free_fraction"],
                "rotation_progress": COMPETENCE["rotation_progress"]},
    "cube": {"drop_free_fraction": 0.8, "success_rate_score": 0.5},
}  # fmt: skip

#: The simulator as the model (the ground-truth planner, docs/results.md), the ceiling
#: drawn beside learning curves, where measured: Baoding-Small with MPPI N=200, H=7 and
#: PDDM's kappa 20 / sigma 0.9 / beta 0.6 (3 episodes); Cube-Big with the evaluation
#: planner (8 episodes, every one past ST, 2026-12-18).
GROUND_TRUTH_LEVELS: dict[str, dict[str, float]] = {
    "PTL-Baoding-Small-v0": {"reward": -9.0, "drop_free_fraction": 1.0, "rotation_progress": 0.95},
    "PTL-Cube-Big-v0": {"reward": -59.8, "drop_free_fraction": 1.0, "success_rate_score": 1.0},
}


def task_of(env_id: str) -> str:
    """``"baoding"`` or ``"cube"``: the task of a registered env id."""
    for task in HELD_OUT_COMPETENCE:
        if task in env_id.lower():
            return task
    raise ValueError(f"{env_id!r} is neither a Baoding nor a cube env id")


def is_competent(row: dict[str, Any], hold: dict[str, Any], env_id: str) -> bool:
    """Whether an evaluation row meets its task's :data:`HELD_OUT_COMPETENCE` and beats
    the hold pose's mean reward (``hold``: the hold pose's row on the same episodes)."""
    bar = HELD_OUT_COMPETENCE[task_of(env_id)]
    return all(row[k] >= v for k, v in bar.items()) and row["reward"] > hold["reward"]


def lasting_competence(points: Sequence[tuple[float, bool]]) -> float | None:
    """The minutes of the first snapshot that is competent while the next one is too
    (``points``: ``(minutes, competent)``), or None: a run competent only at its last
    snapshot, or only now and then, has not shown it lasts."""
    ordered = sorted(points)
    for (minutes, competent), (_, next_competent) in zip(ordered, ordered[1:], strict=False):
        if competent and next_competent:
            return minutes
    return None


def time_to_competence(progress: dict[str, np.ndarray]) -> dict[str, float]:
    """Target steps and training minutes until the training rollouts were competent.

    Competent: over the last ``COMPETENCE["window"]`` MPC iterations (the random phase's
    row is skipped), the episode-weighted drop-free fraction and rotation progress are
    at least :data:`COMPETENCE`'s. NaN where never reached; ``end_*`` is the budget used.
    """

    def column(key: str) -> np.ndarray:
        return progress.get(key, np.full(len(progress.get("time/total_timesteps", [])), np.nan))

    steps, minutes = column("time/total_timesteps"), column("time/training_minutes")
    result = {"competence_steps": float("nan"), "competence_minutes": float("nan"),
              "end_steps": float(steps[-1]) if steps.size else float("nan"),
              "end_minutes": float(minutes[-1]) if minutes.size else float("nan")}  # fmt: skip
    episodes = np.nan_to_num(column("rollout/episodes"))[1:]
    drop_free = column("rollout/drop_free_fraction")[1:]
    rotation = column("rollout/rotation_progress")[1:]
    width = COMPETENCE["window"]
    for end in range(width, len(episodes) + 1):
        window = slice(end - width, end)
        weights = episodes[window]
        if weights.sum() <= 0:
            continue
        mean_drop_free = np.average(np.nan_to_num(drop_free[window]), weights=weights)
        mean_rotation = np.average(np.nan_to_num(rotation[window]), weights=weights)
        # a tolerance: 9.6 / 12 is 0.7999999999999999 in floating point
        if (mean_drop_free >= COMPETENCE["drop_free_fraction"] - 1e-9
                and mean_rotation >= COMPETENCE["rotation_progress"] - 1e-9):  # fmt: skip
            result["competence_steps"] = float(steps[end])
            result["competence_minutes"] = float(minutes[end])
            break
    return result


def _number(value: float, digits: int = 0) -> str:
    return "n/a" if not np.isfinite(value) else f"{value:,.{digits}f}"


def competence_lines(table: list[dict[str, Any]]) -> list[str]:
    """The time-to-competence table and the sentence comparing PTL with scratch."""
    threshold = (
        f"drop-free >= {COMPETENCE['drop_free_fraction']} and rotation progress >= "
        f"{COMPETENCE['rotation_progress']} in the training rollouts, episode-weighted over "
        f"a moving window of {COMPETENCE['window']} MPC iterations"
    )
    lines = [
        f"Time to competence ({threshold}); steps and minutes are means over the seeds "
        "that reached it; the budget is what each row used in all:",
        "",
        "| row | seeds competent | target steps | training minutes | budget steps | "
        "budget minutes | minutes per 1000 steps |",
        "|---|---|---|---|---|---|---|",
    ]
    learned = [e for e in table if "competent_seeds" in e]
    for e in learned:
        per_1000 = 1000 * e["end_minutes"] / e["end_steps"] if e["end_steps"] else np.nan
        lines.append(f"| {e['label']} | {e['competent_seeds']}/{e['seeds']} | "
                     f"{_number(e['competence_steps'])} | {_number(e['competence_minutes'], 1)} "
                     f"| {_number(e['end_steps'])} | {_number(e['end_minutes'], 1)} | "
                     f"{_number(per_1000, 2)} |")  # fmt: skip
    by_label = {e["label"]: e for e in learned}
    ptl, scratch = by_label.get("ptl") or by_label.get("ptl, priority"), by_label.get("scratch")
    lines += ["", _competence_sentence(ptl, scratch)]
    return lines


def _competence_sentence(ptl: dict | None, scratch: dict | None) -> str:
    if ptl is None or scratch is None:
        return "(no PTL and scratch rows to compare)"
    ptl_done, scratch_done = ptl["competent_seeds"] > 0, scratch["competent_seeds"] > 0
    if ptl_done and scratch_done:
        steps = scratch["competence_steps"] / ptl["competence_steps"]
        minutes = scratch["competence_minutes"] / ptl["competence_minutes"]
        return (f"PTL reached competence with {steps:.1f}x fewer target steps and "
                f"{minutes:.1f}x less training time than scratch.")  # fmt: skip
    if ptl_done:
        return (f"PTL reached competence ({ptl['competent_seeds']}/{ptl['seeds']} seeds, "
                f"{_number(ptl['competence_steps'])} target steps); scratch did not within "
                f"its {_number(scratch['end_steps'])} steps, so the ratio is at least "
                f"{scratch['end_steps'] / ptl['competence_steps']:.1f}x in steps.")  # fmt: skip
    if scratch_done:
        return "Scratch reached competence within the budget and PTL did not."
    return "Neither PTL nor scratch reached competence within the budget."
