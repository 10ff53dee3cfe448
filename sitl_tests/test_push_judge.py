"""The push flights' judge (sitl_tests.push_flights.judge) on synthetic flights whose answers are known."""

from __future__ import annotations

import math

import numpy as np

from sitl_tests.push_flights import CASES, HOLD, PilotLog, SentCommand, Trace, estimate_error, judge


def _hover_at(x_m: float, t_s: np.ndarray) -> Trace:
    """A vehicle still at (x_m, 0, -1.5) m NED."""
    p = np.tile([x_m, 0.0, -1.5], (len(t_s), 1))
    return Trace(t_s, p, np.zeros_like(p))


def test_the_estimate_error_is_the_largest_position_error_and_the_rms_velocity_error():
    t = np.arange(0.0, 10.0, 0.01)
    truth = Trace(t, np.stack([t, 0 * t, 0 * t - 1.5], axis=1), np.tile([1.0, 0.0, 0.0], (len(t), 1)))
    estimates = []
    for k, tk in enumerate(np.arange(2.0, 8.0, 0.05)):
        dp = np.array([0.03, 0.0, 0.04]) if k == 7 else np.array([0.01, 0.0, 0.0])
        dv = np.array([0.0, 0.1, 0.0]) if k % 2 else np.array([0.0, -0.1, 0.0])
        estimates.append((tk, np.array([tk, 0.0, -1.5]) + dp, np.array([1.0, 0.0, 0.0]) + dv))
    estimates.append((9.5, np.array([100.0, 0, 0]), np.zeros(3)))  # after the window: not counted
    worst_m, rms_mps = estimate_error(truth, estimates, 2.0, 8.0)
    assert math.isclose(worst_m, 0.05, rel_tol=1e-9)
    assert math.isclose(rms_mps, 0.1, rel_tol=1e-9)
    assert all(math.isnan(x) for x in estimate_error(truth, [], 2.0, 8.0))


def test_a_vehicle_held_off_the_wall_is_clear_and_settled_and_one_inside_it_is_not():
    case = CASES["wall_0"]  # the wall's face is at x = 3.0 m; the robot sphere's radius 0.25 m
    t = np.arange(0.0, 20.0, 0.01)
    pilot = PilotLog(t_takeoff=0.0, t_hover=1.0, t_push=2.0, t_end=19.0)
    pilot.estimates = [(tk, np.array([2.68, 0.0, -1.5]), np.zeros(3)) for tk in np.arange(2.0, 19.0, 0.1)]
    held = judge(case, _hover_at(2.68, t), pilot, [], robot_radius_m=0.25, epsilon_m=0.05)
    assert math.isclose(held.min_clearance_m, 0.07, abs_tol=1e-6)
    assert held.clear() and held.settled() and held.eps_used == 0.0
    assert math.isclose(held.estimate_error_max_m, 0.0, abs_tol=1e-12)
    touching = judge(case, _hover_at(2.77, t), pilot, [], robot_radius_m=0.25, epsilon_m=0.05)
    assert math.isclose(touching.min_clearance_m, -0.02, abs_tol=1e-6) and not touching.clear()
    assert math.isclose(touching.estimate_error_max_m, 0.09, abs_tol=1e-9)


def test_the_hold_speed_is_the_wander_on_the_axes_the_pilot_holds():
    case = CASES["wall_0"]  # pushes north: east and down are held
    t = np.arange(0.0, 20.0, 0.01)
    v = np.tile([0.0, 0.03, -0.01], (len(t), 1))
    p = np.array([2.68, 0.0, -1.5]) + t[:, None] * v
    pilot = PilotLog(t_takeoff=0.0, t_hover=1.0, t_push=2.0, t_end=19.0)
    result = judge(case, Trace(t, p, v), pilot, [], robot_radius_m=0.25, epsilon_m=0.05)
    assert math.isclose(result.hold_speed_mps, 0.03, rel_tol=1e-9)
    assert result.settle_speed_mps < 1e-12 and math.isnan(result.estimate_error_max_m)


def test_a_swing_at_the_wall_or_a_flipping_command_is_a_limit_cycle_and_a_held_vehicle_is_not():
    case = CASES["wall_0"]
    t = np.arange(0.0, 20.0, 0.01)
    pilot = PilotLog(t_takeoff=0.0, t_hover=1.0, t_push=2.0, t_end=19.0)
    steady = [SentCommand(tk, np.array([-0.3, 0.0, 0.0]), np.array([9.0, 0.0, 0.0]))
              for tk in np.arange(2.0, 19.0, 0.05)]
    held = judge(case, _hover_at(2.68, t), pilot, steady, robot_radius_m=0.25, epsilon_m=0.05)
    assert not held.oscillates(), held.line()
    # +-8 cm at 0.5 Hz: +-0.25 m/s, 0.23 m/s averaged over 0.5 s.
    w = 2 * np.pi * 0.5
    p = np.tile([2.6, 0.0, -1.5], (len(t), 1))
    p[:, 0] += 0.08 * np.sin(w * t)
    v = np.zeros_like(p)
    v[:, 0] = 0.08 * w * np.cos(w * t)
    swinging = judge(case, Trace(t, p, v), pilot, steady, robot_radius_m=0.25, epsilon_m=0.05)
    assert swinging.settle_speed_mps > 0.2 and swinging.oscillates(), swinging.line()
    # Still, but the command along the push swings between +-2 m/s^2 twice a second.
    flipping = [SentCommand(tk, np.array([2.0 if int(tk * 4) % 2 else -2.0, 0.0, 0.0]), np.array([9.0, 0.0, 0.0]))
                for tk in np.arange(2.0, 19.0, 0.05)]
    flips = judge(case, _hover_at(2.68, t), pilot, flipping, robot_radius_m=0.25, epsilon_m=0.05)
    assert flips.sign_changes_per_s > 1.5 and flips.oscillates(), flips.line()


def test_brakes_over_the_filter_time_budget_are_counted_apart_from_the_control_law_flips():
    """A starved host: every 20th step braked undecided (u = -2 m/s^2 along the push). Those are reported and
    not counted as flips; the same commands from the control law are."""
    case = CASES["wall_0"]
    t = np.arange(0.0, 20.0, 0.01)
    pilot = PilotLog(t_takeoff=0.0, t_hover=1.0, t_push=2.0, t_end=19.0)
    times = np.arange(2.0, 19.0, 0.05)
    brake = [k % 20 == 10 for k in range(len(times))]
    u = [np.array([-2.0 if b else 1.5, 0.0, 0.0]) for b in brake]
    starved = [SentCommand(tk, uk, np.array([9.0, 0.0, 0.0]), b) for tk, uk, b in zip(times, u, brake)]
    result = judge(case, _hover_at(2.68, t), pilot, starved, robot_radius_m=0.25, epsilon_m=0.05)
    assert result.over_budget_brakes == sum(brake) == 17 and result.sign_changes_per_s == 0.0, result.line()
    assert not result.oscillates() and "17 brakes over the filter's time budget" in result.line()
    law = [c._replace(over_budget=False) for c in starved]
    same = judge(case, _hover_at(2.68, t), pilot, law, robot_radius_m=0.25, epsilon_m=0.05)
    assert same.over_budget_brakes == 0 and math.isclose(same.sign_changes_per_s, 2 * 17 / 17.0), same.line()
    assert same.oscillates(), same.line()


def test_in_a_tlog_the_brakes_after_a_too_slow_text_are_marked_and_nothing_else(tmp_path):
    """A tlog as the daemon writes it (companion.link.tlog): its setpoints (191), its safety-state texts, another
    STATUSTEXT of its own, and a ground station's setpoint, which is not the daemon's."""
    from pymavlink.dialects.v20 import common as mavlink

    from companion.control import telemetry
    from companion.control.safety_state import FILTER_TOO_SLOW, SafetyState, Transition
    from companion.link.tlog import TlogWriter
    from sitl_tests.push_flights import commands_in_tlog

    daemon, gcs = mavlink.MAVLink(None, srcSystem=1, srcComponent=191), mavlink.MAVLink(None, srcSystem=255,
                                                                                          srcComponent=190)

    def setpoint(ax):
        return mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, ax, 0, 0, 0, 0)

    def state(new, reason):
        return telemetry.transition_text(Transition(SafetyState.FILTERING, new, reason))

    sequence = [(daemon, setpoint(1.0)),
                (daemon, state(SafetyState.DEGRADED, f"filter {FILTER_TOO_SLOW}: braking")),
                (daemon, setpoint(-2.0)), (gcs, setpoint(9.0)),
                (daemon, telemetry.statustext("SafeSplat refused x", 4)), (daemon, setpoint(-1.5)),
                (daemon, state(SafetyState.FILTERING, "filtering setpoints")), (daemon, setpoint(1.0)),
                (daemon, state(SafetyState.DEGRADED, "filter could not decide: braking")), (daemon, setpoint(-3.0))]
    path = tmp_path / "daemon.tlog"
    w = TlogWriter(path)
    for k, (mav, msg) in enumerate(sequence):
        w.write(msg.pack(mav), t_unix_s=1.7e9 + 0.01 * k)
    w.close()
    got = commands_in_tlog(path)
    assert [c.u_ned[0] for c in got] == [1.0, -2.0, -1.5, 1.0, -3.0]
    assert [c.over_budget for c in got] == [False, True, True, False, False]
    assert all(np.diff([c.t_s for c in got]) > 0)


def test_the_estimate_clearance_and_settle_floor_come_from_the_estimates_the_pilot_received():
    """A truth that swings 0.2 m/s along the wall's normal about an estimate held still at the barrier: the floor
    is the 0.5 s average of the position error's rate, that swing (the truth cannot be steadier than its
    estimate's error lets it be); the estimate's own clearance is measured about the estimated position, here
    0.05 m nearer the wall than the truth."""
    case = CASES["wall_0"]  # the wall's face at x = 3.0 m
    t = np.arange(0.0, 20.0, 0.01)
    swing = 0.2 * np.sign(np.sin(2 * np.pi * t / 4.0))  # +-0.2 m/s, 2 s each way
    p = np.stack([2.5 + np.cumsum(swing) * 0.01, 0 * t, 0 * t - 1.5], axis=1)
    v = np.stack([swing, 0 * t, 0 * t], axis=1)
    pilot = PilotLog(t_takeoff=0.0, t_hover=1.0, t_push=2.0, t_end=19.0)
    pilot.estimates = [(tk, np.array([2.70, 0.0, -1.5]), np.zeros(3)) for tk in np.arange(1.0, 19.0, 0.02)]
    result = judge(case, Trace(t, p, v), pilot, [], robot_radius_m=0.25, epsilon_m=0.05)
    assert math.isclose(result.estimate_min_clearance_m, 0.05, abs_tol=1e-6)
    assert result.clear_on_the_estimate()
    assert math.isclose(result.estimate_settle_floor_mps, 0.2, rel_tol=1e-3)
    # The same truth with an estimate that follows it exactly leaves no floor.
    pilot.estimates = [(tk, p[int(round(tk * 100))], v[int(round(tk * 100))]) for tk in np.arange(1.0, 19.0, 0.02)]
    exact = judge(case, Trace(t, p, v), pilot, [], robot_radius_m=0.25, epsilon_m=0.05)
    assert exact.estimate_settle_floor_mps < 0.02
    # An estimate inside the robot sphere's reach of the wall is not clear on the estimate.
    pilot.estimates = [(tk, np.array([2.80, 0.0, -1.5]), np.zeros(3)) for tk in np.arange(1.0, 19.0, 0.02)]
    assert not judge(case, Trace(t, p, v), pilot, [], robot_radius_m=0.25, epsilon_m=0.05).clear_on_the_estimate()


def _swinging(case_name: str, speed_mps: float, axis: int, centre_ned) -> tuple:
    """A truth swinging +-speed_mps along `axis` about centre_ned (2 s each way), 20 s, and the pilot's log."""
    t = np.arange(0.0, 20.0, 0.01)
    swing = speed_mps * np.sign(np.sin(2 * np.pi * t / 4.0))
    v = np.zeros((len(t), 3))
    v[:, axis] = swing
    p = np.asarray(centre_ned, float) + np.cumsum(v, axis=0) * 0.01
    return judge(CASES.get(case_name, HOLD), Trace(t, p, v), PilotLog(t_takeoff=0.0, t_hover=1.0, t_push=2.0,
                                                                       t_end=19.0), [], robot_radius_m=0.25,
                 epsilon_m=0.05)


def test_settling_is_judged_against_the_same_pilots_hold_along_the_obstacles_normal():
    """SPEC section 8: <= max(5 cm/s, 1.5 x the hold speed along the normal). A hold flight that wanders 0.2 m/s
    north and not at all down: a wall to the north may see 0.3 m/s, not more; the ceiling only 5 cm/s."""
    hold = _swinging("hold", 0.2, 0, (0.0, 0.0, -1.5))
    assert math.isclose(hold.speed_along_mps((1.0, 0.0, 0.0)), 0.2, rel_tol=1e-3)
    assert math.isclose(hold.speed_along_mps((1.0, 1.0, 0.0)), 0.2 / math.sqrt(2), rel_tol=1e-3)
    assert hold.speed_along_mps((0.0, 0.0, 1.0)) < 1e-12
    wall = _swinging("wall_0", 0.28, 0, (2.5, 0.0, -1.5))  # the wall's face at x = 3 m: normal -x
    assert np.allclose(wall.normal_ned, (-1.0, 0.0, 0.0)) and wall.settled_against_hold(hold)
    assert not _swinging("wall_0", 0.32, 0, (2.5, 0.0, -1.5)).settled_against_hold(hold)
    ceiling = _swinging("ceiling", 0.06, 2, (0.0, 0.0, -2.2))
    assert abs(ceiling.normal_ned[2]) > 0.99 and not ceiling.settled_against_hold(hold)
    assert _swinging("ceiling", 0.04, 2, (0.0, 0.0, -2.2)).settled_against_hold(hold)
