"""A speed limit from the online map's lag: what was seen must reach the filter before the vehicle does.

The filter protects against the map it holds. With online mapping, a surface first seen at time t
reaches the filter only after the mapping lag L (keyframe selection, seeding, publishing, the
filter's index build; seconds when the worker falls behind on a loaded CPU). A surface can first
come into view as close as a distance D (the sensor's reliable range, or the edge of an occluder the
vehicle flies round). Flying at speed v, the vehicle covers v L before the filter knows the surface,
and then needs v^2 / (2 a) to stop at the deceleration a the acceleration box guarantees. It can
stop short of the barrier (radius rho) if

    v L + v^2 / (2 a) <= D - rho,    i.e.   v <= v_lim(L) = a (-L + sqrt(L^2 + 2 (D - rho) / a)),

the positive root. `SpeedGovernor.limit_mps` is that bound (never below `min_speed_mps`, so the
vehicle can always creep, and can hover), and `SpeedGovernor.shape` holds the pilot's demand to it
with a first-order barrier on the speed, h_s = v_lim^2 - |v|^2 >= 0:

    dh_s/dt = -2 v^T u >= -gamma h_s,

projecting u_des onto that half-space when it leaves it (the smallest change, along v; a demand
within the limit passes unchanged, bit for bit). The CBF safety filter then filters the shaped
demand against the map as before: the governor only lowers the speed at which unmapped surfaces
are met; it is not part of the filter's guarantee, and it never loosens it.

Frames and units: NED, m, s, m/s, m/s^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SpeedGovernor:
    """reveal_distance_m: D; rho_m: the filter's robot radius plus margin; decel_mps2: a (the
    acceleration box's limit); gain_per_s: gamma; min_speed_mps: the floor of the limit."""

    reveal_distance_m: float
    rho_m: float
    decel_mps2: float
    gain_per_s: float
    min_speed_mps: float

    def limit_mps(self, lag_s: float, margin_m: float = 0.0) -> float:
        """v_lim for a mapping lag of lag_s seconds (negative counts as 0), with margin_m (m) of room kept
        beyond rho this step (the estimate's error: D - rho shrinks by it); an unknown (non-finite) lag
        gives the floor."""
        room = self.reveal_distance_m - self.rho_m - margin_m
        if not math.isfinite(lag_s) or room <= 0:
            return self.min_speed_mps
        lag = max(lag_s, 0.0)
        a = self.decel_mps2
        v = a * (-lag + math.sqrt(lag * lag + 2.0 * room / a))
        return max(v, self.min_speed_mps)

    def shape(self, velocity_ned: np.ndarray, u_des: np.ndarray, v_lim: float) -> tuple[np.ndarray, bool]:
        """(the demand held to the speed limit, whether it was changed). u_des is returned itself when
        it keeps -2 v^T u >= -gamma (v_lim^2 - |v|^2)."""
        v = np.asarray(velocity_ned, dtype=np.float64)
        speed_sq = float(v @ v)
        rhs = -self.gain_per_s * (v_lim * v_lim - speed_sq)
        lhs = -2.0 * float(v @ u_des)
        if lhs >= rhs or speed_sq == 0.0:
            return u_des, False
        # u = u_des + lam (-2 v) with lam chosen so the row holds with equality.
        lam = (rhs - lhs) / (4.0 * speed_sq)
        u = u_des - 2.0 * lam * v
        limit = self.decel_mps2
        peak = float(np.abs(u).max())
        if peak > limit:  # into the box, direction kept: there the speed falls at the box's rate
            u = u * (limit / peak)
        return u, True
