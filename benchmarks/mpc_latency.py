"""Latency of one MPC ``predict`` at the paper's scale, beside its floor and a peer.

Paper scale: obs 40, action 24, ensemble E=3 of 2x250 MLPs, MPPI with N=700
samples and horizon H=7. In the same run it times

- ours: ``MPCPolicy.predict`` (sampling, filtering, E x N x H model rollout with the
  Baoding reward, weighting), warm-started as in a rollout;
- the floor: the bare chain of batched matmuls of the same sizes
  (H steps x 3 layers of ``baddbmm`` over E x N rows), nothing else;
- the peer: ``pytorch_mppi.MPPI`` (``pip install pytorch-mppi``) driving the same
  ensemble (``rollout_samples=E``) with the same reward at the same N and H;

and prints the ratios (targets on 2 CPU cores: ours <= 1.5x the floor, faster than
the peer), plus model-training throughput (transitions per second at batch 512).

    python benchmarks/mpc_latency.py [--repeats 30] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from gymnasium import spaces

from ptl_agents.models import EnsembleDynamics
from ptl_agents.policies import MPCPolicy
from ptl_gym.tasks.baoding import OBS_DIM, BaodingTask

ACT_DIM, E, HIDDEN, N, H = 24, 3, 250, 700, 7


def median_ms(fn, repeats: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def make_policy(task: BaodingTask) -> MPCPolicy:
    obs_space = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
    act_space = spaces.Box(-1, 1, (ACT_DIM,), np.float32)
    policy = MPCPolicy(obs_space, act_space, lambda _: 1e-3, task.reward_fn, ensemble_size=E,
                       net_arch=[HIDDEN, HIDDEN], horizon=H, n_samples=N,
                       planner_kwargs={"kappa": 20.0, "sigma": 0.9, "beta": 0.6},
                       termination_penalty=task.drop_penalty, planner_seed=0)  # fmt: skip
    policy.set_training_mode(False)
    return policy


def floor_chain(model: EnsembleDynamics) -> callable:
    weights = [(layer.weight.detach(), layer.bias.detach()) for layer in model.layers]
    x0 = torch.randn(E, N, OBS_DIM + ACT_DIM)

    def run() -> None:
        with torch.no_grad():
            for _ in range(H):
                h = x0
                for i, (w, b) in enumerate(weights):
                    h = torch.baddbmm(b, h, w)
                    if i < len(weights) - 1:
                        h = torch.relu(h)

    return run


def peer_mppi(model: EnsembleDynamics, task: BaodingTask):
    from pytorch_mppi import MPPI

    def dynamics(state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        members = state.reshape(E, -1, OBS_DIM)
        return model(members, action.reshape(E, -1, ACT_DIM)).reshape(-1, OBS_DIM)

    def running_cost(state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        reward, _ = task.reward_fn(None, action, state)
        return -reward

    return MPPI(dynamics, running_cost, OBS_DIM, noise_sigma=0.81 * torch.eye(ACT_DIM),
                num_samples=N, horizon=H, lambda_=1 / 20.0, rollout_samples=E,
                u_min=-torch.ones(ACT_DIM), u_max=torch.ones(ACT_DIM))  # fmt: skip


def training_throughput(model: EnsembleDynamics, repeats: int) -> float:
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    obs, act = torch.randn(512, OBS_DIM), torch.rand(512, ACT_DIM) * 2 - 1
    nxt = obs + 0.01 * torch.randn(512, OBS_DIM)

    def step() -> None:
        loss = model.loss(obs, act, nxt)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return 512 / (median_ms(step, repeats) / 1000)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    task = BaodingTask(drop_heights=(0.0, 0.0))
    policy = make_policy(task)
    obs = np.random.default_rng(0).normal(size=OBS_DIM).astype(np.float32)
    state = [policy.initial_state(1)]

    def ours() -> None:
        _, state[0] = policy.predict(obs, state=state[0])

    results = {"ours (MPCPolicy.predict)": median_ms(ours, args.repeats)}
    results["floor (bare baddbmm chain)"] = median_ms(floor_chain(policy.dynamics), args.repeats)
    try:
        peer = peer_mppi(policy.dynamics, task)
        obs_t = torch.as_tensor(obs)
        results["peer (pytorch-mppi)"] = median_ms(lambda: peer.command(obs_t), args.repeats)
    except ImportError:
        print("pytorch-mppi is not installed (pip install pytorch-mppi): peer skipped")
    print(f"one predict, obs {OBS_DIM}, act {ACT_DIM}, E={E}, 2x{HIDDEN}, N={N}, H={H}, "
          f"{args.threads} torch threads, median of {args.repeats}")  # fmt: skip
    print("| what | ms |\n|---|---|")
    for name, ms in results.items():
        print(f"| {name} | {ms:.2f} |")
    ours_ms = results["ours (MPCPolicy.predict)"]
    print(f"ratio ours / floor: {ours_ms / results['floor (bare baddbmm chain)']:.2f} "
          f"(target <= 1.5)")  # fmt: skip
    if "peer (pytorch-mppi)" in results:
        print(f"ratio ours / pytorch-mppi: {ours_ms / results['peer (pytorch-mppi)']:.2f} "
              f"(target < 1)")  # fmt: skip
    rate = training_throughput(EnsembleDynamics(OBS_DIM, ACT_DIM, E, (HIDDEN, HIDDEN)), 30)
    print(f"model training: {rate:,.0f} transitions/s (batch 512 shared by {E} members, Adam)")


if __name__ == "__main__":
    main()
