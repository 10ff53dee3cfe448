"""mapping.keyframes: keyframes by translation, rotation and time, never faster than the minimum interval."""

import math

import numpy as np
import pytest

from mapping.keyframes import KeyframeConfig, KeyframeSelector, rotation_angle_deg

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def _yaw(deg):
    return np.array([math.cos(math.radians(deg) / 2), 0.0, 0.0, math.sin(math.radians(deg) / 2)])


def _selector(**kw):
    return KeyframeSelector(KeyframeConfig(**{"translation_m": 0.3, "rotation_deg": 15.0, "interval_s": 1.0,
                                              "min_interval_s": 0.1, **kw}))


def test_first_frame_is_a_keyframe_and_a_still_vehicle_gets_one_per_interval():
    s = _selector()
    assert s.offer(0.0, np.zeros(3), LEVEL) and s.last_reason == "first"
    accepted = [t for t in np.arange(0.05, 3.01, 0.05) if s.offer(t, np.zeros(3), LEVEL)]
    np.testing.assert_allclose(accepted, [1.0, 2.0, 3.0], atol=1e-9)
    assert s.last_reason == "interval"


def test_translation_beyond_threshold_makes_a_keyframe_measured_from_the_last_keyframe():
    s = _selector()
    s.offer(0.0, np.zeros(3), LEVEL)
    assert not s.offer(0.2, [0.2, 0.0, 0.0], LEVEL)
    assert not s.offer(0.3, [0.29, 0.0, 0.0], LEVEL)
    assert s.offer(0.4, [0.2, 0.0, 0.25], LEVEL) and s.last_reason == "translation"  # |(0.2, 0, 0.25)| = 0.32
    assert not s.offer(0.5, [0.3, 0.0, 0.25], LEVEL)  # 0.1 m from the new keyframe


def test_rotation_beyond_threshold_makes_a_keyframe_and_q_equals_minus_q():
    s = _selector()
    s.offer(0.0, np.zeros(3), _yaw(10.0))
    assert not s.offer(0.2, np.zeros(3), -_yaw(20.0))  # 10 deg, written with the other sign
    assert s.offer(0.3, np.zeros(3), _yaw(26.0)) and s.last_reason == "rotation"
    assert rotation_angle_deg(_yaw(170.0), _yaw(-170.0)) == pytest.approx(20.0)


def test_minimum_interval_caps_the_keyframe_rate_however_fast_the_motion():
    s = _selector(min_interval_s=0.25)
    times = np.arange(0.0, 2.0, 0.01)
    accepted = [t for t in times if s.offer(t, [10.0 * t, 0.0, 0.0], LEVEL)]  # 10 m/s: 0.1 m per frame
    assert np.all(np.diff(accepted) >= 0.25 - 1e-9)
    assert len(accepted) == 8


def test_invalid_poses_are_refused_and_counted_without_moving_the_reference():
    s = _selector()
    assert not s.offer(0.0, [np.nan, 0, 0], LEVEL)
    assert not s.offer(0.0, np.zeros(3), np.zeros(4))
    assert not s.offer(math.inf, np.zeros(3), LEVEL)
    assert not s.offer(0.0, np.zeros(2), LEVEL)
    assert s.n_invalid == 4 and s.n_accepted == 0
    assert s.offer(0.1, np.zeros(3), LEVEL) and s.last_reason == "first"


def test_clock_going_backwards_restarts_the_selector():
    s = _selector()
    s.offer(100.0, np.zeros(3), LEVEL)
    assert s.offer(5.0, np.zeros(3), LEVEL) and s.last_reason == "clock reset"
    assert not s.offer(5.5, np.zeros(3), LEVEL)
    s.reset()
    assert s.offer(5.6, np.zeros(3), LEVEL) and s.last_reason == "first"


def test_an_unnormalised_quaternion_is_the_same_attitude():
    s = _selector()
    s.offer(0.0, np.zeros(3), _yaw(30.0))
    assert not s.offer(0.2, np.zeros(3), 3.0 * _yaw(35.0))


@pytest.mark.parametrize("kw, key", [
    ({"translation_m": 0.0}, "translation_m"),
    ({"rotation_deg": -1.0}, "rotation_deg"),
    ({"rotation_deg": 200.0}, "rotation_deg"),
    ({"interval_s": float("nan")}, "interval_s"),
    ({"min_interval_s": -0.1}, "min_interval_s"),
    ({"min_interval_s": 2.0, "interval_s": 1.0}, "min_interval_s"),
    ({"translation_m": True}, "translation_m"),
])
def test_bad_config_names_the_field(kw, key):
    with pytest.raises(ValueError, match=key):
        KeyframeConfig(**kw)


def test_thresholds_can_be_disabled_with_infinity():
    s = KeyframeSelector(KeyframeConfig(translation_m=math.inf, rotation_deg=math.inf, interval_s=math.inf,
                                        min_interval_s=0.0))
    s.offer(0.0, np.zeros(3), LEVEL)
    assert not any(s.offer(t, [t * 5, 0, 0], _yaw(t * 90)) for t in np.arange(0.1, 10, 0.1))
