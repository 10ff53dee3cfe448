"""Observed free space: which voxels some depth ray has passed through, beside the splat map.

The splat map says where surfaces are; it cannot say where the sensor has looked and seen nothing. This
record does (issue 16): a world-aligned grid of `voxel_m` voxels (NED, origin at 0), one bit each,
"observed free". Stored as hashed blocks of 8 x 8 x 8 voxels: a sorted array of block keys and a (n, 8)
array of uint64 masks (512 bits, one per voxel), so memory grows with the observed volume only (64 bytes
per 0.8 m block at 10 cm, 8 bytes of key: a 50 x 50 x 5 m building fully observed is ~25 K blocks,
2 MB) and every update is a few vectorised passes.

Carving a keyframe (`carve_keyframe`): for each valid depth pixel (finite, > 0, not a flying pixel:
`mapping.seeding.consistent_pixels`, whose ray grazes a foreground edge), the ray from the sensor's
centre is free from `min_range_m` to its return less `surface_margin_m`, and never beyond
`max_range_m` (a return further away frees only up to there). An invalid pixel (no return: too far, too
dark, absorbed, or too close) frees nothing unless the sensor model says a missing return means
"nothing within X" (`no_return_free_m`). Each ray is sampled every `voxel_m / 2` and every voxel a
sample falls in is marked: the usual ray-carving approximation (a voxel a ray crossed counts as free
whole); with the ToF's ~0.6 deg pixels, neighbouring rays cross every voxel a ray crosses within its
range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .camera import Keyframe, SensorMount
from .seeding import consistent_pixels

_BLOCK = 8  # voxels per block edge
_BITS = _BLOCK ** 3  # 512 voxels per block: 8 uint64 words
_KEY_BITS = 18  # per axis of a block key: +-2^17 blocks (105 km at 10 cm voxels); key << 9 | bit fits int64
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


@dataclass(frozen=True)
class FreeSpaceConfig:
    """How depth frees space (module docstring). Lengths in m.

    voxel_m: voxel edge. min_range_m, max_range_m: the part of each ray that may be freed.
    surface_margin_m: free space stops this short of a return (covers the depth noise and the voxel a
    surface lies in). no_return_free_m: an invalid pixel frees its ray up to this (0: nothing).
    depth_noise_m, depth_noise_per_m, edge_sigmas: the flying-pixel test's noise model (as seeding's).
    pixel_step: every pixel_step-th row and column is carved.
    """

    voxel_m: float = 0.1
    min_range_m: float = 0.1
    max_range_m: float = 4.0
    surface_margin_m: float = 0.1
    no_return_free_m: float = 0.0
    depth_noise_m: float = 0.01
    depth_noise_per_m: float = 0.0
    edge_sigmas: float = 3.0
    pixel_step: int = 2

    def __post_init__(self):
        for name in ("voxel_m", "max_range_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"FreeSpaceConfig.{name}={v!r} is invalid: must be a finite number > 0")
        for name in ("min_range_m", "surface_margin_m", "no_return_free_m", "depth_noise_m", "depth_noise_per_m",
                     "edge_sigmas"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"FreeSpaceConfig.{name}={v!r} is invalid: must be a finite number >= 0")
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"FreeSpaceConfig.min_range_m={self.min_range_m!r} is invalid: must be < max_range_m")
        if not (isinstance(self.pixel_step, int) and self.pixel_step >= 1):
            raise ValueError(f"FreeSpaceConfig.pixel_step={self.pixel_step!r} is invalid: must be an int >= 1")


class FreeSpace:
    """Observed free voxels (module docstring)."""

    def __init__(self, voxel_m: float = 0.1):
        if not (math.isfinite(voxel_m) and voxel_m > 0):
            raise ValueError(f"voxel_m={voxel_m!r} is invalid: must be a finite number > 0")
        self.voxel_m = float(voxel_m)
        self.block_keys = np.zeros(0, dtype=np.int64)  # sorted
        self.masks = np.zeros((0, _BITS // 64), dtype=np.uint64)

    def __len__(self) -> int:
        """Free voxels."""
        return int(np.unpackbits(self.masks.view(np.uint8)).sum()) if self.masks.size else 0

    @property
    def nbytes(self) -> int:
        return self.block_keys.nbytes + self.masks.nbytes

    # -- voxel addressing -----------------------------------------------------------------------

    def _voxels(self, points: np.ndarray) -> np.ndarray:
        return np.floor(np.asarray(points, dtype=np.float64) / self.voxel_m).astype(np.int64)

    @staticmethod
    def _split(voxels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(block key, bit index in the block) of integer voxel coordinates (n, 3)."""
        block = (voxels >> 3) + _KEY_OFFSET
        if block.size and (block.min() < 0 or block.max() >= 1 << _KEY_BITS):
            raise ValueError("a point is beyond the free-space grid's reach (+-2^17 blocks)")
        key = (block[:, 0] << (2 * _KEY_BITS)) | (block[:, 1] << _KEY_BITS) | block[:, 2]
        local = voxels & (_BLOCK - 1)
        bit = (local[:, 0] * _BLOCK + local[:, 1]) * _BLOCK + local[:, 2]
        return key, bit

    # -- queries and updates --------------------------------------------------------------------

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Whether each point (n, 3) NED lies in an observed free voxel."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.zeros(len(pts), dtype=bool)
        finite = np.isfinite(pts).all(axis=1)
        if not self.block_keys.size or not finite.any():
            return out
        key, bit = self._split(self._voxels(pts[finite]))
        pos = np.searchsorted(self.block_keys, key)
        pos_c = np.minimum(pos, len(self.block_keys) - 1)
        hit = self.block_keys[pos_c] == key
        words = self.masks[pos_c, bit >> 6]
        out[np.flatnonzero(finite)] = hit & (((words >> (bit & 63).astype(np.uint64)) & np.uint64(1)) == 1)
        return out

    def centres(self) -> np.ndarray:
        """Centres (n, 3) NED of the free voxels."""
        if not self.masks.size:
            return np.zeros((0, 3))
        bits = np.unpackbits(self.masks.view(np.uint8), axis=1, bitorder="little").astype(bool)  # (blocks, 512)
        row, bit = np.nonzero(bits)
        key = self.block_keys[row]
        mask = (1 << _KEY_BITS) - 1
        block = np.stack([key >> (2 * _KEY_BITS), (key >> _KEY_BITS) & mask, key & mask], axis=1) - _KEY_OFFSET
        local = np.stack([bit // (_BLOCK * _BLOCK), (bit // _BLOCK) % _BLOCK, bit % _BLOCK], axis=1)
        return (block * _BLOCK + local + 0.5) * self.voxel_m

    def frontier(self) -> tuple[np.ndarray, np.ndarray]:
        """The faces between a free voxel and one that is not: centres (n, 3) NED and outward unit normals
        (n, 3), along the axes. The boundary of what was observed free: beyond each face, space is unknown
        (or a surface the splat map holds)."""
        c = self.centres()
        if not len(c):
            return np.zeros((0, 3)), np.zeros((0, 3))
        centres, normals = [], []
        for axis in range(3):
            for sign in (1.0, -1.0):
                step = np.zeros(3)
                step[axis] = sign * self.voxel_m
                open_face = ~self.contains(c + step)
                centres.append(c[open_face] + step / 2)
                normals.append(np.broadcast_to(step / self.voxel_m, (int(open_face.sum()), 3)))
        return np.concatenate(centres), np.concatenate(normals)

    def mark(self, points: np.ndarray) -> int:
        """Mark the voxels of points (n, 3) NED free; returns how many were not free before."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if not len(pts):
            return 0
        key, bit = self._split(self._voxels(pts))
        ids = np.unique((key << 9) | bit)  # one id per voxel: block key, then the bit in the block
        key, bit = ids >> 9, ids & (_BITS - 1)
        keys = np.union1d(self.block_keys, key)
        masks = np.zeros((len(keys), _BITS // 64), dtype=np.uint64)
        if self.block_keys.size:
            masks[np.searchsorted(keys, self.block_keys)] = self.masks
        rows, word, shift = np.searchsorted(keys, key), bit >> 6, (bit & 63).astype(np.uint64)
        new = int(np.count_nonzero(((masks[rows, word] >> shift) & np.uint64(1)) == 0))
        np.bitwise_or.at(masks, (rows, word), np.left_shift(np.uint64(1), shift))
        self.block_keys, self.masks = keys, masks
        return new

    def carve_rays(self, origin: np.ndarray, directions: np.ndarray, start_m: np.ndarray, end_m: np.ndarray) -> int:
        """Free each ray origin + t d (d unit, (n, 3)) for t in [start_m, end_m] (n,); returns new voxels."""
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        t0 = np.asarray(start_m, dtype=np.float64).reshape(-1)
        t1 = np.asarray(end_m, dtype=np.float64).reshape(-1)
        keep = np.isfinite(d).all(axis=1) & np.isfinite(t0) & np.isfinite(t1) & (t1 > t0)
        d, t0, t1 = d[keep], t0[keep], t1[keep]
        if not len(d):
            return 0
        step = self.voxel_m / 2.0
        n = np.ceil((t1 - t0) / step).astype(np.int64) + 1
        ray = np.repeat(np.arange(len(d)), n)
        first = np.cumsum(n) - n
        k = np.arange(int(n.sum())) - np.repeat(first, n)
        t = np.minimum(t0[ray] + k * step, t1[ray])
        return self.mark(np.asarray(origin, dtype=np.float64) + d[ray] * t[:, None])

    def carve_keyframe(self, keyframe: Keyframe, config: FreeSpaceConfig = FreeSpaceConfig()) -> int:
        """Free what a keyframe's depth observed (module docstring); returns new voxels."""
        if abs(config.voxel_m - self.voxel_m) > 1e-12:
            raise ValueError(f"config.voxel_m={config.voxel_m} differs from this record's {self.voxel_m}")
        cam = keyframe.depth_camera
        k = cam.intrinsics
        z = np.asarray(keyframe.depth_m, dtype=np.float64)
        if z.shape != (k.height, k.width):
            raise ValueError(f"depth image {z.shape} does not match the ToF intrinsics ({k.height}, {k.width})")
        z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
        sigma = config.depth_noise_m + config.depth_noise_per_m * z
        good = consistent_pixels(z, sigma, config.edge_sigmas)
        valid = z > 0
        rays_cam = k.pixel_rays().reshape(k.height, k.width, 3)
        sub = (slice(None, None, config.pixel_step),) * 2
        rays_cam, z, good, valid = rays_cam[sub], z[sub], good[sub], valid[sub]
        norm = np.linalg.norm(rays_cam, axis=2)
        d_world = (rays_cam / norm[..., None]) @ cam.R_world_to_cam  # camera -> NED, unit
        rng = z * norm  # range along the ray
        end = np.where(good, np.minimum(rng - config.surface_margin_m, config.max_range_m), -np.inf)
        end = np.where(~valid, min(config.no_return_free_m, config.max_range_m), end)
        return self.carve_rays(cam.centre_ned, d_world.reshape(-1, 3),
                               np.full(end.size, config.min_range_m), end.reshape(-1))

    # -- storage ---------------------------------------------------------------------------------

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"voxel_m": np.array(self.voxel_m), "block_keys": self.block_keys.copy(), "masks": self.masks.copy()}

    @classmethod
    def from_arrays(cls, arrays) -> FreeSpace:
        """The record `to_arrays` gave; ValueError for anything malformed (a corrupt file)."""
        try:
            voxel_m = float(np.asarray(arrays["voxel_m"]))
            keys = np.asarray(arrays["block_keys"])
            masks = np.asarray(arrays["masks"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a free-space record: {exc}") from None
        out = cls(voxel_m)
        if keys.dtype != np.int64 or keys.ndim != 1 or masks.dtype != np.uint64 or masks.shape != (len(keys), 8):
            raise ValueError("not a free-space record: block keys / masks of the wrong type or shape")
        if keys.size and (np.any(np.diff(keys) <= 0) or keys.min() < 0 or keys.max() >= 1 << (3 * _KEY_BITS)):
            raise ValueError("not a free-space record: block keys not sorted, repeated or out of range")
        out.block_keys, out.masks = keys.copy(), masks.copy()
        return out


def frontier_ellipsoids(free_space: FreeSpace, thickness_m: float = 0.01):
    """The frontier (`FreeSpace.frontier`) as flat ellipsoids the safety filter avoids like surfaces: one disc
    per face, `thickness_m` thin along its normal, with a radius of half the face's diagonal, so the discs of
    a flat frontier overlap and leave no gap (a grid of squares is covered by their circumscribed circles)."""
    from filter import EllipsoidSet

    centres, normals = free_space.frontier()
    radius = free_space.voxel_m / math.sqrt(2.0)
    scales = np.where(np.abs(normals) > 0.5, thickness_m, radius)
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (len(centres), 1))
    return EllipsoidSet(centres, quats, scales, np.ones(len(centres)))


def bench(n_frames: int = 24, config: FreeSpaceConfig = FreeSpaceConfig(), seed: int = 0) -> dict:
    """Carving time per 224x172 ToF keyframe of seeding's benchmark room (6 x 5 x 3 m, 1 cm noise), flown on
    its loop; the record's size at the end. Wall time per keyframe: median_ms, max_ms; voxels, blocks, bytes."""
    import time

    from .seeding import _bench_keyframe, _pinhole

    rng = np.random.default_rng(seed)
    tof, rgb = SensorMount(_pinhole(224, 172, 100.0)), SensorMount(_pinhole(320, 240, 90.0))
    fs = FreeSpace(config.voxel_m)
    times = []
    for i in range(n_frames):
        kf = _bench_keyframe(i, n_frames, tof, rgb, rng)
        t0 = time.perf_counter()
        fs.carve_keyframe(kf, config)
        times.append(time.perf_counter() - t0)
    return {"frames": n_frames, "median_ms": 1e3 * float(np.median(times)), "max_ms": 1e3 * max(times),
            "voxels": len(fs), "blocks": len(fs.block_keys), "bytes": fs.nbytes, "voxel_m": config.voxel_m}
