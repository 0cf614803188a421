"""benchmarks/transfer_to_competence.py's scoring in seconds: snapshots and extra agents
scored side by side, each score kept beside a file of the output, the table and curves."""

from __future__ import annotations

import json

import pytest
from conftest import load_benchmark

from ptl_agents import PTLAgent

CUBE_SMALL = "PTL-Cube-Small-v0"
TINY = dict(batch_size=16, model={"ensemble_size": 2, "net_arch": [8]}, fitting={"n_epochs": 1},
            planner={"horizon": 2, "n_samples": 8},
            collection={"n_random_rollouts": 1, "random_rollout_length": 5,
                        "rollouts_per_iteration": 1}, device="cpu")  # fmt: skip


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("transfer_to_competence")


def test_snapshots_and_extras_are_scored_once_and_reported(bench, tmp_path):
    out = tmp_path / "ttc"
    agent = PTLAgent("MPCPolicy", CUBE_SMALL, seed=0, **TINY).learn(total_timesteps=12)
    for row, minutes in (("ptl", 10), ("ptl", 20), ("scratch", 10)):
        agent.save(out / row / "seed1" / "snapshots" / f"min{minutes}.zip")
    source = tmp_path / "shipped" / "agent.zip"  # a file outside the output, as a package's
    agent.save(source)
    common = ["--output", str(out), "--target", CUBE_SMALL, "--episodes", "1"]
    bench.main(["evaluate", *common, "--workers", "1", "--extra", f"zero-shot={source}"])
    assert sorted(p.name for p in source.parent.iterdir()) == ["agent.zip"]  # nothing beside it
    scored = sorted(out.rglob("*.eval-2000x1.json"))
    assert len(scored) == 4  # three snapshots and the extra's copy
    stamps = {p: p.stat().st_mtime_ns for p in scored}
    bench.main(["evaluate", *common, "--extra", f"zero-shot={source}"])
    bench.main(["report", *common])
    assert {p: p.stat().st_mtime_ns for p in scored} == stamps  # read back, not scored again
    table = (out / "results.md").read_text()
    row = json.loads((out / "ptl" / "seed1" / "snapshots" / "min20.eval-2000x1.json").read_text())
    assert f"| ptl | 1 | 20 | {row['datapoints']:,.0f} | {row['reward']:.1f} |" in table
    # one snapshot can never be lastingly competent: that needs the next one too
    assert "| scratch | 0/1 | n/a | n/a | seed 1: not reached |" in table
    extra = json.loads(next((out / "extras").glob("*.eval-2000x1.json")).read_text())
    assert f"| zero-shot | {extra['reward']:.1f} |" in table
    assert (out / "curves.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="LABEL=AGENT"):
        bench.main(["evaluate", *common, "--extra", "no-agent"])


def test_a_rows_two_seeds_are_also_scored_pooled_as_the_tables_score_them(bench, tmp_path):
    out = tmp_path / "ttc"
    for seed in (1, 2):
        agent = PTLAgent("MPCPolicy", CUBE_SMALL, seed=seed, **TINY).learn(total_timesteps=12)
        for minutes in (10, 20, 30):
            agent.save(out / "scratch" / f"seed{seed}" / "snapshots" / f"min{minutes}.zip")
    common = ["--output", str(out), "--target", CUBE_SMALL, "--episodes", "1"]
    bench.main(["evaluate", *common, "--workers", "1", "--pooled-every", "0"])
    assert not (out / "pooled").exists()
    with pytest.raises(SystemExit):  # argparse's refusal: 0 is "not pooled", no less
        bench.main(["evaluate", *common, "--pooled-every", "-1"])
    bench.main(["evaluate", *common, "--workers", "1"])
    pooled = out / "pooled" / "scratch" / "seed1+2" / "snapshots"
    assert sorted(p.name for p in pooled.glob("*.zip")) == ["min20.zip"]  # every 2nd minute
    merged = PTLAgent.load(pooled / "min20.zip", device="cpu")
    assert merged.policy.dynamics.ensemble_size == 4
    bench.main(["report", *common])
    row = json.loads((pooled / "min20.eval-2000x1.json").read_text())
    line = f"| scratch, pooled | 1+2 | 20 | {row['datapoints']:,.0f} | {row['reward']:.1f} |"
    assert line in (out / "results.md").read_text()


def test_the_rows_are_built_on_a_shipped_sources_first_run_unless_told_otherwise(bench):
    assert bench.source_members("baoding-big", "") == [0, 1, 2]
    assert bench.source_members("cube-big", "") == [0, 1, 2]
    assert bench.source_members("runs/seed6.zip", "") is None  # a path: all its members
    assert bench.source_members("baoding-big", "all") is None
    assert bench.source_members("baoding-big", "3,4,5") == [3, 4, 5]
