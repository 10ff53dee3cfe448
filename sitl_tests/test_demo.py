"""`safer-splat demo` end to end, short: the report is judged on ground truth and the plot is written."""

import json

import pytest

from companion.cli import main

pytestmark = pytest.mark.timeout(180)


def test_short_demo_on_the_wall_scene_reports_no_collision_and_writes_its_files(tmp_path, capsys):
    rc = main(["demo", "--scene", "wall", "--duration", "8", "--quiet", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    report = json.loads((tmp_path / "report.json").read_text())
    assert rc == 0 and report["collision_ticks"] == 0 and "NO COLLISION" in out
    assert report["min_ground_truth_clearance_m"] >= 0.0
    assert report["interventions"] > 0  # the pilot pushed at the wall and the filter acted
    assert report["setpoints_from_pilot"] > 50
    assert (tmp_path / "demo.png").stat().st_size > 10_000
