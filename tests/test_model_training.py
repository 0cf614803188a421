"""Training levers for the model: the multi-step loss (windows of consecutive transitions
rolled open-loop) and minibatches of each member's own."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from point_mass import PointMassEnv
from stable_baselines3.common.callbacks import BaseCallback

from ptl_agents import PTLAgent
from ptl_agents.fitting import fit_dynamics, successor_index, transition_windows
from ptl_agents.models import EnsembleDynamics
from ptl_agents.presets import with_settings
from ptl_agents.progressive import ProgressiveDynamics

OBS, ACT = 5, 2


def _trajectories(lengths, seed=0):
    """Transitions of random trajectories, shuffled; returns tensors and ids/steps."""
    g = torch.Generator().manual_seed(seed)
    obs, act, nxt, tid, step = [], [], [], [], []
    for k, length in enumerate(lengths):
        states = torch.randn(length + 1, OBS, generator=g).cumsum(0)
        obs.append(states[:-1])
        nxt.append(states[1:])
        act.append(torch.rand(length, ACT, generator=g) * 2 - 1)
        tid += [k] * length
        step += list(range(length))
    order = torch.randperm(sum(lengths), generator=g)
    cat = [torch.cat(x)[order] for x in (obs, act, nxt)]
    return (*cat, np.asarray(tid)[order.numpy()], np.asarray(step)[order.numpy()])


def test_successor_index_follows_each_trajectory_and_stops_at_its_end_or_a_gap():
    tid = np.array([2, 0, 0, 2, 0, 1, 2])
    step = np.array([1, 1, 0, 0, 2, 0, 3])  # trajectory 2 lacks step 2: a gap
    succ = successor_index(tid, step)
    assert succ.tolist() == [-1, 4, 1, 0, -1, -1, -1]


def test_windows_are_cut_at_the_trajectory_end():
    obs, act, nxt, tid, step = _trajectories([4, 2])
    succ = torch.as_tensor(successor_index(tid, step))
    rows, valid = transition_windows(succ, torch.arange(obs.shape[0]), 3)
    for b in range(obs.shape[0]):
        left = int((tid == tid[b]).sum()) - int(step[b])  # steps left in the trajectory
        assert valid[:, b].tolist() == [t < left for t in range(3)]
        for t in range(1, min(left, 3)):  # consecutive transitions: s'_t = s_{t+1}
            torch.testing.assert_close(obs[rows[t, b]], nxt[rows[t - 1, b]])


def _rolled_open_loop_loss(model, start_obs, actions, next_obs, valid):
    """The multi-step loss by another route: the states the planner's rollout predicts
    along each window (every member from the true first state, on its own predictions).
    A step's normalized state-change error is the gap between its predicted and its true
    next state in units of the state changes' std; each member's mean over the steps
    inside the windows, summed over the members."""
    with torch.no_grad():
        states = model.rollout(start_obs, actions.permute(1, 0, 2)[:, None])  # (H+1, E, B, 1, .)
    gap = (states[1:, :, :, 0] - next_obs[:, None]) / model.normalizer.delta_std
    per_step = torch.where(valid[:, None], (gap**2).mean(dim=-1), 0.0)  # (H, E, B)
    return (per_step.sum(dim=(0, 2)) / valid.sum()).sum()


def test_multistep_loss_rolls_each_member_on_its_own_predictions():
    torch.manual_seed(0)
    model = EnsembleDynamics(OBS, ACT, 3, [16])
    obs, act, nxt, tid, step = _trajectories([6, 5, 3])
    model.normalizer.fit(obs, act, nxt)
    succ = torch.as_tensor(successor_index(tid, step))
    start = torch.arange(obs.shape[0])
    rows, valid = transition_windows(succ, start, 4)
    assert not valid.all() and valid[1:].any()  # windows of several steps, some cut short
    loss = model.multistep_loss(obs[start], act[rows], nxt[rows], valid)
    expected = _rolled_open_loop_loss(model, obs[start], act[rows], nxt[rows], valid)
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)
    # not the loss of one step from each true state, which the later steps would be
    # if the members were not rolled on their own predictions
    restarted = sum(model.loss(obs[rows[t][valid[t]]], act[rows[t][valid[t]]],
                               nxt[rows[t][valid[t]]]) * valid[t].sum()
                    for t in range(4)) / valid.sum()  # fmt: skip
    assert not torch.allclose(loss, restarted, rtol=1e-3)
    # one step is eq. 7's loss
    one = model.multistep_loss(obs, act[None], nxt[None], torch.ones(1, obs.shape[0], dtype=bool))
    torch.testing.assert_close(one, model.loss(obs, act, nxt))


def test_multistep_loss_works_for_progressive_models():
    torch.manual_seed(1)
    source = EnsembleDynamics(OBS, ACT, 2, [8])
    obs, act, nxt, tid, step = _trajectories([5, 4])
    source.normalizer.fit(obs, act, nxt)
    model = ProgressiveDynamics(source, "ptl")
    model.normalizer.fit(obs, act, nxt)
    succ = torch.as_tensor(successor_index(tid, step))
    rows, valid = transition_windows(succ, torch.arange(obs.shape[0]), 3)
    loss = model.multistep_loss(obs, act[rows], nxt[rows], valid)
    # the progressive model's own open-loop predictions, source column and links included
    expected = _rolled_open_loop_loss(model, obs, act[rows], nxt[rows], valid)
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)
    loss.backward()  # the gradient trains the target column, never the frozen source
    assert all(p.grad is None for p in model.source.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.trainable_parameters())


def _fit(horizon, noise=0.01, seed=0):
    torch.manual_seed(0)
    model = EnsembleDynamics(OBS, ACT, 2, [16])
    obs, act, nxt, tid, step = _trajectories([20, 15, 9])
    model.normalizer.fit(obs, act, nxt)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    succ = torch.as_tensor(successor_index(tid, step))
    fit_dynamics(model, opt, obs, act, nxt, 3, 16, np.random.default_rng(seed),
                 noise_to_signal=noise, horizon=horizon, successor=succ)  # fmt: skip
    return torch.cat([p.detach().ravel() for p in model.parameters()])


def test_fit_with_a_horizon_is_seeded_and_differs_from_one_step():
    torch.testing.assert_close(_fit(3), _fit(3))
    assert not torch.allclose(_fit(3), _fit(1))
    assert not torch.allclose(_fit(3, noise=0.0), _fit(3))  # the noise is applied
    with pytest.raises(ValueError, match="horizon must be a whole number"):
        _fit(0)
    model = EnsembleDynamics(OBS, ACT, 2, [4])
    obs, act, nxt, *_ = _trajectories([4])
    opt = torch.optim.Adam(model.parameters())
    with pytest.raises(ValueError, match="needs successor"):
        fit_dynamics(model, opt, obs, act, nxt, 1, 2, np.random.default_rng(0), horizon=2)


def test_agent_trains_with_a_loss_horizon_and_keeps_it(tmp_path):
    env = gym.wrappers.TimeLimit(PointMassEnv(), 10)
    kwargs = dict(batch_size=8, model={"ensemble_size": 2, "net_arch": [8]},
                  planner={"horizon": 2, "n_samples": 8},
                  collection={"n_random_rollouts": 2, "random_rollout_length": 5,
                              "rollouts_per_iteration": 1}, device="cpu", seed=0)  # fmt: skip

    def trained(loss_horizon, member_batches="independent"):
        agent = PTLAgent("MPCPolicy", env, experimental={"loss_horizon": loss_horizon},
                         fitting={"n_epochs": 2, "member_batches": member_batches},
                         **kwargs)  # fmt: skip
        agent.learn(total_timesteps=30)
        params = torch.cat([p.detach().ravel() for p in agent.policy.dynamics.parameters()])
        return agent, params

    agent, params = trained(4)
    torch.testing.assert_close(trained(4)[1], params)  # seeded
    assert not torch.allclose(trained(1)[1], params)
    assert not torch.allclose(trained(4, "shared")[1], params)
    agent.save(tmp_path / "agent.zip")
    loaded = PTLAgent.load(tmp_path / "agent.zip", env=env)
    assert loaded.experimental.loss_horizon == 4
    assert loaded.fitting.member_batches == "independent"
    assert loaded.settings() == agent.settings()
    with pytest.raises(ValueError, match="experimental.loss_horizon must be a whole number"):
        PTLAgent("MPCPolicy", env, experimental={"loss_horizon": 0}, **kwargs)
    with pytest.raises(ValueError, match="fitting.member_batches must be one of"):
        PTLAgent("MPCPolicy", env, fitting={"member_batches": "bagged"}, **kwargs)


def _twin_members(member_batches, horizon=1):
    """Fit a 2-member model whose members start equal; return their weight gap."""
    torch.manual_seed(0)
    model = EnsembleDynamics(OBS, ACT, 2, [16])
    with torch.no_grad():
        for layer in model.layers:
            layer.weight[1] = layer.weight[0]
            layer.bias[1] = layer.bias[0]
    obs, act, nxt, tid, step = _trajectories([20, 15, 9])
    model.normalizer.fit(obs, act, nxt)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    succ = torch.as_tensor(successor_index(tid, step))
    fit_dynamics(model, opt, obs, act, nxt, 2, 8, np.random.default_rng(0), horizon=horizon,
                 successor=succ, member_batches=member_batches, noise_to_signal=0.01)  # fmt: skip
    gaps = [(layer.weight[0] - layer.weight[1]).detach().abs().max() for layer in model.layers]
    return float(max(gaps))


@pytest.mark.parametrize("horizon", [1, 3])
def test_independent_member_batches_make_equal_members_differ(horizon):
    assert _twin_members("shared", horizon) == 0.0  # same minibatches, same noise
    assert _twin_members("independent", horizon) > 1e-3
    with pytest.raises(ValueError, match="member_batches must be one of"):
        _twin_members("bootstrap")


#: A tiny warm-started agent whose trainings take one gradient step each.
WARM = dict(batch_size=8, model={"ensemble_size": 2, "net_arch": [8]},
            fitting={"n_epochs": 1, "reinitialize_model": False, "max_gradient_steps": 1},
            planner={"horizon": 2, "n_samples": 8},
            collection={"n_random_rollouts": 2, "random_rollout_length": 5,
                        "rollouts_per_iteration": 1}, device="cpu")  # fmt: skip


def _learned_agent(seed=0):
    env = gym.wrappers.TimeLimit(PointMassEnv(), 10)
    agent = PTLAgent("MPCPolicy", env, seed=seed, **with_settings(WARM, fitting={
        "max_gradient_steps": None}))  # fmt: skip
    return agent.learn(total_timesteps=30)


def _weights(agent):
    return torch.cat([p.detach().ravel() for p in agent.policy.dynamics.parameters()])


def test_refit_model_trains_a_fresh_model_for_exactly_the_steps_given(tmp_path):
    agent = _learned_agent()
    before, updates, seconds = _weights(agent), agent._n_updates, agent.training_seconds
    agent.refit_model(37)
    assert agent._n_updates - updates == 37  # several epochs of 2-3 minibatches
    assert agent.training_seconds > seconds
    twin = _learned_agent()
    torch.testing.assert_close(_weights(twin), before)
    twin.train(gradient_steps=37)  # a warm continuation ends elsewhere
    assert not torch.allclose(_weights(twin), _weights(agent))
    again = _learned_agent()
    again.refit_model(37)
    torch.testing.assert_close(_weights(again), _weights(agent))  # seeded
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="gradient_steps must be a whole number"):
            agent.refit_model(bad)
    torch.testing.assert_close(_weights(again), _weights(agent))  # nothing changed
    # a loaded agent (no logger yet) refits too
    again.save(tmp_path / "agent.zip")
    again.save_replay_buffer(tmp_path / "buffer.npz")
    loaded = PTLAgent.load(tmp_path / "agent.zip", env=gym.wrappers.TimeLimit(PointMassEnv(), 10))
    loaded.load_replay_buffer(tmp_path / "buffer.npz")
    loaded.refit_model(5)
    assert loaded._n_updates == again._n_updates + 5
    assert not loaded._custom_logger  # a later learn() sets up its own logging

    class RefitInside(BaseCallback):
        def _on_step(self) -> bool:
            self.model.refit_model(3)
            return True

    with pytest.raises(RuntimeError, match="after learn"):
        loaded.learn(total_timesteps=5, callback=RefitInside(), reset_num_timesteps=False)
    # fresh Xavier weights have zero biases, and one Adam step moves each by about lr
    layers = agent.policy.dynamics.layers
    assert max(float(layer.bias.detach().abs().max()) for layer in layers) > 3e-3
    agent.refit_model(1)
    assert max(float(layer.bias.detach().abs().max()) for layer in layers) <= 1.01e-3


def _warm_agent(seed=0, **kwargs):
    """A tiny warm-started agent whose trainings take one gradient step each; a group's
    dict in ``kwargs`` updates that group of :data:`WARM`."""
    env = gym.wrappers.TimeLimit(PointMassEnv(), 10)
    return PTLAgent("MPCPolicy", env, seed=seed, **with_settings(WARM, **kwargs))


def test_refit_every_makes_every_kth_training_a_fresh_uncapped_fit(monkeypatch):
    import ptl_agents.fitting as ptl_module

    calls = []

    def recording_fit(model, optimizer, obs, *args, **kwargs):
        epochs, cap = args[2], args[5]
        calls.append({"epochs": epochs, "cap": cap, "lr": optimizer.param_groups[0]["lr"],
                      "adam_state": len(optimizer.state)})  # fmt: skip
        return fit_dynamics(model, optimizer, obs, *args, **kwargs)

    monkeypatch.setattr(ptl_module, "fit_dynamics", recording_fit)

    def run(seed=0, **kwargs):
        agent = _warm_agent(seed, learning_rate=lambda progress: 5e-3 * progress, **kwargs)
        resets = []
        reset = agent.policy.dynamics.reset_parameters
        monkeypatch.setattr(agent.policy.dynamics, "reset_parameters",
                            lambda: (resets.append(agent.n_trainings), reset()))  # fmt: skip
        calls.clear()
        agent.learn(total_timesteps=50)
        return agent, resets, list(calls)

    agent, resets, fits = run(fitting={"refit_every": 2, "refit_epochs": 3})
    assert agent.n_trainings == 5
    assert resets == [2, 4]  # trainings 2 and 4 start from fresh weights
    for index, fit in enumerate(fits):
        fresh = index in (2, 4)
        assert fit["epochs"] == (3 if fresh else 1)
        assert fit["cap"] == (None if fresh else 1)  # a fresh fit is not capped
        if fresh:  # a new optimizer at the schedule's start, not at the decayed rate
            assert fit["lr"] == pytest.approx(5e-3)
            assert fit["adam_state"] == 0
        elif index > 0:
            assert fit["lr"] < 4e-3 and fit["adam_state"] > 0  # warm: decayed, kept
    twin, _, _ = run(fitting={"refit_every": 2, "refit_epochs": 3})
    torch.testing.assert_close(_weights(twin), _weights(agent))  # seeded
    plain, plain_resets, _ = run()
    assert plain_resets == []
    assert not torch.allclose(_weights(plain), _weights(agent))
    # an explicit cap caps a fresh fit too
    calls.clear()
    agent.n_trainings = 6
    agent.train(gradient_steps=2)
    assert calls[-1]["cap"] == 2 and calls[-1]["epochs"] == 3
    for bad in ({"refit_every": -1}, {"refit_every": 1.5}, {"refit_every": True},
                {"refit_epochs": 0}, {"refit_epochs": True}):  # fmt: skip
        with pytest.raises(ValueError, match=f"fitting.{next(iter(bad))} must be a whole number"):
            run(fitting=bad)


def test_agent_chains_stay_inside_each_trajectory_and_each_symmetry_image(monkeypatch):
    """The successors the agent hands to the fit: held-out trajectories and images."""
    from ptl_agents import fitting as ptl_module

    env = gym.wrappers.TimeLimit(PointMassEnv(), 6)
    agent = PTLAgent("MPCPolicy", env, seed=0, **with_settings(
        WARM, fitting={"reinitialize_model": True, "max_gradient_steps": None},
        collection={"n_random_rollouts": 12, "random_rollout_length": 6},
        experimental={"loss_horizon": 3}))  # fmt: skip
    agent.observation_symmetries = [np.array([1, 0, 3, 2])]  # x <-> y mirror
    seen = {}

    def spy(model, optimizer, obs, actions, next_obs, *args, successor=None, **kwargs):
        seen.update(obs=obs, next_obs=next_obs, successor=successor)
        return 1, 1, [0.0]

    monkeypatch.setattr(ptl_module, "fit_dynamics", spy)
    agent.learn(total_timesteps=12 * 6)
    obs, nxt, succ = seen["obs"], seen["next_obs"], seen["successor"]
    data = agent.replay_buffer.transitions()
    held = data["trajectory"] % 10 == 9
    n_train = int((~held).sum())
    assert held.any() and obs.shape[0] == 2 * n_train  # one image per transition
    has = succ >= 0
    torch.testing.assert_close(obs[succ[has]], nxt[has])  # each chain step follows on
    n_trajectories = len(np.unique(data["trajectory"][~held]))
    assert int((~has).sum()) == 2 * n_trajectories  # one end per trajectory and image
    assert bool(((succ[has] >= n_train) == (torch.nonzero(has)[:, 0] >= n_train)).all())


def test_shrink_perturb_interpolates_to_a_fresh_draw_and_spares_the_source_column():
    model = EnsembleDynamics(OBS, ACT, ensemble_size=2, net_arch=[8, 8], weight_init="xavier")
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)  # trained weights, far from any fresh draw (biases included)
    before = [p.detach().clone() for p in model.parameters()]
    torch.manual_seed(3)
    model.reset_parameters()
    fresh = [p.detach().clone() for p in model.parameters()]
    for p, old in zip(model.parameters(), before, strict=True):
        p.data.copy_(old)
    torch.manual_seed(3)  # the same fresh draw
    model.shrink_perturb(0.25)
    for p, old, new in zip(model.parameters(), before, fresh, strict=True):
        torch.testing.assert_close(p.detach(), 0.75 * old + 0.25 * new)
    for bad in (0, 1.5, -0.1, "0.2", True):
        with pytest.raises(ValueError, match=r"mix must be a number in \(0, 1\]"):
            model.shrink_perturb(bad)
    # a progressive model re-draws its own column only: the source stays exact
    target = ProgressiveDynamics(model, method="ptl")
    source = [p.detach().clone() for p in target.source.parameters()]
    own = [layer.weight.detach().clone() for layer in target.layers]
    target.shrink_perturb(0.5)
    for p, old in zip(target.source.parameters(), source, strict=True):
        torch.testing.assert_close(p.detach(), old)
    # (its Xavier biases are zero before and after, so the weights tell)
    assert all(not torch.equal(layer.weight.detach(), old)
               for layer, old in zip(target.layers, own, strict=True))  # fmt: skip


def test_shrink_perturb_every_kth_warm_training_is_seeded_and_checked(monkeypatch):
    def run(seed=0, **kwargs):
        agent = _warm_agent(seed, **kwargs)
        mixes = []
        shrink = agent.policy.dynamics.shrink_perturb
        monkeypatch.setattr(
            agent.policy.dynamics,
            "shrink_perturb",
            lambda mix: (mixes.append((agent.n_trainings, mix)), shrink(mix)),
        )
        agent.learn(total_timesteps=50)
        return agent, mixes

    agent, mixes = run(experimental={"shrink_perturb_every": 2, "shrink_perturb_mix": 0.3})
    assert agent.n_trainings == 5
    assert mixes == [(2, 0.3), (4, 0.3)]  # never the first training
    twin, _ = run(experimental={"shrink_perturb_every": 2, "shrink_perturb_mix": 0.3})
    torch.testing.assert_close(_weights(twin), _weights(agent))  # seeded
    plain, plain_mixes = run()
    assert plain_mixes == []
    assert not torch.allclose(_weights(plain), _weights(agent))
    # with periodic fresh fits, a fresh fit takes its turn and is not shrunk
    _, both = run(experimental={"shrink_perturb_every": 1}, fitting={"refit_every": 2})
    assert [k for k, _ in both] == [1, 3]
    assert agent.settings().experimental.shrink_perturb_every == 2
    for bad in ({"shrink_perturb_every": -1}, {"shrink_perturb_every": True}):
        with pytest.raises(ValueError, match="shrink_perturb_every must be a whole number"):
            run(experimental=bad)
    for bad in (0.0, 1.2, True):
        with pytest.raises(ValueError, match=r"shrink_perturb_mix must be a number in \(0, 1\]"):
            run(experimental={"shrink_perturb_mix": bad})


@pytest.mark.parametrize("group, key", [("fitting", "refit_every"),
                                        ("experimental", "shrink_perturb_every")])  # fmt: skip
def test_a_periodic_reset_needs_a_warm_model_and_stays_with_its_source(group, key):
    with pytest.raises(ValueError, match=f"{key} > 0 needs .*reinitialize_model=False"):
        PTLAgent("MPCPolicy", gym.wrappers.TimeLimit(PointMassEnv(), 10), **{group: {key: 2}})
    source = _warm_agent(**{group: {key: 2}})
    source.learn(total_timesteps=20)
    finetune = {"method": "finetune", "selection": "none"}
    with pytest.raises(ValueError, match="discards"):
        PTLAgent.transfer(source, gym.wrappers.TimeLimit(PointMassEnv(), 10), finetune,
                          **{group: {key: 2}})  # fmt: skip
    # a transfer does not inherit the source's periodic resets
    target = PTLAgent.transfer(source, gym.wrappers.TimeLimit(PointMassEnv(), 10), finetune)
    assert getattr(getattr(target, group), key) == 0


def test_a_transfer_inherits_the_action_noise_restarted_and_can_turn_it_off():
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    source = _warm_agent(collection={"action_noise": 0.2},
                         experimental={"action_noise_correlation": 0.5})  # fmt: skip
    source.learn(total_timesteps=20)
    source.action_noise()  # as if mid-episode: the source's process has moved
    assert np.all(source.action_noise.noise_prev != 0)

    def transfer(**kwargs):
        return PTLAgent.transfer(source, gym.wrappers.TimeLimit(PointMassEnv(), 10),
                                 {"method": "finetune", "selection": "none"}, **kwargs)  # fmt: skip

    noise = transfer().action_noise
    assert isinstance(noise, OrnsteinUhlenbeckActionNoise) and noise is not source.action_noise
    assert (noise._theta, noise._dt) == (source.action_noise._theta, 1.0)
    np.testing.assert_allclose(noise._sigma, source.action_noise._sigma)
    np.testing.assert_array_equal(noise.noise_prev, 0.0)  # restarted, not the source's state
    assert transfer(collection={"action_noise": 0}).action_noise is None
    white = transfer(collection={"action_noise": 0.3},
                     experimental={"action_noise_correlation": 0.0}).action_noise  # fmt: skip
    assert transfer(collection={"action_noise": 0.3}).experimental.action_noise_correlation == 0.5
    assert not isinstance(white, OrnsteinUhlenbeckActionNoise)
    np.testing.assert_allclose(white._sigma, 0.3)


def test_a_wall_clock_budget_starts_no_fresh_fit_it_cannot_finish():
    from point_mass import PointMassEnv
    from test_pddm_fidelity import tiny

    from ptl_agents.run_callbacks import StepLimit, WallClockLimit

    agent = PTLAgent("MPCPolicy", PointMassEnv(), seed=0,
                     **tiny(fitting={"refit_every": 1, "refit_epochs": 1,
                                     "reinitialize_model": False}))  # fmt: skip
    # the random phase and the first (warm) training, then an iteration (30 steps) and
    # its training, the first fresh fit
    agent.learn(10**6, callback=StepLimit(agent.collection.random_rollout_length * 3 + 31))
    assert agent.n_trainings == 2
    assert agent.last_fresh_fit_seconds > 0  # the fresh fit ran and was timed
    assert agent.next_training_is_fresh_fit  # refit_every=1: every later one is fresh
    trainings, steps = agent.n_trainings, agent.num_timesteps
    # a fit measured at an hour does not fit in 30 minutes: stop before its rollouts
    agent.last_fresh_fit_seconds = 3600.0
    # (the step limit only stops a regression from running on)
    agent.learn(10**6, callback=[WallClockLimit(30.0), StepLimit(steps + 40)],
                reset_num_timesteps=False)  # fmt: skip
    assert (agent.n_trainings, agent.num_timesteps) == (trainings, steps + 1)
    # a short one does: the same budget trains on (stopped here by the step limit)
    agent.last_fresh_fit_seconds = 0.01
    agent.learn(10**6, callback=[WallClockLimit(30.0), StepLimit(steps + 41)],
                reset_num_timesteps=False)  # fmt: skip
    assert agent.n_trainings > trainings
