"""Render the rest state of every sized variant into docs/images/ (the docs' pictures).

python examples/scene_pictures.py --output docs/images
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import imageio.v2 as imageio  # noqa: E402

import ptl_gym  # noqa: E402

VARIANTS = ptl_gym.SIZED_ENV_IDS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=Path("docs/images"))
    parser.add_argument("--size", type=int, default=360)
    args = parser.parse_args()
    args.output.mkdir(parents=True, exist_ok=True)
    for env_id in VARIANTS:
        env = gym.make(env_id, render_mode="rgb_array", width=args.size, height=args.size)
        env.reset(seed=0)
        path = args.output / f"{env_id}.png"
        imageio.imwrite(path, env.render())
        env.close()
        print(path)


if __name__ == "__main__":
    main()
