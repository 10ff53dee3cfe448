"""Loading the start map: scene splats, PLY files, and clear errors."""

import numpy as np
import pytest

from companion.perception.map_source import load_map
from mapping.gaussians import Gaussians
from mapping.ply import PlyError, write_ply


def test_scene_map_has_flat_splats_on_the_scene():
    emap = load_map("scene", scene="wall")
    assert len(emap) > 1000 and emap.n_dropped == 0
    assert np.median(emap.scales.min(axis=1)) < 0.01  # flat


def test_ply_map_applies_exp_sigmoid_and_the_confidence_scale(tmp_path):
    g = Gaussians(np.zeros((2, 3)), np.log(np.full((2, 3), 0.1)), np.array([[2.0, 0, 0, 0], [0, 0, 0, 0]]),
                    np.zeros(2), np.zeros((2, 3)), np.zeros((2, 0)))
    write_ply(tmp_path / "m.ply", g)
    emap = load_map("ply", ply_path=str(tmp_path / "m.ply"), confidence_scale=2.0)
    assert len(emap) == 1 and emap.report.n_dropped_zero_quat == 1  # the zero quaternion is dropped
    np.testing.assert_allclose(emap.scales, 0.2, rtol=1e-6)
    np.testing.assert_allclose(emap.opacities, 0.5)


def test_bad_sources_are_clear_errors(tmp_path):
    assert load_map("none") is None
    with pytest.raises(ValueError, match="ply_path"):
        load_map("ply")
    with pytest.raises(ValueError, match="one of"):
        load_map("octomap")
    (tmp_path / "x.ply").write_bytes(b"garbage")
    with pytest.raises(PlyError):
        load_map("ply", ply_path=str(tmp_path / "x.ply"))


def test_a_scene_comes_from_its_provider_and_without_one_is_refused_with_the_reason(monkeypatch):
    from companion.perception import scenes

    assert {"room", "wall", "unseen"} <= set(scenes.scene_names())  # sitl_tests' provider, by its entry point
    with pytest.raises(ValueError, match="not a built-in scene: must be one of .*room"):
        load_map("scene", scene="kitchen")
    monkeypatch.setattr(scenes, "_providers", [])  # a drone without the simulator
    with pytest.raises(ValueError, match="none are installed"):
        load_map("scene", scene="room")
