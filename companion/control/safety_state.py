"""The daemon's one safety state machine (PX4-style: explicit states, documented transitions).

States and what the daemon sends to the vehicle while in them:

| state        | when                                                              | sends                           |
| ------------ | ----------------------------------------------------------------- | ------------------------------- |
| passthrough  | the filter is disabled in the config                              | the pilot's setpoints unchanged |
| idle         | no setpoint stream from a GCS (never started, or it stopped and   | nothing: PX4's own offboard-    |
|              | the brake-to-hover window has passed), or odometry lost for       | loss failsafe is in charge      |
|              | longer than that window                                           |                                 |
| filtering    | setpoints fresh, odometry fresh, a map, the filter deciding       | filtered setpoints              |
| degraded     | setpoints fresh but odometry stale (for up to `brake_hover_s`),   | braking setpoints u = -k v      |
|              | no map, or the filter could not decide (too slow, or it failed)   | (v propagated while blind)      |
| braking      | the setpoint stream stopped less than `brake_hover_s` ago         | braking setpoints u = -k v      |

Transitions are evaluated on every safety tick from `SafetyInputs`; each change is returned as a
`Transition` so the daemon logs it and sends a STATUSTEXT. The daemon never keeps the vehicle in
offboard on its own: after the brake window it goes silent.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink


class SafetyState(str, enum.Enum):
    PASSTHROUGH = "passthrough"
    IDLE = "idle"
    FILTERING = "filtering"
    DEGRADED = "degraded"
    BRAKING = "braking"

    @property
    def mav_state(self) -> int:
        """MAV_STATE for the companion's HEARTBEAT."""
        return {
            SafetyState.PASSTHROUGH: mavlink.MAV_STATE_ACTIVE,
            SafetyState.IDLE: mavlink.MAV_STATE_STANDBY,
            SafetyState.FILTERING: mavlink.MAV_STATE_ACTIVE,
            SafetyState.DEGRADED: mavlink.MAV_STATE_CRITICAL,
            SafetyState.BRAKING: mavlink.MAV_STATE_CRITICAL,
        }[self]

    @property
    def sends_brake(self) -> bool:
        return self in (SafetyState.DEGRADED, SafetyState.BRAKING)


#: SafetyInputs.filter_error: the step ran over the filter's time budget (the host is too slow for the map), or
#: it failed (bad input, a solver failure).
FILTER_TOO_SLOW = "too slow"
FILTER_FAILED = "could not decide"


@dataclass(frozen=True)
class SafetyInputs:
    """What the state machine looks at, ages in seconds (math.inf: never received)."""

    filter_enabled: bool
    setpoint_age_s: float
    odometry_age_s: float
    map_ready: bool
    filter_error: str = ""  # why the filter could not decide: FILTER_TOO_SLOW or FILTER_FAILED ("": it decided)


@dataclass(frozen=True)
class Transition:
    old: SafetyState
    new: SafetyState
    reason: str


class SafetyStateMachine:
    """Evaluate the safety state on each tick; see the module table for the rules."""

    def __init__(self, setpoint_timeout_s: float, odometry_timeout_s: float, brake_hover_s: float):
        if not all(math.isfinite(x) and x > 0 for x in (setpoint_timeout_s, odometry_timeout_s, brake_hover_s)):
            raise ValueError("timeouts must be finite and > 0")
        self.setpoint_timeout_s = setpoint_timeout_s
        self.odometry_timeout_s = odometry_timeout_s
        self.brake_hover_s = brake_hover_s
        self.state = SafetyState.IDLE

    def step(self, inputs: SafetyInputs) -> Transition | None:
        new, reason = self.decide(inputs)
        if new is self.state:
            return None
        transition = Transition(self.state, new, reason)
        self.state = new
        return transition

    def decide(self, i: SafetyInputs) -> tuple[SafetyState, str]:
        """The state these inputs lead to from the current one (nothing is changed)."""
        if not i.filter_enabled:
            return SafetyState.PASSTHROUGH, "filter disabled"
        stream_fresh = i.setpoint_age_s <= self.setpoint_timeout_s
        if not stream_fresh:
            if i.setpoint_age_s <= self.setpoint_timeout_s + self.brake_hover_s and self.state in (
                SafetyState.FILTERING, SafetyState.DEGRADED, SafetyState.BRAKING
            ):
                return SafetyState.BRAKING, "setpoint stream stopped: braking to hover"
            return SafetyState.IDLE, "no setpoint stream"
        if i.odometry_age_s > self.odometry_timeout_s + self.brake_hover_s:
            # Braking blind beyond the window would only guess; PX4's own estimator and
            # offboard-loss failsafe are better placed, so the daemon goes silent.
            return SafetyState.IDLE, "odometry lost: silent, PX4 failsafe in charge"
        if i.odometry_age_s > self.odometry_timeout_s:
            return SafetyState.DEGRADED, "odometry stale: braking"
        if not i.map_ready:
            return SafetyState.DEGRADED, "no map: braking"
        if i.filter_error:
            return SafetyState.DEGRADED, f"filter {i.filter_error}: braking"
        return SafetyState.FILTERING, "filtering setpoints"
