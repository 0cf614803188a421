"""The README's main job (until the agent lands): random rollouts in every env.

Rolls out a uniform random policy in each registered variant, offscreen, and
writes one short MP4 per env plus a PNG strip of frames from all of them, with
the rollout's reward, score and drop step printed beside. This shows the scenes
and the reward plumbing; it learns nothing (the agent comes with ptl_agents).

    python examples/random_rollouts.py --output outputs/random_rollouts
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import imageio.v2 as imageio  # noqa: E402
import numpy as np  # noqa: E402

import ptl_gym  # noqa: E402

VARIANTS = ptl_gym.SIZED_ENV_IDS


def record(env_id: str, steps: int, seed: int, size: int) -> tuple[list[np.ndarray], dict]:
    """Frames of one random rollout (stops at a drop) and its summary."""
    env = gym.make(env_id, render_mode="rgb_array", width=size, height=size)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    frames = [env.render()]
    total, info = 0.0, {}
    for _ in range(steps):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        total += reward
        frames.append(env.render())
        if terminated or truncated:
            break
    env.close()
    return frames, {
        "reward": total,
        "score": info.get("score"),
        "steps": len(frames) - 1,
        "drop": info["is_drop"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=Path("outputs/random_rollouts"))
    parser.add_argument("--steps", type=int, default=30, help="steps per rollout at most")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=240, help="frame width and height")
    args = parser.parse_args()
    args.output.mkdir(parents=True, exist_ok=True)
    strip = []
    for env_id in VARIANTS:
        frames, summary = record(env_id, args.steps, args.seed, args.size)
        video = args.output / f"{env_id}.mp4"
        imageio.mimwrite(video, frames, fps=10, macro_block_size=1)
        picks = np.linspace(0, len(frames) - 1, 4).round().astype(int)
        strip.append(np.concatenate([frames[i] for i in picks], axis=1))
        print(
            f"{env_id:26s} steps {summary['steps']:3d}  reward {summary['reward']:9.1f}  "
            f"last score {summary['score']:.3f}  dropped {summary['drop']}  -> {video}"
        )
    image = args.output / "strip.png"
    imageio.imwrite(image, np.concatenate(strip, axis=0))
    print(f"image strip (one row per env, 4 frames each): {image}")


if __name__ == "__main__":
    main()
