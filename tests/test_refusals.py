"""The answers to refused messages, each as its protocol expects it, checked field by field."""

from __future__ import annotations

from types import SimpleNamespace

from pymavlink.dialects.v20 import common as mavlink

from companion.control.refusals import FTP_ERR_FILE_PROTECTED, FTP_NAK, ftp_nak, refusal_answer

SENDER = SimpleNamespace(src_system=255, src_component=190, target_system=1, target_component=0)


def test_a_command_is_denied_to_its_sender():
    cmd = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 5)
    ack, to_vehicle = refusal_answer(cmd, SENDER, 1, 1)
    assert not to_vehicle and ack.get_type() == "COMMAND_ACK"
    assert (ack.command, ack.result) == (mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_RESULT_DENIED)
    assert (ack.target_system, ack.target_component) == (255, 190)


def test_a_parameter_write_asks_the_vehicle_for_the_unchanged_value():
    ps = mavlink.MAVLink_param_set_message(1, 0, b"CP_DIST", 5.0, mavlink.MAV_PARAM_TYPE_REAL32)
    ask, to_vehicle = refusal_answer(ps, SENDER, 7, 3)
    assert to_vehicle and ask.get_type() == "PARAM_REQUEST_READ"
    assert (ask.target_system, ask.target_component, ask.param_index) == (7, 3, -1)  # 0: the autopilot's
    assert ask.param_id.rstrip("\0") == "CP_DIST"


def test_an_ftp_request_gets_a_nak_file_protected_with_the_next_sequence():
    request = (65535).to_bytes(2, "little") + bytes([4, 6]) + bytes(8)  # seq 65535, session 4, opcode 6
    payload = bytes(ftp_nak(request))
    assert len(payload) == 251
    assert int.from_bytes(payload[0:2], "little") == 0  # the sequence wraps
    assert (payload[2], payload[3], payload[4], payload[5]) == (4, FTP_NAK, 1, 6)
    assert payload[12] == FTP_ERR_FILE_PROTECTED and not any(payload[13:])
    ftp = mavlink.MAVLink_file_transfer_protocol_message(0, 1, 1, list(request.ljust(251, b"\0")))
    nak, to_vehicle = refusal_answer(ftp, SENDER, 1, 1)
    assert not to_vehicle and (nak.target_system, nak.target_component) == (255, 190)
    assert bytes(nak.payload) == payload


def test_other_refused_messages_get_no_answer():
    mc = mavlink.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0)
    assert refusal_answer(mc, SENDER, 1, 1) is None
