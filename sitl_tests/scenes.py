"""Ground-truth scenes for the simulated loopback: primitives with exact distance functions.

Frames and units: everything is in the local NED frame of the vehicle odometry (x north, y east,
z down), metres. The ground is the half-space ``z >= z_ground`` (below the vehicle, since z points
down), so flight altitude is ``z < 0``.

A scene is a YAML file (``sitl_tests/scenes/<name>.yaml``)::

    name: gate
    spawn: [-2.0, 0.0, -1.5]          # a safe start point, NED metres
    primitives:
      - type: ground                  # half-space z >= z
        z: 0.0
        colour: [0.45, 0.45, 0.42]    # RGB in [0, 1]
        texture: {kind: checker, size_m: 0.5}
      - type: box                     # oriented box
        centre: [1.0, 0.5, -0.5]
        size: [0.4, 0.6, 1.0]         # full edge lengths along the box's own x, y, z
        yaw_deg: 30                   # or quat_wxyz: [w, x, y, z] (box -> NED)
        colour: [0.8, 0.3, 0.2]
      - type: cylinder                # vertical cylinder (axis along NED z)
        centre: [2.0, -1.0, -1.0]     # middle of the axis
        radius: 0.2
        height: 2.0
        colour: [0.6, 0.6, 0.6]
      - type: pole                    # a cylinder with radius <= 0.05 m
        centre: [0.0, 1.5, -1.0]
        radius: 0.02
        height: 2.0
        colour: [0.9, 0.9, 0.1]
      - type: sphere
        centre: [0.0, 0.0, -2.0]
        radius: 0.3
        colour: [0.2, 0.5, 0.9]
      - type: wall                    # a slab with rectangular holes (a gate)
        centre: [3.0, 0.0, -1.25]
        width: 4.0                    # along the wall's own y (east at yaw 0)
        height: 2.5                   # along NED z
        thickness: 0.1                # along the wall's own x, its normal (north at yaw 0)
        yaw_deg: 0
        holes:                        # wall-local (y, z) offsets from the wall centre, z down
          - {centre: [0.0, 0.25], size: [1.0, 1.0]}   # [width, height]
        colour: [0.7, 0.7, 0.75]

Every primitive takes ``colour`` (required) and ``texture`` (optional: ``none``, ``checker``,
``stripes``, or a mapping ``{kind, size_m}``). Holes must lie strictly inside their wall and must not
touch each other; this keeps the wall's distance function exact (see ``Wall``).

Exactness of ``Scene.signed_distance``: every primitive's own distance function is exact (the
Euclidean distance to its surface, negative inside). The scene returns their minimum, which is the
exact distance to the union at every point outside all primitives and on their surfaces, so the
collision judge (sign, clearance) is exact. Inside a primitive it is minus the depth into the
deepest primitive; where primitives touch or overlap (a pillar standing on the ground) the true
depth into the union can be larger.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .primitives import (TEXTURE_KINDS, Box, Cylinder, Ground, Primitive, Sphere, Wall,  # noqa: F401
                         _col_dot, quat_wxyz_to_matrix, yaw_matrix)

SCENE_DIR = Path(__file__).resolve().parent / "scenes"
SCENE_NAMES: tuple[str, ...] = ("wall", "pillars", "gate", "poles", "room")
POLE_MAX_RADIUS_M = 0.05
BACKGROUND_RGB = np.array([0.62, 0.72, 0.85])  # colour of rays that hit nothing (sky / far wall)


class SceneError(ValueError):
    """A scene file or dictionary is malformed; the message names the key and the bad value."""


# --------------------------------------------------------------------------------------------
# the scene
# --------------------------------------------------------------------------------------------

@dataclass
class Scene:
    """A ground-truth world: name, primitives (list of Primitive), spawn_ned (3,) NED m."""

    name: str
    primitives: list
    spawn_ned: np.ndarray

    def __post_init__(self):
        self.spawn_ned = np.asarray(self.spawn_ned, dtype=float).reshape(3)

    def signed_distance(self, points_ned: np.ndarray) -> np.ndarray:
        """Signed Euclidean distance (N,) in m of points (N,3) NED to the union; negative inside.

        Exact outside and on surfaces; see the module docstring for points inside overlapping
        primitives.
        """
        p = np.asarray(points_ned, dtype=float).reshape(-1, 3)
        out = np.full(len(p), np.inf)
        for prim in self.primitives:
            np.minimum(out, prim.signed_distance(p), out=out)
        return out

    def raycast(self, origins_ned, dirs_ned, max_range_m) -> tuple[np.ndarray, np.ndarray]:
        """First hit of rays o + t d, t >= 0 (d unit, NED).

        Returns the hit distance t (N,) in m (np.inf if nothing within max_range_m; 0 if the origin
        is inside an obstacle) and the index (N,) into ``primitives`` of the hit (-1 if none).
        """
        o = np.asarray(origins_ned, dtype=float).reshape(-1, 3)
        d = np.asarray(dirs_ned, dtype=float).reshape(-1, 3)
        shared = len(o) == 1  # one origin for all rays (a camera): keep it (1,3) and broadcast
        best = np.full(len(d), np.inf)
        index = np.full(len(d), -1, dtype=np.int64)
        # Nearest primitives first, so that the bounding-sphere test culls most later rays.
        spheres = [prim.bounding_sphere() for prim in self.primitives]
        o_mean = o.mean(axis=0)
        order = sorted(range(len(self.primitives)), key=lambda i: 0.0 if spheres[i] is None
                       else float(np.linalg.norm(spheres[i][0] - o_mean)) - spheres[i][1])
        everything = np.arange(len(d))
        for i in order:
            if spheres[i] is None:
                rays = everything
            else:
                c, rad = spheres[i]
                oc = c - o
                if shared:
                    tca = d @ oc[0]
                    d2 = oc[0] @ oc[0] - tca * tca
                else:
                    tca = _col_dot(oc, d)
                    d2 = _col_dot(oc, oc) - tca * tca
                t_enter = tca - np.sqrt(np.maximum(rad * rad - d2, 0.0))
                cand = ((d2 <= rad * rad) & (tca + rad >= 0.0) & (t_enter < best)
                        & (t_enter <= max_range_m))
                count = np.count_nonzero(cand)
                if count == 0:
                    continue
                # gathering costs more than it saves when most rays are candidates
                rays = everything if count > 0.6 * len(d) else np.flatnonzero(cand)
            full = rays is everything
            o_i = o if (shared or full) else o[rays]
            d_i = d if full else d[rays]
            for t_in, t_out in self.primitives[i].ray_intervals(o_i, d_i):
                t_hit = np.maximum(t_in, 0.0)
                best_i = best if full else best[rays]
                closer = (t_out >= t_hit) & (t_hit < best_i) & (t_hit <= max_range_m)
                if full:
                    np.copyto(best, t_hit, where=closer)
                    np.copyto(index, i, where=closer)
                else:
                    sel = rays[closer]
                    best[sel] = t_hit[closer]
                    index[sel] = i
        return best, index

    def surface_at(self, points_ned, primitive_index) -> tuple[np.ndarray, np.ndarray]:
        """Colour (N,3) RGB in [0,1] with texture and outward unit normal (N,3) NED of the hit
        primitives at surface points; background colour and a zero normal where index is -1."""
        p = np.asarray(points_ned, dtype=float).reshape(-1, 3)
        idx = np.asarray(primitive_index).reshape(-1)
        # one sort, then contiguous runs per primitive: cheaper than a boolean mask per primitive
        order = np.argsort(idx, kind="stable")
        sorted_idx = idx[order]
        starts = np.flatnonzero(np.r_[True, sorted_idx[1:] != sorted_idx[:-1]])
        ends = np.r_[starts[1:], len(idx)]
        p_sorted = p[order]
        colour = np.empty_like(p)
        normal = np.zeros_like(p)
        for a, b in zip(starts, ends):
            i = sorted_idx[a]
            if i < 0:
                colour[a:b] = BACKGROUND_RGB
            else:
                colour[a:b], normal[a:b] = self.primitives[i].surface(p_sorted[a:b])
        colour_out, normal_out = np.empty_like(p), np.empty_like(p)
        colour_out[order], normal_out[order] = colour, normal
        return colour_out, normal_out

    def colour_at(self, points_ned, primitive_index) -> np.ndarray:
        """Surface colour (N,3) RGB in [0,1] with texture; background colour where index is -1."""
        return self.surface_at(points_ned, primitive_index)[0]

    def normal_at(self, points_ned, primitive_index) -> np.ndarray:
        """Outward unit normals (N,3) NED of the hit primitives at surface points; zeros where
        the index is -1."""
        return self.surface_at(points_ned, primitive_index)[1]

    @property
    def bounds_ned(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (min (3,), max (3,)) in NED m of the finite primitives and the spawn
        point, including the ground level (the ground itself is unbounded)."""
        lo, hi = self.spawn_ned.astype(float).copy(), self.spawn_ned.astype(float).copy()
        for prim in self.primitives:
            box = prim.aabb()
            if box is not None:
                lo, hi = np.minimum(lo, box[0]), np.maximum(hi, box[1])
        for prim in self.primitives:
            if isinstance(prim, Ground):
                lo[2], hi[2] = min(lo[2], prim.z_m), max(hi[2], prim.z_m)
        return lo, hi


# --------------------------------------------------------------------------------------------
# loading and validation
# --------------------------------------------------------------------------------------------

_COMMON_KEYS = {"type", "colour", "texture"}
_KEYS = {
    "box": {"centre", "size", "yaw_deg", "quat_wxyz"},
    "cylinder": {"centre", "radius", "height"},
    "pole": {"centre", "radius", "height"},
    "sphere": {"centre", "radius"},
    "wall": {"centre", "width", "height", "thickness", "yaw_deg", "holes"},
    "ground": {"z"},
}


class _Ctx:
    """Error context: 'scene X: primitives[i] (type)'."""

    def __init__(self, where: str):
        self.where = where

    def fail(self, key: str, value, why: str):
        raise SceneError(f"{self.where}: key '{key}' {why}, got {value!r}")


def _vec(ctx: _Ctx, d: dict, key: str, n: int, positive: bool = False, lo=None, hi=None):
    if key not in d:
        ctx.fail(key, None, "is required")
    v = d[key]
    ok = isinstance(v, (list, tuple)) and len(v) == n and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    if not ok:
        ctx.fail(key, v, f"must be a list of {n} finite numbers")
    a = np.asarray(v, dtype=float)
    if positive and np.any(a <= 0):
        ctx.fail(key, v, "must be all > 0")
    if lo is not None and (np.any(a < lo) or np.any(a > hi)):
        ctx.fail(key, v, f"must lie in [{lo}, {hi}]")
    return a


def _num(ctx: _Ctx, d: dict, key: str, positive: bool = False, default=None):
    if key not in d:
        if default is not None:
            return float(default)
        ctx.fail(key, None, "is required")
    v = d[key]
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        ctx.fail(key, v, "must be a finite number")
    if positive and v <= 0:
        ctx.fail(key, v, "must be > 0")
    return float(v)


def _rotation(ctx: _Ctx, d: dict) -> np.ndarray:
    if "yaw_deg" in d and "quat_wxyz" in d:
        ctx.fail("quat_wxyz", d["quat_wxyz"], "cannot be given together with 'yaw_deg'")
    if "quat_wxyz" in d:
        q = _vec(ctx, d, "quat_wxyz", 4)
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            ctx.fail("quat_wxyz", d["quat_wxyz"], "must be a unit quaternion (w, x, y, z)")
        return quat_wxyz_to_matrix(q)
    return yaw_matrix(math.radians(_num(ctx, d, "yaw_deg", default=0.0)))


def _texture(ctx: _Ctx, d: dict) -> tuple[str, float]:
    t = d.get("texture", "none")
    size = 0.25
    if isinstance(t, dict):
        unknown = set(t) - {"kind", "size_m"}
        if unknown:
            ctx.fail("texture", t, f"has unknown keys {sorted(unknown)} (allowed: kind, size_m)")
        size = _num(_Ctx(ctx.where + " texture"), t, "size_m", positive=True, default=0.25)
        t = t.get("kind", "none")
    if t not in TEXTURE_KINDS:
        ctx.fail("texture", t, f"must be one of {TEXTURE_KINDS}")
    return t, size


def _primitive(ctx: _Ctx, d) -> Primitive:
    if not isinstance(d, dict):
        ctx.fail("type", d, "primitive must be a mapping")
    kind = d.get("type")
    if kind not in _KEYS:
        ctx.fail("type", kind, f"must be one of {sorted(_KEYS)}")
    ctx = _Ctx(f"{ctx.where} ({kind})")
    unknown = set(d) - _COMMON_KEYS - _KEYS[kind]
    if unknown:
        key = sorted(unknown)[0]
        ctx.fail(key, d[key], f"is not a {kind} key (allowed: {sorted(_COMMON_KEYS | _KEYS[kind])})")
    colour = _vec(ctx, d, "colour", 3, lo=0.0, hi=1.0)
    texture, tsize = _texture(ctx, d)
    common = dict(colour=colour, texture=texture, texture_size_m=tsize)
    if kind == "box":
        return Box(centre=_vec(ctx, d, "centre", 3), size=_vec(ctx, d, "size", 3, positive=True),
                   R=_rotation(ctx, d), **common)
    if kind in ("cylinder", "pole"):
        r = _num(ctx, d, "radius", positive=True)
        if kind == "pole" and r > POLE_MAX_RADIUS_M:
            ctx.fail("radius", d["radius"], f"of a pole must be <= {POLE_MAX_RADIUS_M} m")
        return Cylinder(centre=_vec(ctx, d, "centre", 3), radius=r,
                        height=_num(ctx, d, "height", positive=True), is_pole=kind == "pole",
                        **common)
    if kind == "sphere":
        return Sphere(centre=_vec(ctx, d, "centre", 3), radius=_num(ctx, d, "radius", positive=True),
                      **common)
    if kind == "ground":
        return Ground(z_m=_num(ctx, d, "z", default=0.0), **common)
    # wall
    width = _num(ctx, d, "width", positive=True)
    height = _num(ctx, d, "height", positive=True)
    holes_raw = d.get("holes", [])
    if not isinstance(holes_raw, list):
        ctx.fail("holes", holes_raw, "must be a list of {centre: [y, z], size: [w, h]}")
    holes = []
    for j, h in enumerate(holes_raw):
        hctx = _Ctx(f"{ctx.where} holes[{j}]")
        if not isinstance(h, dict) or set(h) != {"centre", "size"}:
            hctx.fail("holes", h, "must be a mapping with exactly 'centre' and 'size'")
        c = _vec(hctx, h, "centre", 2)
        s = _vec(hctx, h, "size", 2, positive=True)
        if np.any(np.abs(c) + 0.5 * s >= 0.5 * np.array([width, height])):
            hctx.fail("centre", h["centre"], "hole must lie strictly inside the wall "
                      f"(width {width}, height {height})")
        for k, (oy, oz, ow, oh) in enumerate(holes):
            if abs(c[0] - oy) <= 0.5 * (s[0] + ow) and abs(c[1] - oz) <= 0.5 * (s[1] + oh):
                hctx.fail("centre", h["centre"], f"hole touches or overlaps holes[{k}]")
        holes.append((c[0], c[1], s[0], s[1]))
    return Wall(centre=_vec(ctx, d, "centre", 3), width=width, height=height,
                thickness=_num(ctx, d, "thickness", positive=True), R=_rotation(ctx, d),
                holes=np.array(holes).reshape(-1, 4), **common)


def scene_from_dict(data, source: str = "<dict>") -> Scene:
    """Build and validate a Scene from the YAML structure (see the module docstring)."""
    if not isinstance(data, dict):
        raise SceneError(f"{source}: a scene must be a mapping, got {type(data).__name__}")
    unknown = set(data) - {"name", "spawn", "primitives"}
    if unknown:
        key = sorted(unknown)[0]
        raise SceneError(f"{source}: key '{key}' is not a scene key (allowed: name, spawn, primitives)"
                         f", got {data[key]!r}")
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise SceneError(f"{source}: key 'name' must be a non-empty string, got {name!r}")
    ctx = _Ctx(f"scene '{name}'")
    spawn = _vec(ctx, data, "spawn", 3)
    prims = data.get("primitives")
    if not isinstance(prims, list) or not prims:
        ctx.fail("primitives", prims, "must be a non-empty list")
    primitives = [_primitive(_Ctx(f"scene '{name}': primitives[{i}]"), p) for i, p in enumerate(prims)]
    return Scene(name=name, primitives=primitives, spawn_ned=spawn)


def load_scene(name_or_path: str) -> Scene:
    """Load a named library scene (one of SCENE_NAMES) or a YAML file path."""
    path = Path(name_or_path)
    if name_or_path in SCENE_NAMES or (not path.suffix and not path.exists()):
        path = SCENE_DIR / f"{name_or_path}.yaml"
    if not path.exists():
        raise SceneError(f"no scene named {name_or_path!r} (library: {', '.join(SCENE_NAMES)})")
    with open(path) as f:
        try:
            data = yaml.safe_load(f)
        except yaml.YAMLError as e:
            raise SceneError(f"{path}: not valid YAML: {e}") from e
    return scene_from_dict(data, source=str(path))
