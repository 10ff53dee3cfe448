"""The safety state machine: every documented transition, and no silent pass-through."""

import math

import pytest

from companion.control.safety_state import FILTER_FAILED, FILTER_TOO_SLOW, SafetyInputs, SafetyState, SafetyStateMachine


def _sm():
    return SafetyStateMachine(setpoint_timeout_s=0.5, odometry_timeout_s=0.2, brake_hover_s=1.5)


def _inputs(**kw):
    base = dict(filter_enabled=True, setpoint_age_s=0.05, odometry_age_s=0.02, map_ready=True)
    base.update(kw)
    return SafetyInputs(**base)


def test_starts_idle_and_filters_once_everything_is_fresh():
    sm = _sm()
    assert sm.state is SafetyState.IDLE
    assert sm.step(_inputs(setpoint_age_s=math.inf)) is None  # still idle
    t = sm.step(_inputs())
    assert (t.old, t.new) == (SafetyState.IDLE, SafetyState.FILTERING)
    assert sm.step(_inputs()) is None  # no repeated transitions


@pytest.mark.parametrize(
    "kw, reason",
    [
        (dict(odometry_age_s=0.5), "odometry stale"),
        (dict(odometry_age_s=1.6), "odometry stale"),  # within the 1.5 s brake window past the timeout
        (dict(map_ready=False), "no map"),
        (dict(filter_error=FILTER_FAILED), "filter could not decide"),
        (dict(filter_error=FILTER_TOO_SLOW), "filter too slow"),
    ],
)
def test_missing_inputs_degrade_to_braking(kw, reason):
    sm = _sm()
    sm.step(_inputs())
    t = sm.step(_inputs(**kw))
    assert t.new is SafetyState.DEGRADED and reason in t.reason
    assert sm.state.sends_brake
    assert sm.step(_inputs()).new is SafetyState.FILTERING  # recovers when the input is back


def test_stream_loss_brakes_to_hover_then_goes_silent():
    sm = _sm()
    sm.step(_inputs())
    t = sm.step(_inputs(setpoint_age_s=0.6))
    assert t.new is SafetyState.BRAKING and sm.state.sends_brake
    assert sm.step(_inputs(setpoint_age_s=1.9)) is None  # still within the 1.5 s window
    t = sm.step(_inputs(setpoint_age_s=2.1))
    assert t.new is SafetyState.IDLE and not sm.state.sends_brake


def test_a_stale_stream_never_starts_braking_from_idle():
    # After going silent the daemon must not keep the vehicle in offboard on its own.
    sm = _sm()
    sm.step(_inputs(setpoint_age_s=0.7))
    assert sm.state is SafetyState.IDLE


def test_disabled_filter_is_passthrough_and_reported_active():
    sm = _sm()
    t = sm.step(_inputs(filter_enabled=False))
    assert t.new is SafetyState.PASSTHROUGH
    from pymavlink.dialects.v20 import common as mavlink

    assert sm.state.mav_state == mavlink.MAV_STATE_ACTIVE
    assert SafetyState.DEGRADED.mav_state == mavlink.MAV_STATE_CRITICAL
    assert SafetyState.IDLE.mav_state == mavlink.MAV_STATE_STANDBY


def test_bad_timeouts_are_rejected():
    with pytest.raises(ValueError):
        SafetyStateMachine(0.0, 0.2, 1.0)


def test_odometry_lost_beyond_the_brake_window_goes_silent():
    sm = _sm()
    sm.step(_inputs())
    assert sm.step(_inputs(odometry_age_s=0.3)).new is SafetyState.DEGRADED
    t = sm.step(_inputs(odometry_age_s=1.8))  # 0.2 s timeout + 1.5 s window passed
    assert t.new is SafetyState.IDLE and "PX4 failsafe" in t.reason
    assert sm.step(_inputs(odometry_age_s=math.inf)) is None
