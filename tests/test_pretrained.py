"""Pretrained agents by name: a registry with hashes, refusal of missing or changed files."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from ptl_agents import PTLAgent
from ptl_agents import pretrained as pre
from ptl_agents.presets import with_settings
from ptl_agents.settings import AgentSettings

TINY = dict(batch_size=16, model={"ensemble_size": 2, "net_arch": [8]}, fitting={"n_epochs": 1},
            planner={"horizon": 2, "n_samples": 8},
            collection={"n_random_rollouts": 1, "random_rollout_length": 5,
                        "rollouts_per_iteration": 1}, device="cpu")  # fmt: skip


@pytest.fixture
def registry(tmp_path, monkeypatch):
    run = tmp_path / "run"
    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, **TINY).learn(total_timesteps=12)
    agent.save(run / "agent.zip")
    agent.save_replay_buffer(run / "replay_buffer.npz")
    root = tmp_path / "shipped"
    rows = [{"label": "tiny", "reward": -500.0, "mean_final_score": -0.1,
             "drop_free_fraction": 0.0, "rotation_progress": 0.1}]  # fmt: skip
    pre.register("tiny-big", run, "PTL-Baoding-Big-v0", {"command": "test", "minutes": 0.1,
                 "steps": 12, "seed": 0}, rows, directory=root)  # fmt: skip
    monkeypatch.setattr(pre, "PRETRAINED_DIR", root)
    return root, agent


def test_a_registered_agent_loads_by_name_and_plans(registry):
    root, agent = registry
    loaded = pre.load_pretrained("tiny-big", env=gym.make("PTL-Baoding-Big-v0"))
    obs = loaded.env.reset()
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0],
                               agent.predict(obs, deterministic=True)[0], atol=1e-6)  # fmt: skip
    listing = pre.describe()
    assert "## tiny-big (PTL-Baoding-Big-v0)" in listing and "drop-free 0.00" in listing
    entry = json.loads((root / "registry.json").read_text())[0]
    assert set(entry["sha256"]) == {"agent", "buffer"}


def test_transfer_by_name_takes_the_shipped_buffer(registry):
    target = PTLAgent.transfer("tiny-big", "PTL-Baoding-Small-v0", {"method": "ptl"}, seed=0)
    assert target.transfer_config["selected_source_trajectories"] >= 1
    assert target.replay_buffer.trajectory_summaries()["origin"][0] == "source"


def test_a_changed_or_missing_file_is_refused_with_a_clear_message(registry):
    root, _ = registry
    buffer = root / "tiny-big" / "replay_buffer.npz"
    data = bytearray(buffer.read_bytes())
    data[-1] ^= 0xFF
    buffer.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="buffer file .* has changed"):
        PTLAgent.transfer("tiny-big", "PTL-Baoding-Small-v0", {"method": "ptl"})
    (root / "tiny-big" / "agent.zip").unlink()
    with pytest.raises(FileNotFoundError, match="agent file .* is missing"):
        pre.load_pretrained("tiny-big")
    with pytest.raises(KeyError, match="no pretrained agent 'nope'; registered: tiny-big"):
        pre.pretrained_files("nope")


def test_the_cli_lists_and_transfers_by_name(registry, tmp_path, capsys):
    from ptl_agents.cli import main

    assert main(["pretrained"]) == 0
    assert "tiny-big" in capsys.readouterr().out
    out = tmp_path / "t"
    argv = ["transfer", "tiny-big", "PTL-Baoding-Small-v0", "--preset", "tiny", "--set",
            "eval_episodes=1", "--set", "model.net_arch=[8]", "--output", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert (out / "agent.zip").exists()


def test_register_records_the_settings_and_an_own_action_noise_by_its_description(tmp_path):
    from stable_baselines3.common.noise import NormalActionNoise

    run = tmp_path / "run"
    noise = NormalActionNoise(np.zeros(24), np.linspace(0.1, 0.3, 24))  # not a std's noise
    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, action_noise=noise, **TINY)
    agent.learn(total_timesteps=12)
    agent.save(run / "agent.zip")
    agent.save_replay_buffer(run / "replay_buffer.npz")
    pre.register("noisy", run, "PTL-Baoding-Big-v0", {"command": "test"}, [],
                 directory=tmp_path / "shipped")  # fmt: skip
    recorded = pre.read_registry(tmp_path / "shipped")["noisy"].hyperparameters
    assert recorded["action_noise"].startswith("NormalActionNoise(")
    assert recorded["collection"]["action_noise"] is None
    assert AgentSettings.from_dict({k: v for k, v in recorded.items() if k != "action_noise"}) == (
        agent.settings()
    )  # fmt: skip
    # a std is a setting like any other
    plain = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0,
                     **with_settings(TINY, collection={"action_noise": 0.2}))  # fmt: skip
    plain.learn(total_timesteps=12)
    plain.save(run / "agent.zip")
    pre.register("std", run, "PTL-Baoding-Big-v0", {"command": "test"}, [],
                 directory=tmp_path / "shipped")  # fmt: skip
    recorded = pre.read_registry(tmp_path / "shipped")["std"].hyperparameters
    assert recorded["collection"]["action_noise"] == 0.2 and "action_noise" not in recorded


def test_register_can_keep_only_the_latest_trajectories(tmp_path):
    run = tmp_path / "run"
    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, **TINY).learn(total_timesteps=30)
    agent.save(run / "agent.zip")
    agent.save_replay_buffer(run / "replay_buffer.npz")
    summaries = agent.replay_buffer.trajectory_summaries()
    lengths = summaries["length"][summaries["complete"]]  # an unfinished one is never kept
    assert len(lengths) >= 2
    shipped_dir = tmp_path / "shipped"
    entry = pre.register("small", run, "PTL-Baoding-Big-v0", {"command": "test"}, [],
                         directory=shipped_dir, max_buffer_steps=int(lengths[-1]))  # fmt: skip
    kept = entry.training["buffer"]
    assert kept["trajectories"] == 1 and kept["steps"] == int(lengths[-1])
    assert kept["of_steps"] == int(summaries["length"].sum())
    assert kept["of_trajectories"] == len(summaries["length"])
    files = pre.pretrained_files("small", tmp_path / "shipped")
    shipped = pre.read_registry(tmp_path / "shipped")["small"]
    assert shipped.training["buffer"] == kept
    with np.load(files["buffer"]) as data:
        assert data["array/observations"].dtype == np.float16
    # a buffer assembled from several runs says so: the caller's account of its origin
    origin = {"of_steps": 1000, "of_trajectories": 40, "kept": "each run's latest"}
    joined = pre.register("joined", run, "PTL-Baoding-Big-v0",
                          {"command": "test", "buffer": origin}, [],
                          directory=shipped_dir)  # fmt: skip
    assert joined.training["buffer"] == {**joined.training["buffer"], **origin}
    assert joined.training["buffer"]["steps"] == int(summaries["length"].sum())  # still counted


def _optimizer_state(agent_zip):
    import io
    import zipfile

    with zipfile.ZipFile(agent_zip) as archive:
        optimizer = torch.load(io.BytesIO(archive.read("policy.optimizer.pth")),
                               weights_only=True)  # fmt: skip
        return optimizer, archive.read("policy.pth")


def test_register_ships_the_agent_without_its_optimizer_moments_and_it_plans_the_same(tmp_path):
    run = tmp_path / "run"
    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, **TINY).learn(total_timesteps=12)
    agent.save(run / "agent.zip")
    agent.save_replay_buffer(run / "replay_buffer.npz")
    trained, weights = _optimizer_state(run / "agent.zip")
    assert len(trained["state"]) > 0  # Adam's moments, which a trained agent has
    entry = pre.register("lean", run, "PTL-Baoding-Big-v0", {"command": "test"}, [],
                         directory=tmp_path / "shipped")  # fmt: skip
    assert entry.training["optimizer"] == "not shipped"
    shipped_zip = pre.pretrained_files("lean", tmp_path / "shipped")["agent"]
    shipped, shipped_weights = _optimizer_state(shipped_zip)
    assert shipped["state"] == {} and shipped["param_groups"] == trained["param_groups"]
    assert shipped_weights == weights
    assert shipped_zip.stat().st_size < (run / "agent.zip").stat().st_size
    observation, _ = gym.make("PTL-Baoding-Big-v0").reset(seed=3)
    actions = []
    for path in (run / "agent.zip", shipped_zip):
        loaded = PTLAgent.load(path, device="cpu")
        loaded.set_random_seed(5)
        actions.append(loaded.predict(observation, deterministic=True)[0])
    np.testing.assert_array_equal(actions[0], actions[1])
    kept = pre.register("full", run, "PTL-Baoding-Big-v0", {"command": "test"}, [],
                        directory=tmp_path / "shipped", keep_optimizer=True)  # fmt: skip
    assert kept.training["optimizer"] == "kept"
    full_zip = pre.pretrained_files("full", tmp_path / "shipped")["agent"]
    assert full_zip.read_bytes() == (run / "agent.zip").read_bytes()


def test_the_demo_transfers_from_the_shipped_agent_whatever_the_presets_network(
    registry, tmp_path, monkeypatch, capsys
):
    from ptl_agents import cli, tables
    from ptl_agents import config as cfg
    from ptl_agents.cli import demo

    monkeypatch.setattr(demo, "DEMO_SOURCE", "tiny-big")
    monkeypatch.setattr(demo, "DEMO_TARGET", "tiny-big")  # a shipped agent to show as well
    # PTL is built on the shipped source's first run, as the tables are
    monkeypatch.setitem(tables.SHIPPED_SOURCE_MEMBERS, "tiny-big", (1,))
    # the preset's network is [16, 16]; the shipped source's [8], which the transfer takes
    assert cli.demo_source(cfg.resolve("tiny")) == ("tiny-big", "")
    out = tmp_path / "demo"
    assert cli.main(["demo", "--preset", "tiny", "--eval-episodes", "1", "--output",
                     str(out)]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "[1/5] the shipped source agent 'tiny-big'" in printed
    assert not (out / "source").exists()
    table = (out / "results.md").read_text()
    assert "source: the shipped agent 'tiny-big' (PTL on its first run's members 1;" in table
    for row in ("| ptl ", "| scratch ", "| source zero-shot ", "| shipped tiny-big "):
        assert row in table
    # the video is of the shipped transferred agent, not of the live run's few iterations
    assert "[5/5] rendering the transferred agent (tiny-big)" in printed
    (video,) = out.glob("*.mp4")
    assert video.name.startswith("tiny-big")
    ptl = PTLAgent.load(out / "ptl" / "agent.zip", device="cpu")
    scratch = PTLAgent.load(out / "scratch" / "agent.zip", device="cpu")
    assert ptl.policy.dynamics.net_arch == [8] and scratch.policy.dynamics.net_arch == [16, 16]
    source = pre.load_pretrained("tiny-big").policy.dynamics
    assert ptl.policy.dynamics.ensemble_size == 1 < source.ensemble_size
    assert torch.equal(ptl.policy.dynamics.source.layers[0].weight, source.layers[0].weight[1:2])
    monkeypatch.setattr(demo, "DEMO_SOURCE", "not-shipped")
    assert cli.demo_source(cfg.resolve("tiny")) == (None, "no shipped 'not-shipped' agent")


def _plans_with_its_model(agent: PTLAgent, obs: np.ndarray) -> np.ndarray:
    """The deterministic action is the first step of the plan MPPI settled on, and its
    model (with the evaluation scoring) rates that plan above holding still and above
    each of 20 random sequences."""
    action, plan = agent.predict(obs, deterministic=True)
    np.testing.assert_array_equal(action, plan[0, 0])
    policy = agent.policy
    generator = torch.Generator().manual_seed(0)
    random = torch.rand(1, 20, *plan.shape[1:], generator=generator) * 2 - 1
    candidates = torch.cat([torch.as_tensor(plan)[:, None], torch.zeros_like(random[:, :1]),
                            random], dim=1)  # fmt: skip
    obs_t = torch.as_tensor(obs, dtype=torch.float32)[None]
    returns = policy.predicted_returns(obs_t, candidates, **policy.evaluation_scoring())[0]
    assert returns[0] > returns[1:].max(), returns
    return action


def test_the_shipped_baoding_agent_loads_plans_and_is_hash_checked(tmp_path):
    import shutil

    assert "baoding-big" in pre.read_registry()  # shipped with the package
    env = gym.make("PTL-Baoding-Big-v0")
    agent = pre.load_pretrained("baoding-big", env=env)
    assert agent.model_settings.net_arch == (250, 250)
    obs, _ = env.reset(seed=0)
    action = _plans_with_its_model(agent, obs)
    assert action.shape == env.action_space.shape and np.isfinite(action).all()
    # a copy with one byte changed in its buffer is refused, naming the file
    copy = tmp_path / "copy"
    shutil.copytree(pre.PRETRAINED_DIR, copy)
    buffer = copy / "baoding-big" / "replay_buffer.npz"
    data = bytearray(buffer.read_bytes())
    data[len(data) // 2] ^= 0x01
    buffer.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"baoding-big'.* buffer file .* has changed"):
        pre.pretrained_files("baoding-big", copy)
    assert set(pre.pretrained_files("baoding-big")) == {"agent", "buffer"}  # the original


def test_a_changed_byte_in_the_shipped_agent_is_refused(tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(pre.PRETRAINED_DIR, copy)
    agent = copy / "baoding-big" / "agent.zip"
    data = bytearray(agent.read_bytes())
    data[len(data) // 3] ^= 0x01
    agent.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"baoding-big'.* agent file .* has changed"):
        pre.pretrained_files("baoding-big", copy)


def test_the_shipped_source_is_the_pooled_agent_and_transfers_with_its_data():
    entry = pre.read_registry()["baoding-big"]
    assert entry.hyperparameters["ensemble_size"] == 6  # two runs' three members each (flat)
    assert pre.pretrained_agent_kwargs("baoding-big")["model"]["ensemble_size"] == 6
    env = gym.make("PTL-Baoding-Small-v0")
    target = PTLAgent.transfer("baoding-big", env, {"method": "ptl"}, seed=0,
                               planner={"n_samples": 8}, evaluation_planner={"n_samples": 8},
                               collection={"n_random_rollouts": 1, "random_rollout_length": 5,
                                           "rollouts_per_iteration": 1},
                               fitting={"n_epochs": 1, "n_initial_epochs": 1,
                                        "max_gradient_steps": 2})  # fmt: skip
    # every setting not given is the shipped agent's
    shipped = pre.load_pretrained("baoding-big").settings()
    assert target.model_settings == shipped.model
    evaluation = shipped.evaluation_planner.changes_from(shipped.planner)
    del evaluation["n_samples"]  # 8 in both modes now
    assert target.evaluation_planner.changes_from(target.planner_settings) == evaluation
    assert target.policy.dynamics.source.ensemble_size == target.policy.dynamics.ensemble_size
    selected = target.transfer_config["selected_source_trajectories"]
    assert selected == round(0.1 * entry.training["buffer"]["trajectories"])
    target.learn(total_timesteps=10)
    # its frozen source column is the shipped model, all 6 members, after training too
    source = pre.load_pretrained("baoding-big").policy.dynamics
    obs, _ = env.reset(seed=0)
    obs_t = torch.as_tensor(obs, dtype=torch.float32)[None]
    actions = torch.rand(1, 24) * 2 - 1
    torch.testing.assert_close(target.policy.dynamics.source(obs_t, actions),
                               source(obs_t, actions))  # fmt: skip
    action, _ = target.predict(obs, deterministic=True)
    assert action.shape == env.action_space.shape and np.isfinite(action).all()


def test_the_shipped_transferred_agent_loads_as_a_progressive_model_and_plans():
    entry = pre.read_registry()["baoding-small"]
    assert entry.env_id == "PTL-Baoding-Small-v0"
    env = gym.make(entry.env_id)
    agent = pre.load_pretrained("baoding-small", env=env)
    dynamics = agent.policy.dynamics
    # two PTL runs pooled: 6 target members, each beside its own source column, and both
    # runs came from one 3-member source, so the source columns are it twice
    assert dynamics.source.ensemble_size == dynamics.ensemble_size == 6
    for layer in dynamics.source.layers:
        torch.testing.assert_close(layer.weight[:3], layer.weight[3:], rtol=0, atol=0)
    assert not torch.equal(dynamics.layers[0].weight[:3], dynamics.layers[0].weight[3:])
    assert not any(p.requires_grad for p in dynamics.source.parameters())  # frozen column
    obs, _ = env.reset(seed=0)
    action = _plans_with_its_model(agent, obs)
    assert action.shape == env.action_space.shape and np.isfinite(action).all()


def test_the_shipped_cube_agent_loads_and_plans_with_the_cubes_narrow_noise():
    entry = pre.read_registry()["cube-big"]
    assert entry.env_id == "PTL-Cube-Big-v0"
    env = gym.make("PTL-Cube-Big-v0")
    agent = pre.load_pretrained("cube-big", env=env)
    assert agent.model_settings.ensemble_size == 6  # two runs pooled
    assert agent.evaluation_planner.kwargs["sigma"] == 0.15
    assert agent.evaluation_planner.target_lead is None
    obs, _ = env.reset(seed=0)
    action, plan = agent.predict(obs, deterministic=True)
    np.testing.assert_array_equal(action, plan[0, 0])
    # its model rates the first plan (no warm start yet) above holding still
    candidates = torch.stack([torch.as_tensor(plan), torch.zeros(plan.shape)], dim=1)
    obs_t = torch.as_tensor(obs, dtype=torch.float32)[None]
    scoring = agent.policy.evaluation_scoring()
    planned, held = agent.policy.predicted_returns(obs_t, candidates, **scoring)[0]
    assert planned > held
    kept = entry.training["buffer"]
    assert 0 < kept["steps"] <= kept["of_steps"] and set(pre.pretrained_files("cube-big")) == {
        "agent",
        "buffer",
    }


def test_the_shipped_agents_fit_the_package_data_budget():
    """Every shipped file together stays under 40 MB (10**6 bytes each)."""
    total = sum(p.stat().st_size for p in pre.PRETRAINED_DIR.rglob("*") if p.is_file())
    assert total < 40 * 10**6, f"{total:,} bytes"


def test_the_shipped_cube_transfer_loads_as_a_progressive_model_and_plans():
    entry = pre.read_registry()["cube-small"]
    assert entry.env_id == "PTL-Cube-Small-v0"
    assert entry.training["optimizer"] == "not shipped"
    env = gym.make(entry.env_id)
    agent = pre.load_pretrained("cube-small", env=env)
    dynamics = agent.policy.dynamics
    assert dynamics.method == "ptl"
    assert dynamics.source.ensemble_size == dynamics.ensemble_size == 3
    assert not any(p.requires_grad for p in dynamics.source.parameters())  # frozen column
    assert agent.evaluation_planner.kwargs["sigma"] == 0.15  # the cube's noise
    obs, _ = env.reset(seed=0)
    action, plan = agent.predict(obs, deterministic=True)
    np.testing.assert_array_equal(action, plan[0, 0])
    # its model rates the first plan (no warm start yet) above holding still
    candidates = torch.stack([torch.as_tensor(plan), torch.zeros(plan.shape)], dim=1)
    obs_t = torch.as_tensor(obs, dtype=torch.float32)[None]
    planned, held = agent.policy.predicted_returns(
        obs_t, candidates, **agent.policy.evaluation_scoring()
    )[0]
    assert planned > held, (planned, held)


@pytest.mark.parametrize(("small", "big"), [("baoding-small", "baoding-big"),
                                            ("cube-small", "cube-big")])  # fmt: skip
def test_each_shipped_target_was_transferred_from_its_shipped_sources_first_run(small, big):
    from ptl_agents.models import ensemble_members
    from ptl_agents.tables import SHIPPED_SOURCE_MEMBERS

    # so that `ptl transfer BIG ... --source-members 0,1,2` reproduces its source column
    first_run = ensemble_members(pre.load_pretrained(big).policy.dynamics,
                                 SHIPPED_SOURCE_MEMBERS[big])  # fmt: skip
    source = pre.load_pretrained(small).policy.dynamics.source
    for name, value in first_run.state_dict().items():
        theirs = source.state_dict()[name]
        size = first_run.ensemble_size
        if theirs.ndim and theirs.shape[0] == 2 * size:  # a pooled target: both halves
            assert torch.equal(theirs[size:], value), name
            theirs = theirs[:size]
        assert torch.equal(theirs, value), name
