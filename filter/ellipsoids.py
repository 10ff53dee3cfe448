"""Validated, sanitised ellipsoid arrays: the map as the safety filter sees it.

A Gaussian splat is read as its confidence ellipsoid (SPEC.md section 3): mean (K,3) in metres in the
local NED frame, unit quaternion (K,4) in w,x,y,z order rotating the ellipsoid's body frame into NED,
and semi-axes (K,3) in metres. Nothing degenerate ever reaches the distance math: entries with NaN or
inf, non-positive semi-axes or a zero quaternion are dropped, and the count is reported.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

#: Semi-axes below this are raised to it (metres). Flat splats keep a thickness the float64 math can
#: represent; raising an axis only enlarges the obstacle, so it is a conservative repair.
MIN_SEMI_AXIS_M = 1e-6


def quat_to_matrix(quats_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices (K,3,3) from unit quaternions (K,4) w,x,y,z; columns are the body axes in NED."""
    w, x, y, z = (quats_wxyz[:, i] for i in range(4))
    r = np.empty((quats_wxyz.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def sort_axes_descending(rotations: np.ndarray, semi_axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reorder each ellipsoid's axes so the semi-axes are descending (the paper's S11 >= S22 >= S33).

    The rotation's columns are permuted with them; the result may be a reflection (det -1), which is
    harmless because the distance math reflects into the positive orthant anyway.
    """
    order = np.argsort(-semi_axes, axis=1, kind="stable")
    axes = np.take_along_axis(semi_axes, order, axis=1)
    rots = np.take_along_axis(rotations, order[:, None, :], axis=2)
    return rots, axes


@dataclass(frozen=True)
class SanitiseReport:
    """What `EllipsoidSet` did to its input: counts of entries dropped or repaired, by reason."""

    n_input: int
    n_dropped_nonfinite: int
    n_dropped_bad_scale: int
    n_dropped_zero_quat: int
    n_raised_thin_axis: int
    n_clipped_opacity: int
    n_dropped_bad_frame: int = 0

    @property
    def n_dropped(self) -> int:
        return self.n_dropped_nonfinite + self.n_dropped_bad_scale + self.n_dropped_zero_quat + self.n_dropped_bad_frame


class EllipsoidSet:
    """Map ellipsoids, validated and sanitised for the filter.

    Args:
        means: (K,3) centres, metres, local NED.
        quats: (K,4) rotations body->NED, w,x,y,z; normalised here.
        scales: (K,3) semi-axes in metres (already exp'd and multiplied by the confidence factor).
        opacities: optional (K,) in [0,1]; values outside are clipped, NaN drops the entry.
        principal: optional (rot_sorted (K,3,3), axes_sorted (K,3)): the same ellipsoids as rotation
            matrices whose columns are ordered by descending semi-axis, and those semi-axes, as the
            filter works with them (`principal_frames`). A map producer that already has them (the
            mapping worker publishes them with every snapshot) saves the filter computing them. The
            producer guarantees orthonormal columns (the worker builds them from unit quaternions and a
            checksum carries them across the process boundary); here a row whose frame is non-finite
            or whose semi-axes are not positive and descending is dropped (`n_dropped_bad_frame`).

    Raises:
        ValueError: on wrong shapes or lengths (a programming error, not bad data).

    Bad data is never passed on: rows with NaN/inf anywhere, a semi-axis <= 0, or a quaternion of
    norm < 1e-12 are dropped; semi-axes below `MIN_SEMI_AXIS_M` are raised to it. `report` says how many.
    """

    def __init__(self, means, quats, scales, opacities=None, principal=None):
        means = _as_2d(means, 3, "means")
        quats = _as_2d(quats, 4, "quats")
        scales = _as_2d(scales, 3, "scales")
        k = means.shape[0]
        if quats.shape[0] != k or scales.shape[0] != k:
            raise ValueError(
                f"means, quats and scales must have the same length, got {k}, {quats.shape[0]}, {scales.shape[0]}"
            )
        if opacities is None:
            opacities = np.ones(k)
        opacities = np.array(opacities, dtype=np.float64).reshape(-1)  # a copy, as _as_2d makes
        if opacities.shape[0] != k:
            raise ValueError(f"opacities must have length {k}, got {opacities.shape[0]}")

        finite = _rows_finite(means) & _rows_finite(quats) & _rows_finite(scales) & np.isfinite(opacities)
        smallest = _row_min(scales)
        good_scale = smallest > 0
        safe_quats = quats if finite.all() else np.where(np.isfinite(quats), quats, 0.0)
        qnorm = np.sqrt(_row_sq_norm(safe_quats))
        good_quat = qnorm >= 1e-12
        keep = finite & good_scale & good_quat
        bad_frame = np.zeros(k, dtype=bool)
        if principal is not None:
            rot_in = np.asarray(principal[0])
            if rot_in.shape[1:] not in ((3, 3), (9,)):
                raise ValueError(f"principal rotations must have shape (K,3,3) or (K,9), got {rot_in.shape}")
            # Converted as (K,9): numpy's float32 -> float64 copy of a (K,3,3) array is ~3x slower.
            rot_sorted = np.array(rot_in.reshape(-1, 9), dtype=np.float64).reshape(-1, 3, 3)
            axes_sorted = _as_2d(principal[1], 3, "principal semi-axes")
            if rot_sorted.shape[0] != k or axes_sorted.shape[0] != k:
                raise ValueError(f"principal frames must have length {k}, got {rot_sorted.shape[0]}, {axes_sorted.shape[0]}")
            bad_frame = keep & ~(_rows_finite(rot_sorted.reshape(k, 9)) & _rows_finite(axes_sorted)
                                 & (axes_sorted[:, 0] >= axes_sorted[:, 1]) & (axes_sorted[:, 1] >= axes_sorted[:, 2])
                                 & (axes_sorted[:, 2] > 0))
            keep &= ~bad_frame
        thin = keep & (smallest < MIN_SEMI_AXIS_M)
        clipped = keep & ((opacities < 0) | (opacities > 1))
        self.report = SanitiseReport(
            n_input=k,
            n_dropped_nonfinite=int((~finite).sum()),
            n_dropped_bad_scale=int((finite & ~good_scale).sum()),
            n_dropped_zero_quat=int((finite & good_scale & ~good_quat).sum()),
            n_raised_thin_axis=int(thin.sum()),
            n_clipped_opacity=int(clipped.sum()),
            n_dropped_bad_frame=int(bad_frame.sum()),
        )
        if not keep.all():  # the common case keeps every row and skips the gathers
            means, quats, scales, opacities, qnorm = means[keep], quats[keep], scales[keep], opacities[keep], qnorm[keep]
            if principal is not None:
                rot_sorted, axes_sorted = rot_sorted[keep], axes_sorted[keep]
        # Every array here is the set's own copy (see _as_2d), so the repairs are made in place.
        self._principal = None
        if principal is not None:
            # Thin axes raised as `scales` are; the order stays descending.
            self._principal = (np.ascontiguousarray(rot_sorted), np.maximum(axes_sorted, MIN_SEMI_AXIS_M, out=axes_sorted))
        quats /= qnorm[:, None]
        self.means = np.ascontiguousarray(means)
        self.quats = np.ascontiguousarray(quats)
        self.scales = np.ascontiguousarray(np.maximum(scales, MIN_SEMI_AXIS_M, out=scales))
        self.opacities = np.ascontiguousarray(np.clip(opacities, 0.0, 1.0, out=opacities))
        for arr in (self.means, self.quats, self.scales, self.opacities):
            arr.setflags(write=False)

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def n_dropped(self) -> int:
        return self.report.n_dropped

    def rotations(self) -> np.ndarray:
        """(K,3,3) rotation matrices body->NED, columns are the axes matching `scales`."""
        return quat_to_matrix(self.quats)

    def principal_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """(rotations (K,3,3) with columns ordered by descending semi-axis, those semi-axes (K,3)):
        given at construction, or computed from the quaternions and scales."""
        if self._principal is not None:
            return self._principal
        return sort_axes_descending(self.rotations(), self.scales)

    @classmethod
    def concatenate(cls, sets: list["EllipsoidSet"]) -> "EllipsoidSet":
        """One set of the entries of `sets`, in order (each already sanitised: not checked again); the report
        sums theirs. Principal frames are carried, computed for a set that had none."""
        out = object.__new__(cls)
        fields = ("means", "quats", "scales", "opacities")
        for name in fields:
            arr = np.ascontiguousarray(np.concatenate([getattr(s, name) for s in sets]))
            arr.setflags(write=False)
            setattr(out, name, arr)
        frames = [s.principal_frames() for s in sets]
        out._principal = (np.ascontiguousarray(np.concatenate([f[0] for f in frames])),
                          np.ascontiguousarray(np.concatenate([f[1] for f in frames])))
        reports = [s.report for s in sets]
        out.report = SanitiseReport(*(sum(getattr(r, f.name) for r in reports)
                                      for f in dataclasses.fields(SanitiseReport)))
        return out

    @classmethod
    def empty(cls) -> "EllipsoidSet":
        return cls(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)))


def _rows_finite(a: np.ndarray) -> np.ndarray:
    """Per row: every entry finite. One pass over the whole array answers the common case; otherwise
    the row sums decide (a NaN or inf anywhere makes the sum non-finite, and so does an overflow,
    which only garbage values reach). numpy's reductions along a short axis cost several times more."""
    if np.isfinite(a).all():
        return np.ones(a.shape[0], dtype=bool)
    with np.errstate(over="ignore", invalid="ignore"):
        return np.isfinite(np.einsum("ij->i", a))


def _row_sq_norm(a: np.ndarray) -> np.ndarray:
    """Per row: the sum of squares, column by column (several times faster than einsum for K x 4)."""
    out = a[:, 0] * a[:, 0]
    for j in range(1, a.shape[1]):
        out += a[:, j] * a[:, j]
    return out


def _row_min(a: np.ndarray) -> np.ndarray:
    out = a[:, 0].copy()
    for j in range(1, a.shape[1]):
        np.minimum(out, a[:, j], out=out)
    return out


def _as_2d(arr, width: int, name: str) -> np.ndarray:
    a = np.array(arr, dtype=np.float64)  # always a copy: the set owns (and write-protects) its arrays
    if a.ndim == 1 and a.shape[0] == 0:
        a = a.reshape(0, width)
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name} must have shape (K,{width}), got {a.shape}")
    return a
