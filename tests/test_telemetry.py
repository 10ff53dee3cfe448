"""Companion telemetry messages pack and carry what the GCS needs."""

import math

from pymavlink.dialects.v20 import common as mavlink

from companion.control.safety_state import SafetyState, Transition
from companion.control.telemetry import heartbeat, named_values, statustext, transition_text


def _roundtrip(msg):
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    return mav.decode(bytearray(msg.pack(mav)))


def test_heartbeat_is_an_onboard_controller_reporting_the_safety_state():
    hb = _roundtrip(heartbeat(SafetyState.DEGRADED))
    assert hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.system_status == mavlink.MAV_STATE_CRITICAL
    assert hb.get_srcComponent() == 191


def test_transition_statustext_names_the_state_and_reason_within_50_chars():
    msg = _roundtrip(transition_text(Transition(SafetyState.FILTERING, SafetyState.DEGRADED,
                                                "odometry stale: braking and a very long tail of words")))
    assert msg.text.startswith("SafeSplat degraded: odometry stale")
    assert len(msg.text) <= 50 and msg.severity == mavlink.MAV_SEVERITY_CRITICAL
    assert _roundtrip(statustext("é ok", mavlink.MAV_SEVERITY_INFO)).text == "? ok"


def test_named_values_are_at_most_ten_characters_and_keep_infinities_packable():
    msgs = [_roundtrip(m) for m in named_values(1000, math.inf, 0.5, 1234, 2.0, 1.0)]
    assert [m.name for m in msgs] == ["ss_hmin", "ss_du", "ss_map_n", "ss_map_age", "ss_unseen"]
    assert msgs[0].value > 1e38 and msgs[2].value == 1234.0 and msgs[4].value == 1.0


def test_named_values_beyond_float32s_range_pack_as_its_largest_value():
    """A finite |u - u_des| of 1e39 once raised OverflowError in the telemetry task, again every tick."""
    msgs = [_roundtrip(m) for m in named_values(1000, -1e39, 1e39, 0, math.nan)]
    assert msgs[0].value == -3.4028234663852886e38 and msgs[1].value == 3.4028234663852886e38
    assert math.isnan(msgs[3].value)
