"""Keyframe selection: which of the incoming (pose, image) frames the mapper gets (SPEC.md section 5).

A frame becomes a keyframe when the vehicle has moved enough since the last keyframe (translation
or rotation) or when enough time has passed (so a hovering vehicle still refreshes its map), but
never more often than a minimum interval (so a fast flight cannot flood the mapper's queue).

Usage::

    selector = KeyframeSelector(KeyframeConfig(translation_m=0.3, rotation_deg=15.0))
    if selector.offer(t_s, p_ned, q_body_to_ned_wxyz):
        queue.put(keyframe)

Poses are the body pose in local NED (metres) with the attitude as a unit quaternion body -> NED in
w, x, y, z order (SPEC.md section 3); times in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class KeyframeConfig:
    """Thresholds of the keyframe selector.

    Attributes:
        translation_m: a frame whose body position is at least this far (m) from the last
            keyframe's is a keyframe. Default 0.3 m: at the ToF's 0.1-4 m range that is a few
            percent of new surface per keyframe.
        rotation_deg: a frame whose attitude differs by at least this angle (deg, the angle of the
            relative rotation) from the last keyframe's is a keyframe. Default 15 deg, about a
            seventh of the ToF's 100 deg field of view.
        interval_s: a frame at least this long (s) after the last keyframe is a keyframe even
            without motion. Default 1.0 s. ``math.inf`` disables the time trigger.
        min_interval_s: never two keyframes closer than this (s), whatever the motion. Default
            0.1 s (at most 10 keyframes per second). Must be <= interval_s.
    """

    translation_m: float = 0.3
    rotation_deg: float = 15.0
    interval_s: float = 1.0
    min_interval_s: float = 0.1

    def __post_init__(self):
        for name in ("translation_m", "rotation_deg", "interval_s"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v) or v <= 0:
                raise ValueError(f"KeyframeConfig.{name} must be a number > 0, got {v!r}")
        v = self.min_interval_s
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
            raise ValueError(f"KeyframeConfig.min_interval_s must be a finite number >= 0, got {v!r}")
        if self.rotation_deg > 180.0 and math.isfinite(self.rotation_deg):
            raise ValueError(f"KeyframeConfig.rotation_deg must be <= 180 (or inf), got {self.rotation_deg!r}")
        if self.min_interval_s > self.interval_s:
            raise ValueError(f"KeyframeConfig.min_interval_s ({self.min_interval_s!r}) must be <= "
                             f"interval_s ({self.interval_s!r})")


def rotation_angle_deg(q1_wxyz, q2_wxyz) -> float:
    """Angle (deg, in [0, 180]) of the rotation between two attitudes; q and -q are the same."""
    q1 = np.asarray(q1_wxyz, float) / np.linalg.norm(q1_wxyz)
    q2 = np.asarray(q2_wxyz, float) / np.linalg.norm(q2_wxyz)
    return math.degrees(2.0 * math.acos(min(1.0, abs(float(q1 @ q2)))))


class KeyframeSelector:
    """Decides, frame by frame, which frames are keyframes (see the module docstring).

    ``offer`` returns True for a keyframe and then remembers its pose. The reason of the last
    decision is in ``last_reason`` ('first', 'translation', 'rotation', 'interval', 'clock reset',
    or None for a rejected frame). Frames with a non-finite time or pose, or a zero quaternion, are
    refused and counted in ``n_invalid``. If the clock goes backwards (a replay restarted) the
    selector starts over: that frame is accepted as a first keyframe.
    """

    def __init__(self, config: KeyframeConfig | None = None):
        self.config = config if config is not None else KeyframeConfig()
        self.n_offered = 0
        self.n_accepted = 0
        self.n_invalid = 0
        self.last_reason: str | None = None
        self._last: tuple[float, np.ndarray, np.ndarray] | None = None

    def reset(self) -> None:
        """Forget the last keyframe: the next valid frame is accepted."""
        self._last = None

    def offer(self, t_s: float, p_ned, q_wxyz) -> bool:
        """True if the frame at time t_s (s) with body pose (p_ned (3,) m, q (4,) w,x,y,z) is a
        keyframe."""
        self.n_offered += 1
        self.last_reason = None
        p = np.asarray(p_ned, dtype=float).reshape(-1)
        q = np.asarray(q_wxyz, dtype=float).reshape(-1)
        if (p.shape != (3,) or q.shape != (4,) or not math.isfinite(float(t_s))
                or not np.isfinite(p).all() or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9):
            self.n_invalid += 1
            return False
        q = q / np.linalg.norm(q)
        reason = self._reason(float(t_s), p, q)
        if reason is None:
            return False
        self._last = (float(t_s), p.copy(), q)
        self.n_accepted += 1
        self.last_reason = reason
        return True

    def _reason(self, t_s: float, p: np.ndarray, q: np.ndarray) -> str | None:
        if self._last is None:
            return "first"
        t0, p0, q0 = self._last
        c = self.config
        if t_s < t0:
            return "clock reset"
        dt = t_s - t0
        if dt < c.min_interval_s:
            return None
        if np.linalg.norm(p - p0) >= c.translation_m:
            return "translation"
        if rotation_angle_deg(q0, q) >= c.rotation_deg:
            return "rotation"
        if dt >= c.interval_s:
            return "interval"
        return None
