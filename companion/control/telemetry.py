"""Messages the companion originates for the GCS: HEARTBEAT, NAMED_VALUE_FLOAT, STATUSTEXT.

The companion is its own MAVLink component (same system id as the vehicle, component 191,
MAV_TYPE_ONBOARD_CONTROLLER). NAMED_VALUE_FLOAT names are at most 10 characters:
  ss_hmin   smallest barrier value h over the ellipsoids evaluated (m^2; NaN: not evaluated)
  ss_du     intervention size |u - u_des| (m/s^2)
  ss_map_n  map size (ellipsoids)
  ss_map_age  age of the map the filter uses (s)
  ss_unseen 1 while the vehicle is outside observed space (its speed held to the creep speed), 0 inside
            or while the guard is off or cannot apply (companion.control.unseen_space); NaN before a state
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from companion.control.safety_state import SafetyState, Transition

STATUSTEXT_MAX = 50

_SEVERITY = {
    SafetyState.FILTERING: mavlink.MAV_SEVERITY_INFO,
    SafetyState.PASSTHROUGH: mavlink.MAV_SEVERITY_WARNING,
    SafetyState.IDLE: mavlink.MAV_SEVERITY_NOTICE,
    SafetyState.DEGRADED: mavlink.MAV_SEVERITY_CRITICAL,
    SafetyState.BRAKING: mavlink.MAV_SEVERITY_WARNING,
}


def heartbeat(state: SafetyState):
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, state.mav_state, 3
    )


def statustext(text: str, severity: int):
    """STATUSTEXT, truncated to the 50 characters the message holds (ASCII)."""
    data = text.encode("ascii", "replace")[:STATUSTEXT_MAX]
    return mavlink.MAVLink_statustext_message(severity, data, 0, 0)


def transition_text(t: Transition):
    """The STATUSTEXT announcing a safety-state change, e.g. 'SafeSplat degraded: odometry stale'."""
    return statustext(f"SafeSplat {t.new.value}: {t.reason}", _SEVERITY[t.new])


def named_values(time_boot_ms: int, h_min: float, intervention: float, map_size: int, map_age_s: float,
                 unseen: float = math.nan):
    values = (("ss_hmin", h_min), ("ss_du", intervention), ("ss_map_n", float(map_size)), ("ss_map_age", map_age_s),
              ("ss_unseen", unseen))
    return [mavlink.MAVLink_named_value_float_message(time_boot_ms & 0xFFFFFFFF, name.encode(), _float32(v))
            for name, v in values]


FLOAT32_MAX = 3.4028234663852886e38


def _float32(v: float) -> float:
    """Values beyond float32's range (infinities included) become its largest of their sign, so the field
    packs; NaN stays NaN."""
    v = float(v)
    return v if math.isnan(v) or abs(v) <= FLOAT32_MAX else math.copysign(FLOAT32_MAX, v)
