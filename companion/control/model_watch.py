"""The model watch: in flight, does the vehicle still follow the actuation model the filter's margins assume?

The filter's guarantee on a real vehicle rests on its actuation model (filter.actuation: dead time, lag, drag)
and on the tracking error left after the disturbance estimate being bounded by filter.tracking_error_mps2
(delta: the barrier keeps delta / (alpha beta) of room for it). The predictor's observer compares, over each
interval of at least 0.3 s, the velocity change the model predicts from the commands sent with the measured one;
what neither the model nor the disturbance estimate explains is its residual r (m/s^2,
StatePredictor.residual). A wrong model (a lag of 0.5 s configured as 0.18 s, a heavier vehicle) shows as a
residual that follows every change of command; the estimate's velocity noise adds about sqrt(2) sigma_v / span
per axis (span: the interval), which is taken out:

    excess^2 = mean over the last `window_s` of (|r|^2 - 6 sigma_v^2 / span^2),

with sigma_v the velocity standard deviation the vehicle reports (0 when it reports none: the noise then counts
against the model). When the excess exceeds delta for `window_s` on end, the vehicle is not the one configured:
the watch latches (until the daemon restarts; no later flight segment resets it): the filter keeps
`widen_margin_m` more room, the speed is held to `speed_limit_mps`, the operator is told once, and it is counted.
This is a response, not a new guarantee: a closed loop with an unmodelled lag can cycle against a wall (0.5 m/s
swings on a 0.5 s lag configured as 0.18 s); the margin keeps the cycle off the wall and the lower speed shrinks
the approach it starts from. The guarantee is for the configured model (`safer-splat identify` measures it).

Units: m, s, m/s, m/s^2.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

TEXT = "SafeSplat: vehicle off its model, margin widened"


class ModelWatch:
    """tracking_error_mps2: delta; window_s: how long the excess must hold, s; widen_margin_m, speed_limit_mps:
    the response once latched (module docstring). `observe` on the control thread, once per observer sample."""

    def __init__(self, tracking_error_mps2: float, window_s: float, widen_margin_m: float, speed_limit_mps: float):
        self.tracking_error_mps2 = tracking_error_mps2
        self.window_s = window_s
        self.widen_margin_m = widen_margin_m
        self.speed_limit_mps = speed_limit_mps
        self._samples: deque[tuple[float, float]] = deque()  # (t_s, |r|^2 less the noise's share)
        self._over_since_s = math.nan  # since when the excess has been above delta
        self.latched = False
        self.latched_at_s = math.nan
        self.excess_mps2 = 0.0  # the last window's excess
        self.excess_max_mps2 = 0.0  # the largest seen over a full window
        self.samples = 0

    def observe(self, t_s: float, residual_mps2, span_s: float, velocity_sigma_mps: float) -> bool:
        """Take one observer residual (3,) over an interval of span_s, with the velocity sigma reported then;
        True when this sample latched the watch."""
        r = np.asarray(residual_mps2, dtype=np.float64)
        if not (np.isfinite(r).all() and math.isfinite(span_s) and span_s > 0):
            return False
        sv = velocity_sigma_mps if math.isfinite(velocity_sigma_mps) and velocity_sigma_mps > 0 else 0.0
        self.samples += 1
        self._samples.append((t_s, float(r @ r) - 6.0 * sv * sv / (span_s * span_s)))
        while self._samples and self._samples[0][0] < t_s - self.window_s:
            self._samples.popleft()
        if self._samples[0][0] > t_s - 0.5 * self.window_s:
            return False  # not half a window of samples yet
        self.excess_mps2 = math.sqrt(max(sum(x for _, x in self._samples) / len(self._samples), 0.0))
        self.excess_max_mps2 = max(self.excess_max_mps2, self.excess_mps2)
        if self.excess_mps2 <= self.tracking_error_mps2:
            self._over_since_s = math.nan
            return False
        if math.isnan(self._over_since_s):
            self._over_since_s = t_s
        if self.latched or t_s - self._over_since_s < self.window_s:
            return False
        self.latched, self.latched_at_s = True, t_s
        return True

    @property
    def extra_margin_m(self) -> float:
        return self.widen_margin_m if self.latched else 0.0

    @property
    def limit_mps(self) -> float:
        return self.speed_limit_mps if self.latched else math.inf
