"""A wall-clock table's snapshots scored afterwards, and each row's time to competence.

Under a wall-clock preset (:data:`~ptl_agents.tables.WALL_CLOCK_PROTOCOL`) every cell
trains for its minutes and keeps a copy of its agent every ``snapshot_minutes``
(``snapshots/min<M>.zip``). Here each copy is evaluated on held-out episodes with the
agent's evaluation planner, beside the hold pose on the same episodes, so the
evaluation's time is not in the run's minutes; a finished evaluation is kept beside
its snapshot (``min<M>.eval-<seed>x<episodes>.json``) and never repeated. A row's
time to competence is the first snapshot that is competent while the next is too
(:func:`~ptl_agents.competence.lasting_competence`). With two or more seeds a row's
seeds are also pooled in pairs (:func:`pooled_cells`), each pair's agents merged as
``ptl train --seeds 2 --merge`` merges them, and scored as a row of their own: every
few snapshots, and the snapshots between where its time to competence depends on them
(:func:`refine_pooled`).
"""

from __future__ import annotations

import itertools
import json
import pathlib
import re
from collections.abc import Mapping, Sequence
from typing import Any

from ptl_agents.cells import write_json
from ptl_agents.competence import HELD_OUT_COMPETENCE, is_competent, lasting_competence, task_of
from ptl_agents.run_callbacks import snapshot_files

#: Colour and line style of each extra level in :func:`plot_points`, in order.
LEVEL_STYLES = (("black", ":"), ("tab:purple", "-."), ("tab:brown", "-."), ("tab:olive", ":"))


def evaluation_file(snapshot: pathlib.Path, eval_seed: int, episodes: int) -> pathlib.Path:
    """Where a snapshot's evaluation on ``episodes`` episodes of ``eval_seed`` is kept."""
    return snapshot.with_name(f"{snapshot.stem}.eval-{eval_seed}x{episodes}.json")


def evaluate_snapshot(snapshot: str, env_id: str, episodes: int, eval_seed: int) -> dict[str, Any]:
    """One snapshot's evaluation row (read back if done before). Runs in a worker."""
    import ptl_gym  # noqa: F401  (a fresh worker process must register the env ids)
    from ptl_agents.evaluation import evaluate_agents
    from ptl_agents.side_by_side import pin_one_thread

    path = pathlib.Path(snapshot)
    done = evaluation_file(path, eval_seed, episodes)
    if done.exists():
        return json.loads(done.read_text())
    pin_one_thread()
    row = evaluate_agents([path], env_id, episodes, eval_seed, label=path.stem,
                          include_hold_pose=False)[0]  # fmt: skip
    write_json(done, row)
    return row


def evaluate_cells(
    cells: Sequence[tuple[str, int, pathlib.Path]],
    env_id: str,
    episodes: int,
    eval_seed: int,
    workers: int | None = None,
    hold: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Every snapshot of every ``(row label, seed, cell folder)``, side by side.

    :param hold: the hold pose's row on these episodes, if scored before (a caller that
        scores again and again passes the first call's ``"hold"``).
    :return: ``{"hold": the hold pose's row, "points": [{"row", "seed", "minutes",
        "competent", **evaluation row}, ...]}`` in order of row, seed and minutes.
    """
    from ptl_agents.evaluation import hold_pose_row
    from ptl_agents.side_by_side import run_side_by_side

    snapshots = [(label, seed, minutes, path) for label, seed, folder in cells
                 for minutes, path in snapshot_files(folder)]  # fmt: skip
    # once each: rows that share a cell (table3's scratch rows) share its snapshots
    paths = dict.fromkeys(path for *_, path in snapshots
                          if not evaluation_file(path, eval_seed, episodes).exists())  # fmt: skip
    todo = [(str(path), env_id, episodes, eval_seed) for path in paths]
    if todo:
        run_side_by_side(evaluate_snapshot, todo, workers)
    hold = hold or hold_pose_row(env_id, episodes, eval_seed)
    points = []
    for label, seed, minutes, path in snapshots:
        row = json.loads(evaluation_file(path, eval_seed, episodes).read_text())
        points.append({**row, "row": label, "seed": seed, "minutes": minutes,
                       "competent": is_competent(row, hold, env_id)})  # fmt: skip
    return {"hold": hold, "points": points}


#: The label of a row's pooled pairs of seeds (:func:`pooled_cells`).
POOLED_SUFFIX = ", pooled"


def _pairs(
    cells: Sequence[tuple[str, int, pathlib.Path]], root: pathlib.Path
) -> list[tuple[str, str, pathlib.Path, pathlib.Path, pathlib.Path]]:
    """Each row's seeds in pairs, in seed order (the first two, the next two, ...):
    ``(row label, "<a>+<b>", seed a's folder, seed b's folder, the pair's folder)``."""
    seeds_of: dict[str, list[tuple[int, pathlib.Path]]] = {}
    for label, seed, folder in cells:
        if (seed, folder) not in seeds_of.setdefault(label, []):
            seeds_of[label].append((seed, folder))
    pairs = []
    for label, seeds in seeds_of.items():
        seeds.sort()
        for (a, first), (b, second) in zip(seeds[::2], seeds[1::2], strict=False):
            folder = root / "pooled" / re.sub(r"\W+", "_", label).strip("_") / f"seed{a}+{b}"
            pairs.append((label, f"{a}+{b}", first, second, folder))
    return pairs


def _merge_pair(
    first: pathlib.Path, second: pathlib.Path, folder: pathlib.Path, minutes: Sequence[float]
) -> int:
    """Merge the two runs' snapshots of each of ``minutes`` into ``folder/snapshots/``
    once; returns how many were merged now."""
    from ptl_agents.checkpoints import merge_agents

    mine, theirs = dict(snapshot_files(first)), dict(snapshot_files(second))
    merged_now = 0
    for minutes_in in minutes:
        merged = folder / "snapshots" / mine[minutes_in].name
        if not merged.exists():
            merge_agents([mine[minutes_in], theirs[minutes_in]], device="cpu").save(merged)
            merged_now += 1
    return merged_now


def _shared_minutes(first: pathlib.Path, second: pathlib.Path) -> list[float]:
    return sorted({m for m, _ in snapshot_files(first)} & {m for m, _ in snapshot_files(second)})


def pooled_cells(
    cells: Sequence[tuple[str, int, pathlib.Path]], root: pathlib.Path, every: int
) -> list[tuple[str, str, pathlib.Path]]:
    """Each row's seeds in pairs (in seed order: the first two, the next two, ...) as
    cells of their own: at every ``every``-th snapshot minute that both seeds have, the
    two snapshots merged (:func:`~ptl_agents.checkpoints.merge_agents`) into
    ``root/pooled/<row>/seed<a>+<b>/snapshots/`` (written once; a resumed table keeps
    them). Two runs of N minutes on one core each are N wall minutes of both cores.
    :func:`refine_pooled` adds the minutes between that a time to competence needs.

    :return: ``(row label + ", pooled", "<a>+<b>", folder)`` per pair, in row order.
    """
    if every < 1:
        raise ValueError(f"every must be >= 1 (a snapshot minute in every), got {every}")
    pooled = []
    for label, pair, first, second, folder in _pairs(cells, root):
        _merge_pair(first, second, folder, _shared_minutes(first, second)[every - 1 :: every])
        pooled.append((label + POOLED_SUFFIX, pair, folder))
    return pooled


def minutes_to_score(minutes: Sequence[float], known: Mapping[float, bool]) -> list[float]:
    """The snapshot minutes still to score before the lasting competence over all of
    ``minutes`` is decided (:func:`~ptl_agents.competence.lasting_competence`: the first
    competent snapshot whose next one is competent too), given whether the ``known`` ones
    are competent; empty once decided. A snapshot whose next is not competent cannot be
    the answer, so a coarse scoring leaves few to score."""
    ordered = sorted(minutes)
    for now, then in zip(ordered, ordered[1:], strict=False):
        competent_now, competent_then = known.get(now), known.get(then)
        if False in (competent_now, competent_then):  # == False: numpy's bools too
            continue
        if competent_now and competent_then:
            return []
        return [m for m, competent in ((now, competent_now), (then, competent_then))
                if competent is None]  # fmt: skip
    return []


def refine_pooled(
    cells: Sequence[tuple[str, int, pathlib.Path]], root: pathlib.Path, evaluated: dict[str, Any]
) -> int:
    """Merge, for each pair of :func:`pooled_cells`, the snapshots its time to
    competence at the runs' own snapshot spacing still depends on
    (:func:`minutes_to_score`, given the pooled points of ``evaluated``, as
    :func:`evaluate_cells` returns them); returns how many were merged. Score and call
    again until it returns 0: then each pooled row's time to competence is what scoring
    every shared minute would give."""
    merged = 0
    for label, pair, first, second, folder in _pairs(cells, root):
        known = {p["minutes"]: p["competent"] for p in evaluated["points"]
                 if p["row"] == label + POOLED_SUFFIX and p["seed"] == pair}  # fmt: skip
        needed = minutes_to_score(_shared_minutes(first, second), known)
        merged += _merge_pair(first, second, folder, needed)
    return merged


def evaluate_with_pairs(
    cells: Sequence[tuple[str, int, pathlib.Path]], root: pathlib.Path, every: int,
    env_id: str, episodes: int, eval_seed: int, workers: int | None = None,
) -> tuple[dict[str, Any], list[tuple[str, str, pathlib.Path]]]:  # fmt: skip
    """:func:`evaluate_cells` of ``cells`` and of their pooled pairs (:func:`pooled_cells`
    every ``every``-th snapshot, refined by :func:`refine_pooled`; 0: no pairs), the
    pairs first: they are the protocol's answer, the single seeds its spread.

    :return: the evaluation of all of them, and the pooled cells.
    """
    pooled = pooled_cells(cells, root, every) if every else []
    hold = None
    if pooled:
        evaluated = evaluate_cells(pooled, env_id, episodes, eval_seed, workers)
        hold = evaluated["hold"]
        while refine_pooled(cells, root, evaluated):
            evaluated = evaluate_cells(pooled, env_id, episodes, eval_seed, workers, hold)
    return evaluate_cells(cells + pooled, env_id, episodes, eval_seed, workers, hold), pooled


def competence_summary(evaluated: dict[str, Any], rows: Sequence[str]) -> list[dict[str, Any]]:
    """Per row: each seed's time to competence (minutes, target steps) and the mean."""
    summary = []
    for label in rows:
        mine = [p for p in evaluated["points"] if p["row"] == label]
        seeds = sorted({p["seed"] for p in mine})
        reached = []
        for seed in seeds:
            points = sorted((p for p in mine if p["seed"] == seed), key=lambda p: p["minutes"])
            minutes = lasting_competence([(p["minutes"], p["competent"]) for p in points])
            steps = next((p["datapoints"] for p in points if p["minutes"] == minutes), None)
            reached.append({"seed": seed, "minutes": minutes, "steps": steps})
        done = [r for r in reached if r["minutes"] is not None]
        summary.append({
            "row": label,
            "seeds": len(seeds),
            "competent_seeds": len(done),
            "per_seed": reached,
            "minutes": sum(r["minutes"] for r in done) / len(done) if done else None,
            "steps": sum(r["steps"] for r in done) / len(done) if done else None,
        })  # fmt: skip
    return summary


def competence_report(
    title: str, env_id: str, evaluated: dict[str, Any], summary: list[dict[str, Any]],
    episodes: int, eval_seed: int,
) -> str:  # fmt: skip
    """The Markdown of a wall-clock table: time to competence per row, then every point."""
    bar = HELD_OUT_COMPETENCE[task_of(env_id)]
    bar_text = ", ".join(f"{k} >= {v}" for k, v in bar.items())
    lines = [f"# {title}", "",
             f"Snapshots evaluated afterwards on {episodes} held-out episodes of {env_id} "
             f"(evaluation seed {eval_seed}) with each agent's evaluation planner. Competent: "
             f"{bar_text} and a mean reward above the hold pose's; time to competence: the "
             "first competent snapshot whose next one is competent too.", "",
             "| row | seeds competent | minutes (mean) | target steps (mean) | per seed |",
             "|---|---|---|---|---|"]  # fmt: skip
    for entry in summary:
        per_seed = "; ".join(
            f"seed {r['seed']}: " + ("not reached" if r["minutes"] is None else
                                     f"{r['minutes']:g} min, {r['steps']:,.0f} steps")
            for r in entry["per_seed"])  # fmt: skip
        minutes = "n/a" if entry["minutes"] is None else f"{entry['minutes']:g}"
        steps = "n/a" if entry["steps"] is None else f"{entry['steps']:,.0f}"
        lines.append(f"| {entry['row']} | {entry['competent_seeds']}/{entry['seeds']} | "
                     f"{minutes} | {steps} | {per_seed} |")  # fmt: skip
    by_row = {e["row"]: e for e in summary}
    for suffix, which in (("", ""), (POOLED_SUFFIX, "Pooled, ")):
        ptl, scratch = by_row.get("ptl" + suffix), by_row.get("scratch" + suffix)
        if ptl and scratch and ptl["minutes"] and scratch["minutes"]:
            time, data = ptl["minutes"] / scratch["minutes"], ptl["steps"] / scratch["steps"]
            lines += ["", f"{which}PTL needs {time:.2f} times the wall minutes of scratch to "
                          f"competence and {data:.2f} times its target steps."]  # fmt: skip
    hold = evaluated["hold"]
    lines += ["", "| row | seed | minutes | target steps | reward | mean final score | "
              "SR(score) | drop-free | rotation | competent |",
              "|---|---|---|---|---|---|---|---|---|---|",
              f"| hold pose | | 0 | 0 | {hold['reward']:.1f} | {hold['mean_final_score']:.3f} | "
              f"{hold['success_rate_score']:.2f} | {hold['drop_free_fraction']:.2f} | "
              f"{hold['rotation_progress']:.2f} | |"]  # fmt: skip
    for p in evaluated["points"]:
        lines.append(f"| {p['row']} | {p['seed']} | {p['minutes']:g} | {p['datapoints']:,.0f} | "
                     f"{p['reward']:.1f} | {p['mean_final_score']:.3f} | "
                     f"{p['success_rate_score']:.2f} | {p['drop_free_fraction']:.2f} | "
                     f"{p['rotation_progress']:.2f} | {p['competent']} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def plot_points(
    evaluated: dict[str, Any], env_id: str, path: pathlib.Path,
    levels: Mapping[str, Mapping[str, float]] | None = None,
) -> None:  # fmt: skip
    """Drop-free, the task's progress measure and reward against wall minutes (top) and
    target steps (bottom), one line per (row, seed), the hold pose dashed (Fig. 4).

    :param levels: more agents drawn as levels, by label (the source zero-shot, the
        simulator as the model): each a row with the panels' keys.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    progress = "success_rate_score" if task_of(env_id) == "cube" else "rotation_progress"
    panels = (("drop_free_fraction", "drop-free fraction"), (progress, progress.replace("_", " ")),
              ("reward", "mean reward"))  # fmt: skip
    fig, axes = plt.subplots(2, len(panels), figsize=(4.6 * len(panels), 7.2), squeeze=False)
    lines: dict[tuple[str, int], list[dict]] = {}
    for point in evaluated["points"]:
        lines.setdefault((point["row"], point["seed"]), []).append(point)
    for (label, seed), points in sorted(lines.items()):
        for axis_row, x_key in enumerate(("minutes", "datapoints")):
            for axis, (key, title) in zip(axes[axis_row], panels, strict=True):
                axis.plot([p[x_key] for p in points], [p[key] for p in points], marker="o",
                          markersize=3, label=f"{label} seed {seed}")  # fmt: skip
                axis.set_xlabel("wall minutes of the run" if x_key == "minutes" else "target steps")
                axis.set_ylabel(title)
    for axis_row in axes:
        for axis, (key, _) in zip(axis_row, panels, strict=True):
            axis.axhline(evaluated["hold"][key], color="grey", linestyle="--", label="hold pose")
            for (label, row), style in zip((levels or {}).items(), itertools.cycle(LEVEL_STYLES)):
                if key in row:
                    axis.axhline(row[key], color=style[0], linestyle=style[1], label=label)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{env_id}: snapshots on held-out episodes")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
