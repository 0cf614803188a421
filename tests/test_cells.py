"""A cell's files: written whole, whoever else writes them."""

from __future__ import annotations

import json

from ptl_agents.cells import write_json


def test_write_json_leaves_another_writers_temporary_file_alone(tmp_path):
    path = tmp_path / "cell.json"
    # what another process writing the same file has written so far
    theirs = tmp_path / ".cell.json.tmp"
    theirs.write_text('{"half": ')
    write_json(path, {"reward": 1.0})
    assert json.loads(path.read_text()) == {"reward": 1.0}
    assert theirs.read_text() == '{"half": '  # not taken over, nor moved into place
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == [theirs.name]
