"""The velocity corrected to move with the estimate's own position (companion.control.consistent_velocity)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.control.consistent_velocity import MAX_GAP_S, ConsistentVelocity
from companion.control.state_intake import StateIntake

NAN = float("nan")


def test_a_velocity_the_position_does_not_follow_is_corrected_as_the_continuous_observer_does():
    """Position at +0.3 m/s north while the velocity says -0.1 m/s: the correction follows the closed form of the
    critically damped observer for a step of the mismatch, b(t) = 0.4 (1 - (1 + w t) exp(-w t)), and reaches the
    position's own rate."""
    tau, dt = 0.4, 0.01
    obs = ConsistentVelocity(tau)
    w = 1.0 / tau
    worst = 0.0
    for k in range(1001):
        t = k * dt
        out = obs.update(t, np.array([0.3 * t, 1.0, -1.5]), np.array([-0.1, 0.0, 0.0]))
        closed = 0.4 * (1.0 - (1.0 + w * t) * math.exp(-w * t))
        worst = max(worst, abs(out[0] - (-0.1 + closed)))
        assert out[1] == pytest.approx(0.0, abs=1e-12) and out[2] == pytest.approx(0.0, abs=1e-12)
    assert worst < 0.01  # of 0.4 m/s: the discrete form tracks the continuous one
    assert out[0] == pytest.approx(0.3, abs=1e-3)
    assert obs.largest_mps == pytest.approx(0.4, abs=2e-3)


def test_a_consistent_estimate_keeps_its_velocity():
    """A position that is the integral of its velocity (a VIO): the correction stays at the noise."""
    rng = np.random.default_rng(0)
    obs = ConsistentVelocity(0.4)
    p, worst = np.zeros(3), 0.0
    for k in range(2000):
        t = k * 0.02
        v = np.array([math.sin(t), math.cos(0.5 * t), 0.2 * math.sin(2 * t)])
        out = obs.update(t, p + rng.normal(0, 0.003, 3), v)
        if t > 2.0:
            worst = max(worst, float(np.abs(out - v).max()))
        p = p + v * 0.02
    assert worst < 0.06  # 3 mm position noise, and the held velocity's integration error over a step


def test_a_gap_a_repeated_sample_or_time_going_back_restarts_or_holds_it():
    obs = ConsistentVelocity(0.4)
    for k in range(300):
        obs.update(k * 0.02, np.array([0.3 * k * 0.02, 0, 0]), np.zeros(3))
    assert obs.bias_mps[0] == pytest.approx(0.3, abs=0.01)
    same = obs.update(299 * 0.02, np.array([99.0, 0, 0]), np.zeros(3))  # the same sample again: nothing new
    assert same[0] == pytest.approx(0.3, abs=0.01) and obs.restarts == 0
    out = obs.update(299 * 0.02 + MAX_GAP_S + 0.1, np.array([10.0, 0, 0]), np.array([1.0, 0, 0]))
    np.testing.assert_array_equal(out, [1.0, 0, 0])  # started again: the velocity as reported
    assert obs.restarts == 1 and not obs.bias_mps.any()
    obs.update(299 * 0.02 + MAX_GAP_S + 0.2, np.array([10.0, 0, 0]), np.zeros(3))
    obs.update(299 * 0.02 + MAX_GAP_S, np.array([10.0, 0, 0]), np.zeros(3))  # from the past
    assert obs.restarts == 2
    with pytest.raises(ValueError):
        ConsistentVelocity(0.0)


def _odometry(t_s, p, v, reset_counter=0):
    return mavlink.MAVLink_odometry_message(int(t_s * 1e6), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED,
                                            *p, [1, 0, 0, 0], *v, 0, 0, 0, [NAN] * 21, [NAN] * 21, reset_counter,
                                            mavlink.MAV_ESTIMATOR_TYPE_GPS, 0)


def test_the_intake_stores_the_corrected_velocity_on_the_vehicle_clock_and_an_estimator_reset_restarts_it():
    intake = StateIntake(consistency=ConsistentVelocity(0.4))
    for k in range(200):  # arrival times jitter; the vehicle's stamps are regular
        t = k * 0.03
        assert intake.update(_odometry(t, (0.3 * t, 0, -1.5), (-0.1, 0, 0)), 100.0 + t + 0.004 * (k % 3))
    assert intake.state.velocity_ned[0] == pytest.approx(0.3, abs=0.01)
    intake.update(_odometry(6.0, (5.0, 0, -1.5), (-0.1, 0, 0), reset_counter=1), 106.0)
    assert intake.estimator_resets == 1 and intake.state.velocity_ned[0] == pytest.approx(-0.1)
    # Without it (velocity_consistency_s: 0) the velocity is as reported.
    plain = StateIntake()
    for k in range(200):
        plain.update(_odometry(k * 0.03, (0.3 * k * 0.03, 0, -1.5), (-0.1, 0, 0)), 100.0 + k * 0.03)
    assert plain.state.velocity_ned[0] == pytest.approx(-0.1)
