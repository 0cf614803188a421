"""benchmarks/frontier.py: runs and evaluation tables matched by env steps, seed means."""

from __future__ import annotations

import csv
import json
import pathlib
import types

import pytest
from conftest import load_benchmark

HEADER = ("| row | seeds | episodes | reward | mean_final_score | drop_free_fraction | "
          "rotation_progress | datapoints |\n|---|---|---|---|---|---|---|---|\n")  # fmt: skip
HOLD_POSE = "| hold pose (zero action) | 1 | 20 | -58.5 | -0.139 | 1.000 | 0.00 | 0.0 |\n"


@pytest.fixture(scope="module")
def frontier() -> types.ModuleType:
    """The script as a module (benchmarks/ is no package)."""
    return load_benchmark("frontier")


def write_run(folder: pathlib.Path, row: str, seed: int, finals: list[tuple[float, int, float]]):
    """A points.json whose points are (training minutes, env steps, drop-free)."""
    path = folder / f"seed{seed}" / row / f"seed{seed}" / "points.json"
    path.parent.mkdir(parents=True)
    points = [
        {"row": row, "seed": seed, "training_minutes": minutes, "env_steps": steps,
         "drop_free_fraction": drop_free, "rotation_progress": 0.1 * (seed + 1),
         "reward": -30.0 - seed, "mean_final_score": -0.05}
        for minutes, steps, drop_free in finals
    ]  # fmt: skip
    path.write_text(json.dumps({"settings": {}, "points": points}))


def write_table(folder: pathlib.Path, name: str, steps: int, drop_free: float, rotation: float):
    (folder / "evaluate").mkdir(exist_ok=True)
    line = f"| {name} | 1 | 20 | -40.0 | -0.060 | {drop_free} | {rotation} | {steps}.0 |\n"
    (folder / "evaluate" / f"{name}.md").write_text(HEADER + line + HOLD_POSE)


def test_tables_are_matched_to_their_runs_and_averaged_over_all_seeds(frontier, tmp_path):
    write_run(tmp_path, "lever", 0, [(120.0, 1000, 0.9), (40.0, 300, 0.5)])
    write_run(tmp_path, "lever", 1, [(40.0, 400, 0.6), (121.0, 1100, 1.0)])
    write_table(tmp_path, "seed0_kappa15", 1000, 0.8, 0.3)
    write_table(tmp_path, "seed1_kappa15", 1100, 0.7, 0.5)
    write_table(tmp_path, "seed0_heldout", 1000, 0.95, 0.2)  # one seed only: no mean
    points = frontier.collect([tmp_path])
    by_key = {(p.seed, p.planning): p for p in points}
    assert sorted(by_key) == [(0, "evaluation"), (0, "heldout"), (0, "kappa15"),
                              (1, "evaluation"), (1, "kappa15")]  # fmt: skip
    # the last point by training minutes, whatever its place in the file
    assert by_key[0, "evaluation"].env_steps == 1000
    assert by_key[1, "evaluation"].drop_free_fraction == 1.0
    assert by_key[1, "kappa15"].row == "lever" and by_key[1, "kappa15"].rotation_progress == 0.5
    means = {m["planning"]: m for m in frontier.seed_means(points)}
    assert sorted(means) == ["evaluation", "kappa15"]
    assert means["kappa15"]["drop_free_fraction"] == pytest.approx(0.75)
    assert means["kappa15"]["rotation_progress"] == pytest.approx(0.4)
    assert means["evaluation"]["env_steps"] == pytest.approx(1050)

    frontier.write_outputs(points, tmp_path / "out")
    with open(tmp_path / "out" / "frontier.csv", newline="") as handle:
        assert len(list(csv.DictReader(handle))) == 5
    table = (tmp_path / "out" / "frontier.md").read_text()
    assert "| `lever` | kappa15 | 2 | 1,050 |" in table and "heldout" not in table
    assert (tmp_path / "out" / "frontier.png").stat().st_size > 0


def test_a_table_without_its_run_is_refused(frontier, tmp_path):
    write_run(tmp_path, "lever", 0, [(120.0, 1000, 0.9)])
    write_table(tmp_path, "seed0_kappa15", 999, 0.8, 0.3)
    with pytest.raises(ValueError, match="no run .* has 999 env steps"):
        frontier.collect([tmp_path])
    with pytest.raises(FileNotFoundError, match="is not a results folder"):
        frontier.collect([tmp_path / "missing"])


def test_planning_names_drop_the_seed_or_the_row(frontier):
    assert frontier.planning_name("seed1_kappa15_drop_risk_0.5", "x") == "kappa15_drop_risk_0.5"
    assert frontier.planning_name("training_n_200_as_trained", "training_n_200") == "as_trained"
    assert frontier.planning_name("preset_heldout", "training_n_200") == "preset_heldout"
