"""PDDM's pieces behind keywords: Xavier init, training noise, the normalizer policy,
the random phase counted in steps, random steps per iteration, risk-aware scoring."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from point_mass import PointMassEnv
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise, VectorizedActionNoise

from ptl_agents import PTLAgent
from ptl_agents.fitting import fit_dynamics
from ptl_agents.models import EnsembleDynamics
from ptl_agents.planners import rollout_returns
from ptl_agents.presets import with_settings
from ptl_agents.progressive import ProgressiveDynamics

OBS, ACT = 6, 3


def _data(n: int, seed: int, scale: float = 1.0, shift: float = 0.0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=g) * scale + shift
    act = torch.rand(n, ACT, generator=g) * 2 - 1
    next_obs = obs + 0.1 * torch.tanh(obs[:, :1] * act[:, :1]) + 0.05 * scale
    return obs, act, next_obs


def test_xavier_init_is_glorot_uniform_with_zero_biases():
    torch.manual_seed(0)
    model = EnsembleDynamics(OBS, ACT, 2, [64, 32], weight_init="xavier")
    for layer in model.layers:
        fan_in, fan_out = layer.weight.shape[1:]
        bound = math.sqrt(6.0 / (fan_in + fan_out))
        assert layer.weight.abs().max() <= bound
        assert layer.weight.abs().max() > 0.9 * bound  # uniform, not a narrower draw
        assert torch.all(layer.bias == 0)
    torch_init = EnsembleDynamics(OBS, ACT, 2, [64, 32])
    assert torch_init.layers[0].bias.abs().max() > 0
    with pytest.raises(ValueError, match="weight_init must be one of"):
        EnsembleDynamics(OBS, ACT, 2, [8], weight_init="he")


def _progressive(method: str) -> ProgressiveDynamics:
    torch.manual_seed(1)
    source = EnsembleDynamics(OBS, ACT, 2, [16, 16])
    source.normalizer.fit(*_data(200, 5, scale=3.0, shift=1.0))
    return ProgressiveDynamics(source, method)


@pytest.mark.parametrize("kind", ["plain", "ptl", "pnn", "pnn_v1"])
def test_preserving_refit_keeps_the_function_of_raw_inputs(kind):
    model = EnsembleDynamics(OBS, ACT, 2, [16, 16]) if kind == "plain" else _progressive(kind)
    model.refit_normalizer(*_data(300, 0), update="preserve")  # first fit: plain fit
    probe_obs, probe_act, _ = _data(50, 9, scale=2.0)
    before = model(probe_obs, probe_act)
    # new data with other statistics: the stats change a lot, the function must not
    model.refit_normalizer(*_data(300, 1, scale=4.0, shift=2.0), update="preserve")
    assert not torch.allclose(model.normalizer.obs_std, torch.ones(OBS), atol=0.5)
    torch.testing.assert_close(model(probe_obs, probe_act), before, rtol=1e-4, atol=1e-5)
    # a plain refit of the same data changes what the kept weights compute
    model.refit_normalizer(*_data(300, 2, scale=0.5, shift=-1.0), update="refit")
    assert not torch.allclose(model(probe_obs, probe_act), before, rtol=1e-3, atol=1e-3)


def test_frozen_normalizer_keeps_the_first_statistics():
    model = EnsembleDynamics(OBS, ACT, 2, [8])
    model.refit_normalizer(*_data(100, 0), update="freeze")
    first = model.normalizer.obs_std.clone()
    model.refit_normalizer(*_data(100, 1, scale=5.0), update="freeze")
    torch.testing.assert_close(model.normalizer.obs_std, first)
    with pytest.raises(ValueError, match="normalizer update must be one of"):
        model.refit_normalizer(*_data(100, 1), update="sometimes")


def _fit(noise: float, seed: int):
    torch.manual_seed(0)
    model = EnsembleDynamics(OBS, ACT, 2, [16])
    obs, act, next_obs = _data(256, 3)
    model.normalizer.fit(obs, act, next_obs)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    rng = np.random.default_rng(seed)
    fit_dynamics(model, opt, obs, act, next_obs, 3, 64, rng, noise_to_signal=noise)
    return torch.cat([p.detach().ravel() for p in model.parameters()])


def test_training_noise_is_seeded_and_changes_the_fit():
    torch.testing.assert_close(_fit(0.01, 0), _fit(0.01, 0))  # reproducible
    assert not torch.allclose(_fit(0.01, 0), _fit(0.0, 0))  # the noise is applied
    assert not torch.allclose(_fit(0.01, 0), _fit(0.01, 1))  # and drawn from the seed
    with pytest.raises(ValueError, match="noise_to_signal"):
        _fit(-0.1, 0)


class _DropsAfter(PointMassEnv):
    """A point mass whose episode terminates after ``life`` steps (an early 'drop')."""

    def __init__(self, life: int = 3) -> None:
        super().__init__()
        self.life, self._t = life, 0

    def reset(self, *, seed=None, options=None):
        self._t = 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self._t += 1
        return obs, reward, terminated or self._t >= self.life, truncated, info


TINY = dict(batch_size=16, model={"ensemble_size": 2, "net_arch": [8]}, fitting={"n_epochs": 1},
            planner={"horizon": 2, "n_samples": 8},
            collection={"n_random_rollouts": 3, "random_rollout_length": 6,
                        "rollouts_per_iteration": 1},
            device="cpu", termination_penalty=None)  # fmt: skip


def tiny(**changes):
    """TINY with ``changes`` (a group's dict updates that group's fields)."""
    return with_settings(TINY, **changes)


class _StopAtFirstTraining(BaseCallback):
    """Stops learning at the first step after the model's first training."""

    def _on_step(self) -> bool:
        return self.model.n_trainings == 0


def _first_training_step(**kwargs) -> tuple[PTLAgent, int]:
    env = gym.wrappers.TimeLimit(_DropsAfter(life=3), 30)
    agent = PTLAgent("MPCPolicy", env, seed=0, **tiny(**kwargs))
    agent.learn(total_timesteps=200, callback=_StopAtFirstTraining())
    return agent, agent.num_timesteps


def test_random_phase_counts_steps_and_restarts_dropped_rollouts():
    agent, steps = _first_training_step(experimental={"random_phase_in_steps": True})
    # 3 x 6 = 18 random steps before the first training, in rollouts of at most 3 steps
    assert agent.random_steps_done == 18
    assert steps == 18 + 1  # the first MPC step, after which the callback stopped
    lengths = agent.replay_buffer.trajectory_summaries()["length"]
    assert lengths[:-1].sum() == 18 and lengths.max() <= 3
    # counting rollouts instead: 3 rollouts that each drop after 3 steps end the phase
    old, old_steps = _first_training_step(experimental={"random_phase_in_steps": False})
    assert old.random_rollouts_done >= 3 and old_steps - 1 < 18


def test_random_steps_are_added_to_every_iteration():
    env = gym.wrappers.TimeLimit(PointMassEnv(), 10)
    kwargs = tiny(collection={"n_random_rollouts": 1, "random_rollout_length": 4})
    plain = PTLAgent("MPCPolicy", env, seed=0, **kwargs).learn(total_timesteps=4 + 10 + 10)
    mixed_kwargs = with_settings(kwargs, collection={"random_steps_per_iteration": 5})
    mixed = PTLAgent("MPCPolicy", env, seed=0, **mixed_kwargs)
    mixed.learn(total_timesteps=4 + 15 + 15)
    # plain: 1 random rollout + 2 MPC rollouts; mixed: each iteration is 2 random
    # rollouts (4 + 1 steps) and then one MPC rollout
    assert plain.replay_buffer.trajectory_summaries()["length"].tolist() == [4, 10, 10]
    assert mixed.replay_buffer.trajectory_summaries()["length"].tolist() == [4, 4, 1, 10, 4, 1, 10]
    assert mixed.n_trainings == plain.n_trainings == 3
    with pytest.raises(ValueError, match="collection.random_steps_per_iteration must be"):
        bad = with_settings(kwargs, collection={"random_steps_per_iteration": -1})
        PTLAgent("MPCPolicy", env, **bad)


def test_risk_aversion_scores_mean_minus_k_std_over_members():
    # member e predicts state + (e + 1) * action: returns (reward = next state) differ by member
    def dynamics(state, action):
        scale = torch.arange(1, state.shape[0] + 1, dtype=state.dtype).view(-1, 1, 1, 1)
        return state + scale * action[..., :1]

    def reward(obs, action, next_obs):
        return next_obs[..., 0]

    obs = torch.zeros(1, 1)
    actions = torch.tensor([0.5, -0.2]).view(1, 2, 1, 1).expand(1, 2, 3, 1).contiguous()
    # the state after t + 1 steps is (e + 1) * a * (t + 1); the return sums those
    per_member = torch.tensor(
        [[sum((e + 1) * a * (t + 1) for t in range(3)) for a in (0.5, -0.2)] for e in range(3)]
    )
    mean = rollout_returns(dynamics, reward, obs, actions, 3)
    averse = rollout_returns(dynamics, reward, obs, actions, 3, risk_aversion=2.0)
    torch.testing.assert_close(mean[0], per_member.mean(0))
    expected = per_member.mean(0) - 2.0 * per_member.std(0, correction=0)
    torch.testing.assert_close(averse[0], expected)


BAODING_TINY = tiny(
    termination_penalty=None, collection={"n_random_rollouts": 2, "random_rollout_length": 5}
)


def test_baoding_agent_scores_against_known_targets_and_trains_on_the_ball_swap():
    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, **BAODING_TINY)
    task = agent.env.get_attr("task")[0]
    assert agent.policy.state_correction == task.known_target_states
    (perm,) = agent.observation_symmetries
    data = agent.replay_buffer
    agent.learn(total_timesteps=10)
    t = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in data.transitions().items()
         if k in ("obs", "action", "next_obs")}  # fmt: skip
    obs, act, next_obs = agent._augmented(t["obs"], t["action"], t["next_obs"])
    n = t["obs"].shape[0]
    assert obs.shape[0] == 2 * n
    torch.testing.assert_close(obs[n:], t["obs"][:, perm])
    torch.testing.assert_close(next_obs[n:], t["next_obs"][:, perm])
    torch.testing.assert_close(act[n:], t["action"])
    # the paper's scoring and no augmentation, on request; none for unequal balls
    plain = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0,
                     **with_settings(BAODING_TINY, planner={"known_targets": False},
                                     fitting={"symmetry_augmentation": False}))  # fmt: skip
    assert plain.policy.state_correction is None
    assert plain._augmented(t["obs"], t["action"], t["next_obs"])[0].shape[0] == n
    mixed = PTLAgent("MPCPolicy", "PTL-Baoding-BigSmall-v0", seed=0, **BAODING_TINY)
    assert mixed.observation_symmetries == []


def test_known_targets_survive_save_and_load(tmp_path):
    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, **BAODING_TINY)
    agent.learn(total_timesteps=10)
    agent.save(tmp_path / "agent.zip")
    loaded = PTLAgent.load(tmp_path / "agent.zip")
    assert loaded.policy.state_correction is not None
    assert loaded.model_settings.weight_init == "xavier" and loaded.fitting.train_noise == 0.01
    obs = agent.env.reset()
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0],
                               agent.predict(obs, deterministic=True)[0], atol=1e-6)  # fmt: skip


class _CountingNoise(ActionNoise):
    """A constant offset that counts its draws and resets (SB3's ActionNoise interface)."""

    def __init__(self, offset: float, dim: int) -> None:
        super().__init__()
        self.offset, self.dim, self.draws, self.resets = offset, dim, 0, 0

    def __call__(self) -> np.ndarray:
        self.draws += 1
        return np.full(self.dim, self.offset, dtype=np.float32)

    def reset(self) -> None:
        self.resets += 1


def test_action_noise_moves_only_the_training_rollouts_actions():
    env = gym.wrappers.TimeLimit(PointMassEnv(), 10)
    kwargs = tiny(collection={"n_random_rollouts": 1, "random_rollout_length": 4})
    plain = PTLAgent("MPCPolicy", env, seed=0, **kwargs).learn(total_timesteps=4 + 10)
    noise = _CountingNoise(0.25, 2)
    noised = PTLAgent("MPCPolicy", env, seed=0, action_noise=noise, **kwargs)
    noised.learn(total_timesteps=4 + 10)
    a, b = plain.replay_buffer.transitions()["action"], noised.replay_buffer.transitions()["action"]
    # the random phase is never noised; the first MPC step is planned from the same
    # state by the same seeded planner, so it differs by the offset (clipped to the box)
    np.testing.assert_array_equal(a[:4], b[:4])
    np.testing.assert_allclose(b[4], np.clip(a[4] + 0.25, -1.0, 1.0), atol=1e-6)
    assert noise.draws == 10  # one draw per MPC step
    assert noise.resets >= 2  # at the MPC rollout's start and at its end
    # evaluation plans without it
    obs, _ = env.reset(seed=3)
    before = noise.draws
    noised.predict(obs, deterministic=True)
    assert noise.draws == before


def test_action_noise_number_is_seeded_gaussian_and_checked():
    env = gym.wrappers.TimeLimit(PointMassEnv(), 10)
    kwargs = tiny(collection={"n_random_rollouts": 1, "random_rollout_length": 4})
    noisy = with_settings(kwargs, collection={"action_noise": 0.2})
    runs = [PTLAgent("MPCPolicy", env, seed=0, **noisy).learn(4 + 20) for _ in range(2)]
    plain = PTLAgent("MPCPolicy", env, seed=0, **kwargs).learn(4 + 20)
    first, second = (run.replay_buffer.transitions()["action"] for run in runs)
    np.testing.assert_array_equal(first, second)
    moved = first[4:] - plain.replay_buffer.transitions()["action"][4:]
    assert np.abs(moved).max() > 0.05  # the noise reached the stored actions
    assert np.abs(first).max() <= 1.0
    silent = PTLAgent("MPCPolicy", env, **with_settings(kwargs, collection={"action_noise": 0.0}))
    assert silent.action_noise is None and silent.collection.action_noise is None
    for bad in (-0.1, float("nan"), "0.1"):
        with pytest.raises(ValueError, match="action_noise must be a finite number >= 0"):
            PTLAgent("MPCPolicy", env, **with_settings(kwargs, collection={"action_noise": bad}))
    with pytest.raises(TypeError, match="action_noise must be an ActionNoise or None"):
        PTLAgent("MPCPolicy", env, action_noise=0.1, **kwargs)
    with pytest.raises(ValueError, match="give the action noise once"):
        PTLAgent("MPCPolicy", env, action_noise=_CountingNoise(0.1, 2), **noisy)


def test_action_noise_correlation_gives_an_ou_process_with_the_given_steady_std():
    env = gym.wrappers.TimeLimit(PointMassEnv(), 10)
    agent = PTLAgent("MPCPolicy", env, seed=0, **tiny(collection={"action_noise": 0.2},
                     experimental={"action_noise_correlation": 0.8}))  # fmt: skip
    draws = np.stack([agent.action_noise() for _ in range(20_000)])[100:]  # past the start
    np.testing.assert_allclose(draws.std(axis=0), 0.2, rtol=0.05)
    lag1 = [np.corrcoef(draws[:-1, i], draws[1:, i])[0, 1] for i in range(draws.shape[1])]
    np.testing.assert_allclose(lag1, 0.8, atol=0.03)
    firsts = []
    for _ in range(2_000):  # each episode starts the process at 0: one innovation's std
        agent.action_noise.reset()
        firsts.append(agent.action_noise())
    np.testing.assert_allclose(np.std(firsts), 0.2 * np.sqrt(1 - 0.8**2), rtol=0.1)
    white = PTLAgent("MPCPolicy", env, seed=0, **tiny(collection={"action_noise": 0.2}))
    white = white.action_noise
    samples = np.stack([white() for _ in range(5_000)])
    assert abs(np.corrcoef(samples[:-1, 0], samples[1:, 0])[0, 1]) < 0.05
    for bad in (1.0, -0.1, float("nan")):
        with pytest.raises(
            ValueError, match=r"experimental.action_noise_correlation must be a number in \[0, 1\)"
        ):
            PTLAgent("MPCPolicy", env, **tiny(collection={"action_noise": 0.2},
                     experimental={"action_noise_correlation": bad}))  # fmt: skip
    with pytest.raises(ValueError, match="needs a collection.action_noise > 0"):
        PTLAgent("MPCPolicy", env, **tiny(experimental={"action_noise_correlation": 0.5}))


def test_action_noise_is_vectorized_over_envs():
    from stable_baselines3.common.env_util import make_vec_env

    vec = make_vec_env(lambda: gym.wrappers.TimeLimit(PointMassEnv(), 10), n_envs=2, seed=0)
    kwargs = tiny(collection={"n_random_rollouts": 2, "random_rollout_length": 4,
                              "action_noise": 0.2})  # fmt: skip
    agent = PTLAgent("MPCPolicy", vec, seed=0, **kwargs)
    agent.learn(total_timesteps=8 + 20)
    assert isinstance(agent.action_noise, VectorizedActionNoise)
    assert agent.num_timesteps == 28
