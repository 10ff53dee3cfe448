"""The velocity the daemon decides on: the estimate's, corrected to move with the estimate's own position.

The barrier of Eq. (11) is held on the position it is given, predicted with the velocity it is given, so the two
must agree (dp/dt = v). An estimator that fuses absolute position fixes (PX4's EKF2 on GPS) moves its position by
corrections its velocity does not show: on PX4 SITL's GPS set-up the position ran at +0.3 m/s towards a wall for
3 s while the velocity said -0.1 m/s, and the filter, trusting the velocity, let the vehicle through the wall.

Per NED axis a second-order observer tracks the position p with the velocity v as its input and learns their
difference as a bias b:

    p_c' = v + b + 2 w (p - p_c),        b' = w^2 (p - p_c),

critically damped (both poles at -w, w = 1 / time_constant_s; run as its alpha-beta form between samples): a
constant difference is learnt with no error in a few time constants, and the daemon decides on v + b. For an estimate whose position is the integral of its
velocity (a VIO on EKF2), b stays at its noise; for one whose position is corrected past its velocity, b is the
rate of those corrections. An estimator reset (a jump of the position), a sample more than MAX_GAP_S after the
last, or one from the past starts it again, with b = 0. Times are the vehicle's own (the message's timestamp), s.
"""

from __future__ import annotations

import math

import numpy as np

MAX_GAP_S = 1.0


class ConsistentVelocity:
    """The observer of the module docstring; time_constant_s = 1 / w (s, > 0)."""

    def __init__(self, time_constant_s: float):
        if not (math.isfinite(time_constant_s) and time_constant_s > 0):
            raise ValueError(f"time_constant_s={time_constant_s!r}: must be a finite number > 0")
        self.w = 1.0 / time_constant_s
        self.bias_mps = np.zeros(3)  # b, m/s NED
        self._p_c: np.ndarray | None = None
        self._v = np.zeros(3)
        self._t_s = -math.inf
        self.restarts = 0  # times the observer started again (the first start not counted)
        self.largest_mps = 0.0  # the largest |b| so far, m/s

    def reset(self) -> None:
        """Start again at the next sample (the estimate jumped)."""
        if self._p_c is not None:
            self.restarts += 1
        self._p_c = None
        self.bias_mps = np.zeros(3)

    def update(self, t_s: float, p_ned: np.ndarray, v_ned: np.ndarray) -> np.ndarray:
        """Take the estimate (p m, v m/s NED) of vehicle time t_s; returns the velocity to decide on, v + b."""
        dt = t_s - self._t_s
        if self._p_c is not None and dt == 0.0:  # the same sample again (ODOMETRY and LOCAL_POSITION_NED)
            return np.array(v_ned, dtype=np.float64) + self.bias_mps
        if self._p_c is not None and not 0.0 < dt <= MAX_GAP_S:
            self.reset()
        if self._p_c is None:
            self._p_c, self._v, self._t_s = np.array(p_ned, dtype=np.float64), np.array(v_ned, np.float64), t_s
            return self._v.copy()
        # The alpha-beta form of the observer over the interval, the previous velocity held: its gains are the
        # continuous ones (2 w dt, (w dt)^2) for short intervals and stay stable (below 1) for long ones.
        wdt = self.w * dt
        predicted = self._p_c + dt * (self._v + self.bias_mps)
        error = np.asarray(p_ned, dtype=np.float64) - predicted
        self._p_c = predicted + (1.0 - math.exp(-2.0 * wdt)) * error
        self.bias_mps = self.bias_mps + (1.0 - math.exp(-wdt)) ** 2 / dt * error
        self.largest_mps = max(self.largest_mps, float(np.linalg.norm(self.bias_mps)))
        self._v, self._t_s = np.array(v_ned, dtype=np.float64), t_s
        return self._v + self.bias_mps
