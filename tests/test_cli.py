"""The ptl command and its configuration: every command on the tiny preset, resuming, Ray."""

import json
import subprocess
import sys

import pytest
import yaml

from ptl_agents import config as cfg
from ptl_agents.cli import main
from ptl_agents.presets import TINY

FAST = ["--preset", "tiny", "--set", "eval_episodes=1"]


# --- configuration ---------------------------------------------------------------------
def test_preset_then_file_then_overrides(tmp_path):
    path = tmp_path / "run.yaml"
    content = {"preset": "tiny", "horizon": 3, "planner_kwargs": {"kappa": 5}}
    path.write_text(yaml.safe_dump(content))
    resolved = cfg.resolve(None, path, ["horizon=4", "planner_kwargs.sigma=0.5", "net_arch=[8, 8]",
                                        "max_gradient_steps=null"])  # fmt: skip
    assert resolved["preset"] == "tiny" and resolved["horizon"] == 4
    assert resolved["planner_kwargs"] == {**TINY["planner_kwargs"], "kappa": 5, "sigma": 0.5}
    assert resolved["net_arch"] == [8, 8] and resolved["max_gradient_steps"] is None
    assert resolved["n_samples"] == TINY["n_samples"]  # untouched keys keep the preset's
    assert cfg.resolve("quick", path)["preset"] == "quick"  # an explicit preset wins
    assert cfg.resolve()["total_timesteps"] > 0  # the preset's suggested budget


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("n_sample=3", "unknown keys \\['n_sample'\\]; allowed keys"),
        ("horizon=abc", "bad value for horizon: 'abc' \\(allowed: a whole number >= 1\\)"),
        ("horizon=0", "bad value for horizon"),
        ("planner=ilqr", "one of \\['cem', 'mppi', 'random'\\]"),
        ("planner_kwargs.temp=1", "unknown planner_kwargs \\['temp'\\].*allowed: \\['kappa'"),
        ("net_arch=[0]", "list of layer widths"),
        ("reinitialize_model=maybe", "true or false"),
        ("a.b.c=1", "may be nested"),
        ("horizon", "key=value"),
    ],
)
def test_bad_keys_and_values_say_what_is_allowed(override, message):
    with pytest.raises(cfg.ConfigError, match=message):
        cfg.resolve("tiny", None, [override])


def test_unknown_preset_and_bad_file(tmp_path):
    with pytest.raises(cfg.ConfigError, match="unknown preset 'huge'"):
        cfg.resolve("huge")
    bad = tmp_path / "bad.yaml"
    bad.write_text("- a list\n- not a mapping\n")
    with pytest.raises(cfg.ConfigError, match="mapping"):
        cfg.resolve(None, bad)
    with pytest.raises(cfg.ConfigError, match="cannot read"):
        cfg.resolve(None, tmp_path / "missing.yaml")


def test_cli_reports_config_errors_without_a_traceback(capsys):
    assert main(["train", "PTL-Baoding-Big-v0", "--preset", "tiny", "--set", "n_sample=3"]) == 2
    assert "unknown keys ['n_sample']" in capsys.readouterr().err
    assert main(["train", "PTL-Nope-v0", "--preset", "tiny"]) == 2
    assert "doesn't exist" in capsys.readouterr().err


def test_console_script_help_describes_every_command():
    out = subprocess.run([sys.executable, "-m", "ptl_agents.cli", "--help"], capture_output=True,
                         text=True, check=True).stdout  # fmt: skip
    for command in ("train", "transfer", "evaluate", "render", "experiment", "demo"):
        assert command in out
    sub = subprocess.run([sys.executable, "-m", "ptl_agents.cli", "train", "--help"],
                         capture_output=True, text=True, check=True).stdout  # fmt: skip
    assert "--set KEY=VALUE" in sub and "--preset" in sub and "--output" in sub


# --- commands on the tiny preset ----------------------------------------------------------
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "source"
    assert main(["train", "PTL-Baoding-Big-v0", *FAST, "--output", str(out)]) == 0
    return out


def test_train_writes_the_run_folder_and_its_config(trained):
    for name in ("agent.zip", "replay_buffer.pkl", "config.yaml", "progress.csv", "results.md"):
        assert (trained / name).exists(), name
    saved = yaml.safe_load((trained / "config.yaml").read_text())
    assert saved["command"] == "train" and saved["env"] == "PTL-Baoding-Big-v0"
    assert saved["preset"] == "tiny" and saved["n_samples"] == TINY["n_samples"]
    assert list(trained.glob("events.out.tfevents.*"))


def test_transfer_evaluate_render(trained, tmp_path):
    out = tmp_path / "ptl"
    code = main(["transfer", str(trained / "agent.zip"), "PTL-Baoding-Small-v0", *FAST,
                 "--method", "pnn", "--output", str(out)])  # fmt: skip
    assert code == 0
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["method"] == "pnn" and saved["source_buffer"].endswith("replay_buffer.pkl")
    assert main(["evaluate", str(out / "agent.zip"), "PTL-Baoding-Small-v0", "--episodes", "1",
                 "--output", str(tmp_path / "eval")]) == 0  # fmt: skip
    rows = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert rows[1]["label"] == "hold pose (zero action)"
    assert main(["render", str(out / "agent.zip"), "PTL-Baoding-Small-v0", "-o",
                 str(tmp_path / "v.mp4"), "--steps", "3"]) == 0  # fmt: skip
    assert (tmp_path / "v.mp4").stat().st_size > 1000


def test_demo_writes_table_plots_video_and_logs(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--preset", "tiny", "--eval-episodes", "1", "--output", str(out)]) == 0
    for name in ("results.md", "results.csv", "curves.png", "ptl.mp4"):
        assert (out / name).exists(), name
    table = (out / "results.md").read_text()
    assert "| ptl |" in table and "| scratch |" in table and "hold pose" in table
    for run in ("source", "ptl", "scratch"):
        assert list((out / run).glob("events.out.tfevents.*")), run


# --- experiments ---------------------------------------------------------------------------
def test_experiment_table_and_resume_without_rerunning_finished_cells(tmp_path):
    out = tmp_path / "table1"
    args = ["experiment", "table1", *FAST, "--seeds", "2", "--rows", "0", "5", "--workers", "2",
            "--no-ray", "--output", str(out)]  # fmt: skip
    assert main(args) == 0
    table = json.loads((out / "table.json").read_text())
    assert [r["label"] for r in table] == ["scratch", "ptl", "hold pose (zero action)"]
    assert table[0]["seeds"] == 2 and table[0]["paper"]["reward"] == "-124.883 ± 65.948"
    assert "The paper's numbers" in (out / "table.md").read_text()
    cells = sorted(out.glob("cells/*/seed*/cell.json"))
    assert len(cells) == 4
    # "kill" one cell after its last checkpoint but before it finished
    killed = out / "cells" / "ptl" / "seed1"
    (killed / "cell.json").unlink()
    stamps = {c: c.stat().st_mtime_ns for c in cells if c.parent != killed}
    checkpoint = (killed / "agent.zip").stat().st_mtime_ns
    assert main(args) == 0
    assert all(c.stat().st_mtime_ns == t for c, t in stamps.items())  # finished: not re-run
    assert (killed / "cell.json").exists()
    assert (killed / "agent.zip").stat().st_mtime_ns == checkpoint  # continued, not retrained


def test_experiment_cells_run_as_ray_tasks(tmp_path):
    ray = pytest.importorskip("ray")
    from ptl_agents.experiments import run_experiment

    config = cfg.resolve("tiny", None, ["eval_episodes=1"])
    lines = []
    try:
        table = run_experiment("table4", config, tmp_path, seeds=2, workers=2, rows=[5],
                               use_ray=True, log=lines.append)  # fmt: skip
    finally:
        ray.shutdown()
    assert any("Ray tasks" in line for line in lines)
    assert table[0]["label"] == "ptl, priority" and table[0]["seeds"] == 2
    assert len(list(tmp_path.glob("cells/*/seed*/cell.json"))) == 2


def _threads_in_worker(tag: str) -> tuple[str, int, str]:
    import os

    import torch

    from ptl_agents.runs import pin_one_thread

    pin_one_thread()
    return tag, torch.get_num_threads(), os.environ["OMP_NUM_THREADS"]


def test_side_by_side_runs_one_thread_each_at_most_one_per_task():
    from ptl_agents.runs import run_side_by_side

    done = []
    results = run_side_by_side(_threads_in_worker, [("a",), ("b",), ("c",)], workers=2,
                               on_done=done.append)  # fmt: skip
    assert sorted(results) == [("a", 1, "1"), ("b", 1, "1"), ("c", 1, "1")]
    assert sorted(done) == sorted(results)


def test_train_seeds_side_by_side(tmp_path):
    out = tmp_path / "seeds"
    assert main(["train", "PTL-Baoding-Big-v0", *FAST, "--seeds", "2", "--seed", "3",
                 "--output", str(out)]) == 0  # fmt: skip
    for seed in (3, 4):
        saved = yaml.safe_load((out / f"seed{seed}" / "config.yaml").read_text())
        assert saved["seed"] == seed and (out / f"seed{seed}" / "agent.zip").exists()
    rows = json.loads((out / "results.json").read_text())
    assert rows[0]["seeds"] == 2  # one row over both seeds
    assert main(["train", "PTL-Baoding-Big-v0", *FAST, "--seeds", "0"]) == 2
