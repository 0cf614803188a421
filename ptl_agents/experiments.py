"""The paper's experiments (Tables I-IV): every (row, seed) cell, resumable, on Ray or locally.

An experiment trains one shared source agent, then runs each row (method,
selection, iterations) over the seeds as independent cells. A cell's folder
holds its run (see :mod:`ptl_agents.runs`) and, once finished, ``cell.json``;
finished cells are never re-run, unfinished ones continue from their last
per-iteration checkpoint. Cells run as Ray tasks when Ray is installed
(``pip install .[ray]``; a local Ray by default, a cluster with ``address``),
otherwise in local processes; one torch thread per cell either way.
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ptl_agents import config as cfg
from ptl_agents.evaluation import COLUMNS, format_table

#: Iterations of the paper's rows are multiplied by this per preset (at least 1).
ITERATION_SCALE = {"paper": 1.0, "cpu": 0.1, "quick": 0.02, "tiny": 0.01}
DONE_FILE = "cell.json"
PAPER_COLUMNS = ("reward", "score", "sr_reward_pct", "sr_score_pct", "hours", "datapoints")


@dataclass(frozen=True)
class Row:
    """One row of a table: how the target model is built and trained, and the paper's numbers."""

    label: str
    method: str
    selection: str
    iterations: int
    #: The paper's reward, score, SR_reward (%), SR_score (%), hours, datapoints.
    paper: tuple[str, str, float, float, float, int] | None = None


@dataclass(frozen=True)
class Experiment:
    """A table: the source task, the target task, the rows."""

    name: str
    title: str
    source_env: str
    target_env: str
    source_iterations: int
    rows: tuple[Row, ...] = field(default_factory=tuple)


BAODING_BIG, BAODING_SMALL = "PTL-Baoding-Big-v0", "PTL-Baoding-Small-v0"
EXPERIMENTS: dict[str, Experiment] = {
    "table1": Experiment("table1", "Baoding: two big balls to two small balls", BAODING_BIG,
                         BAODING_SMALL, 560, (
        Row("scratch", "scratch", "none", 300, ("-124.883 ± 65.948", "-0.062 ± 0.002", 76.7, 3.0, 31, 914034)),  # noqa: E501
        Row("finetune (no source data)", "finetune", "none", 50, ("-142.851 ± 30.345", "-0.064 ± 0.005", 73.3, 7.0, 2.7, 285046)),  # noqa: E501
        Row("finetune", "finetune", "priority", 50, ("-29.553 ± 5.078", "-0.023 ± 0.001", 95.0, 61.5, 3.5, 177664)),  # noqa: E501
        Row("pnn", "pnn", "priority", 50, ("-9.800 ± 6.112", "-0.015 ± 0.005", 98.8, 82.0, 4.4, 389001)),  # noqa: E501
        Row("pnn_v1", "pnn_v1", "priority", 50, ("-15.822 ± 10.152", "-0.013 ± 0.003", 97.6, 86.8, 4.1, 395945)),  # noqa: E501
        Row("ptl", "ptl", "priority", 50, ("-7.456 ± 2.035", "-0.010 ± 0.001", 99.2, 92.8, 4.7, 189797)),  # noqa: E501
    )),
    "table2": Experiment("table2", "Baoding: two big balls to one big and one small ball",
                         BAODING_BIG, "PTL-Baoding-BigSmall-v0", 560, (
        Row("scratch", "scratch", "none", 300, ("-117.527", "-0.064", 78.0, 1.0, 10, 747097)),
        Row("finetune", "finetune", "priority", 100, ("-61.926 ± 41.780", "-0.027 ± 0.006", 88.6, 64.8, 3.1, 735030)),  # noqa: E501
        Row("ptl", "ptl", "priority", 100, ("-31.160 ± 16.227", "-0.024 ± 0.005", 94.6, 65.8, 3.0, 751592)),  # noqa: E501
    )),
    "table3": Experiment("table3", "Cube: big cube to small cube", "PTL-Cube-Big-v0",
                         "PTL-Cube-Small-v0", 590, (
        Row("scratch 300", "scratch", "none", 300, ("-315.633 ± 47.151", "-0.390 ± 0.034", 68.6, 69.0, 6.5, 623944)),  # noqa: E501
        Row("scratch 600", "scratch", "none", 600, ("-290.449 ± 29.549", "-0.317 ± 0.029", 76.2, 76.0, 19.3, 1266063)),  # noqa: E501
        Row("finetune", "finetune", "priority", 100, ("-327.020 ± 45.184", "-0.388 ± 0.049", 71.6, 69.4, 9, 935888)),  # noqa: E501
        Row("ptl (no source data)", "ptl", "none", 100, ("-281.960 ± 31.900", "-0.291 ± 0.036", 78.0, 78.0, 19.3, 613799)),  # noqa: E501
        Row("ptl", "ptl", "priority", 100, ("-273.641 ± 30.018", "-0.301 ± 0.060", 78.2, 77.8, 12.5, 1286745)),  # noqa: E501
    )),
    "table4": Experiment("table4", "Selection ablation, Baoding big to small balls",
                         BAODING_BIG, BAODING_SMALL, 560, (
        Row("finetune, none", "finetune", "none", 50, ("-142.851 ± 30.345", "-0.064 ± 0.005", 73.3, 7.0, 2.7, 285046)),  # noqa: E501
        Row("finetune, uniform", "finetune", "uniform", 50, ("-36.260 ± 18.789", "-0.019 ± 0.003", 93.6, 73.8, 3.5, 175366)),  # noqa: E501
        Row("finetune, priority", "finetune", "priority", 50, ("-29.553 ± 5.078", "-0.023 ± 0.001", 95.0, 61.5, 3.5, 177664)),  # noqa: E501
        Row("ptl, none", "ptl", "none", 50, ("-17.819 ± 4.456", "-0.019 ± 0.006", 97.25, 73.5, 20.3, 624110)),  # noqa: E501
        Row("ptl, uniform", "ptl", "uniform", 50, ("-26.043 ± 17.233", "-0.014 ± 0.003", 95.0, 85.0, 4.3, 185982)),  # noqa: E501
        Row("ptl, priority", "ptl", "priority", 50, ("-7.456 ± 2.035", "-0.010 ± 0.001", 99.2, 92.8, 4.7, 189797)),  # noqa: E501
    )),
}  # fmt: skip


def scaled(iterations: int, preset: str) -> int:
    """A row's iteration count under a preset."""
    return max(1, round(iterations * ITERATION_SCALE.get(preset, 1.0)))


def slug(label: str) -> str:
    """A folder name for a row label."""
    return "".join(c if c.isalnum() else "_" for c in label).strip("_")


def _budget(config: dict[str, Any], iterations: int) -> int:
    # An upper bound: random rollouts plus full-length 100-step MPC rollouts.
    random_steps = config["n_random_rollouts"] * config["random_rollout_length"]
    return random_steps + iterations * config["rollouts_per_iteration"] * 100


def _write_json(path: pathlib.Path, data: Any) -> None:
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(json.dumps(data, indent=2))
    os.replace(temporary, path)


def run_source(experiment: Experiment, config: dict[str, Any], folder: pathlib.Path) -> None:
    """Train the table's shared source agent once (resumable)."""
    import ptl_gym  # noqa: F401  (registers the env ids)
    from ptl_agents.runs import train_run

    if (folder / DONE_FILE).exists():
        return
    iterations = scaled(experiment.source_iterations, config["preset"])
    run_config = {**config, "seed": 0, "total_timesteps": _budget(config, iterations)}
    agent = train_run(experiment.source_env, run_config, folder, iterations=iterations)
    _write_json(folder / DONE_FILE, {"iterations": agent.n_trainings - 1,
                                     "timesteps": agent.num_timesteps})  # fmt: skip


def run_cell(
    experiment_name: str, row_index: int, seed: int, config: dict[str, Any], root: str
) -> dict[str, Any]:
    """One (row, seed) cell: transfer, learn the row's iterations, evaluate. Resumable."""
    experiment = EXPERIMENTS[experiment_name]
    row = experiment.rows[row_index]
    folder = _cell_folder(pathlib.Path(root), row, seed)
    if (folder / DONE_FILE).exists():
        return json.loads((folder / DONE_FILE).read_text())

    import ptl_gym  # noqa: F401  (a fresh worker process must register the env ids)
    from ptl_agents.runs import buffer_file, evaluate_run, pin_one_thread, transfer_run

    pin_one_thread()
    source = pathlib.Path(root) / "source"
    iterations = scaled(row.iterations, config["preset"])
    run_config = {**config, "seed": seed, "total_timesteps": _budget(config, iterations)}
    buffer = buffer_file(source) if row.selection != "none" else None
    agent = transfer_run(source / "agent.zip", experiment.target_env, run_config, folder,
                         method=row.method, selection=row.selection, source_buffer=buffer,
                         iterations=iterations)  # fmt: skip
    rows = evaluate_run(agent, experiment.target_env, folder, config["eval_episodes"], row.label)
    result = {"row": row.label, "seed": seed, **rows[0], "hold_pose": rows[1]}
    _write_json(folder / DONE_FILE, result)
    return result


def _run_cells_local(tasks: list[tuple], workers: int, on_done: Callable) -> list[dict]:
    from ptl_agents.runs import run_side_by_side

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
    :return: the table rows.
    """
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; choose one of {sorted(EXPERIMENTS)}")
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    experiment = EXPERIMENTS[name]
    root = pathlib.Path(output)
    root.mkdir(parents=True, exist_ok=True)
    cfg.save(config, root, command="experiment", experiment=name, seeds=seeds)
    row_ids = list(range(len(experiment.rows))) if rows is None else list(rows)
    from ptl_agents.runs import usable_cores

    workers = workers or usable_cores()
    address = address or os.environ.get("RAY_ADDRESS")
    use_ray = ray_available() if use_ray is None else use_ray
    log(f"{name}: {experiment.title}; {len(row_ids)} rows x {seeds} seeds, preset "
        f"{config['preset']}; output {root}")  # fmt: skip
    if not (root / "source" / DONE_FILE).exists():
        log(f"training the shared source agent on {experiment.source_env}")
        run_source(experiment, config, root / "source")
    tasks = [(name, r, s, config, str(root)) for r in row_ids for s in range(seeds)]
    finished = [t for t in tasks if _cell_done(root, experiment, t)]
    log(f"{len(finished)} of {len(tasks)} cells already finished; running the rest")

    todo = [t for t in tasks if t not in finished]
    results = [run_cell(*t) for t in finished]
    bar = _progress_bar(len(todo)) if progress and todo else None

    def on_done(result: dict) -> None:
        log(f"cell done: {result['row']} seed {result['seed']}: reward {result['reward']:.1f}, "
            f"drop-free {result['drop_free_fraction']:.2f}")  # fmt: skip
        if bar is not None:
            bar[0].advance(bar[1])

    if bar is not None:
        bar[0].start()
    try:
        results += _run_todo(todo, use_ray, workers, address, cpus_per_cell, gpus_per_cell,
                             on_done, log)  # fmt: skip
    finally:
        if bar is not None:
            bar[0].stop()
    table = summarize_experiment(experiment, results, row_ids)
    write_experiment(experiment, table, root, config)
    return table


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


def _cell_folder(root: pathlib.Path, row: Row, seed: int) -> pathlib.Path:
    return root / "cells" / slug(row.label) / f"seed{seed}"


def _cell_done(root: pathlib.Path, experiment: Experiment, task: tuple) -> bool:
    _, row_index, seed, _, _ = task
    return (_cell_folder(root, experiment.rows[row_index], seed) / DONE_FILE).exists()


def summarize_experiment(
    experiment: Experiment, results: list[dict[str, Any]], row_ids: list[int]
) -> list[dict[str, Any]]:
    """Mean ± std over seeds per row, the hold-pose row, and the paper's numbers."""
    table = []
    for index in row_ids:
        row = experiment.rows[index]
        cells = [r for r in results if r["row"] == row.label]
        entry: dict[str, Any] = {"label": row.label, "seeds": len(cells)}
        for column in COLUMNS:
            values = np.array([c[column] for c in cells], dtype=float)
            entry[column] = float(np.mean(values)) if values.size else float("nan")
            entry[f"{column}_std"] = float(np.std(values)) if values.size else float("nan")
        entry["paper"] = dict(zip(PAPER_COLUMNS, row.paper, strict=True)) if row.paper else None
        table.append(entry)
    if results:
        hold = dict(results[0]["hold_pose"])
        hold.pop("label", None)
        table.append({**hold, "label": "hold pose (zero action)", "paper": None})
    return table


def write_experiment(
    experiment: Experiment, table: list[dict[str, Any]], root: pathlib.Path, config: dict
) -> None:
    """Write ``table.md`` (ours, then the paper's, labelled), ``table.csv``, ``table.json``."""
    import csv

    lines = [f"# {experiment.name}: {experiment.title}", "",
             f"Measured here with preset `{config['preset']}` (iterations scaled by "
             f"{ITERATION_SCALE.get(config['preset'], 1.0)}); mean ± std over seeds.", "",
             format_table(table), "", "The paper's numbers (its Table, for comparison):", "",
             "| row | reward | score | SR reward (%) | SR score (%) | hours | datapoints |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for entry in table:
        paper = entry.get("paper")
        if paper:
            cells = (entry["label"], *paper.values())
            lines.append("| " + " | ".join(str(v) for v in cells) + " |")
    (root / "table.md").write_text("\n".join(lines) + "\n")
    _write_json(root / "table.json", table)
    with open(root / "table.csv", "w", newline="") as handle:
        fields = [k for k in table[0] if k != "paper"]
        writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(table)
    _plot_rows(experiment, root)


def _plot_rows(experiment: Experiment, root: pathlib.Path) -> None:
    from ptl_agents.runs import plot_curves

    runs = {}
    for row in experiment.rows:
        seed0 = _cell_folder(root, row, 0)
        if (seed0 / "progress.csv").exists():
            runs[row.label] = seed0
    if runs:
        plot_curves(runs, root / "curves.png")


__all__ = ["EXPERIMENTS", "Experiment", "Row", "run_cell", "run_experiment"]
