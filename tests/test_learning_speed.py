"""benchmarks/learning_speed.py in seconds: points, table, curves, ablation rows, resuming."""

from __future__ import annotations

import csv
import json
import pathlib
import types

import numpy as np
import pytest
import yaml
from conftest import load_benchmark

from ptl_agents.presets import evaluation_planner, get_preset, with_settings

TINY = ["--preset", "tiny", "--episodes", "2", "--seeds", "1", "--workers", "1"]
EXPECTED_COLUMNS = ["row", "seed", "target_minutes", "training_minutes", "env_steps",
                    "n_trainings", "eval_seconds", "episodes", "reward", "mean_final_score",
                    "success_rate_reward", "success_rate_score", "drop_free_fraction",
                    "rotation_progress"]  # fmt: skip


@pytest.fixture(scope="module")
def bench() -> types.ModuleType:
    """The benchmark script as a module (benchmarks/ is no package)."""
    return load_benchmark("learning_speed")


def read_csv(path: pathlib.Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        return list(reader.fieldnames or []), list(reader)


def check_points(rows: list[dict[str, str]], row: str, minutes: float, every: float) -> None:
    """At least two points per seed, in training order, each at its training target."""
    mine = [r for r in rows if r["row"] == row]
    assert mine, f"no points of row {row}"
    for seed in {r["seed"] for r in mine}:
        points = [r for r in mine if r["seed"] == seed]
        assert len(points) >= 2
        steps = [int(p["env_steps"]) for p in points]
        assert all(b > a for a, b in zip(steps, steps[1:], strict=False)), steps
        targets = [float(p["target_minutes"]) for p in points]
        assert targets[-1] == pytest.approx(minutes)
        assert targets[0] == pytest.approx(every)
        for p in points:
            # Only time in learn() counts: the evaluations do not push the training time up.
            assert float(p["training_minutes"]) == pytest.approx(float(p["target_minutes"]),
                                                                 abs=0.02)  # fmt: skip
            assert float(p["eval_seconds"]) > 0
            assert int(p["episodes"]) == 2
            # the share of the point's 2 episodes that kept the balls
            drop_free = float(p["drop_free_fraction"])
            assert (2 * drop_free).is_integer() and 0.0 <= drop_free <= 1.0, drop_free


def check_final_point(bench: types.ModuleType, rows: list[dict[str, str]], row: str,
                      run: pathlib.Path) -> None:  # fmt: skip
    """A row's final point is the evaluation of the agent its run saved at the end: the
    same deterministic episodes again give the same numbers."""
    from ptl_agents.evaluation import EVAL_RESET_NOISE
    from ptl_agents.ptl import PTLAgent

    final = [r for r in rows if r["row"] == row][-1]
    agent = PTLAgent.load(run / "agent.zip")
    assert int(final["env_steps"]) == agent.num_timesteps
    again = bench.evaluate(agent, "PTL-Baoding-Big-v0", int(final["episodes"]), EVAL_RESET_NOISE)
    for metric in ("reward", "mean_final_score", "drop_free_fraction", "rotation_progress"):
        assert float(final[metric]) == pytest.approx(again[metric], rel=1e-9), metric


def test_targets(bench: types.ModuleType) -> None:
    assert bench.targets(0.1, 0.05) == pytest.approx([0.05, 0.1])
    assert bench.targets(0.12, 0.05) == pytest.approx([0.05, 0.1, 0.12])
    assert bench.targets(30, 10) == pytest.approx([10, 20, 30])
    assert bench.targets(0.01, 10) == pytest.approx([0.01])


def test_curve_table_plot_and_rerun(bench: types.ModuleType, tmp_path: pathlib.Path) -> None:
    args = [*TINY, "--minutes", "0.1", "--eval-every", "0.05", "--output", str(tmp_path)]
    table = bench.main(args)
    columns, rows = read_csv(tmp_path / "points.csv")
    assert all(c in columns for c in EXPECTED_COLUMNS), columns
    check_points(rows, "preset", 0.1, 0.05)
    check_final_point(bench, rows, "preset", tmp_path / "preset" / "seed0")
    assert [r["label"] for r in table] == ["preset (tiny)", "hold pose (zero action)"]
    markdown = (tmp_path / "results.md").read_text()
    assert "| hold pose (zero action) | 1 |" in markdown
    assert "| preset (tiny) | 1 |" in markdown and "spread over seeds" in markdown
    image = (tmp_path / "curves.png").read_bytes()
    assert image.startswith(b"\x89PNG") and len(image) > 10_000
    run = tmp_path / "preset" / "seed0"
    assert (run / "agent.zip").exists() and (run / "replay_buffer.npz").exists()

    # The same arguments again: every point is reused, nothing trains or saves.
    before = (tmp_path / "points.csv").read_text()
    stamps = {p.name: p.stat().st_mtime_ns for p in run.iterdir()}
    bench.main(args)
    assert (tmp_path / "points.csv").read_text() == before
    assert {p.name: p.stat().st_mtime_ns for p in run.iterdir()} == stamps

    # Other settings in the same folder are refused before anything trains.
    with pytest.raises(SystemExit, match="other settings"):
        bench.main([*args, "--episodes", "3"])
    assert {p.name: p.stat().st_mtime_ns for p in run.iterdir()} == stamps


def test_ablation_rows(bench: types.ModuleType, tmp_path: pathlib.Path,
                       monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    rows = {"preset": {}, "fewer_samples": {"planner.n_samples": 8},
            "bad": {"no_such_keyword": 1}}  # fmt: skip
    monkeypatch.setattr(bench, "ABLATIONS", rows)
    base = [*TINY, "--minutes", "0.06", "--eval-every", "0.03", "--output", str(tmp_path)]
    with pytest.raises(SystemExit, match="no_such_keyword"):
        bench.main([*base, "--ablate", "--rows", "preset,bad"])
    assert not (tmp_path / "preset").exists()  # refused before training anything

    table = bench.main([*base, "--ablate", "--rows", "preset,fewer_samples",
                        "--ground-truth-episodes", "1"])  # fmt: skip
    _, points = read_csv(tmp_path / "points.csv")
    for row in ("preset", "fewer_samples"):
        check_points(points, row, 0.06, 0.03)
        check_final_point(bench, points, row, tmp_path / row / "seed0")
    labels = [r["label"] for r in table]
    assert labels == ["preset (tiny)", "fewer_samples", "hold pose (zero action)",
                      "ground truth (simulator as model)"]  # fmt: skip
    markdown = (tmp_path / "results.md").read_text()
    assert all(f"| {label} |" in markdown for label in labels)
    config = yaml.safe_load((tmp_path / "fewer_samples" / "seed0" / "config.yaml").read_text())
    assert config["planner"]["n_samples"] == 8
    preset = yaml.safe_load((tmp_path / "preset" / "seed0" / "config.yaml").read_text())
    assert preset["planner"]["n_samples"] == get_preset("tiny")["planner"]["n_samples"] != 8
    assert (tmp_path / "curves.png").stat().st_size > 10_000


def test_as_trained_evaluates_each_point_with_the_training_planner_too(
    bench: types.ModuleType, tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = []
    evaluate = bench.evaluate

    def recording(policy, *args, **kwargs):
        if hasattr(policy, "policy"):  # the agent, not the hold pose reference
            evaluation = policy.evaluation_planner
            seen.append(evaluation and evaluation.changes_from(policy.planner_settings))
        return evaluate(policy, *args, **kwargs)

    monkeypatch.setattr(bench, "evaluate", recording)
    args = [*TINY, "--minutes", "0.06", "--eval-every", "0.03", "--output", str(tmp_path),
            "--set", "evaluation_planner.n_samples=4", "--as-trained"]  # fmt: skip
    table = bench.main(args)
    overlay = {"n_samples": 4}
    assert seen == [overlay, None, overlay, None]  # the evaluation planner, then as trained
    _, points = read_csv(tmp_path / "points.csv")
    check_points(points, "preset", 0.06, 0.03)
    check_points(points, "preset as trained", 0.06, 0.03)
    by_row = {row: [p["env_steps"] for p in points if p["row"] == row]
              for row in ("preset", "preset as trained")}  # fmt: skip
    assert by_row["preset"] == by_row["preset as trained"]
    assert [r["label"] for r in table][:2] == [
        "preset (tiny, evaluation_planner.n_samples=4)",
        "preset (tiny, evaluation_planner.n_samples=4), as trained",
    ]
    from ptl_agents.ptl import PTLAgent

    saved = PTLAgent.load(tmp_path / "preset" / "seed0" / "agent.zip")
    assert saved.evaluation_planner.changes_from(saved.planner_settings) == overlay  # put back
    # a run without --as-trained in the same folder is another run
    with pytest.raises(SystemExit, match="as_trained"):
        bench.main(args[:-1])


def test_first_seed_runs_the_later_seeds_only(
    bench: types.ModuleType, tmp_path: pathlib.Path
) -> None:
    args = [*TINY, "--minutes", "0.03", "--eval-every", "0.03", "--output", str(tmp_path),
            "--first-seed", "2"]  # fmt: skip
    bench.main(args)
    _, points = read_csv(tmp_path / "points.csv")
    assert points and {p["seed"] for p in points} == {"2"}
    assert sorted(p.name for p in (tmp_path / "preset").iterdir()) == ["seed2"]
    config = yaml.safe_load((tmp_path / "preset" / "seed2" / "config.yaml").read_text())
    assert config["seed"] == 2
    stored = json.loads((tmp_path / "preset" / "seed2" / "points.json").read_text())["points"]
    from ptl_agents.ptl import PTLAgent

    machine = bench.machine_description(PTLAgent.load(tmp_path / "preset" / "seed2" / "agent.zip"))
    assert "usable cores" in machine and "precision" in machine
    cpuinfo = pathlib.Path("/proc/cpuinfo")
    if cpuinfo.exists() and "cpu family" in cpuinfo.read_text():  # x86: the generation too
        assert "(family " in machine and ", model " in machine
    assert {p["machine"] for p in stored} == {machine}
    assert f"Measured on: {machine}." in (tmp_path / "results.md").read_text()
    # another process's seed in the same folder: the report covers both
    bench.main([*args[:-1], "3"])
    _, both = read_csv(tmp_path / "points.csv")
    assert [p["seed"] for p in both] == ["2", "3"]
    assert all(p["machine"] == machine for p in both)
    assert "mean ± std over 2 seeds" in (tmp_path / "results.md").read_text()
    with pytest.raises(SystemExit):
        bench.parse_args([*args[:-1], "-1"])


def test_a_metric_nan_in_every_point_gets_no_panel(bench: types.ModuleType) -> None:
    point = {m: 1.0 for m in bench.METRICS}
    cube = [{**point, "rotation_progress": float("nan")}, {**point, "rotation_progress": np.nan}]
    assert bench.plotted_metrics(cube) == [m for m in bench.METRICS if m != "rotation_progress"]
    mixed = [cube[0], point]  # defined in one point: the panel stays
    assert bench.plotted_metrics(mixed) == list(bench.METRICS)


def test_a_budget_in_env_steps(bench: types.ModuleType, tmp_path: pathlib.Path) -> None:
    args = [*TINY, "--steps", "700", "--eval-every-steps", "350", "--output", str(tmp_path)]
    table = bench.main(args)
    _, points = read_csv(tmp_path / "points.csv")
    assert [int(p["target_steps"]) for p in points] == [350, 700]
    # each segment stops at its step count, whatever the machine's speed
    assert [int(p["env_steps"]) for p in points] == [350, 700]
    assert "final point after 700 env steps" in (tmp_path / "results.md").read_text()
    assert table[0]["datapoints"] == 700
    # a larger budget extends the run; the finished points stay
    bench.main([*args[:-4], "--steps", "1050", "--eval-every-steps", "350",
                "--output", str(tmp_path)])  # fmt: skip
    _, longer = read_csv(tmp_path / "points.csv")
    assert [int(p["env_steps"]) for p in longer] == [350, 700, 1050]
    assert longer[:2] == points
    # Each point counts the training rollouts that ended since the one before; the
    # counts survive the checkpoint between segments: together they are the buffer's
    # trajectories that ended in a drop or the time limit (the tiny preset restarts
    # none; a resumed segment goes on with the rollout the checkpoint stopped in, so
    # no stored rollout was cut short).
    run = tmp_path / "preset" / "seed0"
    arrays = np.load(run / "replay_buffer.npz")
    last = arrays["traj/start"] + arrays["traj/length"] - 1
    done = (arrays["array/dones"][last, 0] > 0) | (arrays["array/timeouts"][last, 0] > 0)
    ended = arrays["array/_traj_complete"] & arrays["array/_traj_valid"] & done
    assert (arrays["array/_traj_complete"] & ~done).sum() == 0  # none cut by a resume
    counts = [int(p["train_rollouts"]) for p in longer]
    assert all(n > 0 for n in counts) and sum(counts) == int(ended.sum())
    lengths = [float(p["train_length_mean"]) * n for p, n in zip(longer, counts, strict=True)]
    assert sum(lengths) == pytest.approx(float(arrays["traj/length"][ended].sum()))
    # and the drop-free ones among them those that ended in no termination (SB3's dones
    # mark the time-limit ends too, its timeouts those alone)
    kept = [float(p["train_drop_free_fraction"]) * n for p, n in zip(longer, counts, strict=True)]
    dropped = (arrays["array/dones"][last, 0] > 0) & ~(arrays["array/timeouts"][last, 0] > 0)
    assert dropped[ended].any() and not dropped[ended].all()  # the case has both kinds
    assert sum(kept) == pytest.approx(float((ended & ~dropped).sum()))
    assert bench.parse_args(["--steps", "50000"]).eval_every_steps == 10_000
    for bad in (["--steps", "0"], ["--steps", "2.5"], ["--steps", "10", "--minutes", "1"],
                ["--eval-every-steps", "5"]):  # fmt: skip
        with pytest.raises(SystemExit):
            bench.parse_args(bad)


def test_points_kept_without_their_checkpoint_report_but_do_not_train_on(
        bench: types.ModuleType, tmp_path: pathlib.Path) -> None:  # fmt: skip
    args = [*TINY, "--steps", "350", "--eval-every-steps", "350", "--output", str(tmp_path)]
    bench.main(args)
    run = tmp_path / "preset" / "seed0"
    # as kept in benchmarks/results/: the points without the checkpoint, buffer and run state
    for name in ("agent.zip", "replay_buffer.npz", "run_state.pkl"):
        (run / name).unlink()
    kept = (run / "points.json").read_text()
    bench.main(args)  # the same budget: the report is rebuilt from the points
    _, points = read_csv(tmp_path / "points.csv")
    assert [int(p["env_steps"]) for p in points] == [350]
    # a larger budget would train a fresh agent after them: refused, nothing changed
    with pytest.raises(SystemExit, match="no checkpoint"):
        bench.main([*args[:-4], "--steps", "700", "--eval-every-steps", "350",
                    "--output", str(tmp_path)])  # fmt: skip
    assert (run / "points.json").read_text() == kept
    assert sorted(p.name for p in run.iterdir()) == ["config.yaml", "points.json"]


def test_every_ablation_row_is_a_valid_config_that_turns_a_lever(
    bench: types.ModuleType,
) -> None:
    configs = bench.row_configs("cpu", [], bench.ABLATIONS)  # raises on an invalid row
    # the preset row, and sigma_0.3 since the preset took its sigma, leave it as it is
    unchanged = {name for name, config in configs.items() if config == configs["preset"]}
    assert unchanged == {"preset", "sigma_0.3"}


def test_training_n_200_row_plans_cheaper_only_in_training(bench: types.ModuleType) -> None:
    configs = bench.row_configs("cpu", [], bench.ABLATIONS)
    row, preset = configs["training_n_200"], configs["preset"]
    assert row["planner"]["n_samples"] == 200
    planner = evaluation_planner(row)
    assert planner["n_samples"] == 700
    # the rest of the preset's evaluation planner is kept
    assert planner["planner_kwargs"] == evaluation_planner(preset)["planner_kwargs"]


@pytest.mark.parametrize(
    ("combined_row", "levers"),
    [
        ("training_n_200_refit", ("training_n_200", "periodic_refit")),
        ("training_n_200_drop_risk", ("training_n_200", "drop_risk")),
        ("training_n_200_shrink_perturb", ("training_n_200", "shrink_perturb")),
        ("training_n_200_half_training", ("training_n_200", "half_training")),
        ("training_n_200_independent_batches", ("training_n_200", "independent_batches")),
    ],
)
def test_combined_row_is_exactly_its_two_levers(
    bench: types.ModuleType, combined_row: str, levers: tuple[str, str]
) -> None:
    from ptl_agents.run_folders import _flat_paths

    configs = {k: _flat_paths(v) for k, v in bench.row_configs("cpu", [], bench.ABLATIONS).items()}
    combined, preset = configs[combined_row], configs["preset"]
    # every setting either lever changes takes that lever's value; the rest is the preset's
    expected = dict(preset)
    for lever in levers:
        changed = {k: v for k, v in configs[lever].items() if v != preset.get(k)}
        assert changed, f"{lever} changes nothing over the preset"
        expected.update(changed)
    assert combined == expected
    assert combined["planner.n_samples"] == 200


def test_evaluation_only_drop_risk_row_trains_a_classifier_it_evaluates_with(
    bench: types.ModuleType,
) -> None:
    row = bench.row_configs("cpu", [], bench.ABLATIONS)["training_n_200_eval_drop_risk"]
    experimental = row["experimental"]
    assert experimental["drop_risk_weight"] == 0 and experimental["drop_risk_classifier"] is True
    assert experimental["evaluation_drop_risk_weight"] == 0.2
    assert evaluation_planner(row)["n_samples"] == 700  # the preset's evaluation keys stay


def test_the_ground_truth_row_plans_with_the_agents_evaluation_lead(
    bench: types.ModuleType, tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import argparse

    import gymnasium as gym

    built = {}

    def fake_evaluate(policy, env_id, episodes, reset_noise, *rest, **kwargs):
        if callable(policy) and not hasattr(policy, "predict"):  # the oracle's builder
            built["oracle"] = policy(gym.make(env_id))
        return {"reward": 0.0}

    monkeypatch.setattr(bench, "evaluate", fake_evaluate)
    args = argparse.Namespace(episodes=1, reset_noise=0.0, ground_truth_episodes=1)
    for name, expected in (("cpu_float32", 0.5), ("cpu", None)):
        config = get_preset(name)
        (tmp_path / name).mkdir()
        bench.references("PTL-Baoding-Big-v0", tmp_path / name, args, config, 1)
        assert built.pop("oracle").target_lead == expected
        cache = json.loads((tmp_path / name / bench.REFERENCE_FILE).read_text())
        key = cache["ground truth (simulator as model)"]["key"]
        assert key.get("target_lead") == expected  # absent without one: old caches stay valid
    # training and evaluation
    trained_with_lead = with_settings(get_preset("cpu"), planner={"target_lead": 0.25})
    (tmp_path / "trained").mkdir()
    bench.references("PTL-Baoding-Big-v0", tmp_path / "trained", args, trained_with_lead, 1)
    assert built.pop("oracle").target_lead == 0.25
