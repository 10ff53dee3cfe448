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
#: Key differences of a block and its six face neighbours (a key is x << 36 | y << 18 | z).
_NEIGHBOUR_OFFSETS = (0, 1, -1, 1 << _KEY_BITS, -(1 << _KEY_BITS), 1 << (2 * _KEY_BITS), -(1 << (2 * _KEY_BITS)))


@dataclass(frozen=True)
class FreeSpaceConfig:
    """How depth frees space (module docstring). Lengths in m.

    voxel_m: voxel edge. min_range_m, max_range_m: the part of each ray that may be freed.
    surface_margin_m: free space stops this short of a return (covers the depth noise and the voxel a
    surface lies in). no_return_free_m: an invalid pixel frees its ray up to this (0: nothing).
    depth_noise_m, depth_noise_per_m, edge_sigmas: the flying-pixel test's noise model (as seeding's).
    pixel_step: every pixel_step-th row and column is carved; None: the largest step whose neighbouring rays
    are at most a voxel apart at max_range_m (3 for a 224 x 172, 100 deg ToF at 4 m and 10 cm voxels).
    """

    voxel_m: float = 0.1
    min_range_m: float = 0.1
    max_range_m: float = 4.0
    surface_margin_m: float = 0.1
    no_return_free_m: float = 0.0
    depth_noise_m: float = 0.01
    depth_noise_per_m: float = 0.0
    edge_sigmas: float = 3.0
    pixel_step: int | None = None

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
        if self.pixel_step is not None and not (isinstance(self.pixel_step, int) and self.pixel_step >= 1):
            raise ValueError(f"FreeSpaceConfig.pixel_step={self.pixel_step!r} is invalid: must be an int >= 1 or None")

    def step_for(self, intrinsics) -> int:
        """The pixel step to carve a sensor of these intrinsics with (pixel_step)."""
        if self.pixel_step is not None:
            return self.pixel_step
        pixel_rad = 1.0 / max(intrinsics.fx, intrinsics.fy)  # at the centre, where pixels are widest apart
        return max(1, int(self.voxel_m / (self.max_range_m * pixel_rad)))


class FreeSpace:
    """Observed free voxels (module docstring)."""

    def __init__(self, voxel_m: float = 0.1):
        if not (math.isfinite(voxel_m) and voxel_m > 0):
            raise ValueError(f"voxel_m={voxel_m!r} is invalid: must be a finite number > 0")
        self.voxel_m = float(voxel_m)
        self.block_keys = np.zeros(0, dtype=np.int64)  # sorted
        self.masks = np.zeros((0, _BITS // 64), dtype=np.uint64)
        # The frontier per block (`frontier`): block key -> (face centres float32 (n, 3), normals int8 (n, 3)),
        # the blocks whose faces may have changed since (None: all), and the last concatenation.
        self._faces: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._dirty: set[int] | None = None
        self._frontier: tuple[np.ndarray, np.ndarray] | None = None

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
        return self._centres_of(np.arange(len(self.block_keys)))[0]

    def _centres_of(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centres (n, 3) NED of the free voxels of blocks `rows`, and the row of each."""
        if not rows.size:
            return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
        bits = np.unpackbits(self.masks[rows].view(np.uint8), axis=1, bitorder="little").astype(bool)
        row, bit = np.nonzero(bits)
        key = self.block_keys[rows[row]]
        mask = (1 << _KEY_BITS) - 1
        block = np.stack([key >> (2 * _KEY_BITS), (key >> _KEY_BITS) & mask, key & mask], axis=1) - _KEY_OFFSET
        local = np.stack([bit // (_BLOCK * _BLOCK), (bit // _BLOCK) % _BLOCK, bit % _BLOCK], axis=1)
        return (block * _BLOCK + local + 0.5) * self.voxel_m, rows[row]

    def frontier(self) -> tuple[np.ndarray, np.ndarray]:
        """The faces between a free voxel and one that is not: centres (n, 3) NED and outward unit normals
        (n, 3), along the axes. The boundary of what was observed free: beyond each face, space is unknown
        (or a surface the splat map holds).

        Incremental: a face belongs to its free voxel's block and changes only when that block or a
        neighbouring one gains free voxels, so only those blocks are recomputed (`mark` notes them); the
        cost per keyframe is that of the blocks it touched, not of the whole record."""
        if self._frontier is not None:  # nothing marked since
            return self._frontier
        if self._dirty is None:
            rows = np.arange(len(self.block_keys))
            self._faces = {}
        else:
            dirty = np.fromiter(self._dirty, dtype=np.int64, count=len(self._dirty))
            pos = np.minimum(np.searchsorted(self.block_keys, dirty), max(len(self.block_keys) - 1, 0))
            rows = np.unique(pos[self.block_keys[pos] == dirty]) if self.block_keys.size else pos[:0]
        c, row = self._centres_of(rows)
        centres, normals, owner = [], [], []
        for axis in range(3):
            for sign in (1, -1):
                step = np.zeros(3)
                step[axis] = sign * self.voxel_m
                open_face = ~self.contains(c + step)
                centres.append(c[open_face] + step / 2)
                n = np.zeros((int(open_face.sum()), 3), dtype=np.int8)
                n[:, axis] = sign
                normals.append(n)
                owner.append(row[open_face])
        owner = np.concatenate(owner)
        order = np.argsort(owner, kind="stable")
        centres = np.concatenate(centres)[order].astype(np.float32)
        normals = np.concatenate(normals)[order]
        owner = owner[order]
        starts = np.searchsorted(owner, rows)
        ends = np.searchsorted(owner, rows, side="right")
        for r, a, b in zip(rows.tolist(), starts.tolist(), ends.tolist()):
            key = int(self.block_keys[r])
            if b > a:
                self._faces[key] = (centres[a:b], normals[a:b])
            else:
                self._faces.pop(key, None)
        self._dirty = set()
        if self._faces:
            parts = list(self._faces.values())
            self._frontier = (np.concatenate([p[0] for p in parts]).astype(np.float64),
                              np.concatenate([p[1] for p in parts]).astype(np.float64))
        else:
            self._frontier = (np.zeros((0, 3)), np.zeros((0, 3)))
        return self._frontier

    def mark(self, points: np.ndarray) -> int:
        """Mark the voxels of points (n, 3) NED free; returns how many were not free before."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        return self._mark_ids(self._ids(pts)) if len(pts) else 0

    def _ids(self, points: np.ndarray) -> np.ndarray:
        """One int64 per point naming its voxel: block key << 9 | the voxel's bit in the block."""
        return self._ids_of_voxels(self._voxels(points))

    def _ids_of_voxels(self, voxels: np.ndarray) -> np.ndarray:
        key, bit = self._split(voxels)
        return (key << 9) | bit

    def _mark_ids(self, ids: np.ndarray) -> int:
        ids = np.unique(ids)
        key, bit = ids >> 9, ids & (_BITS - 1)
        keys = np.union1d(self.block_keys, key)
        masks = np.zeros((len(keys), _BITS // 64), dtype=np.uint64)
        if self.block_keys.size:
            masks[np.searchsorted(keys, self.block_keys)] = self.masks
        # ids are sorted, so (row, word) pairs come in runs: OR each run's bits into its word.
        cell = np.searchsorted(keys, key) * (_BITS // 64) + (bit >> 6)
        bits = np.left_shift(np.uint64(1), (bit & 63).astype(np.uint64))
        starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
        run_bits = np.bitwise_or.reduceat(bits, starts)
        flat = masks.reshape(-1)
        cells = cell[starts]
        old = flat[cells]
        new = int(np.unpackbits((run_bits & ~old).view(np.uint8)).sum())
        flat[cells] = old | run_bits
        self.block_keys, self.masks = keys, masks
        if new:
            self._frontier = None
            if self._dirty is not None:
                touched = np.unique(key)
                for offset in _NEIGHBOUR_OFFSETS:
                    self._dirty.update((touched + offset).tolist())
        return new

    def mark_ball(self, centre: np.ndarray, radius_m: float) -> int:
        """Mark free every voxel whose centre is within radius_m of centre (3,) NED; returns new voxels."""
        c = np.asarray(centre, dtype=np.float64).reshape(3)
        pts = self._voxel_centres_in_box(c - radius_m, c + radius_m)
        return self.mark(pts[np.linalg.norm(pts - c, axis=1) <= radius_m])

    def mark_column(self, base: np.ndarray, radius_m: float, height_m: float) -> int:
        """Mark free every voxel whose centre is within radius_m of the vertical segment from base (3,) NED up
        height_m (to base z - height_m); returns new voxels."""
        b = np.asarray(base, dtype=np.float64).reshape(3)
        lo, hi = b - [radius_m, radius_m, height_m], b + [radius_m, radius_m, 0.0]
        pts = self._voxel_centres_in_box(lo, hi)
        inside = (np.linalg.norm(pts[:, :2] - b[:2], axis=1) <= radius_m) & (pts[:, 2] <= b[2]) \
            & (pts[:, 2] >= b[2] - height_m)
        return self.mark(pts[inside])

    def _voxel_centres_in_box(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            return np.zeros((0, 3))
        a, b = np.floor(lo / self.voxel_m).astype(np.int64), np.floor(hi / self.voxel_m).astype(np.int64)
        axes = [np.arange(a[i], b[i] + 1) for i in range(3)]
        return (np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3) + 0.5) * self.voxel_m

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
        # Samples t0 + k step, k = 0 .. n - 1, the last one clipped to t1: a (rays, steps) grid, padded where a ray
        # is shorter than the longest (the padding repeats its last sample, and a repeat is dropped below).
        n = np.ceil((t1 - t0) / step).astype(np.int64) + 1
        t = np.minimum(t0[:, None] + step * np.arange(int(n.max()))[None, :], t1[:, None])
        voxels = np.floor((np.asarray(origin, dtype=np.float64) + d[:, None, :] * t[:, :, None])
                          / self.voxel_m).astype(np.int64)
        keep = np.ones(t.shape, dtype=bool)
        keep[:, 1:] = (voxels[:, 1:] != voxels[:, :-1]).any(axis=2)  # a ray's samples in one voxel: once
        ids = self._ids_of_voxels(voxels[keep])
        return self._mark_ids(ids)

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
        sub = (slice(None, None, config.step_for(k)),) * 2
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

    def set_frontier(self, centres: np.ndarray, normals: np.ndarray) -> None:
        """Take a frontier computed before (a saved record's) as this record's, until the next `mark`
        (which recomputes it whole)."""
        self._frontier, self._dirty, self._faces = (centres, normals), None, {}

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
    return discs(*free_space.frontier(), free_space.voxel_m / math.sqrt(2.0), thickness_m)


def discs(centres: np.ndarray, normals: np.ndarray, radius_m: float, thickness_m: float = 0.01):
    """Flat ellipsoids (a `filter.EllipsoidSet`, with its principal frames) of the axis-aligned faces centres
    (n, 3) NED with unit normals (n, 3) along an axis: radius_m across, thickness_m thin."""
    from filter import EllipsoidSet

    normals = np.asarray(normals)
    axis = np.argmax(np.abs(normals), axis=1) if len(normals) else np.zeros(0, dtype=np.int64)
    scales = np.full((len(axis), 3), radius_m)
    scales[np.arange(len(axis)), axis] = thickness_m
    # Principal frames, columns by descending semi-axis: the two in-plane axes, then the normal (cyclic: det +1).
    eye = np.eye(3)
    frames = np.stack([eye[:, [(k + 1) % 3, (k + 2) % 3, k]] for k in range(3)])
    axes_sorted = np.tile([radius_m, radius_m, thickness_m], (len(axis), 1))
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (len(axis), 1))
    return EllipsoidSet(centres, quats, scales, np.ones(len(axis)), principal=(frames[axis], axes_sorted))


def record_path(ply_path: str) -> str:
    """Where the observed-space record of the map saved at ply_path lives: beside it, map.ply -> map.free.npz."""
    root = ply_path[:-4] if ply_path.lower().endswith(".ply") else ply_path
    return root + ".free.npz"


def save(free_space: FreeSpace, path: str) -> None:
    """Write the record and its frontier to path (npz), atomically (a temporary file, then a rename)."""
    import os

    centres, normals = free_space.frontier()
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **free_space.to_arrays(), frontier_centres=centres.astype(np.float32),
                     frontier_normals=normals.astype(np.int8))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load(path: str) -> FreeSpace:
    """The record saved at path, its frontier as saved (computed afresh if it is missing or malformed).
    FileNotFoundError when there is none; ValueError naming the file for anything unreadable."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"observed-space record {path} is unreadable: {type(exc).__name__}: {exc}") from None
    try:
        fs = FreeSpace.from_arrays(arrays)
    except ValueError as exc:
        raise ValueError(f"observed-space record {path}: {exc}") from None
    c, n = arrays.get("frontier_centres"), arrays.get("frontier_normals")
    if (c is not None and n is not None and c.ndim == 2 and c.shape[1:] == (3,) and n.shape == c.shape
            and np.isfinite(c).all() and (np.abs(n).sum(axis=1) == 1).all()):
        fs.set_frontier(c.astype(np.float64), n.astype(np.float64))
    return fs


def bench(n_frames: int = 24, config: FreeSpaceConfig = FreeSpaceConfig(), seed: int = 0) -> dict:
    """Carving time per 224x172 ToF keyframe of seeding's benchmark room (6 x 5 x 3 m, 1 cm noise), flown on
    its loop, and the frontier's update after each (the blocks the keyframe touched); the record's size at the
    end. Wall time per keyframe: median_ms, max_ms (carving), frontier_median_ms, frontier_max_ms; voxels,
    blocks, bytes, frontier_faces."""
    import time

    from .seeding import _bench_keyframe, _pinhole

    rng = np.random.default_rng(seed)
    tof, rgb = SensorMount(_pinhole(224, 172, 100.0)), SensorMount(_pinhole(320, 240, 90.0))
    fs = FreeSpace(config.voxel_m)
    times, frontier_times = [], []
    for i in range(n_frames):
        kf = _bench_keyframe(i, n_frames, tof, rgb, rng)
        t0 = time.perf_counter()
        fs.carve_keyframe(kf, config)
        t1 = time.perf_counter()
        faces = len(fs.frontier()[0])
        frontier_times.append(time.perf_counter() - t1)
        times.append(t1 - t0)
    return {"frames": n_frames, "median_ms": 1e3 * float(np.median(times)), "max_ms": 1e3 * max(times),
            "frontier_median_ms": 1e3 * float(np.median(frontier_times)), "frontier_max_ms": 1e3 * max(frontier_times),
            "voxels": len(fs), "blocks": len(fs.block_keys), "bytes": fs.nbytes, "frontier_faces": faces,
            "voxel_m": config.voxel_m}
