"""The simulated vehicle's dynamics, without sockets: lag, limits, ground, noise, controllers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_tests.dynamics import (
    GRAVITY_MPS2,
    Dynamics,
    DynamicsConfig,
    euler_from_quat_wxyz,
    quat_wxyz_from_euler,
    tilt_from_accel,
)
from sitl_tests.px4_protocol import Setpoint

pytestmark = pytest.mark.timeout(60)


def airborne(**kw) -> Dynamics:
    d = Dynamics(DynamicsConfig(**kw), p0_ned=(0.0, 0.0, -10.0))
    return d


def run(d: Dynamics, seconds: float, accel=(0.0, 0.0, 0.0), armed=True):
    for _ in range(int(round(seconds / d.config.dt_s))):
        d.step(np.asarray(accel, float), 0.0, armed)


def test_acceleration_follows_first_order_lag_exactly():
    d = airborne(accel_time_constant_s=0.1)
    run(d, 0.2, accel=(1.0, 0.0, 0.0))
    assert d.state.a_act_ned[0] == pytest.approx(1.0 - math.exp(-2.0), rel=1e-9)


def test_acceleration_demand_is_clipped_to_the_limit():
    d = airborne(accel_limit_mps2=3.0)
    run(d, 2.0, accel=(10.0, 10.0, 0.0))
    assert np.linalg.norm(d.state.a_cmd_ned) == pytest.approx(3.0)
    assert d.state.a_cmd_ned[0] == pytest.approx(d.state.a_cmd_ned[1])


def test_speed_saturates_at_velocity_limits():
    d = airborne(velocity_limit_xy_mps=2.0, velocity_limit_z_mps=1.0)
    run(d, 4.0, accel=(3.0, 3.0, -3.0))
    assert math.hypot(*d.state.v_ned[:2]) == pytest.approx(2.0)
    assert d.state.v_ned[2] == pytest.approx(-1.0)
    assert np.linalg.norm(d.state.a_applied_ned) == pytest.approx(0.0, abs=1e-9)


def test_fixed_step_integration_is_exact_for_constant_acceleration():
    d = airborne(accel_time_constant_s=0.0)
    run(d, 1.0, accel=(2.0, 0.0, 0.0))
    assert d.state.v_ned[0] == pytest.approx(2.0)
    assert d.state.p_ned[0] == pytest.approx(1.0)  # trapezoid rule on v is exact here


def test_ground_cannot_be_penetrated():
    d = airborne()
    run(d, 10.0, accel=(0.0, 0.0, 3.0))
    assert d.state.p_ned[2] == 0.0 and d.state.on_ground
    assert np.all(d.state.v_ned == 0.0)


def test_disarmed_on_ground_does_not_move_and_disarmed_in_air_falls():
    d = Dynamics(DynamicsConfig())
    run(d, 1.0, accel=(3.0, 0.0, -3.0), armed=False)
    assert np.all(d.state.p_ned == 0.0)
    d = airborne()
    run(d, 0.5, armed=False)
    assert d.state.v_ned[2] == pytest.approx(GRAVITY_MPS2 * 0.5, rel=1e-6)


def test_process_noise_is_seeded():
    a, b = airborne(process_noise_mps_sqrt_s=0.2, seed=7), airborne(process_noise_mps_sqrt_s=0.2, seed=7)
    run(a, 1.0)
    run(b, 1.0)
    assert np.array_equal(a.state.p_ned, b.state.p_ned)
    assert np.linalg.norm(a.state.v_ned) > 0.0


def test_position_setpoint_converges_within_limits():
    d = airborne()
    sp = Setpoint(position_ned=(3.0, -2.0, -8.0))
    peak = 0.0
    for _ in range(int(15.0 / d.config.dt_s)):
        a, r = d.track_setpoint(sp)
        d.step(a, r, True)
        peak = max(peak, np.linalg.norm(d.state.a_cmd_ned))
    assert np.allclose(d.state.p_ned, (3.0, -2.0, -8.0), atol=0.01)
    assert peak <= d.config.accel_limit_mps2 + 1e-9


def test_velocity_setpoint_is_limited_to_the_velocity_limit():
    d = airborne(velocity_limit_xy_mps=1.5)
    sp = Setpoint(velocity_ned=(5.0, 0.0, 0.0))
    for _ in range(int(5.0 / d.config.dt_s)):
        a, r = d.track_setpoint(sp)
        d.step(a, r, True)
    assert d.state.v_ned[0] == pytest.approx(1.5, abs=0.01)


def test_yaw_setpoint_is_tracked():
    d = airborne()
    sp = Setpoint(velocity_ned=(0.0, 0.0, 0.0), yaw_rad=1.0)
    for _ in range(int(6.0 / d.config.dt_s)):
        a, r = d.track_setpoint(sp)
        d.step(a, r, True)
    assert d.state.yaw_rad == pytest.approx(1.0, abs=1e-3)


def test_hover_attitude_target_gives_no_acceleration():
    d = airborne()
    sp = Setpoint(attitude_q_wxyz=(1.0, 0.0, 0.0, 0.0), thrust=d.config.hover_thrust)
    a, _ = d.track_setpoint(sp)
    assert np.allclose(a, 0.0, atol=1e-12)


def test_tilt_matches_acceleration_direction():
    roll, pitch = tilt_from_accel(np.array([1.0, 0.0, 0.0]), 0.0)
    assert pitch == pytest.approx(-math.atan2(1.0, GRAVITY_MPS2))  # nose down to accelerate north
    assert roll == pytest.approx(0.0)
    q = quat_wxyz_from_euler(0.1, -0.2, 2.0)
    assert euler_from_quat_wxyz(q) == pytest.approx((0.1, -0.2, 2.0))
