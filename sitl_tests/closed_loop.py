"""The daemon's control path and a simulated vehicle in one deterministic loop, faster than real time.

`fly_case(case, profile)` flies a push case (sitl_tests.push_flights) with no sockets and no wall clock:
the vehicle's dynamics (sitl_tests.dynamics, any profile) step at their physics rate; the state reaches
the daemon's `ControlCore` as ODOMETRY at `odometry_hz` with `odometry_latency_s` of age and the errors of
an estimator's output (`estimate`: by default what PX4's EKF2 got wrong with the harness's VIO,
px4_telemetry.PX4_SIH_ESTIMATE_ERROR, correlated over tenths of a second); the pilot's
law (`push_flights.pilot_accel`, from the odometry) sends acceleration setpoints at 20 Hz; the control
core's safety tick runs at `tick_hz`; each command reaches the vehicle the next physics step. It uses the
filter, the control core and the daemon's configuration as `safer-splat run` does, and judges the flight
on the ground truth with `push_flights.judge`. A 30 s push takes a few seconds, so the push cases can be
swept over filter settings and vehicle profiles (`python -m sitl_tests.closed_loop`).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.config import DaemonConfig, config_from_dict
from companion.control.core import ControlCore, ControlGains, state_predictor
from companion.control.safety_state import SafetyStateMachine
from companion.control.setpoints import ACCEL_ONLY_MASK
from companion.control.state_intake import StateIntake
from filter import SafetyFilter

from .dynamics import Dynamics, profile
from .px4_telemetry import PX4_SIH_ESTIMATE_ERROR, EstimateError, GaussMarkov
from .push_flights import (ALTITUDE_M, CASES, CLIMB_MPS, HOVER_S, PILOT_RATE_HZ, PUSH_S, PilotLog, PushCase,
                           PushResult, SentCommand, Trace, judge, pilot_accel)

_NAN21 = [math.nan] * 21


@dataclass(frozen=True)
class LoopTiming:
    """Rates (Hz), the odometry's age (s) and its error."""

    odometry_hz: float = 50.0
    odometry_latency_s: float = 0.012
    estimate: EstimateError = PX4_SIH_ESTIMATE_ERROR
    tick_hz: float = 50.0


def _odometry(p, v):
    return mavlink.MAVLink_odometry_message(0, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, *map(float, p),
                                            [1.0, 0.0, 0.0, 0.0], *map(float, v), 0.0, 0.0, 0.0, _NAN21, _NAN21, 0,
                                            mavlink.MAV_ESTIMATOR_TYPE_VIO, 100)


def _setpoint(a):
    return mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, ACCEL_ONLY_MASK,
                                                                   0, 0, 0, 0, 0, 0, *map(float, a), 0, 0)


def control_core(cfg: DaemonConfig, case: PushCase) -> ControlCore:
    """The daemon's control core for `cfg` against the case's map (as companion.daemon builds it)."""
    c = cfg.control
    core = ControlCore(SafetyFilter(case.map(), cfg.filter),
                       SafetyStateMachine(c.setpoint_timeout_s, c.odometry_timeout_s, max(c.brake_hover_s, 1e-3)),
                       StateIntake(),
                       ControlGains(c.velocity_tracking_gain_per_s, c.position_tracking_gain_per_s, c.brake_gain_per_s,
                                    cfg.filter.accel_limit_mps2),
                       predictor=state_predictor(c), odometry_latency_s=c.odometry_latency_s)
    core.map_ready = True
    return core


def fly_case(case: PushCase, profile_name: str = "px4_sih", seed: int = 0, push_s: float = PUSH_S,
             timing: LoopTiming = LoopTiming(), **config_overrides) -> tuple[PushResult, dict]:
    """One push flight (module docstring). Returns the result and the traces: truth (t, p, v), commands
    (SentCommand), the filter's status per tick."""
    cfg = config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14540"},
                            "ground_stations": [{"name": "pilot", "url": "udpin:127.0.0.1:14550"}],
                            "map": {"source": "none"}, **config_overrides})
    core = control_core(cfg, case)
    dyn = Dynamics(profile(profile_name, seed=seed))
    rng = np.random.default_rng(seed + 1000)
    e = timing.estimate
    position_error = GaussMarkov(e.position_m, e.position_correlation_s, rng)
    velocity_error = GaussMarkov(e.velocity_mps, e.velocity_correlation_s, rng)
    dt = dyn.config.dt_s
    odo_every = max(1, round(1.0 / (timing.odometry_hz * dt)))
    tick_every = max(1, round(1.0 / (timing.tick_hz * dt)))
    pilot_every = max(1, round(1.0 / (PILOT_RATE_HZ * dt)))
    lag_steps = round(timing.odometry_latency_s / dt)
    history: list[tuple[np.ndarray, np.ndarray]] = []
    est = {"p": dyn.state.p_ned.copy(), "v": np.zeros(3)}
    u = np.zeros(3)
    log = PilotLog(t_takeoff=0.0)
    hover = np.array([0.0, 0.0, -ALTITUDE_M])
    phase, phase_t = "climb", 0.0
    t_s, truth, commands, statuses = [], [], [], []
    all_axes = np.ones(3, bool)
    across = np.abs(case.direction) < 1e-9
    n_steps = int(round((25.0 + HOVER_S + push_s) / dt))
    for k in range(n_steps):
        t = k * dt
        history.append((dyn.state.p_ned.copy(), dyn.state.v_ned.copy()))
        if k % odo_every == 0 and len(history) > lag_steps:
            p_old, v_old = history[-1 - lag_steps]
            est["p"] = p_old + position_error.at(t)
            est["v"] = v_old + velocity_error.at(t)
            log.estimates.append((t, est["p"], est["v"]))
            core.intake.update(_odometry(est["p"], est["v"]), t)
            # PX4's land detector, as EXTENDED_SYS_STATE tells the daemon.
            core.intake.landed_state = (mavlink.MAV_LANDED_STATE_IN_AIR if dyn.state.p_ned[2] < -0.05
                                        else mavlink.MAV_LANDED_STATE_ON_GROUND)
        if k % pilot_every == 0:
            if phase == "climb" and (est["p"][2] <= hover[2] + 0.1 or t > 20.0):
                phase, phase_t, log.t_hover = "hover", t, t
            elif phase == "hover" and t - phase_t > HOVER_S:
                phase, phase_t, log.t_push = "push", t, t
            elif phase == "push" and t - phase_t > push_s:
                log.t_end = t
                break
            if phase == "push":
                a = pilot_accel(est["p"], est["v"], hover, case.demand_mps * case.direction, across)
            else:
                a = pilot_accel(est["p"], est["v"], hover, np.zeros(3), all_axes, CLIMB_MPS)
            cmd, _ = core.on_setpoint(_setpoint(a), t)
            if cmd is not None and cmd.u_ned is not None:
                u = cmd.u_ned
                core.sent(t, u)
        if k % tick_every == 0:
            cmd = core.tick(t)
            core.sent(t, cmd.u_ned)
            if cmd.u_ned is not None:
                u = cmd.u_ned
                if (sent := SentCommand.of(t, cmd)) is not None:
                    commands.append(sent)
                statuses.append((t, cmd.result.status if cmd.result is not None else cmd.state.value))
        dyn.step(u, 0.0, True)
        t_s.append(t)
        truth.append((dyn.state.p_ned.copy(), dyn.state.v_ned.copy()))
    if not math.isfinite(log.t_end):
        log.t_end = t_s[-1]
    trace = Trace(np.array(t_s), np.array([p for p, _ in truth]), np.array([v for _, v in truth]))
    f = cfg.filter
    result = judge(case, trace, log, commands, f.robot_radius_m, f.epsilon_m)
    result = PushResult(**{**result.__dict__, "vehicle": f"closed loop ({profile_name})"})
    return result, {"trace": trace, "commands": commands, "statuses": statuses, "pilot": log}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated push cases")
    p.add_argument("--profile", default="px4_sih")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--push-s", type=float, default=PUSH_S)
    args = p.parse_args(argv)
    for name in args.cases.split(","):
        for seed in range(args.seeds):
            result, _ = fly_case(CASES[name], args.profile, seed=seed, push_s=args.push_s)
            print(f"seed {seed}: {result.line()}  safe={result.safe()}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
