"""The learned drop-risk classifier: labels from real drops, class-balanced fit, planning."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_pddm_fidelity import TINY, _DropsAfter, tiny

from ptl_agents import PTLAgent
from ptl_agents.drop_risk import DropRiskClassifier, drop_labels
from ptl_agents.planners import rollout_returns


def test_labels_mark_the_steps_before_a_real_drop_only():
    # two envs interleaved: trajectory 0 drops at its 5th step, 1 is truncated at 4
    trajectory = np.array([0, 1, 0, 1, 0, 1, 0, 1, 0])
    done = np.array([0, 0, 0, 0, 0, 0, 0, 0, 1])  # truncation is not a done here
    labels = drop_labels(done, trajectory, lookahead=2)
    np.testing.assert_array_equal(labels[trajectory == 0], [0, 0, 0, 1, 1])
    np.testing.assert_array_equal(labels[trajectory == 1], [0, 0, 0, 0])
    assert drop_labels(done, trajectory, lookahead=10)[trajectory == 0].all()
    with pytest.raises(ValueError, match="lookahead"):
        drop_labels(done, trajectory, lookahead=0)


def test_classifier_learns_a_rare_drop_region_with_balanced_classes():
    torch.manual_seed(0)
    obs = torch.randn(4000, 3) * torch.tensor([1.0, 5.0, 0.1]) + 2.0
    labels = (obs[:, 0] < 0.7).float()  # about 9 % positives
    assert 0.05 < labels.mean() < 0.15
    model = DropRiskClassifier(3, hidden=(32,))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    model.fit(obs, labels, optimizer, 400, 256, np.random.default_rng(0))
    probe = torch.tensor([[-0.5, 2.0, 2.0], [4.0, 2.0, 2.0]])
    risk = model(probe)
    assert risk[0] > 0.9 and risk[1] < 0.1
    # one class only: nothing to learn, and the model says so
    assert np.isnan(model.fit(obs, torch.zeros(4000), optimizer, 5, 64, np.random.default_rng(0)))


def test_state_penalty_is_added_to_every_predicted_step():
    def dynamics(state, action):
        return state + action

    def reward(obs, action, next_obs):
        return next_obs[..., 0]

    obs = torch.zeros(1, 1)
    actions = torch.full((1, 4, 3, 1), 0.5)
    plain = rollout_returns(dynamics, reward, obs, actions, 2)
    penalised = rollout_returns(dynamics, reward, obs, actions, 2,
                                state_penalty=lambda s: -2.0 * s[..., 0])  # fmt: skip
    torch.testing.assert_close(penalised, plain - 2.0 * plain)


#: A tiny agent on the dropping point mass with the learned drop risk at weight 0.5.
RISKY = tiny(termination_penalty=10.0,
             experimental={"drop_risk_weight": 0.5, "drop_risk_lookahead": 1})  # fmt: skip


def test_agent_learns_the_risk_of_its_real_drops_and_plans_with_it(tmp_path):
    env = gym.wrappers.TimeLimit(_DropsAfter(life=3), 30)
    agent = PTLAgent("MPCPolicy", env, seed=0, **RISKY)
    assert agent.policy.drop_risk is not None and not agent.policy.drop_risk_fitted
    agent.learn(total_timesteps=30)
    assert bool(agent.policy.drop_risk_fitted)
    obs = torch.zeros(1, 4)  # the point mass: position and velocity in 2-d
    actions = torch.zeros(1, 3, 2, 2)
    with_risk = agent.policy.predicted_returns(obs, actions)
    risk = agent.policy.drop_risk(torch.zeros(4))
    without = agent.policy.predicted_returns(obs, actions, drop_risk_weight=0.0)
    assert torch.all(with_risk < without) and risk > 0
    agent.save(tmp_path / "agent.zip")
    loaded = PTLAgent.load(tmp_path / "agent.zip")
    assert bool(loaded.policy.drop_risk_fitted)
    torch.testing.assert_close(loaded.policy.drop_risk(torch.zeros(4)), risk)
    plain = PTLAgent("MPCPolicy", env, seed=0, **TINY)
    assert plain.policy.drop_risk is None


def test_planning_without_the_drop_risk_keeps_the_classifier(tmp_path):
    env = gym.wrappers.TimeLimit(_DropsAfter(life=3), 30)
    agent = PTLAgent("MPCPolicy", env, seed=0, **RISKY)
    agent.learn(total_timesteps=30)
    obs, actions = torch.zeros(1, 4), torch.zeros(1, 3, 2, 2)
    with_risk = agent.policy.predicted_returns(obs, actions)
    without = agent.policy.predicted_returns(obs, actions, drop_risk_weight=0.0)
    assert torch.all(with_risk < without)
    # evaluation only: training keeps its weight, deterministic planning scores without
    agent.set_planning(experimental={"evaluation_drop_risk_weight": 0.0})
    assert agent.policy.drop_risk_weight == 0.5
    assert agent.policy.evaluation_scoring()["drop_risk_weight"] == 0.0
    # both modes, saved: the loaded agent plans without it and still has the classifier
    agent.set_planning(experimental={"drop_risk_weight": 0.0, "evaluation_drop_risk_weight": None})
    assert agent.policy.drop_risk_weight == 0.0
    assert agent.policy.evaluation_scoring()["drop_risk_weight"] == 0.0
    torch.testing.assert_close(agent.policy.predicted_returns(obs, actions), without)
    agent.save(tmp_path / "agent.zip")
    loaded = PTLAgent.load(tmp_path / "agent.zip")
    assert loaded.policy.drop_risk is not None and bool(loaded.policy.drop_risk_fitted)
    torch.testing.assert_close(loaded.policy.predicted_returns(obs, actions), without)
    # an agent rebuilt from its keywords (a transfer's target) keeps the classifier too
    assert loaded.settings().experimental.drop_risk_classifier is True
    target = PTLAgent.transfer(loaded, env, {"method": "finetune"})
    assert target.policy.drop_risk is not None and target.policy.drop_risk_weight == 0.0
    loaded.set_planning(experimental={"drop_risk_weight": 0.5})
    torch.testing.assert_close(loaded.policy.predicted_returns(obs, actions), with_risk)
    # an agent without a classifier can plan at weight 0 only, and says why
    plain = PTLAgent("MPCPolicy", env, seed=0, **TINY)
    for name in ("drop_risk_weight", "evaluation_drop_risk_weight"):
        with pytest.raises(ValueError, match=f"{name}=0.2 needs a drop-risk classifier"):
            plain.set_planning(experimental={name: 0.2})
    assert plain.policy.drop_risk_weight == 0.0 and plain.evaluation_planner is None
    assert plain.policy.evaluation_scoring()["drop_risk_weight"] == 0.0
    with pytest.raises(ValueError, match="drop_risk_weight must be a finite number >= 0"):
        plain.set_planning(experimental={"drop_risk_weight": -1.0})
    with pytest.raises(ValueError, match=r"not \['loss_horizon'\]"):
        plain.set_planning(experimental={"loss_horizon": 2})  # not a planning setting


def test_a_classifier_at_weight_zero_is_fitted_for_evaluation_only():
    env = gym.wrappers.TimeLimit(_DropsAfter(life=3), 30)
    agent = PTLAgent("MPCPolicy", env, seed=0,
                     **tiny(termination_penalty=10.0,
                            experimental={"drop_risk_lookahead": 1, "drop_risk_classifier": True,
                                          "evaluation_drop_risk_weight": 0.5}))  # fmt: skip
    agent.learn(total_timesteps=30)
    assert bool(agent.policy.drop_risk_fitted) and agent.policy.drop_risk_weight == 0.0
    obs, actions = torch.zeros(1, 4), torch.zeros(1, 3, 2, 2)
    training = agent.policy.predicted_returns(obs, actions)
    evaluation = agent.policy.predicted_returns(obs, actions, drop_risk_weight=0.5)
    assert torch.all(evaluation < training)


def test_a_trained_agent_gets_a_drop_risk_afterwards_and_its_model_is_untouched(tmp_path):
    env = gym.wrappers.TimeLimit(_DropsAfter(life=3), 30)
    agent = PTLAgent("MPCPolicy", env, seed=0, **tiny(termination_penalty=10.0))
    agent.learn(total_timesteps=30)
    assert agent.policy.drop_risk is None
    agent.save(tmp_path / "agent.zip")
    agent.save_replay_buffer(tmp_path / "buffer.npz")
    model_before = {k: v.clone() for k, v in agent.policy.dynamics.state_dict().items()}
    obs, actions = torch.zeros(1, 4), torch.zeros(1, 3, 2, 2)
    without = agent.policy.predicted_returns(obs, actions)

    agent.fit_drop_risk(200, lookahead=1)
    assert agent.policy.drop_risk is not None and bool(agent.policy.drop_risk_fitted)
    assert agent.policy.drop_risk_lookahead == 1 and agent.policy.drop_risk_weight == 0.0
    for key, value in agent.policy.dynamics.state_dict().items():
        torch.testing.assert_close(value, model_before[key])
    torch.testing.assert_close(agent.policy.predicted_returns(obs, actions), without)
    risk = agent.policy.drop_risk(torch.zeros(4))
    # fitted to the buffer's real drops, the classes balanced: the states its terminating
    # steps (lookahead 1) led to rate above even odds on average, the others below
    data = agent.replay_buffer.transitions()
    labels = drop_labels(data["done"], data["trajectory"], 1).astype(bool)
    with torch.no_grad():
        seen = agent.policy.drop_risk(torch.as_tensor(data["next_obs"], dtype=torch.float32))
    assert labels.any() and not labels.all()
    assert seen[labels].mean() > 0.5 > seen[~labels].mean(), (seen, labels)
    assert torch.all(agent.policy.predicted_returns(obs, actions, drop_risk_weight=0.5) < without)

    assert agent.experimental.drop_risk_classifier is True  # saved with the agent now
    agent.set_planning(experimental={"evaluation_drop_risk_weight": 0.5})
    agent.save(tmp_path / "with_risk.zip")
    loaded = PTLAgent.load(tmp_path / "with_risk.zip")
    assert loaded.experimental.evaluation_drop_risk_weight == 0.5
    assert loaded.experimental.drop_risk_lookahead == 1
    torch.testing.assert_close(loaded.policy.drop_risk(torch.zeros(4)), risk)

    # the same agent and buffer give the same classifier
    again = PTLAgent.load(tmp_path / "agent.zip")
    again.load_replay_buffer(tmp_path / "buffer.npz")
    again.fit_drop_risk(200, lookahead=1)
    torch.testing.assert_close(again.policy.drop_risk(torch.zeros(4)), risk)


def test_fitting_a_drop_risk_refuses_what_it_cannot_learn_from(tmp_path):
    env = gym.wrappers.TimeLimit(_DropsAfter(life=3), 30)
    agent = PTLAgent("MPCPolicy", env, seed=0, **tiny(termination_penalty=10.0))
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="gradient_steps"):
            agent.fit_drop_risk(bad)
    with pytest.raises(RuntimeError, match="load_replay_buffer"):
        agent.fit_drop_risk(10)
    agent.learn(total_timesteps=30)
    for bad in (0, 1.5, float("nan"), "5"):
        with pytest.raises(ValueError, match="lookahead must be a whole number"):
            agent.fit_drop_risk(10, lookahead=bad)
    assert agent.policy.drop_risk is None
    # a buffer without a drop: nothing to learn, and the agent stays as it was
    never_drops = gym.wrappers.TimeLimit(_DropsAfter(life=10_000), 6)
    safe = PTLAgent("MPCPolicy", never_drops, seed=0, **TINY)
    safe.learn(total_timesteps=12)
    with pytest.raises(RuntimeError, match="no drop"):
        safe.fit_drop_risk(10)
    assert safe.policy.drop_risk is None and not safe.experimental.has_drop_risk_classifier


def test_evaluation_scoring_is_the_deterministic_overlay_over_the_training_settings():
    env = gym.wrappers.TimeLimit(_DropsAfter(life=3), 30)
    agent = PTLAgent("MPCPolicy", env, seed=0,
                     **tiny(planner={"risk_aversion": 0.5, "kwargs": {"kappa": 20.0, "sigma": 0.3}},
                            evaluation_planner={"risk_aversion": 1.0, "kwargs": {"kappa": 10.0}},
                            experimental={"drop_risk_classifier": True,
                                          "evaluation_drop_risk_weight": 0.2}))  # fmt: skip
    policy = agent.policy
    assert policy.evaluation_scoring() == {"risk_aversion": 1.0, "drop_risk_weight": 0.2,
                                           "drop_margin": 0.0, "target_lead": None,
                                           "known_targets": True}  # fmt: skip
    assert policy.evaluation_planner_kwargs() == {"kappa": 10.0, "sigma": 0.3}
    agent.set_planning(evaluation_planner=None)
    assert policy.evaluation_scoring()["risk_aversion"] == 0.5
    assert policy.evaluation_planner_kwargs() == {"kappa": 20.0, "sigma": 0.3}
