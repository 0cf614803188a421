"""The paper's mechanism, measured in minutes: target data needed per transfer method.

From a fixed source dataset (Baoding with two big balls: random-exploration
rollouts, plus a source agent's replay buffer if ``--source-buffer`` is given)
a source ensemble is trained once. Then, for growing target datasets (two small
balls, random-exploration rollouts: ``--target-sizes`` transitions), each
method (scratch, finetune, pnn, pnn_v1, ptl) trains a target model for the same
number of gradient steps, over ``--seeds`` seeds, and is scored by its held-out
multi-step prediction error on separate target trajectories: the model is rolled
open-loop for ``--horizon`` steps along the recorded actions from every start
state, and the error is the mean squared error over all observation
coordinates, each divided by its variance in the held-out data, at the last step.
PTL should reach a given error with clearly fewer target transitions than scratch.

    python benchmarks/transfer_model.py [--source-buffer outputs/.../replay_buffer.npz]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

import ptl_gym  # noqa: F401  (registers the env ids)
from ptl_agents.exploration import VelocityExploration
from ptl_agents.fitting import fit_dynamics
from ptl_agents.models import EnsembleDynamics
from ptl_agents.progressive import PROGRESSIVE_METHODS, make_dynamics

METHODS = ("scratch", "finetune", "pnn", "pnn_v1", "ptl")


def explore(env_id: str, n_transitions: int, seed: int, length: int = 30):
    """Random-velocity rollouts of ``length`` steps: arrays (trajectories, length, dim)."""
    env = gym.make(env_id)
    explorer = VelocityExploration(env.action_space.shape[0], seed=seed)
    obs_l, act_l, next_l = [], [], []
    total, episode = 0, 0
    while total < n_transitions:
        obs, _ = env.reset(seed=seed * 100_000 + episode)
        episode += 1
        rows = ([], [], [])
        start = np.ones(1, dtype=bool)
        for _ in range(length):
            action = explorer(start)[0].astype(np.float32)
            start[:] = False
            nxt, _, terminated, truncated, _ = env.step(action)
            for store, value in zip(rows, (obs, action, nxt), strict=True):
                store.append(value)
            obs = nxt
            if terminated or truncated:
                break
        obs_l.append(np.array(rows[0]))
        act_l.append(np.array(rows[1]))
        next_l.append(np.array(rows[2]))
        total += len(rows[0])
    return obs_l, act_l, next_l


def flat(trajectories, n: int | None = None) -> torch.Tensor:
    stacked = np.concatenate(trajectories)[:n]
    return torch.as_tensor(stacked, dtype=torch.float32)


def train(model, obs, act, nxt, steps: int, seed: int, batch: int = 512) -> float:
    torch.manual_seed(seed)
    optimizer = torch.optim.Adam(model.trainable_parameters(), lr=1e-3)
    model.normalizer.fit(obs, act, nxt)
    start = time.perf_counter()
    epochs = max(1, steps // max(1, obs.shape[0] // batch))
    fit_dynamics(model, optimizer, obs, act, nxt, epochs + 1, batch,
                 np.random.default_rng(seed), max_steps=steps)  # fmt: skip
    return time.perf_counter() - start


@torch.no_grad()
def multistep_error(model, test, horizon: int) -> float:
    """Normalized MSE of the ensemble-mean prediction ``horizon`` steps ahead."""
    obs_l, act_l, next_l = test
    starts, actions, targets = [], [], []
    for o, a, n in zip(obs_l, act_l, next_l, strict=True):
        for t in range(len(o) - horizon + 1):
            starts.append(o[t])
            actions.append(a[t : t + horizon])
            targets.append(n[t + horizon - 1])
    state = torch.as_tensor(np.array(starts), dtype=torch.float32)
    actions = torch.as_tensor(np.array(actions), dtype=torch.float32)
    target = torch.as_tensor(np.array(targets), dtype=torch.float32)
    members = state.unsqueeze(0).expand(model.ensemble_size, -1, -1).contiguous()
    for t in range(horizon):
        act = actions[:, t].unsqueeze(0).expand(model.ensemble_size, -1, -1)
        members = model(members, act)
    variance = torch.as_tensor(np.concatenate(next_l).var(0), dtype=torch.float32).clamp_min(1e-8)
    return float((((members.mean(0) - target) ** 2) / variance).mean())


def build(method: str, source: EnsembleDynamics, seed: int) -> EnsembleDynamics:
    torch.manual_seed(seed)
    model = make_dynamics(method, source.obs_dim, source.action_dim, source.ensemble_size,
                          source.net_arch)  # fmt: skip
    if method in PROGRESSIVE_METHODS:
        model.source.load_state_dict(source.state_dict())
    elif method == "finetune":
        model.load_state_dict(source.state_dict())
    return model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source-env", default="PTL-Baoding-Big-v0")
    parser.add_argument("--target-env", default="PTL-Baoding-Small-v0")
    parser.add_argument("--source-random", type=int, default=6000, help="source transitions")
    parser.add_argument("--source-buffer", default=None, help="a source agent's buffer pickle")
    parser.add_argument("--target-sizes", type=int, nargs="+", default=[1000, 3000, 10000])
    parser.add_argument("--test-transitions", type=int, default=1500)
    parser.add_argument("--steps", type=int, default=1000, help="gradient steps per model")
    parser.add_argument("--source-steps", type=int, default=4000)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=7)
    parser.add_argument("--methods", nargs="+", default=list(METHODS))
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    start = time.perf_counter()
    src_obs, src_act, src_next = explore(args.source_env, args.source_random, seed=1)
    s_obs, s_act, s_next = flat(src_obs), flat(src_act), flat(src_next)
    if args.source_buffer:
        import gymnasium as gym

        from ptl_agents.checkpoints import read_replay_buffer

        env = gym.make(args.source_env)
        buffer = read_replay_buffer(args.source_buffer, env.observation_space, env.action_space)
        data = buffer.transitions()

        def rows(key: str, like: torch.Tensor) -> torch.Tensor:
            return torch.as_tensor(data[key].reshape(-1, like.shape[1]), dtype=torch.float32)

        s_obs = torch.cat([s_obs, rows("obs", s_obs)])
        s_act = torch.cat([s_act, rows("action", s_act)])
        s_next = torch.cat([s_next, rows("next_obs", s_next)])
    source = EnsembleDynamics(s_obs.shape[1], s_act.shape[1], 3, (250, 250))
    train(source, s_obs, s_act, s_next, args.source_steps, seed=0)
    test = explore(args.target_env, args.test_transitions, seed=2)
    target = explore(args.target_env, max(args.target_sizes), seed=3)
    setup_s = time.perf_counter() - start
    print(f"source: {s_obs.shape[0]} transitions ({args.source_env}); target {args.target_env}; "
          f"test {sum(len(o) for o in test[0])} transitions; {args.steps} gradient steps per "
          f"model; error = normalized MSE {args.horizon} steps ahead; mean ± std over "
          f"{args.seeds} seeds; data and source model took {setup_s:.0f} s")  # fmt: skip
    print(
        f"source model on the target test data: {multistep_error(source, test, args.horizon):.3f}"
    )
    print("| method | " + " | ".join(f"{n} target" for n in args.target_sizes) + " | s/model |")
    print("|---|" + "---|" * (len(args.target_sizes) + 1))
    for method in args.methods:
        cells, seconds = [], []
        for size in args.target_sizes:
            t_obs, t_act, t_next = (flat(x, size) for x in target)
            errors = []
            for seed in range(args.seeds):
                model = build(method, source, seed)
                seconds.append(train(model, t_obs, t_act, t_next, args.steps, seed))
                errors.append(multistep_error(model, test, args.horizon))
            cells.append(f"{np.mean(errors):.3f} ± {np.std(errors):.3f}")
        print(f"| {method} | " + " | ".join(cells) + f" | {np.mean(seconds):.1f} |", flush=True)


if __name__ == "__main__":
    main()
