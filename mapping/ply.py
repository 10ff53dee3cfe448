"""3DGS PLY maps: the INRIA / nerfstudio layout, binary little-endian.

Per vertex: x y z, nx ny nz, f_dc_0..2, f_rest_0..(3*((deg+1)^2-1)-1), opacity (logit), scale_0..2
(log of the 1-sigma semi-axes), rot_0..3 (quaternion w x y z, not necessarily normalised). Extra
properties are ignored on read; missing required ones, a truncated body, a text or big-endian file,
or a malformed header raise `PlyError` with what is wrong.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .gaussians import Gaussians

_TYPES = {
    "char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
    "float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1", "int16": "<i2", "uint16": "<u2",
    "int32": "<i4", "uint32": "<u4", "float32": "<f4", "float64": "<f8",
}
_REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2", "rot_3"]


class PlyError(ValueError):
    """A PLY file that is not a readable 3DGS map; the message says why."""


def read_ply(path: str | Path) -> Gaussians:
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise PlyError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    header = data[:end].decode("ascii", "replace").splitlines()
    body = memoryview(data)[end + len("end_header\n"):]
    fmt, count, props, in_vertex = None, None, [], False
    for line in header[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1] if len(words) > 1 else ""
        elif words[0] == "element":
            in_vertex = len(words) == 3 and words[1] == "vertex"
            if in_vertex:
                count = _int(words[2], path)
            elif count is None:
                raise PlyError(f"{path}: element {words[1:]} before 'vertex' is not supported")
        elif words[0] == "property" and in_vertex:
            if len(words) != 3 or words[1] not in _TYPES:
                raise PlyError(f"{path}: unsupported vertex property line {line!r}")
            props.append((words[2], _TYPES[words[1]]))
    if fmt != "binary_little_endian":
        raise PlyError(f"{path}: format {fmt!r} is not supported (binary_little_endian only)")
    if count is None:
        raise PlyError(f"{path}: no vertex element")
    names = [n for n, _ in props]
    missing = [n for n in _REQUIRED if n not in names]
    if missing:
        raise PlyError(f"{path}: missing vertex properties {missing}")
    dtype = np.dtype(props)
    if len(body) < count * dtype.itemsize:
        raise PlyError(f"{path}: truncated: {count} vertices need {count * dtype.itemsize} bytes, "
                       f"the file has {len(body)}")
    v = np.frombuffer(body, dtype=dtype, count=count)
    rest_names = sorted((n for n in names if n.startswith("f_rest_")), key=lambda n: int(n[7:]))

    def cols(keys):
        return np.stack([v[k].astype(np.float64) for k in keys], axis=1) if keys else np.zeros((count, 0))

    return Gaussians(
        means=cols(["x", "y", "z"]),
        log_scales=cols(["scale_0", "scale_1", "scale_2"]),
        quats_wxyz=cols(["rot_0", "rot_1", "rot_2", "rot_3"]),
        opacity_logits=v["opacity"].astype(np.float64),
        f_dc=cols(["f_dc_0", "f_dc_1", "f_dc_2"]),
        f_rest=cols(rest_names),
    )


def write_ply(path: str | Path, g: Gaussians) -> None:
    """Write the INRIA layout, float32 properties, normals zero."""
    k = len(g)
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(g.f_rest.shape[1])]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    columns = np.concatenate([g.means, np.zeros((k, 3)), g.f_dc, g.f_rest, g.opacity_logits[:, None], g.log_scales,
                              g.quats_wxyz], axis=1).astype("<f4")
    header = "ply\nformat binary_little_endian 1.0\n" f"element vertex {k}\n"
    header += "".join(f"property float {n}\n" for n in names) + "end_header\n"
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(np.ascontiguousarray(columns).tobytes())


def _int(text: str, path) -> int:
    try:
        n = int(text)
    except ValueError:
        raise PlyError(f"{path}: vertex count {text!r} is not an integer") from None
    if n < 0:
        raise PlyError(f"{path}: negative vertex count {n}")
    return n
