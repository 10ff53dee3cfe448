"""Geometric primitives of the ground-truth scenes, each with an exact distance function.

Frames and units: local NED (x north, y east, z down), metres. A primitive's rotation R maps its
own axes to NED (v_ned = R @ v_local). Every primitive provides, vectorised over points (N,3) or
rays:

- ``signed_distance(p)``: exact Euclidean distance to its surface, negative inside;
- ``ray_intervals(o, d)``: per convex piece, the ray-parameter interval (t_in, t_out) inside it;
- ``normal(p)``: outward unit normal at surface points; ``colour_at(p)``: textured colour;
- ``aabb()`` / ``bounding_sphere()``: bounds for the scene and for ray culling.

The distance functions are the standard closed forms: for a box, |max(q, 0)| + min(max_i q_i, 0)
with q = |p_local| - half; a cylinder or a wall is the product of a 2-D set and an interval,
whose exact distance combines the two exact distances the same way (``_extrude_sdf``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mapping.camera import quat_wxyz_to_matrix  # noqa: F401 - the scenes' helper, re-exported

TEXTURE_KINDS = ("none", "checker", "stripes")

# --------------------------------------------------------------------------------------------
# small geometry helpers
# --------------------------------------------------------------------------------------------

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
    """Common part of all primitives: colour (RGB in [0, 1]) and surface texture (kind, cell m)."""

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

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Textured colour (N,3) RGB in [0,1] and outward unit normal (N,3) NED at surface points."""
        n = self.normal(p)
        f = _texture_factor(self.to_local(p), self.to_local_dir(n), self.texture,
                            self.texture_size_m)
        return np.clip(f[:, None] * self.colour[None, :], 0.0, 1.0), n

    def colour_at(self, p: np.ndarray) -> np.ndarray:
        """Textured colour (N,3) RGB in [0,1] at surface points (N,3) NED."""
        return self.surface(p)[0]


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
