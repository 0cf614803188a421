"""One cell of a table: a (row, seed) run in its own folder, resumable; and the source.

A cell's folder (:func:`cell_folder`) is keyed by target, method, selection and
iterations, so tables that share a row under one folder share its cells. It holds the
cell's run (see :mod:`ptl_agents.runs`) and, once finished, ``cell.json``
(:data:`DONE_FILE`): a finished cell is read, never re-run, and refuses a run that asks
for another source, evaluation episode count or evaluation planner; an unfinished one
continues from its last per-iteration checkpoint, and so does a wall-clock cell asked
for more minutes than it trained (:func:`cell_finished`). :func:`source_for` and
:func:`run_source` give the source agent the cells transfer from.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any

import yaml

from ptl_agents.competence import time_to_competence
from ptl_agents.pretrained import is_pretrained_name, read_registry
from ptl_agents.run_folders import BUFFER_FILE, CONFIG_FILE, buffer_file, read_progress
from ptl_agents.settings import TRANSFER_RESETS, regroup
from ptl_agents.tables import (
    EQUAL_ITERATIONS,
    EXPERIMENTS,
    SHIPPED_SOURCES,
    WALL_CLOCK_PROTOCOL,
    Experiment,
    Row,
    scaled,
    shipped_source_members,
    source_label,
    wall_clock,
)

#: A cell's result, written once it is evaluated: its presence marks the cell finished.
DONE_FILE = "cell.json"


def source_for(experiment: Experiment, config: dict[str, Any],
               source: str | pathlib.Path | None = None) -> str | None:  # fmt: skip
    """The source a table transfers from: ``source`` (a shipped agent's name or a run
    folder), else the shipped agent of an equal-budget preset, else None (train one).

    :raises ValueError: the named shipped agent is of another env than the table's source.
    """
    registry = read_registry()
    if source is None and (config["preset"] in EQUAL_ITERATIONS
                           or config["preset"] in WALL_CLOCK_PROTOCOL):  # fmt: skip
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
    if buffer_file(folder) is None:
        raise ValueError(
            f"source folder {str(source)!r} has agent.zip but no replay buffer "
            f"({BUFFER_FILE}), which the selection rows need"
        )
    return str(folder)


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
    flat = result.get("deterministic_planning") or None
    return (
        None
        if flat is None
        else regroup({"deterministic_planning": flat}).get("evaluation_planner")
    )


def cell_finished(folder: pathlib.Path, config: dict[str, Any]) -> bool:
    """Whether the cell in ``folder`` is finished for ``config``: it has ``cell.json``
    and, under a wall-clock protocol, trained for the protocol's minutes (a cell of
    fewer minutes is continued to the new ones)."""
    done = folder / DONE_FILE
    if not done.exists():
        return False
    protocol = wall_clock(config)
    if protocol is None:
        return True
    minutes = json.loads(done.read_text()).get("minutes")
    if minutes is None:  # finished before cell.json recorded them: the run's own
        minutes = (yaml.safe_load((folder / CONFIG_FILE).read_text()) or {}).get("minutes")
    return minutes is not None and float(minutes) >= float(protocol["minutes"])


def write_json(path: pathlib.Path, data: Any) -> None:
    """``data`` as indented JSON at ``path``, through a temporary file replaced into place,
    so that a reader never finds half a ``cell.json`` or table; the temporary file is
    this process's, so two processes writing one file (tables sharing a cell) do not
    move each other's half-written one into place."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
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
    write_json(folder / DONE_FILE, {"iterations": agent.n_trainings - 1,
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
    experiment = EXPERIMENTS[experiment_name]
    row = experiment.rows[row_index]
    folder = cell_folder(pathlib.Path(root), experiment, row, seed, config["preset"], every_row)
    # scratch builds its own network: its cells stay those of the whole source
    members = shipped_source_members(source, row.method)
    label = source_label(source or str(pathlib.Path(root) / "source"), members)
    protocol = wall_clock(config)
    if cell_finished(folder, config):
        result = json.loads((folder / DONE_FILE).read_text())
        finished = (result.get("source", label), result.get("episodes"))
        if finished != (label, config["eval_episodes"]):
            raise ValueError(
                f"cell {folder} was finished from source {finished[0]} with "
                f"{finished[1]} evaluation episodes; this run asks for {label} with "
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
        from ptl_agents.runs import evaluate_run, transfer_run
        from ptl_agents.side_by_side import pin_one_thread

        pin_one_thread()
        if protocol is None:
            iterations: int | None = scaled(row.iterations, config["preset"], every_row)
            run_config = {**config, "seed": seed, "total_timesteps": _budget(config, iterations)}
        else:  # the run's minutes end it; its snapshots are scored afterwards
            iterations = None
            run_config = {**config, "seed": seed, "minutes": protocol["minutes"],
                          "snapshot_minutes": protocol["snapshot_minutes"]}  # fmt: skip
        if row.method == "finetune":
            # fine-tuning keeps the source's weights: the paper preset's re-initialization
            # (and periodic fresh fits) are for the other rows' own models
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
                             iterations=iterations, source_members=members)  # fmt: skip
        rows = evaluate_run(agent, experiment.target_env, folder, config["eval_episodes"],
                            row.label)  # fmt: skip
        result = {
            "seed": seed,
            **rows[0],
            "hold_pose": rows[1],
            "source": label,
            "evaluation_planner": config.get("evaluation_planner") or None,
        }
        if protocol is not None:
            result["minutes"] = protocol["minutes"]
        write_json(folder / DONE_FILE, result)
    # a shared cell is labelled by the table that reads it
    result["row"] = row.label
    return {**result, **time_to_competence(read_progress(folder))}


def cell_folder(root: pathlib.Path, experiment: Experiment, row: Row, seed: int,
                preset: str, every_row: int | None = None) -> pathlib.Path:  # fmt: skip
    """``root/cells/<target>/<method>-<selection>-<N>it/seed<S>``: the same target,
    method, selection and budget is the same cell in any table. Under a wall-clock
    preset the budget part is ``wallclock`` (its minutes may grow on a resume)."""
    budget = ("wallclock" if preset in WALL_CLOCK_PROTOCOL
              else f"{scaled(row.iterations, preset, every_row)}it")  # fmt: skip
    name = f"{row.method}-{row.selection}-{budget}"
    return root / "cells" / experiment.target_env / name / f"seed{seed}"
