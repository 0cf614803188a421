"""Restart states: where the agent's own training rollouts were a few steps before a drop.

The drops that cost a Baoding agent its reward are decided 4-6 steps ahead, where a
recovery is still among the planner's candidates but the model ranks them badly
(docs/results.md, "Weighting the pre-drop transitions up in the model's loss"). Its
data has few visits to those states and one action sequence from each.
:class:`PreDropStates` keeps the env snapshots (:meth:`ptl_gym.envs.HandEnv.snapshot`)
of the last steps before each real drop, so that :class:`~ptl_agents.PTLAgent`
(``collection.pre_drop_restarts``) can start short rollouts
there again and collect what other actions do from the same states.
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
from typing import Any

import numpy as np


def check_lookback(lookback: Any) -> tuple[int, int]:
    """``(nearest, farthest)`` steps before a drop, whole numbers with 1 <= nearest <= farthest."""
    try:
        nearest, farthest = lookback
    except (TypeError, ValueError):
        raise ValueError(f"pre_drop_lookback must be two whole numbers (nearest, farthest) "
                         f"of steps before a drop, got {lookback!r}") from None  # fmt: skip
    values = (nearest, farthest)
    if any(isinstance(v, bool) or not isinstance(v, int | np.integer) for v in values) or not (
        1 <= nearest <= farthest
    ):
        raise ValueError(f"pre_drop_lookback must be whole numbers 1 <= nearest <= farthest "
                         f"(steps before a drop), got {lookback!r}")  # fmt: skip
    return int(nearest), int(farthest)


class PreDropStates:
    """The states each env passed through in the ``lookback`` steps before its real drops.

    Call :meth:`record` with every env's snapshot before a step and :meth:`end_step`
    after it. A state k steps before a drop is the one the k-th last step of the
    dropped trajectory started from (k = 1: the dropping step's). The pool keeps the
    last ``capacity`` drops; :meth:`draw` picks a drop, then one of its kept states,
    uniformly.

    :param n_envs: envs recorded side by side.
    :param lookback: ``(nearest, farthest)`` k kept per drop.
    :param capacity: drops kept (the oldest go first).
    :param seed: seed of the draws.
    """

    def __init__(
        self,
        n_envs: int,
        lookback: tuple[int, int] = (3, 8),
        capacity: int = 256,
        seed: int | None = None,
    ) -> None:
        self.nearest, self.farthest = check_lookback(lookback)
        self._recent = [collections.deque(maxlen=self.farthest) for _ in range(int(n_envs))]
        self._pool: collections.deque[list[Any]] = collections.deque(maxlen=int(capacity))
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        """Drops in the pool."""
        return len(self._pool)

    def record(self, snapshots: Sequence[Any]) -> None:
        """Each env's state before the coming step."""
        if len(snapshots) != len(self._recent):
            raise ValueError(f"expected {len(self._recent)} snapshots (one per env), "
                             f"got {len(snapshots)}")  # fmt: skip
        for recent, snapshot in zip(self._recent, snapshots, strict=True):
            recent.append(snapshot)

    def end_step(self, dones: np.ndarray, drops: np.ndarray) -> int:
        """After the step: keep the states before each drop, forget ended episodes'.

        :param dones: which envs' episodes ended with this step.
        :param drops: which envs dropped (read only where ``dones``).
        :return: the drops added to the pool.
        """
        added = 0
        for i in np.flatnonzero(dones):
            recent = list(self._recent[i])
            if drops[i] and len(recent) >= self.nearest:
                # oldest first: recent[-k] is k steps before the drop
                self._pool.append(recent[-self.farthest : len(recent) - self.nearest + 1])
                added += 1
            self._recent[i].clear()
        return added

    def forget_recent(self) -> None:
        """Drop every env's open record (its episode was cut off, not ended by a drop)."""
        for recent in self._recent:
            recent.clear()

    def draw(self, n: int) -> list[Any]:
        """``n`` snapshots, each from a drop drawn uniformly from the pool."""
        if not self._pool:
            raise RuntimeError("no pre-drop states yet: the rollouts have not dropped")
        picks = self._rng.integers(len(self._pool), size=n)
        states = [self._pool[int(i)] for i in picks]
        return [s[int(self._rng.integers(len(s)))] for s in states]
