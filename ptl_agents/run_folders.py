"""A run folder's layout and the rules for continuing the run in it.

The names of the files a run writes (:data:`RUN_FILES`), the keys a continued run may
change (:data:`CONTINUABLE_KEYS`), the check of a folder's ``config.yaml`` against a new
configuration (:func:`prepare_folder`, :class:`RunConflict`), and where a run's agent,
replay buffer and per-iteration metrics are found. The runs themselves are
:mod:`ptl_agents.runs`.
"""

from __future__ import annotations

import contextlib
import csv
import pathlib
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from ptl_agents import config as cfg

if TYPE_CHECKING:  # only a type here: reading a folder needs no torch
    from ptl_agents.ptl import PTLAgent

AGENT_FILE, BUFFER_FILE, PROGRESS_FILE = "agent.zip", "replay_buffer.npz", "progress.csv"
#: Where runs before 2026-12-15 kept their buffer (a pickle; read with a warning).
LEGACY_BUFFER_FILE = "replay_buffer.pkl"
CONFIG_FILE = "config.yaml"
#: What the checkpoint leaves out of the running ``learn()`` (envs, generators), so a
#: killed run resumes as if it had never stopped (:meth:`PTLAgent.save_run_state`).
RUN_STATE_FILE = "run_state.pkl"
#: Where :class:`~ptl_agents.run_callbacks.Snapshots` keeps copies of a run's agent
#: (``min<M>.zip``) and the snapshot evaluations keep their rows (``min<M>.eval-*.json``).
SNAPSHOT_FOLDER = "snapshots"
#: The files a run writes into its folder (besides TensorBoard's events.out.tfevents.*),
#: the only ones ``overwrite=True`` removes: a run folder may hold the user's own files.
RUN_FILES = (AGENT_FILE, BUFFER_FILE, LEGACY_BUFFER_FILE, RUN_STATE_FILE, PROGRESS_FILE,
             CONFIG_FILE, "results.md", "results.csv", "results.json")  # fmt: skip
#: Keys (dotted paths) a continued run may change: how long it runs and how it is
#: evaluated (a resumed agent takes the new ``evaluation_planner`` and evaluation drop
#: terms). Any other difference would describe an agent other than the checkpoint's.
CONTINUABLE_KEYS = ("total_timesteps", "minutes", "eval_episodes", "evaluation_planner",
                    "experimental.evaluation_drop_risk_weight",
                    "experimental.evaluation_drop_margin", "snapshot_minutes")  # fmt: skip


class RunConflict(cfg.ConfigError):
    """A run folder holds a run that the new configuration does not describe."""


def save_run(agent: PTLAgent, folder: pathlib.Path) -> None:
    """The agent, its buffer and the run state, each written atomically.

    The run state is written last and stamped with the step: after a kill between two
    of the writes it does not fit the others, and the run resumes from fresh resets.
    Where it cannot be saved (envs that do not pickle, as a ``SubprocVecEnv``'s), the
    run goes on without it, with a warning, and a resume starts from fresh resets.
    """
    from ptl_agents.checkpoints import RunStateError  # here: reading a folder needs no torch

    agent.save(folder / AGENT_FILE)
    agent.save_replay_buffer(folder / BUFFER_FILE)
    try:
        agent.save_run_state(folder / RUN_STATE_FILE)
    except RunStateError as error:
        (folder / RUN_STATE_FILE).unlink(missing_ok=True)  # an older one fits no checkpoint
        warnings.warn(f"{folder}/ gets no {RUN_STATE_FILE}, so a resumed run starts from "
                      f"fresh env resets: {error}", UserWarning, stacklevel=2)  # fmt: skip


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
        # a run key added since the run was saved (n_envs) had its default then
        config = {**config, **{k: v for k, v in cfg.RUN_DEFAULTS.items() if k not in config}}
        sides.append(_flat_paths(config))
    saved, new = sides
    missing = object()
    keys = [k for k in (*saved, *(k for k in new if k not in saved))
            if k not in CONTINUABLE_KEYS]  # fmt: skip
    return [f"{k}: {saved.get(k, '(unset)')!r} -> {new.get(k, '(unset)')!r}" for k in keys
            if saved.get(k, missing) != new.get(k, missing)]  # fmt: skip


def clear_run(folder: pathlib.Path) -> None:
    """Remove the files a run writes (:data:`RUN_FILES`, its events, its snapshots and
    their evaluations), nothing else: a new run's snapshots are not kept where an old
    run's stand."""
    for name in RUN_FILES:
        (folder / name).unlink(missing_ok=True)
    snapshots = folder / SNAPSHOT_FOLDER
    for path in (*folder.glob("events.out.tfevents.*"), *snapshots.glob("min*.zip"),
                 *snapshots.glob("min*.eval-*.json")):  # fmt: skip
        path.unlink()
    with contextlib.suppress(OSError):  # absent, or holding files of the user's
        snapshots.rmdir()


def prepare_folder(
    folder: pathlib.Path, record: dict[str, Any], resume: bool = True, overwrite: bool = False
) -> bool:
    """Check ``folder`` against the run ``record`` describes, write its ``config.yaml``.

    Returns True when there is a checkpoint to continue. A checkpoint whose saved
    config differs from ``record`` in anything but :data:`CONTINUABLE_KEYS` raises
    :class:`RunConflict` before anything is written, so ``config.yaml`` always
    describes the agent beside it; ``overwrite`` removes the old run first. A run
    not continued loses any run state in the folder: it is another run's, which a
    kill between the new run's first writes would leave beside the new checkpoint.
    """
    if overwrite:
        clear_run(folder)
    continuing = resume and (folder / AGENT_FILE).exists()
    if not continuing:
        (folder / RUN_STATE_FILE).unlink(missing_ok=True)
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


def read_progress(folder: str | pathlib.Path) -> dict[str, np.ndarray]:
    """The per-iteration metrics of a run as arrays (NaN where not logged)."""
    path = pathlib.Path(folder) / PROGRESS_FILE
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    keys = rows[0].keys() if rows else []
    return {k: np.array([float(r[k]) if r.get(k) not in ("", None) else np.nan for r in rows])
            for k in keys}  # fmt: skip
