"""Room for the estimate's error: the filter's per-step margin, the estimate guard's verdicts from what the
vehicle reports, the model watch, and the control core passing them on."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.control.core import ControlCore, ControlGains, state_predictor
from companion.control.estimate_guard import EstimateGuard
from companion.control.model_watch import RIVAL_Z, ModelWatch
from companion.control.safety_state import SafetyStateMachine
from companion.control.speed_governor import SpeedGovernor
from companion.control.state_intake import StateIntake
from filter import FilterConfig, SafetyFilter, error_margin_m

from .maps import clutter, combine, wall
from .test_control import accel

NAN = float("nan")


def _odometry(p=(0, 0, -1), v=(0, 0, 0), pos_var=NAN, vel_var=NAN):
    pose, vel = [NAN] * 21, [NAN] * 21
    for i in (0, 6, 11):
        pose[i], vel[i] = pos_var, vel_var
    return mavlink.MAVLink_odometry_message(0, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, *p,
                                            [1, 0, 0, 0], *v, 0, 0, 0, pose, vel, 0,
                                            mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)


def _status(horiz, vert):
    return mavlink.MAVLink_estimator_status_message(0, 0, 0, 0, 0, 0, 0, 0, horiz, vert)


def _guard(**kw):
    args = dict(sigmas=3.0, max_margin_m=0.5, creep_speed_mps=0.3, unreported="creep", report_timeout_s=3.0,
                alpha=3.0, beta=3.0)
    return EstimateGuard(**{**args, **kw})


# -- the filter's per-step margin ------------------------------------------------------------------

def test_error_margin_is_the_steady_state_of_the_held_loop():
    # g'' + (a + b) g' + a b g = -(a + b) e_v - a b e_p - delta at rest: g = -(margin).
    a, b, dp, dv, delta = 3.0, 2.0, 0.1, 0.2, 0.4
    assert error_margin_m(a, b, delta, dp, dv) == pytest.approx(((a + b) * dv + a * b * dp + delta) / (a * b))
    assert FilterConfig(tracking_error_mps2=delta, estimate_error_m=dp, estimate_velocity_error_mps=dv,
                        alpha=a, beta=b).robust_margin_m == pytest.approx(error_margin_m(a, b, delta, dp, dv))


@pytest.mark.parametrize("seed", range(4))
def test_a_step_margin_filters_as_a_robot_that_much_larger(seed):
    """Reference: the same filter with eps grown by the margin (slow states: the stopping check, which keeps
    measuring to eps alone, does not fire)."""
    rng = np.random.default_rng(seed)
    emap = combine(wall(1.0, (-1, 1), (-2, 0)), clutter(200, (0.3, 0.0, -1.0), 1.0, seed))
    margin = 0.15
    sf = SafetyFilter(emap, FilterConfig(stop_speed_tolerance_mps=5.0))
    ref = SafetyFilter(emap, FilterConfig(epsilon_m=0.05 + margin, stop_speed_tolerance_mps=5.0))
    for _ in range(20):
        p = np.array([rng.uniform(-0.5, 0.3), rng.uniform(-0.5, 0.5), -1.0])
        v, u = rng.normal(0, 0.5, 3), rng.normal(0, 3.0, 3)
        got, want = sf.filter(p, v, u, margin_m=margin), ref.filter(p, v, u)
        assert got.status == want.status
        np.testing.assert_allclose(got.u, want.u, atol=1e-6)
        assert got.h_min == pytest.approx(want.h_min, abs=1e-9)


def test_a_margin_makes_the_filter_act_where_it_would_not():
    sf = SafetyFilter(combine(wall(1.0, (-1, 1), (-2, 0))), FilterConfig())
    p, v, u = np.array([-0.5, 0.0, -1.0]), np.array([0.5, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    assert sf.filter(p, v, u).status == "unchanged"
    held = sf.filter(p, v, u, margin_m=0.9)
    assert held.status == "filtered" and held.u[0] < 0


@pytest.mark.parametrize("bad", [NAN, -0.1, math.inf])
def test_a_bad_margin_brakes(bad):
    sf = SafetyFilter(combine(wall(1.0, (-1, 1), (-2, 0))), FilterConfig())
    res = sf.filter([0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0], margin_m=bad)
    assert res.status.startswith("braking") and res.u[0] < 0


# -- the estimate guard ----------------------------------------------------------------------------

def test_reported_sigmas_become_the_margin_beyond_the_floors():
    g = _guard(floor_position_m=0.02)
    g.update(_odometry(pos_var=0.01 ** 2, vel_var=0.03 ** 2), 0.0)
    v = g.verdict(0.1)
    want = error_margin_m(3.0, 3.0, 0.0, 0.03, 0.09)  # 3 sigma each; 0.03 m beats the 0.02 m floor
    assert v.state == "trusted" and v.margin_m == pytest.approx(want)
    assert v.extra_margin_m == pytest.approx(want - 0.02) and v.speed_limit_mps == math.inf


def test_the_lookahead_takes_the_lag_times_the_velocity_error_more():
    """The filter decides on q = p + tau v (filter.actuation): its error is e_p + tau e_v, room the guard adds to the
    reported margin and to the configured velocity floor alike."""
    g = _guard(floor_position_m=0.02, floor_velocity_mps=0.05, lookahead_s=0.5, max_margin_m=5.0)
    g.update(_odometry(pos_var=0.01 ** 2, vel_var=0.03 ** 2), 0.0)
    v = g.verdict(0.1)
    floors = error_margin_m(3.0, 3.0, 0.0, 0.02, 0.05)
    assert v.margin_m == pytest.approx(error_margin_m(3.0, 3.0, 0.0, 0.03, 0.09) + 0.5 * 0.09)
    assert v.extra_margin_m == pytest.approx(v.margin_m - floors)
    g.update(_odometry(), 1.0)  # nothing reported: the floors, and the lag's room on the velocity floor
    v = g.verdict(1.1)
    assert v.state == "unknown" and v.extra_margin_m == pytest.approx(0.5 * 0.05)
    assert v.margin_m == pytest.approx(floors + 0.5 * 0.05)


def test_the_larger_of_odometry_and_estimator_status_counts():
    g = _guard(max_margin_m=5.0)
    g.update(_odometry(pos_var=0.2 ** 2, vel_var=0.1 ** 2), 0.0)
    g.update(_status(0.29, 0.07), 0.0)
    assert g.verdict(0.0).position_sigma_m == pytest.approx(0.29)
    g.update(_status(0.1, 0.07), 1.0)
    assert g.verdict(1.0).position_sigma_m == pytest.approx(0.2)


def test_an_estimate_too_poor_for_the_map_creeps_with_the_whole_margin():
    g = _guard()
    g.update(_odometry(pos_var=0.2 ** 2, vel_var=0.1 ** 2), 0.0)  # PX4 SITL's EKF2 on GPS
    v = g.verdict(0.0)
    assert v.state == "uncertain" and v.speed_limit_mps == 0.3
    assert v.margin_m == pytest.approx(error_margin_m(3.0, 3.0, 0.0, 0.6, 0.3)) == v.extra_margin_m


@pytest.mark.parametrize("unreported, limit", [("creep", 0.3), ("configured", math.inf)])
def test_an_unreported_estimate_is_never_taken_as_exact(unreported, limit):
    g = _guard(unreported=unreported, floor_position_m=0.05)
    g.update(_odometry(), 0.0)  # NaN covariances: PX4 sends NaN where it knows nothing
    v = g.verdict(0.0)
    assert v.state == "unknown" and v.speed_limit_mps == limit and v.margin_m == pytest.approx(0.05)
    assert v.extra_margin_m == 0.0 and g.rejected == 1
    assert "unreported" in v.text and len(v.text) <= 50


def test_a_stale_report_counts_as_none():
    g = _guard()
    g.update(_odometry(pos_var=1e-4, vel_var=1e-4), 0.0)
    assert g.verdict(2.9).state == "trusted"
    assert g.verdict(3.1).state == "unknown"


@pytest.mark.parametrize("var", [-1.0, math.inf])
def test_a_broken_covariance_is_rejected(var):
    g = _guard()
    g.update(_odometry(pos_var=var, vel_var=1e-4), 0.0)
    assert g.verdict(0.0).state == "unknown" and g.rejected == 1


def test_in_the_air_the_margin_and_an_uncertain_verdict_hold_until_landed():
    g = _guard()
    g.update(_odometry(pos_var=0.01 ** 2, vel_var=0.01 ** 2), 0.0)
    small = g.verdict(0.0, in_air=True).margin_m
    g.update(_odometry(pos_var=0.2 ** 2, vel_var=0.1 ** 2), 1.0)  # a GPS glitch
    assert g.verdict(1.0, in_air=True).state == "uncertain"
    g.update(_odometry(pos_var=0.01 ** 2, vel_var=0.01 ** 2), 2.0)  # EKF2 says it is fine again
    held = g.verdict(2.0, in_air=True)
    assert held.state == "uncertain" and held.margin_m > 3 * small and held.speed_limit_mps == 0.3
    assert held.position_sigma_m == pytest.approx(0.01)  # the report itself is shown as it is
    landed = g.verdict(3.0, in_air=False)
    assert landed.state == "trusted" and landed.margin_m == pytest.approx(small)


# -- the model watch -------------------------------------------------------------------------------

def _feed(watch, residual, seconds, sigma_v=0.0, t0=0.0, span=0.3):
    latched_at = None
    for k in range(int(seconds / span)):
        t = t0 + k * span
        if watch.observe(t, residual, span, sigma_v):
            latched_at = t
    return latched_at


def test_the_watch_latches_after_a_whole_window_over_the_tracking_bound_and_stays():
    w = ModelWatch(0.45, 2.0, 0.2, 1.0)
    assert _feed(w, [0.4, 0.0, 0.0], 10.0) is None and not w.latched  # within the bound
    at = _feed(w, [0.6, 0.0, 0.0], 10.0, t0=10.0)
    assert at is not None and 12.0 <= at <= 14.0  # half a window to fill, then a window over
    assert w.extra_margin_m == 0.2 and w.limit_mps == 1.0
    assert _feed(w, [0.0, 0.0, 0.0], 10.0, t0=20.0) is None and w.latched  # never back


def test_the_watch_takes_the_reported_velocity_noise_out():
    # |r| = 0.6 m/s^2 is what a 0.05 m/s velocity noise gives over 0.3 s intervals (sqrt(6) 0.05 / 0.3 = 0.41
    # in RMS): with the noise taken out the excess is sqrt(0.36 - 0.167) = 0.44 < 0.45.
    w = ModelWatch(0.45, 2.0, 0.2, 1.0)
    assert _feed(w, [0.6, 0.0, 0.0], 10.0, sigma_v=0.05) is None and w.excess_mps2 == pytest.approx(0.44, abs=0.01)
    assert _feed(w, [0.6, 0.0, 0.0], 10.0, sigma_v=0.0, t0=10.0) is not None


def test_the_watch_ignores_non_finite_samples():
    w = ModelWatch(0.45, 2.0, 0.2, 1.0)
    assert _feed(w, [NAN, 0.0, 0.0], 10.0) is None and w.samples == 0


# -- the control core ------------------------------------------------------------------------------

GAINS = ControlGains(2.0, 1.0, 2.0, 5.0)


def _core(guard=None, watch=None):
    core = ControlCore(SafetyFilter(combine(wall(2.0, (-1, 1), (-2, 0))), FilterConfig()),
                       SafetyStateMachine(0.5, 0.2, 1.5), StateIntake(), GAINS, estimate=guard, model_watch=watch,
                       governor=SpeedGovernor(2.0, 0.3, 5.0, 2.0, 0.3))
    core.map_ready = True
    return core


def test_the_core_filters_with_the_estimate_margin():
    plain, guarded = _core(), _core(_guard(max_margin_m=5.0))
    msg = _odometry((0.8, 0, -1), (0.5, 0, 0), pos_var=0.2 ** 2, vel_var=0.1 ** 2)
    for core in (plain, guarded):
        core.intake.update(msg, 0.0)
        if core.estimate is not None:
            core.estimate.update(msg, 0.0)
    free, held = plain.on_setpoint(accel((1.0, 0, 0)), 0.0)[0], guarded.on_setpoint(accel((1.0, 0, 0)), 0.0)[0]
    assert free.u_ned[0] == 1.0  # 1.2 m from the wall at 0.5 m/s: nothing to do without the margin
    assert held.u_ned[0] < 0 and guarded.estimate_verdict.margin_m > 0.8


def test_an_unreported_estimate_holds_the_pilot_to_the_creep_speed():
    core = _core(_guard())
    msg = _odometry((-3.0, 0, -1), (1.0, 0, 0))  # far from the wall, 1 m/s, no covariance
    core.intake.update(msg, 0.0)
    core.estimate.update(msg, 0.0)
    cmd, _ = core.on_setpoint(accel((2.0, 0, 0)), 0.0)
    assert core.estimate_verdict.state == "unknown" and cmd.speed_limit_mps == 0.3 and cmd.u_ned[0] < 0


def test_a_latched_watch_widens_the_margin_and_limits_the_speed():
    watch = ModelWatch(0.45, 2.0, 0.5, 1.0)
    core = _core(watch=watch)
    core.intake.update(_odometry((0.5, 0, -1), (1.5, 0, 0)), 0.0)
    before, _ = core.on_setpoint(accel((1.0, 0, 0)), 0.0)
    _feed(watch, [1.0, 0.0, 0.0], 6.0)
    assert watch.latched
    after, _ = core.on_setpoint(accel((1.0, 0, 0)), 0.0)
    assert after.speed_limit_mps == 1.0 and after.u_ned[0] < before.u_ned[0]


# -- the model watch's slower rival ------------------------------------------------------------------

def _watched_flight(true_lag_s: float, seconds: float = 40.0, noise_mps: float = 0.04, seed: int = 0,
                    step_mps2: float = 2.0):
    """A vehicle with `true_lag_s` (dead time 80 ms, drag 1 /s; forward Euler at 1 ms, independent of the predictors)
    flown by acceleration steps of up to step_mps2 per axis, watched against the configured 0.18 s model and its rival 0.3 s slower, as the
    control core feeds them (every command sent, every measured velocity at 30 Hz with white noise). Returns the
    watch, the time it latched (None: never) and the largest rival_z seen."""
    control = SimpleNamespace(actuation_dead_time_s=0.08, actuation_lag_s=0.18, actuation_lag_z_s=0.18,
                              actuation_drag_per_s=1.0, disturbance_time_constant_s=1.0, disturbance_limit_mps2=1.0,
                              disturbance_barrier_time_constant_s=5.0,
                              disturbance_barrier_band_mps2=0.2)
    configured = state_predictor(control)
    watch = ModelWatch(0.45, 2.0, 0.2, 1.0, state_predictor(control, 0.3), 10.0)
    rng = np.random.default_rng(seed)
    a, v, u, sent, change_at, latched_at, z_max = np.zeros(3), np.zeros(3), np.zeros(3), [], 0.0, None, -math.inf
    for n in range(int(seconds / 0.001)):
        t = n * 0.001
        if n % 20 == 0:  # a command every 20 ms: random steps held 0.5-1.5 s
            if t >= change_at:
                u, change_at = rng.uniform(-step_mps2, step_mps2, 3), t + rng.uniform(0.5, 1.5)
            configured.command(t, u)
            watch.sent(t, u)
            sent.append((t, u.copy()))
        while len(sent) > 1 and sent[1][0] <= t - 0.08:
            sent.pop(0)
        acting = sent[0][1] if sent and sent[0][0] <= t - 0.08 else np.zeros(3)
        a += 0.001 * (acting - a) / true_lag_s
        v += 0.001 * (a - 1.0 * v)
        if n % 33 == 0:
            measured = v + rng.normal(0, noise_mps, 3)
            taken = configured.samples
            configured.observe(t, measured)
            watch.measured(t, measured)
            if configured.samples != taken:
                if watch.observe(t, configured.residual, configured.residual_span_s, noise_mps):
                    latched_at = t
                z_max = max(z_max, watch.rival_z) if math.isfinite(watch.rival_z) else z_max
    return watch, latched_at, z_max


def test_the_rival_tells_a_vehicle_slower_than_configured_and_not_the_configured_one():
    """A 0.5 s lag configured as 0.18 s: the excess stays under the noise (the reported 0.04 m/s taken out), but the
    rival, 0.3 s slower, explains the flight better on the same measurements and the watch latches within its
    first full window; the configured vehicle leaves the rival the larger residual over the whole flight."""
    slow, at, _ = _watched_flight(0.5)
    assert slow.latched and slow.reason == "slower" and at < 15.0 and slow.rival_z > RIVAL_Z
    right, at, _ = _watched_flight(0.18)
    assert not right.latched and at is None and right.rival_z < 0.0
    # Holding position (corrections of at most 0.3 m/s^2: little that tells the models apart), two minutes of the
    # noise never latch it.
    hover, at, z_max = _watched_flight(0.18, seconds=120.0, step_mps2=0.3)
    assert not hover.latched and z_max < RIVAL_Z


def test_the_core_feeds_the_watch_only_in_the_air():
    """On the ground the vehicle does not follow its model (a take-off's first seconds pushed the excess to 3 m/s^2
    on PX4's GPS set-up and latched the watch): residuals count only while PX4 says it is in the air."""
    control = SimpleNamespace(actuation_dead_time_s=0.08, actuation_lag_s=0.18, actuation_lag_z_s=0.0,
                              actuation_drag_per_s=1.0, disturbance_time_constant_s=1.0, disturbance_limit_mps2=1.0,
                              disturbance_barrier_time_constant_s=5.0,
                              disturbance_barrier_band_mps2=0.2)
    counts = {}
    for landed in (mavlink.MAV_LANDED_STATE_ON_GROUND, mavlink.MAV_LANDED_STATE_IN_AIR):
        watch = ModelWatch(0.45, 2.0, 0.2, 1.0)
        core = ControlCore(SafetyFilter(combine(wall(5.0, (-1, 1), (-2, 0))), FilterConfig()),
                           SafetyStateMachine(0.5, 0.2, 1.5), StateIntake(), GAINS, model_watch=watch,
                           predictor=state_predictor(control))
        core.map_ready = True
        core.intake.landed_state = landed
        for k in range(60):  # 2 s of states at 30 Hz, a setpoint with each
            t = k / 30.0
            core.intake.update(_odometry((0.0, 0.0, -1.0), (0.0, 0.0, 0.0)), t)
            cmd, _ = core.on_setpoint(accel((1.0, 0.0, 0.0)), t)
            core.sent(t, cmd.u_ned)
        counts[landed] = watch.samples
    assert counts[mavlink.MAV_LANDED_STATE_ON_GROUND] == 0 and counts[mavlink.MAV_LANDED_STATE_IN_AIR] > 3
