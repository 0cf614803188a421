"""TrajectoryReplayBuffer: boundaries, summaries, removal, overwriting, save/load."""

import json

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


@pytest.mark.parametrize("n_envs", [1, 2])
def test_transitions_give_each_step_its_index_in_the_trajectory_across_the_wrap(n_envs):
    buffer = TrajectoryReplayBuffer(25, OBS, ACT, device="cpu", n_envs=n_envs)
    for length in (10, 10, 9):  # the third trajectory wraps round the ring
        add_trajectory(buffer, length)
    add_trajectory(buffer, 3, truncate=False)  # and one left open
    data = buffer.transitions()
    assert buffer.full  # the ring wrapped: rows 20-28 of the third are 20-24, 0-3
    wrapped = data["step"][data["obs"][:, 0] == 2 * n_envs]  # the third's tag
    assert sorted(wrapped.tolist()) == sorted(list(range(9)) * n_envs)
    np.testing.assert_array_equal(data["step"], data["obs"][:, 1])  # obs[1] = t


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


def _filled_agent_buffer(buffer_class=TrajectoryReplayBuffer):
    from ptl_agents import PTLAgent

    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, buffer_size=2000,
                     model={"ensemble_size": 2, "net_arch": [8]}, fitting={"n_epochs": 1},
                     planner={"horizon": 2, "n_samples": 8},
                     collection={"n_random_rollouts": 2, "random_rollout_length": 5,
                                 "rollouts_per_iteration": 1},
                     replay_buffer_class=buffer_class)  # fmt: skip
    return agent.learn(total_timesteps=40)


@pytest.mark.parametrize("wrapped", [False, True])
def test_plain_array_files_round_trip_without_pickle(tmp_path, wrapped):
    from ptl_agents.buffers import PriorityTrajectoryReplayBuffer

    agent = _filled_agent_buffer(PriorityTrajectoryReplayBuffer)
    buffer = agent.replay_buffer
    if wrapped:  # the circular storage has wrapped: every row is filled
        buffer.buffer_size = buffer.pos = 40
        buffer.full = True
        for name in buffer._STEP_ARRAYS:
            setattr(buffer, name, getattr(buffer, name)[:40].copy())
        buffer.pos = 0
    buffer.remove_trajectories([1])
    agent.save_replay_buffer(tmp_path / "buffer.npz")
    with np.load(tmp_path / "buffer.npz", allow_pickle=False) as data:  # no object arrays
        assert all(data[name].dtype != object for name in data.files)
    loaded = TrajectoryReplayBuffer.load_arrays(
        tmp_path / "buffer.npz", agent.observation_space, agent.action_space
    )
    assert type(loaded) is PriorityTrajectoryReplayBuffer
    assert (loaded.pos, loaded.full, loaded.buffer_size) == (buffer.pos, buffer.full,
                                                             buffer.buffer_size)  # fmt: skip
    for name in buffer._STEP_ARRAYS:
        np.testing.assert_array_equal(getattr(loaded, name), getattr(buffer, name))
    for column, values in buffer._traj.items():  # NaN final scores compare equal here
        np.testing.assert_array_equal(np.asarray(loaded._traj[column]), np.asarray(values))
    assert loaded.origin == buffer.origin
    np.testing.assert_array_equal(loaded._traj_valid, buffer._traj_valid)
    assert loaded.lambda1 == buffer.lambda1 and loaded.selection == buffer.selection
    summaries, expected = loaded.trajectory_summaries(), buffer.trajectory_summaries()
    for key in expected:
        np.testing.assert_array_equal(summaries[key], expected[key])
    # the agent loads it back with no warning; it keeps adding where it stopped
    agent.load_replay_buffer(tmp_path / "buffer.npz")
    agent.learn(total_timesteps=10, reset_num_timesteps=False)


def test_array_files_are_lean_and_pickles_load_with_a_warning(tmp_path):
    agent = _filled_agent_buffer()
    buffer = agent.replay_buffer
    agent.save_replay_buffer(tmp_path / "buffer.npz")
    raw = sum(getattr(buffer, n)[: buffer.pos].nbytes for n in buffer._STEP_ARRAYS)
    size = (tmp_path / "buffer.npz").stat().st_size
    assert size <= 1.2 * raw + 20_000  # the filled rows, a header, the trajectory table
    agent.save_replay_buffer(tmp_path / "buffer.pkl")
    with pytest.warns(UserWarning, match="runs code when loaded"):
        agent.load_replay_buffer(tmp_path / "buffer.pkl")
    assert agent.replay_buffer.pos == buffer.pos


def test_an_array_file_for_other_spaces_or_no_buffer_is_refused(tmp_path):
    import gymnasium as gym

    agent = _filled_agent_buffer()
    agent.save_replay_buffer(tmp_path / "buffer.npz")
    cube = gym.make("PTL-Cube-Big-v0")
    with pytest.raises(ValueError, match=r"observations of shape \(40,\).*\(39,\)"):
        TrajectoryReplayBuffer.load_arrays(tmp_path / "buffer.npz", cube.observation_space,
                                           cube.action_space)  # fmt: skip
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a replay buffer"):
        TrajectoryReplayBuffer.load_arrays(tmp_path / "other.npz", cube.observation_space,
                                           cube.action_space)  # fmt: skip


def test_latest_trajectories_keep_the_newest_whole_ones_that_fit():
    buffer = TrajectoryReplayBuffer(100, OBS, ACT, device="cpu")
    for length in (5, 4, 3, 6):
        add_trajectory(buffer, length)
    subset = buffer.latest_trajectories(10)  # 6 + 3 fit, 6 + 3 + 4 do not
    summaries = subset.trajectory_summaries()
    assert summaries["length"].tolist() == [3, 6]
    assert subset.size() == 9
    # the steps are the originals' (obs[0] tags the trajectory: 2, then 3)
    tags = subset.transitions()["obs"][:, 0]
    assert tags.tolist() == [2.0] * 3 + [3.0] * 6
    assert summaries["mean_final_score"].tolist() == pytest.approx(
        buffer.trajectory_summaries()["mean_final_score"][2:].tolist()
    )
    with pytest.raises(ValueError, match="no whole trajectory fits in 2 steps"):
        buffer.latest_trajectories(2)
    with pytest.raises(ValueError, match="max_steps must be >= 1"):
        buffer.latest_trajectories(0)


def test_a_compact_file_is_smaller_and_loads_within_float16_precision(tmp_path):
    rng = np.random.default_rng(0)
    buffer = TrajectoryReplayBuffer(400, OBS, ACT, device="cpu")
    for _ in range(4):
        for t in range(100):
            obs = rng.normal(size=(1, 3)).astype(np.float32)
            buffer.add(obs, obs + 0.1, rng.uniform(-1, 1, (1, 2)), np.ones(1) * 0.25,
                       np.array([t == 99]), [{"score": -0.1}])  # fmt: skip
    buffer.save_arrays(tmp_path / "full.npz")
    buffer.save_arrays(tmp_path / "compact.npz", compact=True)
    assert (tmp_path / "compact.npz").stat().st_size < 0.75 * (tmp_path / "full.npz").stat().st_size
    loaded = TrajectoryReplayBuffer.load_arrays(tmp_path / "compact.npz", OBS, ACT, "cpu")
    assert loaded.observations.dtype == np.float32 and loaded.actions.dtype == np.float32
    np.testing.assert_allclose(loaded.observations, buffer.observations, rtol=1e-3, atol=1e-4)
    assert not np.array_equal(loaded.observations, buffer.observations)  # it was float16
    np.testing.assert_array_equal(loaded.rewards, buffer.rewards)  # rewards stay exact
    assert loaded.trajectory_summaries()["length"].tolist() == [100] * 4


def _chained_trajectories(n_envs, lengths, rows=None, seed=0):
    """A buffer of ``rows`` steps per env (default: all, unwrapped) whose steps chain as
    an env's do: each next observation is the next step's, except at a trajectory's end."""
    rng = np.random.default_rng(seed)
    rows = sum(lengths) + 1 if rows is None else rows
    buffer = TrajectoryReplayBuffer(rows * n_envs, OBS, ACT, device="cpu", n_envs=n_envs)
    obs = rng.normal(size=(n_envs, 3)).astype(np.float32)
    for length in lengths:
        for t in range(length):
            next_obs = rng.normal(size=(n_envs, 3)).astype(np.float32)
            last = t == length - 1
            buffer.add(obs, next_obs, rng.uniform(-1, 1, (n_envs, 2)), np.ones(n_envs),
                       np.full(n_envs, last), [{"score": 0.0}] * n_envs)  # fmt: skip
            obs = rng.normal(size=(n_envs, 3)).astype(np.float32) if last else next_obs
    return buffer


@pytest.mark.parametrize(("n_envs", "wrapped"), [(1, False), (2, False), (2, True)])
def test_a_compact_file_keeps_only_the_next_observations_no_later_row_repeats(
    tmp_path, n_envs, wrapped
):
    lengths = (30, 25, 45)
    # wrapped: 100 steps in 80 rows, so rows 0-19 hold steps 80-99 and the last row
    # (step 79) is followed in storage by nothing, in time by row 0
    buffer = _chained_trajectories(n_envs, lengths, rows=80 if wrapped else None)
    assert buffer.full == wrapped
    buffer.save_arrays(tmp_path / "compact.npz", compact=True)
    with np.load(tmp_path / "compact.npz") as data:
        assert "array/next_observations" not in data.files
        # per env: each trajectory's end, and the last row if it is not one
        n_kept = len(data["next_observations/rows"])
    assert n_kept == n_envs * (len(lengths) + (1 if wrapped else 0))
    loaded = TrajectoryReplayBuffer.load_arrays(tmp_path / "compact.npz", OBS, ACT, "cpu")
    expected = buffer.next_observations.astype(np.float16).astype(np.float32)
    np.testing.assert_array_equal(loaded.next_observations, expected)
    assert loaded.next_observations.dtype == np.float32
    np.testing.assert_array_equal(
        loaded.observations, buffer.observations.astype(np.float16).astype(np.float32)
    )


def test_a_file_of_the_first_format_still_loads(tmp_path):
    buffer = _chained_trajectories(1, (10, 12))
    buffer.save_arrays(tmp_path / "buffer.npz")
    with np.load(tmp_path / "buffer.npz") as data:
        arrays = {name: data[name] for name in data.files}
    header = json.loads(bytes(arrays["__header__"]).decode())
    header["format"] = "ptl_agents.TrajectoryReplayBuffer/npz-1"
    arrays["__header__"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(tmp_path / "first.npz", **arrays)
    loaded = TrajectoryReplayBuffer.load_arrays(tmp_path / "first.npz", OBS, ACT, "cpu")
    np.testing.assert_array_equal(loaded.next_observations, buffer.next_observations)
    header["format"] = "ptl_agents.TrajectoryReplayBuffer/npz-0"
    arrays["__header__"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(tmp_path / "unknown.npz", **arrays)
    with pytest.raises(ValueError, match="npz-0.*this version reads.*npz-1.*npz-2"):
        TrajectoryReplayBuffer.load_arrays(tmp_path / "unknown.npz", OBS, ACT, "cpu")
