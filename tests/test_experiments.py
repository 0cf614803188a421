"""Experiments at equal budgets from a given source; time to competence; shared cells."""

import shutil

import numpy as np
import pytest
import torch
import yaml
from conftest import tiny_source

from ptl_agents import PTLAgent, tables
from ptl_agents import config as cfg
from ptl_agents import experiments as ex
from ptl_agents import pretrained as pre
from ptl_agents.cells import run_cell, source_for
from ptl_agents.competence import _competence_sentence, time_to_competence
from ptl_agents.presets import evaluation_planner, get_preset, with_settings
from ptl_agents.run_folders import _flat_paths, read_progress


def progress(drop_free, rotation, episodes=6, steps_per_iteration=600, minutes=0.5):
    """A progress.csv as read_progress gives it: row 0 is the random phase."""
    n = len(drop_free)
    return {
        "rollout/episodes": np.full(n, float(episodes)),
        "rollout/drop_free_fraction": np.array(drop_free, dtype=float),
        "rollout/rotation_progress": np.array(rotation, dtype=float),
        "time/total_timesteps": 900.0 + steps_per_iteration * np.arange(n),
        "time/training_minutes": minutes * (1 + np.arange(n)),
    }


def test_competence_needs_both_thresholds_over_the_window():
    # the random phase's row never counts, however good it looks
    run = progress([1.0, 1.0, 0.6, 1.0, 1.0, 0.9], [1.0, 0.6, 0.6, 0.6, 0.4, 0.6])
    result = time_to_competence(run)
    # windows of 2 MPC iterations: (1,2) drop-free 0.8 rot 0.6 -> competent at row 2
    assert result["competence_steps"] == 900 + 2 * 600
    assert result["competence_minutes"] == pytest.approx(1.5)
    assert result["end_steps"] == 900 + 5 * 600 and result["end_minutes"] == pytest.approx(3.0)
    never = time_to_competence(progress([1.0, 1.0, 0.5, 1.0, 0.5], [0.0, 0.9, 0.9, 0.9, 0.9]))
    assert np.isnan(never["competence_steps"]) and np.isnan(never["competence_minutes"])
    turning_too_little = progress([1.0, 1.0, 1.0, 1.0], [1.0, 0.6, 0.3, 0.6])
    assert np.isnan(time_to_competence(turning_too_little)["competence_steps"])
    # the window is episode-weighted: 1 drop-free episode of 1 does not outweigh 0 of 9
    weighted = progress([0.0, 1.0, 0.0], [0.0, 0.9, 0.9])
    weighted["rollout/episodes"] = np.array([30.0, 1.0, 9.0])
    assert np.isnan(time_to_competence(weighted)["competence_steps"])


def test_the_competence_sentence_says_what_was_reached():
    ptl = {"label": "ptl", "seeds": 3, "competent_seeds": 2, "competence_steps": 1500.0,
           "competence_minutes": 2.0, "end_steps": 3900.0, "end_minutes": 6.0}  # fmt: skip
    scratch = {**ptl, "label": "scratch", "competence_steps": 3000.0, "competence_minutes": 3.0}
    assert _competence_sentence(ptl, scratch) == (
        "PTL reached competence with 2.0x fewer target steps and 1.5x less training time "
        "than scratch."
    )
    never = {**scratch, "competent_seeds": 0}
    assert "scratch did not within its 3,900 steps" in _competence_sentence(ptl, never)
    assert _competence_sentence({**ptl, "competent_seeds": 0}, never).startswith("Neither")


def test_an_equal_budget_preset_gives_every_row_the_same_iterations():
    table1 = tables.EXPERIMENTS["table1"]
    iterations = {tables.scaled(row.iterations, "cpu_transfer") for row in table1.rows}
    assert iterations == {tables.EQUAL_ITERATIONS["cpu_transfer"]}
    assert tables.scaled(300, "cpu") == 30 and tables.scaled(50, "cpu") == 5  # the paper's ratio
    assert cfg.resolve("cpu_transfer")["planner"] == cfg.resolve("cpu")["planner"]


@pytest.fixture
def source_run(tmp_path):
    return tiny_source(tmp_path)


def test_a_source_is_a_shipped_name_or_a_run_folder(source_run, tmp_path, monkeypatch):
    table1, config = tables.EXPERIMENTS["table1"], cfg.resolve("tiny")
    assert source_for(table1, config) is None  # train one, as before
    assert source_for(table1, config, source_run) == str(source_run.resolve())
    with pytest.raises(ValueError, match="neither a shipped agent .* nor a run folder"):
        source_for(table1, config, tmp_path / "nothing")
    root = tmp_path / "shipped"
    pre.register("big", source_run, "PTL-Baoding-Big-v0", {}, [], directory=root)
    monkeypatch.setattr(pre, "PRETRAINED_DIR", root)
    assert source_for(table1, config, "big") == "big"
    monkeypatch.setitem(tables.SHIPPED_SOURCES, "PTL-Baoding-Big-v0", "missing")
    with pytest.raises(
        ValueError,
        match="shipped agent 'missing', which this installation "
        "does not have .* pass --source RUN_FOLDER",
    ):
        source_for(table1, cfg.resolve("cpu_transfer"))
    monkeypatch.setitem(tables.SHIPPED_SOURCES, "PTL-Baoding-Big-v0", "big")
    assert source_for(table1, cfg.resolve("cpu_transfer")) == "big"
    with pytest.raises(ValueError, match="trained on PTL-Baoding-Big-v0; table3 transfers"):
        source_for(tables.EXPERIMENTS["table3"], config, "big")


def test_tables_under_one_folder_share_cells_and_train_no_source(source_run, tmp_path):
    config = cfg.resolve("tiny", None, ["eval_episodes=1"])
    out = tmp_path / "tables"
    table4 = ex.run_experiment("table4", config, out, seeds=1, workers=2, rows=[5],
                               use_ray=False, source=source_run, log=lambda _: None)  # fmt: skip
    assert not (out / "source").exists()  # transferred from the given run
    cell = out / "cells" / "PTL-Baoding-Small-v0" / "ptl-priority-1it" / "seed0"
    stamp = (cell / "cell.json").stat().st_mtime_ns
    table1 = ex.run_experiment("table1", config, out, seeds=1, workers=2, rows=[5],
                               use_ray=False, source=source_run, log=lambda _: None)  # fmt: skip
    assert (cell / "cell.json").stat().st_mtime_ns == stamp  # table1's "ptl" is that cell
    assert table4[0]["label"] == "ptl, priority" and table1[0]["label"] == "ptl"
    assert table1[0]["reward"] == table4[0]["reward"]
    record = yaml.safe_load((cell / "config.yaml").read_text())
    assert record["source"] == str(source_run.resolve() / "agent.zip")
    markdown = (out / "table1.md").read_text()
    assert "Time to competence" in markdown and "| ptl | 0/1 |" in markdown
    assert "| ptl, priority | 0/1 |" in (out / "table4.md").read_text()  # both kept
    assert (out / "table1_curves.png").stat().st_size > 0
    assert (out / "table4_curves.png").stat().st_size > 0
    # a finished cell of another source is not taken for this one
    other = tmp_path / "other_source"
    shutil.copytree(source_run, other)
    with pytest.raises(ValueError, match="was finished from source .* use another output"):
        ex.run_experiment("table1", config, out, seeds=1, workers=2, rows=[5], use_ray=False,
                          source=other, log=lambda _: None)  # fmt: skip
    # nor a cell evaluated with other evaluation planning
    safer = cfg.resolve("tiny", None, ["eval_episodes=1", "evaluation_planner.risk_aversion=1"])
    with pytest.raises(ValueError, match="was evaluated with evaluation_planner=None"):
        ex.run_experiment("table1", safer, out, seeds=1, workers=2, rows=[5], use_ray=False,
                          source=source_run, log=lambda _: None)  # fmt: skip
    # the budget the cell used: its training log's last row, which its agent ended just
    # after (the step that stopped it)
    logged = read_progress(cell)
    assert table1[0]["end_steps"] == logged["time/total_timesteps"][-1] > 0
    assert table1[0]["end_minutes"] == logged["time/training_minutes"][-1] > 0
    agent = PTLAgent.load(cell / "agent.zip", device="cpu")
    assert 0 <= agent.num_timesteps - table1[0]["end_steps"] <= 1
    # one seed of one episode: no spread over the episodes
    assert table1[0]["episodes"] == 1 and table1[0]["reward_episode_std"] == 0.0


def test_an_unknown_source_stops_before_anything_is_written(tmp_path):
    out = tmp_path / "never"
    with pytest.raises(ValueError, match="'nope' is neither a shipped agent"):
        ex.run_experiment("table1", cfg.resolve("tiny"), out, seeds=1, rows=[5],
                          use_ray=False, source="nope", log=lambda _: None)  # fmt: skip
    assert not out.exists()


def test_every_row_can_be_given_the_same_iterations(source_run, tmp_path):
    from ptl_agents.cli import main

    config = cfg.resolve("tiny", None, ["eval_episodes=1"])
    out = tmp_path / "long"
    ex.run_experiment("table1", config, out, seeds=1, workers=1, rows=[0], use_ray=False,
                      source=source_run, iterations=2, log=lambda _: None)  # fmt: skip
    cell = out / "cells" / "PTL-Baoding-Small-v0" / "scratch-none-2it" / "seed0"
    assert (cell / "cell.json").exists()
    assert "every row 2 MPC iterations" in (out / "table1-2it.md").read_text()
    assert not (out / "table1.md").exists()  # kept apart from the preset's own budget
    progress = (cell / "progress.csv").read_text().splitlines()
    assert len(progress) == 1 + 3  # header, the random phase, 2 MPC iterations
    assert main(["experiment", "table1", "--iterations", "0", "--output", str(out)]) == 2


def test_finetune_rows_keep_the_source_weights_under_a_reinitializing_preset(source_run, tmp_path):
    config = cfg.resolve("tiny", None, ["eval_episodes=1", "fitting.reinitialize_model=true"])
    out = tmp_path / "reinit"
    ex.run_experiment("table1", config, out, seeds=1, workers=1, rows=[1], use_ray=False,
                      source=source_run, iterations=1, log=lambda _: None)  # fmt: skip
    cells = list((out / "cells").glob("*/finetune-*/seed0"))
    assert len(cells) == 1 and (cells[0] / "cell.json").exists()
    saved = yaml.safe_load((cells[0] / "config.yaml").read_text())
    assert saved["fitting"]["reinitialize_model"] is False
    assert (
        yaml.safe_load((out / "config.yaml").read_text())["fitting"]["reinitialize_model"] is True
    )


def test_cpu_cube_is_the_float32_recipe_with_narrower_noise_and_no_ball_lead() -> None:
    cube, lean = (_flat_paths(cfg.resolve(name)) for name in ("cpu_cube", "cpu_float32"))
    assert cube["planner.kwargs"] == {**lean["planner.kwargs"], "sigma": 0.15}
    assert cube["evaluation_planner"] == {
        **lean["evaluation_planner"],
        "kwargs": {"kappa": 10.0, "include_mean": True},
        "target_lead": None,  # a lead of the balls
    }
    changed = {"planner.kwargs", "evaluation_planner", "preset"}
    same = set(cube) - changed
    assert same == set(lean) - changed
    assert {k: cube[k] for k in same} == {k: lean[k] for k in same}
    # evaluation plans with the same narrow noise, at N=700
    plan = evaluation_planner(cfg.resolve("cpu_cube"))
    assert plan["planner_kwargs"]["sigma"] == 0.15 and plan["n_samples"] == 700
    # the shared dicts are not changed by it
    assert get_preset("cpu")["planner"]["kwargs"]["sigma"] == 0.3
    assert get_preset("cpu_float32")["evaluation_planner"]["target_lead"] == 0.5


def test_cpu_float32_trains_leaner_and_noisier_and_evaluates_sharper_at_cpus_n() -> None:
    lean_config, cpu_config = cfg.resolve("cpu_float32"), cfg.resolve("cpu")
    lean, cpu = _flat_paths(lean_config), _flat_paths(cpu_config)
    assert (lean["planner.n_samples"], cpu["planner.n_samples"]) == (200, 700)
    assert lean["precision"] == "float32"
    assert (lean["fitting.member_batches"], lean["collection.action_noise"]) == ("independent", 0.1)
    assert cpu["fitting.member_batches"] == "shared" and cpu["collection.action_noise"] is None
    restarts = ("collection.pre_drop_restarts", "collection.pre_drop_restart_steps")
    assert tuple(lean[k] for k in restarts) == (6, 10)
    assert lean["collection.pre_drop_restart_noise"] == 0.3
    assert cpu["collection.pre_drop_restarts"] == 0
    changed = {"planner.n_samples", "precision", "evaluation_planner", "preset",
               "fitting.member_batches", "collection.action_noise", *restarts,
               "collection.pre_drop_restart_noise"}  # fmt: skip
    assert {k: lean[k] for k in set(lean) - changed} == {k: cpu[k] for k in set(cpu) - changed}
    # deterministic=True plans as the cpu agent does (N=700, risk 1, the noise-free mean)
    # except for the sharper weighting
    lean_eval, cpu_eval = evaluation_planner(lean_config), evaluation_planner(cpu_config)
    assert lean_eval["n_samples"] == cpu_eval["n_samples"] == 700
    # the evaluation lead, else the training one; absent without a lead
    assert lean_eval["target_lead"] == 0.5 and "target_lead" not in cpu_eval
    led = with_settings(cpu_config, planner={"target_lead": 0.25})
    assert evaluation_planner(led)["target_lead"] == 0.25
    no_lead = with_settings(lean_config, planner={"target_lead": 0.25},
                            evaluation_planner={"target_lead": None})  # fmt: skip
    assert "target_lead" not in evaluation_planner(no_lead)
    assert (lean_eval["planner_kwargs"]["kappa"], cpu_eval["planner_kwargs"]["kappa"]) == (15, 10)
    unsharpened = {**lean_eval["planner_kwargs"], "kappa": cpu_eval["planner_kwargs"]["kappa"]}
    assert unsharpened == cpu_eval["planner_kwargs"]
    assert (lean["evaluation_planner"]["risk_aversion"]
            == cpu["evaluation_planner"]["risk_aversion"])  # fmt: skip
    # and toward targets that lead the balls by at most 0.5 rad, in evaluation only
    assert lean["evaluation_planner"]["target_lead"] == 0.5
    assert lean["planner.target_lead"] is None and cpu["planner.target_lead"] is None
    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, **get_preset("cpu_float32"))
    assert agent.policy.n_samples == 200
    assert agent.action_noise is not None and agent.fitting.member_batches == "independent"
    assert agent.policy.target_lead is None
    assert agent.policy.evaluation_scoring()["target_lead"] == 0.5
    assert get_preset("cpu")["evaluation_planner"].get("n_samples") is None


def test_a_table_builds_its_targets_on_the_shipped_sources_first_run(source_run, tmp_path,
                                                                      monkeypatch):  # fmt: skip
    # the shipped sources pool two runs; a table transfers from the first run's members
    assert set(tables.SHIPPED_SOURCE_MEMBERS) == set(tables.SHIPPED_SOURCES.values())
    for name, members in tables.SHIPPED_SOURCE_MEMBERS.items():
        size = pre.pretrained_agent_kwargs(name)["model"]["ensemble_size"]
        assert size == 2 * len(members) and members == tuple(range(len(members)))
    root = tmp_path / "shipped"
    pre.register("big", source_run, "PTL-Baoding-Big-v0", {}, [], directory=root)
    monkeypatch.setattr(pre, "PRETRAINED_DIR", root)
    monkeypatch.setitem(tables.SHIPPED_SOURCE_MEMBERS, "big", (1,))
    config = cfg.resolve("tiny", None, ["eval_episodes=1"])
    # in this process, where the registry is patched (a table's workers are spawned)
    result = run_cell("table1", 5, 0, config, str(tmp_path / "tables"), source="big")
    assert result["row"] == "ptl" and result["source"] == "big members 1"
    cell = tmp_path / "tables" / "cells" / "PTL-Baoding-Small-v0" / "ptl-priority-1it" / "seed0"
    target = PTLAgent.load(cell / "agent.zip", device="cpu").policy.dynamics
    source = PTLAgent.load(source_run / "agent.zip", device="cpu").policy.dynamics
    assert target.ensemble_size == target.source.ensemble_size == 1
    for layer, theirs in zip(target.source.layers, source.layers, strict=True):
        assert torch.equal(layer.weight, theirs.weight[1:2])
    assert yaml.safe_load((cell / "config.yaml").read_text())["source_members"] == [1]


def test_only_transfer_rows_from_a_shipped_pooled_source_take_its_first_run():
    first_run = tables.SHIPPED_SOURCE_MEMBERS["baoding-big"]
    assert tables.shipped_source_members("baoding-big", "ptl") == first_run
    assert tables.shipped_source_members("baoding-big", "finetune") == first_run
    # scratch builds its own network; a path or the table's own source keeps all members
    assert tables.shipped_source_members("baoding-big", "scratch") is None
    assert tables.shipped_source_members("runs/source", "ptl") is None
    assert tables.shipped_source_members(None, "ptl") is None
    assert tables.source_label("baoding-big", (0, 2)) == "baoding-big members 0,2"
    assert tables.source_label("runs/source", None) == "runs/source"
