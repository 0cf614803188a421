"""Merging runs: one agent from several runs' agents, with their data beside it.

:func:`merge_runs` pools the runs' agents (:func:`~ptl_agents.merge_agents`) and joins
their replay buffers, the source data a transfer from the merged agent selects from.
"""

from __future__ import annotations

import pathlib
from collections.abc import Callable, Sequence

from ptl_agents.buffers import TrajectoryReplayBuffer
from ptl_agents.checkpoints import _atomic_file, merge_agents, read_replay_buffer
from ptl_agents.ptl import PTLAgent
from ptl_agents.run_folders import BUFFER_FILE, agent_buffer_file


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
