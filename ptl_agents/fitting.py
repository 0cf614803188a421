"""Fitting the dynamics model to the buffer: the per-iteration training (eq. 7), fresh
fits, the drop-risk classifier, augmentation and the validation loss.

A part of :class:`~ptl_agents.PTLAgent` (its mixin); read together with ``ptl.py``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.logger import Logger

from ptl_agents.drop_risk import check_lookahead, drop_labels
from ptl_agents.models import MEMBER_BATCHES, EnsembleDynamics

#: Every tenth trajectory (ids 9, 19, ...) is held out to give the validation loss.
VALIDATION_EVERY = 10

_EVAL_CHUNK = 8192


def held_out_rows(trajectory: np.ndarray) -> np.ndarray:
    """The rows of the held-out trajectories (every :data:`VALIDATION_EVERY`-th), which
    no training fits; none while every row would be held out (a buffer this small)."""
    held_out = np.asarray(trajectory) % VALIDATION_EVERY == VALIDATION_EVERY - 1
    if held_out.all():
        held_out[:] = False
    return held_out


#: Gradient steps of the drop-risk classifier per training (a small MLP: about 0.3 s).
DROP_RISK_STEPS = 300


class ModelFitting:
    """Fitting the dynamics model to the buffer (mixed into :class:`~ptl_agents.PTLAgent`)."""

    def train(self, gradient_steps: int | None = None, batch_size: int | None = None) -> None:
        """Fit the dynamics model on every valid transition of the buffer (eq. 7).

        Each epoch shuffles the data once and walks it in minibatches shared by all
        members (PDDM's scheme; see ``fitting.member_batches``), with the one-step or the
        multi-step loss (``experimental.loss_horizon``). Every tenth trajectory is held out for
        validation (always the one-step loss).

        With ``fitting.refit_every = k`` the trainings numbered k, 2k, ... (the first is 0) are
        fresh fits of ``fitting.refit_epochs`` epochs instead, capped only by an explicit
        ``gradient_steps``. :meth:`refit_model` counts as a training too.

        :param gradient_steps: cap on gradient steps (default: ``fitting.max_gradient_steps``).
        :param batch_size: minibatch size (default: ``batch_size``).
        """
        if self.next_training_is_fresh_fit:
            start = time.perf_counter()
            self._fit_model(
                gradient_steps, batch_size, afresh=True, epochs=self.fitting.refit_epochs
            )
            self.last_fresh_fit_seconds = time.perf_counter() - start
            return
        self._fit_model(gradient_steps, batch_size, afresh=False)

    @property
    def next_training_is_fresh_fit(self) -> bool:
        """Whether the next :meth:`train` is a periodic fresh fit (``fitting.refit_every``)."""
        every = self.fitting.refit_every
        return bool(every and self.n_trainings and self.n_trainings % every == 0)

    def _check_fit_after_learn(self, method: str, gradient_steps: Any, why: str = "") -> None:
        """The checks of a fit called after :meth:`learn` (``refit_model``,
        ``fit_drop_risk``), and a logger for a loaded agent that has not learned here."""
        if (
            isinstance(gradient_steps, bool)
            or int(gradient_steps) != gradient_steps
            or gradient_steps < 1
        ):
            raise ValueError(f"gradient_steps must be a whole number >= 1, got {gradient_steps}")
        if getattr(self, "_learn_start", None) is not None:
            raise RuntimeError(f"{method}() is for after learn(), not inside it (a callback){why}")
        if not hasattr(self, "_logger"):
            # A silent logger, not marked as the user's own, so a later learn() still
            # sets up its stdout/TensorBoard logging.
            self._logger = Logger(folder=None, output_formats=[])

    def refit_model(self, gradient_steps: int, batch_size: int | None = None) -> None:
        """Re-initialize the model and fit it afresh on the whole buffer.

        Exactly ``gradient_steps`` steps (as many epochs as that takes), the normalizer
        refitted, the optimizer new; otherwise as :meth:`train`. A model warm-started
        through a long run with capped trainings fits its own buffer worse than a fresh
        one trained on it once: on the ``cpu`` preset's 120-minute Baoding-Big runs a
        fresh fit planned with more rotation (docs/results.md, "The model on the
        same data"). Call it after :meth:`learn`, before evaluating or saving; its
        time is added to :attr:`training_seconds`. The learning rate is the
        schedule's start value; the drop-risk classifier, if any, trains on as in
        :meth:`train`.

        :param gradient_steps: gradient steps of the fresh fit (>= 1).
        :param batch_size: minibatch size (default: ``batch_size``).
        """
        self._check_fit_after_learn("refit_model", gradient_steps,
                                    ": learn() would count its time twice")  # fmt: skip
        start = time.perf_counter()
        # every epoch takes at least one step, so the cap is what stops it
        self._fit_model(int(gradient_steps), batch_size, afresh=True, epochs=int(gradient_steps))
        self.training_seconds += time.perf_counter() - start
        self.logger.dump(self.num_timesteps)

    def _fit_model(
        self,
        gradient_steps: int | None,
        batch_size: int | None,
        afresh: bool,
        epochs: int | None = None,
    ) -> None:
        start = time.perf_counter()
        data = self.replay_buffer.transitions()
        if data["obs"].shape[0] < 2:
            raise RuntimeError("the replay buffer holds fewer than 2 transitions to train on")
        held_out = held_out_rows(data["trajectory"])

        def tensors(mask: np.ndarray) -> tuple[torch.Tensor, ...]:
            return tuple(
                torch.as_tensor(data[k][mask].reshape(int(mask.sum()), -1),
                                dtype=torch.float32, device=self.device)
                for k in ("obs", "action", "next_obs")
            )  # fmt: skip

        train_obs, train_act, train_next = self._augmented(*tensors(~held_out))
        successor = None
        if self.experimental.loss_horizon > 1:
            # Held-out trajectories leave whole, so every chain stays inside the training
            # rows; each symmetry image of a trajectory is its own trajectory.
            train_rows = ~held_out
            chain = successor_index(data["trajectory"][train_rows], data["step"][train_rows])
            copies = train_obs.shape[0] // chain.shape[0]
            size = chain.shape[0]
            images = [np.where(chain >= 0, chain + k * size, -1) for k in range(copies)]
            successor = torch.as_tensor(np.concatenate(images), device=self.device)
        dynamics = self.policy.dynamics
        update = self.model_settings.normalizer_update or (
            "refit" if self.fitting.reinitialize_model else "preserve"
        )
        # fresh weights owe nothing to the old statistics
        dynamics.refit_normalizer(train_obs, train_act, train_next, "refit" if afresh else update)
        first = self.n_trainings == 0
        if afresh:
            if epochs is None:
                raise ValueError("a fresh fit needs its number of epochs")
            dynamics.reset_parameters()
            # Fresh weights start at the schedule's start, also inside learn(): a
            # schedule decayed to about 0 would leave them untrained.
            self.policy.reset_optimizer(self.lr_schedule(1.0))
            self.logger.record("train/learning_rate", self.lr_schedule(1.0))
            cap = gradient_steps  # the caller sets the epochs and the cap (None: no cap)
        else:
            if epochs is not None:
                raise ValueError("only a fresh fit takes its number of epochs")
            if self.fitting.reinitialize_model and not first:
                dynamics.reset_parameters()
                self.policy.reset_optimizer(self.lr_schedule(self._current_progress_remaining))
            every = self.experimental.shrink_perturb_every
            shrink = bool(every) and not first and self.n_trainings % every == 0
            if shrink:
                dynamics.shrink_perturb(self.experimental.shrink_perturb_mix)
            self.logger.record("train/shrink_perturb", int(shrink))
            self._update_learning_rate(self.policy.optimizer)
            cap = gradient_steps if gradient_steps is not None else self.fitting.max_gradient_steps
            epochs = self.fitting.first_epochs if first else self.fitting.n_epochs
        optimizer = self.policy.optimizer
        row_weight = self._pre_drop_weights(data, ~held_out, train_obs.shape[0])
        fit = fit_dynamics(dynamics, optimizer, train_obs, train_act, train_next, epochs,
                           batch_size or self.batch_size, self._train_rng, cap,
                           compute_dtype=self.policy.compute_dtype,
                           noise_to_signal=self.fitting.train_noise,
                           horizon=self.experimental.loss_horizon,
                           successor=successor, member_batches=self.fitting.member_batches,
                           row_weight=row_weight)  # fmt: skip
        size, steps, epochs_done, epoch_losses = train_obs.shape[0], *fit
        self.n_trainings += 1
        self._n_updates += steps
        log = self.logger.record
        log("train/model_loss", float(np.mean(epoch_losses)))
        if held_out.any():
            log("train/model_val_loss", self._validation_loss(*tensors(held_out)))
        log("train/iteration", self.n_trainings - 1)
        log("train/epochs", epochs_done)
        log("train/fresh_fit", int(afresh))
        log("train/gradient_steps", steps)
        log("train/datapoints", size + int(held_out.sum()))
        log("train/n_updates", self._n_updates, exclude="tensorboard")
        if self.policy.drop_risk is not None:
            self._fit_drop_risk(data, ~held_out)
        log("time/train_s", time.perf_counter() - start)

    def fit_drop_risk(
        self,
        gradient_steps: int = 20_000,
        lookahead: int | None = None,
        batch_size: int | None = None,
    ) -> float:
        """Learn the drop-risk classifier afresh from the replay buffer's real drops.

        Gives a trained agent the learned drop risk without retraining its model: the
        dynamics model is untouched, and so is every planning setting (plan with it by
        ``set_planning(drop_risk_weight=w)`` or ``ptl evaluate --plan
        drop_risk_weight=w`` on the saved agent). An agent without a classifier gets one
        (saved with it from now on); one with a classifier gets a new one. It trains on
        the model's training trajectories (the held-out tenth left out), with the same
        labels and symmetry images as during :meth:`learn`. Call it after :meth:`learn`
        and a loaded agent's :meth:`load_replay_buffer`.

        :param gradient_steps: class-balanced minibatch steps (>= 1); :meth:`learn`
            gives each training 300, so a long run's classifier has seen about 100,000.
        :param lookahead: steps ahead within which a drop counts; None: the agent's (5).
        :param batch_size: minibatch size (default: ``batch_size``).
        :return: the last minibatch's loss.
        :raises RuntimeError: the buffer has no drop, or nothing but drops, to learn from.
        """
        self._check_fit_after_learn("fit_drop_risk", gradient_steps)
        data = self.replay_buffer.transitions()
        if data["obs"].shape[0] < 2:
            raise RuntimeError(
                "the replay buffer holds fewer than 2 transitions to learn from "
                "(load the agent's buffer with load_replay_buffer first)"
            )
        lookahead = check_lookahead(
            self.policy.drop_risk_lookahead if lookahead is None else lookahead
        )
        held_out = held_out_rows(data["trajectory"])
        labels = drop_labels(data["done"], data["trajectory"], lookahead)[~held_out]
        if labels.min() == labels.max():
            kind = "drops only" if labels.min() else "no drop"
            raise RuntimeError(f"the replay buffer's training trajectories hold {kind}: the "
                               "classifier has nothing to tell apart, and the agent was left "
                               "as it was")  # fmt: skip
        with torch.random.fork_rng():
            # the classifier's initial weights follow the agent's seed, not the global RNG
            torch.manual_seed(0 if self.seed is None else int(self.seed))
            self.policy.add_drop_risk_classifier(lookahead)
        # the classifier is saved with the agent from now on
        self._use_settings(dataclasses.replace(self.settings(),
                                               experimental=self.policy.experimental))  # fmt: skip
        loss = self._fit_drop_risk(data, ~held_out, int(gradient_steps), batch_size)
        self.logger.dump(self.num_timesteps)
        return loss

    def _fit_drop_risk(
        self,
        data: dict[str, np.ndarray],
        mask: np.ndarray,
        steps: int = DROP_RISK_STEPS,
        batch_size: int | None = None,
    ) -> float:
        """Fit the drop-risk classifier on the real drops of the training trajectories."""
        policy = self.policy
        labels = drop_labels(data["done"], data["trajectory"], policy.drop_risk.lookahead)
        states = torch.as_tensor(data["next_obs"][mask].reshape(int(mask.sum()), -1),
                                 dtype=torch.float32, device=self.device)  # fmt: skip
        targets = torch.as_tensor(labels[mask], device=self.device)
        states, copies = self._with_images(states)
        targets = targets.repeat(copies)
        loss = policy.drop_risk.fit(states, targets, policy.drop_risk_optimizer, steps,
                                    batch_size or self.batch_size, self._train_rng)  # fmt: skip
        if math.isfinite(loss):
            policy.drop_risk_fitted.fill_(True)
        self.logger.record("train/drop_risk_loss", loss)
        self.logger.record("train/drop_fraction", float(targets.mean()))
        return loss

    def _pre_drop_weights(
        self, data: dict[str, np.ndarray], mask: np.ndarray, rows: int
    ) -> torch.Tensor | None:
        """The weights in the model's loss (``experimental.pre_drop_weight``) of the
        ``rows`` training rows (the transitions of ``mask`` and their symmetry images),
        or None."""
        if self.experimental.pre_drop_weight == 1.0:
            return None
        lookahead = self.experimental.drop_risk_lookahead
        soon = drop_labels(data["done"], data["trajectory"], lookahead)[mask]
        weight = torch.as_tensor(
            1.0 + (self.experimental.pre_drop_weight - 1.0) * soon, device=self.device
        )
        # the symmetry images follow the rows in the same order (see _augmented)
        return weight.repeat(rows // weight.shape[0])

    def _augmented(
        self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The transitions plus their images under the task's symmetries (PDDM's ball swap)."""
        obs_all, copies = self._with_images(obs)
        next_all, _ = self._with_images(next_obs)
        return obs_all, actions.repeat(copies, 1), next_all

    def _with_images(self, states: torch.Tensor) -> tuple[torch.Tensor, int]:
        """States (N, obs) followed by their images under the symmetries, and the copy count."""
        if not self.fitting.symmetry_augmentation or not self.observation_symmetries:
            return states, 1
        perms = [torch.as_tensor(p, device=states.device) for p in self.observation_symmetries]
        return torch.cat([states, *(states[:, p] for p in perms)]), len(perms) + 1

    @torch.no_grad()
    def _validation_loss(
        self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor
    ) -> float:
        dynamics = self.policy.dynamics
        total = 0.0
        for i in range(0, obs.shape[0], _EVAL_CHUNK):
            chunk = slice(i, i + _EVAL_CHUNK)
            n = obs[chunk].shape[0]
            total += dynamics.loss(obs[chunk], actions[chunk], next_obs[chunk]).item() * n
        return total / obs.shape[0] / dynamics.ensemble_size


def successor_index(trajectory: np.ndarray, step: np.ndarray) -> np.ndarray:
    """For each transition the index of the next one in its trajectory, or -1.

    ``trajectory`` and ``step`` (N,) are each transition's trajectory id and its index
    within that trajectory (as in :meth:`TrajectoryReplayBuffer.transitions`), in any
    order; a missing step (a gap) also ends the chain.
    """
    trajectory, step = np.asarray(trajectory), np.asarray(step)
    order = np.lexsort((step, trajectory))
    follows = (trajectory[order][1:] == trajectory[order][:-1]) & (
        step[order][1:] == step[order][:-1] + 1
    )
    successor = np.full(trajectory.shape[0], -1, dtype=np.int64)
    successor[order[:-1][follows]] = order[1:][follows]
    return successor


def transition_windows(
    successor: torch.Tensor, start: torch.Tensor, horizon: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows (horizon, B) of the windows that begin at rows ``start``, and their validity.

    Row t of window b is the t-th successor of ``start[b]``; past its trajectory's end
    the row is 0 and marked invalid.
    """
    rows, valid = [start], [torch.ones_like(start, dtype=torch.bool)]
    for _ in range(horizon - 1):
        nxt = torch.where(valid[-1], successor[rows[-1]], -1)
        valid.append(nxt >= 0)
        rows.append(nxt.clamp(min=0))
    return torch.stack(rows), torch.stack(valid)


def fit_dynamics(
    model: EnsembleDynamics,
    optimizer: torch.optim.Optimizer,
    obs: torch.Tensor,
    actions: torch.Tensor,
    next_obs: torch.Tensor,
    epochs: int,
    batch_size: int,
    rng: np.random.Generator,
    max_steps: int | None = None,
    compute_dtype: torch.dtype = torch.float32,
    noise_to_signal: float = 0.0,
    horizon: int = 1,
    successor: torch.Tensor | None = None,
    member_batches: str = "shared",
    row_weight: torch.Tensor | None = None,
) -> tuple[int, int, list[float]]:
    """PDDM's training loop: per epoch one shuffle, minibatches shared by all members
    (or each member's own, ``member_batches``).

    ``floor(N / batch_size)`` minibatches per epoch (at least one), eq. 7 summed over
    members, one optimizer step each; stops early after ``max_steps`` steps. With
    ``compute_dtype=torch.bfloat16`` the forward and backward matmuls run under
    bfloat16 autocast; the weights, their gradients and the optimizer stay float32.

    With ``noise_to_signal > 0`` (PDDM: 0.01) every minibatch gets fresh Gaussian noise
    of that fraction of each dimension's std (the normalizer's) on the observations,
    the actions and the state changes it is trained to predict.

    With ``horizon > 1`` every minibatch row starts a window of up to ``horizon``
    consecutive transitions (``successor``: :func:`successor_index`) and the loss is
    :meth:`EnsembleDynamics.multistep_loss`, which trains the model on its own
    predictions as planning uses them. The noise then goes on the window's start
    state, its actions and its true next states.

    With ``member_batches="independent"`` each member shuffles the data on its own
    each epoch and trains on its own minibatches (same count and size), so the
    members differ by more than their initial weights.

    ``row_weight`` (N,), positive, weighs each transition's error in the loss (each
    minibatch's mean becomes a weighted mean; a window's steps carry their own rows'
    weights); None weighs all alike.

    :return: gradient steps taken, epochs begun, and the last epoch's per-member losses.
    """
    if member_batches not in MEMBER_BATCHES:
        raise ValueError(f"member_batches must be one of {MEMBER_BATCHES}, got {member_batches!r}")
    if not math.isfinite(noise_to_signal) or noise_to_signal < 0:
        raise ValueError(f"noise_to_signal must be a finite number >= 0, got {noise_to_signal}")
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be a whole number >= 1, got {horizon}")
    if horizon > 1 and (successor is None or successor.shape != obs.shape[:1]):
        raise ValueError(
            f"horizon {horizon} needs successor, one index per transition ({obs.shape[0]}), "
            f"got {None if successor is None else tuple(successor.shape)}"
        )
    if row_weight is not None and (
        row_weight.shape != obs.shape[:1]
        or not bool(torch.isfinite(row_weight).all())
        or bool((row_weight <= 0).any())
    ):
        raise ValueError(f"row_weight must hold one finite weight > 0 per transition "
                         f"({obs.shape[0]}), got shape {tuple(row_weight.shape)}")  # fmt: skip
    size = obs.shape[0]
    norm = model.normalizer
    noise_gen = torch.Generator(device=obs.device)
    if noise_to_signal > 0:  # drawn only then, so noise-free training shuffles as before
        noise_gen.manual_seed(int(rng.integers(2**63 - 1)))

    def noisy(x: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        noise = torch.randn(x.shape, generator=noise_gen, device=x.device, dtype=x.dtype)
        return x + noise_to_signal * std * noise

    batch = min(batch_size, size)
    n_batches = max(1, size // batch)
    model.train(True)
    autocast = torch.autocast(
        obs.device.type, dtype=torch.bfloat16, enabled=compute_dtype == torch.bfloat16
    )
    steps, epochs_done, epoch_losses = 0, 0, []
    for _ in range(epochs):
        if member_batches == "shared":
            order = torch.as_tensor(rng.permutation(size), device=obs.device)
        else:
            rows = np.tile(np.arange(size), (model.ensemble_size, 1))
            order = torch.as_tensor(rng.permuted(rows, axis=1), device=obs.device)
        epoch_losses = []
        epochs_done += 1
        for b in range(n_batches):
            idx = order[..., b * batch : (b + 1) * batch]  # (B,) or (E, B)
            if horizon > 1:
                with autocast:
                    loss = _window_loss(model, obs, actions, next_obs, successor, idx,
                                        horizon, noise_to_signal, noisy, row_weight)  # fmt: skip
            else:
                batch_obs, batch_act, batch_next = obs[idx], actions[idx], next_obs[idx]
                if noise_to_signal > 0:
                    delta = noisy(batch_next - batch_obs, norm.delta_std)
                    batch_obs = noisy(batch_obs, norm.obs_std)
                    batch_act = noisy(batch_act, norm.action_std)
                    batch_next = batch_obs + delta
                batch_weight = None if row_weight is None else row_weight[idx]
                with autocast:
                    loss = model.loss(batch_obs, batch_act, batch_next, batch_weight)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            epoch_losses.append(loss.item() / model.ensemble_size)
            steps += 1
            if max_steps is not None and steps >= max_steps:
                model.train(False)
                return steps, epochs_done, epoch_losses
    model.train(False)
    return steps, epochs_done, epoch_losses


def _window_loss(
    model: EnsembleDynamics,
    obs: torch.Tensor,
    actions: torch.Tensor,
    next_obs: torch.Tensor,
    successor: torch.Tensor,
    start: torch.Tensor,
    horizon: int,
    noise_to_signal: float,
    noisy: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    row_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """The multi-step loss of the windows beginning at rows ``start``.

    The training noise shifts each window as a whole (the start state's noise carries
    into every true state after it) and perturbs each step's state change, so its
    first step gets exactly the one-step loss's noise.
    """
    rows, valid = transition_windows(successor, start, horizon)
    start_obs, window_actions, window_next = obs[start], actions[rows], next_obs[rows]
    if noise_to_signal > 0:
        norm = model.normalizer
        true_states = torch.cat([start_obs.unsqueeze(0), window_next])
        deltas = noisy(true_states[1:] - true_states[:-1], norm.delta_std)
        start_obs = noisy(start_obs, norm.obs_std)
        window_next = start_obs + deltas.cumsum(dim=0)
        window_actions = noisy(window_actions, norm.action_std)
    window_weight = None if row_weight is None else row_weight[rows]
    return model.multistep_loss(start_obs, window_actions, window_next, valid, window_weight)
