"""What a ground station hears when the daemon refuses its message: the answer its protocol expects.

A command: COMMAND_ACK DENIED. A PARAM_SET: the vehicle is asked for the parameter, so the GCS hears its
unchanged value (that is how the parameter protocol reports a failed write). A PARAM_EXT_SET:
PARAM_EXT_ACK FAILED. An FTP request: NAK, "file protected". Other refused messages get no answer.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink


def _raw(text) -> bytes:
    """A decoded char[] field (pymavlink gives str) back as the bytes a message constructor takes."""
    return text.encode("latin-1", "replace") if isinstance(text, str) else bytes(text)


FTP_NAK, FTP_ERR_FILE_PROTECTED = 129, 9  # MAVLink FTP: the NAK opcode, the "file protected" error


def ftp_nak(request: bytes) -> list[int]:
    """The 251-byte payload of an FTP NAK ("file protected") to `request`'s payload: its sequence + 1, its
    session and its opcode as the request opcode."""
    req = request.ljust(12, b"\0")
    seq = (int.from_bytes(req[0:2], "little") + 1) & 0xFFFF
    head = seq.to_bytes(2, "little") + bytes([req[2], FTP_NAK, 1, req[3], 0, 0]) + bytes(4)
    return list((head + bytes([FTP_ERR_FILE_PROTECTED])).ljust(251, b"\0"))


def refusal_answer(msg, frame, system_id: int, autopilot_component_id: int):
    """(answer, to_vehicle) for refused `msg` (decoded) in `frame`, or None; to_vehicle: the answer is a
    request for the vehicle (its reply reaches the GCS), else it goes back to the sender."""
    kind = msg.get_type()
    to_sender = (frame.src_system, frame.src_component)
    if kind in ("COMMAND_LONG", "COMMAND_INT"):
        return mavlink.MAVLink_command_ack_message(msg.command, mavlink.MAV_RESULT_DENIED, 0, 0, *to_sender), False
    if kind == "PARAM_SET":
        return mavlink.MAVLink_param_request_read_message(
            system_id, frame.target_component or autopilot_component_id, _raw(msg.param_id), -1), True
    if kind == "PARAM_EXT_SET":
        return mavlink.MAVLink_param_ext_ack_message(_raw(msg.param_id), _raw(msg.param_value), msg.param_type,
                                                     mavlink.PARAM_ACK_FAILED), False
    if kind == "FILE_TRANSFER_PROTOCOL":
        return mavlink.MAVLink_file_transfer_protocol_message(0, *to_sender, ftp_nak(bytes(msg.payload))), False
    return None
