"""Small deterministic splat maps for the filter tests (flat splats on walls and cylinders, clutter)."""

from __future__ import annotations

import numpy as np

from filter import EllipsoidSet

from .references import random_rotation


def _quat_from_matrix(r: np.ndarray) -> np.ndarray:
    w = np.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def _frames_to_quats(normals: np.ndarray, tangents: np.ndarray) -> np.ndarray:
    """Quaternions whose body x axis is the tangent and z axis the normal."""
    out = np.empty((normals.shape[0], 4))
    for i, (n, t) in enumerate(zip(normals, tangents)):
        b = np.cross(n, t)
        out[i] = _quat_from_matrix(np.stack([t, b, n], axis=1))
    return out


def wall(x_m: float, y_range, z_range, spacing=0.04, thickness=0.002):
    """Flat splats on the plane x = x_m (normal along x)."""
    ys, zs = np.meshgrid(np.arange(*y_range, spacing), np.arange(*z_range, spacing))
    n = ys.size
    means = np.stack([np.full(n, x_m), ys.ravel(), zs.ravel()], 1)
    quats = _frames_to_quats(np.tile([1.0, 0, 0], (n, 1)), np.tile([0.0, 1, 0], (n, 1)))
    scales = np.tile([0.75 * spacing, 0.75 * spacing, thickness], (n, 1))
    return means, quats, scales


def cylinder(cx: float, cy: float, radius: float, z_range, spacing=0.04, thickness=0.002):
    """Flat splats on a vertical cylinder (a pillar, or a thin pole for small radii)."""
    n_around = max(6, int(np.ceil(2 * np.pi * radius / spacing)))
    ang = np.arange(n_around) * 2 * np.pi / n_around
    zs = np.arange(*z_range, spacing)
    a, z = np.meshgrid(ang, zs)
    a, z = a.ravel(), z.ravel()
    normals = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
    tangents = np.tile([0.0, 0.0, 1.0], (a.size, 1))
    means = np.stack([cx + radius * np.cos(a), cy + radius * np.sin(a), z], 1)
    arc = 2 * np.pi * radius / n_around
    scales = np.stack([np.full(a.size, 0.75 * spacing), np.full(a.size, 0.75 * arc), np.full(a.size, thickness)], 1)
    return means, _frames_to_quats(normals, tangents), scales


def clutter(n: int, centre, half_size: float, seed: int):
    """Random ellipsoids of every shape the filter must handle: general, spheres, disks, needles."""
    rng = np.random.default_rng(seed)
    means = np.asarray(centre) + rng.uniform(-half_size, half_size, (n, 3))
    kinds = rng.integers(0, 4, n)
    scales = rng.uniform(0.02, 0.2, (n, 3))
    scales[kinds == 1] = scales[kinds == 1, :1]
    scales[kinds == 2, 2] = 1e-4
    scales[kinds == 3, 1:] = 1e-4
    quats = np.array([_quat_from_matrix(random_rotation(rng)) for _ in range(n)])
    return means, quats, scales


def combine(*parts) -> EllipsoidSet:
    return EllipsoidSet(*(np.concatenate([p[i] for p in parts]) for i in range(3)))
