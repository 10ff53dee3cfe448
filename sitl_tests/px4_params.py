"""The vehicle's PX4-named parameters and the MAVLink parameter protocol that serves them.

PX4 encodes integer parameters byte-wise: the int32 bits travel in PARAM_VALUE's float field
(MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); MAVSDK decodes them that way for PX4.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink


@dataclass
class Param:
    value: float
    is_int: bool


def default_params() -> dict[str, Param]:
    """A small PX4-like parameter set; names are PX4's, values its defaults or the sim's."""
    return {
        "COM_OF_LOSS_T": Param(1.0, False),
        "COM_DISARM_LAND": Param(2.0, False),
        "COM_DISARM_PRFLT": Param(10.0, False),
        "MIS_TAKEOFF_ALT": Param(2.5, False),
        "MPC_LAND_SPEED": Param(0.7, False),
        "MPC_TKO_SPEED": Param(1.5, False),
        "MPC_VEL_MANUAL": Param(10.0, False),
        "MPC_Z_VEL_MAX_UP": Param(3.0, False),
        "MPC_Z_VEL_MAX_DN": Param(1.5, False),
        "MPC_MAN_Y_MAX": Param(150.0, False),
        "MPC_HOLD_DZ": Param(0.1, False),
        "COM_RC_LOSS_T": Param(0.5, False),
        # The tilt and thrust limits of PX4's acceleration path (its defaults), and EKF2 set up for the VIO
        # as the harness sets PX4 SITL up (sitl_tests.px4_sitl.VISION_PARAMS): what the daemon reads back.
        "MPC_TILTMAX_AIR": Param(45.0, False),
        "MPC_THR_MAX": Param(1.0, False),
        "MPC_THR_MIN": Param(0.12, False),
        "MPC_THR_HOVER": Param(0.5, False),
        "EKF2_DELAY_MAX": Param(20.0, False),
        "EKF2_TAU_VEL": Param(0.1, False),
        # PX4's default is 60 m; indoors the sim climbs only to 3 m before returning.
        "RTL_RETURN_ALT": Param(3.0, False),
        "SYS_HITL": Param(0, True),
        "MAV_SYS_ID": Param(1, True),
        "MAV_TYPE": Param(mavlink.MAV_TYPE_QUADROTOR, True),
        "SYS_AUTOSTART": Param(10016, True),
        "CAL_GYRO0_ID": Param(1, True),
        "CAL_ACC0_ID": Param(1, True),
        "CAL_MAG0_ID": Param(1, True),
    }


def encode_param_value(p: Param) -> tuple[float, int]:
    """(param_value, param_type) with PX4's byte-wise encoding of integers into the float field."""
    if p.is_int:
        as_float = struct.unpack("<f", struct.pack("<i", int(p.value)))[0]
        return as_float, mavlink.MAV_PARAM_TYPE_INT32
    return float(p.value), mavlink.MAV_PARAM_TYPE_REAL32


def decode_param_value(p: Param, param_value: float, param_type: int) -> float:
    if p.is_int and param_type in (
        mavlink.MAV_PARAM_TYPE_INT32,
        mavlink.MAV_PARAM_TYPE_UINT32,
        mavlink.MAV_PARAM_TYPE_INT16,
        mavlink.MAV_PARAM_TYPE_UINT16,
        mavlink.MAV_PARAM_TYPE_INT8,
        mavlink.MAV_PARAM_TYPE_UINT8,
    ):
        return struct.unpack("<i", struct.pack("<f", param_value))[0]
    return float(param_value)


class ParamServer:
    """PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET over a fixed, ordered parameter set.

    Unknown names get no answer (like PX4). ``value(name)`` is what the vehicle reads each tick,
    so a PARAM_SET takes effect immediately.
    """

    def __init__(self, params: dict[str, Param] | None = None):
        self._params = params if params is not None else default_params()
        self._names = list(self._params)

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: str) -> bool:
        return name in self._params

    def value(self, name: str) -> float:
        return float(self._params[name].value)

    def set(self, name: str, value: float) -> None:
        self._params[name].value = value

    def handle(self, msg, mav, for_us) -> str | None:
        """Answer a parameter message; returns the name it set, if any. for_us(sys, comp) -> bool."""
        kind = msg.get_type()
        if not for_us(msg.target_system, msg.target_component):
            return None
        if kind == "PARAM_REQUEST_LIST":
            for i in range(len(self._names)):
                self._send(mav, i)
        elif kind == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                if msg.param_index < len(self._names):
                    self._send(mav, msg.param_index)
            elif (name := param_name(msg.param_id)) in self._params:
                self._send(mav, self._names.index(name))
        elif kind == "PARAM_SET":
            name = param_name(msg.param_id)
            if name in self._params:
                p = self._params[name]
                p.value = decode_param_value(p, msg.param_value, msg.param_type)
                self._send(mav, self._names.index(name))
                return name
        return None

    def _send(self, mav, index: int) -> None:
        name = self._names[index]
        value, ptype = encode_param_value(self._params[name])
        mav.param_value_send(name.encode(), value, ptype, len(self._names), index)


def param_name(param_id) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode(errors="replace")
    return param_id.split("\x00", 1)[0]
