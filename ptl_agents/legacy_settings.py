"""The flat keywords of before 2026-12-23 (before the settings groups), read as the groups.

Checkpoints, registry entries and configs written before the groups set flat keywords
(``n_samples=300``, ``planner_kwargs={...}``, ``deterministic_planning={...}``).
:data:`FLAT_KEYS` maps each to its dotted path now (``planner.n_samples``) and
:func:`regroup` turns a flat mapping into the grouped one it means; :func:`moved_hint`
and :func:`flat_key_error` name the new path when an old key is given where only the
groups are read.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ptl_agents.settings_checks import SettingsError

#: :class:`~ptl_agents.PTLAgent`'s attributes of the flat settings of before the groups,
#: read from an old checkpoint (the agent's own copies of the policy's ``planner``, ``horizon``,
#: ``n_samples`` and ``ensemble_size`` are dropped: the policy's are the settings).
FLAT_AGENT_ATTRIBUTES = (
    "planner", "horizon", "n_samples", "ensemble_size", "n_epochs", "n_initial_epochs",
    "max_gradient_steps", "reinitialize_model", "refit_every", "refit_epochs",
    "shrink_perturb_every", "shrink_perturb_mix", "n_random_rollouts",
    "random_rollout_length", "rollouts_per_iteration", "random_phase_in_steps",
    "random_steps_per_iteration", "pre_drop_restarts", "pre_drop_lookback",
    "pre_drop_restart_steps", "pre_drop_restart_noise", "symmetry_augmentation",
    "train_noise", "loss_horizon", "member_batches", "pre_drop_weight", "normalizer_update",
    "known_targets", "exploration_kwargs",
)  # fmt: skip
FLAT_POLICY_COPIES = ("planner", "horizon", "n_samples", "ensemble_size")
#: The policy keywords of the flat settings, and MPCPolicy's defaults of then where
#: they differed from the agent's (a checkpoint without the key was built with it).
FLAT_POLICY_KEYS = (
    "ensemble_size", "net_arch", "planner", "horizon", "n_samples", "planner_kwargs",
    "weight_init", "risk_aversion", "drop_risk_weight", "drop_risk_lookahead",
    "drop_risk_classifier", "drop_margin", "target_lead", "deterministic_planning",
)  # fmt: skip
FLAT_POLICY_DEFAULTS = {"weight_init": "torch"}
#: Each flat :class:`~ptl_agents.PTLAgent` keyword (and CLI key) of before the groups ->
#: its dotted path now. :func:`regroup` reads old checkpoints, registry entries and
#: saved configs through it; the CLI names the new path for an old key.
FLAT_KEYS: dict[str, str] = {
    "planner": "planner.kind",
    "horizon": "planner.horizon",
    "n_samples": "planner.n_samples",
    "planner_kwargs": "planner.kwargs",
    "risk_aversion": "planner.risk_aversion",
    "known_targets": "planner.known_targets",
    "target_lead": "planner.target_lead",
    "deterministic_planning": "evaluation_planner",
    "ensemble_size": "model.ensemble_size",
    "net_arch": "model.net_arch",
    "weight_init": "model.weight_init",
    "normalizer_update": "model.normalizer_update",
    "n_epochs": "fitting.n_epochs",
    "n_initial_epochs": "fitting.n_initial_epochs",
    "max_gradient_steps": "fitting.max_gradient_steps",
    "reinitialize_model": "fitting.reinitialize_model",
    "refit_every": "fitting.refit_every",
    "refit_epochs": "fitting.refit_epochs",
    "train_noise": "fitting.train_noise",
    "symmetry_augmentation": "fitting.symmetry_augmentation",
    "member_batches": "fitting.member_batches",
    "n_random_rollouts": "collection.n_random_rollouts",
    "random_rollout_length": "collection.random_rollout_length",
    "rollouts_per_iteration": "collection.rollouts_per_iteration",
    "random_steps_per_iteration": "collection.random_steps_per_iteration",
    "action_noise": "collection.action_noise",
    "exploration_kwargs": "collection.exploration_kwargs",
    "pre_drop_restarts": "collection.pre_drop_restarts",
    "pre_drop_lookback": "collection.pre_drop_lookback",
    "pre_drop_restart_steps": "collection.pre_drop_restart_steps",
    "pre_drop_restart_noise": "collection.pre_drop_restart_noise",
    "random_phase_in_steps": "experimental.random_phase_in_steps",
    "action_noise_correlation": "experimental.action_noise_correlation",
    "shrink_perturb_every": "experimental.shrink_perturb_every",
    "shrink_perturb_mix": "experimental.shrink_perturb_mix",
    "loss_horizon": "experimental.loss_horizon",
    "pre_drop_weight": "experimental.pre_drop_weight",
    "drop_margin": "experimental.drop_margin",
    "drop_risk_weight": "experimental.drop_risk_weight",
    "drop_risk_lookahead": "experimental.drop_risk_lookahead",
    "drop_risk_classifier": "experimental.drop_risk_classifier",
}
#: The keys of the old ``deterministic_planning`` overlay -> their dotted paths now.
FLAT_EVALUATION_KEYS: dict[str, str] = {
    "n_samples": "evaluation_planner.n_samples",
    "planner_kwargs": "evaluation_planner.kwargs",
    "risk_aversion": "evaluation_planner.risk_aversion",
    "target_lead": "evaluation_planner.target_lead",
    "drop_risk_weight": "experimental.evaluation_drop_risk_weight",
    "drop_margin": "experimental.evaluation_drop_margin",
}
#: Flat settings that no longer exist -> the value at which they did nothing. An old
#: checkpoint or config that set one to another value is refused (it would describe an
#: agent this code cannot build); at that value it loads.
REMOVED: dict[str, Any] = {}
#: The top-level keywords that kept their names.
TOP_LEVEL_KEYS = ("learning_rate", "batch_size", "buffer_size", "precision", "termination_penalty")


def moved_hint(key: str, group: str | None = None) -> str:
    """`` (the settings are grouped now: n_samples is planner.n_samples)`` for an old
    flat key that is not a field of ``group``, else ''; ends an unknown-key message."""
    path = FLAT_KEYS.get(key)
    if path is not None and path.split(".")[0] != group:
        return f" (the settings are grouped now: {key} is {path})"
    return ""


def regroup(flat: Mapping[str, Any]) -> dict[str, Any]:
    """Flat keywords of before the groups as the grouped mapping they mean now.

    Keys that kept their names (``learning_rate``, ..., and keys that are groups already)
    pass through; an old ``deterministic_planning`` overlay becomes a partial
    ``evaluation_planner`` (and the experimental evaluation drop terms). Values are not
    checked here: build :class:`AgentSettings` from the result to check them.

    :raises SettingsError: a key of :data:`REMOVED` set to another value than its own.
    """
    grouped: dict[str, Any] = {}

    def put(path: str, value: Any) -> None:
        head, _, rest = path.partition(".")
        if not rest:
            grouped[head] = value
        else:
            target = grouped.setdefault(head, {})
            if target is None:
                target = grouped[head] = {}
            target[rest] = value

    for key, value in flat.items():
        if key in REMOVED:
            if value != REMOVED[key]:
                raise SettingsError(
                    f"{key}={value!r}: this setting no longer exists (only its default "
                    f"{REMOVED[key]!r}, which changed nothing, can be read)",
                    key,
                )
            continue
        if key == "deterministic_planning":
            overlay = dict(value or {})
            if overlay:
                grouped.setdefault("evaluation_planner", {})
            for name, item in overlay.items():
                put(FLAT_EVALUATION_KEYS.get(name, f"evaluation_planner.{name}"), item)
        elif key in FLAT_KEYS and not (key == "planner" and isinstance(value, Mapping)):
            put(FLAT_KEYS[key], value)
        elif isinstance(value, Mapping) and key in grouped and isinstance(grouped[key], dict):
            grouped[key].update(value)
        else:
            grouped[key] = value
    return grouped


def flat_key_error(key: str) -> str | None:
    """The message for an old flat key (``n_samples``): where it is now, or None."""
    if key in FLAT_KEYS:
        return (
            f"{key} is now {FLAT_KEYS[key]} (the settings are grouped by concept: "
            f"model, fitting, planner, evaluation_planner, collection, experimental)"
        )
    if key in REMOVED:
        return f"{key} no longer exists"
    return None


__all__ = [
    "FLAT_AGENT_ATTRIBUTES",
    "FLAT_POLICY_COPIES",
    "FLAT_POLICY_DEFAULTS",
    "FLAT_POLICY_KEYS",
    "FLAT_EVALUATION_KEYS",
    "FLAT_KEYS",
    "REMOVED",
    "TOP_LEVEL_KEYS",
    "flat_key_error",
    "moved_hint",
    "regroup",
]
