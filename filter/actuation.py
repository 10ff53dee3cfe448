"""What the vehicle does with an acceleration command, and its state when the next command takes effect.

The CBF of Eq. (11) is a guarantee for a double integrator whose acceleration is the command. PX4 is not
that vehicle: it closes no loop on an offboard acceleration setpoint, it tilts the thrust by it, so the
command reaches the airframe after a dead time L, through the attitude loop's lag tau, and drag slows the
vehicle (identified on PX4 SITL with its SIH quadrotor, sitl_tests.px4_calibration: L = 80 ms, tau =
0.18 s horizontally and ~0 vertically, k = 1.0 /s). Per NED axis:

    da/dt = (u(t - L) - a) / tau,      dv/dt = a - k v,      dp/dt = v

What the model leaves out (PX4's hover-thrust estimate error, an attitude trim, its drift across a command,
wind, a model that does not fit) acts as an extra acceleration d:  dv/dt = a - k v + d. With an observer
time constant T, `StatePredictor.observe` estimates it from the measured velocities: over a baseline of at
least `observer_baseline_s` the model predicts the velocity change from the commands sent, the measured
change differs by d times the interval, and that difference is blended in with weight interval / T and bounded
by `observer_limit_mps2` per axis (a wrong estimate is bounded; the filter's rows take it as the vehicle's
extra acceleration, see SafetyFilter.filter). A sample is taken at every measured state, over the newest
interval of at least the baseline that ends there, so the intervals overlap and the estimate's time constant is
T x (the interval between states / the baseline): 67 ms for T = 1 s, a 0.3 s baseline and 50 Hz odometry, not T.
That speed is what takes up PX4's drift across a command: the velocity tracking law cancels this estimate, and the
model watch judges the vehicle by what it leaves (filter.tracking_error_mps2 was measured with it). It also
carries the estimate's velocity noise and whatever the model misses of the vehicle's response to the filter's own
commands, inside the filter's loop: fed to the rows and the prediction it kept PX4 SITL's vehicle moving at a
ceiling and a floor (0.09-0.11 m/s against a hold's 0.06). So the prediction, the lookahead and the filter's
rows take `barrier_disturbance`: the steady part s of d, d low-passed with a time constant T_b
(`barrier_time_constant_s`, blended at each sample with weight (time since the last sample) / T_b), plus
whatever of d lies more than a band w (`barrier_band_mps2`) off it, per axis

    d_b = s + sign(d - s) max(|d - s| - w, 0),

so |d_b - d| <= w at all times: the estimate's scatter within the band stays out of the loop, and a step of d
(a gust) larger than w reaches the rows as fast as d does, less w. w = 0 is d itself; w = infinity the low-pass
alone (a 0.5 m/s^2 gust at the barrier then carries the vehicle into the wall before s has taken it up). The w
left over is the tracking error's share (filter.tracking_error_mps2 bounds it).

`StatePredictor` keeps the commands sent and the model's acceleration a, and predicts the state at the
moment a command chosen now starts to act (now + L) from a measured state (p, v) of an earlier moment:
the commands already sent act over that interval, so the filter decides on the state its command will
meet instead of one that is already L old when it arrives (a Smith predictor for the dead time).
Integration is exact for piecewise-constant commands on a grid of `step_s` (5 ms); the horizon is rounded to it.

The lag: the lookahead point. The rows of Eq. (11) hold for a double integrator, and a vehicle that reaches its
commanded acceleration only through the lag is not one: with the lag left in the loop, a barrier held on the
position holds only for gains slow enough for that loop (at 5 /s a 0.5 s lag goes into a wall,
tests/test_lag_lookahead.py). `lookahead` gives the filter, per axis with that axis's tau, the point q and its
velocity w (from the predicted a, v, p and the disturbance d)

    q = p + tau v,      w = (1 - tau k) v + tau (a + d),

which obey, for a constant d (da/dt = (u - a) / tau, dv/dt = a - k v + d),

    dq/dt = v + tau (a - k v + d) = w,
    dw/dt = (1 - tau k)(a - k v + d) + (u - a) = u - k w + d:

the vehicle's own dynamics with the lag gone, a double integrator in u with the same drag and d, for every tau
(the rows hold for it exactly; drag only slows an approach). The filter keeps the robot sphere about q out of
the obstacles, and p follows q through a first-order low-pass, tau dp/dt + p = q:

    p(t) = exp(-t / tau) p(0) + integral_0^t exp(-(t - s) / tau) q(s) ds / tau,

a weighted average of p(0) and of q's path. A set that holds p(0) and q's path and is convex holds p(t): the free
side of a wall, of a floor or a ceiling, and an inner corner where such surfaces meet, i.e. the half-spaces and
their intersections that a push runs into. The sphere about p can cut an outer corner (a pillar's edge) that q's
path went round, by at most the distance between them, tau |v|. Where the axes' lags differ (a multicopter
changes its thrust faster than it tilts: tau_z < tau_xy), the average runs per axis with its own tau: exact for a
vertical or horizontal surface; along a slanted one's normal n, p is ahead of that average by at most
|tau_xy - tau_z| |n_z| times the largest recent |v_z|.
The estimate's velocity error E_v reaches q as tau E_v (control.estimate_guard keeps it as room).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ActuationModel:
    """dead_time_s L (s), lag_s tau of the horizontal axes and lag_z_s of the vertical one (s, 0: none),
    drag_per_s k (1/s). The zero model is the double integrator of Eq. (11)."""

    dead_time_s: float = 0.0
    lag_s: float = 0.0
    lag_z_s: float = 0.0
    drag_per_s: float = 0.0

    def __post_init__(self):
        for name in ("dead_time_s", "lag_s", "lag_z_s", "drag_per_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"ActuationModel.{name}={v!r} is invalid: must be a finite number >= 0")

    @property
    def is_ideal(self) -> bool:
        return self.dead_time_s == self.lag_s == self.lag_z_s == self.drag_per_s == 0.0


class _AxisStep:
    """The exact transition over one step dt of (a, v, p) per axis under a constant command c:
    x' = Phi x + Gamma c, with Phi (3, 3, 3) and Gamma (3, 3) (axis, row, col)."""

    def __init__(self, model: ActuationModel, dt: float):
        taus = (model.lag_s, model.lag_s, model.lag_z_s)
        k = model.drag_per_s
        self.phi = np.empty((3, 3, 3))
        self.gamma = np.empty((3, 3))
        for axis, tau in enumerate(taus):
            if tau > 0:  # x = (a, v, p), input c
                A = np.array([[-1.0 / tau, 0, 0], [1.0, -k, 0], [0, 1.0, 0]])
                self.phi[axis], self.gamma[axis] = _discretise(A, np.array([1.0 / tau, 0, 0]), dt)
            else:  # no lag: the acceleration is the command; (v, p) driven by c
                phi2, gamma2 = _discretise(np.array([[-k, 0], [1.0, 0]]), np.array([1.0, 0]), dt)
                self.phi[axis] = 0.0
                self.phi[axis][1:, 1:] = phi2
                self.gamma[axis] = (1.0, *gamma2)

    def advance(self, x: np.ndarray, c: np.ndarray) -> np.ndarray:
        """x (3 axes, 3 states: a, v, p) one step on under command c (3,)."""
        return np.einsum("kij,kj->ki", self.phi, x) + self.gamma * c[:, None]


def _discretise(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Phi = exp(A dt) and Gamma = int_0^dt exp(A s) ds B (Van Loan: both from one exponential)."""
    n = len(A)
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A * dt, B * dt
    E = _expm(M)
    return E[:n, :n], E[:n, n]


def _expm(M: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (M is small and fixed per model)."""
    n = max(0, int(math.ceil(math.log2(max(np.abs(M).sum(axis=1).max(), 1e-300)))) + 1)
    X = M / (2.0 ** n)
    E, term = np.eye(len(M)), np.eye(len(M))
    for i in range(1, 20):
        term = term @ X / i
        E = E + term
    for _ in range(n):
        E = E @ E
    return E


class StatePredictor:
    """The state a command chosen now will meet: `predict(p, v, t_state_s, now_s)` (module docstring).

    `command(t_s, u)` records each command sent (m/s^2 NED) at its send time; times are seconds of one
    monotonic clock. The model's acceleration is tracked on a grid of `step_s` from the commands; a
    measured state older than `max_age_s` is propagated no further than that (it is stale anyway).
    """

    def __init__(self, model: ActuationModel, step_s: float = 0.005, max_age_s: float = 0.5,
                 observer_time_constant_s: float = 0.0, observer_limit_mps2: float = 1.0,
                 observer_baseline_s: float = 0.3, barrier_time_constant_s: float = 0.0,
                 barrier_band_mps2: float = math.inf):
        if not (step_s > 0 and math.isfinite(step_s)):
            raise ValueError(f"step_s={step_s!r}: must be a finite number > 0")
        self.model = model
        self.step_s = step_s
        self.max_age_s = max_age_s
        self.observer_time_constant_s = observer_time_constant_s
        self.observer_limit_mps2 = observer_limit_mps2
        self.observer_baseline_s = observer_baseline_s
        self.barrier_time_constant_s = barrier_time_constant_s
        self.barrier_band_mps2 = barrier_band_mps2
        self._steady = np.zeros(3)  # d low-passed over barrier_time_constant_s
        #: The estimated extra acceleration d, m/s^2 NED (zero without the observer).
        self.disturbance = np.zeros(3)
        #: d's steady part, and within barrier_band_mps2 of d (module docstring), m/s^2 NED: what the
        #: prediction, the lookahead and the filter's rows take.
        self.barrier_disturbance = np.zeros(3)
        self._sampled_s = math.nan  # the time of the observer's last sample
        #: The observer's last sample less the estimate before it (m/s^2 NED): what neither the model nor d
        #: explains over the last interval, and that interval's length (s); NaN before the first sample.
        self.residual = np.full(3, np.nan)
        self.residual_span_s = math.nan
        self.samples = 0  # observer samples taken
        self._measured: deque[tuple[float, np.ndarray]] = deque()
        self._step = _AxisStep(model, step_s)
        k = model.drag_per_s
        ek = math.exp(-k * step_s)
        # A constant d over one step: v gains d g_v, p gains d g_p (exact).
        self._gd_v = (1.0 - ek) / k if k > 0 else step_s
        self._gd_p = (step_s - self._gd_v) / k if k > 0 else 0.5 * step_s * step_s
        self._ek = ek
        self._commands: deque[tuple[float, np.ndarray]] = deque()
        # The model's acceleration on the grid: (time, a (3,)), newest last, covering max_age_s.
        self._accel: deque[tuple[float, np.ndarray]] = deque()

    def command(self, t_s: float, u_ned) -> None:
        u = np.asarray(u_ned, dtype=np.float64).reshape(3)
        if not np.isfinite(u).all():
            return  # never sent (the daemon sends only finite commands); keeps the model finite
        if self._commands and t_s < self._commands[-1][0]:
            t_s = self._commands[-1][0]
        if self._commands:
            self._advance_accel(t_s)  # the model's acceleration up to now, from the commands before it
        else:
            self._accel.append((float(t_s), np.zeros(3)))  # at rest before the first command
        self._commands.append((float(t_s), u.copy()))

    def _command_at(self, t_s: float) -> np.ndarray:
        """The command in effect at t_s (the last one sent at or before it; zero before any)."""
        u = np.zeros(3)
        for t, c in reversed(self._commands):
            if t <= t_s:
                return c
        return u

    def _advance_accel(self, to_s: float) -> None:
        """Extend the model's acceleration grid to to_s (commands delayed by the dead time)."""
        m, dt = self.model, self.step_s
        if not self._accel:
            self._accel.append((to_s - self.max_age_s, np.zeros(3)))  # no command yet: at rest
        t, a = self._accel[-1]
        x = np.zeros((3, 3))
        while t + dt <= to_s + 1e-12:
            x[:, 0] = a
            c = self._command_at(t - m.dead_time_s)
            a = self._step.advance(x, c)[:, 0]
            t += dt
            self._accel.append((t, a))
        horizon = to_s - self.max_age_s - m.dead_time_s - 1.0
        while len(self._accel) > 2 and self._accel[1][0] < to_s - self.max_age_s:
            self._accel.popleft()
        while len(self._commands) > 1 and self._commands[1][0] < horizon:
            self._commands.popleft()

    def predict(self, position_ned, velocity_ned, t_state_s: float, now_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(p, v) at now_s + dead time, from the state measured at t_state_s (<= now_s)."""
        x = self._predicted(position_ned, velocity_ned, t_state_s, now_s)
        return x[:, 2].copy(), x[:, 1].copy()

    def lookahead(self, position_ned, velocity_ned, t_state_s: float, now_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(q, w) at now_s + dead time (module docstring: the lookahead point), from the state measured at
        t_state_s; (p, v) on axes without lag."""
        x = self._predicted(position_ned, velocity_ned, t_state_s, now_s)
        a, v, p = x[:, 0], x[:, 1], x[:, 2]
        tau = self.lags_s
        return p + tau * v, (1.0 - tau * self.model.drag_per_s) * v + tau * (a + self.barrier_disturbance)

    @property
    def lags_s(self) -> np.ndarray:
        """The lag per NED axis (s)."""
        m = self.model
        return np.array([m.lag_s, m.lag_s, m.lag_z_s])

    def _predicted(self, position_ned, velocity_ned, t_state_s: float, now_s: float) -> np.ndarray:
        """The model's state (axis, (a, v, p)) at now_s + dead time from the state measured at t_state_s."""
        p = np.asarray(position_ned, dtype=np.float64).reshape(3)
        v = np.asarray(velocity_ned, dtype=np.float64).reshape(3)
        m, dt = self.model, self.step_s
        if m.is_ideal or not (np.isfinite(p).all() and np.isfinite(v).all()):
            return np.stack([np.zeros(3), v, p], axis=1)
        self._advance_accel(now_s)
        t = max(min(t_state_s, now_s), now_s - self.max_age_s)
        a = self._accel_at(t)
        x = np.stack([a, v, p], axis=1)  # (axis, state)
        d = self.barrier_disturbance
        for _ in range(int(round((now_s + m.dead_time_s - t) / dt))):  # to within half a step
            x = self._step.advance(x, self._command_at(t - m.dead_time_s))
            x[:, 2] += d * self._gd_p
            x[:, 1] += d * self._gd_v
            t += dt
        return x

    def observe(self, t_state_s: float, velocity_ned) -> np.ndarray:
        """Take a measured velocity (m/s NED) of time t_state_s; update and return the disturbance
        estimate, and update barrier_disturbance (module docstring). Without an observer time constant both
        stay zero."""
        v = np.asarray(velocity_ned, dtype=np.float64).reshape(3)
        T = self.observer_time_constant_s
        if T <= 0 or not np.isfinite(v).all():
            return self.disturbance
        self._measured.append((float(t_state_s), v.copy()))
        while len(self._measured) > 2 and self._measured[1][0] <= t_state_s - self.observer_baseline_s:
            self._measured.popleft()
        t0, v0 = self._measured[0]
        span = t_state_s - t0
        if span < self.observer_baseline_s:
            return self.disturbance
        self._advance_accel(t_state_s)
        # The model's velocity at t_state_s from v0, with the model's acceleration over the interval.
        vm, t = v0.copy(), t0
        n = max(1, int(round(span / self.step_s)))
        h = span / n
        ek = math.exp(-self.model.drag_per_s * h)
        gain = (1.0 - ek) / self.model.drag_per_s if self.model.drag_per_s > 0 else h
        for _ in range(n):
            vm = vm * ek + self._accel_at(t + 0.5 * h) * gain
            t += h
        k = self.model.drag_per_s
        sample = (v - vm) / ((1.0 - math.exp(-k * span)) / k if k > 0 else span)  # a constant d, through the drag
        self.residual, self.residual_span_s = sample - self.disturbance, span
        self.samples += 1
        w = min(span / T, 1.0)
        lim = self.observer_limit_mps2
        self.disturbance = np.clip(self.disturbance + w * (sample - self.disturbance), -lim, lim)
        self._measured.popleft()  # the next sample starts a new interval
        Tb, since = self.barrier_time_constant_s, t_state_s - (t0 if math.isnan(self._sampled_s) else self._sampled_s)
        wb = 1.0 if Tb <= 0 or since >= Tb else max(since, 0.0) / Tb
        self._steady = self._steady + wb * (self.disturbance - self._steady)
        off = self.disturbance - self._steady
        self.barrier_disturbance = self._steady + np.sign(off) * np.maximum(np.abs(off) - self.barrier_band_mps2, 0.0)
        self._sampled_s = t_state_s
        return self.disturbance

    def _accel_at(self, t_s: float) -> np.ndarray:
        """The model's acceleration at t_s (the grid point at or before it)."""
        for t, a in reversed(self._accel):
            if t <= t_s + 1e-12:
                return a
        return self._accel[0][1]
