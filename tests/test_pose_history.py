"""companion.sensors.pose_history: poses interpolated between odometry samples match analytic trajectories within
a bound, and the history refuses (and counts) rather than guess across gaps or beyond its ends."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.sensors.pose_history import PoseHistory, odometry_pose
from mapping.keyframes import rotation_angle_deg
from sitl_tests.flights import quat_from_euler_wxyz


def _constant_motion(t):
    """Constant velocity (1.5, -0.5, -0.2) m/s, yaw rate 0.8 rad/s, constant 5 deg roll and -8 deg pitch."""
    p = np.array([1.0, 2.0, -1.5]) + np.outer(t, [1.5, -0.5, -0.2])
    q = quat_from_euler_wxyz(np.full_like(t, math.radians(5)), np.full_like(t, math.radians(-8)), 0.3 + 0.8 * t)
    return p, q


def _history(t_samples, trajectory, **kw):
    hist = PoseHistory(capacity=max(2, len(t_samples)), **kw)
    p, q = trajectory(t_samples)
    for ti, pi, qi in zip(t_samples, p, q):
        assert hist.add(ti, pi, qi)
    return hist


def test_constant_velocity_and_yaw_rate_are_interpolated_exactly():
    t_samples = np.arange(0.0, 5.0, 0.02)  # 50 Hz odometry
    hist = _history(t_samples, _constant_motion)
    t = np.random.default_rng(0).uniform(0.0, t_samples[-1], 500)
    p_true, q_true = _constant_motion(t)
    for ti, pt, qt in zip(t, p_true, q_true):
        p, q = hist.pose_at(ti)
        assert np.linalg.norm(p - pt) < 1e-9
        assert rotation_angle_deg(q, qt) < 1e-4  # slerp is nlerp below 2 deg: 1e-7 rad
    assert hist.answered == 500 and sum(hist.refused.values()) == 0


def test_a_turning_flight_stays_within_the_chord_error_bound():
    """Circle of radius R at angular rate w, nose along the velocity, 30 Hz odometry: linear
    interpolation is off by at most the sagitta R (1 - cos(w dt / 2)), slerp of the yaw not at all."""
    R, w, dt = 2.0, 1.2, 1 / 30

    def circle(t):
        p = np.stack([R * np.cos(w * t), R * np.sin(w * t), np.full_like(t, -1.5)], axis=1)
        return p, quat_from_euler_wxyz(np.zeros_like(t), np.zeros_like(t), w * t + math.pi / 2)

    t_samples = np.arange(0.0, 6.0, dt)
    hist = _history(t_samples, circle)
    bound = R * (1 - math.cos(w * dt / 2))
    t = np.random.default_rng(1).uniform(0.0, t_samples[-1], 500)
    p_true, q_true = circle(t)
    worst = 0.0
    for ti, pt, qt in zip(t, p_true, q_true):
        p, q = hist.pose_at(ti)
        worst = max(worst, np.linalg.norm(p - pt))
        assert rotation_angle_deg(q, qt) < 1e-4  # slerp is nlerp below 2 deg: 1e-7 rad
    assert worst <= bound + 1e-12 and worst > 0.5 * bound  # the bound is met, and it is the right one


def test_a_gap_in_the_odometry_is_not_interpolated_across():
    hist = PoseHistory(max_gap_s=0.1)
    for t in (0.0, 0.02, 0.04, 0.5, 0.52):  # 460 ms without odometry
        hist.add(t, [t, 0, 0], [1, 0, 0, 0])
    assert hist.pose_at(0.03) is not None and hist.pose_at(0.51) is not None
    assert hist.pose_at(0.2) is None and hist.refused["gap"] == 1


def test_no_extrapolation_beyond_the_ends_unless_configured():
    hist = PoseHistory()
    assert hist.pose_at(1.0) is None and hist.refused["no_data"] == 1
    for t in (1.0, 1.02, 1.04):
        hist.add(t, [t, 0, 0], [1, 0, 0, 0])
    assert hist.pose_at(0.99) is None and hist.refused["before_start"] == 1
    assert hist.pose_at(1.05) is None and hist.refused["after_end"] == 1
    np.testing.assert_allclose(hist.pose_at(1.04)[0], [1.04, 0, 0])  # the newest sample itself
    ext = PoseHistory(max_extrapolation_s=0.03)
    p, q = _constant_motion(np.array([0.0, 0.02]))
    ext.add(0.0, p[0], q[0])
    ext.add(0.02, p[1], q[1])
    pe, qe = ext.pose_at(0.04)
    pt, qt = _constant_motion(np.array([0.04]))
    assert np.linalg.norm(pe - pt[0]) < 1e-9 and rotation_angle_deg(qe, qt[0]) < 1e-3
    assert ext.pose_at(0.06) is None and ext.refused["after_end"] == 1


def test_samples_out_of_order_duplicates_and_invalid_ones_are_rejected_and_counted():
    hist = PoseHistory()
    assert hist.add(1.0, [0, 0, 0], [1, 0, 0, 0])
    assert not hist.add(1.0, [5, 0, 0], [1, 0, 0, 0]) and hist.rejected["duplicate"] == 1
    assert hist.add(1.08, [1, 0, 0], [2, 0, 0, 0])  # normalised
    assert not hist.add(1.05, [9, 9, 9], [1, 0, 0, 0]) and hist.rejected["out_of_order"] == 1
    for bad in (([np.nan, 0, 0], [1, 0, 0, 0]), ([0, 0, 0], [0, 0, 0, 0]), ([0, 0], [1, 0, 0, 0])):
        assert not hist.add(1.2, *bad)
    assert not hist.add(math.inf, [0, 0, 0], [1, 0, 0, 0])
    assert hist.rejected["invalid"] == 4 and len(hist) == 2
    np.testing.assert_allclose(hist.pose_at(1.06)[0], [0.75, 0, 0], atol=1e-12)
    np.testing.assert_allclose(hist.pose_at(1.08)[1], [1, 0, 0, 0])


def test_a_clock_that_jumps_back_starts_the_history_over():
    hist = PoseHistory(reset_backwards_s=1.0)
    for t in (100.0, 100.02):
        hist.add(t, [0, 0, 0], [1, 0, 0, 0])
    assert hist.add(3.0, [1, 1, 1], [1, 0, 0, 0])  # the autopilot rebooted
    assert hist.resets == 1 and len(hist) == 1 and hist.oldest_t == 3.0
    assert hist.pose_at(100.01) is None


def test_the_ring_is_bounded_and_keeps_the_newest():
    hist = PoseHistory(capacity=8)
    for k in range(100):
        hist.add(0.02 * k, [k, 0, 0], [1, 0, 0, 0])
    assert len(hist) == 8 and hist.newest_t == pytest.approx(1.98) and hist.oldest_t == pytest.approx(0.02 * 92)
    np.testing.assert_allclose(hist.pose_at(0.02 * 95 + 0.01)[0], [95.5, 0, 0])
    assert hist.pose_at(0.5) is None and hist.refused["before_start"] == 1
    assert hist.counters()["samples"] == 8 and hist.counters()["added"] == 100


def _odometry(time_usec=2_000_000, frame=mavlink.MAV_FRAME_LOCAL_NED, q=(1.0, 0.0, 0.0, 0.0), x=1.0):
    return mavlink.MAVLink_odometry_message(
        time_usec, frame, mavlink.MAV_FRAME_LOCAL_NED, x, 2.0, -3.0, list(q), 0, 0, 0, 0, 0, 0,
        [math.nan] * 21, [math.nan] * 21, 0, 0, 100)


def test_odometry_messages_give_vehicle_time_in_seconds_and_local_poses():
    t, p, q = odometry_pose(_odometry())
    assert t == 2.0 and p.tolist() == [1.0, 2.0, -3.0] and q.tolist() == [1.0, 0.0, 0.0, 0.0]
    assert odometry_pose(_odometry(frame=mavlink.MAV_FRAME_BODY_FRD)) is None
    assert odometry_pose(_odometry(q=(0, 0, 0, 0))) is None
    assert odometry_pose(_odometry(x=math.nan)) is None
    assert odometry_pose(_odometry(time_usec=0)) is None
    hist = PoseHistory()
    assert hist.add_odometry(_odometry()) and not hist.add_odometry(_odometry(x=math.nan))
    assert hist.rejected["invalid"] == 1 and hist.newest_t == 2.0
