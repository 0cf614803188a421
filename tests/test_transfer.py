"""Progressive dynamics (eq. 5 and the PNN variants) and PTLAgent.transfer end to end."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from ptl_agents import PTLAgent
from ptl_agents.buffers import PriorityTrajectoryReplayBuffer
from ptl_agents.models import EnsembleDynamics
from ptl_agents.progressive import (
    PROGRESSIVE_METHODS,
    TRANSFER_METHODS,
    ProgressiveDynamics,
    make_dynamics,
)

OBS, ACT, E, ARCH = 5, 3, 2, [8, 8]


def trained_source(seed=0):
    torch.manual_seed(seed)
    source = EnsembleDynamics(OBS, ACT, E, ARCH)
    obs, act = torch.randn(64, OBS), torch.rand(64, ACT) * 2 - 1
    source.normalizer.fit(obs, act, obs + 0.1 * torch.randn(64, OBS))
    return source


def data(n=64, seed=1):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=g)
    act = torch.rand(n, ACT, generator=g) * 2 - 1
    return obs, act, obs + 0.3 * act.sum(-1, keepdim=True) + 0.05 * torch.randn(n, OBS, generator=g)


@pytest.mark.parametrize("method", PROGRESSIVE_METHODS)
def test_source_column_is_frozen_and_alphas_learn(method):
    source = trained_source()
    model = ProgressiveDynamics(source, method)
    before = {k: v.clone() for k, v in model.source.state_dict().items()}
    alphas = model.alphas.detach().clone() if hasattr(model, "alphas") else None
    opt = torch.optim.Adam(model.trainable_parameters(), lr=1e-2)
    model.normalizer.fit(*data())
    for _ in range(20):
        loss = model.loss(*data())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert all(p.grad is None for p in model.source.parameters())
    for key, value in model.source.state_dict().items():
        assert torch.equal(value, before[key]), key
    if alphas is not None:
        assert isinstance(model.alphas, torch.nn.Parameter)
        assert not torch.allclose(model.alphas.detach(), alphas)  # the alphas train
        assert ((alphas >= 0) & (alphas <= 1)).all()  # drawn from U(0, 1):
        torch.manual_seed(5)
        draws = torch.cat([ProgressiveDynamics(source, method).alphas.detach() for _ in range(100)])
        assert draws.min() < 0.05 and draws.max() > 0.95  # spread over the unit interval
        assert abs(float(draws.mean()) - 0.5) < 0.06 and abs(float(draws.var()) - 1 / 12) < 0.02
    # the source copy is independent of the original
    pairs = zip(model.source.parameters(), source.parameters(), strict=True)
    assert not any(p is q for p, q in pairs)


@pytest.mark.parametrize("method", PROGRESSIVE_METHODS)
def test_zero_laterals_leave_the_target_column_alone(method):
    model = ProgressiveDynamics(trained_source(), method)
    model.normalizer.fit(*data())
    with torch.no_grad():
        for lateral in model.laterals:
            lateral.weight.zero_()
    alone = EnsembleDynamics(OBS, ACT, E, ARCH)
    alone.load_state_dict(
        {k: v for k, v in model.state_dict().items() if k.startswith(("layers", "normalizer"))}
    )
    obs, act, _ = data(seed=5)
    torch.testing.assert_close(model(obs, act), alone(obs, act))
    # and with the laterals back, the source column does change the prediction
    with torch.no_grad():
        for lateral in model.laterals:
            lateral.weight.normal_()
    assert not torch.allclose(model(obs, act), alone(obs, act))


def test_ptl_matches_eq5_written_out_for_one_member():
    model = ProgressiveDynamics(trained_source(), "ptl")
    model.normalizer.fit(*data())
    obs, act, _ = data(n=4, seed=9)
    j = 1  # member j of the target sees member j of the source
    src, tgt = model.source, model
    x_s = src.normalizer.normalize_inputs(obs, act)
    x_t = tgt.normalizer.normalize_inputs(obs, act)

    def lin(layer, x):
        return x @ layer.weight[j] + (layer.bias[j] if layer.bias is not None else 0)

    h_s1 = torch.relu(lin(src.layers[0], x_s))
    h_s2 = torch.relu(lin(src.layers[1], h_s1))
    a1, a2 = model.alphas
    h_t1 = torch.relu(lin(tgt.layers[0], x_t) + lin(model.laterals[0], torch.relu(a1 * h_s1)))
    h_t2 = torch.relu(lin(tgt.layers[1], h_t1) + lin(model.laterals[1], torch.relu(a2 * h_s2)))
    out = lin(tgt.layers[2], h_t2)  # no lateral into the output layer
    expected = obs + tgt.normalizer.denormalize_delta(out)
    torch.testing.assert_close(model(obs, act)[j], expected)


def literal_normalized_delta(model, obs, act):
    """The docstring's equations as written (alpha inside the ReLU, adapter on alpha h_S)."""
    x_s = model.source.normalizer.normalize_inputs(obs, act).expand(E, -1, -1)
    x_t = model.normalizer.normalize_inputs(obs, act).expand(E, -1, -1)
    h, source_hidden = x_s, []
    for layer in model.source.layers[:-1]:
        h = torch.relu(layer(h))
        source_hidden.append(h)
    h, last = x_t, len(model.layers) - 1
    for k, layer in enumerate(model.layers):
        z = layer(h)
        if k in model.lateral_into:
            i = model.lateral_into.index(k)
            h_s = source_hidden[model.lateral_from[i]]
            if model.method == "ptl":
                z = z + model.laterals[i](torch.relu(model.alphas[i] * h_s))
            elif model.method == "pnn":
                inner = model.adapters[i](model.alphas[i] * h_s)
                z = z + model.laterals[i](torch.relu(inner))
            else:
                z = z + model.laterals[i](h_s)
        h = z if k == last else torch.relu(z)
    return h


@pytest.mark.parametrize("method", PROGRESSIVE_METHODS)
@pytest.mark.parametrize("negative_alpha", [False, True])
def test_training_gradients_match_the_equations_as_written(method, negative_alpha):
    # the model moves each alpha out of the lateral's input to save a product in
    # backward; every gradient must stay that of the equations in the docstring
    model = ProgressiveDynamics(trained_source(), method)
    model.normalizer.fit(*data())
    if negative_alpha and hasattr(model, "alphas"):
        with torch.no_grad():
            model.alphas[0] = -0.4  # a closed ReLU link: no gradient through it either way
    obs, act, _ = data(n=16, seed=3)
    weights = torch.randn(E, 16, OBS, generator=torch.Generator().manual_seed(4))
    grads = []
    for forward in (model.normalized_delta, lambda o, a: literal_normalized_delta(model, o, a)):
        model.zero_grad(set_to_none=True)
        (forward(obs, act) * weights).sum().backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    assert {n for n in grads[0] if n.startswith("laterals")}, "the laterals get gradients"
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], msg=name)
    if negative_alpha and method == "ptl":
        assert float(grads[0]["alphas"][0]) == 0.0 and float(grads[0]["alphas"][1]) != 0.0


def test_make_dynamics_builds_every_method():
    for method in TRANSFER_METHODS:
        model = make_dynamics(method, OBS, ACT, E, ARCH)
        assert isinstance(model, EnsembleDynamics)
        assert isinstance(model, ProgressiveDynamics) == (method in PROGRESSIVE_METHODS)
    with pytest.raises(ValueError, match="unknown transfer method"):
        make_dynamics("distill", OBS, ACT)


# --- the agent ---------------------------------------------------------------------------
TINY = dict(batch_size=64, model={"ensemble_size": 2, "net_arch": [16, 16]},
            fitting={"n_epochs": 2}, planner={"horizon": 2, "n_samples": 16},
            collection={"n_random_rollouts": 2, "random_rollout_length": 5,
                        "rollouts_per_iteration": 1}, device="cpu")  # fmt: skip


@pytest.fixture(scope="module")
def source_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("source")
    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, **TINY)
    agent.learn(total_timesteps=60)
    agent.save(folder / "source.zip")
    agent.save_replay_buffer(folder / "buffer.pkl")
    return folder / "source.zip", folder / "buffer.pkl", agent


@pytest.mark.parametrize("method", TRANSFER_METHODS)
def test_each_method_builds_trains_saves_and_loads(method, source_files, tmp_path):
    source_zip, buffer_pkl, source = source_files
    target = PTLAgent.transfer(source_zip, "PTL-Baoding-Small-v0",
                               {"method": method, "sample_ratio": 0.5},
                               source_replay_buffer=buffer_pkl, seed=1, device="cpu")  # fmt: skip
    assert target.num_timesteps == 0  # transfer does not step the env
    buffer = target.replay_buffer
    assert isinstance(buffer, PriorityTrajectoryReplayBuffer)
    n_source = source.replay_buffer.trajectory_summaries()["id"].size
    origins = buffer.trajectory_summaries()["origin"]
    assert (origins == "source").sum() == max(1, int(np.floor(0.5 * n_source + 0.5)))
    src_state = source.policy.dynamics.state_dict()
    if method in PROGRESSIVE_METHODS:
        for key, value in target.policy.dynamics.source.state_dict().items():
            assert torch.equal(value, src_state[key])
    elif method == "finetune":
        for key, value in target.policy.dynamics.state_dict().items():
            assert torch.equal(value, src_state[key])
    target.learn(total_timesteps=40)
    assert target.num_timesteps == 40
    target.save(tmp_path / "target.zip")
    obs, _ = gym.make("PTL-Baoding-Small-v0").reset(seed=0)
    expected, _ = target.predict(obs, deterministic=True)
    loaded = PTLAgent.load(tmp_path / "target.zip", env=gym.make("PTL-Baoding-Small-v0"),
                           device="cpu")  # fmt: skip
    got, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(got, expected)
    assert type(loaded.policy.dynamics) is type(target.policy.dynamics)
    for key, value in target.policy.dynamics.state_dict().items():
        assert torch.equal(loaded.policy.dynamics.state_dict()[key], value), key
    assert loaded.transfer_config["method"] == method
    loaded.learn(total_timesteps=10, reset_num_timesteps=False)  # resumes training
    assert loaded.num_timesteps == 50


def test_source_data_is_removed_on_schedule_and_logged(source_files, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    source_zip, buffer_pkl, _ = source_files
    target = PTLAgent.transfer(source_zip, "PTL-Baoding-Small-v0",
                               {"sample_ratio": 1.0, "source_removal_fraction": 0.5},
                               source_replay_buffer=buffer_pkl, seed=0,
                               tensorboard_log=str(tmp_path), device="cpu")  # fmt: skip
    selected = target.transfer_config["selected_source_trajectories"]
    assert selected >= 2
    priorities = dict(zip(target.replay_buffer.trajectory_summaries()["id"],
                          target.replay_buffer.priority_values(), strict=True))  # fmt: skip
    target.learn(total_timesteps=10 + 100)  # random phase, then at least one MPC iteration
    s = target.replay_buffer.trajectory_summaries()
    left = s["id"][s["origin"] == "source"]
    assert len(left) <= selected - int(np.ceil(0.5 * selected))
    removed = set(priorities) - set(s["id"].tolist())
    if left.size and removed:  # the lowest priorities went first
        assert max(priorities[i] for i in removed) <= min(priorities[i] for i in left)
    run = next(tmp_path.glob("PTL_*"))
    tags = set(EventAccumulator(str(run)).Reload().Tags()["scalars"])
    assert {"transfer/source_transitions", "transfer/target_transitions",
            "transfer/alpha_1", "transfer/alpha_2"} <= tags  # fmt: skip


def test_mismatched_spaces_and_bad_settings_are_clear_errors(source_files):
    source_zip, buffer_pkl, _ = source_files
    with pytest.raises(ValueError, match="observation_space"):
        PTLAgent.transfer(source_zip, "PTL-Cube-Small-v0", device="cpu")
    with pytest.raises(ValueError, match=r"so model.net_arch must be the source's \[16, 16\]"):
        PTLAgent.transfer(source_zip, "PTL-Baoding-Small-v0", model={"net_arch": [32, 32]},
                          device="cpu")  # fmt: skip
    with pytest.raises(ValueError, match="transfer.method must be one of"):
        PTLAgent.transfer(source_zip, "PTL-Baoding-Small-v0", {"method": "distill"})
    with pytest.raises(ValueError, match=r"transfer.sample_ratio must be a number in \(0, 1\]"):
        PTLAgent.transfer(source_zip, "PTL-Baoding-Small-v0", {"sample_ratio": 0.0})
    with pytest.raises(TypeError, match="a field of the transfer settings now"):
        PTLAgent.transfer(source_zip, "PTL-Baoding-Small-v0", method="ptl")
    with pytest.raises(TypeError, match=r"'n_samples': n_samples is now planner.n_samples"):
        PTLAgent.transfer(source_zip, "PTL-Baoding-Small-v0", n_samples=8)
    # scratch may change the architecture: nothing of the source's networks is reused
    agent = PTLAgent.transfer(source_zip, "PTL-Baoding-Small-v0", {"method": "scratch"},
                              model={"net_arch": [32, 32]}, device="cpu")  # fmt: skip
    assert agent.policy.dynamics.net_arch == [32, 32]


def test_the_target_buffer_holds_only_the_selected_source_steps(source_files):
    source_zip, buffer_pkl, source = source_files
    target = PTLAgent.transfer(source_zip, "PTL-Baoding-Small-v0", {"sample_ratio": 0.5},
                               source_replay_buffer=buffer_pkl, seed=3, device="cpu")  # fmt: skip
    buffer = target.replay_buffer
    summaries = buffer.trajectory_summaries()
    assert (summaries["origin"] == "source").all() and summaries["id"].size >= 1
    # no dead rows of unselected trajectories: the filled rows are the selected steps
    assert buffer.size() == int(summaries["length"].sum())
    # the same draw as selecting among all source trajectories in one buffer
    every = PriorityTrajectoryReplayBuffer(10_000, target.observation_space,
                                           target.action_space, "cpu")  # fmt: skip
    for tid in source.replay_buffer.valid_trajectory_ids():
        every.insert_trajectory(source.replay_buffer.trajectory_steps(int(tid)))
    drawn = np.sort(every.select(0.5, rng=np.random.default_rng(3)))
    lengths = every.trajectory_summaries()["length"]
    assert summaries["length"].tolist() == lengths[drawn].tolist()
