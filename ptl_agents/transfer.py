"""Progressive transfer (paper Sec. III-C/D, Algorithms 1-2): a target agent built
from a trained source, its selected source data and their removal.

A part of :class:`~ptl_agents.PTLAgent` (its mixin); read together with ``ptl.py``.
"""

from __future__ import annotations

import inspect
import math
import pathlib
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from stable_baselines3.common.type_aliases import GymEnv

from ptl_agents.buffers import PriorityTrajectoryReplayBuffer, TrajectoryReplayBuffer
from ptl_agents.checkpoints import _check_same_spaces, read_replay_buffer, with_dynamics
from ptl_agents.models import ensemble_members
from ptl_agents.policies import KEEP
from ptl_agents.pretrained import is_pretrained_name, pretrained_files
from ptl_agents.progressive import PROGRESSIVE_METHODS, ProgressiveDynamics
from ptl_agents.settings import (
    FLAT_KEYS,
    TOP_LEVEL_KEYS,
    TRANSFER_RESETS,
    Settings,
    TransferSettings,
    flat_key_error,
)

if TYPE_CHECKING:
    from ptl_agents.ptl import PTLAgent

#: The groups a transfer that reuses the source's networks (ptl, pnn, pnn_v1,
#: finetune) must share with the source: these fields of ``model``.
SOURCE_NETWORK_KEYS = ("ensemble_size", "net_arch")


def _plain_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


class ProgressiveTransfer:
    """Progressive transfer, Algorithms 1-2 (mixed into :class:`~ptl_agents.PTLAgent`)."""

    @classmethod
    def transfer(
        cls,
        source: str | pathlib.Path | PTLAgent,
        env: GymEnv | str,
        transfer: TransferSettings | dict[str, Any] | None = None,
        *,
        source_replay_buffer: str | pathlib.Path | TrajectoryReplayBuffer | None = None,
        **agent_kwargs: Any,
    ) -> PTLAgent:
        """A target agent built from a trained source agent; it does not step the env.

        The model is built per ``transfer.method`` (see
        :class:`~ptl_agents.progressive.ProgressiveDynamics`): ``"ptl"``, ``"pnn"``,
        ``"pnn_v1"`` (frozen source column plus a new target column), ``"finetune"``
        (the source weights, all trained) or ``"scratch"`` (random init). The source's
        replay buffer goes into the target's
        :class:`~ptl_agents.buffers.PriorityTrajectoryReplayBuffer` tagged ``"source"``,
        and only the trajectories that ``transfer.selection`` picks are kept
        (``"priority"``: Algorithm 1; ``"uniform"``; ``"none"``: no source experience,
        Table IV's "Scratch"). ``learn()`` then collects random target rollouts and
        iterates as Algorithm 2; after each MPC iteration the lowest-priority
        ``source_removal_fraction`` of the selected source trajectories is deleted (so
        with 0.05 the source data is gone after 20 iterations).

        :param source: a :class:`PTLAgent`, the path of its checkpoint, or the name of a
            shipped pretrained agent (``"baoding-big"``; see :mod:`ptl_agents.pretrained`),
            whose replay buffer is then the default ``source_replay_buffer``.
        :param env: the target env (or its id).
        :param transfer: :class:`~ptl_agents.settings.TransferSettings` (or its dict):
            method, selection, sample ratio, removal, priorities, and the source members
            the target is built on (``source_members``: of a pooled source, ``[0, 1, 2]``
            is its first run; the target's ensemble size is then 3).
        :param source_replay_buffer: the source's buffer or the path of its file (``.npz``
            arrays, or a pickle, read with a warning); None uses no source data.
        :param agent_kwargs: other :class:`PTLAgent` keywords. Every setting not given
            is the source's (:meth:`settings`), except :data:`TRANSFER_RESETS`
            (``fitting.reinitialize_model`` False, ``fitting.refit_every`` and
            ``experimental.shrink_perturb_every`` 0: given, they re-initialize the
            target's own weights, so ``"finetune"`` refuses them). A group given as a
            dict overlays the source's group; as a settings object it replaces it. The
            target's training rollouts get a restarted copy of the source's action
            noise; ``collection={"action_noise": 0}`` turns it off (and its correlation).
        """
        config = TransferSettings.coerce(transfer)
        keywords = inspect.signature(cls.__init__).parameters
        old = sorted(k for k in agent_kwargs if k in FLAT_KEYS and k not in keywords)
        if old:
            raise TypeError(f"PTLAgent.transfer got the flat keyword {old[0]!r}: "
                            f"{flat_key_error(old[0])}")  # fmt: skip
        for key in TransferSettings.field_names():
            if key in agent_kwargs:
                raise TypeError(f"PTLAgent.transfer got {key!r}: it is a field of the "
                                f"transfer settings now, transfer={{{key!r}: ...}}")  # fmt: skip
        method, selection = config.method, config.selection
        device = agent_kwargs.get("device", "auto")
        if is_pretrained_name(source):
            files = pretrained_files(source)  # checked against the recorded hashes
            if source_replay_buffer is None and selection != "none":
                source_replay_buffer = files["buffer"]
            source = files["agent"]
        src = source if isinstance(source, cls) else cls.load(source, device=device)
        if config.source_members is not None:
            if isinstance(src.policy.dynamics, ProgressiveDynamics):
                raise ValueError(
                    "transfer.source_members takes members of a plain source ensemble; this "
                    "source is itself a transferred (progressive) agent"
                )
            try:
                members = ensemble_members(src.policy.dynamics, config.source_members)
            except ValueError as error:
                raise ValueError(f"transfer.source_members: {error}") from None
            # a caller's agent keeps its model
            src = with_dynamics(src, members, copy=src is source)
        kwargs = src._transfer_kwargs(agent_kwargs)
        if method in (*PROGRESSIVE_METHODS, "finetune"):
            for key in SOURCE_NETWORK_KEYS:
                theirs = getattr(src.model_settings, key)
                ours = getattr(kwargs["model"], key)
                if ours != theirs:
                    raise ValueError(
                        f"method {method!r} reuses the source's networks, so model.{key} must "
                        f"be the source's {_plain_value(theirs)}, got {_plain_value(ours)}"
                    )
        fitting, experimental = kwargs["fitting"], kwargs["experimental"]
        if method == "finetune" and (fitting.reinitialize_model or fitting.refit_every
                                     or experimental.shrink_perturb_every):  # fmt: skip
            raise ValueError("method 'finetune' cannot use fitting.reinitialize_model=True, "
                             "fitting.refit_every > 0 or experimental.shrink_perturb_every > "
                             "0: each discards (some of) the source's weights")  # fmt: skip
        policy_kwargs = {**kwargs.pop("policy_kwargs", {}), "model_method": method}
        buffer_kwargs = {
            **kwargs.pop("replay_buffer_kwargs", {}),
            "lambda1": config.lambda1,
            "rho": config.rho,
            "priority_formula": config.priority_formula,
            "selection": selection,
        }
        agent = cls(
            "MPCPolicy",
            env,
            replay_buffer_class=kwargs.pop("replay_buffer_class", PriorityTrajectoryReplayBuffer),
            replay_buffer_kwargs=buffer_kwargs,
            policy_kwargs=policy_kwargs,
            **kwargs,
        )
        _check_same_spaces(src, agent)
        dynamics, src_dynamics = agent.policy.dynamics, src.policy.dynamics
        if method in PROGRESSIVE_METHODS:
            dynamics.source.load_state_dict(src_dynamics.state_dict())
        elif method == "finetune":
            dynamics.load_state_dict(src_dynamics.state_dict())
        agent.policy.reset_optimizer(agent.lr_schedule(1))
        n_selected = 0
        if source_replay_buffer is not None and selection != "none":
            n_selected = agent._take_source_data(source_replay_buffer, config.sample_ratio)
        agent.transfer_config = {
            **config.to_dict(),
            "source": str(source) if not isinstance(source, cls) else "PTLAgent",
            "selected_source_trajectories": n_selected,
        }
        return agent

    def _transfer_kwargs(self, given: dict[str, Any]) -> dict[str, Any]:
        """The keywords of a target built from this agent: its settings, then
        :data:`TRANSFER_RESETS`, then what the call gives (see :meth:`transfer`)."""
        kwargs = dict(given)
        base = self.settings()
        for name in ("model", "fitting", "planner", "collection", "experimental"):
            group = getattr(base, name).overlay(TRANSFER_RESETS.get(name))
            value = kwargs.get(name)
            if isinstance(value, Settings):
                group = value
            elif value is not None:
                group = group.overlay(value)
            kwargs[name] = group
        # the evaluation planner keeps what it changed of the source's planner
        evaluation = base.evaluation_planner
        carried = None if evaluation is None else kwargs["planner"].overlay(
            evaluation.changes_from(base.planner)
        )  # fmt: skip
        value = kwargs.get("evaluation_planner", KEEP)
        if isinstance(value, Mapping):
            carried = (carried or kwargs["planner"]).overlay(value)
        elif not (isinstance(value, str) and value == KEEP):
            carried = value  # None or a PlannerSettings
        kwargs["evaluation_planner"] = carried
        for name in TOP_LEVEL_KEYS:
            kwargs.setdefault(name, getattr(base, name))
        noise_given = "action_noise" in kwargs or "action_noise" in (given.get("collection") or {})
        correlation_given = "action_noise_correlation" in (given.get("experimental") or {})
        if not kwargs["collection"].action_noise and not correlation_given:
            # noise turned off: its correlation goes with it
            kwargs["experimental"] = kwargs["experimental"].overlay({"action_noise_correlation": 0})
        if not noise_given and self.action_noise is not None and not self.collection.action_noise:
            kwargs["action_noise"] = self._fresh_action_noise()  # an ActionNoise of one's own
        return kwargs

    def _take_source_data(self, source_buffer: Any, sample_ratio: float) -> int:
        """Copy the source trajectories in (tagged "source"), keep the selected ones."""
        if not isinstance(source_buffer, TrajectoryReplayBuffer):
            source_buffer = read_replay_buffer(source_buffer, self.observation_space,
                                               self.action_space, self.device)  # fmt: skip
        if not isinstance(source_buffer, TrajectoryReplayBuffer):
            raise TypeError(
                f"source_replay_buffer must be a TrajectoryReplayBuffer (or its pickle), got "
                f"{type(source_buffer).__name__}"
            )
        if source_buffer.obs_shape != self.replay_buffer.obs_shape:
            raise ValueError(
                f"the source replay buffer holds observations of shape {source_buffer.obs_shape}, "
                f"the target env's are {self.replay_buffer.obs_shape}"
            )
        buffer = self.replay_buffer
        source_ids = [int(t) for t in source_buffer.valid_trajectory_ids()]
        if not isinstance(buffer, PriorityTrajectoryReplayBuffer) or not source_ids:
            buffer.origin = "source"
            for tid in source_ids:
                buffer.insert_trajectory(source_buffer.trajectory_steps(tid))
            buffer.origin = "target"
            return len(source_ids)
        # Select in a staging buffer with the same selection settings, then copy in only
        # the selected: the target buffer (and each checkpoint of it) then holds the 10 %
        # that is trained on, not every source step with 90 % of them marked removed.
        staging = PriorityTrajectoryReplayBuffer(
            max(1, int(sum(source_buffer._traj["length"][t] for t in source_ids))),
            self.observation_space, self.action_space, "cpu",
            final_steps=buffer.final_steps, lambda1=buffer.lambda1, rho=buffer.rho,
            priority_formula=buffer.priority_formula, selection=buffer.selection,
            hand_obs_indices=buffer.hand_obs_indices,
        )  # fmt: skip
        staging.origin = "source"
        for tid in source_ids:
            staging.insert_trajectory(source_buffer.trajectory_steps(tid))
        selected = staging.select(sample_ratio, rng=np.random.default_rng(self.seed))
        buffer.origin = "source"
        for tid in np.sort(selected):  # in the source's order
            buffer.insert_trajectory(staging.trajectory_steps(int(tid)))
        buffer.origin = "target"
        return int(selected.size)

    def _remove_outdated_source(self) -> None:
        """Algorithm 2's deletion of source data: a fixed share per iteration, lowest PV first."""
        config = self.transfer_config
        if config is None or config["source_removal_fraction"] == 0:
            return
        summaries = self.replay_buffer.trajectory_summaries()
        is_source = summaries["origin"] == "source"
        if not is_source.any():
            return
        n_remove = math.ceil(
            config["source_removal_fraction"] * config["selected_source_trajectories"]
        )
        ids = summaries["id"][is_source]
        if isinstance(self.replay_buffer, PriorityTrajectoryReplayBuffer):
            order = np.argsort(self.replay_buffer.priority_values()[is_source], kind="stable")
        else:
            order = np.arange(ids.size)  # oldest first
        self.replay_buffer.remove_trajectories(ids[order[:n_remove]])

    def _record_transfer(self) -> None:
        summaries = self.replay_buffer.trajectory_summaries()
        is_source = summaries["origin"] == "source"
        lengths = summaries["length"]
        self.logger.record("transfer/source_transitions", int(lengths[is_source].sum()))
        self.logger.record("transfer/target_transitions", int(lengths[~is_source].sum()))
        self.logger.record("transfer/source_trajectories", int(is_source.sum()))
        alphas = getattr(self.policy.dynamics, "alphas", None)
        if alphas is not None:
            for i, alpha in enumerate(alphas.detach().cpu().tolist()):
                self.logger.record(f"transfer/alpha_{i + 1}", alpha)
