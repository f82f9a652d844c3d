"""`urbansg eval --recording FILE` scores the recording's own world, routes and frames: the grid's ground truth
must come from the spec the agents ran on, not from the command's defaults (a re-score of a 1200-frame Oxford
recording without repeating --world and --frames was scored against the default procedural city: ATE 165 m)."""
from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

pytestmark = pytest.mark.timeout(300)

SPEC = "sim:procedural?blocks=3&seed=3&agents=1&frames=30&speed=8&width=96&height=54"


def test_a_recording_is_scored_on_its_own_spec(tmp_path):
    from urbansg.evaluation.record import record, save
    from urbansg.cli import app

    save(record(SPEC, 1, 30), tmp_path / "rec.pkl")
    result = CliRunner().invoke(app, ["eval", "--recording", str(tmp_path / "rec.pkl"), "--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    grid = json.loads((tmp_path / "out" / "grid.json").read_text())
    assert grid["spec"] == SPEC and grid["frames"] == 30
    ate = [r["report"]["ate_m"] for r in grid["results"]]
    assert ate and max(ate) < 1.0, ate  # against the recorded world's ground truth
