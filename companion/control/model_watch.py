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
The excess is blind to a lag mismatch on a noisy estimate: a 0.5 s lag configured as 0.18 s leaves ~0.3 m/s^2 RMS,
about the noise's own share on the simulator. So the watch also flies a rival: the same model with `slower_lag_s`
more lag on every axis, its own predictor fed the same commands and measured velocities. Both residuals carry the
same measurement noise, so their difference cancels most of it: per observer interval d = |r_configured|^2 -
|r_rival|^2, and when over `compare_window_s` the mean of d is above zero by RIVAL_Z of its standard errors (the
rival explains the flight better, and not by chance), the vehicle is slower than configured (nearer the rival than
the configured model) and the watch latches the same way. The configured vehicle leaves d negative.

This is a response, not a new guarantee: a closed loop with an unmodelled lag can cycle against a wall (0.5 m/s
swings on a 0.5 s lag configured as 0.18 s); the margin keeps the cycle off the wall and the lower speed shrinks
the approach it starts from. The guarantee is for the configured model (`safer-splat identify` measures it).

Units: m, s, m/s, m/s^2.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from filter.actuation import StatePredictor

TEXT = "SafeSplat: vehicle off its model, margin widened"
RIVAL_Z = 4.0


class ModelWatch:
    """tracking_error_mps2: delta; window_s: how long the excess must hold, s; widen_margin_m, speed_limit_mps:
    the response once latched; rival: the slower model's predictor (None: no comparison), compared over
    compare_window_s (module docstring). `sent` and `observe` on the control thread: every command sent, and
    once per observer sample of the configured model's predictor."""

    def __init__(self, tracking_error_mps2: float, window_s: float, widen_margin_m: float, speed_limit_mps: float,
                 rival: StatePredictor | None = None, compare_window_s: float = 10.0):
        self.rival, self.compare_window_s = rival, compare_window_s
        self._pairs: deque[tuple[float, float, float]] = deque()  # (t_s, |r configured|^2, |r rival|^2)
        self._rival_last = (math.nan, math.nan)  # (t_s, |r|^2) of the rival's last sample
        self.rival_z = math.nan  # the last full window's mean of d in standard errors (module docstring)
        self.reason = ""  # why it latched: "excess" or "slower"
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

    def sent(self, t_s: float, u_ned) -> None:
        """A command sent at t_s (m/s^2 NED), for the rival's model."""
        if self.rival is not None:
            self.rival.command(t_s, u_ned)

    def measured(self, t_s: float, velocity_ned) -> None:
        """A measured velocity (m/s NED) of time t_s, as the configured model's predictor observes it: the rival
        observes it too, on the same schedule, so their samples pair up."""
        if self.rival is None:
            return
        taken = self.rival.samples
        self.rival.observe(t_s, velocity_ned)
        if self.rival.samples != taken and np.isfinite(self.rival.residual).all():
            rr = self.rival.residual
            self._rival_last = (t_s, float(rr @ rr))

    def observe(self, t_s: float, residual_mps2, span_s: float, velocity_sigma_mps: float) -> bool:
        """Take one observer residual (3,) over an interval of span_s, with the velocity sigma reported then;
        True when this sample latched the watch."""
        r = np.asarray(residual_mps2, dtype=np.float64)
        if not (np.isfinite(r).all() and math.isfinite(span_s) and span_s > 0):
            return False
        latched = self._compare(t_s, float(r @ r))
        sv = velocity_sigma_mps if math.isfinite(velocity_sigma_mps) and velocity_sigma_mps > 0 else 0.0
        self.samples += 1
        self._samples.append((t_s, float(r @ r) - 6.0 * sv * sv / (span_s * span_s)))
        while self._samples and self._samples[0][0] < t_s - self.window_s:
            self._samples.popleft()
        if self._samples[0][0] > t_s - 0.5 * self.window_s:
            return latched  # not half a window of samples yet
        self.excess_mps2 = math.sqrt(max(sum(x for _, x in self._samples) / len(self._samples), 0.0))
        self.excess_max_mps2 = max(self.excess_max_mps2, self.excess_mps2)
        if self.excess_mps2 <= self.tracking_error_mps2:
            self._over_since_s = math.nan
            return latched
        if math.isnan(self._over_since_s):
            self._over_since_s = t_s
        if self.latched or t_s - self._over_since_s < self.window_s:
            return latched
        return self._latch(t_s, "excess")

    def _compare(self, t_s: float, r2: float) -> bool:
        """The configured model's |r|^2 of time t_s against the rival's sample of the same interval."""
        if self.rival is None or self._rival_last[0] != t_s:
            return False
        self._pairs.append((t_s, r2, self._rival_last[1]))
        while self._pairs and self._pairs[0][0] < t_s - self.compare_window_s:
            self._pairs.popleft()
        if self._pairs[0][0] > t_s - 0.9 * self.compare_window_s:
            return False  # not a full window yet
        d = np.array([p[1] - p[2] for p in self._pairs])
        spread = float(d.std(ddof=1)) if d.size > 1 else 0.0
        self.rival_z = float(d.mean()) / (spread / math.sqrt(d.size)) if spread > 0 else math.nan
        if self.latched or not self.rival_z > RIVAL_Z:
            return False
        return self._latch(t_s, "slower")

    def _latch(self, t_s: float, reason: str) -> bool:
        self.latched, self.latched_at_s, self.reason = True, t_s, reason
        return True

    @property
    def extra_margin_m(self) -> float:
        return self.widen_margin_m if self.latched else 0.0

    @property
    def limit_mps(self) -> float:
        return self.speed_limit_mps if self.latched else math.inf
