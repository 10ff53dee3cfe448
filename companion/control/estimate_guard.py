"""The estimate guard: the barrier keeps room for the state estimate's error, from what the vehicle reports.

The filter decides on the estimate (p^, v^), not on the vehicle's true state (p, v) = (p^ + e_p, v^ + e_v). Along
a surface's normal n, write g for the true gap (distance less the robot's inflated radius) and g^ for the gap the
filter holds. The rows of Eq. (11) keep g^'' + (alpha + beta) g^' + alpha beta g^ >= 0 with g^' taken from v^, while
the vehicle moves with v. Held at the barrier (the rows binding), the true gap obeys

    g'' + (alpha + beta) g' + alpha beta g = -(alpha + beta) n.e_v - alpha beta n.e_p,

a stable second-order loop with roots -alpha and -beta, whose impulse response is non-negative: for errors bounded
by |n.e_p| <= E_p and |n.e_v| <= E_v the vehicle is carried no further than E_p + (alpha + beta) E_v / (alpha beta)
into the barrier (the steady state of a measurement-robust CBF, Cosner et al., 2021). So inflating the robot by

    margin = E_p + (alpha + beta) E_v / (alpha beta)                        (filter.error_margin_m)

keeps the true robot sphere out of the surface. The filter decides on the lag's lookahead point q = p + tau v
(filter.actuation), whose error is e_p + tau e_v, with its velocity's (1 - tau k) e_v: the margin takes tau E_v more
(tau: the longest lag, `lookahead_s`), beyond the configured floors too. The bounds come from the vehicle's own
report of its uncertainty, as standard deviations: PX4's ODOMETRY carries EKF2's position and velocity variances
(pose_covariance[0, 6, 11], velocity_covariance[0, 6, 11]; NaN where unknown), ESTIMATOR_STATUS its horizontal and
vertical position accuracy (pos_horiz_accuracy covers both horizontal axes, and EKF2 raises it while
dead-reckoning). Taken isotropically (the robot is inflated the same way in every direction), E_p = k max(sigma_p),
E_v = k max(sigma_v), k = `estimate.sigmas` (3 by default). The configured filter.estimate_error_m /
estimate_velocity_error_mps are floors: each step the filter gets the part of the margin beyond what they already
keep.

An estimator's sigma is not a bound on its error against the world: on PX4 SITL's GPS set-up EKF2 reported 0.21 m
and 0.10 m/s per axis while it was 0.24-0.26 m RMS (0.57 m at most) and 0.10-0.26 m/s RMS (0.76 m/s at most) off
SIH's truth; with the harness's vision feed it reported 3 mm while 4 cm off. k and the floors are what a user sets
from a flight with ground truth (README, "Your vehicle"); the guard makes what is reported count, never less.

In the air the margin never shrinks (the largest applied since take-off holds) and an uncertain verdict stays
until the vehicle is on the ground again: an estimate that was once that poor in this flight is not trusted
again because it says it got better (EKF2's sigma falls within seconds of a GPS glitch; its error need not).

Verdicts (`EstimateVerdict.state`), each said once when it changes:
  * trusted: both sigmas known and fresh, the margin at most `estimate.max_margin_m`: the filter keeps the margin.
  * uncertain: the margin exceeds max_margin_m (an estimate too poor for the spacing of the map: at a 1 m margin a
    0.5 m vehicle no longer fits a doorway): the filter keeps the whole margin and the speed is held to
    `estimate.creep_speed_mps`.
  * unknown: no sigma reported (a vehicle that sends no covariance; NaN, negative or stale reports): nothing tells
    how wrong the estimate is, so by default (`estimate.unreported: creep`) the speed is held to the creep speed
    with the configured floors as the only margin; `configured` trusts the floors at full speed (for a vehicle
    whose estimate's error the integrator has measured and configured).

Frames and units: NED, m, m/s, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from filter import error_margin_m

#: Upper-right-triangle indices of the diagonal's first three entries of a MAVLink 6x6 covariance (x, y, z).
_DIAGONAL = (0, 6, 11)


@dataclass(frozen=True)
class EstimateVerdict:
    """state: "trusted", "uncertain" or "unknown" (module docstring); margin_m: the room the barrier keeps for the
    estimate's error (m, the configured floors included); extra_margin_m: the part beyond the floors, for the
    filter; speed_limit_mps: inf, or the creep speed; position_sigma_m / velocity_sigma_mps: the largest reported
    standard deviations (NaN where unknown)."""

    state: str
    margin_m: float
    extra_margin_m: float
    speed_limit_mps: float
    position_sigma_m: float
    velocity_sigma_mps: float

    @property
    def text(self) -> str:
        """The STATUSTEXT said when the verdict changes (at most 50 characters)."""
        if self.state == "trusted":
            return f"SafeSplat: estimate margin {self.margin_m:.2f} m"
        if self.state == "uncertain":
            return f"SafeSplat: estimate poor, margin {self.margin_m:.2f} m, creeping"
        return "SafeSplat: estimate error unreported, creeping" if math.isfinite(self.speed_limit_mps) \
            else "SafeSplat: estimate error unreported, configured"


def _sigma(variances) -> float:
    """The largest standard deviation of three reported variances; NaN if any is NaN, infinite or negative."""
    v = np.asarray(variances, dtype=np.float64)
    if not (np.isfinite(v).all() and (v >= 0).all()):
        return math.nan
    return float(math.sqrt(v.max()))


class EstimateGuard:
    """The estimate's reported uncertainty and the verdict on it (module docstring).

    `update(msg, now_s)` takes the autopilot's ODOMETRY and ESTIMATOR_STATUS (on the event loop); `verdict(now_s)`
    is read on the control thread (each report is stored as one tuple assignment). Reports older than
    `report_timeout_s` are not used. Arguments are the `estimate` config section's keys and the filter's gains
    and configured floors; lookahead_s: the longest actuation lag (s)."""

    def __init__(self, sigmas: float, max_margin_m: float, creep_speed_mps: float, unreported: str,
                 report_timeout_s: float, alpha: float, beta: float, floor_position_m: float = 0.0,
                 floor_velocity_mps: float = 0.0, lookahead_s: float = 0.0):
        if unreported not in ("creep", "configured"):
            raise ValueError(f"unreported={unreported!r}: 'creep' or 'configured'")
        self.sigmas, self.max_margin_m, self.creep_speed_mps = sigmas, max_margin_m, creep_speed_mps
        self.unreported, self.report_timeout_s = unreported, report_timeout_s
        self.alpha, self.beta = alpha, beta
        self.floor_position_m, self.floor_velocity_mps = floor_position_m, floor_velocity_mps
        self.lookahead_s = lookahead_s
        self._odometry = (math.nan, math.nan, -math.inf)  # (sigma_p, sigma_v, received_s)
        self._status = (math.nan, -math.inf)  # (the larger of ESTIMATOR_STATUS's accuracies, received_s)
        self._flight_worst: EstimateVerdict | None = None  # the verdict with the largest margin since take-off
        self.reports = 0
        self.rejected = 0  # reports with a NaN, infinite or negative uncertainty

    def update(self, msg, now_s: float) -> None:
        kind = msg.get_type()
        if kind == "ODOMETRY":
            sp = _sigma([msg.pose_covariance[i] for i in _DIAGONAL])
            sv = _sigma([msg.velocity_covariance[i] for i in _DIAGONAL])
            self.reports += 1
            self.rejected += math.isnan(sp) or math.isnan(sv)
            self._odometry = (sp, sv, now_s)
        elif kind == "ESTIMATOR_STATUS":
            acc = np.array([msg.pos_horiz_accuracy, msg.pos_vert_accuracy], dtype=np.float64)
            ok = bool(np.isfinite(acc).all() and (acc >= 0).all())
            self.reports += 1
            self.rejected += not ok
            self._status = (float(acc.max()) if ok else math.nan, now_s)

    def verdict(self, now_s: float, in_air: bool = False) -> EstimateVerdict:
        """The verdict now; in_air: the vehicle is flying (the margin and an uncertain verdict then hold until
        a verdict with in_air False, module docstring)."""
        out = self._reported(now_s)
        if not in_air:
            self._flight_worst = None
            return out
        worst = self._flight_worst
        if out.state == "unknown" or worst is None:
            self._flight_worst = worst if out.state == "unknown" else out
            return out
        state = "uncertain" if "uncertain" in (out.state, worst.state) else "trusted"
        kept = EstimateVerdict(state, max(out.margin_m, worst.margin_m), max(out.extra_margin_m, worst.extra_margin_m),
                               self.creep_speed_mps if state == "uncertain" else math.inf,
                               out.position_sigma_m, out.velocity_sigma_mps)
        self._flight_worst = kept
        return kept

    def _reported(self, now_s: float) -> EstimateVerdict:
        """The verdict of the reports alone (module docstring)."""
        sp, sv, odometry_s = self._odometry
        if now_s - odometry_s > self.report_timeout_s:
            sp = sv = math.nan
        accuracy, status_s = self._status
        if now_s - status_s <= self.report_timeout_s and math.isfinite(accuracy):
            sp = accuracy if math.isnan(sp) else max(sp, accuracy)
        floors = error_margin_m(self.alpha, self.beta, 0.0, self.floor_position_m, self.floor_velocity_mps)  # kept
        if math.isnan(sp) or math.isnan(sv):
            limit = self.creep_speed_mps if self.unreported == "creep" else math.inf
            lookahead = self.lookahead_s * self.floor_velocity_mps
            return EstimateVerdict("unknown", floors + lookahead, lookahead, limit, sp, sv)
        k = self.sigmas
        position_m = max(k * sp, self.floor_position_m)
        velocity_mps = max(k * sv, self.floor_velocity_mps)
        margin = error_margin_m(self.alpha, self.beta, 0.0, position_m, velocity_mps) + self.lookahead_s * velocity_mps
        extra = max(margin - floors, 0.0)
        if margin > self.max_margin_m:
            return EstimateVerdict("uncertain", margin, extra, self.creep_speed_mps, sp, sv)
        return EstimateVerdict("trusted", margin, extra, math.inf, sp, sv)
