"""benchmarks/refit_probe.py in seconds: fresh fits of a tiny run's buffer beside its model."""

from __future__ import annotations

import csv
import pathlib
import types

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import load_benchmark

from ptl_agents import PTLAgent
from ptl_agents.evaluation import EVAL_RESET_NOISE, EVAL_SEED, evaluate_policy_row
from ptl_agents.ground_truth import rank_correlation, top_overlap

ENV_ID = "PTL-Baoding-Big-v0"


@pytest.fixture(scope="module")
def probe() -> types.ModuleType:
    return load_benchmark("refit_probe")


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """A finished tiny learning_speed run: agent.zip, replay_buffer.npz, config.yaml; its 12
    random rollouts give the buffer held-out trajectories (every tenth)."""
    output = tmp_path_factory.mktemp("speed")
    bench = load_benchmark("learning_speed")
    bench.main(["--preset", "tiny", "--episodes", "1", "--seeds", "1", "--workers", "1",
                "--steps", "120", "--eval-every-steps", "120",
                "--set", "collection.n_random_rollouts=12", "--output", str(output)])  # fmt: skip
    folder = output / "preset" / "seed0"
    assert (folder / "agent.zip").exists() and (folder / "replay_buffer.npz").exists()
    return folder


def weights(agent: PTLAgent) -> list[torch.Tensor]:
    return [p.detach().clone() for p in agent.policy.dynamics.parameters()]


def test_rows_members_and_files(
    probe: types.ModuleType, run_folder: pathlib.Path, tmp_path: pathlib.Path
) -> None:
    rows = probe.main([str(run_folder), "--steps", "30", "--members", "2,3", "--episodes", "2",
                       "--ranking-states", "3", "--ranking-candidates", "20",
                       "--output", str(tmp_path)])  # fmt: skip
    labels = [r["label"] for r in rows]
    assert labels == ["the run's model", "fresh fit, 2 members", "fresh fit, 3 members",
                      "hold pose (zero action)"]  # fmt: skip
    run_agent = PTLAgent.load(run_folder / "agent.zip", env=gym.make(ENV_ID))
    assert rows[0]["members"] == run_agent.policy.dynamics.ensemble_size
    models = [run_agent]
    for row, members in zip(rows[1:3], (2, 3), strict=True):
        saved = PTLAgent.load(tmp_path / f"members{members}" / "agent.zip", env=gym.make(ENV_ID))
        assert saved.policy.dynamics.ensemble_size == members == row["members"]
        assert saved.num_timesteps == run_agent.num_timesteps  # the same data, not more
        assert row["fit_seconds"] > 0
        # the row's evaluation is the saved fit's: its 2 deterministic episodes again
        again = evaluate_policy_row(saved, ENV_ID, 2, EVAL_SEED, "", EVAL_RESET_NOISE)
        for metric in ("reward", "drop_free_fraction", "rotation_progress"):
            assert row[metric] == pytest.approx(again[metric], rel=1e-9), metric
        models.append(saved)
    # each model's eq. 7 on the run buffer's held-out trajectories (every tenth), here
    # from its predicted next states: the gap to the true ones in units of the state
    # changes' std, averaged over members, rows and coordinates
    run_agent.load_replay_buffer(run_folder / "replay_buffer.npz")
    data = run_agent.replay_buffer.transitions()
    held_out = data["trajectory"] % 10 == 9
    assert held_out.any() and not held_out.all()
    obs, action, next_obs = (torch.as_tensor(data[k][held_out], dtype=torch.float32)
                             for k in ("obs", "action", "next_obs"))  # fmt: skip
    for row, model in zip(rows[:3], models, strict=True):
        dynamics = model.policy.dynamics
        with torch.no_grad():
            gap = (dynamics(obs, action) - next_obs) / dynamics.normalizer.delta_std
        assert row["validation_loss"] == pytest.approx(float((gap**2).mean()), rel=1e-4)
    # a fresh fit is another model of the same data, so its held-out loss differs
    losses = [r["validation_loss"] for r in rows[:3]]
    assert losses[1] != losses[0]
    # each row ranks with its own model, whatever is ranked beside it: the models ranked
    # in the other order give each the same measures; a top tenth of 20 candidates is 2,
    # so its overlap over 3 states is a whole number of sixths
    env = gym.make(ENV_ID, reset_noise_scale=EVAL_RESET_NOISE)
    reordered = probe.ranking_scores(run_agent, models[::-1], env, 3, 20, EVAL_SEED, 1, 5)
    for row, score in zip(rows[:3], reordered[::-1], strict=True):
        assert score and all(row[key] == pytest.approx(v, rel=1e-9) for key, v in score.items())
        sixths = 6 * row["top_tenth_overlap"]
        assert sixths == pytest.approx(round(sixths)) and 0 <= round(sixths) <= 6, row
        assert -1.0 <= row["rank_correlation"] <= 1.0  # a guard: a correlation
    assert "rank_correlation" not in rows[3]  # the hold pose ranks nothing
    with open(tmp_path / "results.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [r["row"] for r in table] == labels
    markdown = (tmp_path / "results.md").read_text()
    assert "| fresh fit, 3 members | 3 | 30 |" in markdown
    assert f"{run_agent.num_timesteps:,} env steps" in markdown
    # --reuse-fits loads the saved fits: the same models, the fit columns from fit.json
    again = probe.main([str(run_folder), "--steps", "30", "--members", "3", "--episodes", "0",
                        "--reuse-fits", str(tmp_path),
                        "--output", str(tmp_path / "again")])  # fmt: skip
    assert [r["label"] for r in again] == ["the run's model", "fresh fit, 3 members"]
    assert "reward" not in again[1]  # --episodes 0: no evaluation
    assert again[1]["validation_loss"] == rows[2]["validation_loss"]
    assert again[1]["fit_seconds"] == rows[2]["fit_seconds"]
    assert again[1]["gradient_steps"] == 30
    assert (tmp_path / "results.md").read_text() == markdown  # the first probe's table stays
    assert not (tmp_path / "again" / "members3").exists()  # nothing fitted again
    assert f"fits loaded from `{tmp_path}`" in (tmp_path / "again" / "results.md").read_text()


def test_fit_overrides(
    probe: types.ModuleType, run_folder: pathlib.Path, tmp_path: pathlib.Path,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    """--fit changes the fresh fits' config; the folder, label and fit.json say how."""
    rows = probe.main([str(run_folder), "--steps", "10", "--members", "2", "--episodes", "0",
                       "--fit", "model.net_arch=[7,5]", "--output", str(tmp_path)])  # fmt: skip
    assert rows[1]["label"] == "fresh fit, 2 members, model.net_arch=[7,5]"
    folder = tmp_path / "members2_model.net_arch-7-5"
    saved = PTLAgent.load(folder / "agent.zip", env=gym.make(ENV_ID))
    assert saved.policy.dynamics.net_arch == [7, 5]
    run_agent = PTLAgent.load(run_folder / "agent.zip", env=gym.make(ENV_ID))
    assert run_agent.policy.dynamics.net_arch != [7, 5]  # the override, not the run's value
    assert "model.net_arch=[7,5]" in (tmp_path / "results.md").read_text()
    # a saved fit is reused only with the overrides it was fitted with
    fit_file = folder / "fit.json"
    fit_file.write_text(fit_file.read_text().replace("[7,5]", "[9,9]"))
    with pytest.raises(ValueError, match="fitted with --fit"):
        probe.main([str(run_folder), "--members", "2", "--episodes", "0",
                    "--reuse-fits", str(tmp_path), "--fit", "model.net_arch=[7,5]",
                    "--output", str(tmp_path / "again")])  # fmt: skip
    for bad, message in (("model.net_arch=[0]", "model.net_arch must be a whole number >= 1"),
                         ("no_such_key=1", "unknown key 'no_such_key'"),
                         ("net_arch=[8]", "net_arch is now model.net_arch")):  # fmt: skip
        with pytest.raises(SystemExit):
            probe.main([str(run_folder), "--fit", bad])
        assert message in capsys.readouterr().err


def test_fresh_fit_is_reproducible(probe: types.ModuleType, run_folder: pathlib.Path) -> None:
    first, _ = probe.fresh_fit(run_folder, ENV_ID, 2, 20, seed=5)
    again, _ = probe.fresh_fit(run_folder, ENV_ID, 2, 20, seed=5)
    other, _ = probe.fresh_fit(run_folder, ENV_ID, 2, 20, seed=6)
    for a, b in zip(weights(first), weights(again), strict=True):
        assert torch.equal(a, b)
    assert any(not torch.equal(a, b) for a, b in zip(weights(first), weights(other), strict=True))


def test_bad_input(
    probe: types.ModuleType, run_folder: pathlib.Path, tmp_path: pathlib.Path,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    with pytest.raises(SystemExit):
        probe.main([str(run_folder), "--members", "0,3"])
    assert "--members takes whole numbers >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        probe.main([str(run_folder), "--ranking-states", "5", "--ranking-every", "0"])
    assert "--ranking-every >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        probe.main([str(run_folder), "--members", "0,3"])
    assert "--members takes whole numbers >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        probe.main([str(tmp_path)])  # an empty folder: no run
    assert "has no agent.zip: not a finished run folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        probe.main([str(run_folder), "--steps", "0"])
    assert "--steps must be >= 1 and --episodes >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        probe.main([str(run_folder), "--ranking-plan", "sigma"])
    assert "--ranking-plan takes NAME=VALUE" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="no config.yaml"):
        probe.run_config(tmp_path)


def test_rank_measures() -> None:
    x = torch.tensor([0.3, -1.0, 2.0, 0.1, 5.0, -0.2, 0.0, 1.5, -3.0, 0.7])
    assert rank_correlation(x, x) == pytest.approx(1.0)
    assert rank_correlation(x, -x) == pytest.approx(-1.0)
    assert rank_correlation(x, 2 * x + 1) == pytest.approx(1.0)  # ranks, not values
    assert top_overlap(x, x) == 1.0
    assert top_overlap(x, -x) == 0.0  # the best by one is the worst by the other
    assert top_overlap(x, x, share=0.3) == 1.0


class ExactScorer:
    """An 'agent' whose returns are the simulator's: it must rank exactly as the truth."""

    def __init__(self, env: gym.Env, horizon: int) -> None:
        from ptl_agents import GroundTruthPolicy

        self.policy = self
        self._oracle = GroundTruthPolicy(env, horizon=horizon, n_threads=1)

    def predicted_returns(self, obs: torch.Tensor, actions: torch.Tensor, **_: object):
        return self._oracle.predicted_returns(obs, actions)


class NegatedScorer(ExactScorer):
    """An 'agent' that ranks the simulator's returns the other way round."""

    def predicted_returns(self, obs: torch.Tensor, actions: torch.Tensor, **_: object):
        return -super().predicted_returns(obs, actions)


def test_ranking_scores(probe: types.ModuleType, run_folder: pathlib.Path) -> None:
    driver = PTLAgent.load(run_folder / "agent.zip", env=gym.make(ENV_ID))
    env = gym.make(ENV_ID, reset_noise_scale=0.02)
    exact = ExactScorer(env, driver.policy.horizon)
    negated = NegatedScorer(env, driver.policy.horizon)
    scores = probe.ranking_scores(driver, [exact, driver, negated], env, 4, 20, seed=3,
                                  threads=1, every=2)  # fmt: skip
    assert scores[0]["rank_correlation"] == pytest.approx(1.0)
    assert scores[0]["top_tenth_overlap"] == 1.0
    assert scores[0]["step_error"] == pytest.approx(0.0, abs=1e-9)  # MPPI acts as on the truth
    assert scores[1]["step_error"] > 0.0  # the model's scores move the plan elsewhere
    assert "step_error_persistence" not in scores[0]  # no error, nothing to persist
    # the truth the other way round: the opposite order, its best tenth the truth's worst
    assert scores[2]["rank_correlation"] == pytest.approx(-1.0)
    assert scores[2]["top_tenth_overlap"] == 0.0 and scores[2]["step_error"] > 0.0
    # a drop costs more than any step's reward, so the truth's best tenth (2 of 20)
    # drops only where its worst does; each is a whole number of eighths over 4 states
    eighths = [8 * score["top_tenth_drops"] for score in scores]
    assert all(n == pytest.approx(round(n)) and 0 <= round(n) <= 8 for n in eighths), eighths
    assert scores[0]["top_tenth_drops"] <= scores[2]["top_tenth_drops"]
    # the model's measures are its own, whatever is ranked beside it
    alone = probe.ranking_scores(driver, [driver], env, 4, 20, seed=3, threads=1, every=2)[0]
    assert alone and all(scores[1][key] == pytest.approx(v, rel=1e-9) for key, v in alone.items())
    assert -1.0 <= scores[1]["step_error_persistence"] <= 1.0  # a guard: a mean cosine
    # the tiny model knows little: it ranks worse than the truth, better than its opposite
    assert scores[2]["rank_correlation"] < scores[1]["rank_correlation"] < 1.0
    assert (8 * scores[1]["top_tenth_overlap"]) == pytest.approx(
        round(8 * scores[1]["top_tenth_overlap"])
    )  # fmt: skip
    # other candidates (narrower than the tiny preset's sigma 0.9) at the same states:
    # the truth still ranks exactly, the model's measures change
    narrow = probe.ranking_scores(driver, [exact, driver], env, 4, 20, seed=3, threads=1,
                                every=2, candidate_kwargs={"sigma": 0.2})  # fmt: skip
    assert narrow[0]["rank_correlation"] == pytest.approx(1.0)
    assert narrow[1]["rank_correlation"] != scores[1]["rank_correlation"]


def test_true_returns_and_drops_match_env_steps() -> None:
    """The simulator's returns are GroundTruthPolicy's; a drop is a terminated env.step."""
    from ptl_agents import GroundTruthPolicy

    env = gym.make(ENV_ID, reset_noise_scale=0.02)
    obs, _ = env.reset(seed=11)
    horizon, n = 7, 8
    generator = torch.Generator().manual_seed(0)
    candidates = (torch.rand(1, n, horizon, env.action_space.shape[0], generator=generator)
                  * 2 - 1)  # fmt: skip
    candidates[0, ::2] *= 0.05  # near the hold pose, which never drops; wide ones do
    oracle = GroundTruthPolicy(env, horizon=horizon, n_threads=1)
    obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32)[None])
    returns, drops = (x[0] for x in oracle.returns_and_drops(obs_t, candidates))
    assert torch.allclose(returns, oracle.predicted_returns(obs_t, candidates)[0])
    stepped = []
    for i in range(n):
        replay = gym.make(ENV_ID, reset_noise_scale=0.02)
        replay.reset(seed=11)
        dropped = False
        for t in range(horizon):
            _, _, terminated, _, _ = replay.step(candidates[0, i, t].numpy())
            if terminated:
                dropped = True
                break
        stepped.append(dropped)
    assert drops.tolist() == stepped
    assert any(stepped) and not all(stepped), stepped  # the case tests both outcomes
