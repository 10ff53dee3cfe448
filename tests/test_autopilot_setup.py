"""The autopilot set-up check: which PX4 parameters differ from what the filter's margins assume, the read-back's
retries and its restart after a reboot (companion.control.autopilot_setup)."""

from __future__ import annotations

import math
import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.control.autopilot_setup import (G_MPS2, PARAMETERS, READ_ATTEMPTS, RETRY_S, Limits, SetupCheck,
                                               findings, param_value)

#: PX4's defaults for the tilt and thrust limits, EKF2 set up for the VIO.
AS_ASSUMED = {"MPC_TILTMAX_AIR": 45.0, "MPC_THR_MAX": 1.0, "MPC_THR_MIN": 0.12, "MPC_THR_HOVER": 0.5,
              "COM_OF_LOSS_T": 1.0, "EKF2_DELAY_MAX": 20.0, "EKF2_TAU_VEL": 0.1}
LIMITS = Limits(5.0, 1.0, 20.0, 0.1)


def _value(name: str, value: float, integer: bool = False):
    if integer:
        raw = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return mavlink.MAVLink_param_value_message(name.encode(), raw, mavlink.MAV_PARAM_TYPE_INT32, 900, 1)
    return mavlink.MAVLink_param_value_message(name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32, 900, 1)


def test_px4_defaults_with_ekf2_set_up_for_the_vio_are_as_assumed():
    assert findings(AS_ASSUMED, LIMITS) == []


def test_a_tilt_limit_below_the_planned_braking_is_found_at_its_threshold():
    need = math.degrees(math.atan(5.0 / G_MPS2))  # 27.0 deg brakes at 5 m/s^2 with the height held
    assert findings({**AS_ASSUMED, "MPC_TILTMAX_AIR": need + 0.01}, LIMITS) == []
    (f,) = findings({**AS_ASSUMED, "MPC_TILTMAX_AIR": 20.0}, LIMITS)
    assert f.name == "MPC_TILTMAX_AIR" and len(f.text) <= 50
    assert f"{G_MPS2 * math.tan(math.radians(20.0)):.1f} of the 5 m/s^2" in f.detail  # 3.6


@pytest.mark.parametrize("name, value, kept", [("MPC_THR_MAX", 0.7, 0.7 / 0.5 - 1), ("MPC_THR_MIN", 0.3, 1 - 0.3 / 0.5)])
def test_thrust_limits_that_cut_the_vertical_braking_are_found(name, value, kept):
    (f,) = findings({**AS_ASSUMED, name: value}, LIMITS)
    assert f.name == name and f"{G_MPS2 * kept:.1f} of the 5 m/s^2" in f.detail and len(f.text) <= 50
    # The same thrust limit at a lighter vehicle's hover thrust leaves the braking: it is the ratio that counts.
    assert findings({**AS_ASSUMED, name: value, "MPC_THR_HOVER": 0.3 if name == "MPC_THR_MAX" else 0.65}, LIMITS) == []


@pytest.mark.parametrize("name, value", [("COM_OF_LOSS_T", 5.0), ("EKF2_DELAY_MAX", 200.0), ("EKF2_TAU_VEL", 0.25)])
def test_bounds_from_the_config_are_found_and_zero_leaves_them_unchecked(name, value):
    (f,) = findings({**AS_ASSUMED, name: value}, LIMITS)
    assert f.name == name and len(f.text) <= 50
    assert findings({**AS_ASSUMED, name: value}, Limits(5.0)) == []


def test_integers_come_decoded_from_px4s_byte_wise_encoding():
    assert param_value(_value("EKF2_DELAY_MAX", 200, integer=True)) == ("EKF2_DELAY_MAX", 200.0)
    assert param_value(_value("EKF2_TAU_VEL", 0.25)) == ("EKF2_TAU_VEL", pytest.approx(0.25))


def test_the_read_back_retries_the_missing_then_says_them_unread():
    check = SetupCheck(LIMITS)
    assert check.due(0.0) == list(PARAMETERS)
    assert check.due(0.5) == []  # waits RETRY_S between requests
    for name, value in AS_ASSUMED.items():
        if name != "EKF2_TAU_VEL":
            check.on_param_value(_value(name, value))
    check.on_param_value(_value("EKF2_TAU_VEL", math.nan))  # a NaN answers nothing
    assert check.verdict(0.5) is None
    t = 0.0
    for _ in range(READ_ATTEMPTS - 1):
        t += RETRY_S
        assert check.due(t) == ["EKF2_TAU_VEL"]
        assert check.verdict(t) is None
    t += RETRY_S
    assert check.due(t) == []
    assert check.verdict(t) == ([], ["EKF2_TAU_VEL"])
    assert check.verdict(t + 1) is None  # said once


def test_a_reboot_reads_the_set_up_again_and_the_verdict_is_new():
    check = SetupCheck(LIMITS)
    check.due(0.0)
    for name, value in AS_ASSUMED.items():
        check.on_param_value(_value(name, value))
    assert not check.on_boot_ms(60_000)
    assert check.verdict(0.1) == ([], [])
    assert not check.on_boot_ms(59_500)  # reordered, not a reboot
    assert check.on_boot_ms(1_200)
    assert check.outcome is None and check.due(0.2) == list(PARAMETERS)
    for name, value in {**AS_ASSUMED, "MPC_TILTMAX_AIR": 15.0}.items():
        check.on_param_value(_value(name, value))
    differ, unread = check.verdict(0.3)
    assert [f.name for f in differ] == ["MPC_TILTMAX_AIR"] and unread == []
