"""What a replay-buffer checkpoint costs: bytes against the data held, seconds against an iteration.

For Baoding-shaped buffers holding ``--steps`` transitions (in 25-step
trajectories, the length of today's early-dropping rollouts) the run writes the
buffer as a run folder does, ``PTLAgent.save_replay_buffer("replay_buffer.npz")``
(plain arrays, atomic, fsynced), and as SB3's pickle for comparison, and prints
the file size over the raw bytes of the stored transitions and the save time.
With ``--progress`` (a run's ``progress.csv``) it also prints the save time as a
share of that run's iteration wall time (collect + train) at the same number of
steps. Targets (issue 11): at most 1.2x the raw bytes, at most 2 % of an
iteration at the ``cpu`` preset.

    python benchmarks/checkpoint_cost.py [--steps 10000 50000 100000] [--progress PATH]
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import statistics
import tempfile
import time

import gymnasium as gym
import numpy as np

import ptl_gym  # noqa: F401  (registers the env ids)
from ptl_agents import PTLAgent
from ptl_agents.presets import get_preset

TRAJECTORY_LENGTH = 25


def filled_agent(steps: int) -> PTLAgent:
    """A ``cpu``-preset agent on Baoding-Big whose buffer holds ``steps`` random transitions."""
    env = gym.make("PTL-Baoding-Big-v0")
    agent = PTLAgent("MPCPolicy", env, seed=0, **get_preset("cpu"))
    buffer = agent.replay_buffer
    rng = np.random.default_rng(0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    for t in range(steps):
        last = (t + 1) % TRAJECTORY_LENGTH == 0
        buffer.add(
            rng.normal(size=(1, obs_dim)), rng.normal(size=(1, obs_dim)),
            rng.uniform(-1, 1, size=(1, act_dim)).astype(np.float32),
            np.array([-5.0]), np.array([last]), [{"score": -0.1}],
        )  # fmt: skip
    return agent


def raw_bytes(agent: PTLAgent) -> int:
    """Bytes of the stored per-step arrays' filled rows (the floor of any format)."""
    buffer = agent.replay_buffer
    rows = buffer.buffer_size if buffer.full else buffer.pos
    return sum(getattr(buffer, name)[:rows].nbytes for name in buffer._STEP_ARRAYS)


def timed_save(agent: PTLAgent, path: pathlib.Path, repeats: int = 3) -> tuple[float, int]:
    """Median seconds of ``save_replay_buffer(path)`` and the file's size."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        agent.save_replay_buffer(path)
        times.append(time.perf_counter() - start)
    return statistics.median(times), path.stat().st_size


def iteration_seconds(progress: pathlib.Path, steps: int) -> float:
    """Median collect + train seconds of the run's iterations nearest ``steps`` env steps."""
    with open(progress) as handle:
        rows = [
            r for r in csv.DictReader(handle) if r.get("time/collect_s") and r.get("time/train_s")
        ]
    if not rows:
        raise ValueError(f"{progress} has no time/collect_s and time/train_s rows")
    rows.sort(key=lambda r: abs(float(r["time/total_timesteps"]) - steps))
    return statistics.median(
        float(r["time/collect_s"]) + float(r["time/train_s"]) for r in rows[:5]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, nargs="+", default=[10_000, 50_000, 100_000])
    parser.add_argument("--progress", type=pathlib.Path, default=None,
                        help="a cpu run's progress.csv, for the share of an iteration")  # fmt: skip
    args = parser.parse_args()
    print(
        "| transitions | raw MB | npz MB | npz / raw | npz save s | pickle MB | pickle save s "
        "| iteration s | npz save / iteration |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as folder:
        for steps in args.steps:
            agent = filled_agent(steps)
            raw = raw_bytes(agent)
            npz_s, npz_bytes = timed_save(agent, pathlib.Path(folder) / "replay_buffer.npz")
            pkl_s, pkl_bytes = timed_save(agent, pathlib.Path(folder) / "replay_buffer.pkl")
            share, iteration = "n/a", "n/a"
            if args.progress is not None:
                seconds = iteration_seconds(args.progress, steps)
                iteration, share = f"{seconds:.1f}", f"{100 * npz_s / seconds:.2f} %"
            print(
                f"| {steps:,} | {raw / 1e6:.1f} | {npz_bytes / 1e6:.1f} | {npz_bytes / raw:.3f} "
                f"| {npz_s:.3f} | {pkl_bytes / 1e6:.1f} | {pkl_s:.3f} | {iteration} | {share} |"
            )


if __name__ == "__main__":
    main()
