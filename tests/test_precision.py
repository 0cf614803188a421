"""bfloat16 planning and training against float32, and the fast planning paths.

bfloat16 works on every CPU (emulated where the hardware lacks it, only slower), so
none of these tests needs the hardware; only ``"auto"``'s choice depends on it, and
that is tested with the hardware check replaced.
"""

import io
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from point_mass import PointMassEnv, point_mass_reward

from ptl_agents import PTLAgent, precision
from ptl_agents.fitting import fit_dynamics
from ptl_agents.models import EnsembleDynamics
from ptl_agents.policies import MPCPolicy
from ptl_agents.presets import CPU, QUICK
from ptl_agents.progressive import ProgressiveDynamics

OBS, ACT = 4, 2


def _point_mass_data(n_steps=3000, seed=0):
    env = gym.wrappers.TimeLimit(PointMassEnv(), 30)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    for _ in range(n_steps):
        action = rng.uniform(-2, 2, size=ACT).astype(np.float32)
        next_obs, _, terminated, truncated, _ = env.step(action)
        rows.append((obs, action / 2.0, next_obs))  # the model sees actions in [-1, 1]
        obs = env.reset()[0] if terminated or truncated else next_obs
    return tuple(torch.as_tensor(np.array(x), dtype=torch.float32) for x in zip(*rows, strict=True))


@pytest.fixture(scope="module")
def data():
    return _point_mass_data()


def _trained(data, dtype=torch.float32, seed=0, epochs=15):
    torch.manual_seed(seed)
    model = EnsembleDynamics(OBS, ACT, ensemble_size=3, net_arch=[128, 128])
    model.normalizer.fit(*data)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    rng = np.random.default_rng(seed)
    fit_dynamics(model, optimizer, *data, epochs, 256, rng, compute_dtype=dtype)
    return model


def _random_normalizer(model, g):
    norm = model.normalizer
    with torch.no_grad():
        norm.obs_mean.copy_(torch.randn(norm.obs_mean.shape, generator=g) * 3)
        norm.obs_std.copy_(torch.rand(norm.obs_std.shape, generator=g) + 0.2)
        norm.action_mean.copy_(torch.randn(norm.action_mean.shape, generator=g) * 0.1)
        norm.action_std.copy_(torch.rand(norm.action_std.shape, generator=g) * 0.5 + 0.3)
        norm.delta_mean.copy_(torch.randn(norm.delta_mean.shape, generator=g) * 0.1)
        norm.delta_std.copy_(torch.rand(norm.delta_std.shape, generator=g) + 0.1)


@pytest.mark.parametrize("method", ["plain", "ptl", "pnn", "pnn_v1"])
@pytest.mark.parametrize("net_arch", [[24, 16], [16], [16, 24, 32]])
def test_fast_planning_path_equals_stepwise_forward(method, net_arch):
    g = torch.Generator().manual_seed(1)
    torch.manual_seed(1)
    source = EnsembleDynamics(6, 3, ensemble_size=3, net_arch=net_arch)
    _random_normalizer(source, g)
    model = source if method == "plain" else ProgressiveDynamics(source, method)
    _random_normalizer(model, g)  # the target statistics differ from the source's
    if hasattr(model, "alphas"):
        with torch.no_grad():  # a negative alpha switches a ptl link off: covered too
            model.alphas.copy_(torch.linspace(-0.5, 1.5, model.alphas.numel()))
    obs = torch.randn(2, 6, generator=g) * 3
    actions = torch.randn(2, 5, 4, 3, generator=g) * 1.5  # some outside [-1, 1]: clipped
    for dtype, tolerance in ((torch.float32, 1e-5), (torch.bfloat16, 3e-2)):
        model.compute_dtype = dtype
        fast = list(model.imagine(obs, actions))
        reference = list(model.imagine_stepwise(obs, actions))
        assert len(fast) == len(reference) == 4
        for (s, a, nxt), (s_ref, a_ref, nxt_ref) in zip(fast, reference, strict=True):
            assert nxt.dtype == torch.float32  # states stay float32 in either precision
            torch.testing.assert_close(a, a_ref)
            scale = nxt_ref.abs().max()
            assert (nxt - nxt_ref).abs().max() / scale < tolerance, (dtype, method)
            assert (s - s_ref).abs().max() / scale < tolerance


def _policy(model, horizon=5, n_samples=200, precision_name="float32"):
    obs_space = spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
    act_space = spaces.Box(-1, 1, (ACT,), np.float32)
    policy = MPCPolicy(obs_space, act_space, lambda _: 1e-3, point_mass_reward,
                       model={"ensemble_size": 3, "net_arch": [128, 128]},
                       planner={"horizon": horizon, "n_samples": n_samples}, planner_seed=0,
                       precision=precision_name)  # fmt: skip
    policy.dynamics.load_state_dict(model.state_dict())
    return policy


def _spearman(a, b):
    rank_a, rank_b = (torch.argsort(torch.argsort(x)).double() for x in (a, b))
    return torch.corrcoef(torch.stack([rank_a, rank_b]))[0, 1].item()


def test_bfloat16_plans_like_float32(data):
    """Same model, observations and noise: bf16 and float32 choose nearly the same action.

    bfloat16 keeps 8 mantissa bits, so each matmul's output is off by about 0.4 %
    of its size (accumulation stays float32); the states stay float32, so over H=5
    steps the predicted returns differ by well under 1 % and MPPI's softmax weights
    (kappa 20) barely move. Measured: action cosine 0.99999, return rank correlation
    0.99996. The bounds (0.995 and 0.999) sit far above what another model trained
    on the same data gives (action cosine 0.90), so a precision bug that changes
    what the model predicts (states drifting in bf16, a lost bias) fails them.
    """
    model = _trained(data)
    policy32, policy16 = _policy(model), _policy(model, precision_name="bfloat16")
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(16, OBS, generator=g) * torch.tensor([0.5, 0.5, 0.3, 0.3])
    a32, _ = policy32.plan(obs, deterministic=True)
    a16, _ = policy16.plan(obs, deterministic=True)
    cosine = torch.nn.functional.cosine_similarity(a32, a16, dim=-1)
    assert cosine.min() > 0.995, cosine
    # the candidates' predicted returns rank alike
    candidates = torch.rand(16, 200, 5, ACT, generator=g) * 2 - 1
    r32 = policy32.predicted_returns(obs, candidates)
    r16 = policy16.predicted_returns(obs, candidates)
    assert r16.dtype == torch.float32
    rank_corr = min(_spearman(r32[i], r16[i]) for i in range(16))
    assert rank_corr > 0.999, rank_corr
    # and the bf16 returns are bf16's round-off away, not exact (the bf16 path ran)
    assert 0 < (r32 - r16).abs().max() < 0.05 * r32.abs().max()


def test_bfloat16_training_reaches_float32_loss(data):
    losses = {}
    for dtype in (torch.float32, torch.bfloat16):
        model = _trained(data, dtype=dtype)
        for p in model.parameters():
            assert p.dtype == torch.float32  # master weights stay float32
        with torch.no_grad():
            losses[dtype] = model.loss(*data).item() / model.ensemble_size
    untrained = EnsembleDynamics(OBS, ACT, ensemble_size=3, net_arch=[128, 128])
    untrained.normalizer.fit(*data)
    with torch.no_grad():
        start = untrained.loss(*data).item() / 3
    assert losses[torch.float32] < 0.05 * start  # training learned the dynamics
    relative = abs(losses[torch.bfloat16] - losses[torch.float32]) / losses[torch.float32]
    assert relative < 0.10, losses  # within a few percent (both are near the noise floor)


TINY = dict(batch_size=32, model={"ensemble_size": 2, "net_arch": [16, 16]},
            fitting={"n_epochs": 2}, planner={"horizon": 3, "n_samples": 32},
            collection={"n_random_rollouts": 2, "random_rollout_length": 5,
                        "rollouts_per_iteration": 1}, device="cpu")  # fmt: skip


@pytest.mark.parametrize("trained_in, loaded_in", [("bfloat16", "float32"),
                                                   ("float32", "bfloat16")])  # fmt: skip
def test_save_in_one_precision_load_in_the_other(tmp_path, trained_in, loaded_in):
    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, precision=trained_in, **TINY)
    agent.learn(total_timesteps=25)
    assert agent.precision == trained_in
    agent.save(tmp_path / "agent.zip")
    loaded = PTLAgent.load(tmp_path / "agent.zip", precision=loaded_in)
    assert loaded.precision == loaded_in and loaded.policy.precision == loaded_in
    assert loaded.policy.compute_dtype == precision.resolve_precision(loaded_in)
    with zipfile.ZipFile(tmp_path / "agent.zip") as archive:
        weights = torch.load(io.BytesIO(archive.read("policy.pth")), weights_only=True)
    floats = [v for v in weights.values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float32 for v in floats)  # saved as float32
    obs, _ = gym.make("PTL-Baoding-Big-v0").reset(seed=4)
    agent.set_precision(loaded_in)
    expected, _ = agent.predict(obs, deterministic=True)
    got, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
    # the default load keeps the saved precision
    assert PTLAgent.load(tmp_path / "agent.zip").precision == trained_in


def test_precision_values_and_auto(monkeypatch):
    with pytest.raises(ValueError, match="precision must be one of"):
        PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", precision="float16", **TINY)
    assert precision.resolve_precision("float32") == torch.float32
    assert precision.resolve_precision("bfloat16") == torch.bfloat16
    for native, expected in ((True, torch.bfloat16), (False, torch.float32)):
        monkeypatch.setattr(precision, "native_bfloat16", lambda _t, n=native: (n, "test"))
        assert precision.resolve_precision("auto", "cpu") == expected
        assert precision.describe_precision("auto").endswith("(auto: test)")
    assert QUICK["precision"] == CPU["precision"] == "auto"


def test_auto_follows_this_machine():
    native, why = precision.native_bfloat16("cpu")
    assert isinstance(why, str) and why
    expected = torch.bfloat16 if native else torch.float32
    assert precision.resolve_precision("auto") == expected
