"""benchmarks/drop_foresight.py: how far ahead a drop-risk classifier sees real drops."""

from __future__ import annotations

import csv

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import load_benchmark
from test_pddm_fidelity import _DropsAfter, tiny

from ptl_agents import PTLAgent
from ptl_agents.drop_risk import drop_labels, steps_to_drop
from ptl_agents.evaluation import policy_episodes
from ptl_agents.fitting import successor_index


@pytest.fixture(scope="module")
def probe():
    return load_benchmark("drop_foresight")


def test_steps_to_drop_counts_down_to_a_termination_only():
    # two envs interleaved: trajectory 0 terminates at its 4th step, 1 is truncated
    trajectory = np.array([0, 1, 0, 1, 0, 1, 0])
    done = np.array([0, 0, 0, 0, 0, 0, 1])
    left = steps_to_drop(done, trajectory)
    np.testing.assert_array_equal(left[trajectory == 0], [3, 2, 1, 0])
    np.testing.assert_array_equal(left[trajectory == 1], [-1, -1, -1])
    # the classifier's labels are the steps within the lookahead of a termination: the
    # last two of trajectory 0 (its 3rd and 4th steps), none of the truncated one
    np.testing.assert_array_equal(drop_labels(done, trajectory, 2), [0, 0, 0, 0, 1, 0, 1])


def test_auc_is_a_rank_probability_with_ties_counted_half(probe):
    assert probe.auc(np.array([0.9, 0.8]), np.array([0.1, 0.2, 0.3])) == 1.0
    assert probe.auc(np.array([0.1]), np.array([0.5, 0.9])) == 0.0
    assert probe.auc(np.array([0.5, 0.5]), np.array([0.5])) == 0.5
    assert probe.auc(np.array([0.4, 0.6]), np.array([0.5])) == 0.5
    assert np.isnan(probe.auc(np.array([]), np.array([0.5])))


def test_foresight_table_separates_the_steps_before_a_drop_from_the_safe_states(probe):
    # a risk that rises over the last three steps before each drop
    steps_left = np.array([-1, -1, 5, 4, 3, 2, 1, 0, -1])
    risk = np.array([0.0, 0.1, 0.0, 0.1, 0.2, 0.6, 0.9, 1.0, 0.05])
    rows = probe.foresight_table(risk, steps_left, max_steps=3, threshold=0.5)
    by_k = {row["steps_before_drop"]: row for row in rows}
    assert [by_k[k]["states"] for k in (0, 1, 2, 3)] == [1, 1, 1, 1]
    assert by_k[0]["auc_vs_safe"] == 1.0 and by_k[0]["above_threshold"] == 1.0
    assert by_k[3]["above_threshold"] == 0.0 and by_k[3]["auc_vs_safe"] == 1.0
    # safe: never dropping, or more than 3 steps before the drop (5 states)
    assert by_k["safe"]["states"] == 5 and by_k["safe"]["above_threshold"] == 0.0
    assert by_k["safe"]["mean_risk"] == pytest.approx(0.05)


def test_the_probe_fits_a_classifier_for_an_agent_without_one(probe, tmp_path):
    env = gym.wrappers.TimeLimit(_DropsAfter(life=3), 30)
    agent = PTLAgent("MPCPolicy", env, seed=0, **tiny(termination_penalty=10.0))
    agent.learn(total_timesteps=60)
    agent.save(tmp_path / "agent.zip")
    agent.save_replay_buffer(tmp_path / "replay_buffer.npz")
    before = (tmp_path / "agent.zip").read_bytes()
    results = probe.main([str(tmp_path), "--fit-steps", "50", "--lookahead", "1",
                          "--max-steps", "1",
                          "--output", str(tmp_path / "out")])  # fmt: skip
    assert (tmp_path / "agent.zip").read_bytes() == before  # the agent file is left alone
    with open(tmp_path / "out" / "foresight.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["steps_before_drop"] for r in rows] == ["0", "1", "safe"]
    # every trajectory of this env drops at its 2nd step: no held-out state is safe
    assert [r["steps_before_drop"] for r in results["held_out"]] == [0, 1, "safe"]
    assert results["held_out"][0]["states"] == results["held_out"][1]["states"] > 0
    assert results["held_out"][2]["states"] == 0
    for bad in (["--threshold", "1.5"], ["--plan", "experimental.evaluation_drop_risk_weight=-1"]):
        with pytest.raises(SystemExit):
            probe.main([str(tmp_path), *bad])


class _StateRecorder:
    """The agent as a policy that keeps every real state it was asked to act in."""

    def __init__(self, agent: PTLAgent) -> None:
        self.agent, self.policy, self.states = agent, agent.policy, []

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        self.states.append(np.asarray(obs, dtype=np.float32).reshape(-1))
        return self.agent.predict(obs, state=state, episode_start=episode_start,
                                  deterministic=deterministic)  # fmt: skip


def _replayed_states(agent: PTLAgent, n_episodes: int) -> tuple[list, list[np.ndarray]]:
    """The agent's evaluation episodes (seed 0) again, with each one's real states."""
    recorder = _StateRecorder(agent)
    episodes, _, _ = policy_episodes(recorder, "PTL-Baoding-Big-v0", n_episodes, 0)
    ends = np.cumsum([e.length for e in episodes])
    return episodes, np.split(np.stack(recorder.states), ends[:-1])


def _risk(agent: PTLAgent, states: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return agent.policy.drop_risk(torch.as_tensor(states)).numpy()


def test_evaluation_episodes_record_the_risk_of_every_real_state(probe):
    env = gym.make("PTL-Baoding-Big-v0")
    agent = PTLAgent("MPCPolicy", env, seed=0, **tiny(collection={"n_random_rollouts": 6}))
    agent.learn(total_timesteps=30)  # random rollouts: a Baoding ball falls within steps
    agent.fit_drop_risk(20, lookahead=2)
    rows = probe.episode_foresight(agent, "PTL-Baoding-Big-v0", 2, 0, threshold=0.5)
    assert [r["episode"] for r in rows] == [0, 1]
    # the same two episodes replayed: the rows are theirs, the risk that of their states
    episodes, states = _replayed_states(agent, 2)
    for row, episode, seen in zip(rows, episodes, states, strict=True):
        assert (row["length"], row["dropped"]) == (episode.length, episode.dropped)
        assert row["reward"] == episode.total_reward and row["dropped"] == (row["length"] < 100)
        risk = _risk(agent, seen)  # all the states at once, not one a step
        flagged = np.flatnonzero(risk > 0.5)
        assert row["max_risk"] == pytest.approx(float(risk.max()), abs=1e-6)
        assert row["flagged_steps"] == flagged.size
        assert row["first_flagged_step"] == (int(flagged[0]) if flagged.size else -1)
    summary = probe.episode_summary(rows)
    assert summary["episodes"] == 2 and summary["drops"] == sum(r["dropped"] for r in rows)
    assert summary["drop_free_fraction"] == 1 - summary["drops"] / 2


def test_the_summary_counts_early_warnings_and_false_alarms(probe):
    def row(length, dropped, first, flagged):
        return {"length": length, "dropped": dropped, "first_flagged_step": first,
                "flagged_steps": flagged, "reward": -1.0, "mean_final_score": -0.1,
                "rotation_progress": 0.5}  # fmt: skip

    rows = [row(20, True, 10, 5), row(20, True, 18, 2), row(20, True, -1, 0),
            row(100, False, -1, 0), row(100, False, 40, 1)]  # fmt: skip
    summary = probe.episode_summary(rows, lead=3)
    # the last state is step 19: a flag at step 16 or before is 3 steps ahead
    assert summary["drops"] == 3 and summary["drops_flagged_3_steps_ahead"] == 1
    assert summary["safe_episodes_with_a_flag"] == 1 and summary["drop_free_fraction"] == 0.4


class _LineModel:
    """Two members on x' = x + a: member 0 is exact, member 1 never moves."""

    ensemble_size = 2

    def rollout(self, obs, actions):  # obs (B, 1), actions (B, N, H, 1)
        steps = actions.permute(2, 0, 1, 3)  # (H, B, N, 1)
        exact = torch.cat([obs[None, :, None].expand(1, -1, actions.shape[1], -1),
                           obs[None, :, None] + steps.cumsum(0)])  # fmt: skip
        still = obs[None, :, None].expand_as(exact)
        return torch.stack([exact, still], dim=1)  # (H + 1, E, B, N, 1)


def _below_zero(obs, action, next_obs):
    return -next_obs[..., 0], next_obs[..., 0] < 0


def test_the_model_foresight_counts_members_that_predict_the_real_drop(probe):
    # trajectory 9: one transition whose action would end any padded window in a drop;
    # trajectory 0 falls from x = 3 to -1, one step a transition (steps left 3, 2, 1, 0);
    # trajectories 1 and 2 stay at 5 and 0.5 while their actions push down: the exact
    # member predicts x = 4, 3 (no drop in its short window) and -0.5 (a false alarm)
    trajectory = np.array([9, 0, 0, 0, 0, 1, 1, 1, 2, 2])
    obs = np.array([[7.0], [3.0], [2.0], [1.0], [0.0], [5.0], [5.0], [5.0], [0.5], [0.5]])
    actions = np.full((10, 1), -1.0)
    actions[0] = -50.0
    done = np.array([0, 0, 0, 0, 1, 0, 0, 0, 0, 0])
    step = np.array([0, 0, 1, 2, 3, 0, 1, 2, 0, 1])
    successor = successor_index(trajectory, step)
    left = steps_to_drop(done, trajectory)
    seen = probe.model_sees_drop(_LineModel(), _below_zero, obs, actions, successor, left,
                                 max_steps=3, horizon=3)  # fmt: skip
    # before the drop: the exact member foresees it, the still one does not
    np.testing.assert_allclose(seen[1:4], [0.5, 0.5, 0.5])
    assert np.isnan(seen[4])  # the dropped state: nothing follows
    # the steps past a window's end (here the first row's action) count for nothing
    np.testing.assert_allclose(seen[5:7], [0.0, 0.0])
    assert seen[8] == 0.5  # the exact member's false alarm
    assert np.isnan(seen[[0, 7, 9]]).all()  # nothing follows a trajectory's end
    # the drop 3 steps ahead is out of a 2-step horizon only for the safe states
    beyond = probe.model_sees_drop(_LineModel(), _below_zero, obs, actions, successor, left,
                                   max_steps=1, horizon=2)  # fmt: skip
    np.testing.assert_allclose(beyond[[1, 2, 3]], [0.0, 0.5, 0.5])


def test_the_foresight_table_averages_extra_columns_per_group(probe):
    steps_left = np.array([-1, 2, 1, 0, -1])
    risk = np.zeros(5)
    extra = {"model_sees_drop": np.array([0.0, 1.0, np.nan, np.nan, 1.0])}
    rows = probe.foresight_table(risk, steps_left, 1, 0.5, extra)
    by_k = {row["steps_before_drop"]: row for row in rows}
    assert np.isnan(by_k[0]["model_sees_drop"]) and np.isnan(by_k[1]["model_sees_drop"])
    assert by_k["safe"]["model_sees_drop"] == pytest.approx(2 / 3)  # steps left -1, 2, -1


def test_replayed_drops_score_the_candidates_of_their_last_states(probe, tmp_path):
    env = gym.make("PTL-Baoding-Big-v0")
    agent = PTLAgent("MPCPolicy", env, seed=0, **tiny(collection={"n_random_rollouts": 6}))
    agent.learn(total_timesteps=30)
    agent.fit_drop_risk(20, lookahead=2)
    episodes = probe.episode_foresight(agent, "PTL-Baoding-Big-v0", 2, 0, threshold=0.5)
    dropped = [e for e in episodes if e["dropped"]]
    assert dropped  # a TINY model drops the balls within steps
    rows = probe.recovery_states(agent, "PTL-Baoding-Big-v0", episodes, 0, before=3,
                                 n_candidates=8, threads=1)  # fmt: skip
    # every dropped episode replayed to the same length (else it raises), its last 3 states
    assert len(rows) == sum(min(3, e["length"]) for e in dropped)
    _, states = _replayed_states(agent, 2)
    for episode in dropped:
        mine = [r for r in rows if r["episode"] == episode["episode"]]
        length = episode["length"]
        assert sorted(r["steps_before_drop"] for r in mine) == list(range(1, min(3, length) + 1))
        for row in mine:  # the classifier's risk of the state k steps before the drop
            state = states[episode["episode"]][length - row["steps_before_drop"]]
            assert row["risk"] == pytest.approx(float(_risk(agent, state[None])[0]), abs=1e-6)
    for row in rows:
        # shares of the 8 candidates; the best tenth (one candidate) and each plan drop or not
        for share in ("true_safe", "model_safe"):
            assert (8 * row[share]).is_integer() and 0 <= 8 * row[share] <= 8, row
        for outcome in ("model_top_tenth_drops", "model_plan_drops", "true_plan_drops"):
            assert row[outcome] in (0.0, 1.0), row  # a guard: one outcome, not a share
        # the model's best candidate is one of the 8 the simulator drops or keeps
        if row["true_safe"] in (0.0, 1.0):
            assert row["model_top_tenth_drops"] == 1.0 - row["true_safe"], row
    summary = probe.recovery_summary(rows)
    assert [r["steps_before_drop"] for r in summary] == sorted({r["steps_before_drop"]
                                                                 for r in rows})  # fmt: skip
    assert sum(r["states"] for r in summary) == len(rows)
    agent.save(tmp_path / "agent.zip")
    with pytest.raises(SystemExit):
        probe.main([str(tmp_path), "--recovery-states", "3"])  # needs --episodes
