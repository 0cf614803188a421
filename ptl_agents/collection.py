"""Collecting rollouts: the random phase, MPC rollouts with action noise, and the
restarts from pre-drop states (the agent's data).

A part of :class:`~ptl_agents.PTLAgent` (its mixin); read together with ``ptl.py``.
"""

from __future__ import annotations

import copy
import math
import time
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import (
    ActionNoise,
    NormalActionNoise,
    OrnsteinUhlenbeckActionNoise,
    VectorizedActionNoise,
)

from ptl_agents.metrics import (
    first_env_attr,
)


def describe_action_noise(noise: Any) -> tuple[float, float] | None:
    """``(std, correlation)`` of a noise that ``collection.action_noise`` and
    ``experimental.action_noise_correlation`` build (zero-mean Gaussian, or the
    Ornstein-Uhlenbeck process with dt 1), else None (an ActionNoise of one's own)."""
    if isinstance(noise, VectorizedActionNoise):
        noise = noise.base_noise
    if isinstance(noise, OrnsteinUhlenbeckActionNoise):
        sigma = np.asarray(noise._sigma, dtype=float)
        if noise._dt != 1.0 or np.any(noise._mu != 0) or sigma.size == 0:
            return None
        rho = 1.0 - float(noise._theta)
        if not 0 < rho < 1 or np.any(sigma != sigma.flat[0]):
            return None
        std = float(sigma.flat[0]) / math.sqrt(1.0 - rho**2)
        return float(f"{std:.12g}"), float(f"{rho:.12g}")
    if type(noise) is NormalActionNoise:
        sigma = np.asarray(noise._sigma, dtype=float)
        if sigma.size and not np.any(noise._mu != 0) and np.all(sigma == sigma.flat[0]):
            return float(sigma.flat[0]), 0.0
    return None


class RolloutCollection:
    """Collecting rollouts (mixed into :class:`~ptl_agents.PTLAgent`)."""

    def _step_env(
        self,
        buffer_actions: np.ndarray,
        callback: BaseCallback,
        truncate: bool = False,
        episode_statistics: bool = True,
        record_pre_drop: bool = False,
    ) -> bool:
        """One vectorized env step: store it, track episodes, call the callback.

        :param truncate: end every env's episode with this step (a time limit).
        :param episode_statistics: count the episodes it ends in the rollout statistics
            (False for restarted rollouts, which are partial episodes).
        :param record_pre_drop: keep the envs' states before drops
            (``collection.pre_drop_restarts``).
        """
        env_actions = buffer_actions
        if self.policy.squash_output:
            env_actions = self.policy.unscale_action(buffer_actions)
        pre_drop = self._pre_drop_states if record_pre_drop else None
        if pre_drop is not None:
            pre_drop.record(self.env.env_method("snapshot"))
        new_obs, rewards, dones, infos = self.env.step(env_actions)
        if pre_drop is not None:
            drops = np.array([bool(info.get("is_drop")) for info in infos])
            pre_drop.end_step(dones, drops)
        if truncate:
            for i in np.flatnonzero(~dones):
                dones[i] = True
                infos[i]["TimeLimit.truncated"] = True
                infos[i]["terminal_observation"] = np.array(new_obs[i])
        self.num_timesteps += self.env.num_envs
        if episode_statistics:
            self._episode_num += int(dones.sum())
            self._update_info_buffer(infos, dones)
        # Stored before the callback runs, so a checkpoint taken there holds this step.
        self._store_transition(self.replay_buffer, buffer_actions, new_obs, rewards, dones, infos)
        ended = self._tracker.update(rewards, dones, infos)
        if episode_statistics:
            self._iteration_episodes.extend(ended)
            self.training_episode_totals.add(ended)
        self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
        self._last_episode_starts = dones
        callback.update_locals(locals())
        return bool(callback.on_step())

    def _make_action_noise(self) -> ActionNoise | None:
        """``collection.action_noise`` as an :class:`ActionNoise`: Gaussian of that std,
        white or, at ``experimental.action_noise_correlation`` rho > 0, an
        Ornstein-Uhlenbeck process of that steady std; None without a std."""
        std = self.collection.action_noise
        correlation = self.experimental.action_noise_correlation
        if not std:
            return None
        shape = self.action_space.shape
        if correlation:
            # SB3's process with dt = 1 step: x' = (1 - theta) x + sigma eps, so theta is
            # 1 - rho and sigma scales the innovations to a steady std of action_noise
            innovation = float(std) * math.sqrt(1.0 - correlation**2)
            return OrnsteinUhlenbeckActionNoise(
                np.zeros(shape), np.full(shape, innovation), theta=1.0 - correlation, dt=1.0
            )
        return NormalActionNoise(np.zeros(shape), np.full(shape, float(std)))

    def _fresh_action_noise(self) -> ActionNoise | None:
        """A restarted copy of the training noise, for one env: a transfer's target may
        run another number of envs, and its agent vectorizes the copy again."""
        noise = self.action_noise
        if isinstance(noise, VectorizedActionNoise):
            noise = noise.base_noise
        if noise is None:
            return None
        noise = copy.deepcopy(noise)
        noise.reset()
        return noise

    def _noised(self, actions: np.ndarray) -> np.ndarray:
        """Training actions with the exploration noise added, clipped to [-1, 1]."""
        if self.action_noise is None:
            return actions
        noise = np.asarray(self.action_noise(), dtype=actions.dtype).reshape(actions.shape)
        return np.clip(actions + noise, -1.0, 1.0)

    def _reset_action_noise(self, dones: np.ndarray) -> None:
        """Restart the noise process of every env whose episode ended (SB3's order)."""
        ended = np.flatnonzero(dones).tolist()
        if self.action_noise is None or not ended:
            return
        if isinstance(self.action_noise, VectorizedActionNoise):
            self.action_noise.reset(indices=ended)
        else:
            self.action_noise.reset()

    def _restart_envs(self) -> None:
        self._last_obs = self.env.reset()
        self._last_episode_starts = np.ones(self.env.num_envs, dtype=bool)
        self._reset_action_noise(self._last_episode_starts)
        self.replay_buffer.end_open_trajectories()
        self._tracker.reset()
        self._mpc_state = None
        if self._pre_drop_states is not None:
            self._pre_drop_states.forget_recent()

    @property
    def random_phase_done(self) -> bool:
        """Whether the random phase before the first training is over.

        With ``experimental.random_phase_in_steps`` it lasts ``n_random_rollouts *
        random_rollout_length`` steps, a rollout that drops early restarting (PDDM's
        sampler); otherwise ``collection.n_random_rollouts`` rollouts, however short.
        """
        if self.n_trainings > 0:  # the phase ends with the first training
            return True
        if self.experimental.random_phase_in_steps:
            return (
                self.random_steps_done
                >= self.collection.n_random_rollouts * self.collection.random_rollout_length
            )
        return self.random_rollouts_done >= self.collection.n_random_rollouts

    def _collect_random_rollouts(
        self, callback: BaseCallback, total_timesteps: int, n_steps: int | None = None
    ) -> bool:
        """One block of ``n_envs`` random rollouts (an early drop starts a new one).

        :param n_steps: steps of the block in all (default:
            ``collection.random_rollout_length`` per env).
        """
        callback.on_rollout_start()
        self._restart_envs()
        starts = np.ones(self.env.num_envs, dtype=bool)
        length = self.collection.random_rollout_length
        if n_steps is not None:
            length = min(length, -(-n_steps // self.env.num_envs))
        for t in range(length):
            if self.num_timesteps >= total_timesteps:
                break
            actions = self._exploration(starts).astype(np.float32)
            last = t == length - 1
            keep_going = self._step_env(actions, callback, truncate=last)
            if n_steps is None:
                self.random_rollouts_done += int(self._last_episode_starts.sum())
                self.random_steps_done += self.env.num_envs
            if not keep_going:
                return False
            starts = self._last_episode_starts
        else:
            self._restart_envs()  # the block ended by truncation: MPC starts from a reset
        callback.on_rollout_end()
        return True

    def _collect_iteration(self, callback: BaseCallback, total_timesteps: int) -> bool:
        """An iteration's data: ``random_steps_per_iteration`` random steps, then MPC."""
        remaining = self.collection.random_steps_per_iteration
        while remaining > 0 and self.num_timesteps < total_timesteps:
            before = self.num_timesteps
            if not self._collect_random_rollouts(callback, total_timesteps, remaining):
                return False
            remaining -= self.num_timesteps - before
        if not self._collect_pre_drop_restarts(callback, total_timesteps):
            return False
        return self._collect_mpc_rollouts(callback, total_timesteps)

    def _mpc_step(
        self, callback: BaseCallback, noise_std: float | None = None, **step_kwargs: Any
    ) -> bool:
        """Plan for every env as training does (noised: ``collection.action_noise``, or Gaussian
        noise of ``noise_std`` in its place), take the step."""
        start = time.perf_counter()
        obs = torch.as_tensor(np.asarray(self._last_obs), device=self.device)
        actions, self._mpc_state = self.policy.plan(
            obs, self._mpc_state, self._last_episode_starts, deterministic=False
        )
        self._timers["plan"] += time.perf_counter() - start
        self._timers["plan_calls"] += 1
        planned = actions.cpu().numpy()
        if noise_std is None:
            noised = self._noised(planned)
        else:
            noise = self._restart_noise_rng.normal(0.0, noise_std, planned.shape)
            noised = np.clip(planned + noise.astype(planned.dtype), -1.0, 1.0)
        if not self._step_env(noised, callback, record_pre_drop=True, **step_kwargs):
            return False
        self._reset_action_noise(self._last_episode_starts)
        return True

    def _collect_mpc_rollouts(self, callback: BaseCallback, total_timesteps: int) -> bool:
        """Step the envs with MPC until ``collection.rollouts_per_iteration`` rollouts
        have ended."""
        callback.on_rollout_start()
        finished = 0
        while (
            finished < self.collection.rollouts_per_iteration
            and self.num_timesteps < total_timesteps
        ):
            if not self._mpc_step(callback):
                return False
            finished += int(self._last_episode_starts.sum())
        callback.on_rollout_end()
        return True

    def _collect_pre_drop_restarts(self, callback: BaseCallback, total_timesteps: int) -> bool:
        """``collection.pre_drop_restarts`` MPC rollouts from recorded pre-drop states (none before
        the training rollouts have dropped); the envs then start afresh."""
        pool = self._pre_drop_states
        if pool is None or not len(pool):
            return True
        callback.on_rollout_start()
        spec = first_env_attr(self.env, "spec")
        step_limit = getattr(spec, "max_episode_steps", None)
        n_envs = self.env.num_envs
        for _ in range(-(-self.collection.pre_drop_restarts // n_envs)):
            if self.num_timesteps >= total_timesteps:
                break
            snapshots = pool.draw(n_envs)
            length = self.collection.pre_drop_restart_steps
            if step_limit is not None:  # the episode's own limit, which reset() cannot carry
                length = min(length, *(step_limit - s.step for s in snapshots))
            self.env.set_options([{"snapshot": s} for s in snapshots])
            self._restart_envs()
            ended = np.zeros(n_envs, dtype=bool)
            for t in range(length):  # >= 1: a step was taken from every kept state
                if self.num_timesteps >= total_timesteps or ended.all():
                    break
                keep_going = self._mpc_step(
                    callback,
                    noise_std=self.collection.pre_drop_restart_noise,
                    truncate=t == length - 1,
                    episode_statistics=False,
                )
                if not keep_going:
                    return False
                ended |= self._last_episode_starts
            self.restart_rollouts_done += n_envs
        self._restart_envs()
        callback.on_rollout_end()
        return True
