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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

SCENE_DIR = Path(__file__).resolve().parent / "scenes"
SCENE_NAMES: tuple[str, ...] = ("wall", "pillars", "gate", "poles", "room")
POLE_MAX_RADIUS_M = 0.05
TEXTURE_KINDS = ("none", "checker", "stripes")
BACKGROUND_RGB = np.array([0.62, 0.72, 0.85])  # colour of rays that hit nothing (sky / far wall)


class SceneError(ValueError):
    """A scene file or dictionary is malformed; the message names the key and the bad value."""


# --------------------------------------------------------------------------------------------
# small geometry helpers
# --------------------------------------------------------------------------------------------

def quat_wxyz_to_matrix(q) -> np.ndarray:
    """Rotation matrix R (3,3) of a unit quaternion (w, x, y, z); R maps body vectors to world."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def yaw_matrix(yaw_rad: float) -> np.ndarray:
    """Rotation about NED z (down) by yaw: positive yaw turns north towards east."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _col_max(a: np.ndarray) -> np.ndarray:
    """Row-wise max of an (N,k) array, column by column (numpy's axis=1 reductions are slow for
    small k, and these functions run per pixel)."""
    out = a[:, 0].copy()
    for k in range(1, a.shape[1]):
        np.maximum(out, a[:, k], out=out)
    return out


def _col_min(a: np.ndarray) -> np.ndarray:
    out = a[:, 0].copy()
    for k in range(1, a.shape[1]):
        np.minimum(out, a[:, k], out=out)
    return out


def _col_norm(a: np.ndarray) -> np.ndarray:
    out = a[:, 0] * a[:, 0]
    for k in range(1, a.shape[1]):
        out += a[:, k] * a[:, k]
    return np.sqrt(out)


def _col_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (N,3) arrays (either may be (1,3), broadcast)."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _box_sdf_local(q: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Exact signed distance of local points q (N,k) to an axis-aligned box of half extents (k,)."""
    d = np.abs(q) - half
    outside = _col_norm(np.maximum(d, 0.0))
    inside = np.minimum(_col_max(d), 0.0)
    return outside + inside


def _extrude_sdf(d_a: np.ndarray, d_b: np.ndarray) -> np.ndarray:
    """Exact signed distance of a product set A x B from the exact signed distances to A and B."""
    outside = np.hypot(np.maximum(d_a, 0.0), np.maximum(d_b, 0.0))
    return outside + np.minimum(np.maximum(d_a, d_b), 0.0)


def _slab_interval(o: np.ndarray, d: np.ndarray, lo, hi):
    """Ray parameter interval [t0, t1] where lo <= o + t d <= hi (per ray, one axis)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (lo - o) / d
        tb = (hi - o) / d
    t0 = np.minimum(ta, tb)
    t1 = np.maximum(ta, tb)
    parallel = d == 0.0
    if np.any(parallel):
        inside = (o >= lo) & (o <= hi)
        t0 = np.where(parallel, np.where(inside, -np.inf, np.inf), t0)
        t1 = np.where(parallel, np.where(inside, np.inf, -np.inf), t1)
    return t0, t1


def _aabb_interval(o_l: np.ndarray, d_l: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Slab test of rays (local frame) against an axis-aligned box [lo, hi]: (t_in, t_out)."""
    if np.any(d_l == 0.0):  # rays parallel to a face: the careful per-axis path
        t0 = np.full(len(d_l), -np.inf)
        t1 = np.full(len(d_l), np.inf)
        for k in range(3):
            a, b = _slab_interval(o_l[:, k], d_l[:, k], lo[k], hi[k])
            t0 = np.maximum(t0, a)
            t1 = np.minimum(t1, b)
        return t0, t1
    inv = 1.0 / d_l
    ta = (lo - o_l) * inv
    tb = (hi - o_l) * inv
    return _col_max(np.minimum(ta, tb)), _col_min(np.maximum(ta, tb))


def _texture_factor(local: np.ndarray, normal_local: np.ndarray, kind: str, size_m: float
                    ) -> np.ndarray:
    """Brightness factor (N,) of a texture at surface points, primitive-local coordinates.

    The pattern is painted on the surface: the local axis most aligned with the surface normal is
    dropped, so a face lying on a cell boundary of a solid 3-D pattern cannot flicker.
    checker: squares of size_m on the two tangential axes; stripes: horizontal bands of size_m
    (along z) on non-horizontal surfaces.
    """
    if kind == "none":
        return np.ones(len(local))
    a = np.abs(normal_local)
    k = np.where((a[:, 0] >= a[:, 1]) & (a[:, 0] >= a[:, 2]), 0, np.where(a[:, 1] >= a[:, 2], 1, 2))
    cells = np.floor(local / size_m).astype(np.int64)
    if kind == "checker":
        parity = (cells[:, 0] + cells[:, 1] + cells[:, 2] - cells[np.arange(len(k)), k]) & 1
    else:
        parity = np.where(k == 2, 0, cells[:, 2] & 1)
    return np.where(parity == 1, 0.55, 1.0)


# --------------------------------------------------------------------------------------------
# primitives
# --------------------------------------------------------------------------------------------

@dataclass
class Primitive:
    """Common part of all primitives: colour (RGB in [0, 1]) and solid texture."""

    colour: np.ndarray
    texture: str = "none"
    texture_size_m: float = 0.25
    kind: str = field(default="", init=False)

    def signed_distance(self, p: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def ray_intervals(self, o: np.ndarray, d: np.ndarray):
        """Yield (t_in, t_out) per ray for each convex piece of the primitive."""
        raise NotImplementedError  # pragma: no cover

    def to_local(self, p: np.ndarray) -> np.ndarray:
        return p

    def aabb(self) -> tuple[np.ndarray, np.ndarray] | None:
        raise NotImplementedError  # pragma: no cover

    def normal(self, p: np.ndarray, eps_m: float = 1e-5) -> np.ndarray:
        """Outward unit normals (N,3) NED at surface points: the normalised central-difference
        gradient of the exact distance (overridden in closed form where that is simple)."""
        g = np.empty_like(p)
        for k in range(3):
            e = np.zeros(3)
            e[k] = eps_m
            g[:, k] = self.signed_distance(p + e) - self.signed_distance(p - e)
        return g / np.maximum(_col_norm(g), 1e-12)[:, None]

    def bounding_sphere(self) -> tuple[np.ndarray, float] | None:
        """(centre (3,), radius m) enclosing the primitive, for ray culling; None if unbounded."""
        box = self.aabb()
        if box is None:
            return None
        return 0.5 * (box[0] + box[1]), 0.5 * float(np.linalg.norm(box[1] - box[0]))

    def to_local_dir(self, v: np.ndarray) -> np.ndarray:
        """NED directions (N,3) in the primitive's own axes."""
        return v

    def colour_at(self, p: np.ndarray) -> np.ndarray:
        """Textured colour (N,3) RGB in [0,1] at surface points (N,3) NED."""
        n_local = self.to_local_dir(self.normal(p))
        f = _texture_factor(self.to_local(p), n_local, self.texture, self.texture_size_m)
        return np.clip(f[:, None] * self.colour[None, :], 0.0, 1.0)


@dataclass
class Box(Primitive):
    """Oriented box: centre (3,) NED m, size (3,) full edge lengths m, R (3,3) box -> NED."""

    centre: np.ndarray = None
    size: np.ndarray = None
    R: np.ndarray = None

    def __post_init__(self):
        self.kind = "box"
        self.half = 0.5 * self.size

    def to_local(self, p):
        return (p - self.centre) @ self.R

    def to_local_dir(self, v):
        return v @ self.R

    def signed_distance(self, p):
        return _box_sdf_local(self.to_local(p), self.half)

    def ray_intervals(self, o, d):
        yield _aabb_interval(self.to_local(o), d @ self.R, -self.half, self.half)

    def normal(self, p, eps_m: float = 1e-5):
        q = self.to_local(p)
        d = np.abs(q) - self.half
        # the face a surface point lies on is the axis with the largest d (ties: lowest axis)
        x = (d[:, 0] >= d[:, 1]) & (d[:, 0] >= d[:, 2])
        y = ~x & (d[:, 1] >= d[:, 2])
        z = ~x & ~y
        n_local = np.stack([x, y, z], axis=1) * np.where(q >= 0, 1.0, -1.0)
        return n_local @ np.ascontiguousarray(self.R.T)

    def corners(self) -> np.ndarray:
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return self.centre + (signs * self.half) @ self.R.T

    def aabb(self):
        c = self.corners()
        return c.min(axis=0), c.max(axis=0)


@dataclass
class Cylinder(Primitive):
    """Vertical cylinder (axis along NED z): centre (3,) middle of the axis, radius, height, m."""

    centre: np.ndarray = None
    radius: float = 0.0
    height: float = 0.0
    is_pole: bool = False

    def __post_init__(self):
        self.kind = "pole" if self.is_pole else "cylinder"

    def to_local(self, p):
        return p - self.centre

    def signed_distance(self, p):
        q = p - self.centre
        d_radial = np.hypot(q[:, 0], q[:, 1]) - self.radius
        d_axial = np.abs(q[:, 2]) - 0.5 * self.height
        return _extrude_sdf(d_radial, d_axial)

    def ray_intervals(self, o, d):
        q = o - self.centre
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2.0 * (q[:, 0] * d[:, 0] + q[:, 1] * d[:, 1])
        c = q[:, 0] ** 2 + q[:, 1] ** 2 - self.radius ** 2
        disc = b * b - 4.0 * a * c
        vertical = a < 1e-15
        with np.errstate(divide="ignore", invalid="ignore"):
            sq = np.sqrt(np.maximum(disc, 0.0))
            t0 = (-b - sq) / (2.0 * a)
            t1 = (-b + sq) / (2.0 * a)
        miss = (disc < 0.0) & ~vertical
        t0 = np.where(miss, np.inf, t0)
        t1 = np.where(miss, -np.inf, t1)
        t0 = np.where(vertical, np.where(c <= 0.0, -np.inf, np.inf), t0)
        t1 = np.where(vertical, np.where(c <= 0.0, np.inf, -np.inf), t1)
        h = 0.5 * self.height
        z0, z1 = _slab_interval(q[:, 2], d[:, 2], -h, h)
        yield np.maximum(t0, z0), np.minimum(t1, z1)

    def normal(self, p, eps_m: float = 1e-5):
        q = p - self.centre
        rho = np.hypot(q[:, 0], q[:, 1])
        on_cap = np.abs(q[:, 2]) - 0.5 * self.height > rho - self.radius
        radial = np.stack([q[:, 0], q[:, 1], np.zeros(len(q))], 1) / np.maximum(rho, 1e-12)[:, None]
        cap = np.zeros_like(q)
        cap[:, 2] = np.sign(q[:, 2])
        return np.where(on_cap[:, None], cap, radial)

    def aabb(self):
        e = np.array([self.radius, self.radius, 0.5 * self.height])
        return self.centre - e, self.centre + e

    def bounding_sphere(self):
        return self.centre, float(np.hypot(self.radius, 0.5 * self.height))


@dataclass
class Sphere(Primitive):
    """Sphere: centre (3,) NED m, radius m."""

    centre: np.ndarray = None
    radius: float = 0.0

    def __post_init__(self):
        self.kind = "sphere"

    def to_local(self, p):
        return p - self.centre

    def signed_distance(self, p):
        return _col_norm(p - self.centre) - self.radius

    def ray_intervals(self, o, d):
        q = o - self.centre
        b = _col_dot(q, d)  # d is unit, so the quadratic is t^2 + 2 b t + c
        c = _col_dot(q, q) - self.radius ** 2
        disc = b * b - c
        sq = np.sqrt(np.maximum(disc, 0.0))
        miss = disc < 0.0
        yield np.where(miss, np.inf, -b - sq), np.where(miss, -np.inf, -b + sq)

    def normal(self, p, eps_m: float = 1e-5):
        q = p - self.centre
        return q / np.maximum(_col_norm(q), 1e-12)[:, None]

    def aabb(self):
        return self.centre - self.radius, self.centre + self.radius

    def bounding_sphere(self):
        return self.centre, self.radius


@dataclass
class Wall(Primitive):
    """A vertical slab with rectangular through-holes (a gate).

    centre (3,) NED m; width along the wall's own y, height along NED z, thickness along the wall's
    own x (its normal); R (3,3) wall -> NED (a yaw). Holes are (y, z, width, height) in the wall's
    local (y, z) coordinates, m, z down.

    The shape is S x [-t/2, t/2], with S the face rectangle minus the holes. Because the holes lie
    strictly inside the rectangle and are pairwise disjoint, the boundary of S is the union of the
    outer and hole boundaries, so ``max(d_outer, max_i -d_hole_i)`` is the exact 2-D signed distance
    of S, and extruding it (``_extrude_sdf``) is exact in 3-D.
    """

    centre: np.ndarray = None
    width: float = 0.0
    height: float = 0.0
    thickness: float = 0.0
    R: np.ndarray = None
    holes: np.ndarray = None  # (H, 4): y, z, width, height

    def __post_init__(self):
        self.kind = "wall"
        if self.holes is None:
            self.holes = np.zeros((0, 4))
        self.holes = np.asarray(self.holes, dtype=float).reshape(-1, 4)
        self._pieces = self._decompose()

    def solid_boxes_local(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The slab minus its holes as disjoint wall-local boxes (lo (3,), hi (3,)), m."""
        return list(self._pieces)

    def to_local(self, p):
        return (p - self.centre) @ self.R

    def to_local_dir(self, v):
        return v @ self.R

    def face_sdf_2d(self, yz: np.ndarray) -> np.ndarray:
        """Exact signed distance in the wall plane (wall-local y, z) to the face region S."""
        d = _box_sdf_local(yz, np.array([0.5 * self.width, 0.5 * self.height]))
        for hy, hz, hw, hh in self.holes:
            d_hole = _box_sdf_local(yz - np.array([hy, hz]), np.array([0.5 * hw, 0.5 * hh]))
            d = np.maximum(d, -d_hole)
        return d

    def signed_distance(self, p):
        q = self.to_local(p)
        return _extrude_sdf(self.face_sdf_2d(q[:, 1:]), np.abs(q[:, 0]) - 0.5 * self.thickness)

    def _decompose(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Split S x [-t/2, t/2] into disjoint local boxes (lo, hi) for ray casting."""
        ys = {-0.5 * self.width, 0.5 * self.width}
        zs = {-0.5 * self.height, 0.5 * self.height}
        for hy, hz, hw, hh in self.holes:
            ys |= {hy - 0.5 * hw, hy + 0.5 * hw}
            zs |= {hz - 0.5 * hh, hz + 0.5 * hh}
        ys, zs = sorted(ys), sorted(zs)
        t = 0.5 * self.thickness
        pieces = []
        for y0, y1 in zip(ys[:-1], ys[1:]):
            for z0, z1 in zip(zs[:-1], zs[1:]):
                mid = np.array([[0.5 * (y0 + y1), 0.5 * (z0 + z1)]])
                if self.face_sdf_2d(mid)[0] < 0.0:
                    pieces.append((np.array([-t, y0, z0]), np.array([t, y1, z1])))
        return pieces

    def ray_intervals(self, o, d):
        o_l, d_l = self.to_local(o), d @ self.R
        for lo, hi in self._pieces:
            yield _aabb_interval(o_l, d_l, lo, hi)

    def aabb(self):
        half = np.array([0.5 * self.thickness, 0.5 * self.width, 0.5 * self.height])
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        c = self.centre + (signs * half) @ self.R.T
        return c.min(axis=0), c.max(axis=0)


@dataclass
class Ground(Primitive):
    """The ground: the half-space z >= z_m (NED, so below the vehicle)."""

    z_m: float = 0.0

    def __post_init__(self):
        self.kind = "ground"

    def signed_distance(self, p):
        return self.z_m - p[:, 2]

    def ray_intervals(self, o, d):
        yield _slab_interval(o[:, 2], d[:, 2], self.z_m, np.inf)

    def normal(self, p, eps_m: float = 1e-5):
        return np.broadcast_to([0.0, 0.0, -1.0], p.shape).copy()

    def aabb(self):
        return None


# --------------------------------------------------------------------------------------------
# the scene
# --------------------------------------------------------------------------------------------

@dataclass
class Scene:
    """A ground-truth world: name, primitives (list of Primitive), spawn_ned (3,) NED m."""

    name: str
    primitives: list
    spawn_ned: np.ndarray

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

    def _per_primitive(self, points_ned, primitive_index, method: str, missing) -> np.ndarray:
        """Apply primitive.<method> to the points of each primitive (one sort instead of a boolean
        mask per primitive); rows with index -1 get `missing`."""
        p = np.asarray(points_ned, dtype=float).reshape(-1, 3)
        idx = np.asarray(primitive_index).reshape(-1)
        out = np.empty_like(p)
        out[:] = missing
        order = np.argsort(idx, kind="stable")
        sorted_idx = idx[order]
        starts = np.flatnonzero(np.r_[True, sorted_idx[1:] != sorted_idx[:-1]])
        ends = np.r_[starts[1:], len(idx)]
        p_sorted = p[order]
        res = np.empty_like(p)
        res[:] = missing
        for a, b in zip(starts, ends):
            i = sorted_idx[a]
            if i >= 0:
                res[a:b] = getattr(self.primitives[i], method)(p_sorted[a:b])
        out[order] = res
        return out

    def colour_at(self, points_ned, primitive_index) -> np.ndarray:
        """Surface colour (N,3) RGB in [0,1] with texture; background colour where index is -1."""
        return self._per_primitive(points_ned, primitive_index, "colour_at", BACKGROUND_RGB)

    def normal_at(self, points_ned, primitive_index) -> np.ndarray:
        """Outward unit normals (N,3) NED of the hit primitives at surface points; zeros where
        the index is -1."""
        return self._per_primitive(points_ned, primitive_index, "normal", 0.0)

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
