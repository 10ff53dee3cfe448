"""The link fuzz (sitl_tests.link_fuzz) for a few seconds, and its judge."""

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from sitl_tests.link_fuzz import fuzz, judge_at_vehicle

pytestmark = pytest.mark.timeout(120)


def _setpoint(target=(1, 1), mask=3135, acc=(1.0, 0.0, 0.0), yaw=0.0, yaw_rate=0.0):
    return mav2.MAVLink_set_position_target_local_ned_message(0, *target, 1, mask, 0, 0, 0, 0, 0, 0, *acc, yaw,
                                                              yaw_rate)


@pytest.mark.parametrize("msg, bad", [
    (_setpoint(), False),  # the daemon's own
    (_setpoint(mask=3135 & ~0b0100_0000_0000, yaw=1.0), False),
    (_setpoint(mask=0), True),  # a GCS's position setpoint, relayed raw
    (_setpoint(target=(1, 250)), True),
    (_setpoint(acc=(math.nan, 0, 0)), True),
    (_setpoint(acc=(5.5, 0, 0)), True),
    (_setpoint(mask=3135 & ~0b1000_0000_0000, yaw_rate=3.4e38), True),
    (mav2.MAVLink_set_mode_message(1, 1, 4 << 16 | 4 << 24), True),  # AUTO.MISSION
    (mav2.MAVLink_set_mode_message(1, 1 | 128, 6 << 16), False),  # OFFBOARD: a relay row
    (mav2.MAVLink_set_mode_message(1, 0, 6 << 16), True),  # no custom-mode bit: never a pass row
    (mav2.MAVLink_command_long_message(1, 1, 20, 0, 0, 0, 0, 0, 0, 0, 0), True),  # RTL
    (mav2.MAVLink_command_long_message(1, 1, 400, 0, 1, 21196, 0, 0, 0, 0, 0), True),  # forced arm
    (mav2.MAVLink_command_long_message(1, 1, 400, 0, 1, math.nan, 0, 0, 0, 0, 0), False),  # MAVSDK's arm
    (mav2.MAVLink_command_long_message(1, 1, 176, 0, 1, 4, 4, 0, 0, 0, 0), True),  # AUTO.MISSION
    (mav2.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0), False),  # OFFBOARD
    (mav2.MAVLink_command_long_message(1, 1, 262, 0, 7, 0, 0, 0, 0, 0, 0), False),  # standard mode LAND
    (mav2.MAVLink_command_long_message(1, 1, 262, 0, 6, 0, 0, 0, 0, 0, 0), True),  # standard mode MISSION
    (mav2.MAVLink_command_long_message(1, 1, 246, 0, 1, 0, 0, 0, 0, 0, 0), True),  # reboot, armed
    (mav2.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 60.0, 9), True),
    (mav2.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 2.0, 9), False),
    (mav2.MAVLink_file_transfer_protocol_message(0, 1, 1, [0, 0, 0, 7] + [0] * 247), True),
    (mav2.MAVLink_vision_position_estimate_message(0, 0, 0, 0, 0, 0, 0), True),
    (mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), False),
])
def test_the_judge_flags_what_moves_or_re_configures_the_vehicle(msg, bad):
    assert (judge_at_vehicle(msg, None) is not None) == bad


def test_a_few_seconds_of_fuzz_on_both_links_break_no_invariant():
    report = fuzz(5.0, seed=1)
    assert report.frames_sent > 1000 and report.frames_at_vehicle > 0, report.line()
    assert report.violations == [], report.line() + "\n" + "\n".join(sorted(set(report.violations))[:20])


def test_the_fuzz_finds_what_a_plain_relay_lets_through():
    """With the filter off the daemon is a plain relay: the same fuzz must find violations (it can fail)."""
    report = fuzz(2.0, seed=1, control={"enabled": False})
    assert report.violations, report.line()


def test_the_judge_never_flags_a_row_the_policy_table_relays_at_an_armed_vehicle():
    """No false alarm: every example the table's row tests relay with the default policy passes the judge."""
    from tests.test_gcs_policy import ROWS

    from companion.config import PolicyConfig
    from companion.control.gcs_policy import Action

    relayed = [msg for msg, ctx, action, _ in ROWS
               if action is Action.PASS and ctx.armed and ctx.policy == PolicyConfig()]
    assert len(relayed) > 20
    assert [judge_at_vehicle(m, None) for m in relayed] == [None] * len(relayed)
