"""Target-lead probe (2026-12-22): how far the balls' line trails the targets' line, step by step.

    python probe_lag.py AGENT [--n 4] [--seed 2000] [--lead L] [--kappa K] [--out FILE]

Plays ``n`` deterministic episodes of an agent on PTL-Baoding-Big-v0 (evaluation seed
``seed``, the evaluation envs' reset noise, the planner's per-episode noise as
``evaluate_episodes`` draws it) and prints each episode's reward, score, drop,
rotation and, every 10 steps, the angle (rad, the commanded sense +) by which the
world-frame line from target 1 to target 2 leads the line from ball 1 to ball 2.
"""

import argparse
import json

import numpy as np
import torch
from stable_baselines3.common.env_util import make_vec_env

from ptl_agents import PTLAgent
from ptl_agents.evaluation import EVAL_RESET_NOISE
from ptl_agents.metrics import EpisodeTracker
from ptl_gym.tasks.baoding import TARGET1_XY, TARGET2_XY


def target_lead_over_balls(task, obs: np.ndarray) -> float:
    """Angle (rad) by which the targets' line leads the balls' line."""
    line = obs[TARGET2_XY] - obs[TARGET1_XY]
    turned = np.arctan2(line[1], line[0]) - task.ball_line_angle(obs)
    return float(task.sign * np.angle(np.exp(1j * turned)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("agent")
    parser.add_argument("--n", type=int, default=4)
    parser.add_argument("--seed", type=int, default=2000)
    parser.add_argument("--lead", type=float, default=None, help="plan with target_lead")
    parser.add_argument("--kappa", type=float, default=None, help="evaluation kappa")
    parser.add_argument("--out", default=None, help="JSON of the episodes and their lags")
    args = parser.parse_args()
    torch.set_num_threads(1)
    agent = PTLAgent.load(args.agent, device="cpu")
    if args.kappa is not None:
        agent.set_planning(planner_kwargs={"kappa": args.kappa})
    if args.lead is not None:
        agent.set_planning(target_lead=args.lead)
    env = make_vec_env("PTL-Baoding-Big-v0", n_envs=1, seed=args.seed,
                       env_kwargs={"reset_noise_scale": EVAL_RESET_NOISE})  # fmt: skip
    task = env.get_attr("task")[0]
    planner = agent.policy.planner
    tracker, obs, state = EpisodeTracker(1), env.reset(), None
    starts = np.ones(1, dtype=bool)
    episodes, lags, lag = [], [], []
    while len(episodes) < args.n:
        planner.deterministic_episode = len(episodes)
        actions, state = agent.predict(obs, state=state, episode_start=starts, deterministic=True)
        obs, rewards, dones, infos = env.step(actions)
        lag.append(target_lead_over_balls(task, obs[0]))
        finished, starts = tracker.update(rewards, dones, infos), dones
        if finished:
            e = finished[0]
            episodes.append(e)
            lags.append(lag)
            lag = []
            print(f"episode {len(episodes) - 1}: reward {e.total_reward:.1f} score "
                  f"{e.mean_final_score:.3f} dropped {e.dropped} rotation "
                  f"{e.rotation_progress:.2f} length {e.length}; lag every 10 steps "
                  f"{np.round(lags[-1][::10], 2).tolist()}", flush=True)  # fmt: skip
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"episodes": [e.__dict__ for e in episodes], "lags": lags}, f)


if __name__ == "__main__":
    main()
