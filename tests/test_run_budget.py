"""A run's wall-clock budget and its snapshots count the whole run, across resumes."""

import pytest

from ptl_agents import PTLAgent
from ptl_agents import config as cfg
from ptl_agents.run_callbacks import Snapshots, snapshot_files
from ptl_agents.run_folders import AGENT_FILE, prepare_folder
from ptl_agents.runs import train_run


def _config(**run: object) -> dict:
    config = cfg.resolve("tiny")
    config.update(total_timesteps=10**6, **run)
    return config


def test_a_resumed_run_gets_only_what_is_left_of_its_minutes(tmp_path):
    folder = tmp_path / "run"
    first = train_run("PTL-Baoding-Big-v0", _config(minutes=0.05), folder)
    assert first.training_seconds >= 3.0  # the budget was spent
    spent_steps = first.num_timesteps
    # resumed with the same budget: nothing is left of it (at most the step that stops it)
    again = train_run("PTL-Baoding-Big-v0", _config(minutes=0.05), folder)
    assert again.num_timesteps - spent_steps <= 1
    # a larger budget buys only the difference
    more = train_run("PTL-Baoding-Big-v0", _config(minutes=0.1), folder)
    assert 5.0 <= more.training_seconds <= 9.0
    assert more.num_timesteps > again.num_timesteps


def test_snapshots_are_kept_at_each_multiple_of_their_minutes(tmp_path):
    folder = tmp_path / "run"
    agent = train_run("PTL-Baoding-Big-v0", _config(minutes=0.1, snapshot_minutes=0.02), folder)
    found = snapshot_files(folder)
    minutes = [m for m, _ in found]
    assert minutes == sorted(set(minutes)) and len(minutes) >= 2
    assert all(m > 0 and round(m / 0.02, 6).is_integer() for m in minutes)
    # each snapshot is an agent of the run at that time, the last no later than the end
    last = PTLAgent.load(found[-1][1], device="cpu")
    assert last.training_seconds <= agent.training_seconds
    assert last.num_timesteps <= PTLAgent.load(folder / AGENT_FILE).num_timesteps
    with pytest.raises(ValueError, match="snapshot minutes must be > 0"):
        Snapshots(folder, 0)


def test_overwrite_removes_the_old_runs_snapshots_and_their_evaluations(tmp_path):
    folder = tmp_path / "run"
    snapshots = folder / "snapshots"
    snapshots.mkdir(parents=True)
    for name in ("min10.zip", "min10.eval-2000x20.json", "notes.txt"):
        (snapshots / name).write_text("of the old run" if name != "notes.txt" else "mine")
    prepare_folder(folder, {"command": "train", **_config()}, overwrite=True)
    # else the new run would keep no snapshot where the old one has its own
    assert snapshot_files(folder) == []
    assert sorted(p.name for p in snapshots.iterdir()) == ["notes.txt"]  # the user's stays
    (snapshots / "notes.txt").unlink()
    prepare_folder(folder, {"command": "train", **_config()}, overwrite=True)
    assert not snapshots.exists()
