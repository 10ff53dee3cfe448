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
from pymavlink.dialects.v20 import common as mavlink

from filter import STATUS_OVER_BUDGET, FilterResult, SafetyFilter
from filter.actuation import ActuationModel, StatePredictor

from companion.control.safety_state import (FILTER_FAILED, FILTER_TOO_SLOW, SafetyInputs, SafetyState,
                                            SafetyStateMachine, Transition)
from companion.control.setpoints import Demand, demand_from_local_setpoint, local_setpoint_kind
from companion.control.estimate_guard import EstimateGuard, EstimateVerdict
from companion.control.model_watch import ModelWatch
from companion.control.speed_governor import SpeedGovernor
from companion.control.state_intake import StateIntake


@dataclass(frozen=True)
class ControlGains:
    """From config `control`: tracking gains and the braking gain, 1/s; acceleration limit m/s^2."""

    velocity_tracking_gain_per_s: float
    position_tracking_gain_per_s: float
    brake_gain_per_s: float
    accel_limit_mps2: float


def state_predictor(control, extra_lag_s: float = 0.0) -> StatePredictor:
    """The predictor of config `control` (its actuation_* and disturbance_* keys), with extra_lag_s more lag on
    every axis (the model watch's slower rival)."""
    model = ActuationModel(control.actuation_dead_time_s, control.actuation_lag_s + extra_lag_s,
                           control.actuation_lag_z_s + extra_lag_s, control.actuation_drag_per_s)
    return StatePredictor(model, observer_time_constant_s=control.disturbance_time_constant_s,
                          observer_limit_mps2=control.disturbance_limit_mps2,
                          barrier_time_constant_s=control.disturbance_barrier_time_constant_s,
                          barrier_band_mps2=control.disturbance_barrier_band_mps2)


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
    demand is held to `companion.control.speed_governor`'s limit before the filter sees it. unseen
    (`companion.control.unseen_space.UnseenSpace`): outside observed space the limit is its creep speed (the
    governor shapes the demand to it; map_lag_s may then be None). `unseen_state` is its last verdict.
    estimate (`companion.control.estimate_guard.EstimateGuard`): the filter keeps its margin for the estimate's
    reported error, and its speed limit holds (`estimate_verdict`: the last). model_watch
    (`companion.control.model_watch.ModelWatch`): fed the predictor's residuals; once latched, its margin and
    speed limit hold too.

    predictor (filter.actuation.StatePredictor): every command sent is recorded in it (`sent`), and the filter
    decides on the state the command will meet when it starts to act (the measured state, taken
    `odometry_latency_s` before its arrival, propagated over the vehicle's dead time with the commands
    already sent), taken to its lookahead point (the lag's, filter.actuation), with the predictor's estimate of
    the vehicle's extra acceleration in its rows; None: on the measured state, as for a double integrator."""

    def __init__(self, safety_filter: SafetyFilter, machine: SafetyStateMachine, intake: StateIntake,
                 gains: ControlGains, filter_enabled: bool = True, governor: SpeedGovernor | None = None,
                 map_lag_s=None, predictor: StatePredictor | None = None, odometry_latency_s: float = 0.0,
                 unseen=None, estimate: EstimateGuard | None = None, model_watch: ModelWatch | None = None):
        self.filter = safety_filter
        self.machine = machine
        self.intake = intake
        self.gains = gains
        self.filter_enabled = filter_enabled
        self.governor = governor
        self.map_lag_s = map_lag_s
        self.unseen = unseen
        self.unseen_state = None
        self.estimate = estimate
        self.estimate_verdict: EstimateVerdict | None = None  # the last tick's
        self.model_watch = model_watch
        self._watched = 0  # predictor.samples the model watch has seen
        self.predictor = predictor
        self.odometry_latency_s = odometry_latency_s
        self._observed_s = -math.inf  # arrival time of the last state the predictor's observer took
        self._resets_seen = 0  # intake.estimator_resets the filter's record of sides was kept across
        self.map_ready = False
        self._latest_setpoint = (None, -math.inf)  # (message, time received)
        self.refusals: dict[str, int] = {}
        self.speed_limited = 0  # ticks whose demand the speed governor changed
        self.governor_errors = 0  # ticks the governor failed on (the vehicle brakes then)
        self.last_governor_error = ""

    def accept(self, msg, now_s: float) -> str:
        """Store a SET_POSITION_TARGET_LOCAL_NED the policy sends to the filter, received at now_s, for
        the next `tick`; "" or why it is refused (it is then not stored). Cheap: the event loop calls it."""
        demand, why = demand_from_local_setpoint(msg, self.intake.state, self.gains.velocity_tracking_gain_per_s,
                                                 self.gains.position_tracking_gain_per_s)
        if demand is None:
            self.refusals[why] = self.refusals.get(why, 0) + 1
            return why
        self._latest_setpoint = (msg, now_s)  # one assignment: the control thread reads it whole
        return ""

    def on_setpoint(self, msg, now_s: float) -> tuple[Command | None, str]:
        """`accept`, then the command for this instant (`tick`), or (None, reason) when refused."""
        why = self.accept(msg, now_s)
        return (None, why) if why else (self.tick(now_s), "")

    def sent(self, now_s: float, u_ned) -> None:
        """The command the vehicle was sent at now_s (None: nothing; PX4 flies its own mode), for the
        predictor's model of what is acting on the vehicle."""
        u = np.zeros(3) if u_ned is None else u_ned
        if self.predictor is not None:
            self.predictor.command(now_s, u)
        if self.model_watch is not None:
            self.model_watch.sent(now_s, u)

    def braking(self, now_s: float, why: str) -> Command:
        """A braking command decided without the filter (it did not answer in time): u = -k v."""
        return Command(SafetyState.BRAKING, self._brake(now_s), None, None,
                       FilterResult(np.zeros(3), True, math.nan, 0, 0, f"braking: {why}"), None)

    def tick(self, now_s: float) -> Command:
        """Evaluate the safety state and produce the command for this instant (on the daemon's control
        thread: the setpoint and the state are each read once, as the event loop stored them)."""
        setpoint, setpoint_s = self._latest_setpoint
        vs, received_s = self.intake.latest
        inputs = SafetyInputs(
            filter_enabled=self.filter_enabled,
            setpoint_age_s=now_s - setpoint_s,
            odometry_age_s=now_s - received_s,
            map_ready=self.map_ready,
        )
        result = demand = v_lim = None
        if self.machine.decide(inputs)[0] is SafetyState.FILTERING:
            demand, _ = demand_from_local_setpoint(setpoint, vs, self.gains.velocity_tracking_gain_per_s,
                                                   self.gains.position_tracking_gain_per_s)
            if demand is not None:
                u_des = demand.accel_ned
                try:
                    limit, margin = math.inf, 0.0
                    in_air = self.intake.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
                    if self.estimate is not None:
                        self.estimate_verdict = self.estimate.verdict(now_s, in_air)
                        margin += self.estimate_verdict.extra_margin_m
                        limit = min(limit, self.estimate_verdict.speed_limit_mps)
                    if self.model_watch is not None:
                        margin += self.model_watch.extra_margin_m
                        limit = min(limit, self.model_watch.limit_mps)
                    if self.governor is not None and self.map_lag_s is not None:
                        limit = min(limit, self.governor.limit_mps(self.map_lag_s(now_s), margin))
                    if self.unseen is not None:
                        self.unseen_state = self.unseen.state(vs.position_ned, vs.velocity_ned)
                        limit = min(limit, self.unseen.speed_limit_mps(self.unseen_state))
                    if self.governor is not None and math.isfinite(limit):
                        v_lim = limit
                        u_des, limited = self.governor.shape(vs.velocity_ned, u_des, v_lim)
                        self.speed_limited += limited
                except Exception as exc:  # noqa: BLE001 - cannot decide the speed limit: brake (below)
                    self.governor_errors += 1
                    self.last_governor_error = f"{type(exc).__name__}: {exc}"[:200]
                else:
                    p, v, d = vs.position_ned, vs.velocity_ned, None
                    if self.predictor is not None:
                        t_state = received_s - self.odometry_latency_s
                        if received_s != self._observed_s:
                            self._observed_s = received_s
                            self.predictor.observe(t_state, v)
                            if self.model_watch is not None:
                                self.model_watch.measured(t_state, v)
                            self._watch(t_state)
                        # The filter decides on the lookahead point, where the lag is gone (filter.actuation).
                        p, v = self.predictor.lookahead(p, v, t_state, now_s)
                        d = self.predictor.barrier_disturbance  # the steady part (filter.actuation)
                        if local_setpoint_kind(setpoint.type_mask) != "acceleration_setpoint":
                            # The tracking law is the velocity loop now (PX4 runs none under acceleration
                            # setpoints): it cancels the modelled drag and the vehicle's estimated extra
                            # acceleration, as PX4's own velocity integrator would, so a velocity setpoint
                            # is reached (gain k and drag c alone reach k / (k + c) of it: 2/3 on PX4 SIH)
                            # and a zero one holds.
                            u_des = (u_des + self.predictor.model.drag_per_s * vs.velocity_ned
                                     - self.predictor.disturbance)
                    # Resting (not known to be in the air): no push-out off the surface it rests on.
                    resting = self.intake.landed_state != mavlink.MAV_LANDED_STATE_IN_AIR
                    if self.intake.estimator_resets != self._resets_seen:
                        # The estimate jumped: which side of each surface it was on is not known any more.
                        self._resets_seen = self.intake.estimator_resets
                        self.filter.forget_sides()
                    result = self.filter.filter(p, v, u_des, d, resting, margin)
            # The filter braking for "cannot stop before the barrier" is a decision, not an error.
            error = ""
            if result is not None and result.status == STATUS_OVER_BUDGET:
                error = FILTER_TOO_SLOW
            elif result is None or (result.status.startswith("braking") and "cannot stop" not in result.status):
                error = FILTER_FAILED
            inputs = SafetyInputs(inputs.filter_enabled, inputs.setpoint_age_s, inputs.odometry_age_s,
                                  inputs.map_ready, filter_error=error)
        transition = self.machine.step(inputs)
        state = self.machine.state
        if state in (SafetyState.IDLE, SafetyState.PASSTHROUGH):
            return Command(state, None, None, None, None, transition)
        if state.sends_brake:
            return Command(state, self._brake(now_s), None, demand, result, transition, v_lim)
        return Command(state, result.u, demand.accel_ned, demand, result, transition, v_lim)

    def _watch(self, t_state_s: float) -> None:
        """Hand the model watch the predictor's newest residual, if it took a sample in the air (on the ground, or
        not known to be off it, the vehicle does not follow the model: it rests on what it stands on)."""
        pr, watch = self.predictor, self.model_watch
        if watch is None or pr.samples == self._watched:
            return
        self._watched = pr.samples
        if self.intake.landed_state != mavlink.MAV_LANDED_STATE_IN_AIR:
            return
        sv = self.estimate_verdict.velocity_sigma_mps if self.estimate_verdict is not None else math.nan
        watch.observe(t_state_s, pr.residual, pr.residual_span_s, sv)

    def _brake(self, now_s: float) -> np.ndarray:
        """u = -k v scaled into the acceleration box.

        v is the newest velocity known, propagated from its time with the braking law itself
        (v(t) = v0 exp(-k t)) so that braking blind on stale odometry decays to a hold instead of
        repeating the same push (which would fly the vehicle backwards)."""
        vs, received_s = self.intake.latest
        if vs is None:
            return np.zeros(3)
        k = self.gains.brake_gain_per_s
        blind_s = max(0.0, now_s - received_s)
        v = vs.velocity_ned * math.exp(-k * blind_s)
        u = -k * v
        peak = float(np.abs(u).max())
        if peak > self.gains.accel_limit_mps2:
            u = u * (self.gains.accel_limit_mps2 / peak)
        return u
