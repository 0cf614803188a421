"""Latency of one MPC ``predict`` at the paper's scale, beside its floor, its limit and a peer.

Paper scale: obs 40, action 24, ensemble E=3 of 2x250 MLPs, MPPI with N=700
samples and horizon H=7. For a plain ensemble and a progressive (PTL) model, in
float32 and in bfloat16, the same run times

- ours: ``MPCPolicy.predict`` (sampling, filtering, E x N x H model rollout with the
  Baoding reward, weighting), warm-started as in a rollout;
- the floor: the bare chain of batched matmuls a step of that model needs (one
  ``baddbmm`` per product of the same shapes into a reused output, then the same
  ReLU as ours), H times, nothing else;
- the limit: the chain's FLOPs at the large-GEMM rate measured here in that dtype;
- the peer: ``pytorch_mppi.MPPI`` (``pip install pytorch-mppi``) driving the same
  model (``rollout_samples=E``, float32 ``forward``) with the same reward, N and H;

and prints the ratios. Then model training throughput (transitions per second at
batch 512, Adam) in both precisions. Targets on 2 cores: ``predict`` at most 1.3x
the floor of its precision; at least 3x faster than the peer.

Each row is printed as it is measured. bfloat16 is timed only where the CPU
multiplies it natively (AMX, AVX512-BF16); elsewhere PyTorch emulates it at about a
second a predict, so it is skipped and the header says so (``--all-precisions``
times it anyway). The defaults finish in a few minutes on 2 cores.

    python benchmarks/mpc_latency.py [--repeats 10] [--threads 2] [--peer-repeats 2]
        [--all-precisions]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from gymnasium import spaces

from ptl_agents.fitting import fit_dynamics
from ptl_agents.layers import _relu_
from ptl_agents.models import EnsembleDynamics
from ptl_agents.policies import MPCPolicy
from ptl_agents.precision import describe_precision, native_bfloat16
from ptl_agents.progressive import ProgressiveDynamics
from ptl_gym.tasks.baoding import OBS_DIM, BaodingTask

ACT_DIM, E, HIDDEN, N, H = 24, 3, 250, 700, 7
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
#: (inputs, outputs) of the products of one planning step, per model kind. The plain
#: step is three layers; the progressive step (ours, fused) is both first layers in
#: one product, source layer 2 with lateral 1, target layer 2, lateral 2, output.
STEP_PRODUCTS = {
    "plain": [(OBS_DIM + ACT_DIM, HIDDEN), (HIDDEN, HIDDEN), (HIDDEN, OBS_DIM)],
    "ptl": [(OBS_DIM + ACT_DIM, 2 * HIDDEN), (HIDDEN, 2 * HIDDEN), (HIDDEN, HIDDEN),
            (HIDDEN, HIDDEN), (HIDDEN, OBS_DIM)],
}  # fmt: skip


def median_ms(fn: Callable[[], object], repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def make_policy(task: BaodingTask, kind: str) -> MPCPolicy:
    obs_space = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
    act_space = spaces.Box(-1, 1, (ACT_DIM,), np.float32)
    policy = MPCPolicy(obs_space, act_space, lambda _: 1e-3, task.reward_fn,
                       model={"ensemble_size": E, "net_arch": [HIDDEN, HIDDEN]},
                       planner={"horizon": H, "n_samples": N,
                                "kwargs": {"kappa": 20.0, "sigma": 0.9, "beta": 0.6}},
                       termination_penalty=task.drop_penalty, planner_seed=0,
                       model_method="scratch" if kind == "plain" else kind)  # fmt: skip
    policy.set_training_mode(False)
    return policy


def floor_chain(kind: str, dtype: torch.dtype) -> Callable[[], None]:
    products = [(torch.randn(E, 1, o, dtype=dtype), torch.randn(E, i, o, dtype=dtype) * 0.05)
                for i, o in STEP_PRODUCTS[kind]]  # fmt: skip
    inputs = {i: torch.randn(E, N, i, dtype=dtype) for i, _ in STEP_PRODUCTS[kind]}
    outputs = [torch.empty(E, N, o, dtype=dtype) for _, o in STEP_PRODUCTS[kind]]

    def run() -> None:
        with torch.no_grad():
            for _ in range(H):
                for (bias, weight), (i, _), out in zip(products, STEP_PRODUCTS[kind], outputs,
                                                       strict=True):  # fmt: skip
                    _relu_(torch.baddbmm(bias, inputs[i], weight, out=out))

    return run


def step_flops(kind: str) -> float:
    return 2.0 * E * N * H * sum(i * o for i, o in STEP_PRODUCTS[kind])


def gemm_gflops(dtype: torch.dtype, size: int = 2048) -> float:
    a = torch.randn(size, size, dtype=dtype)
    ms = median_ms(lambda: a @ a, 15, warmup=5)
    return 2 * size**3 / ms / 1e6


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


def training_throughput(model: EnsembleDynamics, dtype: torch.dtype, steps: int) -> float:
    """Transitions per second of ``fit_dynamics`` (batch 512 shared by the members)."""
    optimizer = torch.optim.Adam(model.trainable_parameters(), lr=1e-3, fused=True)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(512 * steps, OBS_DIM, generator=g)
    act = torch.rand(512 * steps, ACT_DIM, generator=g) * 2 - 1
    nxt = obs + 0.01 * torch.randn(512 * steps, OBS_DIM, generator=g)
    model.normalizer.fit(obs, act, nxt)
    rng = np.random.default_rng(0)
    fit_dynamics(model, optimizer, obs, act, nxt, 1, 512, rng, 10, compute_dtype=dtype)  # warm-up
    start = time.perf_counter()
    fit_dynamics(model, optimizer, obs, act, nxt, 1, 512, rng, compute_dtype=dtype)
    return 512 * steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--peer-repeats", type=int, default=2,
                        help="repeats of the (slow) peer; 0 skips it")  # fmt: skip
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--train-steps", type=int, default=100, help="minibatches timed")
    parser.add_argument(
        "--all-precisions",
        action="store_true",
        help="also time bfloat16 where the CPU only emulates it (slow)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    task = BaodingTask(drop_heights=(0.0, 0.0))
    obs = np.random.default_rng(0).normal(size=OBS_DIM).astype(np.float32)
    native, why = native_bfloat16("cpu")
    dtypes = DTYPES if native or args.all_precisions else {"float32": torch.float32}
    skipped = "" if len(dtypes) == len(DTYPES) else "; bfloat16 skipped (emulated here)"
    print(f"one predict, obs {OBS_DIM}, act {ACT_DIM}, E={E}, 2x{HIDDEN}, N={N}, H={H}, "
          f"{args.threads} torch threads, median of {args.repeats}; bfloat16 native: "
          f"{native} ({why}); 'auto' gives {describe_precision('auto')}{skipped}",
          flush=True)  # fmt: skip
    rates = {name: gemm_gflops(dtype) for name, dtype in dtypes.items()}
    print("large GEMM (2048^3): " + ", ".join(f"{k} {v:.0f} GFLOP/s" for k, v in rates.items()),
          flush=True)  # fmt: skip
    print("\n| model | precision | predict ms | floor ms | limit ms | predict / floor | "
          "predict / limit |\n|---|---|---|---|---|---|---|", flush=True)  # fmt: skip
    predict_ms: dict[tuple[str, str], float] = {}
    policies = {}
    for kind in ("plain", "ptl"):
        policy = make_policy(task, kind)
        policies[kind] = policy
        for name, dtype in dtypes.items():
            policy.set_precision(name)
            state = [policy.initial_state(1)]

            def ours(policy: MPCPolicy = policy, state: list = state) -> None:
                _, state[0] = policy.predict(obs, state=state[0])

            ms = median_ms(ours, args.repeats)
            floor = median_ms(floor_chain(kind, dtype), args.repeats)
            limit = 1000 * step_flops(kind) / (rates[name] * 1e9)
            predict_ms[kind, name] = ms
            print(f"| {kind} | {name} | {ms:.2f} | {floor:.2f} | {limit:.2f} | "
                  f"{ms / floor:.2f} | {ms / limit:.2f} |", flush=True)  # fmt: skip
    print()
    for name in dtypes:
        ratio = predict_ms["ptl", name] / predict_ms["plain", name]
        flops = step_flops("ptl") / step_flops("plain")
        print(f"{name}: ptl predict / plain predict = {ratio:.2f} (the ptl step has "
              f"{flops:.2f}x the plain step's FLOPs)", flush=True)  # fmt: skip
    if args.peer_repeats > 0:
        try:
            for kind, policy in policies.items():
                peer = peer_mppi(policy.dynamics, task)
                obs_t = torch.as_tensor(obs)
                peer_ms = median_ms(lambda p=peer, o=obs_t: p.command(o), args.peer_repeats, 1)
                best = min(predict_ms[kind, name] for name in dtypes)
                print(f"{kind}: pytorch-mppi {peer_ms:.1f} ms; peer / ours (float32) = "
                      f"{peer_ms / predict_ms[kind, 'float32']:.1f}, peer / ours (best) = "
                      f"{peer_ms / best:.1f} (target >= 3)", flush=True)  # fmt: skip
        except ImportError:
            print("pytorch-mppi is not installed (pip install pytorch-mppi): peer skipped")
    print("\n| model | precision | training transitions/s |\n|---|---|---|", flush=True)
    for kind in ("plain", "ptl"):
        for name, dtype in dtypes.items():
            model = EnsembleDynamics(OBS_DIM, ACT_DIM, E, (HIDDEN, HIDDEN))
            if kind == "ptl":
                model = ProgressiveDynamics(model, "ptl")
            rate = training_throughput(model, dtype, args.train_steps)
            print(f"| {kind} | {name} | {rate:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
