"""Throw-away (2026-12-22): how a run's restarted rollouts went, from its replay buffer.

A restarted trajectory is told by the phase of its first targets: a reset starts at
phase 0, a restart at least one step (0.105 rad) later.
Usage: python restart_stats.py RUN/replay_buffer.npz
"""

import math
import sys

import gymnasium as gym
import numpy as np

import ptl_gym  # noqa: F401  (registers the env ids)
from ptl_agents.checkpoints import read_replay_buffer

env = gym.make("PTL-Baoding-Big-v0").unwrapped
task = env.task
buf = read_replay_buffer(sys.argv[1], env.observation_space, env.action_space, device="cpu")
summaries = buf.trajectory_summaries()
start = math.remainder(task.start_angles[0], 2 * math.pi)
rows = []
for tid, length in zip(summaries["id"], summaries["length"], strict=True):
    steps = buf.trajectory_steps(int(tid))
    phase = float(task.target_phase(steps["obs"][0]))
    restarted = abs(math.remainder(phase - start, 2 * math.pi)) > 0.05
    dropped = bool(steps["done"][-1] and not steps["timeout"][-1])
    rows.append((int(tid), int(length), restarted, dropped))
rows = np.array(rows)
restart = rows[:, 2].astype(bool)
for name, mask in (("restarted", restart), ("from a reset", ~restart)):
    thirds = np.array_split(np.flatnonzero(mask), 3)
    share = rows[mask, 1].sum() / rows[:, 1].sum()
    print(
        f"{name}: {mask.sum()} trajectories, {rows[mask, 1].sum()} steps ({share:.1%} of "
        f"the buffer); dropped {rows[mask, 3].mean():.1%}; by thirds of the run: "
        + ", ".join(f"{rows[t, 3].mean():.1%} of {len(t)}" for t in thirds if len(t))
    )
