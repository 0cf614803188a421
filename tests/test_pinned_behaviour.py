"""Pinned numbers of short seeded runs, computed before the settings were grouped.

A refactoring of how the agent is configured must not change what it computes: the
same seed and the same settings give the same numbers. Each case below was run on
2026-12-23 with the code of that day (flat ``PTLAgent`` keywords), on one torch
thread, and its results are pinned here: the env steps and trainings, the lengths
of the stored trajectories, sums over the stored actions, a checksum of the model's
weights, and the first actions planned (deterministic, then stochastic) from one
fixed state. The tolerances are a float32 rounding, far below what a changed
setting, seed or random stream moves.

- ``tiny``: the ``tiny`` preset, 60 steps.
- ``cpu_float32``: the ``cpu_float32`` preset's settings (action noise, independent
  minibatches, pre-drop restarts, its evaluation planner with N=700, kappa 15 and
  the target lead) on a tiny network and a short random phase, 200 steps.
- ``legacy_loaded``/``legacy_continued``: ``tests/data/legacy_agent_2026-12-23.zip``,
  a checkpoint written by that day's code with many non-default settings (see
  :data:`LEGACY_SETTINGS`), loaded, then trained on for 60 steps.
- ``shipped``: the shipped ``baoding-big`` agent, loaded.

Every preset is also pinned to the flat preset of that day (:data:`FLAT_PAPER`,
:data:`FLAT_CHANGES`), through the mapping of the flat keywords to the groups.
"""

import pathlib

import gymnasium as gym
import numpy as np
import pytest
import torch

from ptl_agents import PTLAgent
from ptl_agents.presets import PRESETS, get_preset, with_settings
from ptl_agents.settings import AgentSettings, regroup

BIG = "PTL-Baoding-Big-v0"
DATA = pathlib.Path(__file__).with_name("data")
LEGACY_AGENT = DATA / "legacy_agent_2026-12-23.zip"
SHIPPED_AGENT = pathlib.Path(__file__).parents[1] / "ptl_agents/pretrained/baoding-big/agent.zip"

#: The flat keywords the legacy checkpoint was trained with (seed 3, 80 steps).
LEGACY_SETTINGS = dict(
    horizon=3, n_samples=16, planner_kwargs={"kappa": 20.0, "sigma": 0.3, "beta": 0.6},
    ensemble_size=2, net_arch=[16, 16], batch_size=64, n_epochs=2, n_initial_epochs=3,
    n_random_rollouts=2, random_rollout_length=5, rollouts_per_iteration=1,
    reinitialize_model=False, member_batches="independent", action_noise=0.1,
    action_noise_correlation=0.5, pre_drop_restarts=2, pre_drop_restart_steps=4,
    pre_drop_restart_noise=0.3, drop_risk_weight=0.1, drop_margin=0.02,
    shrink_perturb_every=3, max_gradient_steps=50,
    deterministic_planning={"n_samples": 32, "risk_aversion": 1.0, "target_lead": 0.5,
                            "planner_kwargs": {"kappa": 10.0, "include_mean": True},
                            "drop_risk_weight": 0.2},
)  # fmt: skip

PINNED = {
    "tiny": {
        "steps": 60,
        "trainings": 6,
        "lengths": [3, 2, 3, 2, 4, 11, 9, 9, 17],
        "actions_sum": 125.63024608691921,
        "actions_abs": 518.1940155649208,
        "weights": 693.0931278287608,
        "det": [-0.1735566258430481, 0.068769171833992, 0.11657942831516266],
        "det_sum": 0.20236864686012268,
        "sto_sum": -1.0966876745224,
        "restarts": 0,
    },
    "cpu_float32": {
        "steps": 200,
        "trainings": 5,
        "lengths": [
            3,
            7,
            4,
            5,
            1,
            35,
            5,
            3,
            5,
            5,
            3,
            10,
            21,
            6,
            10,
            10,
            3,
            3,
            10,
            12,
            3,
            5,
            5,
            10,
            5,
            3,
            8,
        ],
        "actions_sum": 165.94484483229462,
        "actions_abs": 1450.2012013901258,
        "weights": 571.8940075791033,
        "det": [-0.011137740686535835, -0.05365847051143646, 0.028628885746002197],
        "det_sum": 0.03822024166584015,
        "sto_sum": -0.02036253549158573,
        "restarts": 18,
    },
    "legacy_loaded": {
        "steps": 80,
        "trainings": 3,
        "lengths": [],
        "actions_sum": 0.0,
        "actions_abs": 0.0,
        "weights": 21766.166932776527,
        "det": [0.11728134006261826, -0.10796651989221573, 0.18719244003295898],
        "det_sum": -1.2131097316741943,
        "sto_sum": 0.2668953239917755,
        "restarts": 2,
    },
    "legacy_continued": {
        "steps": 140,
        "trainings": 7,
        "lengths": [5, 4, 4, 21, 4, 4, 11, 4, 3],
        "actions_sum": -24.41077407449484,
        "actions_abs": 360.14029407687485,
        "weights": 3469.218560136418,
        "det": [0.060302089899778366, -0.07602483779191971, -0.006517037283629179],
        "det_sum": 0.3170788288116455,
        "sto_sum": -0.6460950374603271,
        "restarts": 8,
    },
    "shipped": {
        "det": [-0.0934634879231453, -0.07542099058628082, 0.04782984405755997],
        "det_sum": 0.12875375151634216,
        "sto_sum": 1.4927979707717896,
    },
}


#: The flat presets of 2026-12-23 (before the groups): ``paper`` whole, the others as
#: their changes to it.
FLAT_PAPER = {
    "planner": "mppi",
    "horizon": 7,
    "n_samples": 700,
    "planner_kwargs": {"kappa": 20.0, "sigma": 0.9, "beta": 0.6},
    "ensemble_size": 3,
    "net_arch": [250, 250],
    "learning_rate": 0.001,
    "batch_size": 512,
    "n_epochs": 40,
    "n_random_rollouts": 100,
    "random_rollout_length": 30,
    "rollouts_per_iteration": 30,
    "reinitialize_model": True,
    "precision": "float32",
    "known_targets": False,
    "deterministic_planning": None,
}
FLAT_CHANGES = {
    "quick": {
        "horizon": 5,
        "n_samples": 200,
        "planner_kwargs": {"kappa": 20.0, "sigma": 0.3, "beta": 0.6},
        "n_epochs": 10,
        "n_random_rollouts": 10,
        "rollouts_per_iteration": 3,
        "reinitialize_model": False,
        "precision": "auto",
        "known_targets": True,
        "n_initial_epochs": 20,
    },
    "cpu": {
        "planner_kwargs": {"kappa": 20.0, "sigma": 0.3, "beta": 0.6},
        "n_epochs": 20,
        "n_random_rollouts": 30,
        "rollouts_per_iteration": 6,
        "reinitialize_model": False,
        "precision": "auto",
        "known_targets": True,
        "deterministic_planning": {
            "risk_aversion": 1.0,
            "planner_kwargs": {"kappa": 10.0, "include_mean": True},
        },
        "n_initial_epochs": 40,
        "max_gradient_steps": 1500,
    },
    "cpu_transfer": {
        "planner_kwargs": {"kappa": 20.0, "sigma": 0.3, "beta": 0.6},
        "n_epochs": 20,
        "n_random_rollouts": 30,
        "rollouts_per_iteration": 6,
        "reinitialize_model": False,
        "precision": "auto",
        "known_targets": True,
        "deterministic_planning": {
            "risk_aversion": 1.0,
            "planner_kwargs": {"kappa": 10.0, "include_mean": True},
        },
        "n_initial_epochs": 40,
        "max_gradient_steps": 1500,
    },
    "cpu_cube": {  # the float32 recipe since 2026-12-24
        "n_samples": 200,
        "planner_kwargs": {"kappa": 20.0, "sigma": 0.15, "beta": 0.6},
        "n_epochs": 20,
        "n_random_rollouts": 30,
        "rollouts_per_iteration": 6,
        "reinitialize_model": False,
        "known_targets": True,
        "deterministic_planning": {
            "risk_aversion": 1.0,
            "planner_kwargs": {"kappa": 10.0, "include_mean": True},
            "n_samples": 700,
        },
        "n_initial_epochs": 40,
        "max_gradient_steps": 1500,
        "member_batches": "independent",
        "action_noise": 0.1,
        "pre_drop_restarts": 6,
        "pre_drop_restart_steps": 10,
        "pre_drop_restart_noise": 0.3,
    },
    "cpu_float32": {
        "n_samples": 200,
        "planner_kwargs": {"kappa": 20.0, "sigma": 0.3, "beta": 0.6},
        "n_epochs": 20,
        "n_random_rollouts": 30,
        "rollouts_per_iteration": 6,
        "reinitialize_model": False,
        "known_targets": True,
        "deterministic_planning": {
            "risk_aversion": 1.0,
            "planner_kwargs": {"kappa": 15.0, "include_mean": True},
            "n_samples": 700,
            "target_lead": 0.5,
        },
        "n_initial_epochs": 40,
        "max_gradient_steps": 1500,
        "member_batches": "independent",
        "action_noise": 0.1,
        "pre_drop_restarts": 6,
        "pre_drop_restart_steps": 10,
        "pre_drop_restart_noise": 0.3,
    },
    "tiny": {
        "horizon": 2,
        "n_samples": 16,
        "ensemble_size": 2,
        "net_arch": [16, 16],
        "batch_size": 64,
        "n_epochs": 2,
        "n_random_rollouts": 2,
        "random_rollout_length": 5,
        "rollouts_per_iteration": 1,
        "reinitialize_model": False,
    },
}


FLAT_CHANGES["cpu_competence"] = FLAT_CHANGES["cpu_float32"]  # a copy of it, added since
FLAT_CHANGES["cpu_cube_competence"] = FLAT_CHANGES["cpu_cube"]  # a copy of it, added since


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_is_the_flat_preset_of_before_the_groups(name):
    """Each preset gives the same settings as the flat preset it replaced (2026-12-23),
    read through the mapping of the flat keywords."""
    flat = {**FLAT_PAPER, **FLAT_CHANGES.get(name, {})}
    assert AgentSettings(**regroup(flat)) == AgentSettings(**get_preset(name))


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: the pinned sums were computed so (threads may reorder sums)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def summary(agent: PTLAgent) -> dict:
    """What is pinned of an agent (the planner's noise advances: call it once)."""
    data = agent.replay_buffer.transitions()
    actions = np.asarray(data["action"], np.float64)
    weights = sum(
        float(p.detach().double().abs().sum()) for p in agent.policy.dynamics.parameters()
    )
    obs, _ = gym.make(BIG).reset(seed=123)
    deterministic, _ = agent.predict(obs, deterministic=True)
    stochastic, _ = agent.predict(obs, deterministic=False)
    return {
        "steps": int(agent.num_timesteps),
        "trainings": int(agent.n_trainings),
        "lengths": agent.replay_buffer.trajectory_summaries()["length"].tolist(),
        "actions_sum": float(actions.sum()) if actions.size else 0.0,
        "actions_abs": float(np.abs(actions).sum()) if actions.size else 0.0,
        "weights": weights,
        "det": [float(x) for x in deterministic[:3]],
        "det_sum": float(deterministic.sum()),
        "sto_sum": float(stochastic.sum()),
        "restarts": int(agent.restart_rollouts_done),
    }


def assert_pinned(found: dict, case: str) -> None:
    expected = PINNED[case]
    assert set(found) >= set(expected)
    for key, value in expected.items():
        if isinstance(value, float) or (isinstance(value, list) and value and
                                        isinstance(value[0], float)):  # fmt: skip
            np.testing.assert_allclose(found[key], value, rtol=1e-5, atol=1e-6,
                                       err_msg=f"{case}: {key}")  # fmt: skip
        else:
            assert found[key] == value, f"{case}: {key}"


def test_the_tiny_preset_computes_the_pinned_run():
    agent = PTLAgent("MPCPolicy", BIG, seed=0, device="cpu", **get_preset("tiny"))
    assert_pinned(summary(agent.learn(60)), "tiny")


def test_the_cpu_float32_settings_on_a_tiny_network_compute_the_pinned_run():
    settings = with_settings(
        get_preset("cpu_float32"),
        model={"ensemble_size": 2, "net_arch": [16, 16]},
        collection={"n_random_rollouts": 2, "random_rollout_length": 10,
                    "rollouts_per_iteration": 1},
    )  # fmt: skip
    agent = PTLAgent("MPCPolicy", BIG, seed=0, device="cpu", **settings).learn(200)
    assert_pinned(summary(agent), "cpu_float32")


def test_a_checkpoint_of_the_flat_settings_loads_plans_and_trains_as_before():
    agent = PTLAgent.load(LEGACY_AGENT, env=gym.make(BIG), device="cpu")
    assert_pinned(summary(agent), "legacy_loaded")
    agent.learn(60, reset_num_timesteps=False)
    assert_pinned(summary(agent), "legacy_continued")


def test_the_shipped_agent_plans_as_before():
    agent = PTLAgent.load(SHIPPED_AGENT, device="cpu")
    obs, _ = gym.make(BIG).reset(seed=123)
    deterministic, _ = agent.predict(obs, deterministic=True)
    stochastic, _ = agent.predict(obs, deterministic=False)
    found = {"det": [float(x) for x in deterministic[:3]], "det_sum": float(deterministic.sum()),
             "sto_sum": float(stochastic.sum())}  # fmt: skip
    assert_pinned(found, "shipped")
