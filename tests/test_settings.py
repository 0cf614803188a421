"""The settings groups: one check per group, dicts accepted, saved, loaded and transferred
whole; the flat settings of before the groups read through their mapping."""

import dataclasses
import inspect
import io
import json
import pathlib
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import yaml

from ptl_agents import PTLAgent
from ptl_agents import settings as settings_module
from ptl_agents.experimental import ExperimentalSettings
from ptl_agents.settings import (
    FLAT_KEYS,
    AgentSettings,
    CollectionSettings,
    FittingSettings,
    ModelSettings,
    PlannerSettings,
    SettingsError,
    TransferSettings,
    group_classes,
    regroup,
)

BIG, SMALL = "PTL-Baoding-Big-v0", "PTL-Baoding-Small-v0"
LEGACY_AGENT = pathlib.Path(__file__).with_name("data") / "legacy_agent_2026-12-23.zip"

#: A value other than the default for every setting, by its dotted path. A field added
#: to a group without an entry here fails :func:`test_every_setting_is_kept_by_save_load_
#: and_transfer`, so none can be forgotten by a checkpoint or a transfer.
NON_DEFAULT = {
    "learning_rate": 5e-4,
    "batch_size": 32,
    "buffer_size": 5000,
    "precision": "auto",
    "termination_penalty": 123.0,
    "model.ensemble_size": 2,
    "model.net_arch": (8,),
    "model.weight_init": "torch",
    "model.normalizer_update": "freeze",
    "fitting.n_epochs": 2,
    "fitting.n_initial_epochs": 3,
    "fitting.max_gradient_steps": 7,
    "fitting.reinitialize_model": False,
    "fitting.refit_every": 2,
    "fitting.refit_epochs": 3,
    "fitting.train_noise": 0.02,
    "fitting.symmetry_augmentation": False,
    "fitting.member_batches": "independent",
    "planner.kind": "cem",
    "planner.horizon": 3,
    "planner.n_samples": 12,
    "planner.kwargs": {"n_iterations": 2},
    "planner.risk_aversion": 0.5,
    "planner.known_targets": False,
    "planner.target_lead": 0.3,
    "evaluation_planner.n_samples": 20,
    "evaluation_planner.kwargs": {"n_iterations": 3, "sigma": 0.4},
    "evaluation_planner.risk_aversion": 1.0,
    "collection.n_random_rollouts": 3,
    "collection.random_rollout_length": 4,
    "collection.rollouts_per_iteration": 2,
    "collection.random_steps_per_iteration": 5,
    "collection.action_noise": 0.1,
    "collection.exploration_kwargs": {"hold": 3},
    "collection.pre_drop_restarts": 1,
    "collection.pre_drop_lookback": (2, 4),
    "collection.pre_drop_restart_steps": 3,
    "collection.pre_drop_restart_noise": 0.2,
    "experimental.random_phase_in_steps": False,
    "experimental.action_noise_correlation": 0.5,
    "experimental.shrink_perturb_every": 2,
    "experimental.shrink_perturb_mix": 0.3,
    "experimental.loss_horizon": 2,
    "experimental.pre_drop_weight": 2.0,
    "experimental.drop_margin": 0.01,
    "experimental.evaluation_drop_margin": 0.02,
    "experimental.drop_risk_weight": 0.1,
    "experimental.evaluation_drop_risk_weight": 0.2,
    "experimental.drop_risk_lookahead": 4,
    "experimental.drop_risk_classifier": True,
}
#: The two planners share kind and horizon; a target lead needs the known targets, so
#: the training planner leads them and the evaluation planner scores the prediction.
EVALUATION_AS_TRAINING = ("kind", "horizon", "target_lead")


def _non_default_settings() -> AgentSettings:
    groups: dict[str, dict] = {}
    top = {}
    for path, value in NON_DEFAULT.items():
        group, _, name = path.partition(".")
        if name:
            groups.setdefault(group, {})[name] = value
        else:
            top[group] = value
    groups["planner"].pop("known_targets")  # the lead needs them: evaluation drops them
    evaluation = {**groups["evaluation_planner"], "known_targets": False, "target_lead": None}
    groups["evaluation_planner"] = evaluation
    return AgentSettings(**top, **groups)


def _every_path(settings: AgentSettings) -> dict[str, object]:
    """Every setting by its dotted path (the evaluation planner's fields too)."""
    found = {}
    for field in dataclasses.fields(AgentSettings):
        value = getattr(settings, field.name)
        if dataclasses.is_dataclass(value):
            for inner in dataclasses.fields(value):
                found[f"{field.name}.{inner.name}"] = getattr(value, inner.name)
        elif field.name not in group_classes():
            found[field.name] = value
    return found


def test_every_setting_has_a_non_default_value_here():
    """The table above covers every field of every group: a new field must be added."""
    defaults = _every_path(AgentSettings(evaluation_planner={"n_samples": 1}))
    listed = set(NON_DEFAULT) | {f"evaluation_planner.{n}" for n in EVALUATION_AS_TRAINING}
    listed |= {"evaluation_planner.known_targets"}
    assert set(defaults) == listed, set(defaults) ^ listed
    for path, value in NON_DEFAULT.items():
        group, _, name = path.partition(".")
        cls = group_classes().get(group)
        default = getattr(cls(), name) if cls else AgentSettings.__dataclass_fields__[group].default
        assert value != default, path


def test_every_setting_is_kept_by_save_load_and_transfer(tmp_path):
    settings = _non_default_settings()
    found = _every_path(settings)
    for path, value in NON_DEFAULT.items():
        if path != "planner.known_targets":
            assert found[path] == value, path
    assert found["evaluation_planner.known_targets"] is False
    # the agent takes them as dicts as well as objects, and learns with all of them at once
    agent = PTLAgent("MPCPolicy", BIG, seed=0, device="cpu", **settings.to_dict())
    assert agent.settings() == settings
    agent.learn(total_timesteps=30)
    assert agent.settings() == settings
    agent.save(tmp_path / "agent.zip")
    loaded = PTLAgent.load(tmp_path / "agent.zip", env=gym.make(BIG), device="cpu")
    assert loaded.settings() == settings
    # a transfer keeps every setting of its source but the resets it documents
    target = PTLAgent.transfer(loaded, SMALL, {"selection": "none"}, device="cpu")
    kept = _every_path(target.settings())
    resets = {f"{group}.{name}": value for group, changes in settings_module.TRANSFER_RESETS.items()
              for name, value in changes.items()}  # fmt: skip
    for path, value in _every_path(settings).items():
        assert kept[path] == resets.get(path, value), path
    # the settings go through YAML and JSON (a config file, the checkpoint) unchanged
    data = settings.to_dict()
    assert AgentSettings.from_dict(yaml.safe_load(yaml.safe_dump(data))) == settings
    assert AgentSettings.from_dict(json.loads(json.dumps(data))) == settings


def test_the_checkpoint_holds_the_groups_as_plain_values(tmp_path):
    agent = PTLAgent("MPCPolicy", BIG, seed=0, device="cpu", planner={"n_samples": 9})
    agent.save(tmp_path / "agent.zip")
    with zipfile.ZipFile(tmp_path / "agent.zip") as archive:
        data = json.loads(archive.read("data"))
    saved = data["grouped_settings"]
    assert saved["planner"]["n_samples"] == 9 and saved["model"]["weight_init"] == "xavier"
    assert set(saved) == {"termination_penalty", *group_classes()}
    for flat in ("n_samples", "n_epochs", "planner_kwargs", "fitting", "model_settings"):
        assert flat not in data, flat  # no flat copy and no pickled dataclass beside them


def test_the_constructor_takes_the_groups_keyword_only_and_is_short():
    parameters = inspect.signature(PTLAgent.__init__).parameters
    assert len(parameters) <= 25
    names = list(parameters)
    assert names[:3] == ["self", "policy", "env"]
    assert all(parameters[n].kind is inspect.Parameter.KEYWORD_ONLY for n in names[3:])
    # every keyword is a setting, or what SB3 passes to every algorithm
    runtime = {"action_noise", "reward_fn", "replay_buffer_class", "replay_buffer_kwargs",
               "policy_kwargs", "tensorboard_log", "verbose", "seed", "device",
               "_init_setup_model"}  # fmt: skip
    assert set(names[3:]) - runtime == set(AgentSettings.field_names())


@pytest.mark.parametrize(
    "cls, bad, message",
    [
        (ModelSettings, {"ensemble_size": 0}, "ensemble_size must be a whole number >= 1"),
        (ModelSettings, {"net_arch": []}, "net_arch must be a non-empty list"),
        (ModelSettings, {"weight_init": "he"}, "weight_init must be one of"),
        (FittingSettings, {"n_epochs": 1.5}, "n_epochs must be a whole number"),
        (FittingSettings, {"refit_every": 3}, "refit_every > 0 needs reinitialize_model=False"),
        (FittingSettings, {"train_noise": -1}, "train_noise must be a finite number >= 0"),
        (PlannerSettings, {"kind": "ilqr"}, "kind must be one of"),
        (PlannerSettings, {"kwargs": {"kapa": 1}}, "kwargs has unknown keys \\['kapa'\\]"),
        (PlannerSettings, {"kwargs": {"beta": 2.0}}, "MPPI needs kappa > 0"),
        (PlannerSettings, {"kind": "cem", "kwargs": {"kappa": 1}}, "for planner kind 'cem'"),
        (PlannerSettings, {"known_targets": False, "target_lead": 0.1}, "leads the known"),
        (CollectionSettings, {"pre_drop_lookback": (4, 2)}, "pre_drop_lookback"),
        (CollectionSettings, {"exploration_kwargs": {"speed": 1}}, "unknown keys \\['speed'\\]"),
        (CollectionSettings, {"action_noise": True}, "action_noise must be a finite number"),
        (TransferSettings, {"rho": 1.0}, "rho must be a number in \\[0, 1\\)"),
        (TransferSettings, {"selection": "best"}, "selection must be one of"),
        (ExperimentalSettings, {"drop_risk_classifier": False, "drop_risk_weight": 0.1},
         "needs a drop-risk classifier"),
        (ExperimentalSettings, {"loss_horizon": 0}, "loss_horizon must be a whole number >= 1"),
    ],
)  # fmt: skip
def test_each_group_checks_its_own_fields_once_built_from_a_dict(cls, bad, message):
    with pytest.raises(SettingsError, match=message):
        cls(**bad)
    with pytest.raises(SettingsError, match=f"{cls.group}.*{message}"):
        cls.from_dict(bad)  # the group's name comes first from a dict


def test_a_dict_overlays_a_group_and_an_evaluation_dict_overlays_the_planner():
    planner = PlannerSettings(n_samples=50, kwargs={"kappa": 5.0, "sigma": 0.3})
    assert PlannerSettings.coerce({"n_samples": 50}) == PlannerSettings(n_samples=50)
    assert planner.overlay({"kwargs": {"kappa": 7.0}}).kwargs == {"kappa": 7.0, "sigma": 0.3}
    settings = AgentSettings(planner=planner, evaluation_planner={"kwargs": {"kappa": 9.0}})
    assert settings.evaluation_planner == planner.overlay({"kwargs": {"kappa": 9.0}})
    assert settings.evaluation_planner.changes_from(planner) == {"kwargs": {"kappa": 9.0}}
    # the same settings as training: no evaluation planner of its own
    assert (
        AgentSettings(planner=planner, evaluation_planner={"n_samples": 50}).evaluation_planner
        is None
    )
    with pytest.raises(SettingsError, match="unknown setting planner.n_sample; planner has"):
        AgentSettings(planner={"n_sample": 3})
    with pytest.raises(SettingsError, match="evaluation_planner.kind must be the training"):
        AgentSettings(evaluation_planner={"kind": "cem"})
    with pytest.raises(TypeError, match="unexpected keyword argument 'n_samples'"):
        PTLAgent("MPCPolicy", BIG, n_samples=3)


def test_the_flat_keywords_map_to_their_groups():
    assert regroup(
        {
            "n_samples": 3,
            "planner_kwargs": {"kappa": 1.0},
            "n_epochs": 2,
            "deterministic_planning": {"planner_kwargs": {"kappa": 2.0}, "drop_risk_weight": 0.5},
            "learning_rate": 0.01,
            "seed": 4,
        }
    ) == {  # fmt: skip
        "planner": {"n_samples": 3, "kwargs": {"kappa": 1.0}},
        "fitting": {"n_epochs": 2},
        "evaluation_planner": {"kwargs": {"kappa": 2.0}},
        "experimental": {"evaluation_drop_risk_weight": 0.5},
        "learning_rate": 0.01,
        "seed": 4,
    }
    # every flat path names a field that exists
    for path in FLAT_KEYS.values():
        group, _, name = path.partition(".")
        if name:
            assert name in group_classes()[group].field_names(), path


def test_a_removed_setting_loads_at_its_default_and_is_refused_otherwise(monkeypatch):
    monkeypatch.setitem(settings_module.REMOVED, "old_knob", 0)
    assert regroup({"old_knob": 0, "n_samples": 3}) == {"planner": {"n_samples": 3}}
    with pytest.raises(SettingsError, match="old_knob=2: this setting no longer exists"):
        regroup({"old_knob": 2})
    # a checkpoint that set it: refused on load, with that message
    agent = PTLAgent.load(LEGACY_AGENT, device="cpu")  # loads: it has no such attribute
    assert agent.planner_settings.n_samples == 16
    buffer = io.BytesIO(LEGACY_AGENT.read_bytes())
    patched = io.BytesIO()
    with zipfile.ZipFile(buffer) as source, zipfile.ZipFile(patched, "w") as out:
        for item in source.infolist():
            content = source.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                data["old_knob"] = 2
                content = json.dumps(data).encode()
            out.writestr(item, content)
    patched.seek(0)
    with pytest.raises(SettingsError, match="old_knob=2: this setting no longer exists"):
        PTLAgent.load(patched, device="cpu")


def test_a_checkpoint_of_the_flat_settings_is_read_into_the_groups(tmp_path):
    agent = PTLAgent.load(LEGACY_AGENT, env=gym.make(BIG), device="cpu")
    settings = agent.settings()
    assert settings.model == ModelSettings(ensemble_size=2, net_arch=(16, 16))
    assert settings.fitting == FittingSettings(n_epochs=2, n_initial_epochs=3,
                                               max_gradient_steps=50, reinitialize_model=False,
                                               member_batches="independent")  # fmt: skip
    kwargs = {"kappa": 20.0, "sigma": 0.3, "beta": 0.6}
    assert settings.planner == PlannerSettings(horizon=3, n_samples=16, kwargs=kwargs)
    assert settings.evaluation_planner == PlannerSettings(
        horizon=3, n_samples=32, kwargs={**kwargs, "kappa": 10.0, "include_mean": True},
        risk_aversion=1.0, target_lead=0.5,
    )  # fmt: skip
    assert settings.collection == CollectionSettings(
        n_random_rollouts=2, random_rollout_length=5, rollouts_per_iteration=1,
        action_noise=0.1, pre_drop_restarts=2, pre_drop_restart_steps=4,
        pre_drop_restart_noise=0.3,
    )  # fmt: skip
    assert settings.experimental == ExperimentalSettings(
        action_noise_correlation=0.5, shrink_perturb_every=3, drop_margin=0.02,
        drop_risk_weight=0.1, evaluation_drop_risk_weight=0.2,  # the classifier: None, learned
    )  # fmt: skip
    assert settings.termination_penalty == 500.0  # the task's, as the old agent planned
    for flat in ("n_epochs", "horizon", "pre_drop_lookback"):
        assert flat not in agent.__dict__  # read into the groups, not left beside them
    # saved again, it is a grouped checkpoint that loads and plans the same
    obs, _ = gym.make(BIG).reset(seed=5)
    agent.save(tmp_path / "again.zip")
    again = PTLAgent.load(tmp_path / "again.zip", env=gym.make(BIG), device="cpu")
    assert again.settings() == settings
    np.testing.assert_array_equal(again.predict(obs, deterministic=True)[0],
                                  agent.predict(obs, deterministic=True)[0])  # fmt: skip


def test_the_public_groups_are_exported_and_the_experimental_one_is_not():
    import ptl_agents

    for name in ("AgentSettings", "ModelSettings", "FittingSettings", "PlannerSettings",
                 "CollectionSettings", "TransferSettings"):  # fmt: skip
        assert getattr(ptl_agents, name) is getattr(settings_module, name)
        assert name in ptl_agents.__all__
    assert "ExperimentalSettings" not in ptl_agents.__all__
    assert ptl_agents.experimental.ExperimentalSettings is ExperimentalSettings
