"""3DGS PLY maps: round trip, the INRIA layout with degree-3 SH, and clear errors on bad files."""

import numpy as np
import pytest

from mapping.gaussians import Gaussians
from mapping.ply import PlyError, read_ply, write_ply


def _random(k, n_rest, seed=0):
    rng = np.random.default_rng(seed)
    f32 = lambda a: a.astype(np.float32).astype(np.float64)  # noqa: E731 - what float32 storage keeps
    return Gaussians(f32(rng.normal(size=(k, 3))), f32(rng.normal(size=(k, 3)) - 4), f32(rng.normal(size=(k, 4))),
                       f32(rng.normal(size=k)), f32(rng.normal(size=(k, 3))), f32(rng.normal(size=(k, n_rest))))


def test_round_trip_is_bit_exact(tmp_path):
    g = _random(500, 45)
    write_ply(tmp_path / "m.ply", g)
    back = read_ply(tmp_path / "m.ply")
    for name in ("means", "log_scales", "quats_wxyz", "opacity_logits", "f_dc", "f_rest"):
        assert np.array_equal(getattr(back, name), getattr(g, name)), name


def test_inria_layout_with_degree3_sh_loads(tmp_path):
    # 62 properties: x y z nx ny nz f_dc_0..2 f_rest_0..44 opacity scale_0..2 rot_0..3, as INRIA 3DGS writes.
    names = ["x", "y", "z", "nx", "ny", "nz"] + [f"f_dc_{i}" for i in range(3)] + [f"f_rest_{i}" for i in range(45)]
    names += ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    assert len(names) == 62
    k = 7
    vals = np.arange(k * 62, dtype="<f4").reshape(k, 62)
    header = "ply\nformat binary_little_endian 1.0\ncomment written by a trainer\nelement vertex 7\n"
    header += "".join(f"property float {n}\n" for n in names) + "end_header\n"
    (tmp_path / "inria.ply").write_bytes(header.encode() + vals.tobytes())
    g = read_ply(tmp_path / "inria.ply")
    assert len(g) == 7 and g.f_rest.shape == (7, 45)
    np.testing.assert_array_equal(g.quats_wxyz[0], vals[0, 58:62])
    np.testing.assert_array_equal(g.log_scales[1], vals[1, 55:58])
    np.testing.assert_allclose(g.semi_axes(2.0), 2.0 * np.exp(g.log_scales))


@pytest.mark.parametrize(
    "content, match",
    [
        (b"not a ply", "not a PLY"),
        (b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n", "binary_little_endian"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nend_header\n", "missing"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex two\nend_header\n", "not an integer"),
    ],
)
def test_bad_files_give_a_clear_error(tmp_path, content, match):
    (tmp_path / "bad.ply").write_bytes(content)
    with pytest.raises(PlyError, match=match):
        read_ply(tmp_path / "bad.ply")


def test_truncated_file_is_an_error(tmp_path):
    write_ply(tmp_path / "m.ply", _random(10, 0))
    data = (tmp_path / "m.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-5])
    with pytest.raises(PlyError, match="truncated"):
        read_ply(tmp_path / "t.ply")
