"""Validated, sanitised ellipsoid arrays: the map as the safety filter sees it.

A Gaussian splat is read as its confidence ellipsoid (SPEC.md section 3): mean (K,3) in metres in the
local NED frame, unit quaternion (K,4) in w,x,y,z order rotating the ellipsoid's body frame into NED,
and semi-axes (K,3) in metres. Nothing degenerate ever reaches the distance math: entries with NaN or
inf, non-positive semi-axes or a zero quaternion are dropped, and the count is reported.
"""

from __future__ import annotations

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

    @property
    def n_dropped(self) -> int:
        return self.n_dropped_nonfinite + self.n_dropped_bad_scale + self.n_dropped_zero_quat


class EllipsoidSet:
    """Map ellipsoids, validated and sanitised for the filter.

    Args:
        means: (K,3) centres, metres, local NED.
        quats: (K,4) rotations body->NED, w,x,y,z; normalised here.
        scales: (K,3) semi-axes in metres (already exp'd and multiplied by the confidence factor).
        opacities: optional (K,) in [0,1]; values outside are clipped, NaN drops the entry.

    Raises:
        ValueError: on wrong shapes or lengths (a programming error, not bad data).

    Bad data is never passed on: rows with NaN/inf anywhere, a semi-axis <= 0, or a quaternion of
    norm < 1e-12 are dropped; semi-axes below `MIN_SEMI_AXIS_M` are raised to it. `report` says how many.
    """

    def __init__(self, means, quats, scales, opacities=None):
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
        opacities = np.asarray(opacities, dtype=np.float64).reshape(-1)
        if opacities.shape[0] != k:
            raise ValueError(f"opacities must have length {k}, got {opacities.shape[0]}")

        finite = (
            np.isfinite(means).all(1) & np.isfinite(quats).all(1) & np.isfinite(scales).all(1) & np.isfinite(opacities)
        )
        good_scale = (scales > 0).all(1)
        safe_quats = quats if finite.all() else np.where(np.isfinite(quats), quats, 0.0)
        qnorm = np.sqrt(np.einsum("ij,ij->i", safe_quats, safe_quats))
        good_quat = qnorm >= 1e-12
        keep = finite & good_scale & good_quat
        thin = keep & (scales < MIN_SEMI_AXIS_M).any(1)
        clipped = keep & ((opacities < 0) | (opacities > 1))
        self.report = SanitiseReport(
            n_input=k,
            n_dropped_nonfinite=int((~finite).sum()),
            n_dropped_bad_scale=int((finite & ~good_scale).sum()),
            n_dropped_zero_quat=int((finite & good_scale & ~good_quat).sum()),
            n_raised_thin_axis=int(thin.sum()),
            n_clipped_opacity=int(clipped.sum()),
        )
        if not keep.all():  # the common case keeps every row and skips the gathers
            means, quats, scales, opacities, qnorm = means[keep], quats[keep], scales[keep], opacities[keep], qnorm[keep]
        self.means = np.ascontiguousarray(means)
        self.quats = np.ascontiguousarray(quats / qnorm[:, None])
        self.scales = np.ascontiguousarray(np.maximum(scales, MIN_SEMI_AXIS_M))
        self.opacities = np.ascontiguousarray(np.clip(opacities, 0.0, 1.0))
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

    @classmethod
    def empty(cls) -> "EllipsoidSet":
        return cls(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)))


def _as_2d(arr, width: int, name: str) -> np.ndarray:
    a = np.array(arr, dtype=np.float64)  # always a copy: the set owns (and write-protects) its arrays
    if a.ndim == 1 and a.shape[0] == 0:
        a = a.reshape(0, width)
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name} must have shape (K,{width}), got {a.shape}")
    return a
