"""Jobs side by side in fresh processes, one torch thread each.

:func:`run_side_by_side` runs a function over tasks, at most one process per usable
core; each job calls :func:`pin_one_thread` first so that the jobs do not get in each
other's way. Seeds of a training run (:func:`ptl_agents.runs.train_seeds`), cells of a
table (:mod:`ptl_agents.experiments`) and the benchmarks' rows run this way.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
from collections.abc import Callable, Sequence
from typing import Any

import torch

from ptl_gym.envs.base import usable_cores


def pin_one_thread() -> None:
    """One torch (and OpenMP/MKL) thread in this process, for runs side by side.

    Two runs of two threads each on two cores ran about ten times slower than one
    alone; runs of one thread each, one per core, do not get in each other's way.
    """
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[name] = "1"
    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set once in this process (only allowed before any work)
        pass


def run_side_by_side(
    function: Callable[..., Any],
    tasks: Sequence[tuple],
    workers: int | None = None,
    on_done: Callable[[Any], None] | None = None,
) -> list[Any]:
    """``function(*task)`` for every task in fresh processes, ``workers`` at a time.

    Workers default to one per usable core, never more than there are tasks; each
    task should call :func:`pin_one_thread` first (the runners here do), so the
    machine runs as many one-thread jobs as it has cores and no more.
    """
    workers = max(1, min(workers or usable_cores(), len(tasks)))
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
        futures = [pool.submit(function, *task) for task in tasks]
        results = []
        for future in concurrent.futures.as_completed(futures):
            results.append(future.result())
            if on_done is not None:
                on_done(results[-1])
    return results
