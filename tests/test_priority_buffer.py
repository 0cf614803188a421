"""PriorityTrajectoryReplayBuffer: StateTD, priority values, selection probabilities, select."""

import itertools

import numpy as np
import pytest
from gymnasium import spaces

from ptl_agents.buffers import PriorityTrajectoryReplayBuffer, TrajectoryReplayBuffer

OBS = spaces.Box(-np.inf, np.inf, (3,), np.float32)
ACT = spaces.Box(-1, 1, (2,), np.float32)


def make(obs_space=OBS, **kwargs):
    return PriorityTrajectoryReplayBuffer(100, obs_space, ACT, device="cpu", **kwargs)


def add_trajectory(buffer, reward, score=0.0, step=0.0, length=2, tag=0.0, states=None):
    """Add one trajectory (n_envs=1) of total reward ``reward`` and constant ``score``.

    Step t goes from ``states[t]`` to ``states[t + 1]``; by default obs[0] moves by ``step``
    each step (so StateTD = step ** 2 with obs[0] a hand coordinate) and obs[1] = ``tag``.
    ``score=None`` leaves the score out of the infos.
    """
    if states is None:
        states = np.zeros((length + 1, buffer.obs_shape[0]), np.float32)
        states[:, 0] = step * np.arange(length + 1)
        states[:, 1] = tag
    states = np.asarray(states, np.float32)
    n_steps = len(states) - 1
    for t in range(n_steps):
        last = t == n_steps - 1
        info = {} if score is None else {"score": score}
        if last:
            info["TimeLimit.truncated"] = True
        buffer.add(
            states[t][None], states[t + 1][None], np.zeros((1, 2)),
            np.array([reward / n_steps]), np.array([last]), [info],
        )  # fmt: skip


# --- StateTD and priority values ---------------------------------------------------------
def test_state_td_is_mean_squared_hand_change_over_steps():
    obs4 = spaces.Box(-np.inf, np.inf, (4,), np.float32)
    buffer = make(obs4, hand_obs_indices=[0, 2])
    # hand changes per step: (1, 0), (0, 2), (1, 1) -> squared norms 1, 4, 2 -> mean 7/3;
    # coordinates 1 and 3 are not hand coordinates and jump a lot
    states = [[0, 0, 0, 0], [1, 50, 0, -9], [1, -80, 2, 7], [2, 0, 3, 100]]
    add_trajectory(buffer, reward=-3.0, score=0.5, states=states)
    add_trajectory(buffer, reward=-1.0, score=0.2, states=[[5, 0, 5, 0], [5, 99, 5, 99]])
    s = buffer.trajectory_summaries()
    assert s["state_td"] == pytest.approx([7 / 3, 0.0])
    assert buffer.priority_values() == pytest.approx(
        [(0.4 * -3.0 + 0.6 * 0.5) * np.exp(-7 / 3), 0.4 * -1.0 + 0.6 * 0.2]
    )


def test_state_td_follows_each_env_column():
    buffer = PriorityTrajectoryReplayBuffer(50, OBS, ACT, device="cpu", n_envs=2)
    # env 0 moves by 1 per step for 3 steps, env 1 by 3 per step for 2 steps, interleaved
    for t in range(3):
        obs = np.array([[t, 0, 0], [3 * min(t, 2), 0, 0]], np.float32)
        nxt = np.array([[t + 1, 0, 0], [3 * min(t + 1, 2), 0, 0]], np.float32)
        done = np.array([t == 2, t == 1])
        if t == 2:  # env 1 starts a new, still motionless trajectory
            obs[1] = nxt[1] = 6
        infos = [{"score": 0.0}, {"score": 0.0}]
        buffer.add(obs, nxt, np.zeros((2, 2)), np.zeros(2), done, infos)
    s = buffer.trajectory_summaries()
    keys = zip(s["env_index"].tolist(), s["length"].tolist(), strict=True)
    by_env = dict(zip(keys, s["state_td"], strict=True))
    assert by_env == {(0, 3): 1.0, (1, 2): 9.0, (1, 1): 0.0}


def test_default_hand_coordinates_are_the_first_24():
    big = spaces.Box(-np.inf, np.inf, (30,), np.float32)
    buffer = make(big)
    states = np.zeros((2, 30), np.float32)
    states[1, 23] = 2.0  # hand
    states[1, 24:] = 100.0  # not hand
    add_trajectory(buffer, reward=1.0, states=states)
    assert buffer.trajectory_summaries()["state_td"] == pytest.approx([4.0])
    small = make()  # 3 coordinates: all of them are the hand
    add_trajectory(small, reward=1.0, states=[[0, 0, 0], [1, 2, 3]])
    assert small.trajectory_summaries()["state_td"] == pytest.approx([14.0])


def test_summaries_keep_the_parent_keys_and_values():
    plain = TrajectoryReplayBuffer(100, OBS, ACT, device="cpu")
    buffer = make()
    for b in (plain, buffer):
        add_trajectory(b, reward=-4.0, score=0.3, step=0.5, length=3)
        add_trajectory(b, reward=2.0, score=0.1, length=6)
    expected, got = plain.trajectory_summaries(), buffer.trajectory_summaries()
    assert set(got) == set(expected) | {"state_td"}
    for key, value in expected.items():
        np.testing.assert_array_equal(got[key], value)
    assert got["state_td"] == pytest.approx([0.25, 0.0])


def test_paper_priority_values_follow_eq1_and_missing_scores_count_as_zero():
    buffer = make(lambda1=0.7)
    rewards, scores, steps = [-12.0, 30.0, -0.5], [0.25, 0.125, 0.75], [0.5, 1.0, 0.0]
    for r, sc, st in zip(rewards, scores, steps, strict=True):
        add_trajectory(buffer, r, sc, st, length=4)
    add_trajectory(buffer, -6.0, score=None, step=0.5, length=2)  # no score in the infos
    assert np.isnan(buffer.trajectory_summaries()["mean_final_score"][3])
    # by hand: (0.7 R + 0.3 S) exp(-StateTD), StateTD the square of the per-step move
    expected = [(-8.4 + 0.075) * np.exp(-0.25), (21.0 + 0.0375) * np.exp(-1.0),
                -0.35 + 0.225, -4.2 * np.exp(-0.25)]  # fmt: skip
    np.testing.assert_allclose(buffer.priority_values(), expected, rtol=1e-12)


def test_standardized_priority_values_follow_the_documented_formula():
    buffer = make(priority_formula="standardized", lambda1=0.3)
    rewards = np.array([-10.0, -30.0, -10.0, -30.0])  # z-scores 1, -1, 1, -1
    scores = np.array([0.375, 0.125, 0.25, np.nan])  # z-scores sqrt(1.5), -sqrt(1.5), 0
    tds = np.array([0.0, 0.25, 4.0, 1.0])
    for r, sc, td in zip(rewards, scores, tds, strict=True):
        add_trajectory(buffer, r, None if np.isnan(sc) else sc, np.sqrt(td), length=3)
    # by hand: C = 0.3 z(R) + 0.7 z(S), a missing score counting as average (z = 0), is
    # 0.3 + a, -(0.3 + a), 0.3, -0.3 with a = 0.7 sqrt(1.5); shifted so that the least
    # is 1e-6, times exp(-StateTD)
    a = 0.7 * np.sqrt(1.5)
    expected = [0.6 + 2 * a + 1e-6, 1e-6 * np.exp(-0.25), (0.6 + a + 1e-6) * np.exp(-4.0),
                (a + 1e-6) * np.exp(-1.0)]  # fmt: skip
    np.testing.assert_allclose(buffer.priority_values(), expected, rtol=1e-9)
    assert (buffer.priority_values() > 0).all()


def test_standardized_with_all_rewards_and_scores_equal_ranks_by_smoothness():
    buffer = make(priority_formula="standardized")
    for step in (1.0, 0.0, 2.0):
        add_trajectory(buffer, reward=-5.0, score=0.1, step=step)
    pv = buffer.priority_values()
    assert pv.argsort().tolist() == [2, 0, 1]  # jerkiest lowest, motionless highest


# --- the two formulas --------------------------------------------------------------------
def test_paper_ranks_the_jerkier_higher_standardized_the_smoother():
    def build(formula):
        buffer = make(priority_formula=formula)
        add_trajectory(buffer, reward=-10.0, score=0.05, step=0.1)  # smooth
        add_trajectory(buffer, reward=-10.0, score=0.05, step=1.0)  # jerky, same reward/score
        add_trajectory(buffer, reward=-20.0, score=0.05, step=0.1)  # worse reward
        return buffer

    paper, standardized = build("paper"), build("standardized")
    pv_paper, pv_std = paper.priority_values(), standardized.priority_values()
    assert pv_paper[1] > pv_paper[0]  # negative reward times exp(-StateTD) <= 1
    assert pv_std[0] > pv_std[1]
    p_paper, p_std = paper.selection_probabilities(), standardized.selection_probabilities()
    assert p_paper[1] > p_paper[0] and p_std[0] > p_std[1]
    # both agree the worse reward ranks lowest
    assert pv_paper.argmin() == pv_std.argmin() == 2


@pytest.mark.parametrize("formula, flips", [("paper", False), ("standardized", True)])
def test_lambda1_reorders_only_the_standardized_priorities(formula, flips):
    # reward order 0 > 2 > 1, score order 1 > 2 > 0, all equally smooth
    def order(lambda1):
        buffer = make(priority_formula=formula, lambda1=lambda1)
        for reward, score in ((-10.0, 0.0), (-12.0, 0.05), (-11.0, 0.025)):
            add_trajectory(buffer, reward, score)
        return buffer.priority_values().argsort()[::-1].tolist()

    assert order(0.9) == [0, 2, 1]
    assert order(0.1) == ([1, 2, 0] if flips else [0, 2, 1])


# --- selection probabilities -------------------------------------------------------------
@pytest.mark.parametrize(
    "rewards, weights",
    [
        ([3, 1, 2, 5, 2], [1.1, 0.9, 1.0, 1.1, 1.0]),  # odd N, median tied twice
        ([1, 2, 3, 4, 5], [0.9, 0.9, 1.0, 1.1, 1.1]),  # odd N, one at the median
        ([4, 1, 3, 2], [1.1, 0.9, 1.1, 0.9]),  # even N: median between two values
        ([2, 1, 2, 3], [1.0, 0.9, 1.0, 1.1]),  # even N, both middle values tie
        ([1, 1, 3, 3], [0.9, 0.9, 1.1, 1.1]),
        ([2, 2, 2], [1.0, 1.0, 1.0]),
        ([7], [1.0]),
    ],
)
def test_selection_probabilities_follow_eq3_and_eq4(rewards, weights):
    buffer = make()
    for reward in rewards:
        add_trajectory(buffer, float(reward))  # motionless, score 0: PV = 0.4 * reward
    p = buffer.selection_probabilities()
    weights = np.array(weights) / len(rewards)
    np.testing.assert_allclose(p, weights / weights.sum(), rtol=1e-12)
    assert p.sum() == pytest.approx(1.0)


def test_rho_scales_the_probabilities():
    buffer = make(rho=0.5)
    for reward in (1.0, 2.0, 3.0):
        add_trajectory(buffer, reward)
    np.testing.assert_allclose(buffer.selection_probabilities(), [0.5 / 3, 1 / 3, 1.5 / 3])


# --- select ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "n, ratio, k", [(20, 0.25, 5), (20, 0.1, 2), (20, 0.01, 1), (5, 0.1, 1), (5, 0.5, 3)]
)
def test_select_draws_round_ratio_times_n_distinct_ids(n, ratio, k):
    buffer = make()
    for i in range(n):
        add_trajectory(buffer, float(i))
    for seed in range(20):
        chosen = buffer.select(ratio, rng=seed)
        assert chosen.dtype == np.int64 and len(chosen) == k
        assert len(set(chosen.tolist())) == k and set(chosen.tolist()) <= set(range(n))
    everything = buffer.select(1.0, rng=np.random.default_rng(0))
    assert sorted(everything.tolist()) == list(range(n))


def test_select_is_reproducible_with_a_seed():
    buffer = make()
    for i in range(30):
        add_trajectory(buffer, float(i))
    assert buffer.select(0.3, rng=5).tolist() == buffer.select(0.3, rng=5).tolist()
    draws = {tuple(buffer.select(0.3, rng=seed).tolist()) for seed in range(10)}
    assert len(draws) > 1


def exact_inclusion(p, k):
    """Inclusion probabilities of k sequential draws without replacement, by enumeration."""
    inclusion = np.zeros(len(p))
    for order in itertools.permutations(range(len(p)), k):
        prob, left = 1.0, 1.0
        for i in order:
            prob *= p[i] / left
            left -= p[i]
        inclusion[list(order)] += prob
    return inclusion


@pytest.mark.parametrize("selection", ["priority", "uniform"])
def test_select_inclusion_frequencies_match_sequential_draws(selection):
    buffer = make(rho=0.5, selection=selection)
    for reward in (1.0, 2.0, 2.0, 3.0):
        add_trajectory(buffer, reward)
    p = np.array([0.5, 1.0, 1.0, 1.5]) / 4 if selection == "priority" else np.full(4, 0.25)
    np.testing.assert_allclose(buffer.selection_probabilities(), p)
    expected = exact_inclusion(p, 2)
    if selection == "priority":
        # the sequential-draw law differs from naive k * p by more than the tolerance
        assert np.abs(expected - 2 * p).max() > 0.03
    rng = np.random.default_rng(1234)
    counts = np.zeros(4)
    n_draws = 20000
    for _ in range(n_draws):
        counts[buffer.select(0.5, rng=rng)] += 1
    np.testing.assert_allclose(counts / n_draws, expected, atol=0.01)


def test_selection_none_selects_no_source_experience():
    buffer = make(selection="none")
    for reward in (5.0, 1.0, 3.0, 2.0):
        add_trajectory(buffer, reward)
    buffer.remove_trajectories([2])
    assert buffer.select(1.0, rng=0).tolist() == []
    np.testing.assert_allclose(buffer.selection_probabilities(), np.full(3, 1 / 3))


# --- removal -----------------------------------------------------------------------------
def test_removed_trajectories_are_never_selected_or_sampled():
    buffer = make()
    for tag in range(6):
        add_trajectory(buffer, reward=float(tag), score=0.1 * tag, step=0.5 * tag, tag=tag)
    ids = buffer.trajectory_summaries()["id"].tolist()
    before = dict(zip(ids, buffer.priority_values(), strict=True))
    buffer.remove_trajectories([1, 4])
    s = buffer.trajectory_summaries()
    assert s["id"].tolist() == [0, 2, 3, 5]
    # paper PVs depend only on the trajectory itself
    np.testing.assert_array_equal(buffer.priority_values(), [before[i] for i in (0, 2, 3, 5)])
    assert len(buffer.selection_probabilities()) == 4
    for seed in range(20):
        assert set(buffer.select(0.5, rng=seed).tolist()) <= {0, 2, 3, 5}
    assert sorted(buffer.select(1.0, rng=0).tolist()) == [0, 2, 3, 5]
    np.random.seed(0)
    sampled_tags = set(buffer.sample(2000).observations[:, 1].numpy().astype(int).tolist())
    assert sampled_tags == {0, 2, 3, 5}


def test_select_on_an_empty_buffer_raises():
    buffer = make()
    assert buffer.priority_values().size == 0 and buffer.selection_probabilities().size == 0
    with pytest.raises(ValueError, match="no trajectories"):
        buffer.select(0.5)
    add_trajectory(buffer, 1.0)
    buffer.remove_trajectories([0])
    with pytest.raises(ValueError, match="no trajectories"):
        buffer.select(0.5)


# --- arguments and persistence -----------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"lambda1": -0.1}, r"lambda1 must be in \[0, 1\]"),
        ({"lambda1": 1.5}, r"lambda1 must be in \[0, 1\]"),
        ({"lambda1": float("nan")}, r"lambda1 must be in \[0, 1\]"),
        ({"rho": -0.1}, r"rho must be in \[0, 1\)"),
        ({"rho": 1.0}, r"rho must be in \[0, 1\)"),
        ({"priority_formula": "eq1"}, "priority_formula must be one of .*'standardized'"),
        ({"selection": "greedy"}, "selection must be one of .*'uniform', 'none'"),
        ({"hand_obs_indices": [0, 3]}, r"must lie in \[0, 2\]"),
        ({"hand_obs_indices": [-1]}, r"must lie in \[0, 2\]"),
        ({"hand_obs_indices": []}, "non-empty 1-D sequence of integers"),
        ({"hand_obs_indices": [0.5]}, "non-empty 1-D sequence of integers"),
        ({"optimize_memory_usage": True}, "optimize_memory_usage"),
    ],
)
def test_bad_constructor_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make(**kwargs)


@pytest.mark.parametrize("ratio", [0.0, -0.5, 1.01])
def test_bad_sample_ratio_raises(ratio):
    buffer = make()
    add_trajectory(buffer, 1.0)
    with pytest.raises(ValueError, match=r"sample_ratio must be in \(0, 1\]"):
        buffer.select(ratio)


def test_round_trips_through_pickle(tmp_path):
    from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl

    obs4 = spaces.Box(-np.inf, np.inf, (4,), np.float32)
    buffer = make(obs4, lambda1=0.2, rho=0.3, priority_formula="standardized",
                  hand_obs_indices=[0, 3])  # fmt: skip
    for i in range(5):
        add_trajectory(buffer, reward=-float(i), score=0.1 * (i % 3), step=0.2 * i)
    buffer.remove_trajectories([2])
    save_to_pkl(tmp_path / "buffer.pkl", buffer)
    loaded = load_from_pkl(tmp_path / "buffer.pkl")
    assert isinstance(loaded, PriorityTrajectoryReplayBuffer)
    assert (loaded.lambda1, loaded.rho, loaded.priority_formula, loaded.selection) == (
        0.2, 0.3, "standardized", "priority",
    )  # fmt: skip
    np.testing.assert_array_equal(loaded.hand_obs_indices, [0, 3])
    np.testing.assert_array_equal(loaded.priority_values(), buffer.priority_values())
    np.testing.assert_array_equal(
        loaded.selection_probabilities(), buffer.selection_probabilities()
    )
    assert loaded.select(0.5, rng=3).tolist() == buffer.select(0.5, rng=3).tolist()
