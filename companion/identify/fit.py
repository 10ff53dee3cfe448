"""The vehicle's actuation model and error sizes, fitted to a flight (`companion.identify.flight_log.FlightLog`).

The model is the filter's (filter.actuation), per NED axis i with a constant bias b_i:

    da/dt = (u(t - L) - a) / tau_i,      dv/dt = a - k v + b_i.

The lag state a depends on the commands alone, so it is run over each stretch of the flight in the air under
fresh acceleration commands (from a = u at the stretch's start; the first WARMUP_S is not scored). The velocity
is predicted over windows of WINDOW_S from the measured velocity at each window's start (multiple shooting: the
estimate's slow drift and what the model leaves out do not pile up over the flight):

    v(t) = exp(-k (t - t0)) (v(t0) - F(t0)) + F(t),     F' = -k F + a + b from the stretch's start,

exact on the grid of steps h = GRID_S for a command held over each step (the one in force at the step's
middle): with alpha = exp(-h / tau), beta = exp(-k h), g = (1 - beta) / k and c = (alpha - beta) / (k - 1 / tau),

    a[n+1] = alpha a[n] + (1 - alpha) u[n],     F[n+1] = beta F[n] + (g - c) u[n] + c a[n] + g b.

tau_x, tau_y, tau_z, k and b are found by least squares (scipy) at each dead time L on a COARSE_S grid up to
MAX_DEAD_TIME_S, then on a GRID_S grid about the best of those, and the L with the least residual is kept.
How well the model explains the flight: per axis, the share of the windows' velocity change it explains (R^2)
and the RMS velocity residual. What it leaves: the tracking error, the residual acceleration averaged over
TRACKING_WINDOW_S (the observer of `control.disturbance_*` takes out slower errors), as its 99th percentile.

With the truth in the log (simulation), the estimate's error: per axis RMS, 99th percentile and largest, of the
position and of the velocity, and against the standard deviations the vehicle reported, how many of them the
error reached (99th percentile): what `estimate.sigmas` must be for the reported uncertainty to cover it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter, lfilter_zi

from companion.identify.flight_log import FlightLog

GRID_S = 0.005
WINDOW_S = 1.0
WARMUP_S = 0.5
COMMAND_STALE_S = 0.2  # a command older than this is no longer in force (the daemon sends at >= 20 Hz)
ESTIMATE_GAP_S = 0.25  # a longer gap between estimates ends a stretch
MAX_DEAD_TIME_S = 0.25
COARSE_S = 0.02  # the dead time's first grid; then GRID_S within COARSE_S of its best
#: Bounds of (tau_x, tau_y, tau_z s, k 1/s, b_x, b_y, b_z m/s^2) in the least squares.
LOWER, UPPER = (0, 0, 0, 0, -3, -3, -3), (2, 2, 2, 5, 3, 3, 3)
_NAMES = ("lag x", "lag y", "lag z", "drag", "bias x", "bias y", "bias z")
TRACKING_WINDOW_S = 0.5
MIN_SCORED_S = 5.0  # less flight than this under commands is too little to fit
MAX_COMMAND_PERIOD_S = 0.05  # commands logged less often than this cannot time a dead time of tens of ms


class FitError(ValueError):
    """The flight does not hold enough to fit the model (too short, no commands in the air)."""


@dataclass(frozen=True)
class ActuationFit:
    """dead_time_s L, lag_s (tau_x, tau_y, tau_z), drag_per_s k, bias_mps2 (3,): the model; explained (3,): R^2 of
    the windows' velocity change per axis; residual_rms_mps (3,); tracking_error_mps2: the 99th percentile of the
    residual acceleration (module docstring); scored_s: the flight time the fit is scored on; cost_by_dead_time:
    (L, RMS residual) over the grid; at_bounds: the parameters the fit left at an upper bound (UPPER)."""

    dead_time_s: float
    lag_s: tuple[float, float, float]
    drag_per_s: float
    bias_mps2: tuple[float, float, float]
    explained: tuple[float, float, float]
    residual_rms_mps: tuple[float, float, float]
    tracking_error_mps2: float
    scored_s: float
    cost_by_dead_time: tuple[tuple[float, float], ...]
    at_bounds: tuple[str, ...] = ()


@dataclass(frozen=True)
class EstimateFit:
    """Per axis: position_rms_m, position_p99_m, position_max_m, and the same of the velocity (m/s); sigmas_p99
    (position, velocity): the 99th percentile of |error| / reported sigma (NaN where nothing was reported)."""

    position_rms_m: tuple[float, float, float]
    position_p99_m: tuple[float, float, float]
    position_max_m: tuple[float, float, float]
    velocity_rms_mps: tuple[float, float, float]
    velocity_p99_mps: tuple[float, float, float]
    velocity_max_mps: tuple[float, float, float]
    sigmas_p99: tuple[float, float]
    samples: int


@dataclass(frozen=True)
class _Stretch:
    """A stretch on the grid: t (n,), the measured velocity (n,3), and window starts (indices into it)."""

    t: np.ndarray
    v: np.ndarray
    starts: np.ndarray


def fit_actuation(log: FlightLog) -> ActuationFit:
    """The ActuationFit of the flight (module docstring); FitError if it holds too little, or its commands were
    logged too seldom to time the response."""
    period = float(np.median(np.diff(log.t_cmd_s))) if log.t_cmd_s.size > 1 else math.inf
    if period > MAX_COMMAND_PERIOD_S:
        raise FitError(f"{log.source}: the acceleration commands are logged every {period * 1e3:.0f} ms, too seldom to "
                       "time the vehicle's response (PX4's default logger profile logs trajectory_setpoint at 5 Hz): fit "
                       "the daemon's tlog of the same flight, or have PX4 log it at its full rate (`safer-splat "
                       "identify --px4-logger-topics` prints the etc/logging/logger_topics.txt to put on its SD card)")
    stretches = _stretches(log)
    scored = sum(len(s.starts) for s in stretches) * WINDOW_S
    if scored < MIN_SCORED_S:
        raise FitError(f"{log.source}: {scored:.1f} s in the air under acceleration commands; "
                       f"at least {MIN_SCORED_S:.0f} s are needed")
    best, costs = None, {}
    x0 = np.array([0.2, 0.2, 0.05, 0.5, 0.0, 0.0, 0.0])

    def at(dead: float):
        nonlocal best, x0
        dead = round(float(dead), 4)
        if dead in costs or not 0.0 <= dead <= MAX_DEAD_TIME_S + 1e-9:
            return
        commands = [_commands_at(log, s.t + 0.5 * GRID_S - dead) for s in stretches]  # held over each step
        res = least_squares(lambda x: _residuals(x, stretches, commands), x0, bounds=(LOWER, UPPER),
                            x_scale=[0.1] * 4 + [0.5] * 3)
        costs[dead] = math.sqrt(2.0 * res.cost / max(res.fun.size, 1))
        if best is None or res.cost < best[1].cost:
            best = (dead, res, commands)
        x0 = res.x  # the next dead time starts from this answer

    for dead in np.arange(0.0, MAX_DEAD_TIME_S + 1e-9, COARSE_S):  # coarse, then GRID_S about the best
        at(dead)
    centre = best[0]
    for dead in np.arange(centre - COARSE_S, centre + COARSE_S + 1e-9, GRID_S):
        at(dead)
    dead, res, commands = best
    d = _residuals(res.x, stretches, commands, detail=True)
    x = res.x
    return ActuationFit(dead, (float(x[0]), float(x[1]), float(x[2])), float(x[3]),
                        (float(x[4]), float(x[5]), float(x[6])),
                        tuple(float(1.0 - r / c) if c > 0 else math.nan for r, c in zip(d.squares, d.change)),
                        tuple(float(math.sqrt(r / d.samples)) for r in d.squares),
                        float(np.percentile(d.tracking, 99)) if d.tracking.size else math.nan, scored,
                        tuple(sorted(costs.items())),
                        tuple(n for n, v, hi in zip(_NAMES, x, UPPER) if v >= hi - 1e-6))


def fit_estimate(log: FlightLog) -> EstimateFit | None:
    """The EstimateFit of the flight's airborne part, or None without the truth in the log."""
    if log.truth_p_ned is None or log.truth_v_ned is None:
        return None
    air = log.in_air
    if not air.any():
        raise FitError(f"{log.source}: the vehicle was never in the air")
    ep = log.p_ned[air] - log.truth_p_ned[air]
    ev = log.v_ned[air] - log.truth_v_ned[air]

    def stats(e):
        a = np.abs(e)
        return (tuple(float(x) for x in np.sqrt(np.mean(e * e, axis=0))),
                tuple(float(x) for x in np.percentile(a, 99, axis=0)), tuple(float(x) for x in a.max(axis=0)))

    def sigmas(e, sigma):
        if sigma is None:
            return math.nan
        s = sigma[air]
        ok = np.isfinite(s) & (s > 0)
        return float(np.percentile(np.abs(e[ok]).max(axis=1) / s[ok], 99)) if ok.any() else math.nan

    return EstimateFit(*stats(ep), *stats(ev), (sigmas(ep, log.sigma_p_m), sigmas(ev, log.sigma_v_mps)), int(air.sum()))


def _stretches(log: FlightLog) -> list[_Stretch]:
    """The flight on the grid where the vehicle was in the air under a fresh command, cut into stretches."""
    if log.t_s.size < 2 or log.t_cmd_s.size == 0:
        return []
    grid = np.arange(max(log.t_s[0], log.t_cmd_s[0]), log.t_s[-1], GRID_S)
    k = np.searchsorted(log.t_cmd_s, grid, side="right") - 1
    fresh = (k >= 0) & (grid - log.t_cmd_s[np.maximum(k, 0)] <= COMMAND_STALE_S)
    fresh &= np.isfinite(log.u_ned[np.maximum(k, 0)]).all(axis=1)
    j = np.clip(np.searchsorted(log.t_s, grid), 1, log.t_s.size - 1)
    covered = (log.t_s[j] - log.t_s[j - 1]) <= ESTIMATE_GAP_S
    air = log.in_air[j - 1] & log.in_air[j]
    ok = fresh & covered & air
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    out = []
    per_window = int(round(WINDOW_S / GRID_S))
    for a, b in zip(edges[::2], edges[1::2]):
        first = a + int(round(WARMUP_S / GRID_S))
        starts = np.arange(first, b - per_window, per_window) - a
        if starts.size:
            t = grid[a:b]
            v = np.stack([np.interp(t, log.t_s, log.v_ned[:, i]) for i in range(3)], axis=1)
            out.append(_Stretch(t, v, starts))
    return out


def _commands_at(log: FlightLog, t: np.ndarray) -> np.ndarray:
    """The command in force at each time t (n,3); zero before the first and where none was."""
    k = np.searchsorted(log.t_cmd_s, t, side="right") - 1
    u = log.u_ned[np.maximum(k, 0)]
    return np.where(((k >= 0) & np.isfinite(u).all(axis=1))[:, None], np.nan_to_num(u), 0.0)


@dataclass(frozen=True)
class _Detail:
    """Of the windows at the fit: per-axis sums of squares of the velocity residual (squares) and of the velocity
    change (change), samples per axis, and the tracking residuals (m/s^2, flattened)."""

    squares: np.ndarray
    change: np.ndarray
    samples: int
    tracking: np.ndarray


def _residuals(x, stretches: list[_Stretch], commands: list[np.ndarray], detail: bool = False):
    """The windows' velocity residuals (flattened, for the least squares), or with detail their _Detail."""
    taus, k, bias = x[:3], x[3], x[4:7]
    beta = math.exp(-k * GRID_S)
    gain = (1.0 - beta) / k if k > 1e-12 else GRID_S
    per_window = int(round(WINDOW_S / GRID_S))
    offsets = np.arange(1, per_window + 1)
    lag_track = int(round(TRACKING_WINDOW_S / GRID_S))
    res, sq, change, tracking, n = [], np.zeros(3), np.zeros(3), [], 0
    for s, u in zip(stretches, commands):
        drive = np.empty_like(u)  # F's input over each grid step, integrated exactly (module docstring)
        for i in range(3):
            if taus[i] > 1e-9:
                alpha = math.exp(-GRID_S / taus[i])
                b_f, a_f = [0.0, 1.0 - alpha], [1.0, -alpha]
                a = lfilter(b_f, a_f, u[:, i], zi=lfilter_zi(b_f, a_f) * u[0, i])[0]
                rate = k - 1.0 / taus[i]
                c = (alpha - beta) / rate if abs(rate) > 1e-9 else GRID_S * beta
                drive[:, i] = (gain - c) * u[:, i] + c * a
            else:
                drive[:, i] = gain * u[:, i]
        f = lfilter([0.0, 1.0], [1.0, -beta], drive + gain * bias, axis=0)
        idx = s.starts[:, None] + offsets[None, :]  # (windows, per_window)
        model = (beta ** offsets)[None, :, None] * (s.v[s.starts] - f[s.starts])[:, None, :] + f[idx]
        r = model - s.v[idx]
        res.append(r.ravel())
        if detail:
            sq += (r * r).sum(axis=(0, 1))
            change += ((s.v[idx] - s.v[s.starts][:, None, :]) ** 2).sum(axis=(0, 1))
            n += r.shape[0] * r.shape[1]
            # The residual's change over TRACKING_WINDOW_S within each window, as an acceleration.
            tracking.append(np.abs(r[:, lag_track:, :] - r[:, :-lag_track, :]).ravel() / TRACKING_WINDOW_S)
    if not detail:
        return np.concatenate(res) if res else np.zeros(0)
    return _Detail(sq, change, max(n, 1), np.concatenate(tracking) if tracking else np.zeros(0))
