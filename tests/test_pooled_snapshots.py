"""benchmarks/pooled_snapshots.py in seconds: two seeds' snapshots merged, scored, reported."""

from __future__ import annotations

import json

import pytest
from conftest import load_benchmark
from test_agent import TINY

from ptl_agents import PTLAgent
from ptl_agents.competence import HELD_OUT_COMPETENCE, is_competent, task_of

CUBE = "PTL-Cube-Big-v0"


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("pooled_snapshots")


def test_the_cube_bar_needs_the_goal_and_the_balls_bar_the_rotation():
    hold = {"reward": -1000.0}
    kept_and_turned = {"reward": -500.0, "drop_free_fraction": 0.9, "success_rate_score": 0.5,
                       "rotation_progress": 0.0}  # fmt: skip
    assert is_competent(kept_and_turned, hold, CUBE)
    assert not is_competent({**kept_and_turned, "success_rate_score": 0.45}, hold, CUBE)
    assert not is_competent({**kept_and_turned, "reward": -1000.0}, hold, CUBE)  # not above
    assert not is_competent(kept_and_turned, hold, "PTL-Baoding-Big-v0")  # no rotation
    assert is_competent({**kept_and_turned, "rotation_progress": 0.5}, hold, "PTL-Baoding-Big-v0")
    with pytest.raises(ValueError, match="neither"):
        task_of("CartPole-v1")


def test_pooled_snapshots_are_merged_scored_and_reported(bench, tmp_path, monkeypatch):
    folder = tmp_path / "run"
    # each seed's snapshots as the Snapshots callback names them, written after a fixed
    # number of steps rather than at wall-clock marks (which two loaded runs reach at
    # different minutes), so both seeds have every minute
    for seed in (0, 1):
        agent = PTLAgent("MPCPolicy", CUBE, seed=seed, **TINY)
        for minute in (1, 2):
            agent.learn(total_timesteps=20, reset_num_timesteps=False)
            agent.save(folder / f"seed{seed}" / "snapshots" / f"min{minute}.zip")
    (folder / "seed2").mkdir()  # a folder without snapshots is no seed
    minutes = bench._minutes(folder)
    assert sorted(minutes) == [1.0, 2.0]
    assert minutes and all(len(paths) == 2 for paths in minutes.values())
    first = f"{min(minutes):g}"
    bench.main(["evaluate", str(folder), "--env", CUBE, "--episodes", "1", "--single"])
    done = json.loads((folder / "pooled-evaluations-2000-part0of1.json").read_text())
    assert {f"pooled/{first}/2000/1", f"seed0/{first}/2000/1", "hold pose/2000/1"} <= set(done)
    hold = done.pop("hold pose/2000/1")
    assert "competent" not in hold and len(done) == 3 * len(minutes)  # pooled and each seed
    for key, row in done.items():  # the cube's bar: drop-free, the goal, above the hold pose
        expected = (row["drop_free_fraction"] >= 0.8 and row["success_rate_score"] >= 0.5
                    and row["reward"] > hold["reward"])  # fmt: skip
        assert row["competent"] is expected, (key, row, hold)
    # a bar every point clears (any drop-free fraction, and a hold pose below any
    # reward): each point is competent then, so the verdict is seen both ways
    monkeypatch.setitem(HELD_OUT_COMPETENCE, "cube", {"drop_free_fraction": 0.0})
    (folder / "pooled-evaluations-2001-part0of1.json").write_text(
        json.dumps({"hold pose/2001/1": {**hold, "reward": -1e12}})
    )  # fmt: skip
    bench.main(["evaluate", str(folder), "--env", CUBE, "--episodes", "1", "--eval-seed", "2001"])
    lenient = json.loads((folder / "pooled-evaluations-2001-part0of1.json").read_text())
    assert [row["competent"] for key, row in lenient.items() if not key.startswith("hold")] == [
        True
    ] * len(minutes)  # fmt: skip
    bench.main(["report", str(folder), "--env", CUBE])
    table = (folder / "pooled-results.md").read_text()
    assert f"| pooled | 2000 (1) | {first} |" in table and "| hold pose |" in table
    pooled = done[f"pooled/{first}/2000/1"]
    assert f"{pooled['drop_free_fraction']:.2f} | {pooled['competent']} |" in table
    assert (folder / "pooled-curves.png").stat().st_size > 0
