"""Weighting the transitions just before real drops up in the model's loss."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_pddm_fidelity import _DropsAfter, tiny

from ptl_agents import PTLAgent
from ptl_agents.config import ConfigError, agent_kwargs, resolve
from ptl_agents.fitting import fit_dynamics, successor_index
from ptl_agents.models import EnsembleDynamics

OBS, ACT = 3, 2


def _batch(rows: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(rows, OBS, generator=g)
    act = torch.rand(rows, ACT, generator=g) * 2 - 1
    return obs, act, obs + torch.randn(rows, OBS, generator=g)


def _fitted_normalizer_model(obs, act, nxt, members: int = 2) -> EnsembleDynamics:
    torch.manual_seed(0)
    model = EnsembleDynamics(OBS, ACT, members, [8])
    model.normalizer.fit(obs, act, nxt)
    return model


def test_weighted_loss_is_each_members_weighted_mean_over_rows():
    obs, act, nxt = _batch(12)
    model = _fitted_normalizer_model(obs, act, nxt, members=3)
    weight = torch.tensor([1.0, 3.0, 2.0, 1.0, 4.0, 1.0, 2.0, 1.0, 3.0, 1.0, 1.0, 2.0])
    with torch.no_grad():
        # a whole-number weight counts its row that many times: eq. 7 of the rows repeated
        repeated = [x.repeat_interleave(weight.long(), dim=0) for x in (obs, act, nxt)]
        expected = model.loss(*repeated)
        torch.testing.assert_close(model.loss(obs, act, nxt, weight), expected)
        # a weighted mean: only the weights' ratios count
        torch.testing.assert_close(model.loss(obs, act, nxt, 0.25 * weight), expected)
        # all alike is eq. 7, whatever the common weight
        torch.testing.assert_close(model.loss(obs, act, nxt, torch.full((12,), 3.0)),
                                   model.loss(obs, act, nxt))  # fmt: skip
        # each member's own minibatch (E, B, dim) with its own weights
        stacked = [x.unsqueeze(0).expand(3, -1, -1) for x in (obs, act, nxt)]
        torch.testing.assert_close(model.loss(*stacked, weight.expand(3, -1)), expected)


def test_weighted_multistep_loss_of_one_step_is_the_weighted_loss():
    obs, act, nxt = _batch(10)
    model = _fitted_normalizer_model(obs, act, nxt)
    weight = torch.arange(1.0, 11.0)
    valid = torch.ones(1, 10, dtype=torch.bool)
    with torch.no_grad():
        multi = model.multistep_loss(obs, act[None], nxt[None], valid, weight[None])
        torch.testing.assert_close(multi, model.loss(obs, act, nxt, weight))
        # a step past a window's end counts for nothing, whatever its weight
        valid[0, :4] = False
        cut = model.multistep_loss(obs, act[None], nxt[None], valid, weight[None])
        torch.testing.assert_close(cut, model.loss(obs[4:], act[4:], nxt[4:], weight[4:]))


def test_up_weighted_rows_pull_the_fit_toward_their_targets():
    # two kinds of rows with the same input distribution and opposite state changes: the
    # model can only learn their (weighted) mean
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(2000, OBS, generator=g)
    act = torch.rand(2000, ACT, generator=g) * 2 - 1
    sign = torch.where(torch.arange(2000) % 2 == 0, 1.0, -1.0)
    nxt = obs.clone()
    nxt[:, 0] += sign
    probe = torch.randn(500, OBS, generator=g), torch.rand(500, ACT, generator=g) * 2 - 1

    def mean_change(row_weight):
        model = _fitted_normalizer_model(obs, act, nxt)
        optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
        fit_dynamics(model, optimizer, obs, act, nxt, 30, 128, np.random.default_rng(0),
                     row_weight=row_weight)  # fmt: skip
        with torch.no_grad():
            return float((model(*probe) - probe[0])[..., 0].mean())

    assert abs(mean_change(None)) < 0.15
    # weight 5 on the +1 rows: (5 - 1) / (5 + 1) = 2/3
    assert mean_change(torch.where(sign > 0, 5.0, 1.0)) == pytest.approx(2 / 3, abs=0.15)


@pytest.mark.parametrize(
    "weight", [torch.ones(7), torch.zeros(8), torch.full((8,), float("nan")), -torch.ones(8)]
)
def test_fit_refuses_row_weights_that_are_not_one_positive_number_per_transition(weight):
    obs, act, nxt = _batch(8)
    model = _fitted_normalizer_model(obs, act, nxt)
    optimizer = torch.optim.Adam(model.parameters())
    with pytest.raises(ValueError, match="row_weight must hold one finite weight > 0"):
        fit_dynamics(model, optimizer, obs, act, nxt, 1, 4, np.random.default_rng(0),
                     row_weight=weight)  # fmt: skip


def test_weighted_windows_count_their_own_rows_weights():
    obs, act, nxt = _batch(6)
    tid, step = np.zeros(6, dtype=int), np.arange(6)
    successor = torch.as_tensor(successor_index(tid, step))
    model = _fitted_normalizer_model(obs, act, nxt)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.0)  # a loss, no update
    kwargs = dict(horizon=3, successor=successor, max_steps=1)
    plain = fit_dynamics(model, optimizer, obs, act, nxt, 1, 6, np.random.default_rng(0),
                         **kwargs)  # fmt: skip
    same = fit_dynamics(model, optimizer, obs, act, nxt, 1, 6, np.random.default_rng(0),
                        row_weight=torch.full((6,), 2.0), **kwargs)  # fmt: skip
    other = fit_dynamics(model, optimizer, obs, act, nxt, 1, 6, np.random.default_rng(0),
                         row_weight=torch.arange(1.0, 7.0), **kwargs)  # fmt: skip
    assert same[2] == pytest.approx(plain[2])
    assert other[2] != pytest.approx(plain[2])


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), True, "5"])
def test_agent_refuses_a_bad_pre_drop_weight(bad):
    env = gym.wrappers.TimeLimit(_DropsAfter(life=8), 30)
    with pytest.raises(ValueError, match="pre_drop_weight must be a finite number > 0"):
        PTLAgent("MPCPolicy", env, **tiny(experimental={"pre_drop_weight": bad}))


def test_agent_weighs_the_steps_before_its_real_drops(tmp_path):
    env = gym.wrappers.TimeLimit(_DropsAfter(life=8), 30)
    agent = PTLAgent(
        "MPCPolicy",
        env,
        seed=0,
        **tiny(experimental={"pre_drop_weight": 5.0, "drop_risk_lookahead": 3}),
    )
    agent.learn(total_timesteps=40)
    data = agent.replay_buffer.transitions()
    mask = np.ones(data["done"].shape[0], dtype=bool)
    mask[::3] = False  # rows left out, at every phase of the trajectories
    # by the trajectories' ends: a step is among the last 3 of a trajectory that dropped
    ids, trajectory, step = np.unique(data["trajectory"]), data["trajectory"], data["step"]
    length = {t: int((trajectory == t).sum()) for t in ids}
    dropped = {t for t in ids if data["done"][(trajectory == t) & (step == length[t] - 1)].any()}
    soon = np.array(
        [t in dropped and s >= length[t] - 3 for t, s in zip(trajectory, step, strict=True)]
    )[mask]
    assert 0 < soon.mean() < 1  # the case has both kinds
    weight = agent._pre_drop_weights(data, mask, 2 * int(mask.sum())).numpy()
    # one weight per row, repeated for a symmetry image in the same order
    np.testing.assert_array_equal(weight, np.tile(np.where(soon, 5.0, 1.0), 2))
    agent.save(tmp_path / "agent.zip")
    assert PTLAgent.load(tmp_path / "agent.zip").experimental.pre_drop_weight == 5.0


def test_the_weight_changes_the_model_and_weight_one_is_eq_7():
    def trained(**kwargs):
        env = gym.wrappers.TimeLimit(_DropsAfter(life=8), 30)
        agent = PTLAgent("MPCPolicy", env, seed=3, **tiny(experimental=kwargs))
        agent.learn(total_timesteps=30)
        return torch.cat([p.detach().flatten() for p in agent.policy.dynamics.parameters()])

    default = trained()
    torch.testing.assert_close(trained(pre_drop_weight=1.0), default, rtol=0, atol=0)
    assert not torch.allclose(trained(pre_drop_weight=5.0), default)


def test_a_config_sets_the_weight_and_refuses_a_bad_one():
    config = resolve("tiny", overrides=["experimental.pre_drop_weight=5"])
    assert agent_kwargs(config)["experimental"]["pre_drop_weight"] == 5
    for bad in ("0", "-2", ".nan", "true"):
        with pytest.raises(ConfigError, match="pre_drop_weight must be a finite number > 0"):
            resolve("tiny", overrides=[f"experimental.pre_drop_weight={bad}"])
