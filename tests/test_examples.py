"""The example scripts the README and the docs point to run as written, at tiny budgets.

Each runs in this process as ``python examples/<name>.py ...`` would (its ``__main__``),
and must write what it says it writes.
"""

from __future__ import annotations

import json
import pathlib
import runpy
import sys

import imageio.v3 as iio
import pytest

from ptl_gym import SIZED_ENV_IDS as VARIANTS  # the examples' list of env variants

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, *args: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "argv", [str(EXAMPLES / name), *args])
    runpy.run_path(str(EXAMPLES / name), run_name="__main__")


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """A tiny Baoding-Big run made by examples/train_baoding.py."""
    folder = tmp_path_factory.mktemp("train_example") / "run"
    with pytest.MonkeyPatch.context() as patch:
        run_example("train_baoding.py", "--preset", "tiny", "--total-timesteps", "40",
                    "--threads", "1", "--output", str(folder), monkeypatch=patch)  # fmt: skip
    return folder


def test_train_baoding_writes_a_run_folder_of_the_budget(trained_run, capsys):
    from ptl_agents import PTLAgent

    assert {"agent.zip", "replay_buffer.npz", "config.yaml"} <= {
        p.name for p in trained_run.iterdir()
    }
    agent = PTLAgent.load(trained_run / "agent.zip")
    assert agent.num_timesteps == 40


def test_transfer_baoding_transfers_the_run_and_prints_its_evaluation(
    trained_run, tmp_path, capsys, monkeypatch
):
    from ptl_agents import PTLAgent

    output = tmp_path / "target"
    run_example("transfer_baoding.py", "--source", str(trained_run), "--preset", "tiny",
                "--total-timesteps", "30", "--eval-episodes", "1", "--threads", "1",
                "--output", str(output), monkeypatch=monkeypatch)  # fmt: skip
    printed = capsys.readouterr().out
    assert "| ptl (priority) |" in printed and "hold pose" in printed
    target = PTLAgent.load(output / "agent.zip")
    assert target.transfer_config["method"] == "ptl"
    assert target.num_timesteps == 30


def test_evaluate_writes_the_table_of_each_agent(trained_run, tmp_path, capsys, monkeypatch):
    output = tmp_path / "evaluation"
    run_example("evaluate.py", str(trained_run / "agent.zip"), "--env", "PTL-Baoding-Big-v0",
                "--episodes", "1", "--label", "tiny", "--output", str(output),
                monkeypatch=monkeypatch)  # fmt: skip
    written = sorted(p.name for p in output.iterdir())
    assert written and all(name.startswith("results") for name in written)
    assert "| tiny |" in capsys.readouterr().out


def test_reference_policies_prints_a_row_per_policy(capsys, monkeypatch):
    run_example("reference_policies.py", "--episodes", "1", "--env", "PTL-Baoding-Small-v0",
                monkeypatch=monkeypatch)  # fmt: skip
    rows = [line for line in capsys.readouterr().out.splitlines()
            if line.startswith("| PTL-Baoding-Small-v0 |")]  # fmt: skip
    assert [row.split(" | ")[1] for row in rows] == ["zero", "random"]


def test_ground_truth_writes_its_finished_episodes(tmp_path, monkeypatch):
    output = tmp_path / "oracle.jsonl"
    run_example("ground_truth.py", "--env", "PTL-Baoding-Small-v0", "--episodes", "1",
                "--n-samples", "4", "--horizon", "1", "--threads", "1",
                "--output", str(output), monkeypatch=monkeypatch)  # fmt: skip
    lines = [json.loads(line) for line in output.read_text().splitlines()]
    assert lines[0]["settings"]["env"] == "PTL-Baoding-Small-v0"
    assert len(lines) == 2  # the header and the one episode


def test_scene_pictures_renders_every_variant(tmp_path, monkeypatch):
    run_example("scene_pictures.py", "--output", str(tmp_path), "--size", "32",
                monkeypatch=monkeypatch)  # fmt: skip
    for env_id in VARIANTS:
        image = iio.imread(tmp_path / f"{env_id}.png")
        assert image.shape == (32, 32, 3) and image.std() > 0  # a scene, not a blank


def test_random_rollouts_writes_a_video_per_variant_and_the_strip(tmp_path, monkeypatch):
    run_example("random_rollouts.py", "--output", str(tmp_path), "--steps", "3", "--size", "32",
                monkeypatch=monkeypatch)  # fmt: skip
    assert {p.name for p in tmp_path.glob("*.mp4")} == {f"{e}.mp4" for e in VARIANTS}
    strip = iio.imread(tmp_path / "strip.png")
    assert strip.shape == (32 * len(VARIANTS), 32 * 4, 3)
