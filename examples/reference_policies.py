"""Reference scores of the hold-pose (zero action) and uniform random policies.

Any learned agent must be compared with these. Prints, per registered variant and
policy, the paper's metrics (rollout reward, mean final score, success rates by RT
and ST) and, for Baoding, the rotation progress and the drop-free fraction.

    python examples/reference_policies.py --episodes 10
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import ptl_gym  # registers the ids

VARIANTS = ptl_gym.SIZED_ENV_IDS
FINAL_STEPS = 5  # the paper's mean final score averages the last 5 steps


def rollout_stats(env: gym.Env, policy: str, seed: int) -> dict[str, float]:
    """One rollout's total reward, mean final score, drop flag and rotation progress."""
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    total, scores, dropped, info = 0.0, [], False, {}
    while True:
        if policy == "zero":
            action = np.zeros(env.action_space.shape, dtype=np.float32)
        else:
            action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        total += reward
        scores.append(info["score"])
        dropped |= info["is_drop"]
        if terminated or truncated:
            break
    progress = info["rotation"] / info["target_rotation"] if "rotation" in info else np.nan
    return {
        "reward": total,
        "score": float(np.mean(scores[-FINAL_STEPS:])),
        "dropped": float(dropped),
        "progress": progress,
        "steps": float(len(scores)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10, help="rollouts per policy")
    parser.add_argument("--env", nargs="*", default=list(VARIANTS), help="env ids to measure")
    args = parser.parse_args()
    columns = ["env", "policy", "reward", "mean final score", "SR reward", "SR score"]
    columns += ["drop-free", "rotation progress", "steps"]
    header = "| " + " | ".join(columns) + " |"
    print(header)
    print("|---" * (header.count("|") - 1) + "|")
    for env_id in args.env:
        env = gym.make(env_id)
        rt = env.spec.reward_threshold
        st = env.unwrapped.score_threshold
        for policy in ("zero", "random"):
            runs = [rollout_stats(env, policy, seed) for seed in range(args.episodes)]
            col = {k: np.array([r[k] for r in runs]) for k in runs[0]}
            print(
                f"| {env_id} | {policy} | {col['reward'].mean():.1f} ± {col['reward'].std():.1f} "
                f"| {col['score'].mean():.3f} | {np.mean(col['reward'] >= rt):.2f} "
                f"| {np.mean(col['score'] >= st):.2f} | {1 - col['dropped'].mean():.2f} "
                f"| {np.nanmean(col['progress']) if 'Baoding' in env_id else float('nan'):.2f} "
                f"| {col['steps'].mean():.0f} |"
            )
        env.close()


if __name__ == "__main__":
    main()
