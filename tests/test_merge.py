"""Pooling ensembles and merging agents: each member computes what it computed before."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_agent import TINY

from ptl_agents import PTLAgent
from ptl_agents.cli import main
from ptl_agents.models import EnsembleDynamics, pool_ensembles
from ptl_agents.presets import with_settings
from ptl_agents.progressive import ProgressiveDynamics
from ptl_agents.ptl import merge_agents


def _fitted(ensemble_size: int, scale: float, seed: int) -> EnsembleDynamics:
    """A model whose normalizer differs from the others' (another data scale)."""
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = EnsembleDynamics(5, 3, ensemble_size, [8, 8])
    obs = torch.randn(200, 5, generator=generator) * scale + scale
    actions = torch.rand(200, 3, generator=generator) * 2 - 1
    next_obs = obs + torch.randn(200, 5, generator=generator) * 0.1 * scale
    model.normalizer.fit(obs, actions, next_obs)
    return model


def test_pooled_members_predict_what_their_models_predicted():
    models = [_fitted(2, 1.0, 0), _fitted(3, 4.0, 1)]
    before = [m.state_dict() for m in models]
    pooled = pool_ensembles(models)
    assert pooled.ensemble_size == 5
    torch.testing.assert_close(pooled.normalizer.obs_std, models[0].normalizer.obs_std)
    obs, actions = torch.randn(7, 5) * 2, torch.rand(7, 3) * 2.4 - 1.2  # some clipped
    expected = torch.cat([m(obs, actions) for m in models])
    torch.testing.assert_close(pooled(obs, actions), expected, rtol=1e-5, atol=1e-5)
    sequences = torch.rand(2, 4, 3, 3) * 2 - 1
    planned = torch.cat([m.rollout(obs[:2], sequences) for m in models], dim=1)
    torch.testing.assert_close(pooled.rollout(obs[:2], sequences), planned, rtol=1e-5,
                               atol=1e-5)  # fmt: skip
    for model, state in zip(models, before, strict=True):  # the inputs are untouched
        for name, value in model.state_dict().items():
            torch.testing.assert_close(value, state[name])


def test_pooling_refuses_what_cannot_be_pooled():
    with pytest.raises(ValueError, match="at least two"):
        pool_ensembles([_fitted(2, 1.0, 0)])
    wider = EnsembleDynamics(5, 3, 2, [8, 9])
    with pytest.raises(ValueError, match="net_arch"):
        pool_ensembles([_fitted(2, 1.0, 0), wider])
    progressive = ProgressiveDynamics(EnsembleDynamics(5, 3, 2, [8, 8]), "ptl")
    with pytest.raises(ValueError, match="one kind"):
        pool_ensembles([_fitted(2, 1.0, 0), progressive])
    other_method = ProgressiveDynamics(EnsembleDynamics(5, 3, 2, [8, 8]), "pnn")
    with pytest.raises(ValueError, match="one method"):
        pool_ensembles([progressive, other_method])


def _progressive(method: str, source: EnsembleDynamics, scale: float, seed: int,
                 alphas: list[float]) -> ProgressiveDynamics:  # fmt: skip
    """A target over ``source`` with its own normalizer, random links and set alphas."""
    torch.manual_seed(seed)
    model = ProgressiveDynamics(source, method)
    model.normalizer.load_state_dict(_fitted(2, scale, seed + 10).normalizer.state_dict())
    with torch.no_grad():
        for module in (*model.layers, *model.laterals, *getattr(model, "adapters", ())):
            module.weight.normal_(0.0, 0.5)  # links as strong as the target's own layers
        if hasattr(model, "alphas"):
            model.alphas.copy_(torch.tensor(alphas))
    return model


@pytest.mark.parametrize("method", ["ptl", "pnn", "pnn_v1"])
def test_pooled_progressive_members_predict_what_their_models_predicted(method):
    sources = [_fitted(2, 1.0, 0), _fitted(2, 3.0, 1)]
    # two targets of one source (two seeds of one transfer) and one of another source;
    # a negative alpha closes its link in "ptl" and flips its adapter in "pnn"
    models = [_progressive(method, sources[0], 2.0, 2, [0.3, 0.8]),
              _progressive(method, sources[0], 0.5, 3, [-0.4, 1.7]),
              _progressive(method, sources[1], 4.0, 4, [0.9, 0.2])]  # fmt: skip
    pooled = pool_ensembles(models)
    assert type(pooled) is ProgressiveDynamics and pooled.method == method
    assert pooled.ensemble_size == pooled.source.ensemble_size == 6
    obs, actions = torch.randn(7, 5) * 2, torch.rand(7, 3) * 2 - 1
    expected = torch.cat([m(obs, actions) for m in models])
    torch.testing.assert_close(pooled(obs, actions), expected, rtol=1e-4, atol=1e-4)
    assert (expected[:2] - expected[2:4]).abs().max() > 0.1  # the runs' members differ
    sequences = torch.rand(2, 4, 3, 3) * 2 - 1
    planned = torch.cat([m.rollout(obs[:2], sequences) for m in models], dim=1)
    torch.testing.assert_close(pooled.rollout(obs[:2], sequences), planned, rtol=1e-4,
                               atol=1e-4)  # fmt: skip
    # the source columns pooled beside them: each target member keeps its own
    torch.testing.assert_close(
        pooled.source(obs, actions),
        torch.cat([sources[0](obs, actions)] * 2 + [sources[1](obs, actions)]),
        rtol=1e-4, atol=1e-4,
    )  # fmt: skip
    assert not any(p.requires_grad for p in pooled.source.parameters())


@pytest.fixture(scope="module")
def two_agents(tmp_path_factory):
    folder = tmp_path_factory.mktemp("merge")
    paths = []
    for seed in (0, 1):
        agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=seed, **TINY)
        agent.learn(total_timesteps=30 + 10 * seed)
        agent.save(folder / f"seed{seed}.zip")
        paths.append(folder / f"seed{seed}.zip")
    return paths


def test_a_merged_agent_plans_with_every_member_and_saves_as_a_checkpoint(two_agents, tmp_path):
    agents = [PTLAgent.load(p, device="cpu") for p in two_agents]
    merged = merge_agents(two_agents, device="cpu")
    assert merged.policy.ensemble_size == merged.model_settings.ensemble_size == 4
    assert merged.policy_kwargs["model"]["ensemble_size"] == 4
    assert merged.num_timesteps == 30 + 40  # the data behind all the members
    assert merged.evaluation_planner == agents[0].evaluation_planner
    # a reset pose, not a random observation: from one far outside the data every member
    # predicts a drop, and the returns' shared penalty (about -1,500) hides the members'
    # differences inside the tolerance
    reset_obs, _ = gym.make("PTL-Baoding-Big-v0").reset(seed=0)
    obs = torch.as_tensor(reset_obs[None], dtype=torch.float32)
    actions = torch.rand(1, 24) * 2 - 1
    expected = torch.cat([a.policy.dynamics(obs, actions) for a in agents])
    torch.testing.assert_close(merged.policy.dynamics(obs, actions), expected, rtol=1e-5,
                               atol=1e-5)  # fmt: skip
    merged.save(tmp_path / "merged.zip")
    loaded = PTLAgent.load(tmp_path / "merged.zip", device="cpu")
    torch.testing.assert_close(loaded.policy.dynamics(obs, actions), expected, rtol=1e-5,
                               atol=1e-5)  # fmt: skip
    # it plans with every member: a candidate's return is the mean over the 4 members,
    # so the mean of the two agents' own (2 members each)
    candidates = torch.rand(1, 6, 2, 24) * 2 - 1
    each = [a.policy.predicted_returns(obs, candidates) for a in agents]
    torch.testing.assert_close(loaded.policy.predicted_returns(obs, candidates),
                               (each[0] + each[1]) / 2, rtol=1e-4, atol=1e-3)  # fmt: skip
    assert not torch.allclose(each[0], each[1], rtol=1e-4, atol=1e-3)  # the members differ
    action, _ = loaded.predict(obs.numpy(), deterministic=True)
    assert action.shape == (1, 24) and np.isfinite(action).all()
    np.testing.assert_array_equal(action, merged.predict(obs.numpy(), deterministic=True)[0])
    # the caller's agent keeps its own model
    assert agents[0].policy.dynamics.ensemble_size == 2
    merge_agents(agents)
    assert agents[0].policy.dynamics.ensemble_size == 2


def test_merging_refuses_one_agent_other_tasks_and_drop_risk(two_agents):
    with pytest.raises(ValueError, match="at least two"):
        merge_agents([two_agents[0]])
    cube = PTLAgent("MPCPolicy", "PTL-Cube-Big-v0", seed=0, **TINY)
    with pytest.raises(ValueError, match="observation_space shape"):
        merge_agents([two_agents[0], cube])
    risky = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0,
                     experimental={"drop_risk_weight": 0.5}, **TINY)  # fmt: skip
    with pytest.raises(ValueError, match="drop-risk"):
        merge_agents([two_agents[0], risky])


def test_ptl_merge_writes_the_merged_agent_and_keeps_the_inputs(two_agents, tmp_path, capsys):
    before = [p.read_bytes() for p in two_agents]
    out = tmp_path / "merged.zip"
    assert main(["merge", *map(str, two_agents), "-o", str(out)]) == 0
    assert "4 members from 2 agents" in capsys.readouterr().out
    assert PTLAgent.load(out, device="cpu").policy.ensemble_size == 4
    assert main(["evaluate", str(out), "PTL-Baoding-Big-v0", "--episodes", "1",
                 "--output", str(tmp_path / "eval")]) == 0  # fmt: skip
    assert (tmp_path / "eval" / "results.json").exists()
    # writing over an input is refused, and the input stays as it was
    assert main(["merge", *map(str, two_agents), "-o", str(two_agents[0])]) == 2
    assert "is one of the agents" in capsys.readouterr().err
    assert main(["merge", str(two_agents[0]), "-o", str(out)]) == 2
    assert [p.read_bytes() for p in two_agents] == before


@pytest.fixture
def two_runs(tmp_path_factory):
    """Two run folders (agent.zip and replay_buffer.npz each) of one task."""
    root = tmp_path_factory.mktemp("runs")
    paths = []
    for seed in (0, 1):
        agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=seed, **TINY)
        agent.learn(total_timesteps=30 + 10 * seed)
        (root / f"seed{seed}").mkdir()
        agent.save(root / f"seed{seed}" / "agent.zip")
        agent.save_replay_buffer(root / f"seed{seed}" / "replay_buffer.npz")
        paths.append(root / f"seed{seed}" / "agent.zip")
    return paths


def _trajectories(buffer):
    """The rewards of each whole trajectory (a run stopped mid-episode has one open)."""
    return [buffer.trajectory_steps(int(t))["reward"].tolist()
            for t in buffer.valid_trajectory_ids() if buffer._traj_complete[t]]  # fmt: skip


def test_a_merge_of_runs_keeps_every_runs_trajectories_beside_it(two_runs, tmp_path):
    from ptl_agents.checkpoints import read_replay_buffer
    from ptl_agents.merging import merge_runs
    from ptl_agents.run_folders import agent_buffer_file

    out = tmp_path / "pooled.zip"
    merged = merge_runs(two_runs, out)
    beside = agent_buffer_file(out)
    assert beside == tmp_path / "pooled.replay_buffer.npz"
    space = merged.observation_space, merged.action_space
    joined = read_replay_buffer(beside, *space, "cpu")
    runs = [read_replay_buffer(agent_buffer_file(p), *space, "cpu") for p in two_runs]
    expected = [r for run in runs for r in _trajectories(run)]
    assert len(expected) > 2
    np.testing.assert_allclose(
        np.concatenate(_trajectories(joined)), np.concatenate(expected), rtol=1e-3
    )  # fmt: skip (float16 storage)
    assert joined.size() == sum(len(r) for r in expected)


def test_a_merge_without_every_runs_data_writes_no_buffer(two_agents, tmp_path):
    from ptl_agents.merging import merge_runs
    from ptl_agents.run_folders import agent_buffer_file

    lines = []
    merge_runs(two_agents, tmp_path / "pooled.zip", log=lines.append)
    assert agent_buffer_file(tmp_path / "pooled.zip") is None
    assert "no replay buffer beside" in lines[0]


@pytest.mark.parametrize("method", ["ptl", "pnn", "pnn_v1", "finetune"])
def test_every_transfer_method_runs_from_a_merged_source_with_its_data(two_runs, tmp_path,
                                                                       method):  # fmt: skip
    from ptl_agents.merging import merge_runs
    from ptl_agents.run_folders import agent_buffer_file

    out = tmp_path / "pooled.zip"
    source = merge_runs(two_runs, out)
    # the preset's shape (2 members) gives way to the source's 4 for a reused network
    target = PTLAgent.transfer(out, "PTL-Baoding-Small-v0", {"method": method},
                               source_replay_buffer=agent_buffer_file(out), seed=0,
                               **with_settings(TINY, model={"ensemble_size": 4}))  # fmt: skip
    dynamics = target.policy.dynamics
    assert target.transfer_config["selected_source_trajectories"] >= 1
    obs = torch.as_tensor(target.observation_space.sample()[None], dtype=torch.float32)
    actions = torch.rand(1, 24) * 2 - 1
    expected = source.policy.dynamics(obs, actions)
    if method == "finetune":  # the target's members are the source's, member for member
        torch.testing.assert_close(dynamics(obs, actions), expected)
    else:  # target member k has source column k (one per pooled member) beside it
        assert dynamics.source.ensemble_size == dynamics.ensemble_size == 4
        torch.testing.assert_close(dynamics.source(obs, actions), expected)
    target.learn(total_timesteps=40)
    assert target.num_timesteps >= 40


def test_two_ptl_targets_merge_into_one_agent_that_plans_with_both(two_runs, tmp_path):
    targets = []
    for seed in (0, 1):
        target = PTLAgent.transfer(two_runs[0], "PTL-Baoding-Small-v0", {"method": "ptl"},
                                   seed=seed, **TINY)  # fmt: skip
        target.learn(total_timesteps=30)
        target.save(tmp_path / f"target{seed}.zip")
        targets.append(target)
    merged = merge_agents([tmp_path / "target0.zip", tmp_path / "target1.zip"], device="cpu")
    merged.save(tmp_path / "merged.zip")
    loaded = PTLAgent.load(tmp_path / "merged.zip", device="cpu")
    dynamics = loaded.policy.dynamics
    assert type(dynamics) is ProgressiveDynamics and dynamics.method == "ptl"
    assert dynamics.ensemble_size == dynamics.source.ensemble_size == 4
    reset_obs, _ = gym.make("PTL-Baoding-Small-v0").reset(seed=0)
    obs = torch.as_tensor(reset_obs[None], dtype=torch.float32)
    actions = torch.rand(1, 24) * 2 - 1
    expected = torch.cat([t.policy.dynamics(obs, actions) for t in targets])
    torch.testing.assert_close(dynamics(obs, actions), expected, rtol=1e-4, atol=1e-4)
    action, _ = loaded.predict(obs.numpy(), deterministic=True)
    assert action.shape == (1, 24) and np.isfinite(action).all()
    scratch = PTLAgent("MPCPolicy", "PTL-Baoding-Small-v0", seed=0, **TINY)
    with pytest.raises(ValueError, match="one kind"):
        merge_agents([tmp_path / "target0.zip", scratch])


def test_ptl_transfer_takes_the_network_shape_from_a_merged_source(two_runs, tmp_path, capsys):
    from ptl_agents.merging import merge_runs

    out = tmp_path / "pooled.zip"
    merge_runs(two_runs, out)
    # the tiny preset says 2 members; the source has 4, and the transfer takes the source's
    assert main(["transfer", str(out), "PTL-Baoding-Small-v0", "--preset", "tiny",
                 "--set", "total_timesteps=30", "--set", "eval_episodes=1",
                 "--output", str(tmp_path / "target")]) == 0  # fmt: skip
    target = PTLAgent.load(tmp_path / "target" / "agent.zip", device="cpu")
    assert target.policy.dynamics.ensemble_size == 4
    assert target.transfer_config["selected_source_trajectories"] >= 1


def test_members_taken_from_a_pooled_ensemble_are_the_first_model_bit_for_bit():
    from ptl_agents.models import ensemble_members

    models = [_fitted(2, 1.0, 0), _fitted(3, 4.0, 1)]
    pooled = pool_ensembles(models)
    first = ensemble_members(pooled, [0, 1])
    for name, value in models[0].state_dict().items():
        assert torch.equal(first.state_dict()[name], value), name
    # another subset, in the order asked: each member still predicts what it predicted
    obs, actions = torch.randn(7, 5) * 2, torch.rand(7, 3) * 2 - 1
    picked = ensemble_members(pooled, [4, 1])
    torch.testing.assert_close(picked(obs, actions), pooled(obs, actions)[[4, 1]])
    for members in ([], [0, 0], [5], [-1]):
        with pytest.raises(ValueError, match="distinct indices in 0..4"):
            ensemble_members(pooled, members)
    progressive = ProgressiveDynamics(EnsembleDynamics(5, 3, 2, [8, 8]), "ptl")
    with pytest.raises(ValueError, match="plain ensemble only"):
        ensemble_members(progressive, [0])


def test_source_members_are_checked_where_the_transfer_settings_are_made():
    from ptl_agents.runs import transfer_run
    from ptl_agents.settings import SettingsError, TransferSettings

    settings = TransferSettings(source_members=[0, 1, 2])
    assert settings.source_members == (0, 1, 2)
    assert TransferSettings.coerce(settings.to_dict()) == settings  # as a checkpoint keeps it
    assert TransferSettings().source_members is None
    for bad in ("012", [0, 0], [], [-1], [0.5], 2):
        with pytest.raises(SettingsError, match="source_members"):
            TransferSettings(source_members=bad)
        # a run is refused before its folder is touched
        with pytest.raises(SettingsError, match="source_members"):
            transfer_run("nowhere.zip", "PTL-Baoding-Small-v0", {}, "unused", source_members=bad)


@pytest.mark.parametrize("method", ["ptl", "finetune"])
def test_a_transfer_from_a_pooled_sources_first_members_is_the_transfer_from_its_first_run(
    two_runs, tmp_path, method
):
    from ptl_agents.merging import merge_runs
    from ptl_agents.run_folders import agent_buffer_file

    out = tmp_path / "pooled.zip"
    pooled = merge_runs(two_runs, out)
    data = agent_buffer_file(out)
    kwargs = {"source_replay_buffer": data, "seed": 3, **TINY}
    from_members = PTLAgent.transfer(pooled, "PTL-Baoding-Small-v0",
                                     {"method": method, "source_members": [0, 1]},
                                     **kwargs)  # fmt: skip
    from_run = PTLAgent.transfer(two_runs[0], "PTL-Baoding-Small-v0", {"method": method},
                                 **kwargs)  # fmt: skip
    assert pooled.policy.dynamics.ensemble_size == 4  # the caller's agent keeps its model
    assert from_members.policy.dynamics.ensemble_size == 2
    assert from_members.transfer_config["source_members"] == [0, 1]
    ours, theirs = from_members.policy.dynamics.state_dict(), from_run.policy.dynamics.state_dict()
    assert ours.keys() == theirs.keys()
    for name, value in theirs.items():
        assert torch.equal(ours[name], value), name
    # the same source data selected from
    picked = [from_members.replay_buffer, from_run.replay_buffer]
    assert _trajectories(picked[0]) == _trajectories(picked[1])
    with pytest.raises(ValueError, match="transfer.source_members: .*0..3 of this 4-member"):
        PTLAgent.transfer(pooled, "PTL-Baoding-Small-v0",
                          {"method": method, "source_members": [4]}, **kwargs)  # fmt: skip


def test_ptl_transfer_builds_the_target_on_the_source_members_it_is_given(two_runs, tmp_path,
                                                                          capsys):  # fmt: skip
    from ptl_agents.merging import merge_runs

    out = tmp_path / "pooled.zip"
    merge_runs(two_runs, out)
    args = ["transfer", str(out), "PTL-Baoding-Small-v0", "--preset", "tiny",
            "--set", "total_timesteps=30", "--set", "eval_episodes=1",
            "--output", str(tmp_path / "target")]  # fmt: skip
    assert main([*args, "--source-members", "2,3"]) == 0
    target = PTLAgent.load(tmp_path / "target" / "agent.zip", device="cpu")
    assert target.policy.dynamics.ensemble_size == 2
    assert target.transfer_config["source_members"] == [2, 3]
    # the run folder records them: resuming with other members is refused
    capsys.readouterr()
    assert main([*args, "--source-members", "0,1"]) == 2
    assert "source_members: [2, 3] -> [0, 1]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*args, "--source-members", "0,x"])
