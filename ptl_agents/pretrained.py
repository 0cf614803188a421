"""Pretrained source agents shipped with the package, loadable by name.

Each entry of ``pretrained/registry.json`` names an agent (``"baoding-big"``), its
env, its files (the agent's zip and the part of its replay buffer a transfer
needs, an ``.npz``) with their SHA-256, how it was trained (command, minutes,
steps) and its evaluation beside the hold pose. Loading checks every file
against its recorded hash first and refuses a missing or changed file with a
message that says which and how to get it back:

    from ptl_agents import PTLAgent
    target = PTLAgent.transfer("baoding-big", "PTL-Baoding-Small-v0", {"method": "ptl"})

``ptl pretrained`` lists them; :func:`register` adds a run folder's agent to a
registry (for maintainers, with ``python -m ptl_agents.pretrained add ...``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pathlib
import shutil
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ptl_agents.ptl import PTLAgent

#: Where the shipped agents and their registry live (package data).
PRETRAINED_DIR = pathlib.Path(__file__).with_name("pretrained")
REGISTRY_FILE = "registry.json"
_CHUNK = 1 << 20


@dataclass(frozen=True)
class PretrainedAgent:
    """One registry entry: a shipped agent, its files and how good it is."""

    name: str
    env_id: str
    files: dict[str, str]  # role ("agent", "buffer") -> path relative to the registry
    sha256: dict[str, str]  # role -> hex digest
    training: dict[str, Any] = field(default_factory=dict)  # command, minutes, steps, seed
    evaluation: list[dict[str, Any]] = field(default_factory=list)  # rows beside hold pose
    notes: str = ""
    #: The agent's settings (:meth:`PTLAgent.settings`, grouped; an entry written
    #: before the groups has the flat keywords of then), readable without loading.
    hyperparameters: dict[str, Any] = field(default_factory=dict)


def _digest(path: pathlib.Path) -> str:
    sha = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(_CHUNK):
            sha.update(chunk)
    return sha.hexdigest()


def read_registry(directory: str | pathlib.Path | None = None) -> dict[str, PretrainedAgent]:
    """Every registered agent, by name (empty if the registry file is absent)."""
    path = pathlib.Path(directory or PRETRAINED_DIR) / REGISTRY_FILE
    if not path.exists():
        return {}
    entries = json.loads(path.read_text())
    return {e["name"]: PretrainedAgent(**e) for e in entries}


def is_pretrained_name(source: Any, directory: str | pathlib.Path | None = None) -> bool:
    """Whether ``source`` is a registered name rather than a path or an agent."""
    return isinstance(source, str) and source in read_registry(directory)


def pretrained_files(
    name: str, directory: str | pathlib.Path | None = None
) -> dict[str, pathlib.Path]:
    """The checked files of agent ``name``: role -> path.

    :raises KeyError: ``name`` is not registered (the message lists the names).
    :raises FileNotFoundError: a file is missing.
    :raises ValueError: a file's SHA-256 differs from the recorded one.
    """
    root = pathlib.Path(directory or PRETRAINED_DIR)
    registry = read_registry(root)
    if name not in registry:
        known = ", ".join(sorted(registry)) or "none"
        raise KeyError(f"no pretrained agent {name!r}; registered: {known}")
    entry = registry[name]
    checked = {}
    for role, relative in entry.files.items():
        path = root / relative
        if not path.exists():
            raise FileNotFoundError(
                f"pretrained agent {name!r}: its {role} file {path} is missing (reinstall the "
                "package, or restore the file from the repository)"
            )
        digest = _digest(path)
        if digest != entry.sha256[role]:
            raise ValueError(
                f"pretrained agent {name!r}: its {role} file {path} has changed (SHA-256 "
                f"{digest[:12]}..., recorded {entry.sha256[role][:12]}...); restore the "
                "shipped file, or load your own file by its path instead"
            )
        checked[role] = path
    return checked


def load_pretrained(
    name: str, env: Any = None, directory: str | pathlib.Path | None = None
) -> PTLAgent:
    """The checked agent ``name`` (:class:`~ptl_agents.PTLAgent`), loaded on ``env``."""
    from ptl_agents.ptl import PTLAgent

    return PTLAgent.load(pretrained_files(name, directory)["agent"], env=env)


def pretrained_agent_kwargs(
    name: str, directory: str | pathlib.Path | None = None
) -> dict[str, Any]:
    """The settings of agent ``name``, grouped as :class:`~ptl_agents.PTLAgent` takes
    them (e.g. to check a preset against it); a flat entry of before the groups is
    read through :func:`~ptl_agents.settings.regroup` (its values as recorded)."""
    from ptl_agents.settings import regroup

    registry = read_registry(directory)
    if name not in registry:
        known = ", ".join(sorted(registry)) or "none"
        raise KeyError(f"no pretrained agent {name!r}; registered: {known}")
    if registry[name].hyperparameters:
        return regroup(registry[name].hyperparameters)
    return load_pretrained(name, directory=directory).settings().to_dict()


def describe(directory: str | pathlib.Path | None = None) -> str:
    """A Markdown listing: each agent's env, training and evaluation beside the hold pose."""
    registry = read_registry(directory)
    if not registry:
        return "no pretrained agents are registered"
    lines = []
    for entry in registry.values():
        training = entry.training
        lines += [
            f"## {entry.name} ({entry.env_id})",
            f"trained with: {training.get('command', 'n/a')}",
            f"training: {training.get('minutes', float('nan')):.0f} min, "
            f"{training.get('steps', 0):,} env steps, seed {training.get('seed', 'n/a')}",
        ]
        for row in entry.evaluation:
            lines.append(
                f"- {row['label']}: reward {row['reward']:.1f}, mean final score "
                f"{row['mean_final_score']:.3f}, drop-free {row['drop_free_fraction']:.2f}, "
                f"rotation progress {row['rotation_progress']:.2f}"
            )
        if entry.notes:
            lines.append(entry.notes)
        lines.append("")
    return "\n".join(lines).rstrip()


def _as_json(agent: PTLAgent) -> dict[str, Any]:
    """The agent's settings as plain JSON values; an ``ActionNoise`` object of its own
    (not one that ``collection.action_noise`` describes) is recorded by its repr."""
    settings = agent.settings().to_dict()
    if callable(settings["learning_rate"]):
        settings["learning_rate"] = repr(settings["learning_rate"])
    if agent.action_noise is not None and not agent.collection.action_noise:
        settings["action_noise"] = repr(agent.action_noise)
    return json.loads(json.dumps(settings))


def without_optimizer_state(agent_zip: str | pathlib.Path,
                            destination: str | pathlib.Path) -> None:  # fmt: skip
    """Write a copy of an SB3 agent zip whose optimizer holds no per-parameter state.

    The optimizer's hyperparameters and parameter groups stay, so the copy loads as
    the original does; ``learn()`` on it starts Adam's moments afresh. Every other
    member of the zip is copied byte for byte.
    """
    import io
    import zipfile

    import torch

    with (
        zipfile.ZipFile(agent_zip) as source,
        zipfile.ZipFile(destination, "w", compression=zipfile.ZIP_DEFLATED) as copy,
    ):
        for item in source.infolist():
            content = source.read(item)
            if item.filename == "policy.optimizer.pth":
                state = torch.load(io.BytesIO(content), map_location="cpu", weights_only=True)
                state["state"] = {}
                stream = io.BytesIO()
                torch.save(state, stream)
                content = stream.getvalue()
            copy.writestr(item, content)


#: How :meth:`~ptl_agents.buffers.TrajectoryReplayBuffer.save_arrays` ``(compact=True)``
#: stores a shipped buffer, as its card says.
COMPACT_BUFFER_STORAGE = (
    "float16 observations and actions, next observations only where "
    "they are not the next step's observation, compressed npz"
)


def register(
    name: str,
    run_folder: str | pathlib.Path,
    env_id: str,
    training: dict[str, Any],
    evaluation: list[dict[str, Any]],
    notes: str = "",
    directory: str | pathlib.Path | None = None,
    max_buffer_steps: int | None = None,
    keep_optimizer: bool = False,
) -> PretrainedAgent:
    """Copy a run folder's ``agent.zip`` and its replay buffer in and record them.

    The agent is copied without its optimizer's moments unless ``keep_optimizer``
    (:func:`without_optimizer_state`): they are most of a progressive agent's zip, and
    neither planning nor a transfer (which builds its own optimizer) reads them.

    The buffer is written compact (float16 observations and actions, the next
    observations only where a trajectory ends, compressed; see
    :meth:`~ptl_agents.buffers.TrajectoryReplayBuffer.save_arrays`) and, with
    ``max_buffer_steps``, holds only the most recent whole trajectories that fit: a
    transfer selects 10 % of the source trajectories by priority, and the late ones
    are the competent agent's. What was kept goes into ``training["buffer"]``; a
    ``training["buffer"]`` given by the caller says what the run folder's buffer was
    taken from (``of_steps``, ``of_trajectories``, ``kept``: several runs' latest
    trajectories joined) and replaces those keys. The registry file is rewritten
    atomically; an entry of the same name is replaced.
    """
    import gymnasium as gym

    import ptl_gym  # noqa: F401  (registers the env ids)
    from ptl_agents.run_folders import buffer_file

    root = pathlib.Path(directory or PRETRAINED_DIR)
    run_folder = pathlib.Path(run_folder)
    for role, path in (("agent", run_folder / "agent.zip"), ("buffer", buffer_file(run_folder))):
        if not path.exists():
            raise FileNotFoundError(f"{path} is missing: register needs a run folder's {role}")
    from ptl_agents.checkpoints import read_replay_buffer
    from ptl_agents.ptl import PTLAgent

    # everything that can fail comes before a shipped file is replaced
    hyperparameters = _as_json(PTLAgent.load(run_folder / "agent.zip", device="cpu"))
    env = gym.make(env_id)
    buffer = read_replay_buffer(buffer_file(run_folder), env.observation_space,
                                env.action_space, "cpu")  # fmt: skip
    env.close()
    all_steps, all_trajectories = buffer.size(), len(buffer.valid_trajectory_ids())
    if max_buffer_steps is not None:
        buffer = buffer.latest_trajectories(max_buffer_steps)
    target = root / name
    target.mkdir(parents=True, exist_ok=True)
    new_buffer = target / f".replay_buffer.{os.getpid()}.npz"
    new_agent = target / f".agent.{os.getpid()}.zip"
    buffer.save_arrays(new_buffer, compact=True)
    if keep_optimizer:
        shutil.copyfile(run_folder / "agent.zip", new_agent)
    else:
        without_optimizer_state(run_folder / "agent.zip", new_agent)
    os.replace(new_buffer, target / "replay_buffer.npz")
    os.replace(new_agent, target / "agent.zip")
    training = {**training, "buffer": {
        "steps": int(buffer.size()), "trajectories": len(buffer.valid_trajectory_ids()),
        "of_steps": int(all_steps), "of_trajectories": int(all_trajectories),
        "kept": "the most recent whole trajectories" if max_buffer_steps else "all",
        "storage": COMPACT_BUFFER_STORAGE, **training.get("buffer", {})},
        "optimizer": "kept" if keep_optimizer else "not shipped"}  # fmt: skip
    files = {"agent": f"{name}/agent.zip", "buffer": f"{name}/replay_buffer.npz"}
    digests = {role: _digest(root / relative) for role, relative in files.items()}
    entry = PretrainedAgent(name, env_id, files, digests, training, evaluation, notes,
                            hyperparameters)  # fmt: skip
    entries = {**read_registry(root), name: entry}
    temporary = root / f".{REGISTRY_FILE}.{os.getpid()}.tmp"
    temporary.write_text(json.dumps([e.__dict__ for e in entries.values()], indent=2) + "\n")
    os.replace(temporary, root / REGISTRY_FILE)
    return entry


def main(argv: list[str] | None = None) -> None:
    """``python -m ptl_agents.pretrained add NAME RUN_FOLDER ENV_ID --results results.json``."""
    parser = argparse.ArgumentParser(description="register a run folder's agent as pretrained")
    sub = parser.add_subparsers(dest="command", required=True)
    add = sub.add_parser("add")
    add.add_argument("name")
    add.add_argument("run_folder", type=pathlib.Path)
    add.add_argument("env_id")
    add.add_argument("--results", type=pathlib.Path, required=True,
                     help="the evaluation rows (results.json beside the hold pose)")  # fmt: skip
    add.add_argument("--command-line", default="", help="how the agent was trained")
    add.add_argument("--notes", default="")
    add.add_argument("--max-buffer-steps", type=int, default=None,
                     help="keep only the most recent whole trajectories that fit")  # fmt: skip
    add.add_argument("--keep-optimizer", action="store_true",
                     help="ship the optimizer's moments too (the zip is then larger)")  # fmt: skip
    args = parser.parse_args(argv)
    from ptl_agents.ptl import PTLAgent

    agent = PTLAgent.load(args.run_folder / "agent.zip")
    training = {"command": args.command_line, "minutes": agent.training_seconds / 60.0,
                "steps": int(agent.num_timesteps), "seed": agent.seed}  # fmt: skip
    rows = json.loads(args.results.read_text())
    entry = register(
        args.name,
        args.run_folder,
        args.env_id,
        training,
        rows,
        args.notes,
        max_buffer_steps=args.max_buffer_steps,
        keep_optimizer=args.keep_optimizer,
    )
    print(f"registered {entry.name}: {entry.files}")


if __name__ == "__main__":
    main()
