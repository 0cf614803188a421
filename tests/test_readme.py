"""The README's quick start runs as written, at a tiny budget."""

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def _quick_start() -> str:
    text = README.read_text()
    section = text[text.index("## Quick start") :]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_quick_start_trains_saves_and_transfers(tmp_path, monkeypatch):
    code = _quick_start()
    assert "PTLAgent.transfer(" in code and "total_timesteps=4_800" in code
    monkeypatch.chdir(tmp_path)  # it writes its files where it runs
    namespace: dict = {}
    # the budget only: 320 steps are the random phase and one MPC rollout's start
    exec(compile(code.replace("total_timesteps=4_800", "total_timesteps=320"), "README", "exec"),
         namespace)  # fmt: skip
    for name in ("baoding_big.zip", "baoding_big_buffer.npz"):
        assert (tmp_path / name).exists(), name
    target = namespace["target"]
    assert target.num_timesteps >= 320
    assert target.transfer_config["method"] == "ptl"
    assert target.transfer_config["selected_source_trajectories"] >= 1
