"""TrajectoryReplayBuffer: boundaries, summaries, removal, overwriting, save/load."""

import numpy as np
import pytest
from gymnasium import spaces

from ptl_agents.buffers import TrajectoryReplayBuffer

OBS = spaces.Box(-np.inf, np.inf, (3,), np.float32)
ACT = spaces.Box(-1, 1, (2,), np.float32)


def add_trajectory(buffer, length, reward=1.0, score0=0.0, truncate=True, env_index=None):
    """Add one trajectory per env (n_envs columns step together); obs[0] = trajectory tag."""
    n = buffer.n_envs
    tag = float(buffer.n_trajectories)
    for t in range(length):
        obs = np.full((n, 3), tag, np.float32)
        obs[:, 1] = t
        obs[:, 2] = np.arange(n)  # the env column
        last = t == length - 1
        infos = [{"score": score0 + t, **({"TimeLimit.truncated": True} if last and truncate
                                          else {})} for _ in range(n)]  # fmt: skip
        buffer.add(obs, obs + 0.5, np.zeros((n, 2)), np.full(n, reward), np.full(n, last), infos)


def test_trajectories_are_summarized_in_insertion_order():
    buffer = TrajectoryReplayBuffer(100, OBS, ACT, device="cpu")
    add_trajectory(buffer, 3, reward=-1.0, score0=10.0)
    buffer.origin = "source"
    add_trajectory(buffer, 8, reward=2.0, score0=0.0, truncate=False)
    add_trajectory(buffer, 2, reward=0.5)  # still tagged source
    s = buffer.trajectory_summaries()
    assert s["id"].tolist() == [0, 1, 2]
    assert s["length"].tolist() == [3, 8, 2]
    assert s["total_reward"].tolist() == [-3.0, 16.0, 1.0]
    # mean of the scores of the last 5 steps (or fewer)
    assert s["mean_final_score"].tolist() == pytest.approx([11.0, 5.0, 0.5])
    assert s["origin"].tolist() == ["target", "source", "source"]
    assert s["complete"].all()
    # a time-limit end is not a termination in what is sampled; a real end is
    data = buffer.transitions()
    done_of = {tid: data["done"][data["trajectory"] == tid][-1] for tid in (0, 1, 2)}
    assert done_of == {0: 0.0, 1: 1.0, 2: 0.0}


def test_open_trajectory_is_summarized_and_closed_on_request():
    buffer = TrajectoryReplayBuffer(100, OBS, ACT, device="cpu")
    obs = np.zeros((1, 3), np.float32)
    for t in range(4):
        buffer.add(obs, obs, np.zeros((1, 2)), np.ones(1), np.zeros(1), [{"score": t}])
    s = buffer.trajectory_summaries()
    assert s["length"].tolist() == [4] and not s["complete"][0]
    assert s["mean_final_score"][0] == pytest.approx(1.5)
    buffer.end_open_trajectories()
    buffer.add(obs, obs, np.zeros((1, 2)), np.ones(1), np.zeros(1), [{"score": 0}])
    assert buffer.trajectory_summaries()["length"].tolist() == [4, 1]


def test_removed_trajectories_are_never_sampled():
    buffer = TrajectoryReplayBuffer(200, OBS, ACT, device="cpu", n_envs=2)
    for _ in range(5):
        add_trajectory(buffer, 10)
    ids = buffer.trajectory_summaries()["id"]
    assert len(ids) == 10  # five per env column
    removed = ids[[0, 3, 4, 9]]
    buffer.remove_trajectories(removed)
    assert buffer.trajectory_summaries()["id"].tolist() == sorted(set(ids) - set(removed))
    data = buffer.transitions()
    assert len(data["obs"]) == 60 and buffer.n_valid_steps() == 60
    assert not set(data["trajectory"].tolist()) & set(removed.tolist())
    np.random.seed(0)
    batch = buffer.sample(5000)
    # obs[0] tags a pair of trajectories started together: ids tag (env 0) and tag + 1 (env 1)
    tags = batch.observations[:, 0].numpy().astype(int)
    envs = (batch.next_observations[:, 2] - 0.5).numpy().astype(int)  # see add_trajectory
    sampled_ids = set((tags + envs).tolist())
    assert sampled_ids == set(ids.tolist()) - set(removed.tolist())
    with pytest.raises(ValueError, match="unknown trajectory ids"):
        buffer.remove_trajectories([99])


def test_half_overwritten_trajectories_are_dropped():
    buffer = TrajectoryReplayBuffer(25, OBS, ACT, device="cpu")
    for _ in range(3):
        add_trajectory(buffer, 10)  # the third wraps over the start of the first
    s = buffer.trajectory_summaries()
    assert s["id"].tolist() == [1, 2]
    data = buffer.transitions()
    assert set(data["trajectory"].tolist()) == {1, 2} and len(data["obs"]) == 20
    np.random.seed(0)
    sampled = buffer.sample(2000).observations[:, 0].numpy()
    assert set(np.unique(sampled).tolist()) == {1.0, 2.0}


def test_round_trips_through_pickle(tmp_path):
    from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl

    buffer = TrajectoryReplayBuffer(50, OBS, ACT, device="cpu")
    add_trajectory(buffer, 4)
    add_trajectory(buffer, 6)
    buffer.remove_trajectories([0])
    save_to_pkl(tmp_path / "buffer.pkl", buffer)
    loaded = load_from_pkl(tmp_path / "buffer.pkl")
    assert isinstance(loaded, TrajectoryReplayBuffer)
    for key, value in buffer.trajectory_summaries().items():
        np.testing.assert_array_equal(loaded.trajectory_summaries()[key], value)
    assert loaded.n_valid_steps() == 6


@pytest.mark.parametrize("capacity, n_steps", [(5000, 0), (5000, 10), (100, 120)])
def test_pickle_holds_only_the_filled_rows_and_restores_the_capacity(capacity, n_steps):
    import pickle

    buffer = TrajectoryReplayBuffer(capacity, OBS, ACT, device="cpu", n_envs=2)
    for _ in range(n_steps // 10):
        add_trajectory(buffer, 10)
    data = pickle.dumps(buffer)
    whole = pickle.dumps(vars(buffer))  # every preallocated row, as before
    if not buffer.full:  # 10 of 5,000 rows: the pickle is a small share of the whole
        assert len(data) < len(whole) / 20
    loaded = pickle.loads(data)
    for name in ("observations", "next_observations", "actions", "rewards", "dones",
                 "timeouts", "step_trajectory", "scores"):  # fmt: skip
        np.testing.assert_array_equal(getattr(loaded, name), getattr(buffer, name), err_msg=name)
    assert (loaded.pos, loaded.full) == (buffer.pos, buffer.full)
    add_trajectory(loaded, 10)  # the restored buffer keeps filling as the original would
    add_trajectory(buffer, 10)
    np.testing.assert_array_equal(loaded.observations, buffer.observations)
    assert loaded.n_valid_steps() == buffer.n_valid_steps()


def test_rejects_memory_optimization_and_empty_sampling():
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        TrajectoryReplayBuffer(10, OBS, ACT, optimize_memory_usage=True)
    with pytest.raises(ValueError, match="no valid steps"):
        TrajectoryReplayBuffer(10, OBS, ACT, device="cpu").sample(4)
