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
#: The cpu variants scale as cpu does.
ITERATION_SCALE = {"paper": 1.0, "cpu": 0.1, "cpu_cube": 0.1, "cpu_float32": 0.1, "quick": 0.02,
                   "tiny": 0.01}  # fmt: skip
#: Presets under which every row gets the same MPC iterations, so the same target
#: budget of steps (the paper gives scratch 6x the transfer rows' iterations).
EQUAL_ITERATIONS = {"cpu_transfer": 5}
#: The shipped source agent (:mod:`ptl_agents.pretrained`) a table starts from under
#: an equal-budget preset, instead of training its own source.
SHIPPED_SOURCES = {"PTL-Baoding-Big-v0": "baoding-big"}
#: Time to competence: the training rollouts' drop-free fraction and rotation progress,
#: episode-weighted over a moving window of MPC iterations, must reach these.
COMPETENCE = {"drop_free_fraction": 0.8, "rotation_progress": 0.5, "window": 2}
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


def scaled(iterations: int, preset: str, every_row: int | None = None) -> int:
    """A row's iteration count under a preset (``every_row``: the same for all rows)."""
    if every_row is not None:
        return every_row
    if preset in EQUAL_ITERATIONS:
        return EQUAL_ITERATIONS[preset]
    return max(1, round(iterations * ITERATION_SCALE.get(preset, 1.0)))


def source_for(experiment: Experiment, config: dict[str, Any],
               source: str | pathlib.Path | None = None) -> str | None:  # fmt: skip
    """The source a table transfers from: ``source`` (a shipped agent's name or a run
    folder), else the shipped agent of an equal-budget preset, else None (train one).

    :raises ValueError: the named shipped agent is of another env than the table's source.
    """
    from ptl_agents.pretrained import read_registry

    registry = read_registry()
    if source is None and config["preset"] in EQUAL_ITERATIONS:
        source = SHIPPED_SOURCES.get(experiment.source_env)
        if source is not None and source not in registry:
            raise ValueError(
                f"preset {config['preset']} transfers from the shipped agent {source!r}, "
                f"which this installation does not have (registered: "
                f"{', '.join(sorted(registry)) or 'none'}); pass --source RUN_FOLDER"
            )
    if source is None:
        return None
    if str(source) in registry:
        env_id = registry[str(source)].env_id
        if env_id != experiment.source_env:
            raise ValueError(
                f"shipped agent {source!r} was trained on {env_id}; "
                f"{experiment.name} transfers from {experiment.source_env}"
            )
        return str(source)
    folder = pathlib.Path(source).resolve()  # cells may run in other working directories
    if not (folder / "agent.zip").exists():
        known = ", ".join(sorted(registry)) or "none"
        raise ValueError(f"source {str(source)!r} is neither a shipped agent (registered: "
                         f"{known}) nor a run folder with agent.zip")  # fmt: skip
    from ptl_agents.runs import buffer_file

    if not buffer_file(folder).exists():
        raise ValueError(
            f"source folder {str(source)!r} has agent.zip but no replay buffer "
            f"({buffer_file(folder).name}), which the selection rows need"
        )
    return str(folder)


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


def _budget(config: dict[str, Any], iterations: int) -> int:
    # An upper bound: random rollouts plus full-length 100-step MPC rollouts.
    collection = config["collection"]
    random_steps = collection["n_random_rollouts"] * collection["random_rollout_length"]
    return random_steps + iterations * collection["rollouts_per_iteration"] * 100


def _evaluation_overlay(result: dict[str, Any]) -> dict[str, Any] | None:
    """The evaluation planner's overlay a finished cell recorded (its flat
    ``deterministic_planning`` before the settings groups), or None."""
    if "evaluation_planner" in result:
        return result["evaluation_planner"] or None
    from ptl_agents.settings import regroup

    flat = result.get("deterministic_planning") or None
    return (
        None
        if flat is None
        else regroup({"deterministic_planning": flat}).get("evaluation_planner")
    )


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
    experiment_name: str,
    row_index: int,
    seed: int,
    config: dict[str, Any],
    root: str,
    source: str | None = None,
    every_row: int | None = None,
) -> dict[str, Any]:
    """One (row, seed) cell: transfer, learn the row's iterations, evaluate. Resumable.

    ``source`` is a shipped agent's name or a run folder (see :func:`source_for`);
    None uses the experiment's own ``source/``. Cells are keyed by method, selection
    and iterations, so tables that share a row under one folder share its cells.
    """
    from ptl_agents.runs import read_progress

    experiment = EXPERIMENTS[experiment_name]
    row = experiment.rows[row_index]
    folder = _cell_folder(pathlib.Path(root), experiment, row, seed, config["preset"], every_row)
    source_label = source or str(pathlib.Path(root) / "source")
    if (folder / DONE_FILE).exists():
        result = json.loads((folder / DONE_FILE).read_text())
        finished = (result.get("source", source_label), result.get("episodes"))
        if finished != (source_label, config["eval_episodes"]):
            raise ValueError(
                f"cell {folder} was finished from source {finished[0]} with "
                f"{finished[1]} evaluation episodes; this run asks for {source_label} with "
                f"{config['eval_episodes']}: use another output folder"
            )
        # cells finished before evaluation planning existed were evaluated without it;
        # cells of before the settings groups recorded the flat overlay
        evaluated_with = _evaluation_overlay(result)
        if evaluated_with != (config.get("evaluation_planner") or None):
            raise ValueError(
                f"cell {folder} was evaluated with evaluation_planner={evaluated_with}; "
                f"this run evaluates with {config.get('evaluation_planner') or None}: use "
                f"another output folder"
            )
    else:
        import ptl_gym  # noqa: F401  (a fresh worker process must register the env ids)
        from ptl_agents.pretrained import is_pretrained_name
        from ptl_agents.runs import buffer_file, evaluate_run, pin_one_thread, transfer_run

        pin_one_thread()
        iterations = scaled(row.iterations, config["preset"], every_row)
        run_config = {**config, "seed": seed, "total_timesteps": _budget(config, iterations)}
        if row.method == "finetune":
            # fine-tuning keeps the source's weights: the paper preset's re-initialization
            # (and periodic fresh fits) are for the other rows' own models
            from ptl_agents.settings import TRANSFER_RESETS

            for group, changes in TRANSFER_RESETS.items():
                run_config[group] = {**run_config.get(group, {}), **changes}
        if source is not None and is_pretrained_name(source):
            agent_file, buffer = source, None  # the shipped buffer comes with the name
        else:
            source_folder = pathlib.Path(source or pathlib.Path(root) / "source")
            agent_file = source_folder / "agent.zip"
            buffer = buffer_file(source_folder) if row.selection != "none" else None
        agent = transfer_run(agent_file, experiment.target_env, run_config, folder,
                             method=row.method, selection=row.selection, source_buffer=buffer,
                             iterations=iterations)  # fmt: skip
        rows = evaluate_run(agent, experiment.target_env, folder, config["eval_episodes"],
                            row.label)  # fmt: skip
        result = {
            "seed": seed,
            **rows[0],
            "hold_pose": rows[1],
            "source": source_label,
            "evaluation_planner": config.get("evaluation_planner") or None,
        }
        _write_json(folder / DONE_FILE, result)
    # a shared cell is labelled by the table that reads it
    result["row"] = row.label
    return {**result, **time_to_competence(read_progress(folder))}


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
    experiment = EXPERIMENTS[name]
    chosen = source_for(experiment, config, source)  # before anything is written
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
    if chosen is not None:
        log(f"transferring from {chosen} (no source training)")
    elif not (root / "source" / DONE_FILE).exists():
        log(f"training the shared source agent on {experiment.source_env}")
        run_source(experiment, config, root / "source")
    tasks = [(name, r, s, config, str(root), chosen, iterations)
             for r in row_ids for s in range(seeds)]  # fmt: skip
    finished = [t for t in tasks if (_task_folder(root, t) / DONE_FILE).exists()]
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


def _cell_folder(root: pathlib.Path, experiment: Experiment, row: Row, seed: int,
                 preset: str, every_row: int | None = None) -> pathlib.Path:  # fmt: skip
    # the same target, method, selection and budget is the same cell in any table
    name = f"{row.method}-{row.selection}-{scaled(row.iterations, preset, every_row)}it"
    return root / "cells" / experiment.target_env / name / f"seed{seed}"


def _task_folder(root: pathlib.Path, task: tuple) -> pathlib.Path:
    name, row_index, seed, config, _, _, every_row = task
    experiment = EXPERIMENTS[name]
    row = experiment.rows[row_index]
    return _cell_folder(root, experiment, row, seed, config["preset"], every_row)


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
    import csv

    preset = config["preset"]
    if every_row is not None or preset in EQUAL_ITERATIONS:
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
    _write_json(root / f"{stem}.json", table)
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
    from ptl_agents.runs import read_progress

    curves = {}
    for row in experiment.rows:
        first = _cell_folder(root, experiment, row, 0, preset, every_row)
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
