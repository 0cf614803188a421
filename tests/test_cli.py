"""The ptl command and its configuration: every command on the tiny preset, resuming, Ray."""

import dataclasses
import json
import pathlib
import shutil
import subprocess
import sys
import zipfile

import imageio.v3 as iio
import pytest
import yaml

from ptl_agents import config as cfg
from ptl_agents.cli import default_evaluate_output, main
from ptl_agents.experimental import ExperimentalSettings
from ptl_agents.presets import TINY
from ptl_agents.settings import group_classes

FAST = ["--preset", "tiny", "--set", "eval_episodes=1"]


# --- configuration ---------------------------------------------------------------------
def test_preset_then_file_then_overrides(tmp_path):
    path = tmp_path / "run.yaml"
    content = {"preset": "tiny", "planner": {"horizon": 3, "kwargs": {"kappa": 5}},
               "collection.n_random_rollouts": 3}  # fmt: skip
    path.write_text(yaml.safe_dump(content))
    resolved = cfg.resolve(None, path, ["planner.horizon=4", "planner.kwargs.sigma=0.5",
                                        "model.net_arch=[8, 8]",
                                        "fitting.max_gradient_steps=null"])  # fmt: skip
    assert resolved["preset"] == "tiny" and resolved["planner"]["horizon"] == 4
    planner = TINY["planner"]
    assert resolved["planner"]["kwargs"] == {**planner["kwargs"], "kappa": 5, "sigma": 0.5}
    assert resolved["model"]["net_arch"] == [8, 8]
    assert resolved["fitting"]["max_gradient_steps"] is None
    assert resolved["collection"]["n_random_rollouts"] == 3
    # untouched keys keep the preset's; the groups come complete
    assert resolved["planner"]["n_samples"] == planner["n_samples"]
    assert set(resolved["experimental"]) == set(ExperimentalSettings.field_names())
    assert cfg.resolve("quick", path)["preset"] == "quick"  # an explicit preset wins
    assert cfg.resolve()["total_timesteps"] > 0  # the preset's suggested budget


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("n_sample=3", "unknown key 'n_sample'; allowed keys: learning_rate"),
        ("n_samples=300", "unknown key 'n_samples': n_samples is now planner.n_samples"),
        ("planner_kwargs.kappa=5", "planner_kwargs is now planner.kwargs"),
        ("deterministic_planning=null", "deterministic_planning is now evaluation_planner"),
        ("planner.n_sample=3", "unknown key planner.n_sample; planner has: kind, horizon"),
        ("model.n_samples=3", "unknown key model.n_samples \\(n_samples is now planner"),
        ("planner.horizon=abc", "bad value for planner.horizon: planner.horizon must be a "
                                "whole number >= 1, got 'abc'"),
        ("planner.horizon=0", "bad value for planner.horizon"),
        ("planner.kind=ilqr", "planner.kind must be one of \\['mppi', 'cem', 'random'\\]"),
        ("planner=ilqr", "planner is a group of settings.*planner.kind=ilqr"),
        ("planner.kwargs.temp=1", "planner.kwargs has unknown keys \\['temp'\\].*takes: kappa"),
        ("model.net_arch=[0]", "model.net_arch must be a whole number >= 1, got 0"),
        ("fitting.reinitialize_model=maybe", "fitting.reinitialize_model must be true or false"),
        ("fitting.refit_every=-1", "fitting.refit_every must be a whole number >= 0, got -1"),
        ("fitting.refit_epochs=true", "bad value for fitting.refit_epochs"),
        ("fitting.refit_every=5 fitting.reinitialize_model=true",
         "fitting.refit_every > 0 needs reinitialize_model=False"),
        ("experimental.drop_risk_weight=0.2 experimental.drop_risk_classifier=false",
         "drop_risk_weight=0.2 needs a drop-risk classifier, and drop_risk_classifier is False"),
        ("experimental.evaluation_drop_risk_weight=0.2",
         "evaluation_drop_risk_weight=0.2 needs a drop-risk classifier"),
        ("experimental.drop_risk_classifier=maybe", "must be true, false or None"),
        ("collection.action_noise=-0.1", "collection.action_noise must be a finite number >= 0"),
        ("experimental.action_noise_correlation=1", "must be a number in \\[0, 1\\)"),
        ("experimental.action_noise_correlation=0.5", "needs a collection.action_noise > 0"),
        ("planner.kind.x=1", "only a mapping field"),
        ("seed=-1", "bad value for seed: -1 \\(allowed: a whole number >= 0\\)"),
        ("seed.x=1", "seed has no fields"),
        ("a.b.c=1", "unknown key 'a'"),
        ("planner.horizon", "key=value"),
    ],
)  # fmt: skip
def test_bad_keys_and_values_say_what_is_allowed(override, message):
    with pytest.raises(cfg.ConfigError, match=message):
        cfg.resolve("tiny", None, override.split(" "))


def test_every_field_of_every_group_is_reached_by_its_dotted_path():
    """The keys the CLI takes are the settings' own fields: none is left out."""
    for group, cls in group_classes().items():
        for field in dataclasses.fields(cls):
            value = getattr(cls(), field.name)
            path, keys = f"{group}.{field.name}", [group, field.name]
            if isinstance(value, dict):  # a mapping field: one of its keys
                key = {"kwargs": "kappa", "exploration_kwargs": "hold"}[field.name]
                path, value, keys = f"{path}.{key}", 3, [*keys, key]
            value = list(value) if isinstance(value, tuple) else value
            text = f"{path}={json.dumps(value)}"
            found = cfg.resolve("cpu", None, [text])
            for key in keys:
                found = found[key]
            assert found == value, text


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
    assert "unknown key 'n_sample'" in capsys.readouterr().err
    assert main(["train", "PTL-Nope-v0", "--preset", "tiny"]) == 2
    assert "doesn't exist" in capsys.readouterr().err


def test_console_script_help_describes_every_command():
    out = subprocess.run([sys.executable, "-m", "ptl_agents.cli", "--help"], capture_output=True,
                         text=True, check=True).stdout  # fmt: skip
    for command in ("train", "transfer", "evaluate", "render", "merge", "experiment", "demo"):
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
    for name in ("agent.zip", "replay_buffer.npz", "config.yaml", "progress.csv", "results.md"):
        assert (trained / name).exists(), name
    saved = yaml.safe_load((trained / "config.yaml").read_text())
    assert saved["command"] == "train" and saved["env"] == "PTL-Baoding-Big-v0"
    assert (
        saved["preset"] == "tiny" and saved["planner"]["n_samples"] == TINY["planner"]["n_samples"]
    )
    assert list(trained.glob("events.out.tfevents.*"))


def test_transfer_evaluate_render(trained, tmp_path):
    out = tmp_path / "ptl"
    code = main(["transfer", str(trained / "agent.zip"), "PTL-Baoding-Small-v0", *FAST,
                 "--method", "pnn", "--output", str(out)])  # fmt: skip
    assert code == 0
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["method"] == "pnn" and saved["source_buffer"].endswith("replay_buffer.npz")
    assert main(["evaluate", str(out / "agent.zip"), "PTL-Baoding-Small-v0", "--episodes", "1",
                 "--output", str(tmp_path / "eval")]) == 0  # fmt: skip
    rows = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert rows[1]["label"] == "hold pose (zero action)"
    assert main(["render", str(out / "agent.zip"), "PTL-Baoding-Small-v0", "-o",
                 str(tmp_path / "v.mp4"), "--steps", "3"]) == 0  # fmt: skip
    assert (tmp_path / "v.mp4").stat().st_size > 1000


def test_demo_writes_table_plots_video_and_logs(tmp_path, capsys, monkeypatch):
    from ptl_agents.cli import demo

    # without a shipped source the demo trains its own (the shipped one: test_pretrained.py)
    monkeypatch.setattr(demo, "DEMO_SOURCE", "not-shipped")
    # nor a shipped transferred agent: the video is then of the live PTL run
    monkeypatch.setattr(demo, "DEMO_TARGET", "not-shipped")
    out = tmp_path / "demo"
    assert main(["demo", "--preset", "tiny", "--eval-episodes", "1", "--output", str(out)]) == 0
    printed = capsys.readouterr().out
    for name in ("results.md", "results.csv", "curves.png"):
        assert (out / name).exists(), name
    # each verdict is the one the table's rewards give: above the hold pose's or not
    rows = json.loads((out / "results.json").read_text())
    rewards = {row["label"]: row["reward"] for row in rows}
    hold = rewards["hold pose (zero action)"]
    verdicts = {name: "beats" if rewards[name] > hold else "does not beat"
                for name in ("ptl", "scratch")}  # fmt: skip
    # the video says in its name when the episode ended early: 101 frames (the start
    # and 100 steps) unless the balls dropped at the step the name gives
    (video,) = [p for p in out.glob("ptl*.mp4")]
    frames = sum(1 for _ in iio.imiter(video))
    assert video.name == ("ptl.mp4" if frames == 101 else f"ptl-dropped-at-step-{frames - 1}.mp4")
    table = (out / "results.md").read_text()
    assert "| ptl |" in table and "| scratch |" in table and "hold pose" in table
    # the caption says what was evaluated and whether each agent beats the hold pose
    assert table.startswith("Evaluation on PTL-Baoding-Small-v0: 1 deterministic episodes")
    for name, verdict in verdicts.items():  # in the summary printed and in the caption
        assert f"{name}: {verdict} the hold pose" in printed
        assert f"- {name}: {verdict} the hold pose" in table
    assert "one seed: no spread over seeds" in table and "higher is better" in table
    for run in ("source", "ptl", "scratch"):
        assert list((out / run).glob("events.out.tfevents.*")), run


# --- errors a user can cause: exit 2, one line, nothing written ---------------------------
def _fails(capsys, argv: list[str], *facts: str) -> str:
    """Run ``ptl argv``; assert exit 2 and one ``ptl CMD: error:`` line naming ``facts``."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"ptl {argv[0]}: error: "), err
    assert "Traceback" not in err
    for fact in facts:
        assert fact in lines[0], (fact, lines[0])
    return lines[0]


def test_a_file_that_is_no_checkpoint(tmp_path, capsys):
    bad = tmp_path / "agent.zip"
    bad.write_text("not a zip")
    _fails(capsys, ["evaluate", str(bad), "PTL-Baoding-Big-v0", "--output", str(tmp_path / "e")],
           str(bad), "is not a PTLAgent checkpoint")  # fmt: skip
    _fails(capsys, ["render", str(bad), "PTL-Baoding-Big-v0", "-o", str(tmp_path / "v.mp4")],
           "is not a PTLAgent checkpoint")  # fmt: skip
    _fails(capsys, ["evaluate", str(tmp_path / "missing.zip"), "PTL-Baoding-Big-v0"],
           "no checkpoint at", "missing.zip")  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent.zip"]


def test_the_console_script_shows_no_traceback(tmp_path):
    bad = tmp_path / "agent.zip"
    bad.write_text("not a zip")
    done = subprocess.run([sys.executable, "-m", "ptl_agents.cli", "evaluate", str(bad),
                           "PTL-Baoding-Big-v0"], capture_output=True, text=True)  # fmt: skip
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert (
        done.stderr.strip().startswith("ptl evaluate: error: ") and "\n" not in done.stderr.strip()
    )


def test_zero_episodes_and_steps(trained, tmp_path, capsys):
    agent = str(trained / "agent.zip")
    out = tmp_path / "eval"
    _fails(capsys, ["evaluate", agent, "PTL-Baoding-Big-v0", "--episodes", "0", "--output",
                    str(out)], "--episodes must be >= 1, got 0")  # fmt: skip
    _fails(capsys, ["render", agent, "PTL-Baoding-Big-v0", "-o", str(tmp_path / "v.mp4"),
                    "--steps", "0"], "--steps must be >= 1")  # fmt: skip
    assert not out.exists() and not (tmp_path / "v.mp4").exists()


def test_evaluate_on_held_out_episodes(trained, tmp_path, capsys):
    agent = str(trained / "agent.zip")
    out = tmp_path / "eval"
    _fails(capsys, ["evaluate", agent, "PTL-Baoding-Big-v0", "--eval-seed", "-1", "--output",
                    str(out)], "--eval-seed must be >= 0, got -1")  # fmt: skip
    assert not out.exists()
    for seed in ("1000", "7"):
        assert main(["evaluate", agent, "PTL-Baoding-Big-v0", "--episodes", "1", "--eval-seed",
                     seed, "--output", str(out)]) == 0  # fmt: skip
    default = json.loads((out / "results.json").read_text())
    held_out = json.loads((out / "results-seed7.json").read_text())
    assert default[0]["label"] == "agent" and held_out[0]["label"] == "agent (eval seed 7)"
    # other start states: the agent and the hold pose score otherwise
    assert default[0]["mean_final_score"] != held_out[0]["mean_final_score"]
    assert default[1]["reward"] != held_out[1]["reward"]


def test_evaluations_with_other_plans_keep_each_others_files(trained, tmp_path):
    agent = str(trained / "agent.zip")
    out = tmp_path / "eval"
    for kappa in ("5", "7"):
        assert main(["evaluate", agent, "PTL-Baoding-Big-v0", "--episodes", "1", "--plan",
                     f"kwargs.kappa={kappa}", "--output", str(out)]) == 0  # fmt: skip
    labels = {json.loads((out / f"results-plan-kwargs.kappa={k}.json").read_text())[0]["label"]
              for k in ("5", "7")}  # fmt: skip
    assert labels == {"agent (kwargs.kappa=5)", "agent (kwargs.kappa=7)"}


def test_a_shipped_agent_is_evaluated_into_outputs_not_into_the_package(trained):
    import ptl_agents

    shipped = pathlib.Path(ptl_agents.__file__).parent / "pretrained" / "baoding-big" / "agent.zip"
    assert default_evaluate_output(shipped) == pathlib.Path("outputs/evaluate/baoding-big")
    assert default_evaluate_output(trained / "agent.zip") == trained


def test_a_baoding_agent_on_a_cube_env_names_both_shapes(trained, tmp_path, capsys):
    import gymnasium as gym

    cube = gym.make("PTL-Cube-Small-v0")
    baoding = gym.make("PTL-Baoding-Big-v0")
    facts = (f"observations of shape {baoding.observation_space.shape}",
             f"observations of shape {cube.observation_space.shape}")  # fmt: skip
    assert facts[0] != facts[1]
    agent = str(trained / "agent.zip")
    out = tmp_path / "out"
    _fails(capsys, ["evaluate", agent, "PTL-Cube-Small-v0", "--output", str(out)], *facts)
    _fails(capsys, ["transfer", agent, "PTL-Cube-Small-v0", *FAST, "--output", str(out)], *facts)
    _fails(capsys, ["render", agent, "PTL-Cube-Small-v0", "-o", str(out / "v.mp4")], *facts)
    assert not out.exists()


def test_a_discrete_action_env_is_refused_before_writing(tmp_path, capsys):
    out = tmp_path / "run"
    _fails(capsys, ["train", "CartPole-v1", *FAST, "--output", str(out)],
           "CartPole-v1", "Discrete", "continuous Box action space")  # fmt: skip
    assert not out.exists()


@pytest.mark.parametrize("threads", ["-1", "0"])
def test_bad_threads(tmp_path, capsys, threads):
    out = tmp_path / "run"
    _fails(capsys, ["train", "PTL-Baoding-Big-v0", *FAST, "--threads", threads, "--output",
                    str(out)], f"--threads must be >= 1, got {threads}")  # fmt: skip
    assert not out.exists()


def test_an_unknown_env_id_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the default output folder is relative: outputs/train-ENV_ID
    _fails(capsys, ["train", "PTL-Nope-v0", *FAST], "PTL-Nope", "doesn't exist")
    _fails(capsys, ["train", "PTL-Nope-v0", *FAST, "--output", "run"], "doesn't exist")
    assert list(tmp_path.iterdir()) == []


def test_cuda_requested_without_cuda(tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    _fails(capsys, ["train", "PTL-Baoding-Big-v0", *FAST, "--set", "device=cuda", "--output",
                    str(tmp_path / "run")],
           "device 'cuda' requested but torch.cuda.is_available() is False")  # fmt: skip
    assert not (tmp_path / "run").exists()


# --- resuming ----------------------------------------------------------------------------
def test_resume_says_so_refuses_another_config_and_overwrite_starts_afresh(
    trained, tmp_path, capsys
):
    run = tmp_path / "rs"
    shutil.copytree(trained, run)
    with zipfile.ZipFile(run / "agent.zip") as archive:
        steps = json.loads(archive.read("data"))["num_timesteps"]
    rows = len((run / "progress.csv").read_text().splitlines())
    # the same config (a longer budget is allowed): continued, and it says so
    assert main(["train", "PTL-Baoding-Big-v0", *FAST, "--output", str(run)]) == 0
    assert f"resuming run in {run}/ at {steps:,} steps" in capsys.readouterr().out
    assert len((run / "progress.csv").read_text().splitlines()) >= rows  # earlier rows kept
    # another agent: refused, naming each key with its old and new value; nothing rewritten
    agent_stamp = (run / "agent.zip").stat().st_mtime_ns
    config_text = (run / "config.yaml").read_text()
    planner = TINY["planner"]
    line = _fails(capsys, ["train", "PTL-Baoding-Big-v0", *FAST, "--set", "planner.n_samples=64",
                           "--set", "planner.horizon=4", "--output", str(run)],
                  f"planner.horizon: {planner['horizon']} -> 4",
                  f"planner.n_samples: {planner['n_samples']} -> 64", "--overwrite")  # fmt: skip
    assert "total_timesteps" not in line
    assert (run / "config.yaml").read_text() == config_text
    assert (run / "agent.zip").stat().st_mtime_ns == agent_stamp
    # --overwrite: the run's own files go, the user's stay, config.yaml is the new agent's
    (run / "notes.txt").write_text("mine")
    old_events = set(run.glob("events.out.tfevents.*"))
    assert main(["train", "PTL-Baoding-Big-v0", *FAST, "--set", "planner.n_samples=64",
                 "--output", str(run), "--overwrite"]) == 0  # fmt: skip
    assert "resuming" not in capsys.readouterr().out
    assert yaml.safe_load((run / "config.yaml").read_text())["planner"]["n_samples"] == 64
    assert (run / "notes.txt").read_text() == "mine"
    assert not old_events & set(run.glob("events.out.tfevents.*"))


def test_a_resumed_run_takes_new_evaluation_planning(trained, tmp_path):
    from ptl_agents import PTLAgent

    run = tmp_path / "rs"
    shutil.copytree(trained, run)
    overlay = "evaluation_planner={risk_aversion: 2.0, kwargs: {kappa: 5.0}}"
    margin = "experimental.evaluation_drop_margin=0.01"
    assert main(["train", "PTL-Baoding-Big-v0", *FAST, "--set", overlay, "--set", margin,
                 "--output", str(run)]) == 0  # fmt: skip
    agent = PTLAgent.load(run / "agent.zip")
    assert agent.evaluation_planner.changes_from(agent.planner_settings) == {
        "risk_aversion": 2.0, "kwargs": {"kappa": 5.0}}  # fmt: skip
    assert agent.experimental.evaluation_drop_margin == 0.01
    assert agent.policy.planner.kappa != 5.0  # training's planner is untouched
    assert yaml.safe_load((run / "config.yaml").read_text())["evaluation_planner"] == {
        "risk_aversion": 2.0, "kwargs": {"kappa": 5.0}}  # fmt: skip


def test_a_checkpoint_without_its_config_is_not_guessed(trained, tmp_path, capsys):
    run = tmp_path / "rs"
    shutil.copytree(trained, run)
    (run / "config.yaml").unlink()
    _fails(capsys, ["train", "PTL-Baoding-Big-v0", *FAST, "--output", str(run)],
           "no config.yaml", "--overwrite")  # fmt: skip
    assert not (run / "config.yaml").exists()


def test_config_differences_ignore_only_the_run_length():
    from ptl_agents.run_folders import config_differences

    saved = {"env": "A", "planner": {"horizon": 2}, "model": {"net_arch": [16, 16]},
             "total_timesteps": 10, "minutes": None}  # fmt: skip
    same = {"env": "A", "planner": {"horizon": 2}, "model": {"net_arch": (16, 16)},
            "total_timesteps": 99, "minutes": 5}  # fmt: skip
    assert config_differences(saved, same) == []
    assert config_differences(saved, {**same, "env": "B", "seed": 1}) == [
        "env: 'A' -> 'B'", "seed: 0 -> 1"]  # fmt: skip
    # a run key added since (n_envs) had its default in a config.yaml without it
    assert config_differences(saved, {**same, "n_envs": 1}) == []
    assert config_differences(saved, {**same, "n_envs": 2}) == ["n_envs: 1 -> 2"]
    other = {**same, "planner": {"horizon": 3}}
    assert config_differences(saved, other) == ["planner.horizon: 2 -> 3"]
    # a config.yaml of before the settings groups is read grouped
    flat = {"env": "A", "horizon": 2, "net_arch": [16, 16], "total_timesteps": 10}
    assert config_differences(flat, same) == []
    assert config_differences(flat, other) == ["planner.horizon: 2 -> 3"]


# --- the package's face ------------------------------------------------------------------
def test_tiny_is_exported_like_quick_and_cpu():
    import ptl_agents
    from ptl_agents import CPU, QUICK, presets
    from ptl_agents import TINY as exported

    assert exported is presets.TINY and QUICK is presets.QUICK and CPU is presets.CPU
    assert {"TINY", "QUICK", "CPU"} <= set(ptl_agents.__all__)


def test_help_has_no_markup_and_starts_without_heavy_imports():
    code = ("import sys; from ptl_agents.cli import build_parser; p = build_parser(); "
            "subs = p._subparsers._group_actions[0].choices; "
            "print(p.format_help()); [print(s.format_help()) for s in subs.values()]; "
            "heavy = ('torch', 'mujoco', 'stable_baselines3', 'ptl_gym', 'gymnasium'); "
            "print('HEAVY', sorted(m for m in heavy if m in sys.modules))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout  # fmt: skip
    assert "``" not in out and ":class:" not in out and ":func:" not in out
    assert "--overwrite" in out and "--debug" in out
    assert out.strip().endswith("HEAVY []")


# --- experiments ---------------------------------------------------------------------------
def test_experiment_table_and_resume_without_rerunning_finished_cells(tmp_path):
    out = tmp_path / "table1"
    args = ["experiment", "table1", *FAST, "--seeds", "2", "--rows", "0", "5", "--workers", "2",
            "--no-ray", "--output", str(out)]  # fmt: skip
    assert main(args) == 0
    table = json.loads((out / "table1.json").read_text())
    assert [r["label"] for r in table] == ["scratch", "ptl", "hold pose (zero action)"]
    assert table[0]["seeds"] == 2 and table[0]["paper"]["reward"] == "-124.883 ± 65.948"
    assert "The paper's numbers" in (out / "table1.md").read_text()
    cells = sorted(out.glob("cells/PTL-Baoding-Small-v0/*/seed*/cell.json"))
    assert len(cells) == 4
    # "kill" one cell after its last checkpoint but before it finished
    killed = out / "cells" / "PTL-Baoding-Small-v0" / "ptl-priority-1it" / "seed1"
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
    assert len(list(tmp_path.glob("cells/*/*/seed*/cell.json"))) == 2


def _threads_in_worker(tag: str) -> tuple[str, int, str]:
    import os

    import torch

    from ptl_agents.side_by_side import pin_one_thread

    pin_one_thread()
    return tag, torch.get_num_threads(), os.environ["OMP_NUM_THREADS"]


def test_side_by_side_runs_one_thread_each_at_most_one_per_task():
    from ptl_agents.side_by_side import run_side_by_side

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


def test_train_seeds_and_merge_them_into_one_agent(tmp_path, capsys):
    out = tmp_path / "merged"
    assert main(["train", "PTL-Baoding-Big-v0", *FAST, "--seeds", "2", "--merge",
                 "--output", str(out)]) == 0  # fmt: skip
    from ptl_agents import PTLAgent

    merged = PTLAgent.load(out / "merged.zip", device="cpu")
    assert merged.policy.ensemble_size == 2 * TINY["model"]["ensemble_size"]
    labels = [row["label"] for row in json.loads((out / "results.json").read_text())]
    assert labels == ["trained", "merged (2 seeds' members)", "hold pose (zero action)"]
    assert main(["train", "PTL-Baoding-Big-v0", *FAST, "--merge", "--output",
                 str(tmp_path / "one")]) == 2  # fmt: skip
    assert "--seeds N >= 2" in capsys.readouterr().err


@pytest.mark.parametrize("native", [False, True])
def test_train_points_float32_cpus_to_the_cpu_float32_preset(monkeypatch, native):
    from ptl_agents import cli, precision

    monkeypatch.setattr(precision, "native_bfloat16", lambda _t, n=native: (n, "test"))
    monkeypatch.setattr("torch.cuda.is_available", lambda: False)
    hint = cli.preset_hint(cfg.resolve("cpu"))
    assert (hint is not None) == (not native)
    if hint:
        assert "--preset cpu_float32" in hint
    # a run that chose its precision or preset itself gets no advice
    assert cli.preset_hint(cfg.resolve("cpu", None, ["precision=float32"])) is None
    assert cli.preset_hint(cfg.resolve("cpu_float32")) is None
    assert cli.preset_hint(cfg.resolve("quick")) is None


def test_ptl_train_prints_the_hint_before_training(monkeypatch, capsys, tmp_path):
    from ptl_agents import precision, runs

    class TrainingStarted(Exception):
        pass

    def train_run(*_args, **_kwargs):
        raise TrainingStarted

    monkeypatch.setattr(precision, "native_bfloat16", lambda _t: (False, "test"))
    monkeypatch.setattr("torch.cuda.is_available", lambda: False)
    monkeypatch.setattr(runs, "train_run", train_run)
    with pytest.raises(TrainingStarted):
        main(["train", "PTL-Baoding-Big-v0", "--preset", "cpu", "--output", str(tmp_path / "r")])
    assert "--preset cpu_float32" in capsys.readouterr().out
