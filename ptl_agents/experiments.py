"""The paper's experiments (Tables I-IV): every (row, seed) cell, resumable, on Ray or locally.

An experiment trains one shared source agent, then runs each row (method,
selection, iterations) over the seeds as independent cells. A cell's folder
holds its run (see :mod:`ptl_agents.runs`) and, once finished, ``cell.json``;
finished cells are never re-run, unfinished ones continue from their last
per-iteration checkpoint. Cells run as Ray tasks when Ray is installed
(``pip install .[ray]``; a local Ray by default, a cluster with ``address``),
otherwise in local processes; one torch thread per cell either way. The finished
cells are summarized into the table's ``NAME.md``, ``.csv``, ``.json`` and curves.

The tables themselves are :mod:`ptl_agents.tables`, one cell
:mod:`ptl_agents.cells`, time to competence :mod:`ptl_agents.competence`.
"""

from __future__ import annotations

import csv
import os
import pathlib
from collections.abc import Callable
from typing import Any

import numpy as np

from ptl_agents import config as cfg
from ptl_agents.cells import (
    DONE_FILE,
    cell_finished,
    cell_folder,
    run_cell,
    run_source,
    source_for,
    write_json,
)
from ptl_agents.competence import competence_lines, task_of
from ptl_agents.evaluation import COLUMNS, format_table
from ptl_agents.run_folders import read_progress
from ptl_agents.tables import (
    EQUAL_ITERATIONS,
    EXPERIMENTS,
    ITERATION_SCALE,
    PAPER_COLUMNS,
    WALL_CLOCK_TASK,
    Experiment,
    Row,
    scaled,
    shipped_source_members,
    source_label,
    wall_clock,
)


def _run_cells_local(tasks: list[tuple], workers: int, on_done: Callable) -> list[dict]:
    from ptl_agents.side_by_side import run_side_by_side

    return run_side_by_side(run_cell, tasks, workers, on_done)


def _run_cells_ray(tasks: list[tuple], workers: int, address: str | None, cpus: float,
                   gpus: float, on_done: Callable) -> list[dict]:  # fmt: skip
    import ray

    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=cpus, num_gpus=gpus)(run_cell)
    pending = [remote.remote(*task) for task in tasks]
    results = []
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        results.append(ray.get(done[0]))
        on_done(results[-1])
    return results


def ray_available() -> bool:
    """Whether Ray can be imported."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def run_experiment(
    name: str,
    config: dict[str, Any],
    output: str | pathlib.Path,
    seeds: int = 5,
    workers: int | None = None,
    address: str | None = None,
    cpus_per_cell: float = 1.0,
    gpus_per_cell: float = 0.0,
    use_ray: bool | None = None,
    rows: list[int] | None = None,
    log: Callable[[str], None] = print,
    progress: bool = False,
    source: str | pathlib.Path | None = None,
    iterations: int | None = None,
) -> list[dict[str, Any]]:
    """Run (or resume) every (row, seed) cell of an experiment and write its table.

    :param name: ``"table1"`` .. ``"table4"``.
    :param config: a resolved config (:func:`ptl_agents.config.resolve`).
    :param output: the experiment's folder.
    :param seeds: seeds per row.
    :param workers: cells at once (default: the free cores).
    :param address: a Ray cluster (default: ``RAY_ADDRESS``, else a local Ray).
    :param cpus_per_cell: Ray CPUs per cell.
    :param gpus_per_cell: Ray GPUs per cell.
    :param use_ray: force Ray on or off (default: Ray if installed).
    :param rows: indices of the rows to run (default: all).
    :param log: where progress lines go.
    :param progress: show a rich progress bar over the cells.
    :param source: transfer from this shipped agent (its name) or run folder instead of
        training the table's source (an equal-budget preset such as ``cpu_transfer``
        takes the shipped agent of the source env by default).
    :param iterations: give every row this many MPC iterations (the same target budget),
        overriding the preset's.
    :return: the table rows.
    """
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; choose one of {sorted(EXPERIMENTS)}")
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    if iterations is not None and iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if iterations is not None and wall_clock(config) is not None:
        raise ValueError(
            f"iterations={iterations} (--iterations) gives every row that many MPC "
            f"iterations, but preset {config['preset']} trains every row for wall minutes: "
            f"change them with minutes=M (and snapshot_minutes=S), or use another preset"
        )
    experiment = EXPERIMENTS[name]
    recipe_task = WALL_CLOCK_TASK.get(config["preset"])
    if recipe_task is not None and recipe_task != task_of(experiment.source_env):
        fitting = [p for p, task in WALL_CLOCK_TASK.items() if task != recipe_task]
        raise ValueError(
            f"preset {config['preset']} is the {recipe_task} recipe; {name} is a "
            f"{task_of(experiment.source_env)} table: use --preset {' or '.join(fitting)}"
        )
    chosen = source_for(experiment, config, source)  # before anything is written
    root = pathlib.Path(output)
    root.mkdir(parents=True, exist_ok=True)
    cfg.save(config, root, command="experiment", experiment=name, seeds=seeds)
    row_ids = list(range(len(experiment.rows))) if rows is None else list(rows)
    from ptl_gym.envs.base import usable_cores

    workers = workers or usable_cores()
    address = address or os.environ.get("RAY_ADDRESS")
    use_ray = ray_available() if use_ray is None else use_ray
    log(f"{name}: {experiment.title}; {len(row_ids)} rows x {seeds} seeds, preset "
        f"{config['preset']}; output {root}")  # fmt: skip
    if chosen is not None:
        shown = source_label(chosen, shipped_source_members(chosen, "ptl"))
        log(f"transferring from {shown} (no source training)")
    elif not (root / "source" / DONE_FILE).exists():
        log(f"training the shared source agent on {experiment.source_env}")
        run_source(experiment, config, root / "source")
    tasks = [(name, r, s, config, str(root), chosen, iterations)
             for r in row_ids for s in range(seeds)]  # fmt: skip
    finished = [t for t in tasks if cell_finished(_task_folder(root, t), config)]
    log(f"{len(finished)} of {len(tasks)} cells already finished; running the rest")

    # rows that map to one cell (table3's two scratch rows at equal budgets) run it once
    todo, folders = [], set()
    for task in tasks:
        if task not in finished and _task_folder(root, task) not in folders:
            todo.append(task)
            folders.add(_task_folder(root, task))
    for task in finished:  # a finished cell of another source or episode count stops it here
        run_cell(*task)
    bar = _progress_bar(len(todo)) if progress and todo else None

    def on_done(result: dict) -> None:
        log(f"cell done: {result['row']} seed {result['seed']}: reward {result['reward']:.1f}, "
            f"drop-free {result['drop_free_fraction']:.2f}")  # fmt: skip
        if bar is not None:
            bar[0].advance(bar[1])

    if bar is not None:
        bar[0].start()
    try:
        _run_todo(todo, use_ray, workers, address, cpus_per_cell, gpus_per_cell, on_done, log)
    finally:
        if bar is not None:
            bar[0].stop()
    # every row's cells, the shared ones included, now finished: read them per row
    results = [run_cell(*t) for t in tasks]
    table = summarize_experiment(experiment, results, row_ids)
    write_experiment(experiment, table, root, config, seeds, iterations)
    protocol = wall_clock(config)
    if protocol is not None:
        log(f"scoring the snapshots on {protocol['episodes']} held-out episodes "
            f"(evaluation seed {protocol['eval_seed']})")  # fmt: skip
        write_time_to_competence(experiment, root, config, tasks, row_ids, workers)
    return table


def write_time_to_competence(
    experiment: Experiment,
    root: pathlib.Path,
    config: dict[str, Any],
    tasks: list[tuple],
    row_ids: list[int],
    workers: int | None = None,
) -> list[dict[str, Any]]:
    """A wall-clock table's snapshots scored on held-out episodes (resumable), and
    ``NAME-competence.md/.json`` and ``NAME-competence.png``: each row's time to
    competence and every point (:mod:`ptl_agents.snapshot_evaluation`)."""
    from ptl_agents.snapshot_evaluation import (
        competence_report,
        competence_summary,
        evaluate_with_pairs,
        plot_points,
    )

    protocol = wall_clock(config)
    cells, labels = [], []
    for task in tasks:
        row = experiment.rows[task[1]]
        if row.label not in labels:
            labels.append(row.label)
        cells.append((row.label, task[2], _task_folder(root, task)))
    row_labels = [experiment.rows[i].label for i in row_ids]
    evaluated, pooled = evaluate_with_pairs(cells, root, protocol["pooled_every"],
                                            experiment.target_env, protocol["episodes"],
                                            protocol["eval_seed"], workers)  # fmt: skip
    pooled_labels = list(dict.fromkeys(label for label, *_ in pooled))
    summary = competence_summary(evaluated, row_labels + pooled_labels)
    title = (f"{experiment.name}: {experiment.title}; preset {config['preset']}, up to "
             f"{protocol['minutes']:g} wall minutes a run")  # fmt: skip
    text = competence_report(title, experiment.target_env, evaluated, summary,
                             protocol["episodes"], protocol["eval_seed"])  # fmt: skip
    stem = f"{experiment.name}-competence"
    (root / f"{stem}.md").write_text(text)
    write_json(root / f"{stem}.json", {"summary": summary, **evaluated})
    plot_points(evaluated, experiment.target_env, root / f"{stem}.png")
    return summary


def _progress_bar(total: int):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    bar = Progress("cells", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    return bar, bar.add_task("cells", total=total)


def _run_todo(
    todo: list[tuple],
    use_ray: bool,
    workers: int,
    address: str | None,
    cpus: float,
    gpus: float,
    on_done: Callable,
    log: Callable,
) -> list[dict]:
    if not todo:
        return []
    if use_ray:
        log(f"running {len(todo)} cells as Ray tasks ({address or 'local Ray'})")
        return _run_cells_ray(todo, workers, address, cpus, gpus, on_done)
    why = "Ray is off" if ray_available() else "Ray is not installed (pip install .[ray])"
    log(f"{why}: running {len(todo)} cells in {workers} local processes")
    return _run_cells_local(todo, workers, on_done)


def _task_folder(root: pathlib.Path, task: tuple) -> pathlib.Path:
    name, row_index, seed, config, _, _, every_row = task
    experiment = EXPERIMENTS[name]
    row = experiment.rows[row_index]
    return cell_folder(root, experiment, row, seed, config["preset"], every_row)


def summarize_experiment(
    experiment: Experiment, results: list[dict[str, Any]], row_ids: list[int]
) -> list[dict[str, Any]]:
    """Mean ± std over seeds per row, time to competence, the hold-pose row, the paper's."""
    table = []
    for index in row_ids:
        row = experiment.rows[index]
        cells = [r for r in results if r["row"] == row.label]
        entry: dict[str, Any] = {"label": row.label, "seeds": len(cells)}
        for column in COLUMNS:
            values = np.array([c[column] for c in cells], dtype=float)
            entry[column] = float(np.mean(values)) if values.size else float("nan")
            entry[f"{column}_std"] = float(np.std(values)) if values.size else float("nan")
        for key in ("competence_steps", "competence_minutes", "end_steps", "end_minutes"):
            values = np.array([c.get(key, np.nan) for c in cells], dtype=float)
            reached = values[np.isfinite(values)]
            entry[key] = float(np.mean(reached)) if reached.size else float("nan")
        entry["episodes"] = float(np.sum([c.get("episodes", np.nan) for c in cells]))
        entry["reward_episode_std"] = float(
            np.mean([c.get("reward_episode_std", np.nan) for c in cells])
        )
        entry["competent_seeds"] = int(
            sum(np.isfinite(c.get("competence_steps", np.nan)) for c in cells)
        )
        entry["paper"] = dict(zip(PAPER_COLUMNS, row.paper, strict=True)) if row.paper else None
        table.append(entry)
    if results:
        hold = dict(results[0]["hold_pose"])
        hold.pop("label", None)
        table.append({**hold, "label": "hold pose (zero action)", "paper": None})
    return table


def table_stem(name: str, every_row: int | None = None) -> str:
    """The file stem of a table's outputs: ``table1``, or ``table1-15it`` with
    ``--iterations 15`` (so a longer budget in the same folder keeps the other)."""
    return name if every_row is None else f"{name}-{every_row}it"


def write_experiment(
    experiment: Experiment,
    table: list[dict[str, Any]],
    root: pathlib.Path,
    config: dict,
    seeds: int | None = None,
    every_row: int | None = None,
) -> None:
    """Write ``NAME.md`` (ours, time to competence, then the paper's), ``NAME.csv``,
    ``NAME.json`` and ``NAME_curves.png`` (per table: tables share an output folder)."""
    preset = config["preset"]
    protocol = wall_clock(config)
    if protocol is not None:
        budget = (f"every row {protocol['minutes']:g} wall minutes; its snapshots are "
                  f"scored in {experiment.name}-competence.md")  # fmt: skip
    elif every_row is not None or preset in EQUAL_ITERATIONS:
        budget = (f"every row {scaled(1, preset, every_row)} MPC iterations (the same target "
                  "budget)")  # fmt: skip
    else:
        budget = f"iterations scaled by {ITERATION_SCALE.get(preset, 1.0)}"
    lines = [f"# {experiment.name}: {experiment.title}", "",
             f"Measured here with preset `{preset}` ({budget}); mean ± std over seeds; "
             f"{config['eval_episodes']} deterministic evaluation episodes per seed.", "",
             format_table(table), "", *competence_lines(table), "",
             "The paper's numbers (its Table, for comparison):", "",
             "| row | reward | score | SR reward (%) | SR score (%) | hours | datapoints |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for entry in table:
        paper = entry.get("paper")
        if paper:
            cells = (entry["label"], *paper.values())
            lines.append("| " + " | ".join(str(v) for v in cells) + " |")
    stem = table_stem(experiment.name, every_row)
    (root / f"{stem}.md").write_text("\n".join(lines) + "\n")
    write_json(root / f"{stem}.json", table)
    with open(root / f"{stem}.csv", "w", newline="") as handle:
        fields = [k for k in table[0] if k != "paper"]
        writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(table)
    _plot_rows(experiment, root, config["preset"], seeds, every_row)


CURVE_PANELS = (("rollout/total_reward_mean", "rollout reward"),
                ("rollout/drop_free_fraction", "drop-free fraction"),
                ("rollout/rotation_progress", "rotation progress"))  # fmt: skip


def _plot_rows(experiment: Experiment, root: pathlib.Path, preset: str,
               seeds: int | None = None, every_row: int | None = None) -> None:  # fmt: skip
    """Training-rollout curves per row, the mean over its seeds, against target steps
    (top) and training minutes (bottom), as the paper's Fig. 4."""
    curves = {}
    for row in experiment.rows:
        first = cell_folder(root, experiment, row, 0, preset, every_row)
        folders = [first.parent / f"seed{s}" for s in range(seeds or 0)]
        if seeds is None:  # every seed there is
            folders = sorted(first.parent.glob("seed*"))
        progress = [read_progress(f) for f in folders if (f / "progress.csv").exists()]
        progress = [p for p in progress if len(p.get("time/total_timesteps", [])) > 0]
        if progress:
            length = min(len(p["time/total_timesteps"]) for p in progress)
            curves[row.label] = {key: np.nanmean([p.get(key, np.full(length, np.nan))[:length]
                                                  for p in progress], axis=0)
                                 for key in ("time/total_timesteps", "time/training_minutes",
                                             *(k for k, _ in CURVE_PANELS))}  # fmt: skip
    if not curves:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(CURVE_PANELS), figsize=(4.6 * len(CURVE_PANELS), 7.2))
    for label, curve in curves.items():
        for axis_row, (x_key, x_label) in enumerate(
            (("time/total_timesteps", "target env steps"),
             ("time/training_minutes", "training minutes (target)"))
        ):  # fmt: skip
            for axis, (key, title) in zip(axes[axis_row], CURVE_PANELS, strict=True):
                axis.plot(curve[x_key], curve[key], marker="o", markersize=3, label=label)
                axis.set_xlabel(x_label)
                axis.set_ylabel(title)
                axis.set_title(f"training rollouts: {title}")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{experiment.name}: {experiment.target_env}, mean over seeds per row")
    fig.tight_layout()
    fig.savefig(root / f"{table_stem(experiment.name, every_row)}_curves.png", dpi=110)
    plt.close(fig)


__all__ = ["EXPERIMENTS", "Experiment", "Row", "run_cell", "run_experiment"]
