"""The control core: latest setpoint + latest state + map -> the command the vehicle gets.

Pure logic with an injected clock, so it is tested without sockets; the daemon calls
`on_setpoint` for every intercepted setpoint (and sends what it returns at once) and `tick` on the
safety tick (>= 50 Hz), so a slow or bursty setpoint stream cannot carry the vehicle past the barrier
between two setpoints: velocity and position setpoints are re-converted with the newest state and
every command is filtered against the newest state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from filter import FilterResult, SafetyFilter

from .safety_state import SafetyInputs, SafetyState, SafetyStateMachine, Transition
from .setpoints import Demand, demand_from_local_setpoint
from .speed_governor import SpeedGovernor
from .state_intake import StateIntake


@dataclass(frozen=True)
class ControlGains:
    """From config `control`: tracking gains and the braking gain, 1/s; acceleration limit m/s^2."""

    velocity_tracking_gain_per_s: float
    position_tracking_gain_per_s: float
    brake_gain_per_s: float
    accel_limit_mps2: float


@dataclass(frozen=True)
class Command:
    """What to send now. u_ned is None when the daemon must stay silent (idle / passthrough).
    u_des_ned is the pilot's demand; speed_limit_mps the speed governor's limit this tick (None: off)."""

    state: SafetyState
    u_ned: np.ndarray | None
    u_des_ned: np.ndarray | None
    demand: Demand | None
    result: FilterResult | None
    transition: Transition | None
    speed_limit_mps: float | None = None

    @property
    def intervention_mps2(self) -> float:
        """|u - the pilot's demand|, m/s^2 (braking commands included); 0 when nothing is sent or
        there is no demand."""
        reference = self.u_des_ned if self.u_des_ned is not None else (
            self.demand.accel_ned if self.demand is not None else None)
        if self.u_ned is None or reference is None:
            return 0.0
        return float(np.linalg.norm(self.u_ned - reference))

    @property
    def changed(self) -> bool:
        """The vehicle gets something other than the pilot's demand (filter, governor or braking)."""
        if self.u_ned is None or self.u_des_ned is None:
            return self.u_ned is not None and self.demand is not None
        return not np.array_equal(self.u_ned, self.u_des_ned)


class ControlCore:
    """governor, with map_lag_s(now_s) -> the online map's lag in s (NaN if unknown): the pilot's
    demand is held to `companion.speed_governor`'s limit before the filter sees it."""

    def __init__(self, safety_filter: SafetyFilter, machine: SafetyStateMachine, intake: StateIntake,
                 gains: ControlGains, filter_enabled: bool = True, governor: SpeedGovernor | None = None,
                 map_lag_s=None):
        self.filter = safety_filter
        self.machine = machine
        self.intake = intake
        self.gains = gains
        self.filter_enabled = filter_enabled
        self.governor = governor
        self.map_lag_s = map_lag_s
        self.map_ready = False
        self._setpoint = None
        self._setpoint_s = -math.inf
        self.refusals: dict[str, int] = {}
        self.speed_limited = 0  # ticks whose demand the speed governor changed
        self.governor_errors = 0  # ticks the governor failed on (the vehicle brakes then)
        self.last_governor_error = ""

    def on_setpoint(self, msg, now_s: float) -> tuple[Command | None, str]:
        """A SET_POSITION_TARGET_LOCAL_NED the policy sends to the filter. Returns the command to
        send now, or (None, reason) when the setpoint is refused (it is then not stored)."""
        demand, why = demand_from_local_setpoint(msg, self.intake.state, self.gains.velocity_tracking_gain_per_s,
                                                 self.gains.position_tracking_gain_per_s)
        if demand is None:
            self.refusals[why] = self.refusals.get(why, 0) + 1
            return None, why
        self._setpoint, self._setpoint_s = msg, now_s
        return self.tick(now_s), ""

    def tick(self, now_s: float) -> Command:
        """Evaluate the safety state and produce the command for this instant."""
        inputs = SafetyInputs(
            filter_enabled=self.filter_enabled,
            setpoint_age_s=now_s - self._setpoint_s,
            odometry_age_s=self.intake.age_s(now_s),
            map_ready=self.map_ready,
        )
        result = demand = v_lim = None
        if self.machine.decide(inputs)[0] is SafetyState.FILTERING:
            vs = self.intake.state
            demand, _ = demand_from_local_setpoint(self._setpoint, vs, self.gains.velocity_tracking_gain_per_s,
                                                   self.gains.position_tracking_gain_per_s)
            if demand is not None:
                u_des = demand.accel_ned
                try:
                    if self.governor is not None and self.map_lag_s is not None:
                        v_lim = self.governor.limit_mps(self.map_lag_s(now_s))
                        u_des, limited = self.governor.shape(vs.velocity_ned, u_des, v_lim)
                        self.speed_limited += limited
                except Exception as exc:  # noqa: BLE001 - cannot decide the speed limit: brake (below)
                    self.governor_errors += 1
                    self.last_governor_error = f"{type(exc).__name__}: {exc}"[:200]
                else:
                    result = self.filter.filter(vs.position_ned, vs.velocity_ned, u_des)
            # The filter braking for "cannot stop before the barrier" is a decision, not an error.
            error = result is None or (result.status.startswith("braking") and "cannot stop" not in result.status)
            inputs = SafetyInputs(inputs.filter_enabled, inputs.setpoint_age_s, inputs.odometry_age_s,
                                  inputs.map_ready, filter_error=error)
        transition = self.machine.step(inputs)
        state = self.machine.state
        if state in (SafetyState.IDLE, SafetyState.PASSTHROUGH):
            return Command(state, None, None, None, None, transition)
        if state.sends_brake:
            return Command(state, self._brake(now_s), None, demand, result, transition, v_lim)
        return Command(state, result.u, demand.accel_ned, demand, result, transition, v_lim)

    def _brake(self, now_s: float) -> np.ndarray:
        """u = -k v scaled into the acceleration box.

        v is the newest velocity known, propagated from its time with the braking law itself
        (v(t) = v0 exp(-k t)) so that braking blind on stale odometry decays to a hold instead of
        repeating the same push (which would fly the vehicle backwards)."""
        vs = self.intake.state
        if vs is None:
            return np.zeros(3)
        k = self.gains.brake_gain_per_s
        blind_s = max(0.0, now_s - self.intake.received_s)
        v = vs.velocity_ned * math.exp(-k * blind_s)
        u = -k * v
        peak = float(np.abs(u).max())
        if peak > self.gains.accel_limit_mps2:
            u = u * (self.gains.accel_limit_mps2 / peak)
        return u
