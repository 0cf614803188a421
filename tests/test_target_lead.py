"""Planned targets that lead the balls by at most ``target_lead``: the task, the policy,
the CLI and the config."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_pddm_fidelity import _DropsAfter, tiny

from ptl_agents import PTLAgent
from ptl_agents.cli import planning_overrides
from ptl_agents.config import ConfigError, resolve
from ptl_gym.tasks.baoding import BALL1_POS, BALL2_POS, TARGET1_XY, TARGET2_XY, WRIST_OBS

HORIZON = 5


def _env(direction: str = "ccw") -> gym.Env:
    return gym.make("PTL-Baoding-Big-v0", direction=direction)


def _balls_at(task, obs: np.ndarray, wrist: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Copies of ``obs`` (one per row of ``wrist``) with ball 1 at ``angle`` on the
    target ellipse and ball 2 half a turn on, each at its own height off the palm."""
    kin = task._kinematics()
    rot, pos = kin.palm_pose(wrist)
    (cx, cz), (rx, rz) = task.ellipse_center, task.ellipse_radii
    out = np.tile(obs, (len(wrist), 1))
    out[:, WRIST_OBS] = wrist
    for ball, at, palm_y in ((BALL1_POS, angle, 0.01), (BALL2_POS, angle + np.pi, -0.02)):
        local = np.stack([cx + rx * np.cos(at), np.full_like(at, palm_y), cz + rz * np.sin(at)], -1)
        out[:, ball] = pos + np.einsum("nij,nj->ni", rot, local)
    return out


def test_ball_pair_phase_inverts_balls_placed_on_the_ellipse():
    env = _env()
    obs, _ = env.reset(seed=0)
    task = env.unwrapped.task
    rng = np.random.default_rng(1)
    wrist = rng.uniform(-0.6, 0.6, size=(16, 2))
    angle = rng.uniform(-np.pi, np.pi, size=16)
    placed = _balls_at(task, obs, wrist, angle)
    np.testing.assert_allclose(task.ball_pair_phase(placed), angle, atol=1e-9)
    as_torch = task.ball_pair_phase(torch.as_tensor(placed, dtype=torch.float32))
    torch.testing.assert_close(as_torch, torch.as_tensor(angle, dtype=torch.float32), atol=1e-5,
                               rtol=0)  # fmt: skip
    # balls on their own targets: the pair's phase is the targets' phase
    targets = task.targets_xy(angle, wrist)
    placed[:, TARGET1_XY.start : TARGET2_XY.stop] = targets
    np.testing.assert_allclose(task.target_phase(placed), angle, atol=1e-9)


def _planned(task, start: np.ndarray, lead: float | None) -> torch.Tensor:
    """Planned targets (H, B, 4) of a trajectory that holds ``start`` (B, 40) still."""
    trajectory = torch.as_tensor(start, dtype=torch.float64)[None].repeat(HORIZON + 1, 1, 1)
    out = task.known_target_states(trajectory.clone(), lead=lead)
    torch.testing.assert_close(out[:, :, :36], trajectory[:, :, :36])  # only targets change
    torch.testing.assert_close(out[0], trajectory[0])  # the real state stays
    return out[1:, :, 36:40]


@pytest.mark.parametrize("direction", ["ccw", "cw"])
def test_targets_far_ahead_of_the_balls_start_lead_ahead_and_near_ones_stay(direction):
    env = _env(direction)
    obs, _ = env.reset(seed=0)
    task = env.unwrapped.task
    sign = task.sign
    lead = 0.5
    wrist = np.zeros((5, 2))
    balls = np.full(5, 0.3)
    # the targets, in the commanded sense from the balls: a little behind, within the
    # lead, past the lead, past half a turn (so, wrapped, far behind the balls), and
    # more than a quarter turn behind
    ahead = np.array([-0.4, 0.3, 1.2, 3.6, -2.0])
    start = _balls_at(task, obs, wrist, balls)
    start[:, TARGET1_XY.start : TARGET2_XY.stop] = task.targets_xy(balls + sign * ahead, wrist)
    steps = np.arange(1, HORIZON + 1)[:, None]
    expected_ahead = np.array([-0.4, 0.3, lead, lead, lead])
    expected = task.targets_xy(balls + sign * expected_ahead + task.phase_step(steps), wrist)
    torch.testing.assert_close(_planned(task, start, lead), torch.as_tensor(expected))
    # None: the task's own targets, wherever the balls are
    exact = task.targets_xy(balls + sign * ahead + task.phase_step(steps), wrist)
    torch.testing.assert_close(_planned(task, start, None), torch.as_tensor(exact))


def test_the_lead_is_a_finite_number_at_least_zero():
    env = _env()
    obs, _ = env.reset(seed=0)
    trajectory = torch.as_tensor(obs, dtype=torch.float32).repeat(HORIZON + 1, 1)
    for bad in (-0.1, float("nan"), float("inf"), True, "0.5"):
        with pytest.raises(ValueError, match="lead must be None or a finite number >= 0"):
            env.unwrapped.task.known_target_states(trajectory.clone(), lead=bad)


def _baoding_agent(**kwargs) -> PTLAgent:
    return PTLAgent("MPCPolicy", _env(), seed=0, **tiny(**kwargs))


def _lagging_state() -> torch.Tensor:
    """The balls on the ellipse at their start angle, the targets 2 rad on: far behind."""
    env = _env()
    obs, _ = env.reset(seed=0)
    task = env.unwrapped.task
    wrist, balls = obs[None, WRIST_OBS].astype(np.float64), np.array([task.start_angles[0]])
    state = _balls_at(task, obs, wrist, balls)
    phase = balls + task.sign * 2.0
    state[:, TARGET1_XY.start : TARGET2_XY.stop] = task.targets_xy(phase, wrist)
    return torch.as_tensor(state, dtype=torch.float32)


def test_policy_scores_with_the_lead_and_in_evaluation_only_when_asked(tmp_path):
    agent = _baoding_agent()
    policy = agent.policy
    obs = _lagging_state()
    actions = torch.rand(1, 6, policy.horizon, policy.action_dim) * 2 - 1
    task = agent.env.get_attr("task")[0]
    # balls held where they are: targets 0.3 rad ahead of them are nearer than 2 rad
    still = obs.double()[None, None].repeat(policy.horizon + 1, 1, 1, 1)
    distance = {lead: sum(task.distances(task.known_target_states(still.clone(), lead=lead)[1:]))
                for lead in (None, 0.3)}  # fmt: skip
    assert torch.all(distance[0.3] < distance[None] - 0.01)
    plain = policy.predicted_returns(obs, actions)
    led = policy.predicted_returns(obs, actions, target_lead=0.3)
    assert torch.all((led - plain).abs() > 1e-3)  # the lead reaches the scoring
    torch.testing.assert_close(policy.predicted_returns(obs, actions, target_lead=None), plain)

    agent.set_planning(evaluation_planner={"target_lead": 0.3})
    assert policy.target_lead is None and policy.evaluation_scoring()["target_lead"] == 0.3
    agent.save(tmp_path / "agent.zip")
    loaded = PTLAgent.load(tmp_path / "agent.zip")
    assert loaded.policy.target_lead is None
    assert loaded.evaluation_planner.target_lead == 0.3
    torch.testing.assert_close(
        loaded.policy.predicted_returns(obs, actions, **loaded.policy.evaluation_scoring()), led
    )
    # in both modes: the training planner's fields given apply to evaluation too
    loaded.set_planning({"target_lead": 0.5})
    assert loaded.policy.target_lead == 0.5
    assert loaded.policy.evaluation_scoring()["target_lead"] == 0.5
    # an agent trained with a lead can evaluate on the task's targets (None is a setting)
    loaded.set_planning(evaluation_planner={"target_lead": None})
    assert loaded.policy.target_lead == 0.5
    assert loaded.policy.evaluation_scoring()["target_lead"] is None
    loaded.set_planning({"n_samples": 8})  # other settings keep the leads
    assert loaded.policy.target_lead == 0.5 and loaded.policy.n_samples == 8
    assert loaded.policy.evaluation_scoring()["target_lead"] is None


def test_a_lead_needs_the_known_targets_and_a_number_at_least_zero():
    with pytest.raises(ValueError, match="target_lead=0.3 leads the known targets"):
        _baoding_agent(planner={"known_targets": False, "target_lead": 0.3})
    with pytest.raises(ValueError, match="evaluation_planner.target_lead=0.3 leads the known"):
        _baoding_agent(planner={"known_targets": False}, evaluation_planner={"target_lead": 0.3})
    plain = _baoding_agent(planner={"known_targets": False})
    with pytest.raises(ValueError, match="known_targets is False"):
        plain.set_planning(evaluation_planner={"target_lead": 0.3})
    assert plain.evaluation_planner is None  # unchanged
    # a correction of the user's own without a lead keyword cannot be led
    policy = _baoding_agent().policy
    policy.state_correction = lambda trajectory: trajectory
    with pytest.raises(ValueError, match="needs a state_correction with a lead keyword"):
        policy.set_planning(policy.planner_settings.overlay({"target_lead": 0.3}), None,
                            policy.experimental)  # fmt: skip
    # a task without known targets (here a point mass) has nothing to lead, as
    # known_targets does nothing there: the lead leaves its returns as they are
    env = gym.wrappers.TimeLimit(_DropsAfter(life=3), 30)
    agent = PTLAgent("MPCPolicy", env, seed=0, **tiny(planner={"target_lead": 0.3}))
    assert agent.policy.state_correction is None
    obs = torch.zeros(1, agent.policy.obs_dim)
    actions = torch.rand(1, 4, agent.policy.horizon, agent.policy.action_dim) * 2 - 1
    torch.testing.assert_close(
        agent.policy.predicted_returns(obs, actions),
        agent.policy.predicted_returns(obs, actions, target_lead=None),
    )
    for bad in (-0.1, float("nan"), math.inf):
        with pytest.raises(ValueError, match="target_lead must be a finite number >= 0 or None"):
            _baoding_agent(planner={"target_lead": bad})


def test_lead_from_the_cli_and_the_config():
    assert planning_overrides(["target_lead=0.5"]) == {"evaluation_planner": {"target_lead": 0.5}}
    assert planning_overrides(["target_lead=null"]) == {"evaluation_planner": {"target_lead": None}}
    for bad in ("target_lead=-0.1", "target_lead=abc"):
        with pytest.raises(ConfigError, match="target_lead must be a finite number >= 0 or None"):
            planning_overrides([bad])
    config = resolve("tiny", overrides=["planner.known_targets=true", "planner.target_lead=0.5"])
    assert config["planner"]["target_lead"] == 0.5
    with pytest.raises(ConfigError, match="planner.target_lead must be a finite number >= 0"):
        resolve("tiny", overrides=["planner.target_lead=-1"])
    with pytest.raises(ConfigError, match="target_lead is now planner.target_lead"):
        resolve("tiny", overrides=["target_lead=0.5"])
    overlay = resolve("tiny", overrides=["planner.known_targets=true",
                                         "evaluation_planner.target_lead=0.5"])  # fmt: skip
    assert overlay["evaluation_planner"]["target_lead"] == 0.5
