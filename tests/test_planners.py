"""Planners: MPPI's sampling, known-optimum behaviour, determinism, termination handling."""

import pytest
import torch

from ptl_agents.planners import (
    CEMPlanner,
    MPPIPlanner,
    RandomShootingPlanner,
    make_planner,
    rollout_returns,
)

GOAL = torch.tensor([0.6, -0.4, 0.2])


def integrator(obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """A perfect 'ensemble' of one member: the state integrates the action."""
    return obs + 0.5 * actions


def quadratic_reward(obs, action, next_obs):
    return -((next_obs - GOAL) ** 2).sum(-1)


def evaluate(obs, actions):
    return rollout_returns(integrator, quadratic_reward, obs, actions, ensemble_size=1)


# Share of the initial squared distance left after 10 steps. Random shooting draws
# uniform actions (steps of up to 0.5 here), so it keeps overshooting near the goal.
REMAINING = {"mppi": 0.05, "cem": 0.05, "random": 0.5}


@pytest.mark.parametrize("name", sorted(REMAINING))
def test_planner_moves_towards_the_optimum(name):
    planner = make_planner(name, action_dim=3, horizon=4, n_samples=400, seed=0)
    obs = torch.zeros(2, 3)
    mean = torch.zeros(2, 4, 3)
    for _ in range(10):
        action, mean = planner.plan(obs, mean, evaluate)
        obs = integrator(obs, action)
    start = quadratic_reward(None, None, torch.zeros(3))
    reached = quadratic_reward(None, None, obs)
    assert (reached > REMAINING[name] * start).all(), (start, reached)
    assert mean.shape == (2, 4, 3) and action.shape == (2, 3)
    assert (action.abs() <= 1).all()


def test_mppi_samples_filter_noise_around_the_shifted_mean():
    planner = MPPIPlanner(action_dim=2, horizon=3, n_samples=1000, seed=1, sigma=0.5, beta=1.0)
    mean = torch.zeros(1, 3, 2)
    mean[0, :, 0] = torch.tensor([0.9, 0.1, 0.2])  # executed 0.9; shift gives 0.1, 0.2, 0.2
    samples, shifted = planner.sample(mean, planner.generator)
    assert torch.allclose(shifted[0, :, 0], torch.tensor([0.1, 0.2, 0.2]))
    high, low = samples[0, :900], samples[0, 900:]  # the last 10 % at 0.3 sigma
    assert high[..., 1].std().item() == pytest.approx(0.5, rel=0.1)
    assert low[..., 1].std().item() == pytest.approx(0.15, rel=0.15)
    assert high[:, :, 0].mean(0).tolist() == pytest.approx([0.1, 0.2, 0.2], abs=0.06)
    assert samples.abs().max() <= 1.0

    # beta < 1 low-pass filters: consecutive samples correlate, starting from the past action
    smooth = MPPIPlanner(action_dim=1, horizon=2, n_samples=5000, seed=1, sigma=0.5, beta=0.2)
    mean = torch.full((1, 2, 1), 0.5)
    samples, _ = smooth.sample(mean, smooth.generator)
    first = samples[0, :, 0, 0]
    assert first.mean().item() == pytest.approx(0.2 * 0.5 + 0.8 * 0.5, abs=0.02)
    assert first.std().item() == pytest.approx(0.2 * 0.5, rel=0.15)


def test_deterministic_calls_repeat_and_stochastic_calls_do_not():
    planner = MPPIPlanner(action_dim=3, horizon=4, n_samples=64, seed=3)
    obs, mean = torch.zeros(1, 3), torch.zeros(1, 4, 3)
    a1, _ = planner.plan(obs, mean, evaluate, deterministic=True)
    planner.plan(obs, mean, evaluate)  # advances the running generator only
    a2, _ = planner.plan(obs, mean, evaluate, deterministic=True)
    assert torch.equal(a1, a2)
    b1, _ = planner.plan(obs, mean, evaluate)
    b2, _ = planner.plan(obs, mean, evaluate)
    assert not torch.equal(b1, b2)


def test_generator_state_round_trips_through_state_dict():
    planner = MPPIPlanner(action_dim=3, horizon=4, n_samples=64, seed=3)
    obs, mean = torch.zeros(1, 3), torch.zeros(1, 4, 3)
    planner.plan(obs, mean, evaluate)
    saved = planner.state_dict()
    expected, _ = planner.plan(obs, mean, evaluate)
    other = MPPIPlanner(action_dim=3, horizon=4, n_samples=64, seed=99)
    other.load_state_dict(saved)
    got, _ = other.plan(obs, mean, evaluate)
    assert torch.equal(expected, got)


def test_termination_penalty_applies_from_the_first_predicted_done():
    def falling(obs, actions):
        return obs - 1.0  # every member, every step: the height drops by one

    def reward(obs, action, next_obs):
        return -next_obs[..., 0], next_obs[..., 0] < 0.5  # done once below 0.5

    obs = torch.tensor([[2.0]])  # heights 1, 0 (done), -1, -2
    actions = torch.zeros(1, 1, 4, 1)
    with_penalty = rollout_returns(falling, reward, obs, actions, 2, termination_penalty=100.0)
    assert with_penalty.item() == pytest.approx(-1 - 0 - 100 - 100)
    repeat = rollout_returns(falling, reward, obs, actions, 2, termination_penalty=None)
    assert repeat.item() == pytest.approx(-1 - 0 - 0 - 0)


def test_returns_average_over_members():
    def two_members(obs, actions):
        offset = torch.tensor([0.0, 1.0]).view(2, *([1] * (obs.ndim - 1)))
        return obs + offset

    obs = torch.zeros(1, 1)
    returns = rollout_returns(
        two_members, lambda o, a, n: n[..., 0], obs, torch.zeros(1, 3, 2, 1), 2
    )
    # member 0 stays at 0; member 1 climbs 1, 2: return 3; the mean is 1.5
    assert returns.shape == (1, 3) and torch.allclose(returns, torch.full((1, 3), 1.5))


def test_bad_planner_settings_raise():
    with pytest.raises(ValueError, match="unknown planner"):
        make_planner("ilqr", 2, 3, 10)
    with pytest.raises(TypeError, match="planner_kwargs"):
        make_planner("mppi", 2, 3, 10, temperature=1.0)
    with pytest.raises(ValueError, match="kappa"):
        MPPIPlanner(2, 3, 10, kappa=0.0)
    with pytest.raises(ValueError, match="n_elites"):
        CEMPlanner(2, 3, 10, n_elites=20)
    with pytest.raises(ValueError, match=">= 1"):
        RandomShootingPlanner(2, 0, 10)


def test_mppi_can_always_score_its_own_plan_and_draw_colored_noise():
    from ptl_agents.planners import MPPIPlanner, colored_noise_matrix

    mean = torch.rand(2, 7, 3) * 2 - 1
    planner = MPPIPlanner(3, horizon=7, n_samples=64, seed=0, include_mean=True)
    samples, shifted = planner.sample(mean, planner.generator)
    # candidate 0 is the noise-free filtered shifted mean; the others are perturbed
    noiseless = MPPIPlanner(3, horizon=7, n_samples=64, seed=0, sigma=0.0)
    expected, _ = noiseless.sample(mean, noiseless.generator)
    torch.testing.assert_close(samples[:, 0], expected[:, 0])
    assert not torch.allclose(samples[:, 1], expected[:, 1])
    # colored noise: unit variance per step, correlated neighbours; white when exponent 0
    for exponent, lag_one in ((0.0, (-0.05, 0.05)), (2.5, (0.4, 0.9))):
        colouring = colored_noise_matrix(7, exponent)
        torch.testing.assert_close((colouring @ colouring.T).diag(), torch.ones(7))
        eps = torch.einsum("tk,nk->nt", colouring, torch.randn(20000, 7))
        corr = torch.corrcoef(eps.T)[0, 1].item()
        assert lag_one[0] < corr < lag_one[1]
        assert abs(eps.var(0).mean().item() - 1.0) < 0.05
    colored = MPPIPlanner(3, horizon=7, n_samples=2000, seed=0, sigma=0.5, beta=1.0,
                          noise_exponent=2.5, low_noise_fraction=0.0)  # fmt: skip
    zero = torch.zeros(1, 7, 3)
    draws, _ = colored.sample(zero, colored.generator)  # beta = 1: the samples are the noise
    steps = draws[0].permute(0, 2, 1).reshape(-1, 7)
    assert torch.corrcoef(steps.T)[0, 1].item() > 0.3
    with pytest.raises(ValueError, match="noise_exponent"):
        MPPIPlanner(3, noise_exponent=-1.0)
