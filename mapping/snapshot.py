"""Map snapshots in shared memory: the mapping worker publishes, the daemon reads, nobody waits.

One POSIX shared-memory segment of fixed capacity (max Gaussians) holds a global header and
`n_slots` (default 3) slots. A slot is one complete snapshot of the map's geometry, float32:
means (K,3) m NED, quats_wxyz (K,4), semi_axes (K,3) m (exp of the log-scales times the confidence
factor, SPEC.md section 3), opacity (K,) in [0,1], and colours (K,3) in [0,1] (not used by the filter:
they let a restarted worker and a PLY saved from a snapshot keep the map's appearance), and the filter's
view of each Gaussian, computed by the writer so that the daemon does not spend its time on it:
rot_sorted (K,9), the rotation matrix row-major with its columns ordered by descending semi-axis, and
axes_sorted (K,3), those semi-axes; plus the slot header: seq, version, count, checksum, map timestamp
and publish times.

Protocol (one writer, any number of readers; a seqlock per slot):

  writer, version v into slot v % n_slots:   seq = 2v-1 (odd: being written); fence;
      data, count, version, times, checksum; fence; seq = 2v (even: complete); fence; latest = v
  reader:  v = latest; fence; s1 = slot.seq; s1 must be 2v (else the writer has lapped the reader:
      retry with the new latest); fence; consume zero-copy views of the slot; verify the checksum
      over the same views; fence; s2 = slot.seq; accept iff s2 == s1, else retry.

The writer never waits for a reader (no lock is shared: readers only load). A reader never waits
for the writer: it retries only if the writer lapped it, i.e. published `n_slots - 1` further
versions while it was consuming one (the worker publishes at <= 2 Hz by default, so with 3 slots a
consume would have to outlast 1 s; building the EllipsoidSet of 300K Gaussians takes ~55-80 ms on a
2-core CPU; `reader.retries` counts laps). Versions are
64-bit and encoded in seq, so there is no ABA. Killing the writer mid-publish leaves that slot with
an odd seq and `latest` still pointing at the previous, complete slot: nothing is lost, and the next
writer to attach continues at latest + 1.

Why this is correct without C11 atomics (CPython exposes no memory fences):
  * Every seq/latest load and store is one aligned 8-byte access (numpy element of a 64-byte
    aligned header): single-copy atomic on x86-64 and ARMv8.
  * `_fence()` is a release followed by an acquire of a private `threading.Lock`. CPython implements
    those with sem_post/sem_wait (POSIX semaphores, Linux <= 3.12), pthread mutexes (macOS), or
    sequentially consistent atomics (PyMutex, 3.13+); POSIX lists sem_post, sem_wait and the mutex
    calls among the functions that synchronize memory (XBD 4.12), and on ARMv8 a store-release
    followed by a load-acquire is ordered (RCsc), which makes the pair a full barrier. On x86-64 (TSO:
    stores are seen in program order, loads are not reordered with older loads) the protocol needs
    no fence at all; the fence only forbids compiler reordering, which the interpreter's opaque calls
    between bytecodes already prevent.
  * Independently of all that, each slot carries a checksum (wrap-around sum of the float32 words,
    mixed with version, count and timestamp) that the writer computes after writing and the reader
    recomputes over the views it consumed (`verify=True`, the default; ~1.5 ms at 300K). A snapshot
    whose checksum disagrees under a stable seq is never returned (`SnapshotCorruptError` after a few
    attempts), so even a broken fence or a second writer could not hand the filter a mixed map.

"Zero-copy" means: `read(consume)` hands `consume` read-only numpy views straight into the slot
(the reader maps the segment PROT_READ, so a daemon bug cannot scribble on the map). A view is only
valid inside `consume`: the slot is reused `n_slots` publishes later. Whatever `consume` builds is
validated after it returns and thrown away on a torn read. `to_ellipsoid_set` is such a consumer:
`filter.EllipsoidSet` converts to float64 and sanitises, which is the only copy on the path.

Lifecycle and the resource tracker: only the creator registers the segment with multiprocessing's
resource tracker (so it is unlinked if every process of the tree dies). Attaching (writers of a
restarted worker, readers) goes through shm_open directly and does not register: on Python < 3.13,
`SharedMemory(name)` registers every attach, and the attaching process's tracker then unlinks a
segment that others still use, or the shared tracker's set loses the creator's entry (CPython
gh-82300; 3.13 added `track=False` for this). The creator reserves the pages with posix_fallocate,
so a full /dev/shm is a clear error at start instead of a SIGBUS in the worker later.
"""

from __future__ import annotations

import collections
import mmap
import os
import secrets
import struct
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing import resource_tracker
from typing import Callable, TypeVar

import numpy as np

try:
    import _posixshmem
except ImportError:  # pragma: no cover - Windows
    _posixshmem = None

T = TypeVar("T")

MAGIC = int.from_bytes(b"SSPLSNP1", "little")
LAYOUT = 2
NAME_PREFIX = "ssplat_"
#: The map's geometry (the filter's) and colour, as (name, columns); float32 each.
FIELDS = (("means", 3), ("quats_wxyz", 4), ("semi_axes", 3), ("opacity", 1), ("colours", 3), ("rot_sorted", 9),
          ("axes_sorted", 3))
FLOATS_PER_GAUSSIAN = sum(w for _, w in FIELDS)
_ALIGN = 64
_HEADER_WORDS = 16  # global header, uint64
_SLOT_WORDS = 8  # slot header, uint64
# Global header words.
_H_MAGIC, _H_LAYOUT, _H_CAPACITY, _H_SLOTS, _H_SLOT_BYTES, _H_LATEST, _H_GENERATION, _H_WRITER_PID, \
    _H_REFUSED, _H_SIZE, _H_CREATOR_PID = range(11)
# Slot header words (4..7 hold float64 bit patterns).
_S_SEQ, _S_VERSION, _S_COUNT, _S_CHECKSUM, _S_TIMESTAMP, _S_PUB_UNIX, _S_PUB_MONO, _S_PUB_DURATION = range(8)
_MASK64 = (1 << 64) - 1
_MIX = (0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9, 0x27D4EB2F165667C5, 0x85EBCA77C2B2AE63,
        0xD6E8FEB86659FD93, 0xA0761D6478BD642F)  # one odd multiplier per field


class SnapshotError(RuntimeError):
    """A snapshot segment that cannot be used (missing, not a snapshot segment, closed); says why."""


class SnapshotCapacityError(SnapshotError, ValueError):
    """A publish larger than the segment's capacity; nothing was written."""


class SnapshotCorruptError(SnapshotError):
    """A slot whose checksum disagrees with its data under a stable seq (two writers, or memory
    corruption); never returned to a consumer."""


class SnapshotTornError(SnapshotError):
    """The reader was lapped by the writer on every attempt (its consumer is slower than
    `n_slots - 1` publish periods)."""


def segment_bytes(capacity: int, n_slots: int) -> int:
    """Size of a segment, bytes: 128 + n_slots * (64 + ~56 * capacity)."""
    return _HEADER_WORDS * 8 + n_slots * _slot_bytes(capacity)


def _slot_bytes(capacity: int) -> int:
    n = _SLOT_WORDS * 8
    for _, width in FIELDS:
        n += _round_up(capacity * width * 4)
    return n


def _round_up(n: int) -> int:
    return (n + _ALIGN - 1) // _ALIGN * _ALIGN


def _shm_path(name: str) -> str:
    return name if name.startswith("/") else "/" + name


def new_segment_name() -> str:
    """A fresh segment name (short enough for macOS's 31-character limit)."""
    return f"{NAME_PREFIX}{os.getpid()}_{secrets.token_hex(4)}"


class _Fence:
    """A full memory barrier from CPython: release then acquire of a private lock (see the module
    docstring). One per reader/writer object, so it never contends across objects."""

    __slots__ = ("_lock",)

    def __init__(self):
        self._lock = threading.Lock()
        self._lock.acquire()

    def __call__(self) -> None:
        self._lock.release()
        self._lock.acquire()


@dataclass(frozen=True)
class SnapshotMeta:
    """What a read returned: version (1, 2, ...), count, map time timestamp_s (s, the writer's
    clock; the worker uses the newest keyframe's time), when the writer finished publishing
    (published_unix_s: time.time(); published_monotonic_s: time.monotonic(), system-wide on Linux),
    how long the publish took (publish_duration_s) and how many attempts the read needed."""

    version: int
    count: int
    timestamp_s: float
    published_unix_s: float
    published_monotonic_s: float
    publish_duration_s: float
    attempts: int


@dataclass(frozen=True)
class SnapshotView:
    """One snapshot's arrays, each (count, w) float32 (opacity (count,)). From `read`, they are
    read-only views into shared memory, valid only inside the consumer; `copy()` owns them."""

    version: int
    count: int
    timestamp_s: float
    means: np.ndarray
    quats_wxyz: np.ndarray
    semi_axes: np.ndarray
    opacity: np.ndarray
    colours: np.ndarray
    rot_sorted: np.ndarray
    axes_sorted: np.ndarray

    def copy(self) -> "SnapshotView":
        return SnapshotView(self.version, self.count, self.timestamp_s,
                            *(np.array(getattr(self, f)) for f, _ in FIELDS))


class _Segment:
    """A mapped segment: the global header and per-slot header and array views."""

    def __init__(self, name: str, mm: mmap.mmap, writable: bool, fd_stat_size: int):
        self.name = name
        self.mm = mm
        self.writable = writable
        # Validate with plain unpacking first: a failed attach must not leave numpy views that pin the map.
        h = struct.unpack_from(f"<{_HEADER_WORDS}Q", mm, 0)
        if h[_H_MAGIC] != MAGIC:
            raise SnapshotError(f"shared memory segment {name!r} is not a map snapshot segment (bad magic)")
        if h[_H_LAYOUT] != LAYOUT:
            raise SnapshotError(f"snapshot segment {name!r} has layout {h[_H_LAYOUT]}, this code reads {LAYOUT}")
        self.capacity, self.n_slots = h[_H_CAPACITY], h[_H_SLOTS]
        if (self.n_slots < 2 or h[_H_SLOT_BYTES] != _slot_bytes(self.capacity)
                or h[_H_SIZE] != segment_bytes(self.capacity, self.n_slots)
                or fd_stat_size < segment_bytes(self.capacity, self.n_slots)):
            raise SnapshotError(f"snapshot segment {name!r} is corrupt: capacity {self.capacity}, {self.n_slots} slots "
                                f"do not match its size {fd_stat_size} bytes")
        u8 = np.frombuffer(mm, dtype=np.uint8)
        self.header = u8[: _HEADER_WORDS * 8].view(np.uint64)
        self.slots = []
        off = _HEADER_WORDS * 8
        for _ in range(self.n_slots):
            hdr = u8[off: off + _SLOT_WORDS * 8].view(np.uint64)
            fhdr = hdr.view(np.float64)
            pos = off + _SLOT_WORDS * 8
            arrays = {}
            for field, width in FIELDS:
                n = self.capacity * width
                a = u8[pos: pos + n * 4].view(np.float32)
                arrays[field] = a.reshape(self.capacity, width) if width > 1 else a
                pos += _round_up(n * 4)
            self.slots.append((hdr, fhdr, arrays))
            off += _slot_bytes(self.capacity)

    def checksum(self, slot: int, count: int) -> int:
        """Wrap-around sum of the used float32 words of each field, mixed with the slot header."""
        hdr, _, arrays = self.slots[slot]
        total = 0
        for i, (field, width) in enumerate(FIELDS):
            words = arrays[field][:count].reshape(-1).view(np.uint32)
            total += int(np.add.reduce(words, dtype=np.uint64)) * _MIX[i]
        total += int(hdr[_S_VERSION]) * 0x100000001B3 + int(hdr[_S_COUNT]) * 0x1000193 + int(hdr[_S_TIMESTAMP])
        return total & _MASK64

    def close(self) -> None:
        """Unmap. If a caller still holds views (it must not, past its consumer) the mapping stays
        alive until they are garbage; the segment itself is untouched either way."""
        self.header = self.slots = None
        try:
            self.mm.close()
        except BufferError:
            pass
        self.mm = None


def _open(name: str, writable: bool) -> _Segment:
    if _posixshmem is None:  # pragma: no cover
        raise SnapshotError("map snapshots need POSIX shared memory (Linux or macOS)")
    path = _shm_path(name)
    try:
        fd = _posixshmem.shm_open(path, os.O_RDWR if writable else os.O_RDONLY, mode=0o600)
    except FileNotFoundError:
        raise SnapshotError(f"no map snapshot segment {name!r} (the mapping worker's owner has not created it, "
                            f"or it was unlinked)") from None
    try:
        size = os.fstat(fd).st_size
        if size < _HEADER_WORDS * 8:
            raise SnapshotError(f"shared memory segment {name!r} is not a map snapshot segment ({size} bytes)")
        prot = mmap.PROT_READ | (mmap.PROT_WRITE if writable else 0)
        mm = mmap.mmap(fd, size, flags=mmap.MAP_SHARED, prot=prot)
    finally:
        os.close(fd)
    try:
        return _Segment(name.lstrip("/"), mm, writable, size)
    except BaseException:
        mm.close()
        raise


class SnapshotWriter:
    """The single writer of a snapshot segment.

    `SnapshotWriter(name, capacity)` creates the segment and owns it (`unlink()` removes it; the
    resource tracker removes it if the whole process tree dies first). `SnapshotWriter(name,
    create=False)` attaches to an existing one, e.g. in a restarted mapping worker, and continues its
    versions; attaching takes over the writer role (a stale writer's next publish is refused), but
    the owner must still make sure two writers are never alive at once (the takeover check is not
    atomic).

    Args:
        name: segment name (no leading slash); None makes a fresh one (see `.name`).
        capacity: max Gaussians per snapshot (create only). Memory: 104 bytes x capacity x n_slots,
            reserved up front (1M Gaussians, 3 slots: 168 MB of /dev/shm).
        n_slots: 2 or more (create only); see the module docstring for what more slots buy.
    """

    def __init__(self, name: str | None = None, capacity: int | None = None, n_slots: int = 3, *, create: bool = True):
        self.owner = create
        self.n_published = 0
        self.n_refused = 0
        self._fence = _Fence()
        self._seg: _Segment | None = None
        if create:
            if capacity is None or int(capacity) < 1:
                raise ValueError(f"capacity must be a positive number of Gaussians, got {capacity!r}")
            if int(n_slots) < 2:
                raise ValueError(f"n_slots must be >= 2, got {n_slots!r}")
            self._seg = _create(name or new_segment_name(), int(capacity), int(n_slots))
        else:
            if name is None:
                raise ValueError("attaching (create=False) needs the segment's name")
            self._seg = _open(name, writable=True)
            if capacity is not None and int(capacity) != self._seg.capacity:
                seg, self._seg = self._seg, None
                seg.close()
                raise SnapshotError(f"snapshot segment {name!r} has capacity {seg.capacity}, expected {capacity}")
        self._name, self._unlinked = self._seg.name, False
        h = self._seg.header
        h[_H_GENERATION] = int(h[_H_GENERATION]) + 1
        self._generation = int(h[_H_GENERATION])
        h[_H_WRITER_PID] = os.getpid()

    @property
    def name(self) -> str:
        return self._name

    @property
    def capacity(self) -> int:
        return self._segment().capacity

    @property
    def n_slots(self) -> int:
        return self._segment().n_slots

    def latest_version(self) -> int:
        return int(self._segment().header[_H_LATEST])

    def _segment(self) -> _Segment:
        if self._seg is None:
            raise SnapshotError("snapshot writer is closed")
        return self._seg

    def publish(self, means, quats_wxyz, semi_axes, opacity, timestamp_s: float, colours=None,
                in_filter_order: bool = False) -> int:
        """Publish one complete snapshot; returns its version. Never waits for readers.

        Arrays as in the module docstring (any float dtype; stored float32); colours default to grey.
        NaN and degenerate entries are carried as they are: `filter.EllipsoidSet` sanitises them.
        in_filter_order: store the Gaussians permuted into the cell order of the filter's spatial
        index (`filter.pruning.SpatialIndex.in_cell_order`, on the values as stored), so that the
        filter taking this map skips that sort and the permutation of every array (tens of ms at
        300K Gaussians, off the daemon's cores' busiest thread); a map whose entries the filter
        would drop is stored as given.

        Raises:
            SnapshotCapacityError: more Gaussians than the capacity (counted in `n_refused` and in the
                segment header; the previous snapshot stays the latest).
            ValueError: inconsistent shapes. SnapshotError: closed, or another writer took over.
        """
        t0 = time.monotonic()
        seg = self._segment()
        h = seg.header
        if int(h[_H_GENERATION]) != self._generation:
            raise SnapshotError(f"snapshot segment {seg.name!r} was taken over by writer pid {int(h[_H_WRITER_PID])}; "
                                f"this writer (pid {os.getpid()}) must stop publishing")
        src = _check_arrays(means, quats_wxyz, semi_axes, opacity, colours)
        order = _filter_order(src) if in_filter_order else None
        if order is not None:
            # np.take: ~4x faster than a[order] on (K, w) rows.
            src = {field: None if a is None else np.take(a, order, axis=0) for field, a in src.items()}
        src.update(_principal_frames(src["quats_wxyz"], src["semi_axes"]))
        count = src["means"].shape[0]
        if count > seg.capacity:
            self.n_refused += 1
            h[_H_REFUSED] = int(h[_H_REFUSED]) + 1
            raise SnapshotCapacityError(f"snapshot of {count} Gaussians exceeds the segment capacity of "
                                        f"{seg.capacity}; not published (refused {self.n_refused} times); raise the capacity "
                                        f"or prune the map")
        version = int(h[_H_LATEST]) + 1
        slot = version % seg.n_slots
        hdr, fhdr, arrays = seg.slots[slot]
        hdr[_S_SEQ] = 2 * version - 1
        self._fence()
        for field, width in FIELDS:
            dst = arrays[field][:count]
            if src[field] is None:
                dst[...] = 0.5
            else:
                np.copyto(dst, src[field].reshape(dst.shape), casting="same_kind")
        hdr[_S_VERSION] = version
        hdr[_S_COUNT] = count
        fhdr[_S_TIMESTAMP] = float(timestamp_s)
        hdr[_S_CHECKSUM] = seg.checksum(slot, count)
        fhdr[_S_PUB_UNIX] = time.time()
        fhdr[_S_PUB_MONO] = time.monotonic()
        fhdr[_S_PUB_DURATION] = fhdr[_S_PUB_MONO] - t0
        self._fence()
        hdr[_S_SEQ] = 2 * version
        self._fence()
        h[_H_LATEST] = version
        self.n_published += 1
        return version

    def publish_gaussians(self, g, timestamp_s: float, confidence_scale: float = 1.0,
                          in_filter_order: bool = False) -> int:
        """Publish a `mapping.gaussians.Gaussians`: semi-axes = exp(log_scales) * confidence_scale."""
        return self.publish(g.means, g.unit_quats(), g.semi_axes(confidence_scale), g.opacities(), timestamp_s,
                            g.colours(), in_filter_order)

    def close(self) -> None:
        """Unmap (the segment stays for others). Idempotent."""
        if self._seg is not None:
            seg, self._seg = self._seg, None
            seg.close()

    def unlink(self) -> None:
        """Remove the segment's name (mappings that exist stay valid until closed). Idempotent."""
        if not self._unlinked:
            self._unlinked = True
            unlink_segment(self._name, tracked=self.owner)

    def __enter__(self) -> "SnapshotWriter":
        return self

    def __exit__(self, *exc) -> None:
        if self.owner:
            self.unlink()
        self.close()


def _principal_frames(quats_wxyz: np.ndarray, semi_axes: np.ndarray) -> dict:
    """The filter's view of each Gaussian, computed here so the daemon does not have to: rotation
    matrices (K,3,3) with their columns ordered by descending semi-axis, and those semi-axes (K,3).
    From normalised quaternions, so the rotations are orthonormal (a zero or non-finite quaternion
    gives non-finite rows, which the filter drops)."""
    from filter.ellipsoids import quat_to_matrix, sort_axes_descending

    q = np.asarray(quats_wxyz, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
    rot, axes = sort_axes_descending(quat_to_matrix(q), np.asarray(semi_axes, dtype=np.float64))
    return {"rot_sorted": rot.reshape(-1, 9), "axes_sorted": axes}


def _filter_order(src: dict) -> np.ndarray | None:
    """The permutation into the filter's cell order of the map in `src`, computed on the float32
    values a reader will see (the filter's bounding radius is the largest semi-axis; rounding to
    float32 keeps which one that is); None if it is in that order already or has rows the filter
    drops (non-finite, a semi-axis that is not positive, a zero quaternion)."""
    from filter.ellipsoids import MIN_SEMI_AXIS_M
    from filter.pruning import SpatialIndex

    means = np.asarray(src["means"], dtype=np.float32).astype(np.float64)
    semi = np.asarray(src["semi_axes"], dtype=np.float32)
    quats = np.asarray(src["quats_wxyz"], dtype=np.float32).astype(np.float64)
    opacity = np.asarray(src["opacity"], dtype=np.float32)
    if not (np.isfinite(means).all() and np.isfinite(semi).all() and np.isfinite(quats).all()
            and np.isfinite(opacity).all() and (semi > 0).all()
            and (np.einsum("ij,ij->i", quats, quats) >= 1e-24).all()):
        return None
    radii = np.maximum(semi.max(axis=1).astype(np.float64), MIN_SEMI_AXIS_M)
    return SpatialIndex.in_cell_order(means, radii)[1]


def _check_arrays(means, quats_wxyz, semi_axes, opacity, colours) -> dict:
    out = {"means": np.asarray(means), "quats_wxyz": np.asarray(quats_wxyz), "semi_axes": np.asarray(semi_axes),
           "opacity": np.asarray(opacity), "colours": None if colours is None else np.asarray(colours)}
    k = out["means"].shape[0] if out["means"].ndim == 2 else -1
    for field, width in FIELDS:
        a = out.get(field)
        if a is None:
            continue
        want = (k,) if width == 1 else (k, width)
        if k < 0 or a.shape != want:
            raise ValueError(f"snapshot {field} must have shape {want if k >= 0 else ('K', width)}, got {a.shape}")
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"snapshot {field} must be numeric, got dtype {a.dtype}")
    return out


def _create(name: str, capacity: int, n_slots: int) -> _Segment:
    if _posixshmem is None:  # pragma: no cover
        raise SnapshotError("map snapshots need POSIX shared memory (Linux or macOS)")
    path = _shm_path(name)
    size = segment_bytes(capacity, n_slots)
    try:
        fd = _posixshmem.shm_open(path, os.O_CREAT | os.O_EXCL | os.O_RDWR, mode=0o600)
    except FileExistsError:
        raise SnapshotError(f"a shared memory segment named {name!r} already exists") from None
    try:
        try:
            os.ftruncate(fd, size)
            if hasattr(os, "posix_fallocate"):
                os.posix_fallocate(fd, 0, size)
        except OSError as exc:
            raise SnapshotError(f"cannot reserve {size / 1e6:.0f} MB of shared memory for map snapshots "
                                f"({capacity} Gaussians x {n_slots} slots): {exc}; free /dev/shm or lower the "
                                f"capacity") from None
        mm = mmap.mmap(fd, size, flags=mmap.MAP_SHARED, prot=mmap.PROT_READ | mmap.PROT_WRITE)
    except BaseException:
        os.close(fd)
        _posixshmem.shm_unlink(path)
        raise
    os.close(fd)
    resource_tracker.register(path, "shared_memory")
    h = np.frombuffer(mm, dtype=np.uint64, count=_HEADER_WORDS)
    h[_H_LAYOUT], h[_H_CAPACITY], h[_H_SLOTS] = LAYOUT, capacity, n_slots
    h[_H_SLOT_BYTES], h[_H_SIZE], h[_H_CREATOR_PID] = _slot_bytes(capacity), size, os.getpid()
    h[_H_MAGIC] = MAGIC  # last: a reader attaching during creation sees "not a snapshot segment"
    del h
    return _Segment(name, mm, True, size)


def unlink_segment(name: str, tracked: bool = False) -> bool:
    """Remove a segment's name; True if it existed. `tracked`: the caller created it (unregister it
    from the resource tracker too)."""
    path = _shm_path(name)
    try:
        _posixshmem.shm_unlink(path)
        existed = True
    except FileNotFoundError:
        existed = False
    if tracked and existed:
        resource_tracker.unregister(path, "shared_memory")
    return existed


class SnapshotReader:
    """Read-only view of a snapshot segment. Not thread-safe: one reader object per thread.

    Raises SnapshotError on a missing segment or one that is not (or no longer) a snapshot segment.
    """

    def __init__(self, name: str):
        self._seg: _Segment | None = _open(name, writable=False)
        self._fence = _Fence()
        self.retries = 0  # attempts lost to the writer lapping this reader
        self.checksum_failures = 0

    @property
    def name(self) -> str:
        return self._segment().name

    @property
    def capacity(self) -> int:
        return self._segment().capacity

    def _segment(self) -> _Segment:
        if self._seg is None:
            raise SnapshotError("snapshot reader is closed")
        return self._seg

    def latest_version(self) -> int:
        """Newest complete version (0: nothing published yet). One 8-byte load: cheap to poll."""
        return int(self._segment().header[_H_LATEST])

    def writer_pid(self) -> int:
        return int(self._segment().header[_H_WRITER_PID])

    def refused_publishes(self) -> int:
        """Publishes the writers refused for exceeding the capacity (all writers, ever)."""
        return int(self._segment().header[_H_REFUSED])

    def read(self, consume: Callable[[SnapshotView], T], *, verify: bool = True,
             max_attempts: int = 100) -> tuple[T, SnapshotMeta] | None:
        """consume(view) on the newest complete snapshot; returns (its result, meta), or None if
        nothing has been published yet. The result is returned only if the snapshot was not
        overwritten while `consume` ran (and, with `verify`, its checksum matches), so it was
        computed from exactly one published snapshot. `consume` may run more than once (once per
        attempt); an exception it raises on a torn attempt is discarded, on an untorn one re-raised.

        Raises SnapshotTornError after `max_attempts` lapped attempts, SnapshotCorruptError if the
        checksum disagrees three times under a stable seq.
        """
        seg = self._segment()
        h, fence = seg.header, self._fence
        bad_sums = 0
        for attempt in range(1, max_attempts + 1):
            version = int(h[_H_LATEST])
            if version == 0:
                return None
            fence()
            slot = version % seg.n_slots
            hdr, fhdr, arrays = seg.slots[slot]
            seq = int(hdr[_S_SEQ])
            if seq != 2 * version:
                self.retries += 1
                continue
            fence()
            count = int(hdr[_S_COUNT])
            if count > seg.capacity or int(hdr[_S_VERSION]) != version:
                fence()
                if int(hdr[_S_SEQ]) == seq:
                    raise SnapshotCorruptError(f"snapshot segment {seg.name!r}: slot {slot} claims version "
                                               f"{int(hdr[_S_VERSION])}, count {count} under seq {seq}")
                self.retries += 1
                continue
            view = SnapshotView(version, count, float(fhdr[_S_TIMESTAMP]),
                                *(arrays[f][:count] for f, _ in FIELDS))
            error = None
            try:
                value = consume(view)
            except Exception as exc:  # noqa: BLE001 - re-raised below unless the snapshot was torn
                value, error = None, exc
            summed_ok = (not verify) or seg.checksum(slot, count) == int(hdr[_S_CHECKSUM])
            meta = SnapshotMeta(version, count, view.timestamp_s, float(fhdr[_S_PUB_UNIX]), float(fhdr[_S_PUB_MONO]),
                                float(fhdr[_S_PUB_DURATION]), attempt)
            del view
            fence()
            if int(hdr[_S_SEQ]) != seq:
                self.retries += 1
                continue
            if error is not None:
                raise error
            if summed_ok:
                return value, meta
            self.checksum_failures += 1
            bad_sums += 1
            if bad_sums >= 3:
                raise SnapshotCorruptError(f"snapshot segment {seg.name!r}: version {version} fails its checksum "
                                           f"under a stable seq (two writers, or memory corruption)")
        raise SnapshotTornError(f"snapshot segment {seg.name!r}: the writer lapped this reader on {max_attempts} "
                                f"attempts; the consumer is slower than {seg.n_slots - 1} publish periods")

    def read_copy(self, **kw) -> tuple[SnapshotView, SnapshotMeta] | None:
        """The newest complete snapshot as owned float32 copies."""
        return self.read(SnapshotView.copy, **kw)

    def read_ellipsoids(self, **kw):
        """(filter.EllipsoidSet, SnapshotMeta) of the newest complete snapshot, or None."""
        return self.read(to_ellipsoid_set, **kw)

    def wait_newer(self, than_version: int, timeout_s: float, poll_s: float = 0.001) -> int:
        """Poll until a version newer than `than_version` is published; returns it, or the current
        version on timeout. For tests and tools: a control loop polls `latest_version` instead."""
        deadline = time.monotonic() + timeout_s
        while True:
            v = self.latest_version()
            if v > than_version or time.monotonic() >= deadline:
                return v
            time.sleep(poll_s)

    def close(self) -> None:
        """Unmap. Idempotent; the segment itself stays (its owner unlinks it)."""
        if self._seg is not None:
            seg, self._seg = self._seg, None
            seg.close()

    def __enter__(self) -> "SnapshotReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def to_ellipsoid_set(view: SnapshotView):
    """A `filter.EllipsoidSet` (float64, validated and sanitised) of a snapshot; a `read` consumer."""
    from filter import EllipsoidSet  # mapping uses filter's types only where it hands a map to it

    return EllipsoidSet(view.means, view.quats_wxyz, view.semi_axes, view.opacity,
                        principal=(view.rot_sorted.reshape(-1, 3, 3), view.axes_sorted))


def to_gaussians(view: SnapshotView, confidence_scale: float = 1.0):
    """The `mapping.gaussians.Gaussians` a snapshot came from, up to float32 and higher SH (dropped):
    what a restarted worker is seeded with. semi-axes / confidence_scale become the log-scales."""
    from .gaussians import Gaussians

    semi = np.maximum(np.asarray(view.semi_axes, dtype=np.float64) / confidence_scale, 1e-12)
    return Gaussians.from_geometry(np.asarray(view.means, dtype=np.float64), np.asarray(view.quats_wxyz, np.float64),
                                   semi, np.asarray(view.opacity, np.float64), np.asarray(view.colours, np.float64))


class MapFollower:
    """Hands every new snapshot, as a `filter.EllipsoidSet`, to `on_map(ellipsoids, meta)` from a
    background thread, so that neither building the set nor the filter's index blocks the caller.

    Pair it with `SafetyFilter.update_map`, which builds the new index and then swaps it in with one
    reference assignment: the control loop keeps filtering against the previous map until then and
    never waits on the worker or on this thread (it does share the GIL with it; `bench` measures
    what that costs a control loop):

        follower = MapFollower(SnapshotReader(name), lambda emap, meta: sf.update_map(emap))
        follower.start()   ...   follower.stop()

    An exception from `on_map` or a read is logged ("map_update_failed") and counted; the follower
    keeps going and the filter keeps its last map.
    """

    def __init__(self, reader: SnapshotReader, on_map: Callable, poll_period_s: float = 0.005):
        import structlog

        self.reader = reader
        self.on_map = on_map
        self.poll_period_s = poll_period_s
        self.applied_version = 0
        self.n_applied = 0
        self.n_errors = 0
        self.last_error = ""
        self.last_latency_s = float("nan")  # publish -> on_map returned, monotonic clock
        #: The recent applied snapshots (at most 256), oldest first: (version, map timestamp_s, and the
        #: monotonic times (s, system-wide) it was published, seen here, read (the EllipsoidSet built)
        #: and applied (on_map returned)).
        self.history: collections.deque[tuple[int, float, float, float, float, float]] = collections.deque(maxlen=256)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._log = structlog.get_logger().bind(part="map_follower")

    def poll_once(self) -> bool:
        """Apply the newest snapshot if it is newer than the last applied; True if it applied one."""
        try:
            if self.reader.latest_version() <= self.applied_version:
                return False
            seen = time.monotonic()
            got = self.reader.read_ellipsoids()
            if got is None:
                return False
            emap, meta = got
            if meta.version <= self.applied_version:
                return False
            read = time.monotonic()
            self.on_map(emap, meta)
        except Exception as exc:  # noqa: BLE001 - the filter keeps its last map
            self.n_errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"[:500]
            self._log.error("map_update_failed", error=self.last_error, errors=self.n_errors)
            self._stop.wait(0.1)  # no hot loop on a persistent error
            return False
        self.applied_version = meta.version
        self.n_applied += 1
        applied = time.monotonic()
        self.last_latency_s = applied - meta.published_monotonic_s
        self.history.append((meta.version, meta.timestamp_s, meta.published_monotonic_s, seen, read, applied))
        return True

    def start(self) -> "MapFollower":
        self._thread = threading.Thread(target=self._run, name="map-follower", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self.poll_once():
                self._stop.wait(self.poll_period_s)

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)


# -- benchmark: publish -> visible -> EllipsoidSet -> filter, with a control loop running --------------


def _bench_map(n: int, version: int, seed: int = 0) -> dict:
    """A synthetic map: n flat-ish splats in a slab 2-12 m ahead (north) of the origin."""
    rng = np.random.default_rng(seed)
    means = rng.uniform([2.0, -5.0, -5.0], [12.0, 5.0, 5.0], size=(n, 3)).astype(np.float32)
    quats = rng.normal(size=(n, 4)).astype(np.float32)
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    semi = rng.uniform(0.005, 0.08, size=(n, 3)).astype(np.float32)
    means[:, 0] += np.float32(version * 1e-4)
    return dict(means=means, quats_wxyz=quats, semi_axes=semi, opacity=np.full(n, 0.9, np.float32),
                colours=rng.uniform(0, 1, size=(n, 3)).astype(np.float32))


def _bench_writer(name: str, n: int, n_snapshots: int, period_s: float, delay_s: float) -> None:
    """Writer process of `bench`: attaches, waits `delay_s`, publishes `n_snapshots` at `period_s`."""
    writer = SnapshotWriter(name, create=False)
    base = _bench_map(n, 0)
    time.sleep(delay_s)
    for k in range(1, n_snapshots + 1):
        t_next = time.monotonic() + period_s
        m = base["means"].copy()
        m[:, 0] += np.float32(k * 1e-4)
        writer.publish(m, base["quats_wxyz"], base["semi_axes"], base["opacity"], float(k), base["colours"],
                       in_filter_order=True)  # as the mapping worker publishes
        time.sleep(max(0.0, t_next - time.monotonic()))
    writer.close()


def _percentiles(xs_s: list[float]) -> dict:
    if not xs_s:
        return {"n": 0}
    a = np.asarray(xs_s) * 1e3
    return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max())}


def bench(n_gaussians: int = 300_000, n_snapshots: int = 12, period_s: float = 0.5, control_hz: float = 100.0,
          with_filter: bool = True, n_slots: int = 3, switch_interval_s: float | None = None) -> dict:
    """Publish -> visible latency of map snapshots, measured across processes.

    A spawned writer process publishes `n_snapshots` snapshots of `n_gaussians` every `period_s`.
    This process polls `latest_version` every 0.5 ms (as `MapFollower` does, in a thread), and on a
    new version builds the `filter.EllipsoidSet` (`read_ellipsoids`, checksum verified) and, if
    `with_filter`, swaps it into a `SafetyFilter` with `update_map`. Meanwhile a control-loop thread
    calls `SafetyFilter.filter` at `control_hz`, near the map, and its step times are reported
    before the first publish (baseline) and while snapshots arrive: the cost of sharing the GIL.

    `switch_interval_s` sets `sys.setswitchinterval` for the run (None: leave CPython's 5 ms): a
    control thread that needs the GIL back after each small numpy call can wait that long each time
    while the map is being built.

    Latencies are from the end of the writer's publish (its `published_monotonic_s`, the
    system-wide monotonic clock) to: the version being seen (`visible`), the EllipsoidSet built
    (`ellipsoids`), the filter holding the new map (`filter`; `filter_steady` leaves out the first
    `n_slots` snapshots, whose reads also map the slot's pages). The writer publishes in the
    filter's cell order, as the mapping worker does. Returns a dict of figures in ms.
    """
    import multiprocessing as mp

    from filter import FilterConfig, SafetyFilter

    owner = SnapshotWriter(capacity=n_gaussians, n_slots=n_slots)
    reader = SnapshotReader(owner.name)
    delay_s = 1.5
    proc = mp.get_context("spawn").Process(target=_bench_writer, name="snapshot-bench-writer",
                                           args=(owner.name, n_gaussians, n_snapshots, period_s, delay_s), daemon=True)
    sf = SafetyFilter(to_ellipsoid_set(SnapshotView(0, 0, 0.0, *(np.zeros((0, w) if w > 1 else 0, np.float32)
                                                                  for _, w in FIELDS))), FilterConfig())
    steps: list[tuple[float, float]] = []  # (start monotonic, duration s)
    stop = threading.Event()

    def control_loop():
        p, v, u = np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
        period, t_next = 1.0 / control_hz, time.monotonic()
        while not stop.is_set():
            t0 = time.monotonic()
            sf.filter(p, v, u)
            steps.append((t0, time.monotonic() - t0))
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))

    visible, built, swapped, build_s, swap_s, publish_s = [], [], [], [], [], []
    control = threading.Thread(target=control_loop, name="bench-control", daemon=True)
    old_switch = sys.getswitchinterval()
    if switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    try:
        proc.start()
        control.start()
        seen, first_publish = 0, None
        deadline = time.monotonic() + 60.0 + delay_s + n_snapshots * (period_s + 5.0)
        while seen < n_snapshots and time.monotonic() < deadline:
            if reader.latest_version() <= seen:
                if proc.exitcode is not None and reader.latest_version() <= seen:
                    break
                time.sleep(0.0005)
                continue
            t_seen = time.monotonic()
            got = reader.read_ellipsoids()
            t_built = time.monotonic()
            emap, meta = got
            if with_filter:
                sf.update_map(emap)
            t_swapped = time.monotonic()
            first_publish = first_publish or meta.published_monotonic_s - meta.publish_duration_s
            seen = meta.version
            visible.append(t_seen - meta.published_monotonic_s)
            built.append(t_built - meta.published_monotonic_s)
            swapped.append(t_swapped - meta.published_monotonic_s)
            build_s.append(t_built - t_seen)
            swap_s.append(t_swapped - t_built)
            publish_s.append(meta.publish_duration_s)
    finally:
        sys.setswitchinterval(old_switch)
        stop.set()
        if control.ident is not None:
            control.join(2.0)
        proc.join(10.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
        reader.close()
        owner.unlink()
        owner.close()
    t_split = first_publish if first_publish is not None else float("inf")
    return {
        "n_gaussians": n_gaussians, "snapshots_seen": len(visible), "period_s": period_s, "n_slots": n_slots,
        "segment_mb": segment_bytes(n_gaussians, n_slots) / 1e6,
        "publish": _percentiles(publish_s),
        "publish_to_visible": _percentiles(visible),
        "build_ellipsoid_set": _percentiles(build_s),
        "publish_to_ellipsoid_set": _percentiles(built),
        "update_map": _percentiles(swap_s) if with_filter else {"n": 0},
        "publish_to_filter": _percentiles(swapped) if with_filter else {"n": 0},
        # Once each slot has been read and the reader's allocations have settled: what a running
        # daemon sees (the first read of a slot maps its pages, ~100 ms at 300K).
        "publish_to_filter_steady": _percentiles(swapped[n_slots:]) if with_filter else {"n": 0},
        "reader_retries": reader.retries,
        "control_step_baseline": _percentiles([d for t, d in steps if t < t_split]),
        "control_step_during_updates": _percentiles([d for t, d in steps if t >= t_split]),
        "control_max_gap_ms": float(np.diff([t for t, _ in steps]).max() * 1e3) if len(steps) > 1 else float("nan"),
        "control_hz": control_hz, "switch_interval_s": sys.getswitchinterval() if switch_interval_s is None
        else switch_interval_s,
    }
