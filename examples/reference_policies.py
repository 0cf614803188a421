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
from stable_baselines3.common.env_util import make_vec_env

import ptl_gym  # registers the ids
from ptl_agents.evaluation import HoldPosePolicy
from ptl_agents.metrics import EpisodeMetrics, evaluate_episodes

VARIANTS = ptl_gym.SIZED_ENV_IDS


class UniformRandomPolicy:
    """Uniform actions in [-1, 1] from a seeded generator."""

    def __init__(self, action_dim: int, seed: int) -> None:
        self.action_dim, self.rng = action_dim, np.random.default_rng(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        """Uniform actions, one row per env."""
        shape = (len(obs), self.action_dim)
        return self.rng.uniform(-1, 1, shape).astype(np.float32), None


def rollout_stats(env_id: str, policy: str, seed: int) -> EpisodeMetrics:
    """One rollout from the reset with ``seed``."""
    env = make_vec_env(env_id, n_envs=1, seed=seed)
    action_dim = env.action_space.shape[0]
    actor = (
        HoldPosePolicy(action_dim) if policy == "zero" else UniformRandomPolicy(action_dim, seed)
    )
    (episode,) = evaluate_episodes(actor, env, n_episodes=1)
    env.close()
    return episode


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
            runs = [rollout_stats(env_id, policy, seed) for seed in range(args.episodes)]
            col = {
                "reward": np.array([r.total_reward for r in runs]),
                "score": np.array([r.mean_final_score for r in runs]),
                "dropped": np.array([r.dropped for r in runs], dtype=float),
                "progress": np.array([r.rotation_progress for r in runs]),
                "steps": np.array([r.length for r in runs], dtype=float),
            }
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
