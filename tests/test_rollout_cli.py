"""``findjax rollout`` through the command line: a tiny batch, no clip (rendering: test_render.py)."""
import json

import pytest


def test_rollout_command_steps_the_workspaces_and_writes_its_result(tmp_path, capsys):
    from findjax.cli import main

    out = tmp_path / "rollout"
    assert main(["rollout", "--workspaces", "2", "--steps", "5", "--no-render", "--out", str(out)]) == 0
    res = json.loads((out / "rollout.json").read_text())
    assert res["num_workspaces"] == 2 and res["control_steps"] == 5 and res["unstable_workspaces"] == 0
    assert res["env_steps_per_s"] > 0 and res["physics_steps_per_s"] == pytest.approx(
        res["env_steps_per_s"] * res["physics_substeps"], rel=0.01)
    assert "clip" not in res and not (out / "rollout.mp4").exists()
    assert "env_steps_per_s" in capsys.readouterr().out
