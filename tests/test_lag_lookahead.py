"""The filter deciding on the lag's lookahead point (filter.actuation) keeps a slow vehicle out of a wall: a closed
loop through the control core with a vehicle simulated apart from the predictor (forward Euler at 1 ms)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from companion.control.core import ControlCore, ControlGains, state_predictor
from companion.control.safety_state import SafetyStateMachine
from companion.control.state_intake import StateIntake
from filter import FilterConfig, SafetyFilter

from .maps import combine, wall
from .test_control import accel, odometry

WALL_X_M = 6.0


def _push(dead_s: float, lag_s: float, lag_z_s: float, decide_on_lookahead: bool = True, seconds: float = 8.0,
          demand=(5.0, 0.0, 0.0), vehicle=None, gust=(0.0, 0.0), band_mps2: float = 0.2, **filter_config) -> float:
    """A pilot demanding `demand` (m/s^2) from rest 6 m off the wall; the vehicle: dead time, lag per axis, drag 1 /s,
    configured exactly, or `vehicle` (dead time, lag, lag z) if it is another; gust: an extra acceleration towards the
    wall (m/s^2) from a time (s) on. Returns the robot sphere's least clearance to the wall plane on the vehicle's true
    state (m)."""
    control = SimpleNamespace(actuation_dead_time_s=dead_s, actuation_lag_s=lag_s, actuation_lag_z_s=lag_z_s,
                              actuation_drag_per_s=1.0, disturbance_time_constant_s=1.0, disturbance_limit_mps2=1.0,
                              disturbance_barrier_time_constant_s=5.0, disturbance_barrier_band_mps2=band_mps2)
    config = FilterConfig(**filter_config)
    core = ControlCore(SafetyFilter(combine(wall(WALL_X_M, (-3, 3), (-3, 1))), config), SafetyStateMachine(0.5, 0.2, 1.5),
                       StateIntake(), ControlGains(2.0, 1.0, 2.0, config.accel_limit_mps2),
                       predictor=state_predictor(control))
    core.map_ready = True
    if not decide_on_lookahead:
        core.predictor.lookahead = core.predictor.predict
    dead_s, lag_s, lag_z_s = vehicle or (dead_s, lag_s, lag_z_s)
    tau = np.array([lag_s, lag_s, lag_z_s])
    p, v, a = np.array([0.0, 0.0, -1.0]), np.zeros(3), np.zeros(3)
    sent, clearance = [(0.0, np.zeros(3))], np.inf
    for n in range(int(seconds / 0.001)):
        t = n * 0.001
        if n % 20 == 0:  # the daemon's 50 Hz: the newest state, then the pilot's setpoint through the core
            core.intake.update(odometry(p, v), t)
            cmd, _ = core.on_setpoint(accel(demand), t)
            u = cmd.u_ned if cmd is not None and cmd.u_ned is not None else np.zeros(3)
            core.sent(t, u)
            sent.append((t, np.asarray(u, float)))
        acting = next(c for ts, c in reversed(sent) if ts <= t - dead_s + 1e-9) if t >= dead_s else np.zeros(3)
        a = np.where(tau > 0, a + 0.001 * (acting - a) / np.where(tau > 0, tau, 1.0), acting)
        v = v + 0.001 * (a - 1.0 * v + (np.array([gust[0], 0.0, 0.0]) if t >= gust[1] and gust[0] else 0.0))
        p = p + 0.001 * v
        clearance = min(clearance, WALL_X_M - p[0] - config.robot_radius_m)
    return clearance


def _barrier_m(**filter_config) -> float:
    """How far off the wall the filter holds the robot sphere: eps and the robust margin (m)."""
    c = FilterConfig(**filter_config)
    return c.epsilon_m + c.robust_margin_m


@pytest.mark.parametrize("dead_s, lag_s, lag_z_s", [(0.08, 0.18, 0.0), (0.15, 0.5, 0.5), (0.15, 0.5, 0.0)])
@pytest.mark.parametrize("gain", [3.0, 5.0, 8.0])
def test_a_slow_vehicle_configured_right_stays_out_of_the_barrier_at_any_gain(dead_s, lag_s, lag_z_s, gain):
    # To within the predictor's 5 ms grid and the simulation's Euler steps.
    assert _push(dead_s, lag_s, lag_z_s, alpha=gain, beta=gain) > _barrier_m(alpha=gain, beta=gain) - 0.003


def test_without_the_lookahead_a_half_second_lag_goes_into_the_wall_unless_the_gains_are_slow():
    """The same push deciding on the predicted position and velocity: the default gains (3 /s), chosen for a loop
    stable with PX4's 0.18 s lag, hold even this 0.5 s vehicle here; at 5 /s the lag carries it into the wall."""
    assert _push(0.15, 0.5, 0.5, decide_on_lookahead=False, alpha=5.0, beta=5.0) < 0.0


@pytest.mark.parametrize("configured, vehicle", [((0.08, 0.5, 0.5), (0.08, 0.18, 0.0)), ((0.15, 0.5, 0.5), (0.05, 0.1, 0.0)),
                                                 ((0.08, 0.18, 0.0), (0.08, 0.3, 0.3)), ((0.08, 0.18, 0.0), (0.15, 0.18, 0.0))])
@pytest.mark.parametrize("gain", [3.0, 5.0])
def test_a_vehicle_faster_or_slower_than_configured_stays_out_of_the_wall(configured, vehicle, gain):
    """The lookahead is exact only for the configured lag. A faster vehicle (less lag or dead time than configured)
    or a moderately slower one is not carried into the wall: it enters the barrier by up to 2.2 cm at 5 /s (the
    barrier 0.068 m), not the wall. What a much slower one does is the model watch's to notice."""
    assert _push(*configured, vehicle=vehicle, alpha=gain, beta=gain) > 0.0


def test_a_gust_at_the_barrier_reaches_the_rows_in_time_to_keep_the_vehicle_out_of_the_wall():
    """0.5 m/s^2 towards the wall from 6 s on, the pushed vehicle holding at the barrier by then: the disturbance
    estimate's excess over the band reaches the rows within ~0.1 s (filter.actuation) and the vehicle stays out of
    the wall; the 5 s low-pass alone (no band) lets the same gust carry it in."""
    assert _push(0.08, 0.18, 0.0, seconds=12.0, gust=(0.5, 6.0)) > 0.0
    assert _push(0.08, 0.18, 0.0, seconds=12.0, gust=(0.5, 6.0), band_mps2=math.inf) < 0.0
