"""What `safer-splat identify` prints: the config block to paste, and how well the model explains the flight.

The block holds the keys of config/default.yaml the fit sets: control.actuation_* (the horizontal lag is the
larger of x and y: a slower vehicle than modelled is the unsafe mistake), filter.tracking_error_mps2 (the
tracking error the fit leaves, at least the measurement's own), and with the truth in the log
filter.estimate_error_m / estimate_velocity_error_mps (the 99th percentile of the error on any axis) and
estimate.sigmas (how many reported standard deviations the error reached, never below the default 3). Each
value is rounded up to the key's resolution and clamped to the key's range, and a clamp is said.
"""

from __future__ import annotations

import math

from companion.identify.fit import ActuationFit, EstimateFit

#: Explained share of the velocity change below which the model is said not to explain the flight.
POOR_FIT = 0.8
_TRACKING_MAX_MPS2 = 5.0  # filter.accel_limit_mps2's default: tracking_error_mps2 may not exceed it
_ESTIMATE_MAX = 1.0  # filter.estimate_error_m / estimate_velocity_error_mps: in [0, 1]
_DEFAULT_SIGMAS = 3.0


def config_block(source: str, act: ActuationFit | None, est: EstimateFit | None) -> str:
    """The YAML block (with comments) of the keys the fit sets (act None: the estimate's only)."""
    notes: list[str] = []

    def clamp(name, value, top):
        if value > top:
            notes.append(f"# {name}: measured {value:.3f}, above the key's limit {top:g}: the vehicle needs attention")
            return top
        return value

    lines = [f"# safer-splat identify: {source}"]
    if act is not None:
        lag_xy = max(act.lag_s[0], act.lag_s[1])
        lines[0] += f", {act.scored_s:.0f} s in the air under acceleration commands"
        lines += ["control:",
                  f"  actuation_dead_time_s: {_up(act.dead_time_s, 0.005):.3f}",
                  f"  actuation_lag_s: {_up(lag_xy, 0.01):.2f}  # the larger of x {act.lag_s[0]:.3f}, y {act.lag_s[1]:.3f}",
                  f"  actuation_lag_z_s: {_up(act.lag_s[2], 0.01):.2f}",
                  f"  actuation_drag_per_s: {_near(act.drag_per_s, 0.05):.2f}"]
    if act is not None or est is not None:
        lines.append("filter:")
    if act is not None:
        tracking = clamp("tracking_error_mps2", act.tracking_error_mps2, _TRACKING_MAX_MPS2)
        lines.append(f"  tracking_error_mps2: {_up(tracking, 0.05):.2f}")
    if est is not None:
        ep = clamp("estimate_error_m", max(est.position_p99_m), _ESTIMATE_MAX)
        ev = clamp("estimate_velocity_error_mps", max(est.velocity_p99_mps), _ESTIMATE_MAX)
        lines += [f"  estimate_error_m: {_up(ep, 0.01):.2f}",
                  f"  estimate_velocity_error_mps: {_up(ev, 0.01):.2f}"]
        worst = max((s for s in est.sigmas_p99 if math.isfinite(s)), default=math.nan)
        if math.isfinite(worst):
            lines += ["estimate:", f"  sigmas: {max(_DEFAULT_SIGMAS, _up(worst, 0.5)):.1f}"
                      f"  # the error reached {worst:.1f} reported standard deviations (99th percentile)"]
    return "\n".join(lines + notes)


def quality_lines(act: ActuationFit | None, est: EstimateFit | None) -> list[str]:
    """How well the model explains the flight, and the estimate's error, in words and figures."""
    axes = "xyz"
    out = []
    if act is not None:
        out += [f"model: dead time {act.dead_time_s * 1e3:.0f} ms, lag x/y/z {act.lag_s[0]:.3f} / {act.lag_s[1]:.3f} / "
                f"{act.lag_s[2]:.3f} s, drag {act.drag_per_s:.3f} /s, bias "
                f"{' / '.join(f'{b:+.3f}' for b in act.bias_mps2)} m/s^2 (the disturbance observer takes it out in flight)",
                "explained share of the velocity change over 1 s windows: "
                + ", ".join(f"{a} {e:.3f}" for a, e in zip(axes, act.explained))
                + "; velocity residual RMS " + " / ".join(f"{r:.3f}" for r in act.residual_rms_mps) + " m/s",
                f"tracking error left (99th percentile over {0.5:g} s): {act.tracking_error_mps2:.3f} m/s^2"]
        if min(act.explained) < POOR_FIT:
            out.append(f"WARNING: the model explains less than {POOR_FIT:.0%} of the velocity change on some axis: the "
                       "vehicle does not follow this model (a log without enough motion, a wrong log, or a vehicle that "
                       "does not track acceleration setpoints); do not use the block")
        if act.at_bounds:
            out.append(f"WARNING: the fit stopped at the end of the range of {', '.join(act.at_bounds)}: this flight "
                       "does not determine it (no motion on that axis) or the vehicle is far from the model")
        edge = max(act.cost_by_dead_time)[0]
        if act.dead_time_s >= edge:
            out.append("WARNING: the best dead time is at the end of the range searched: the vehicle responds later "
                       f"than {edge:.2f} s, beyond what the filter is shown for")
    if est is None:
        out.append("estimate error: no truth in this log (only a simulator's log has it); measure it on a flight with "
                   "ground truth (motion capture, or PX4 SITL with the same estimator set-up)")
    else:
        out.append("estimate error, position RMS / p99 / max: " + "; ".join(
            f"{a} {r:.3f} / {p:.3f} / {m:.3f}" for a, r, p, m in zip(axes, est.position_rms_m, est.position_p99_m,
                                                                   est.position_max_m)) + " m")
        out.append("estimate error, velocity RMS / p99 / max: " + "; ".join(
            f"{a} {r:.3f} / {p:.3f} / {m:.3f}" for a, r, p, m in zip(axes, est.velocity_rms_mps, est.velocity_p99_mps,
                                                                   est.velocity_max_mps)) + " m/s")
        sp, sv = est.sigmas_p99
        out.append("the error against the reported standard deviations (99th percentile): "
                   + (f"position {sp:.1f}, velocity {sv:.1f} sigmas" if math.isfinite(sp) or math.isfinite(sv)
                      else "nothing reported"))
    return out


def _up(x: float, step: float) -> float:
    """x rounded up to a multiple of step (never below 0)."""
    return max(0.0, math.ceil(x / step - 1e-9) * step)


def _near(x: float, step: float) -> float:
    return max(0.0, round(x / step) * step)
