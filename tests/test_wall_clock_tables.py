"""A table under a wall-clock preset: rows train for minutes, keep snapshots, and are
judged afterwards by the snapshots on held-out episodes (time to competence)."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
import yaml
from conftest import tiny_source

from ptl_agents import PTLAgent, tables
from ptl_agents import config as cfg
from ptl_agents import experiments as ex
from ptl_agents.competence import lasting_competence
from ptl_agents.presets import TINY
from ptl_agents.snapshot_evaluation import competence_summary, minutes_to_score


def tiny_competence_config(folder: pathlib.Path, minutes: float) -> dict:
    """The competence preset with tiny networks and planners, ``minutes`` a row and a
    snapshot every 0.6 s (its YAML written into ``folder``)."""
    tiny = folder / "tiny.yaml"
    tiny.write_text(yaml.safe_dump({**TINY, "evaluation_planner": None,
                                    "collection": {**TINY["collection"], "action_noise": 0.0,
                                                   "pre_drop_restarts": 0}}))  # fmt: skip
    return cfg.resolve("cpu_competence", tiny, ["eval_episodes=1", f"minutes={minutes}",
                                                "snapshot_minutes=0.01"])  # fmt: skip


def test_competence_lasts_only_when_the_next_snapshot_is_competent_too():
    assert lasting_competence([(10, False), (20, True), (30, True), (40, False)]) == 20
    assert lasting_competence([(30, True), (10, True), (20, False)]) is None  # order by minutes
    assert lasting_competence([(10, True), (20, False), (30, True)]) is None  # last only
    assert lasting_competence([]) is None


def _decided_by_refining(minutes, competent):
    """What scoring every 2nd minute, then :func:`minutes_to_score`'s until it is empty,
    finds, and how many minutes it scored."""
    known = {m: competent[m] for m in minutes[1::2]}
    while needed := minutes_to_score(minutes, known):
        known.update({m: competent[m] for m in needed})
    return lasting_competence(list(known.items())), len(known)


def test_a_coarse_scoring_refined_where_it_matters_finds_every_minutes_answer():
    minutes = [10.0 * k for k in range(1, 13)]
    # the pooled seeds 1+2 of 2026-12-24 (scored at 20, 40, ... and by hand at 50 and 70
    # for PTL, 70 and 90 for scratch)
    scratch = dict(zip(minutes, [False] * 6 + [True] * 6, strict=True))
    ptl = dict(zip(minutes, [False] * 5 + [True] * 7, strict=True))
    assert _decided_by_refining(minutes, scratch) == (70.0, 7)
    assert _decided_by_refining(minutes, ptl) == (60.0, 8)
    # every pattern of 8 snapshots: the answer of scoring all of them, at most all scored
    eight = minutes[:8]
    for bits in range(2**8):
        competent = {m: bool(bits >> k & 1) for k, m in enumerate(eight)}
        found, scored = _decided_by_refining(eight, competent)
        assert found == lasting_competence(list(competent.items())), competent
        assert scored <= 8
    assert minutes_to_score(eight, {}) == [10.0, 20.0]
    assert minutes_to_score(eight, {20.0: False, 40.0: True}) == [30.0]
    assert minutes_to_score(eight, {20.0: np.False_, 40.0: np.True_}) == [30.0]
    assert minutes_to_score(eight, {m: False for m in eight[1::2]}) == []  # never: decided


def test_the_summary_gives_each_seeds_minutes_and_steps_and_the_mean():
    def point(row, seed, minutes, competent, steps):
        return {"row": row, "seed": seed, "minutes": minutes, "competent": competent,
                "datapoints": steps}  # fmt: skip

    evaluated = {"points": [
        point("ptl", 0, 10, True, 100), point("ptl", 0, 20, True, 200),
        point("ptl", 1, 10, False, 100), point("ptl", 1, 20, True, 200),
        point("ptl", 1, 30, True, 300), point("scratch", 0, 10, True, 100),
    ]}  # fmt: skip
    ptl, scratch = competence_summary(evaluated, ["ptl", "scratch"])
    assert [r["minutes"] for r in ptl["per_seed"]] == [10, 20]
    assert (ptl["competent_seeds"], ptl["minutes"], ptl["steps"]) == (2, 15, 150)
    assert (scratch["competent_seeds"], scratch["minutes"]) == (0, None)


def test_a_wall_clock_table_scores_every_snapshot_and_resumes_without_rescoring(tmp_path):
    source = tiny_source(tmp_path)
    # 3 s a row, a snapshot every 0.6 s, each scored on the protocol's 20 held-out episodes
    config = tiny_competence_config(tmp_path, 0.05)
    out = tmp_path / "tables"
    ex.run_experiment("table1", config, out, seeds=1, workers=2, rows=[0, 5], use_ray=False,
                      source=source, log=lambda _: None)  # fmt: skip
    cells = out / "cells" / "PTL-Baoding-Small-v0"
    assert sorted(p.name for p in cells.iterdir()) == ["ptl-priority-wallclock",
                                                       "scratch-none-wallclock"]  # fmt: skip
    scored = sorted(cells.glob("*/seed0/snapshots/min*.eval-2000x20.json"))
    snapshots = sorted(cells.glob("*/seed0/snapshots/min*.zip"))
    assert len(scored) == len(snapshots) >= 4  # every snapshot of both rows
    for cell in cells.iterdir():  # the run stopped by its minutes, not its steps
        trained = PTLAgent.load(cell / "seed0" / "agent.zip")
        assert 0.05 * 60 <= trained.training_seconds < 0.05 * 60 + 30
    result = json.loads((out / "table1-competence.json").read_text())
    assert [e["row"] for e in result["summary"]] == ["scratch", "ptl"]
    assert len(result["points"]) == len(snapshots)
    assert all(isinstance(p["competent"], bool) for p in result["points"])
    assert "every row 0.05 wall minutes" in (out / "table1.md").read_text()
    report = (out / "table1-competence.md").read_text()
    assert "| hold pose |" in report and "| ptl | 0 |" in report
    assert (out / "table1-competence.png").stat().st_size > 0
    # a resumed table reads the kept evaluations back: nothing is scored again
    stamps = {p: p.stat().st_mtime_ns for p in scored}
    ex.run_experiment("table1", config, out, seeds=1, workers=2, rows=[0, 5], use_ray=False,
                      source=source, log=lambda _: None)  # fmt: skip
    assert {p: p.stat().st_mtime_ns for p in scored} == stamps


def test_the_competence_preset_is_the_float32_source_recipe_from_the_shipped_source():
    resolved = cfg.resolve("cpu_competence")
    assert {k: v for k, v in resolved.items() if k != "preset"} == {
        k: v for k, v in cfg.resolve("cpu_float32").items() if k != "preset"
    } | {"total_timesteps": resolved["total_timesteps"]}
    assert tables.wall_clock(resolved)["minutes"] == 120
    assert tables.wall_clock({**resolved, "minutes": 30})["minutes"] == 30  # a config's own
    assert tables.wall_clock(cfg.resolve("cpu_float32")) is None
    from ptl_agents.cells import source_for

    assert source_for(tables.EXPERIMENTS["table1"], resolved) == "baoding-big"


def test_the_cube_competence_preset_is_the_cube_recipe_from_the_shipped_cube_source():
    resolved = cfg.resolve("cpu_cube_competence")
    assert {k: v for k, v in resolved.items() if k != "preset"} == {
        k: v for k, v in cfg.resolve("cpu_cube").items() if k != "preset"
    } | {"total_timesteps": resolved["total_timesteps"]}
    assert resolved["planner"]["kwargs"]["sigma"] == 0.15
    assert tables.wall_clock(resolved) == tables.wall_clock(cfg.resolve("cpu_competence"))
    from ptl_agents.cells import source_for

    assert source_for(tables.EXPERIMENTS["table3"], resolved) == "cube-big"


@pytest.mark.parametrize(("preset", "table", "advice"), [
    ("cpu_competence", "table3", "cpu_cube_competence"),
    ("cpu_cube_competence", "table1", "cpu_competence"),
])  # fmt: skip
def test_a_wall_clock_recipe_is_refused_on_the_other_tasks_table(tmp_path, preset, table, advice):
    with pytest.raises(ValueError, match=f"use --preset {advice}"):
        ex.run_experiment(table, cfg.resolve(preset), tmp_path / "out", log=lambda _: None)
    assert not (tmp_path / "out").exists()


def test_a_finished_wall_clock_cell_asked_for_more_minutes_trains_on(tmp_path):
    from ptl_agents.cells import DONE_FILE, cell_finished, cell_folder, run_cell

    source = tiny_source(tmp_path)

    def config(minutes: float) -> dict:
        return tiny_competence_config(tmp_path, minutes)

    experiment = tables.EXPERIMENTS["table1"]
    folder = cell_folder(tmp_path, experiment, experiment.rows[0], 0, "cpu_competence")
    run_cell("table1", 0, 0, config(0.02), str(tmp_path), str(source))
    first = PTLAgent.load(folder / "agent.zip").training_seconds
    assert cell_finished(folder, config(0.02)) and not cell_finished(folder, config(0.04))
    run_cell("table1", 0, 0, config(0.04), str(tmp_path), str(source))
    trained = PTLAgent.load(folder / "agent.zip").training_seconds
    assert first < 0.04 * 60 <= trained  # continued to the new minutes, not read back
    assert json.loads((folder / DONE_FILE).read_text())["minutes"] == 0.04
    assert cell_finished(folder, config(0.04))


def test_iterations_are_refused_under_the_wall_clock_preset(tmp_path):
    config = cfg.resolve("cpu_competence")
    with pytest.raises(ValueError, match="trains every row for wall minutes"):
        ex.run_experiment("table1", config, tmp_path / "out", iterations=3, log=lambda _: None)
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_two_seeds_of_a_row_are_also_merged_in_pairs_and_scored_as_a_pooled_row(
    tmp_path, monkeypatch
):
    from ptl_agents import snapshot_evaluation

    source = tiny_source(tmp_path)
    config = tiny_competence_config(tmp_path, 0.05)
    out = tmp_path / "tables"
    ex.run_experiment("table1", config, out, seeds=2, workers=2, rows=[0], use_ray=False,
                      source=source, log=lambda _: None)  # fmt: skip
    cell = out / "cells" / "PTL-Baoding-Small-v0" / "scratch-none-wallclock"
    common = sorted({p.name for p in (cell / "seed0" / "snapshots").glob("min*.zip")}
                    & {p.name for p in (cell / "seed1" / "snapshots").glob("min*.zip")},
                    key=lambda name: float(name[3:-4]))  # fmt: skip
    pooled = out / "pooled" / "scratch" / "seed0+1" / "snapshots"
    merged = sorted(pooled.glob("min*.zip"), key=lambda p: float(p.name[3:-4]))
    assert len(common) >= 2
    assert [p.name for p in merged] == common[1::2]  # every second shared minute
    for path in merged:  # both seeds' members, and the data behind both
        agent = PTLAgent.load(path, device="cpu")
        seeds = [PTLAgent.load(cell / f"seed{s}" / "snapshots" / path.name, device="cpu")
                 for s in (0, 1)]  # fmt: skip
        assert agent.policy.dynamics.ensemble_size == sum(
            s.policy.dynamics.ensemble_size for s in seeds
        )
        assert agent.num_timesteps == sum(s.num_timesteps for s in seeds)
    result = json.loads((out / "table1-competence.json").read_text())
    assert [e["row"] for e in result["summary"]] == ["scratch", "scratch, pooled"]
    assert result["summary"][1]["seeds"] == 1  # one pair
    points = [p for p in result["points"] if p["row"] == "scratch, pooled"]
    assert [p["seed"] for p in points] == ["0+1"] * len(merged)
    assert "| scratch, pooled | 0+1 |" in (out / "table1-competence.md").read_text()
    stamps = {p: p.stat().st_mtime_ns for p in merged}  # resumed: merged once, kept
    ex.run_experiment("table1", config, out, seeds=2, workers=2, rows=[0], use_ray=False,
                      source=source, log=lambda _: None)  # fmt: skip
    assert {p: p.stat().st_mtime_ns for p in merged} == stamps
    # tiny agents learn nothing; counted competent everywhere, a pooled row's time to
    # competence is its first shared minute, which the every-2nd scoring skipped: the
    # resumed table merges and scores that one, and no other
    monkeypatch.setattr(snapshot_evaluation, "is_competent", lambda row, hold, env: True)
    ex.run_experiment("table1", config, out, seeds=2, workers=2, rows=[0], use_ray=False,
                      source=source, log=lambda _: None)  # fmt: skip
    refined = sorted((p.name for p in pooled.glob("min*.zip")), key=lambda n: float(n[3:-4]))
    assert refined == [common[0], *common[1::2]]
    summary = {e["row"]: e for e in json.loads((out / "table1-competence.json").read_text())
               ["summary"]}  # fmt: skip
    assert summary["scratch, pooled"]["minutes"] == float(common[0][3:-4])


def test_rows_that_share_a_cell_score_its_snapshots_once(tmp_path, monkeypatch):
    from ptl_agents import evaluation, side_by_side
    from ptl_agents.snapshot_evaluation import evaluate_cells, evaluation_file

    cell = tmp_path / "scratch-none-wallclock" / "seed0"
    (cell / "snapshots").mkdir(parents=True)
    (cell / "snapshots" / "min10.zip").write_bytes(b"")
    row = {"reward": 0.0, "drop_free_fraction": 1.0, "success_rate_score": 1.0}
    scored = []

    def score(function, tasks, workers=None):
        for path, _, episodes, seed in tasks:
            scored.append(path)
            evaluation_file(pathlib.Path(path), seed, episodes).write_text(json.dumps(row))

    monkeypatch.setattr(side_by_side, "run_side_by_side", score)
    monkeypatch.setattr(evaluation, "hold_pose_row", lambda *args: {"reward": -1.0})
    # table3's two scratch rows are one cell under a wall-clock preset
    cells = [("scratch 300", 0, cell), ("scratch 600", 0, cell)]
    evaluated = evaluate_cells(cells, "PTL-Cube-Small-v0", 20, 2000)
    assert scored == [str(cell / "snapshots" / "min10.zip")]
    assert [p["row"] for p in evaluated["points"]] == ["scratch 300", "scratch 600"]


def test_the_curves_draw_each_level_on_the_panels_it_has(tmp_path, monkeypatch):
    import matplotlib.figure

    from ptl_agents.snapshot_evaluation import plot_points

    drawn = {}

    def keep(figure, *args, **kwargs):
        drawn["figure"] = figure

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    point = {"row": "ptl", "seed": 1, "minutes": 10.0, "datapoints": 500.0, "reward": -300.0,
             "drop_free_fraction": 0.9, "success_rate_score": 0.5}  # fmt: skip
    hold = {"reward": -1000.0, "drop_free_fraction": 1.0, "success_rate_score": 0.0}
    levels = {"oracle": {"reward": -60.0, "drop_free_fraction": 1.0, "success_rate_score": 1.0},
              "zero-shot": {"reward": -2000.0}}  # fmt: skip
    plot_points({"hold": hold, "points": [point]}, "PTL-Cube-Small-v0", tmp_path / "c.png", levels)
    top = drawn["figure"].axes[:3]  # drop-free, SR(score), reward against minutes
    for axis, key in zip(top, ("drop_free_fraction", "success_rate_score", "reward"), strict=True):
        lines = {line.get_label(): line.get_ydata()[0] for line in axis.get_lines()}
        assert lines["oracle"] == levels["oracle"][key]
        assert lines["hold pose"] == hold[key]
        assert ("zero-shot" in lines) == (key == "reward")
