"""Steps per second of every env, and the wrapper's overhead against raw MuJoCo.

For each variant, blocks of ``env.step`` calls alternate with blocks of
``mujoco.mj_step(model, data, nstep=40)`` on a copy of the same model and state,
so both see the same machine load; the ratio is the median over blocks.
``unwrapped`` is our env's own ``step``; ``gym.make`` adds Gymnasium's wrappers
(TimeLimit, OrderEnforcing, PassiveEnvChecker). Target: unwrapped ratio <= 1.15.

    python benchmarks/env_step.py [--blocks 15] [--steps 50]
"""

from __future__ import annotations

import argparse
import copy
import time

import gymnasium as gym
import mujoco
import numpy as np

import ptl_gym

VARIANTS = ptl_gym.SIZED_ENV_IDS


def _time_block(fn, n: int) -> float:
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - start) / n


def measure(env_id: str, blocks: int, steps: int) -> dict[str, float]:
    """Median seconds per call of wrapped step, unwrapped step and raw mj_step."""
    wrapped = gym.make(env_id)
    env = wrapped.unwrapped
    action = np.zeros(24, dtype=np.float32)  # the hold pose never drops, so no resets
    model = copy.deepcopy(env.model)
    data = mujoco.MjData(model)
    wrapped.reset(seed=0)
    mujoco.mj_copyData(data, model, env.data)
    nstep = env.frame_skip
    times: dict[str, list[float]] = {"wrapped": [], "unwrapped": [], "raw": []}
    for _ in range(blocks):
        wrapped.reset(seed=0)  # keeps the TimeLimit wrapper below its 100 steps
        times["wrapped"].append(_time_block(lambda: wrapped.step(action), steps))
        env.reset(seed=0)
        times["unwrapped"].append(_time_block(lambda: env.step(action), steps))
        mujoco.mj_copyData(data, model, env.data)
        times["raw"].append(_time_block(lambda: mujoco.mj_step(model, data, nstep=nstep), steps))
    unwrapped_ratio = np.median(np.array(times["unwrapped"]) / np.array(times["raw"]))
    wrapped_ratio = np.median(np.array(times["wrapped"]) / np.array(times["raw"]))
    return {
        "raw_ms": 1e3 * float(np.median(times["raw"])),
        "step_ms": 1e3 * float(np.median(times["unwrapped"])),
        "sps": 1.0 / float(np.median(times["unwrapped"])),
        "ratio": float(unwrapped_ratio),
        "wrapped_ratio": float(wrapped_ratio),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=15, help="alternating timing blocks")
    parser.add_argument("--steps", type=int, default=50, help="calls per block")
    args = parser.parse_args()
    columns = ["env", "mj_step x40 (ms)", "env.step (ms)", "steps/s"]
    columns += ["ratio (unwrapped)", "ratio (gym.make)"]
    print("| " + " | ".join(columns) + " |")
    print("|---" * len(columns) + "|")
    for env_id in VARIANTS:
        r = measure(env_id, args.blocks, args.steps)
        print(
            f"| {env_id} | {r['raw_ms']:.2f} | {r['step_ms']:.2f} | {r['sps']:.0f} "
            f"| {r['ratio']:.3f} | {r['wrapped_ratio']:.3f} |"
        )


if __name__ == "__main__":
    main()
