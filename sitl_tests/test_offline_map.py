"""`safer-splat map` and `safer-splat render` on a simulator recording, and their errors."""

import math

import cv2
import numpy as np

from companion.cli import main
from mapping.ply import read_ply
from sitl_tests.scenes import load_scene
from sitl_tests.sensors import SensorRig, record_flight


def _recording(tmp_path):
    rig = SensorRig(load_scene("wall"), seed=0)
    n = 8
    times = [0.5 * i for i in range(n)]
    ps = [np.array([0.0, -0.6 + 0.15 * i, -1.0]) for i in range(n)]
    qs = [np.array([math.cos(0.05 * i), 0, 0, math.sin(0.05 * i)]) for i in range(n)]
    return record_flight(rig, tmp_path / "rec", times, ps, qs)


def test_map_then_render_a_recording(tmp_path, capsys):
    rec = _recording(tmp_path)
    out = tmp_path / "maps" / "wall.ply"
    assert main(["map", "--input", str(rec), "--output", str(out), "--iterations", "3",
                 "--final-iterations", "20", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "held-out PSNR" in text and "completeness" in text
    g = read_ply(out)
    assert len(g) > 100
    # the wall scene's wall faces the spawn point: the map sits on it, not somewhere else
    scene = load_scene("wall")
    assert np.median(np.abs(scene.signed_distance(g.means))) < 0.03
    png = tmp_path / "view.png"
    assert main(["render", str(out), "--pose", "0,0,-1", "--out", str(png), "--width", "64", "--height", "48"]) == 0
    img = cv2.imread(str(png))
    assert img is not None and img.shape == (48, 64, 3)
    assert (img.sum(axis=2) > 0).mean() > 0.3  # the wall covers much of the view (background is black)


def test_map_and_render_errors_exit_2_with_a_message(tmp_path, capsys):
    assert main(["map", "--input", str(tmp_path / "nothing"), "--output", str(tmp_path / "m.ply")]) == 2
    assert "intrinsics" in capsys.readouterr().err
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    assert main(["render", str(bad), "--pose", "0,0,0", "--out", str(tmp_path / "v.png")]) == 2
    assert "binary_little_endian" in capsys.readouterr().err
    assert main(["render", str(bad), "--pose", "0,0", "--out", str(tmp_path / "v.png")]) == 2
    assert "expected x,y,z" in capsys.readouterr().err
