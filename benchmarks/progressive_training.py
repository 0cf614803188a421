"""Cost of a training step of the progressive model, beside scratch's and beside the
equations written out.

A PTL target over a source of E members trains E target columns with two lateral
links each (paper eq. 5); on Baoding-Small it took 2.2 times fewer env steps a wall
minute than scratch (docs/results.md), and fitting is about 70 % of its minutes. This
times one gradient step (Adam, the ``cpu_float32`` preset's batch of 512 rows per
member, each member its own rows) at paper scale (obs 40, action 24, 2x250 members),
float32, of:

- scratch: a plain ensemble of E members;
- ``ptl`` as the library trains it: each alpha scales its lateral's product
  (``ReLU(a) W h_S``), so backward needs no product with ``W``'s transpose;
- ``ptl`` as eq. 5 is written (``W ReLU(a h_S)``), the formulation before 2026-12-24:
  the peer, with the same weights, so the same loss;

for E = 3 (one source run) and E = 6 (a pooled source), and prints the median of
interleaved repeats and the ratios. The two ``ptl`` forms give the same gradients
(tests/test_transfer.py).

    python benchmarks/progressive_training.py [--repeats 30] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from ptl_agents.models import EnsembleDynamics
from ptl_agents.progressive import ProgressiveDynamics
from ptl_gym.tasks.baoding import OBS_DIM

ACT_DIM, HIDDEN, BATCH = 24, 250, 512


class WrittenOutPTL(ProgressiveDynamics):
    """Eq. 5 as written: the alpha inside the ReLU, on the lateral's input."""

    def _lateral(self, i: int, h_source: torch.Tensor) -> torch.Tensor:
        return self.laterals[i](torch.relu(self.alphas[i] * h_source))


def gradient_step(model: EnsembleDynamics, members: int) -> Callable[[], None]:
    """One Adam step of eq. 7 on a fixed minibatch of ``BATCH`` rows per member."""
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(members, BATCH, OBS_DIM, generator=g)
    act = torch.rand(members, BATCH, ACT_DIM, generator=g) * 2 - 1
    nxt = obs + 0.01 * torch.randn(members, BATCH, OBS_DIM, generator=g)
    model.normalizer.fit(obs.reshape(-1, OBS_DIM), act.reshape(-1, ACT_DIM),
                         nxt.reshape(-1, OBS_DIM))  # fmt: skip
    optimizer = torch.optim.Adam(model.trainable_parameters(), lr=1e-4, fused=True)
    model.train(True)

    def step() -> None:
        loss = model.loss(obs, act, nxt)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return step


def models(members: int) -> dict[str, EnsembleDynamics]:
    torch.manual_seed(members)
    source = EnsembleDynamics(OBS_DIM, ACT_DIM, members, [HIDDEN, HIDDEN])
    fused = ProgressiveDynamics(source, "ptl")
    written = WrittenOutPTL(source, "ptl")
    written.load_state_dict(fused.state_dict())
    return {
        "scratch": EnsembleDynamics(OBS_DIM, ACT_DIM, members, [HIDDEN, HIDDEN]),
        "ptl (ours)": fused,
        "ptl (eq. 5 written out)": written,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch threads {args.threads}, batch {BATCH} rows per member, float32")
    for members in (3, 6):
        steps = {name: gradient_step(model, members) for name, model in models(members).items()}
        times: dict[str, list[float]] = {name: [] for name in steps}
        for _ in range(3):
            for step in steps.values():
                step()
        for _ in range(args.repeats):  # interleaved, so load on the machine hits all alike
            for name, step in steps.items():
                start = time.perf_counter()
                step()
                times[name].append(time.perf_counter() - start)
        ms = {name: 1000 * statistics.median(t) for name, t in times.items()}
        for name, value in ms.items():
            print(f"E={members} {name:26s} {value:7.1f} ms a gradient step"
                  f"  ({value / ms['scratch']:.2f}x scratch)")  # fmt: skip
        gain = ms["ptl (eq. 5 written out)"] / ms["ptl (ours)"]
        print(f"E={members} ptl: the written-out form takes {gain:.2f}x ours")


if __name__ == "__main__":
    main()
