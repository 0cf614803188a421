"""EnsembleDynamics and Normalizer (first piece of the agent issue)."""

import pytest
import torch

from ptl_agents.layers import Normalizer
from ptl_agents.models import EnsembleDynamics


def _data(n=512, obs_dim=6, act_dim=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, obs_dim, generator=g) * 2 + 1
    act = torch.rand(n, act_dim, generator=g) * 2 - 1
    mix = torch.randn(obs_dim + act_dim, obs_dim, generator=g) * 0.1
    next_obs = obs + torch.cat([obs, act], -1) @ mix + 0.05
    return obs, act, next_obs


def test_normalizer_fits_and_is_saved():
    obs, act, nxt = _data()
    norm = Normalizer(6, 3)
    norm.fit(obs, act, nxt)
    torch.testing.assert_close(norm.obs_mean, obs.mean(0))
    torch.testing.assert_close(norm.delta_std, (nxt - obs).std(0))
    assert {"obs_mean", "delta_std", "action_std"} <= set(norm.state_dict())
    x = norm.normalize_inputs(obs, act)
    torch.testing.assert_close(x[:, :6].mean(0), torch.zeros(6), atol=1e-5, rtol=0)
    delta = nxt - obs
    torch.testing.assert_close(norm.denormalize_delta(norm.normalize_delta(delta)), delta)
    with pytest.raises(ValueError, match="two transitions"):
        norm.fit(obs[:1], act[:1], nxt[:1])


def test_batched_members_equal_each_member_alone():
    torch.manual_seed(0)
    model = EnsembleDynamics(6, 3, ensemble_size=3, net_arch=[16, 16])
    obs, act, nxt = _data(n=40)
    model.normalizer.fit(obs, act, nxt)
    pred = model(obs, act)
    assert pred.shape == (3, 40, 6)
    x = model.normalizer.normalize_inputs(obs, act)
    for e in range(3):  # reference computation, one member at a time
        h = x
        for i, layer in enumerate(model.layers):
            h = h @ layer.weight[e] + layer.bias[e]
            if i < len(model.layers) - 1:
                h = torch.relu(h)
        torch.testing.assert_close(pred[e], obs + model.normalizer.denormalize_delta(h))
    # an (E, N, S, dim) batch, each member on its own rows, as a planner uses it
    per_member = obs[:24].reshape(1, 4, 6, 6).expand(3, -1, -1, -1)
    out = model(per_member, act[:24].reshape(1, 4, 6, 3).expand(3, -1, -1, -1))
    assert out.shape == (3, 4, 6, 6)
    torch.testing.assert_close(out.reshape(3, 24, 6), pred[:, :24])


def test_actions_are_clipped_at_the_input():
    torch.manual_seed(0)
    model = EnsembleDynamics(6, 3, net_arch=[8])
    obs, act, _ = _data(n=5)
    torch.testing.assert_close(model(obs, act.sign() * 5), model(obs, act.sign()))


def test_training_fits_a_linear_system():
    torch.manual_seed(0)
    obs, act, nxt = _data(n=2048)
    model = EnsembleDynamics(6, 3, ensemble_size=2, net_arch=[64, 64])
    model.normalizer.fit(obs, act, nxt)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    first = model.loss(obs, act, nxt).item()
    for _ in range(300):
        idx = torch.randint(0, 2048, (2, 256))
        loss = model.loss(obs[idx], act[idx], nxt[idx])  # each member its own minibatch
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = model.loss(obs, act, nxt).item()
    assert last < 0.05 * first
    err = (model(obs, act) - nxt).abs().mean().item()
    assert err < 0.1 * (nxt - obs).abs().mean().item()


def test_seeded_init_is_reproducible_and_reset_reinitializes():
    torch.manual_seed(1)
    a = EnsembleDynamics(6, 3, net_arch=[8])
    torch.manual_seed(1)
    b = EnsembleDynamics(6, 3, net_arch=[8])
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(pa, pb)
    before = a.layers[0].weight.detach().clone()
    a.reset_parameters()
    assert not torch.equal(before, a.layers[0].weight)
    # members differ from each other
    assert not torch.equal(a.layers[0].weight[0], a.layers[0].weight[1])


def test_bad_shapes_and_sizes_raise():
    model = EnsembleDynamics(6, 3, net_arch=[8])
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        model(torch.zeros(4, 5), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="same leading shape"):
        model(torch.zeros(4, 6), torch.zeros(5, 3))
    with pytest.raises(ValueError, match="ensemble_size"):
        EnsembleDynamics(6, 3, ensemble_size=0)


def test_fast_planning_rollout_equals_stepwise_forward():
    torch.manual_seed(0)
    model = EnsembleDynamics(6, 3, ensemble_size=3, net_arch=(16, 12, 8))
    obs, act = torch.randn(200, 6), torch.rand(200, 3) * 2 - 1
    model.normalizer.fit(obs * 3 + 1, act * 0.5, obs * 3 + 1 + torch.randn(200, 6))
    start = torch.randn(2, 6)
    actions = torch.randn(2, 5, 4, 3) * 1.5  # some outside [-1, 1]: both paths clip
    fast = list(model.imagine(start, actions))
    reference = list(model.imagine_stepwise(start, actions))
    assert len(fast) == len(reference) == 4
    for (s1, a1, n1), (s2, a2, n2) in zip(fast, reference, strict=True):
        assert s1.shape == s2.shape == (3, 2, 5, 6) and a1.shape == a2.shape == (3, 2, 5, 3)
        torch.testing.assert_close(s1, s2, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(a1, a2)
        torch.testing.assert_close(n1, n2, rtol=1e-4, atol=1e-4)
