"""A synthetic "perfect" Gaussian-splat map of a ground-truth scene: flat Gaussians on every surface.

Frames and units: NED metres. Each Gaussian's rotation is a unit quaternion (w, x, y, z) mapping its
body axes to NED; body x and y are tangent to the surface and body z is the outward surface normal.
Scales are 1-sigma semi-axes in metres (the convention of SPEC section 3).

Layout on a surface. Each flat face (box faces, wall faces and hole tunnels, cylinder caps, the
ground) is covered by a separable grid of spacing <= ``spacing_m`` with tangential semi-axes
``0.75 * local spacing``. A surface point is then within ``2/3`` of a semi-axis of some grid centre
along each tangential axis, so its Mahalanobis radius is at most ``sqrt(2) * 2/3 = 0.94 < 1`` (the
disks cover the surface without gaps; ``0.75 > 1/sqrt(2)`` is what makes the corner of a grid cell
covered). At the edges of a face a uniform grid would overhang the edge by up to a quarter of the
spacing, so each face gets a refined rim (``_cover_1d``): the outermost rows are small splats whose
overhang is at most ``EDGE_OVERHANG_M``, growing geometrically to the interior size in two or three
rows. Curved surfaces (cylinder sides, spheres) use the same rule in angle, with the tangential
spacing also limited so that the curvature sag under a flat splat stays below a quarter of the
normal semi-axis (``SAG_FRACTION``), which keeps both coverage and protrusion within a few mm.

Jitter: means move tangentially by at most ``JITTER_FRACTION`` of their semi-axes (deterministic
from ``seed``), small enough that none of the bounds above is lost.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from filter.ellipsoids import quat_to_matrix

from .primitives import Box, Cylinder, Ground, Sphere, Wall
from .scenes import Scene, scene_from_dict

COVER_FRACTION = 2.0 / 3.0   # a grid centre covers +- this fraction of its semi-axis, per axis
INTERIOR_SEMI_AXIS = 0.75    # tangential semi-axis / grid spacing in the interior of a face
EDGE_OVERHANG_M = 0.001      # how far a rim splat may reach past the edge of its face
JITTER_FRACTION = 0.01       # tangential jitter of means, fraction of the semi-axis
SAG_FRACTION = 0.25          # curvature sag under a flat splat, fraction of the normal semi-axis
MIN_RING = 6                 # fewest splats around any ring (caps, spheres, cylinders)


@dataclass(frozen=True)
class SplatCloud:
    """A Gaussian-splat map.

    means (K,3) float64 m NED; quats (K,4) unit, w,x,y,z order, body->world; scales (K,3) 1-sigma
    semi-axes in m (body x, y tangent, z normal for the synthetic maps); opacities (K,) in [0,1];
    colours (K,3) RGB in [0,1].
    """

    means: np.ndarray
    quats: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray
    colours: np.ndarray

    def __len__(self) -> int:
        return len(self.means)

    def subset(self, index) -> "SplatCloud":
        return SplatCloud(self.means[index], self.quats[index], self.scales[index],
                          self.opacities[index], self.colours[index])

    def translated(self, offset_ned) -> "SplatCloud":
        return SplatCloud(self.means + np.asarray(offset_ned, dtype=float), self.quats, self.scales,
                          self.opacities, self.colours)

    @staticmethod
    def concatenate(clouds) -> "SplatCloud":
        clouds = list(clouds)
        return SplatCloud(*(np.concatenate([getattr(c, f) for c in clouds])
                            for f in ("means", "quats", "scales", "opacities", "colours")))

    def rotations(self) -> np.ndarray:
        """Rotation matrices (K,3,3) body -> NED of the quaternions."""
        return quat_to_matrix(self.quats / np.linalg.norm(self.quats, axis=1, keepdims=True))


# --------------------------------------------------------------------------------------------
# rotations
# --------------------------------------------------------------------------------------------

def matrices_to_quats_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (K,4) w,x,y,z (w >= 0) of proper rotation matrices (K,3,3).

    Shepperd's method: pick the largest of 4w^2, 4x^2, 4y^2, 4z^2 for a well-conditioned division.
    """
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                     1 - m00 - m11 + m22], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((len(R), 4))
    s = 2.0 * np.sqrt(np.maximum(cand[np.arange(len(R)), k], 1e-300))
    for case in range(4):
        m = k == case
        r, sc = R[m], s[m]
        if case == 0:
            q[m] = np.stack([0.25 * sc, (r[:, 2, 1] - r[:, 1, 2]) / sc,
                             (r[:, 0, 2] - r[:, 2, 0]) / sc, (r[:, 1, 0] - r[:, 0, 1]) / sc], 1)
        elif case == 1:
            q[m] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / sc, 0.25 * sc,
                             (r[:, 0, 1] + r[:, 1, 0]) / sc, (r[:, 0, 2] + r[:, 2, 0]) / sc], 1)
        elif case == 2:
            q[m] = np.stack([(r[:, 0, 2] - r[:, 2, 0]) / sc, (r[:, 0, 1] + r[:, 1, 0]) / sc,
                             0.25 * sc, (r[:, 1, 2] + r[:, 2, 1]) / sc], 1)
        else:
            q[m] = np.stack([(r[:, 1, 0] - r[:, 0, 1]) / sc, (r[:, 0, 2] + r[:, 2, 0]) / sc,
                             (r[:, 1, 2] + r[:, 2, 1]) / sc, 0.25 * sc], 1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# --------------------------------------------------------------------------------------------
# 1-D layouts
# --------------------------------------------------------------------------------------------

def _cover_1d(length_m: float, a_max_m: float, overhang_m: float = EDGE_OVERHANG_M):
    """Centres (n,) in [0, L] and semi-axes (n,) covering [0, L] with refined rims at both ends.

    Invariants: every x in [0, L] has a centre p_i with |x - p_i| <= COVER_FRACTION * a_i; no
    splat reaches past either end by more than ``overhang_m``; interior semi-axes are
    ``INTERIOR_SEMI_AXIS * d`` with grid step d <= a_max / INTERIOR_SEMI_AXIS.
    """
    f, L = COVER_FRACTION, float(length_m)
    pos, ax = [], []
    covered = 0.0
    while True:
        a = min(a_max_m, (covered + overhang_m) / (1 - f), (L + overhang_m - covered) / (1 + f))
        p = covered + f * a
        pos.append(p)
        ax.append(a)
        covered = p + f * a
        if covered >= 0.5 * L or a >= a_max_m:
            break
    pos, ax = np.array(pos), np.array(ax)
    if covered >= 0.5 * L:
        return np.concatenate([pos, L - pos[::-1]]), np.concatenate([ax, ax[::-1]])
    gap = L - 2 * covered
    n = max(1, math.ceil(gap * INTERIOR_SEMI_AXIS / a_max_m - 1e-9))
    step = gap / n
    mid = covered + (np.arange(n) + 0.5) * step
    return (np.concatenate([pos, mid, L - pos[::-1]]),
            np.concatenate([ax, np.full(n, INTERIOR_SEMI_AXIS * step), ax[::-1]]))


def _cover_periodic(length_m: float, a_max_m: float, min_count: int = MIN_RING):
    """Centres (n,) and one semi-axis covering a closed loop of the given length (no rims)."""
    n = max(min_count, math.ceil(length_m * INTERIOR_SEMI_AXIS / a_max_m - 1e-9))
    step = length_m / n
    return (np.arange(n) + 0.5) * step, INTERIOR_SEMI_AXIS * step


def _curvature_a_max(radius_m: float, sigma_n_m: float, a_max_m: float, axes_curved: int) -> float:
    """Largest tangential semi-axis whose sag at the edge of its coverage is <= SAG_FRACTION*sigma.

    The sag of a surface of radius r at tangential offset delta is delta^2 / (2 r); over the
    coverage cell the offset is up to (COVER_FRACTION + JITTER_FRACTION) * a along each curved axis.
    """
    reach = COVER_FRACTION + JITTER_FRACTION
    a = math.sqrt(2.0 * radius_m * SAG_FRACTION * sigma_n_m / axes_curved) / reach
    return min(a_max_m, a)


# --------------------------------------------------------------------------------------------
# surface emitters: each returns (means (k,3), axes (k,3,3) with columns u, v, n, scales (k,3))
# --------------------------------------------------------------------------------------------

class _Collector:
    def __init__(self, rng: np.random.Generator, sigma_n_m: float):
        self.rng, self.sigma_n = rng, sigma_n_m
        self.means, self.axes, self.scales, self.prim = [], [], [], []

    def add(self, means, axes, su, sv, prim_index):
        k = len(means)
        self.means.append(means)
        self.axes.append(axes)
        self.scales.append(np.stack([su, sv, np.full(k, self.sigma_n)], axis=1))
        self.prim.append(np.full(k, prim_index))

    def jitter(self, k: int) -> np.ndarray:
        return self.rng.uniform(-JITTER_FRACTION, JITTER_FRACTION, size=(k, 2))

    def rect(self, centre, u, v, half_u, half_v, a_max, prim_index, R=None, origin=None):
        """A flat rectangle centred at `centre` (local), tangent axes u, v (local unit vectors),
        normal u x v; R, origin map local -> NED."""
        pu, au = _cover_1d(2 * half_u, a_max)
        pv, av = _cover_1d(2 * half_v, a_max)
        gu, gv = np.meshgrid(pu - half_u, pv - half_v, indexing="ij")
        su, sv = np.meshgrid(au, av, indexing="ij")
        gu, gv, su, sv = gu.ravel(), gv.ravel(), su.ravel(), sv.ravel()
        j = self.jitter(len(gu))
        gu = gu + j[:, 0] * su
        gv = gv + j[:, 1] * sv
        u, v = np.asarray(u, float), np.asarray(v, float)
        n = np.cross(u, v)
        means = np.asarray(centre, float) + gu[:, None] * u + gv[:, None] * v
        axes = np.stack([u, v, n], axis=1)  # columns
        if R is not None:
            means = origin + means @ R.T
            axes = R @ axes
        self.add(means, np.broadcast_to(axes, (len(means), 3, 3)).copy(), su, sv, prim_index)


def _box(col: _Collector, box: Box, a_max: float, i: int):
    h = box.half
    for k in range(3):
        for sign in (-1.0, 1.0):
            e = np.eye(3)
            u, v = e[(k + 1) % 3], sign * e[(k + 2) % 3]
            col.rect(sign * h[k] * e[k], u, v, h[(k + 1) % 3], h[(k + 2) % 3], a_max, i,
                     R=box.R, origin=box.centre)


def _wall(col: _Collector, wall: Wall, a_max: float, i: int):
    t, W, H = 0.5 * wall.thickness, 0.5 * wall.width, 0.5 * wall.height
    ex, ey, ez = np.eye(3)
    kw = dict(R=wall.R, origin=wall.centre)
    for lo, hi in wall.solid_boxes_local():  # front and back faces, one rectangle per cell
        c, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        for sign in (-1.0, 1.0):
            col.rect(np.array([sign * t, c[1], c[2]]), ey, sign * ez, half[1], half[2], a_max, i,
                     **kw)
    for sign in (-1.0, 1.0):  # outer rim: the two ends and the top/bottom edges
        col.rect(sign * W * ey, ez, sign * ex, H, t, a_max, i, **kw)
        col.rect(sign * H * ez, ex, sign * ey, t, W, a_max, i, **kw)
    for hy, hz, hw, hh in wall.holes:  # hole tunnels, normals pointing into the hole
        for sign in (-1.0, 1.0):
            col.rect(np.array([0.0, hy + sign * 0.5 * hw, hz]), ez, -sign * ex,
                     0.5 * hh, t, a_max, i, **kw)
            col.rect(np.array([0.0, hy, hz + sign * 0.5 * hh]), ex, -sign * ey,
                     t, 0.5 * hw, a_max, i, **kw)


def _disk(col: _Collector, centre, normal_sign: float, radius: float, a_max: float, i: int):
    """A horizontal disk (cylinder cap) with outward normal normal_sign * z (NED)."""
    rho_all, a_rho_all = _cover_1d(2 * radius, a_max)
    rho_all = rho_all - radius
    keep = rho_all > 1e-12  # the design is symmetric about 0: rings at |rho| cover both signs
    rings, a_rho = rho_all[keep], a_rho_all[keep]
    means, axes, su, sv = [], [], [], []
    n = np.array([0.0, 0.0, normal_sign])
    if np.any(np.abs(rho_all) <= 1e-12):  # a splat exactly at the centre
        a0 = a_rho_all[np.argmin(np.abs(rho_all))]
        means.append(np.zeros((1, 3)))
        u = np.array([1.0, 0.0, 0.0])
        axes.append(np.stack([u, np.cross(n, u), n], axis=1)[None])
        su.append([a0])
        sv.append([a0])
    for rho, ar in zip(rings, a_rho):
        outer = rho + COVER_FRACTION * ar
        count = max(MIN_RING * 2, math.ceil(2 * math.pi * outer * INTERIOR_SEMI_AXIS / a_max))
        t = np.linspace(0, 2 * math.pi, 64)
        while True:  # thin the tangential axis until the ellipse stays inside the rim
            at = INTERIOR_SEMI_AXIS * 2 * math.pi * outer / count
            reach = np.hypot(rho + ar * np.cos(t), at * np.sin(t)).max()
            # The rim ring sits at the bound exactly: compare with a rounding tolerance, or whether it
            # passes is decided by the last bit and a failing ring runs to 10000 splats.
            if reach <= radius + EDGE_OVERHANG_M + 1e-12 or count > 10000:
                break
            count = math.ceil(count * 1.2)
        phi = (np.arange(count) + 0.5 + INTERIOR_SEMI_AXIS * col.jitter(count)[:, 0]) * 2 * math.pi / count
        er = np.stack([np.cos(phi), np.sin(phi), np.zeros(count)], axis=1)
        means.append(rho * er)
        ev = np.cross(n, er)
        axes.append(np.stack([er, ev, np.broadcast_to(n, er.shape)], axis=2))
        su.append(np.full(count, ar))
        sv.append(np.full(count, at))
    col.add(np.concatenate(means) + centre, np.concatenate(axes), np.concatenate(su),
            np.concatenate(sv), i)


def _cylinder(col: _Collector, cyl: Cylinder, a_max: float, i: int):
    r, h = cyl.radius, 0.5 * cyl.height
    a_phi_max = _curvature_a_max(r, col.sigma_n, a_max, axes_curved=1)
    phis, a_phi = _cover_periodic(2 * math.pi * r, a_phi_max)
    phis = phis / r
    zs, a_z = _cover_1d(2 * h, a_max)
    P, Z = np.meshgrid(phis, zs - h, indexing="ij")
    AZ = np.broadcast_to(a_z, P.shape)
    P, Z, AZ = P.ravel(), Z.ravel(), AZ.ravel()
    j = col.jitter(len(P))
    P = P + j[:, 0] * a_phi / r
    Z = Z + j[:, 1] * AZ
    er = np.stack([np.cos(P), np.sin(P), np.zeros_like(P)], axis=1)
    ez = np.broadcast_to([0.0, 0.0, 1.0], er.shape)
    ev = np.cross(er, ez)  # u = z, v = n x u, so that u x v = n
    means = cyl.centre + r * er + Z[:, None] * ez
    col.add(means, np.stack([ez, ev, er], axis=2), AZ, np.full(len(P), a_phi), i)
    _disk(col, cyl.centre - [0, 0, h], -1.0, r, a_max, i)  # top cap, normal up (-z in NED)
    _disk(col, cyl.centre + [0, 0, h], 1.0, r, a_max, i)   # bottom cap, normal down


def _sphere(col: _Collector, sph: Sphere, a_max: float, i: int):
    r = sph.radius
    a_m = _curvature_a_max(r, col.sigma_n, a_max, axes_curved=2)
    m = max(MIN_RING, math.ceil(math.pi * r * INTERIOR_SEMI_AXIS / a_m - 1e-9))
    dth = math.pi / m
    means, axes, su, sv = [], [], [], []
    for k in range(m):
        th = (k + 0.5) * dth
        widest = 1.0 if abs(th - math.pi / 2) <= dth / 2 else max(math.sin(th - dth / 2),
                                                                   math.sin(th + dth / 2))
        count = max(MIN_RING, math.ceil(2 * math.pi * r * widest * INTERIOR_SEMI_AXIS / a_m))
        jit = col.jitter(count)
        phi = (np.arange(count) + 0.5 + INTERIOR_SEMI_AXIS * jit[:, 0]) * 2 * math.pi / count
        t = th + INTERIOR_SEMI_AXIS * jit[:, 1] * dth
        st, ct, sp, cp = np.sin(t), np.cos(t), np.sin(phi), np.cos(phi)
        e_r = np.stack([st * cp, st * sp, ct], axis=1)
        e_t = np.stack([ct * cp, ct * sp, -st], axis=1)
        e_p = np.stack([-sp, cp, np.zeros(count)], axis=1)
        means.append(sph.centre + r * e_r)
        axes.append(np.stack([e_t, e_p, e_r], axis=2))
        su.append(np.full(count, INTERIOR_SEMI_AXIS * r * dth))
        sv.append(np.full(count, INTERIOR_SEMI_AXIS * 2 * math.pi * r * widest / count))
    col.add(np.concatenate(means), np.concatenate(axes), np.concatenate(su), np.concatenate(sv), i)


def scene_splats(scene: Scene, spacing_m: float = 0.03, normal_semi_axis_m: float = 0.002,
                 seed: int = 0, include_ground: bool = True) -> SplatCloud:
    """Flat Gaussians on every surface of the scene (see the module docstring for the layout).

    spacing_m: largest grid step on a surface, m; tangential semi-axes are 0.75 * the local step.
    normal_semi_axis_m: semi-axis along the surface normal, m. seed: jitter. include_ground: also
    cover the ground, over the scene's horizontal bounds only.
    Opacity is 1 and the colour is the primitive's textured colour at the mean.
    """
    if spacing_m <= 0 or normal_semi_axis_m <= 0:
        raise ValueError("spacing_m and normal_semi_axis_m must be > 0")
    col = _Collector(np.random.default_rng(seed), normal_semi_axis_m)
    a_max = INTERIOR_SEMI_AXIS * spacing_m
    lo, hi = scene.bounds_ned
    for i, prim in enumerate(scene.primitives):
        if isinstance(prim, Box):
            _box(col, prim, a_max, i)
        elif isinstance(prim, Wall):
            _wall(col, prim, a_max, i)
        elif isinstance(prim, Cylinder):
            _cylinder(col, prim, a_max, i)
        elif isinstance(prim, Sphere):
            _sphere(col, prim, a_max, i)
        elif isinstance(prim, Ground):
            if include_ground:
                c = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), prim.z_m])
                col.rect(c, [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], 0.5 * (hi[0] - lo[0]),
                         0.5 * (hi[1] - lo[1]), a_max, i)
        else:  # pragma: no cover
            raise TypeError(f"no splat layout for {type(prim).__name__}")
    if not col.means:
        empty = np.zeros((0, 3))
        return SplatCloud(empty, np.zeros((0, 4)), empty, np.zeros(0), empty)
    means = np.concatenate(col.means)
    prim_index = np.concatenate(col.prim)
    return SplatCloud(
        means=means,
        quats=matrices_to_quats_wxyz(np.concatenate(col.axes)),
        scales=np.concatenate(col.scales),
        opacities=np.ones(len(means)),
        colours=scene.colour_at(means, prim_index),
    )


# --------------------------------------------------------------------------------------------
# the benchmark world
# --------------------------------------------------------------------------------------------

CELL_SIZE_M = 2.0


def benchmark_cell_primitives(ci: int = 0, cj: int = 0) -> list[dict]:
    """Primitives (scene-dict form) of benchmark cell (ci, cj), centred at (2 ci, 2 cj, .) NED.

    Cell-local layout (offsets from the cell centre, m; every obstacle spans z in [-2, 0]):

    - wall segment: x in [0.65, 0.75], y in [-0.5, 0.5] (1 m wide, 0.1 m thick, facing south)
    - oriented box: centre (-0.6, 0.6, -0.75), size 0.4 x 0.3 x 1.5 (z in [-1.5, 0]), yaw 30 deg
    - cylinder pillar: centre (-0.6, -0.6), radius 0.15
    - thin pole: centre (0.3, 0.7), radius 0.02

    The cell centre is free space; its nearest surface is the wall face 0.65 m north (then the box
    0.67 m, the pillar 0.70 m, the pole 0.74 m), so a trajectory from the origin heading north meets
    the wall of cell (0,0) head-on.
    """
    ox, oy = CELL_SIZE_M * ci, CELL_SIZE_M * cj

    def at(x, y, z):
        return [ox + x, oy + y, z]

    grey = [0.7, 0.7, 0.7]
    return [
        {"type": "wall", "centre": at(0.7, 0.0, -1.0), "width": 1.0, "height": 2.0,
         "thickness": 0.1, "colour": grey},
        {"type": "box", "centre": at(-0.6, 0.6, -0.75), "size": [0.4, 0.3, 1.5], "yaw_deg": 30,
         "colour": [0.6, 0.4, 0.3]},
        {"type": "cylinder", "centre": at(-0.6, -0.6, -1.0), "radius": 0.15, "height": 2.0,
         "colour": [0.5, 0.6, 0.7]},
        {"type": "pole", "centre": at(0.3, 0.7, -1.0), "radius": 0.02, "height": 2.0,
         "colour": [0.9, 0.8, 0.1]},
    ]


def benchmark_world(n_gaussians: int, spacing_m: float = 0.03, seed: int = 0
                    ) -> tuple[Scene, SplatCloud]:
    """A deterministic world of about n_gaussians splats at fixed local density (no ground).

    Identical 2 m x 2 m cells (``benchmark_cell_primitives``) are tiled row-major on a near-square
    grid: cell k sits at (ci, cj) = (k // cols, k % cols), centred at (2 ci, 2 cj) NED, so cell
    (0, 0) is centred on the origin and its geometry and splats are the same for every n. The
    number of cells is round(n / per_cell) (at least 1), so the count is within half a cell of n:
    one cell is 13,992 splats at 3 cm, so n = 15K gives 13,992 (-7%) and n = 1M gives 71 cells,
    993,432 (-0.7%); between about 1.05 and 5 cells the error can exceed 10%. The actual count is
    ``len(cloud)``. For n below one cell, one cell is subsampled deterministically to exactly n.
    """
    if n_gaussians < 1:
        raise ValueError("n_gaussians must be >= 1")
    cell_scene = scene_from_dict({"name": "benchmark_cell", "spawn": [0.0, 0.0, -1.0],
                                  "primitives": benchmark_cell_primitives()})
    cell = scene_splats(cell_scene, spacing_m=spacing_m, seed=seed, include_ground=False)
    per_cell = len(cell)
    if n_gaussians < per_cell:
        keep = np.sort(np.random.default_rng(seed).choice(per_cell, n_gaussians, replace=False))
        return _renamed(cell_scene, "benchmark_1"), cell.subset(keep)
    m = max(1, round(n_gaussians / per_cell))
    cols = math.ceil(math.sqrt(m))
    cells = [(k // cols, k % cols) for k in range(m)]
    prims = [p for ci, cj in cells for p in benchmark_cell_primitives(ci, cj)]
    scene = scene_from_dict({"name": f"benchmark_{m}", "spawn": [0.0, 0.0, -1.0],
                             "primitives": prims})
    cloud = SplatCloud.concatenate(cell.translated([CELL_SIZE_M * ci, CELL_SIZE_M * cj, 0.0])
                                   for ci, cj in cells)
    return scene, cloud


def _renamed(scene: Scene, name: str) -> Scene:
    return Scene(name=name, primitives=scene.primitives, spawn_ned=scene.spawn_ned)
