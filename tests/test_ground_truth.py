"""The simulator as the planner's model: HandEnv.simulate and GroundTruthPolicy."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from point_mass import PointMassEnv
from stable_baselines3.common.env_util import make_vec_env

from ptl_agents import GroundTruthPolicy, evaluate_episodes


def _advanced_env(env_id, steps=3, seed=0, **env_kwargs):
    env = gym.make(env_id, **env_kwargs)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step(rng.uniform(-0.3, 0.3, 24).astype(np.float32))
    return env, rng


@pytest.mark.parametrize("env_id", ["PTL-Baoding-Big-v0", "PTL-Cube-Big-v0"])
@pytest.mark.parametrize("rate_limit", [0.3, None])
def test_simulate_equals_env_step_and_leaves_the_env_unchanged(env_id, rate_limit):
    env, rng = _advanced_env(env_id, command_rate_limit=rate_limit)
    inner = env.unwrapped
    sequences = rng.uniform(-1.0, 1.0, (4, 5, 24)).astype(np.float32)  # the limit binds
    qpos, qvel, last = inner.data.qpos.copy(), inner.data.qvel.copy(), inner._last_obs.copy()
    predicted = inner.simulate(sequences, n_threads=2)
    assert predicted.shape == (4, 5, env.observation_space.shape[0])
    np.testing.assert_array_equal(inner.data.qpos, qpos)  # nothing of the env moved
    np.testing.assert_array_equal(inner.data.qvel, qvel)
    np.testing.assert_array_equal(inner._last_obs, last)
    for action, expected in zip(sequences[2], predicted[2], strict=True):
        obs, *_ = env.step(action)
        if rate_limit is None:
            np.testing.assert_array_equal(obs, expected)  # bit for bit, targets included
        else:  # one rollout per step: equal to the solver's tolerance
            np.testing.assert_allclose(obs, expected, rtol=0, atol=1e-9)


def test_simulate_rejects_bad_input():
    env = gym.make("PTL-Baoding-Big-v0")
    with pytest.raises(gym.error.ResetNeeded):
        env.unwrapped.simulate(np.zeros((1, 2, 24)))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(N, H, 24\)"):
        env.unwrapped.simulate(np.zeros((2, 24)))
    bad = np.zeros((1, 2, 24))
    bad[0, 1, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        env.unwrapped.simulate(bad)


def test_predicted_returns_are_the_rewards_the_env_pays():
    env, rng = _advanced_env("PTL-Baoding-Big-v0")
    policy = GroundTruthPolicy(env, horizon=4, n_samples=8, n_threads=2)
    obs = torch.as_tensor(env.unwrapped._last_obs, dtype=torch.float32)[None]
    candidates = torch.as_tensor(rng.uniform(-0.2, 0.2, (1, 3, 4, 24)), dtype=torch.float32)
    returns = policy.predicted_returns(obs, candidates)
    total = 0.0
    for action in candidates[0, 1].numpy():
        _, reward, terminated, _, _ = env.step(action)
        total += reward
        assert not terminated
    assert returns.shape == (1, 3)
    assert returns[0, 1].item() == pytest.approx(total, rel=1e-5)  # float32 reward vs float64


def test_a_target_lead_scores_the_simulated_balls_against_the_led_targets():
    # under small random actions the balls fall behind the targets, which go on
    env, rng = _advanced_env("PTL-Baoding-Big-v0", steps=16)
    task = env.unwrapped.task
    obs = torch.as_tensor(env.unwrapped._last_obs, dtype=torch.float64)[None]
    ahead = task.sign * (task.target_phase(obs[0]) - task.ball_pair_phase(obs[0]))
    ahead = torch.remainder(ahead + math.pi, 2 * math.pi) - math.pi
    assert 0.5 < float(ahead) < math.pi / 2  # past the lead, so the lead moves the targets
    candidates = torch.as_tensor(rng.uniform(-0.2, 0.2, (1, 4, 3, 24)), dtype=torch.float64)
    exact = GroundTruthPolicy(env, horizon=3, n_samples=4, n_threads=1)
    led = GroundTruthPolicy(env, horizon=3, n_samples=4, n_threads=1, target_lead=0.5)
    # by hand: the simulator's states along each candidate with their targets put 0.5 rad
    # ahead of where the balls had turned at the start, moving on at the task's pace and
    # placed with each state's wrist; eq. 8 of those states summed, each step after a
    # drop charged the drop penalty instead (one candidate drops a ball)
    states = env.unwrapped.simulate(candidates[0].numpy(), n_threads=1)  # (4, 3, 40)
    phase = float(task.ball_pair_phase(obs[0])) + task.sign * 0.5
    states[..., 36:40] = task.targets_xy(phase + task.phase_step(np.arange(1, 4)),
                                         states[..., 0:2])  # fmt: skip
    rewards, dropped = task.reward_fn(None, None, states)
    after_a_drop = np.cumsum(dropped, axis=-1) - dropped > 0
    assert after_a_drop.any() and not after_a_drop.all()
    per_step = np.where(after_a_drop, -task.drop_penalty, rewards)
    expected = torch.as_tensor(per_step.sum(axis=-1))[None]
    torch.testing.assert_close(led.predicted_returns(obs, candidates), expected)
    led_returns, _ = led.returns_and_drops(obs, candidates)  # the noisy oracle's path too
    torch.testing.assert_close(led_returns, expected)
    # targets nearer the balls score higher than the task's, which are further away
    assert bool((expected > exact.predicted_returns(obs, candidates)).all())
    for bad in (-0.1, math.nan, True):
        with pytest.raises(ValueError, match="target_lead must be a finite number >= 0 or None"):
            GroundTruthPolicy(env, target_lead=bad)
    cube, _ = _advanced_env("PTL-Cube-Big-v0", steps=1)  # no known targets: no effect
    assert GroundTruthPolicy(cube, target_lead=0.5).state_correction is None


def test_return_noise_degrades_the_ranking_reproducibly():
    env, rng = _advanced_env("PTL-Baoding-Big-v0")
    obs = torch.as_tensor(env.unwrapped._last_obs, dtype=torch.float32)[None]
    candidates = torch.as_tensor(rng.uniform(-0.3, 0.3, (1, 40, 3, 24)), dtype=torch.float32)
    candidates[0, :8] = torch.as_tensor(rng.choice([-1.0, 1.0], (8, 3, 24)))  # these drop
    exact = GroundTruthPolicy(env, horizon=3, n_threads=1).predicted_returns(obs, candidates)

    def noisy(noise, seed=0, calls=1):
        policy = GroundTruthPolicy(env, horizon=3, n_threads=1, seed=seed, return_noise=noise)
        for _ in range(calls):
            returns = policy.predicted_returns(obs, candidates)
        return returns, policy.ranking

    same, ranks = noisy(0.0)
    assert torch.equal(same, exact) and ranks == []  # 0: the exact oracle
    small, small_ranks = noisy(0.3)
    again, _ = noisy(0.3)
    assert torch.equal(small, again)  # seeded
    assert not torch.equal(noisy(0.3, seed=1)[0], small)  # another seed, other noise
    largest, _ = noisy(0.3, seed=2**32 - 1)  # any seed SB3 may pass: its own noise, repeatable
    assert torch.equal(largest, noisy(0.3, seed=2**32 - 1)[0]) and not torch.equal(largest, small)
    second_call, ranks = noisy(0.3, calls=2)
    assert not torch.equal(second_call, small) and len(ranks) == 2  # fresh noise each call
    large, large_ranks = noisy(3.0)
    assert not torch.equal(small, exact)
    for key in ("rank_correlation", "kept_rank_correlation"):  # more noise ranks worse
        assert 0.0 < large_ranks[0][key] < small_ranks[0][key] < 1.0
    # the noise scales with the spread of the candidates that keep the balls
    returns, drops = GroundTruthPolicy(env, horizon=3, n_threads=1).returns_and_drops(
        obs, candidates
    )
    assert torch.allclose(returns, exact)
    assert bool(drops.any()) and not bool(drops.all())  # the case has both kinds
    spread = float(exact[0][~drops[0]].std())
    assert float((small - exact).std()) == pytest.approx(0.3 * spread, rel=0.3)
    assert small_ranks[0]["top_tenth_drops"] == 0.0  # small noise: no drop looks best
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="return_noise must be a finite number >= 0"):
            GroundTruthPolicy(env, return_noise=bad)


def test_biased_return_noise_is_linear_in_the_actions_and_walks_by_its_memory():
    env, rng = _advanced_env("PTL-Baoding-Big-v0")
    obs = torch.as_tensor(env.unwrapped._last_obs, dtype=torch.float32)[None]
    candidates = torch.as_tensor(rng.uniform(-0.3, 0.3, (1, 40, 3, 24)), dtype=torch.float32)
    exact = GroundTruthPolicy(env, horizon=3, n_threads=1).predicted_returns(obs, candidates)

    def policy(share, seed=0, memory=1.0):
        return GroundTruthPolicy(env, horizon=3, n_threads=1, seed=seed, return_noise=1.0,
                                 return_noise_bias=share, return_noise_memory=memory)  # fmt: skip

    biased = policy(1.0)
    first = biased.predicted_returns(obs, candidates) - exact
    second = biased.predicted_returns(obs, candidates) - exact
    # all of it a bias with full memory: the same error for the same candidates at every call
    assert torch.allclose(first, second, atol=1e-3 * float(first.std()))
    # and linear in the action sequences: a candidate halfway between two others
    # gets the mean of their errors (the standardization is shared by the call)
    middle = candidates.clone()
    middle[0, 0] = 0.5 * (candidates[0, 1] + candidates[0, 2])
    shifted = (
        biased.predicted_returns(obs, middle)[0]
        - GroundTruthPolicy(env, horizon=3, n_threads=1).predicted_returns(obs, middle)[0]
    )
    slope_check = shifted[0] - 0.5 * (shifted[1] + shifted[2])
    assert abs(float(slope_check)) < 1e-3 * float(shifted.std())
    assert not torch.allclose(
        policy(1.0, seed=1).predicted_returns(obs, candidates) - exact, first
    )  # fmt: skip  (another seed, another direction)
    # the total noise keeps its size: the bias only replaces the fresh part
    _, drops = GroundTruthPolicy(env, horizon=3, n_threads=1).returns_and_drops(obs, candidates)
    assert not bool(drops.any())  # so the spread is that of all candidates
    spread = float(exact[0].std())
    assert float(first.std()) == pytest.approx(spread, rel=0.05)
    half = policy(0.5)
    a, b = (half.predicted_returns(obs, candidates) - exact for _ in range(2))
    correlation = float(torch.corrcoef(torch.cat([a, b]))[0, 1])
    assert 0.2 < correlation < 0.8  # half shared between calls, half fresh

    def call_correlation(memory, calls=2):
        walking = policy(1.0, memory=memory)
        errors = [biased_error(walking) for _ in range(calls)]
        return float(torch.corrcoef(torch.cat([errors[0], errors[-1]]))[0, 1])

    def biased_error(walking):
        return walking.predicted_returns(obs, candidates) - exact

    # memory 0: a fresh direction each call; in between, the direction drifts
    assert abs(call_correlation(0.0)) < 0.5
    assert call_correlation(0.9) > 0.6
    assert call_correlation(0.9, calls=10) < call_correlation(0.9)
    assert call_correlation(1.0, calls=10) > 0.999
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"bias must be a share in \[0, 1\]"):
            GroundTruthPolicy(env, return_noise=1.0, return_noise_bias=bad)
        with pytest.raises(ValueError, match=r"memory must be a correlation in \[0, 1\]"):
            GroundTruthPolicy(env, return_noise=1.0, return_noise_bias=0.5,
                              return_noise_memory=bad)  # fmt: skip


def test_predict_follows_the_sb3_contract_and_plans_reproducibly():
    vec = make_vec_env("PTL-Baoding-Big-v0", n_envs=1, seed=0)
    policy = GroundTruthPolicy(vec, horizon=2, n_samples=8, seed=1, n_threads=1)
    obs = vec.reset()
    action, state = policy.predict(obs, deterministic=True)
    assert action.shape == (1, 24) and state.shape == (1, 2, 24)
    assert np.all(np.abs(action) <= 1.0)
    again, _ = policy.predict(obs, deterministic=True)
    np.testing.assert_array_equal(action, again)
    single, _ = policy.predict(obs[0], state=state, episode_start=np.array([True]),
                               deterministic=True)  # fmt: skip
    np.testing.assert_array_equal(single, action[0])  # a restart ignores the old state
    episodes = evaluate_episodes(policy, vec, n_episodes=1)
    assert len(episodes) == 1 and episodes[0].length >= 1
    with pytest.raises(ValueError, match="one env"):
        GroundTruthPolicy(make_vec_env("PTL-Baoding-Big-v0", n_envs=2))
    with pytest.raises(TypeError, match="ptl_gym env"):
        GroundTruthPolicy(PointMassEnv())
    with pytest.raises(ValueError, match="observation"):
        policy.predict(np.zeros(5, dtype=np.float32))


def test_commanded_targets_stay_within_the_rate_limit_of_the_joints():
    env = gym.make("PTL-Baoding-Big-v0")
    inner = env.unwrapped
    env.reset(seed=0)
    assert inner.command_rate_limit == 0.3  # PDDM's default
    for action in (np.ones(24), -np.ones(24), np.zeros(24)):
        before = inner.data.qpos[:24].copy()
        env.step(action.astype(np.float32))
        assert np.abs(inner.data.ctrl - before).max() <= 0.3 + 1e-12
    wanted = inner.action_to_ctrl(np.ones(24))
    assert np.abs(wanted - inner.data.qpos[:24]).max() > 0.3  # so the limit did bind
    free = gym.make("PTL-Baoding-Big-v0", command_rate_limit=None)
    free.reset(seed=0)
    free.step(np.ones(24, dtype=np.float32))
    np.testing.assert_allclose(free.unwrapped.data.ctrl, free.unwrapped.action_to_ctrl(np.ones(24)))
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="command_rate_limit"):
            gym.make("PTL-Baoding-Big-v0", command_rate_limit=bad)


def _ground_truth_example():
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).parents[1] / "examples" / "ground_truth.py"
    spec = importlib.util.spec_from_file_location("ground_truth_example", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_ground_truth_example_joins_parts_of_a_calibration(tmp_path, capsys):
    import json

    example = _ground_truth_example()
    settings = {"env": "PTL-Baoding-Big-v0", "seed": 1000, "n_samples": 8, "horizon": 2,
                "planner_kwargs": {"kappa": 20.0, "sigma": 0.3, "beta": 0.6}}  # fmt: skip

    def episode(reward, dropped):
        return {"total_reward": reward, "mean_final_score": -0.02, "length": 100,
                "dropped": dropped, "rotation_progress": 0.5}  # fmt: skip

    def part(name, first, episodes, **changes):
        header = {**settings, **changes, **({"first_episode": first} if first else {})}
        lines = [{"settings": header}, *episodes]
        path = tmp_path / name
        path.write_text("".join(json.dumps(line) + "\n" for line in lines))
        return path

    head = part("a.jsonl", 0, [episode(-10.0, False), episode(-510.0, True)])
    tail = part("b.jsonl", 2, [episode(-30.0, False)])
    example.join_parts([tail, head])  # any order
    table = capsys.readouterr().out
    oracle = next(line for line in table.splitlines() if line.startswith("| ground truth"))
    cells = [c.strip() for c in oracle.split("|")]
    assert cells[3] == "3" and float(cells[4]) == pytest.approx(-550.0 / 3, abs=0.05)
    assert float(cells[8]) == pytest.approx(2 / 3, abs=1e-3)  # drop-free fraction
    assert "episodes 0-2" in table
    assert "MPPI N=8 H=2 kappa=20.0 sigma=0.3 beta=0.6\n" in table  # every keyword
    gap = part("c.jsonl", 4, [episode(-30.0, False)])
    with pytest.raises(SystemExit, match="must follow on"):
        example.join_parts([head, gap])
    other = part("d.jsonl", 2, [episode(-30.0, False)], n_samples=700)
    with pytest.raises(SystemExit, match="other settings"):
        example.join_parts([head, other])
    # a noisy oracle's episodes carry their rank correlation; the label shows the mean
    ranked = [{**episode(-10.0, False), "rank_correlation": 0.4,
               "kept_rank_correlation": 0.2, "top_tenth_overlap": 0.1},
              {**episode(-20.0, False), "rank_correlation": 0.6,
               "kept_rank_correlation": float("nan"), "top_tenth_overlap": 0.3}]  # fmt: skip
    example.join_parts([part("e.jsonl", 0, ranked, return_noise=2.0)])
    label = "ground truth, return noise 2 (rank correlation 0.50, kept 0.20, top tenth 0.20)"
    assert f"| {label} | 1 | 2 |" in capsys.readouterr().out


def test_ground_truth_example_sets_other_mppi_keywords():
    import argparse

    example = _ground_truth_example()
    base = {"preset": "cpu", "evaluation_planner": True, "kappa": None, "sigma": 0.9,
            "beta": None, "n_samples": None, "horizon": None}  # fmt: skip
    args = argparse.Namespace(**base, plan=["low_noise_fraction=0.5", "include_mean=false"])
    mppi = example.planner_settings(args)["planner_kwargs"]
    assert mppi["kappa"] == 10.0 and mppi["sigma"] == 0.9  # the evaluation planner, then ours
    assert mppi["low_noise_fraction"] == 0.5 and mppi["include_mean"] is False
    for bad in (["temperature=3"], ["low_noise_fraction"]):
        with pytest.raises(SystemExit, match="--plan takes NAME=VALUE"):
            example.planner_settings(argparse.Namespace(**base, plan=bad))
    assert "target_lead" not in example.planner_settings(argparse.Namespace(**base, plan=[]))
    # the evaluation planner's lead (cpu_float32's), unless --target-lead says otherwise
    lead_base = {**base, "preset": "cpu_float32", "plan": []}
    for given, expected in ((None, 0.5), ("0.25", 0.25), ("null", None)):
        settings = example.planner_settings(argparse.Namespace(**lead_base, target_lead=given))
        assert settings.get("target_lead") == expected
    training = {**lead_base, "evaluation_planner": False, "target_lead": None}
    assert "target_lead" not in example.planner_settings(argparse.Namespace(**training))
    for bad in ("-1", "abc"):
        with pytest.raises(
            SystemExit, match="--target-lead: target_lead must be a finite number >= 0"
        ):
            example.planner_settings(argparse.Namespace(**lead_base, target_lead=bad))


def test_noisy_oracle_example_records_and_resumes_its_rank_correlations(
    tmp_path, monkeypatch, capsys
):
    import json
    import sys

    example = _ground_truth_example()
    output = tmp_path / "noisy.jsonl"
    command = ["ground_truth.py", "--n-samples", "8", "--horizon", "2", "--threads", "1",
               "--return-noise", "1.5", "--output", str(output)]  # fmt: skip
    monkeypatch.setattr(sys, "argv", [*command, "--episodes", "1"])
    example.main()
    first = output.read_text().splitlines()
    monkeypatch.setattr(sys, "argv", [*command, "--episodes", "2"])
    example.main()  # resumes: runs episode 1 only, keeps episode 0's line as it was
    text = output.read_text().splitlines()
    assert text[:2] == first
    lines = [json.loads(line) for line in text]
    assert lines[0]["settings"]["return_noise"] == 1.5
    assert len(lines) == 3 and all(0.0 < line["rank_correlation"] < 1.0 for line in lines[1:])
    for line in lines[1:]:  # of 8 candidates the top tenth is one: the share of the
        # episode's steps at which the noisy oracle's best was the true best
        hits = line["top_tenth_overlap"] * line["length"]
        assert hits == pytest.approx(round(hits), abs=1e-9) and 0 <= round(hits) <= line["length"]
    out = capsys.readouterr().out
    assert out.count("episode 0:") == 1 and "episode 1:" in out
    # the table's label averages both episodes' lines, the kept one too
    means = {key: np.mean([line[key] for line in lines[1:]])
             for key in ("rank_correlation", "top_tenth_overlap")}  # fmt: skip
    assert (f"ground truth, return noise 1.5 (rank correlation {means['rank_correlation']:.2f}"
            in out and f"top tenth {means['top_tenth_overlap']:.2f}" in out)  # fmt: skip
    monkeypatch.setattr(sys, "argv", [*command[:-4], "--return-noise", "-1", "--episodes", "1"])
    with pytest.raises(SystemExit):
        example.main()
    assert "--return-noise must be a finite number >= 0" in capsys.readouterr().err


def test_noisy_oracle_example_records_its_bias_share_and_memory(tmp_path, monkeypatch, capsys):
    import json
    import sys

    example = _ground_truth_example()
    output = tmp_path / "biased.jsonl"
    command = ["ground_truth.py", "--n-samples", "8", "--horizon", "2", "--threads", "1",
               "--episodes", "1", "--return-noise", "1", "--output", str(output)]  # fmt: skip
    monkeypatch.setattr(sys, "argv", [*command, "--return-noise-bias", "0.5",
                                      "--return-noise-memory", "0.8"])  # fmt: skip
    example.main()
    header = json.loads(output.read_text().splitlines()[0])["settings"]
    assert header["return_noise"] == 1.0 and header["return_noise_bias"] == 0.5
    assert header["return_noise_memory"] == 0.8
    out = capsys.readouterr().out
    assert "return noise 1, 0.5 of it a bias (memory 0.8) (rank correlation" in out
    for bad in (["--return-noise-bias", "1.2"],
                ["--return-noise", "0", "--return-noise-bias", "0.5"]):  # fmt: skip
        monkeypatch.setattr(sys, "argv", [*command, *bad])
        with pytest.raises(SystemExit):
            example.main()
        assert "--return-noise-bias must be in [0, 1]" in capsys.readouterr().err
    monkeypatch.setattr(sys, "argv", [*command, "--return-noise-memory", "-0.5"])
    with pytest.raises(SystemExit):
        example.main()
    assert "--return-noise-memory must be in [0, 1]" in capsys.readouterr().err


def test_step_errors_measure_how_far_and_how_alike_the_plan_is_pushed():
    from ptl_agents.ground_truth import (
        planned_action,
        planned_step_error,
        ranking_quality,
        step_error_persistence,
    )

    rng = np.random.default_rng(0)
    candidates = torch.as_tensor(rng.uniform(-1, 1, (50, 3, 4)))
    true = torch.as_tensor(rng.normal(size=50))
    drops = torch.zeros(50, dtype=torch.bool)
    # a sharp kappa picks the best candidate's first action
    assert torch.allclose(planned_action(true, candidates, 1e4), candidates[int(true.argmax()), 0])
    assert float(planned_step_error(true, true, candidates, 20.0).abs().max()) == 0.0
    exact = ranking_quality(true, true, drops, planned_step_error(true, true, candidates, 20.0))
    assert exact["step_error"] == 0.0
    assert math.isnan(ranking_quality(true, true, drops)["step_error"])  # no step error given
    wrong = ranking_quality(-true, true, drops, planned_step_error(-true, true, candidates, 20.0))
    assert wrong["step_error"] > 1.0  # the opposite order moves the plan the other way
    a, b = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0])
    assert step_error_persistence([a, a, a]) == pytest.approx(1.0)
    assert step_error_persistence([a, -a]) == pytest.approx(-1.0)
    assert step_error_persistence([a, b, None, a, 2 * a]) == pytest.approx(0.5)  # (0 + 1) / 2
    assert math.isnan(step_error_persistence([a, None, b]))


def test_noisy_oracle_records_step_errors_that_persist_only_when_biased():
    from ptl_agents.ground_truth import step_error_persistence

    env, rng = _advanced_env("PTL-Baoding-Big-v0")
    obs = torch.as_tensor(env.unwrapped._last_obs, dtype=torch.float32)[None]
    candidates = torch.as_tensor(rng.uniform(-0.3, 0.3, (1, 40, 3, 24)), dtype=torch.float32)

    def persistence(**noise):
        policy = GroundTruthPolicy(env, horizon=3, n_threads=1, return_noise=1.0, **noise)
        for _ in range(6):
            policy.predicted_returns(obs, candidates)
        assert len(policy.step_errors) == 6 and all(r["step_error"] > 0 for r in policy.ranking)
        return step_error_persistence(policy.step_errors)

    assert persistence(return_noise_bias=1.0) == pytest.approx(1.0)
    assert abs(persistence()) < 0.5  # fresh noise pushes the plan a fresh way each call
