"""filter.actuation: the state a command will meet, and the vehicle's extra acceleration, against an
independent fine-step simulation of the same model (and sitl_tests' vehicle dynamics where they agree)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from filter.actuation import ActuationModel, StatePredictor

MODEL = ActuationModel(dead_time_s=0.08, lag_s=0.18, lag_z_s=0.0, drag_per_s=1.0)


def _reference(model: ActuationModel, commands, p0, v0, t0, t1, d=np.zeros(3), dt=1e-5, trace=None):
    """Euler at 10 us of da/dt = (u(t - L) - a) / tau, dv/dt = a - k v + d from (p0, v0, a(t0)) with a
    at t0 itself integrated from zero over the commands before it; (p, v) at t1, and with a list `trace` the
    states (t, a, v, p, u(t - L)) appended every step."""
    def u_at(t):
        u = np.zeros(3)
        for tc, c in commands:
            if tc <= t:
                u = np.asarray(c, float)
        return u

    taus = np.array([model.lag_s, model.lag_s, model.lag_z_s])
    a = np.zeros(3)
    t = t0 - 1.5
    while t < t0:
        target = u_at(t - model.dead_time_s)
        a = np.where(taus > 0, a + dt * (target - a) / np.where(taus > 0, taus, 1.0), target)
        t += dt
    p, v = np.array(p0, float), np.array(v0, float)
    t = t0
    while t < t1 - 1e-12:
        target = u_at(t - model.dead_time_s)
        a = np.where(taus > 0, a + dt * (target - a) / np.where(taus > 0, taus, 1.0), target)
        v = v + dt * (a - model.drag_per_s * v + d)
        p = p + dt * v
        t += dt
        if trace is not None:
            trace.append((t, a.copy(), v.copy(), p.copy(), target))
    return p, v


COMMANDS = [(0.0, (5.0, 0.0, -1.0)), (0.42, (-3.0, 2.0, 1.5)), (0.61, (0.5, -4.0, 0.0)), (0.83, (2.0, 1.0, -2.0))]


@pytest.mark.parametrize("t_state, now", [(0.80, 0.812), (0.70, 0.85), (0.95, 0.95)])
def test_prediction_over_the_dead_time_matches_a_fine_step_simulation(t_state, now):
    sp = StatePredictor(MODEL)
    for t, u in COMMANDS:
        if t <= now:
            sp.command(t, u)
    p0, v0 = np.array([1.0, -2.0, -1.5]), np.array([0.7, -0.3, 0.2])
    p, v = sp.predict(p0, v0, t_state, now)
    p_ref, v_ref = _reference(MODEL, [c for c in COMMANDS if c[0] <= now], p0, v0, t_state,
                              now + MODEL.dead_time_s)
    # The predictor's grid (5 ms) puts command changes and the horizon to within half a step.
    np.testing.assert_allclose(v, v_ref, atol=0.03)
    np.testing.assert_allclose(p, p_ref, atol=0.002)


SLOW = ActuationModel(dead_time_s=0.15, lag_s=0.5, lag_z_s=0.2, drag_per_s=1.0)


def test_the_lookahead_point_is_p_plus_tau_v_of_the_predicted_state():
    sp = StatePredictor(SLOW)
    now = 0.9
    for t, u in COMMANDS:
        if t <= now:
            sp.command(t, u)
    p0, v0 = np.array([1.0, -2.0, -1.5]), np.array([0.7, -0.3, 0.2])
    trace = []
    _reference(SLOW, [c for c in COMMANDS if c[0] <= now], p0, v0, now, now + SLOW.dead_time_s, trace=trace)
    _, a, v, p, _ = trace[-1]
    tau, k = np.array([0.5, 0.5, 0.2]), SLOW.drag_per_s
    q, w = sp.lookahead(p0, v0, now, now)
    np.testing.assert_allclose(q, p + tau * v, atol=0.01)
    np.testing.assert_allclose(w, (1.0 - tau * k) * v + tau * a, atol=0.03)
    ideal = StatePredictor(ActuationModel())
    assert [x.tolist() for x in ideal.lookahead(p0, v0, now, now)] == [p0.tolist(), v0.tolist()]


def test_the_lookahead_point_moves_as_a_double_integrator_with_drag():
    """The derivation of filter.actuation on the fine-step reference (any lag per axis, a constant extra
    acceleration d): q' = w and w' = u(t - L) - k w + d."""
    d = np.array([0.3, -0.2, 0.1])
    tau, k = np.array([0.5, 0.5, 0.2]), SLOW.drag_per_s
    trace = []
    _reference(SLOW, COMMANDS, (0.0, 0.0, -1.0), (0.5, 0.0, 0.0), 0.0, 1.2, d=d, dt=1e-4, trace=trace)
    t = np.array([x[0] for x in trace])
    a, v, p, u = (np.array([x[i] for x in trace]) for i in (1, 2, 3, 4))
    q = p + tau * v
    w = (1.0 - tau * k) * v + tau * (a + d)
    h = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(q, h, axis=0)[1:-1], w[1:-1], atol=2e-3)
    steady = np.zeros(len(t), bool)  # away from the command steps
    steady[1:-1] = (u[:-2] == u[1:-1]).all(axis=1) & (u[1:-1] == u[2:]).all(axis=1)
    np.testing.assert_allclose(np.gradient(w, h, axis=0)[steady], (u - k * w + d)[steady], atol=2e-3)
    assert steady.sum() > 0.99 * len(t)
    assert np.abs(np.diff(w, axis=0)).max() < 0.01  # w is continuous across the steps: the lag's state is in it


def test_the_ideal_model_predicts_nothing_and_bad_input_is_returned_as_is():
    sp = StatePredictor(ActuationModel())
    sp.command(0.0, (5.0, 0, 0))
    p, v = sp.predict((1.0, 2.0, 3.0), (1.0, 0.0, 0.0), 0.0, 0.1)
    assert p.tolist() == [1.0, 2.0, 3.0] and v.tolist() == [1.0, 0.0, 0.0]
    sp = StatePredictor(MODEL)
    sp.command(0.0, (math.nan, 0, 0))  # never recorded
    p, v = sp.predict((0.0, 0.0, -1.0), (math.inf, 0.0, 0.0), 0.0, 0.1)
    assert math.isinf(v[0])  # the filter refuses it and brakes; the predictor does not hide it


def test_a_stale_state_is_propagated_no_further_than_max_age():
    sp = StatePredictor(MODEL, max_age_s=0.5)
    sp.command(0.0, (0.0, 0.0, 0.0))
    p, _ = sp.predict((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), -100.0, 0.0)
    assert p[0] < 1.0  # 0.5 s + the dead time of coasting at <= 1 m/s, not 100 s


def test_the_prediction_agrees_with_the_simulated_vehicles_px4_profile():
    """Independent code: sitl_tests.dynamics with the same dead time, lags and drag, no bias or noise."""
    from sitl_tests.dynamics import Dynamics, profile

    cfg = profile("px4_sih", latency_s=0.08, accel_time_constant_s=0.18, accel_time_constant_z_s=0.0,
                  drag_per_s=1.0, bias_mps2=(0.0, 0.0, 0.0), process_noise_mps_sqrt_s=0.0)
    dyn = Dynamics(cfg, p0_ned=(0.0, 0.0, -2.0))
    dyn.state.on_ground = False
    sp = StatePredictor(MODEL)
    states, last = {}, None
    for k in range(int(1.2 / cfg.dt_s)):
        t = k * cfg.dt_s
        u = next(c for tc, c in reversed(COMMANDS) if tc <= t + 1e-9)
        if u != last:  # sent when it changes, at the physics step it starts on
            sp.command(t, u)
            last = u
        states[k] = (dyn.state.p_ned.copy(), dyn.state.v_ned.copy())
        dyn.step(np.asarray(u, float), 0.0, True)
    k_now = int(round(0.9 / cfg.dt_s))
    k_end = k_now + int(round(0.08 / cfg.dt_s))
    p, v = sp.predict(*states[k_now], 0.9, 0.9)
    np.testing.assert_allclose(v, states[k_end][1], atol=0.04)
    np.testing.assert_allclose(p, states[k_end][0], atol=0.003)


def test_the_observer_finds_a_constant_extra_acceleration_and_bounds_it():
    """A vehicle that gets u + d: the observer's estimate converges to d; a huge one is held to the bound."""
    for d_true, limit, expect in (((0.4, -0.2, 0.3), 1.0, (0.4, -0.2, 0.3)), ((3.0, 0.0, 0.0), 1.0, (1.0, 0.0, 0.0))):
        sp = StatePredictor(MODEL, observer_time_constant_s=0.5, observer_limit_mps2=limit)
        model = MODEL
        d = np.asarray(d_true)
        a, v, dt = np.zeros(3), np.zeros(3), 0.001
        taus = np.array([model.lag_s, model.lag_s, model.lag_z_s])
        history = []
        for k in range(int(6.0 / dt)):
            t = k * dt
            u = np.array([math.sin(t), math.cos(2 * t), 0.5 * math.sin(3 * t)])  # the pilot keeps moving
            if k % 20 == 0:
                sp.command(t, u)
                history.append((t, u))
            target = next(c for tc, c in reversed(history) if tc <= t - model.dead_time_s) if t >= model.dead_time_s \
                else np.zeros(3)
            a = np.where(taus > 0, a + dt * (target - a) / np.where(taus > 0, taus, 1.0), target)
            v = v + dt * (a - model.drag_per_s * v + d)
            if k % 33 == 0:
                sp.observe(t, v)
        np.testing.assert_allclose(sp.disturbance, expect, atol=0.05)


def test_the_observer_follows_a_step_disturbance_within_t_times_the_state_interval_over_the_baseline():
    """A vehicle hovering under zero commands that starts getting d at t = 0, measured at 50 Hz: a sample at every
    measured state once the baseline is covered, each blended with weight baseline / T (reference: that discrete
    filter, n = the states since the first full baseline), so the estimate follows within T x 0.02 / 0.3 s."""
    T, baseline, d = 1.0, 0.3, 0.5
    sp = StatePredictor(ActuationModel(0.0, 0.0, 0.0, 0.0), observer_time_constant_s=T, observer_limit_mps2=1.0,
                        observer_baseline_s=baseline)
    sp.command(0.0, (0.0, 0.0, 0.0))
    seen = {}
    for k in range(1, 51):
        t = round(k * 0.02, 2)
        sp.observe(t, (d * t, 0.0, 0.0))
        seen[t] = sp.disturbance[0]
    assert seen[0.3] == 0.0  # the first interval (from 0.02 s) is not yet a baseline long
    for t in (0.32, 0.4, 0.5):
        n = round((t - 0.32) / 0.02) + 1
        assert seen[t] == pytest.approx(d * (1 - (1 - baseline / T) ** n), rel=1e-3), t
    assert seen[1.0] > 0.99 * d  # 0.7 s after the first sample: long before T


def test_the_prediction_and_the_lookahead_take_the_barrier_disturbance_not_the_fast_one():
    """Against the fine-step reference with the barrier estimate as the constant d; the fast estimate, set
    far off, must not enter."""
    sp = StatePredictor(SLOW, observer_time_constant_s=1.0, barrier_time_constant_s=5.0)
    now, d = 0.9, np.array([0.3, -0.2, 0.4])
    for t, u in COMMANDS:
        if t <= now:
            sp.command(t, u)
    sp.disturbance, sp.barrier_disturbance = np.array([3.0, 3.0, -3.0]), d
    p0, v0 = np.array([1.0, -2.0, -1.5]), np.array([0.7, -0.3, 0.2])
    trace = []
    _reference(SLOW, [c for c in COMMANDS if c[0] <= now], p0, v0, now, now + SLOW.dead_time_s, d=d, trace=trace)
    _, a, v, p, _ = trace[-1]
    np.testing.assert_allclose(sp.predict(p0, v0, now, now)[0], p, atol=0.003)
    tau, k = np.array([0.5, 0.5, 0.2]), SLOW.drag_per_s
    q, w = sp.lookahead(p0, v0, now, now)
    np.testing.assert_allclose(q, p + tau * v, atol=0.01)
    np.testing.assert_allclose(w, (1.0 - tau * k) * v + tau * (a + d), atol=0.03)


def _hover_with_a_step(barrier_time_constant_s: float, noise_mps: float, seconds: float, d: float = 0.5,
                       band_mps2: float = math.inf):
    """An ideal vehicle under zero commands that gets d along x from t = 0, its velocity measured at 50 Hz with
    white noise: (sample times, fast estimates, barrier estimates) along x, one per observer sample."""
    sp = StatePredictor(ActuationModel(0.0, 0.0, 0.0, 0.0), observer_time_constant_s=1.0,
                        barrier_time_constant_s=barrier_time_constant_s, barrier_band_mps2=band_mps2)
    sp.command(0.0, (0.0, 0.0, 0.0))
    rng = np.random.default_rng(3)
    rows = []
    for k in range(1, int(seconds / 0.02) + 1):
        t = k * 0.02
        taken = sp.samples
        sp.observe(t, (d * t + noise_mps * rng.standard_normal(), 0.0, 0.0))
        if sp.samples != taken:
            rows.append((t, sp.disturbance[0], sp.barrier_disturbance[0]))
    return (np.array(c) for c in zip(*rows))


def _low_passed(t, x, time_constant_s):
    """The continuous first-order low-pass of x (held between its samples at t), solved exactly; the first
    interval starts at the first measurement (0.02 s)."""
    out, y = [], 0.0
    for i in range(len(t)):
        y += (1.0 - math.exp(-(t[i] - (t[i - 1] if i else 0.02)) / time_constant_s)) * (x[i] - y)
        out.append(y)
    return np.array(out)


def test_the_barrier_disturbance_without_a_band_is_the_estimate_low_passed_over_its_time_constant():
    """Reference: _low_passed; T_b = 0 (or a band of 0) is the fast estimate itself."""
    for Tb, band in ((0.0, math.inf), (5.0, 0.0)):
        t, fast, barrier = _hover_with_a_step(Tb, 0.0, 2.0, band_mps2=band)
        np.testing.assert_allclose(barrier, fast, rtol=0, atol=1e-12)
    t, fast, barrier = _hover_with_a_step(5.0, 0.0, 12.0)
    np.testing.assert_allclose(barrier, _low_passed(t, fast, 5.0), atol=0.003)
    assert barrier[t <= 5.4][-1] == pytest.approx(0.5 * (1 - math.exp(-1)), abs=0.02)  # ~T_b after the step
    assert fast[t <= 1.0][-1] > 0.99 * 0.5  # the fast one has long arrived


@pytest.mark.parametrize("band", [0.1, 0.2])
def test_with_a_band_the_barrier_disturbance_stays_within_it_of_the_estimate_and_follows_a_step_at_once(band):
    """A step of 0.5 m/s^2: the barrier estimate is the low-pass plus the fast estimate's excess over the band,
    so it is never more than the band off the fast one and is within it as soon as the fast one arrives."""
    t, fast, barrier = _hover_with_a_step(5.0, 0.0, 12.0, band_mps2=band)
    steady = _low_passed(t, fast, 5.0)
    off = fast - steady
    np.testing.assert_allclose(barrier, steady + np.sign(off) * np.maximum(np.abs(off) - band, 0.0), atol=0.003)
    assert np.all(np.abs(barrier - fast) <= band + 1e-12)
    assert barrier[t <= 1.0][-1] > 0.5 - band - 0.01


@pytest.mark.parametrize("band", [math.inf, 0.2])
def test_the_barrier_disturbance_sheds_the_estimates_velocity_noise(band):
    """Velocity noise of 3 cm/s (an EKF's) on a constant d: the barrier estimate keeps d and a fraction of the
    fast one's scatter (~0.06 m/s^2 here, so the band of 0.2 holds nearly all of it)."""
    t, fast, barrier = _hover_with_a_step(5.0, 0.03, 60.0, band_mps2=band)
    late = t > 30.0
    assert abs(barrier[late].mean() - 0.5) < 0.02
    assert fast[late].std() > 0.05
    assert barrier[late].std() < 0.25 * fast[late].std()


def test_without_an_observer_time_constant_the_estimate_stays_zero():
    sp = StatePredictor(MODEL)
    for k in range(100):
        sp.command(k * 0.02, (1.0, 0.0, 0.0))
        sp.observe(k * 0.02, (5.0 * k, 0.0, 0.0))
    assert sp.disturbance.tolist() == [0.0, 0.0, 0.0]


def test_invalid_models_name_the_field():
    with pytest.raises(ValueError, match="lag_s"):
        ActuationModel(lag_s=-0.1)
    with pytest.raises(ValueError, match="drag_per_s"):
        ActuationModel(drag_per_s=math.nan)
