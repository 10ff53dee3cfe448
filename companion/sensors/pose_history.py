"""A bounded history of the vehicle's poses, to look up the pose at the instant an image was taken.

Images arrive with their own timestamps, between odometry samples (30-50 Hz from PX4) and usually
a little behind the newest one. `PoseHistory.pose_at(t)` interpolates between the two samples that
bracket t: position linearly, attitude by spherical-linear interpolation (`mapping.tum.slerp`, the
shortest arc). It refuses (returns None, counted by reason) rather than guess:

- ``gap``: the bracketing samples are more than `max_gap_s` apart (odometry dropped out);
- ``before_start``: t is older than the oldest pose kept (the ring is `capacity` samples long);
- ``after_end``: t is newer than the newest pose by more than `max_extrapolation_s` (default 0: a
  frame newer than the odometry waits for the next sample, `companion.sensors.intake` does that);
- ``no_data``: nothing recorded yet.

Times are seconds in the vehicle's clock (ODOMETRY.time_usec / 1e6), positions local NED metres,
attitudes unit quaternions body -> NED in w, x, y, z order (SPEC.md section 3).

Samples must come in time order: an older sample than the newest is dropped (``out_of_order``), the
same time again is ignored (``duplicate``), and a jump back by more than `reset_backwards_s` (the
autopilot rebooted, a replay restarted) clears the history (``resets``).
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mapping.tum import slerp

_LOCAL_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD)
REFUSALS = ("no_data", "before_start", "after_end", "gap")
REJECTIONS = ("invalid", "duplicate", "out_of_order")


def odometry_pose(msg) -> tuple[float, np.ndarray, np.ndarray] | None:
    """(t_s vehicle clock, p_ned, q_wxyz) of an ODOMETRY message in a local frame, or None (not a
    local frame, non-finite, zero quaternion, or no timestamp)."""
    if msg.frame_id not in _LOCAL_FRAMES or not msg.time_usec:
        return None
    p = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
    q = np.array(msg.q, dtype=np.float64)
    if not (np.isfinite(p).all() and np.isfinite(q).all()) or np.linalg.norm(q) < 1e-6:
        return None
    return msg.time_usec * 1e-6, p, q / np.linalg.norm(q)


class PoseHistory:
    """The last `capacity` poses and interpolation between them (module docstring).

    capacity: samples kept (512 = 10 s of 50 Hz odometry). max_gap_s: the widest spacing of two
    samples interpolated across, s. max_extrapolation_s: how far past the newest sample a pose is
    extrapolated (constant velocity and rate of the last interval), s; 0 = never.
    reset_backwards_s: a sample this much older than the newest clears the history, s.
    """

    def __init__(self, capacity: int = 512, max_gap_s: float = 0.1, max_extrapolation_s: float = 0.0,
                 reset_backwards_s: float = 1.0):
        if not (isinstance(capacity, int) and capacity >= 2):
            raise ValueError(f"PoseHistory capacity must be an integer >= 2, got {capacity!r}")
        for name, v in (("max_gap_s", max_gap_s), ("max_extrapolation_s", max_extrapolation_s),
                        ("reset_backwards_s", reset_backwards_s)):
            if not (isinstance(v, (int, float)) and not math.isnan(v) and v >= 0):
                raise ValueError(f"PoseHistory {name} must be a number >= 0, got {v!r}")
        self.capacity = capacity
        self.max_gap_s = float(max_gap_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.reset_backwards_s = float(reset_backwards_s)
        # Every sample is written twice (at i and i + capacity), so the last `capacity` samples are
        # always one contiguous, time-sorted slice: O(1) append, O(log n) lookup.
        self._t = np.zeros(2 * capacity)
        self._p = np.zeros((2 * capacity, 3))
        self._q = np.zeros((2 * capacity, 4))
        self._count = 0
        self.added = 0
        self.resets = 0
        self.rejected = {r: 0 for r in REJECTIONS}
        self.queries = 0
        self.answered = 0
        self.refused = {r: 0 for r in REFUSALS}

    def __len__(self) -> int:
        return min(self._count, self.capacity)

    def _window(self) -> slice:
        n = len(self)
        start = self._count % self.capacity if self._count >= self.capacity else 0
        return slice(start, start + n)

    @property
    def newest_t(self) -> float | None:
        return float(self._t[self._window()][-1]) if self._count else None

    @property
    def oldest_t(self) -> float | None:
        return float(self._t[self._window()][0]) if self._count else None

    def clear(self) -> None:
        self._count = 0

    def add(self, t_s: float, p_ned, q_wxyz) -> bool:
        """Record the pose at vehicle time t_s; False (counted) if it was not kept."""
        p = np.asarray(p_ned, dtype=np.float64).reshape(-1)
        q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1)
        t = float(t_s)
        if (p.shape != (3,) or q.shape != (4,) or not math.isfinite(t) or not np.isfinite(p).all()
                or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9):
            self.rejected["invalid"] += 1
            return False
        newest = self.newest_t
        if newest is not None and t <= newest:
            if t == newest:
                self.rejected["duplicate"] += 1
                return False
            if newest - t <= self.reset_backwards_s:
                self.rejected["out_of_order"] += 1
                return False
            self.resets += 1
            self.clear()
        i = self._count % self.capacity
        for j in (i, i + self.capacity):
            self._t[j], self._p[j], self._q[j] = t, p, q / np.linalg.norm(q)
        self._count += 1
        self.added += 1
        return True

    def add_odometry(self, msg) -> bool:
        """Record an ODOMETRY message's pose (`odometry_pose`); False if unusable or not kept."""
        pose = odometry_pose(msg)
        if pose is None:
            self.rejected["invalid"] += 1
            return False
        return self.add(*pose)

    def pose_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(p_ned (3,), q_wxyz (4,)) at vehicle time t_s, or None (counted; module docstring)."""
        self.queries += 1
        pose = self._lookup(float(t_s))
        if isinstance(pose, str):
            self.refused[pose] += 1
            return None
        self.answered += 1
        return pose

    def _lookup(self, t: float):
        if not self._count:
            return "no_data"
        w = self._window()
        ts, ps, qs = self._t[w], self._p[w], self._q[w]
        if not math.isfinite(t) or t < ts[0]:
            return "before_start"
        if t >= ts[-1]:
            if t == ts[-1]:
                return ps[-1].copy(), qs[-1].copy()
            if t - ts[-1] > self.max_extrapolation_s or len(ts) < 2 or ts[-1] - ts[-2] > self.max_gap_s:
                return "after_end"
            i = len(ts) - 1
        else:
            i = int(np.searchsorted(ts, t, side="right"))
            if ts[i - 1] == t:
                return ps[i - 1].copy(), qs[i - 1].copy()
            if ts[i] - ts[i - 1] > self.max_gap_s:
                return "gap"
        t0, t1 = ts[i - 1], ts[i]
        f = (t - t0) / (t1 - t0)
        return (1.0 - f) * ps[i - 1] + f * ps[i], slerp(qs[i - 1], qs[i], f)  # f > 1 carries the rotation rate on

    def counters(self) -> dict:
        return {"samples": len(self), "added": self.added, "resets": self.resets, "rejected": dict(self.rejected),
                "queries": self.queries, "answered": self.answered, "refused": dict(self.refused)}

