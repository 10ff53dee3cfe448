"""State intake and the control core, without sockets (injected clock)."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.control.core import ControlCore, ControlGains
from companion.control.safety_state import SafetyState, SafetyStateMachine
from companion.control.setpoints import ACCEL_ONLY_MASK
from companion.control.state_intake import StateIntake, euler_to_quat_wxyz
from filter import STATUS_OVER_BUDGET, FilterConfig, FilterResult, SafetyFilter

from .maps import combine, wall

NAN = float("nan")
YAW90 = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]


def odometry(p, v, q=(1, 0, 0, 0), frame=mavlink.MAV_FRAME_LOCAL_NED, child=mavlink.MAV_FRAME_LOCAL_NED):
    return mavlink.MAVLink_odometry_message(0, frame, child, *p, list(q), *v, 0, 0, 0, [NAN] * 21, [NAN] * 21, 0,
                                            mavlink.MAV_ESTIMATOR_TYPE_VIO, 0)


def accel(a):
    return mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED,
                                                                   ACCEL_ONLY_MASK, 0, 0, 0, 0, 0, 0, *a, 0, 0)


def test_odometry_velocity_frames():
    intake = StateIntake()
    assert intake.update(odometry((1, 2, -1), (1.0, 0, 0)), 0.0)
    np.testing.assert_allclose(intake.state.velocity_ned, [1, 0, 0])
    assert intake.update(odometry((1, 2, -1), (1.0, 0, 0), q=YAW90, child=mavlink.MAV_FRAME_BODY_FRD), 0.1)
    np.testing.assert_allclose(intake.state.velocity_ned, [0, 1, 0], atol=1e-12)  # body forward = east
    assert intake.source == "odometry"


@pytest.mark.parametrize(
    "msg, reason",
    [
        (odometry((NAN, 0, 0), (0, 0, 0)), "odometry_non_finite"),
        (odometry((0, 0, 0), (0, 0, 0), q=(0, 0, 0, 0)), "odometry_zero_quaternion"),
        (odometry((0, 0, 0), (0, 0, 0), frame=mavlink.MAV_FRAME_GLOBAL), "odometry_frame_0"),
        (odometry((3.4e38, 0, 0), (0, 0, 0)), "odometry_implausible"),  # finite, and a broken estimate
        (odometry((0, 0, -1e4 - 1), (0, 0, 0)), "odometry_implausible"),
        (odometry((0, 0, 0), (0, 3.4e38, 0)), "odometry_implausible"),
        (odometry((0, 0, 0), (50.0, 40.0, 0)), "odometry_implausible"),  # 64 m/s
    ],
)
def test_bad_odometry_is_rejected_and_counted(msg, reason):
    intake = StateIntake()
    assert not intake.update(msg, 0.0)
    assert intake.state is None and intake.rejected == {reason: 1}


def test_implausible_local_position_is_rejected_like_a_non_finite_one():
    intake = StateIntake()
    intake.update(mavlink.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0, 0, 0), 0.0)
    assert not intake.update(mavlink.MAVLink_local_position_ned_message(0, 1, 2, -1, 0, 3e38, 0), 0.0)
    assert intake.state is None and intake.rejected == {"local_position_implausible": 1}
    assert intake.update(mavlink.MAVLink_local_position_ned_message(0, 9999, 2, -1, 0, 59.0, 0), 0.1)  # at the bounds


def test_local_position_and_attitude_are_the_fallback_only():
    intake = StateIntake(prefer_odometry_s=0.5)
    intake.update(mavlink.MAVLink_attitude_message(0, 0.0, 0.0, math.pi / 2, 0, 0, 0), 0.0)
    assert intake.update(mavlink.MAVLink_local_position_ned_message(0, 1, 2, -1, 0.5, 0, 0), 0.0)
    np.testing.assert_allclose(intake.state.quat_wxyz, YAW90, atol=1e-12)
    intake.update(odometry((5, 5, -1), (0, 0, 0)), 1.0)
    assert not intake.update(mavlink.MAVLink_local_position_ned_message(0, 9, 9, -1, 0, 0, 0), 1.2)
    assert intake.state.position_ned[0] == 5.0


def test_euler_to_quaternion_matches_a_rotation_about_each_axis():
    np.testing.assert_allclose(euler_to_quat_wxyz(0.3, 0, 0), [math.cos(0.15), math.sin(0.15), 0, 0])
    np.testing.assert_allclose(euler_to_quat_wxyz(0, 0.3, 0), [math.cos(0.15), 0, math.sin(0.15), 0])


GAINS = ControlGains(velocity_tracking_gain_per_s=2.0, position_tracking_gain_per_s=1.0, brake_gain_per_s=2.0,
                     accel_limit_mps2=5.0)


def _core(emap=None):
    emap = emap if emap is not None else combine(wall(2.0, (-1, 1), (-2, 0)))
    core = ControlCore(SafetyFilter(emap, FilterConfig()), SafetyStateMachine(0.5, 0.2, 1.5), StateIntake(), GAINS)
    core.map_ready = True
    return core


def _daemon_config(vehicle_port: int):
    """A daemon's config: the vehicle on udpin vehicle_port, one ground station "gcs" on the port below it."""
    from companion.config import config_from_dict

    return config_from_dict({"vehicle": {"url": f"udpin:127.0.0.1:{vehicle_port}"},
                             "ground_stations": [{"name": "gcs", "url": f"udpin:127.0.0.1:{vehicle_port - 1}"}]})


def _daemon_at_a_wall(vehicle_port: int):
    """A daemon (not started) with a wall 2 m north in its map, and the list its own messages go to instead of
    the links: (message, endpoint name)."""
    from companion.daemon import Daemon

    daemon = Daemon(_daemon_config(vehicle_port), combine(wall(2.0, (-1, 1), (-2, 0))))
    daemon.core.map_ready = True
    sent = []
    daemon._send_own = lambda msg, name: sent.append((msg, name))
    return daemon, sent


def test_far_from_obstacles_the_setpoint_goes_out_unchanged():
    core = _core()
    core.intake.update(odometry((-3, 0, -1), (0.5, 0, 0)), 0.0)
    cmd, why = core.on_setpoint(accel((0.3, -0.2, 0.1)), 0.0)
    assert why == "" and cmd.state is SafetyState.FILTERING
    assert cmd.u_ned.tobytes() == np.array([0.3, -0.2, 0.1]).tobytes()
    assert cmd.transition.new is SafetyState.FILTERING


def test_command_at_a_wall_is_filtered():
    core = _core()
    core.intake.update(odometry((1.3, 0, -1), (1.5, 0, 0)), 0.0)
    cmd, _ = core.on_setpoint(accel((3.0, 0, 0)), 0.0)
    assert cmd.result.modified and cmd.u_ned[0] < 0


def test_stale_odometry_no_map_and_stream_loss_brake_and_then_go_silent():
    core = _core()
    core.intake.update(odometry((0, 0, -1), (1.0, 0, 0)), 0.0)
    core.on_setpoint(accel((1.0, 0, 0)), 0.0)
    cmd = core.tick(0.3)  # odometry 0.3 s old > 0.2 s: brake, with v propagated by the braking law
    assert cmd.state is SafetyState.DEGRADED and cmd.u_ned[0] == pytest.approx(-2.0 * math.exp(-2.0 * 0.3))
    core.intake.update(odometry((0, 0, -1), (1.0, 0, 0)), 0.3)
    core.map_ready = False
    assert core.tick(0.35).state is SafetyState.DEGRADED
    core.map_ready = True
    assert core.tick(0.4).state is SafetyState.FILTERING
    core.intake.update(odometry((0, 0, -1), (1.0, 0, 0)), 0.9)
    cmd = core.tick(0.9)  # last setpoint 0.9 s ago > 0.5 s
    assert cmd.state is SafetyState.BRAKING and cmd.u_ned[0] < 0
    core.intake.update(odometry((0, 0, -1), (0.0, 0, 0)), 2.1)
    cmd = core.tick(2.1)
    assert cmd.state is SafetyState.IDLE and cmd.u_ned is None


def test_braking_blind_decays_to_a_hold_then_goes_silent():
    core = _core()
    core.intake.update(odometry((0, 0, -1), (1.0, 0, 0)), 0.0)
    core.on_setpoint(accel((1.0, 0, 0)), 0.0)
    v, u_seen, t = 1.0, [], 0.22
    while t < 1.7:  # stream fresh, odometry stale: degraded; integrate what the vehicle is told
        core.on_setpoint(accel((1.0, 0, 0)), t)
        u = core.tick(t).u_ned
        u_seen.append(u[0])
        v += u[0] * 0.02
        t += 0.02
    assert all(x < 0 for x in u_seen) and abs(u_seen[-1]) < 0.2 * abs(u_seen[0])
    assert v > -0.05  # it stopped; it was not flown backwards
    core.on_setpoint(accel((1.0, 0, 0)), 1.8)
    cmd = core.tick(1.8)  # odometry 1.8 s old: beyond timeout + window
    assert cmd.state is SafetyState.IDLE and cmd.u_ned is None


def test_filter_error_degrades_to_braking_and_never_passes_the_command(monkeypatch):
    core = _core()
    core.intake.update(odometry((0, 0, -1), (1.0, 0, 0)), 0.0)

    def broken(p, v, u, d=None, resting=True, margin=0.0):
        return FilterResult(np.zeros(3), True, NAN, 0, 0, "braking: filter error RuntimeError: injected")

    monkeypatch.setattr(core.filter, "filter", broken)
    cmd, _ = core.on_setpoint(accel((4.0, 0, 0)), 0.0)
    assert cmd.state is SafetyState.DEGRADED and "filter could not decide" in cmd.transition.reason
    assert cmd.u_ned[0] == pytest.approx(-2.0)  # -k v, not the 4 m/s^2 asked for


def test_a_filter_over_its_time_budget_degrades_to_braking_and_says_it_was_too_slow(monkeypatch):
    core = _core()
    core.intake.update(odometry((0, 0, -1), (1.0, 0, 0)), 0.0)
    monkeypatch.setattr(core.filter, "filter", lambda p, v, u, d=None, resting=True, margin=0.0: core.filter.brake(
        v, STATUS_OVER_BUDGET))
    cmd, _ = core.on_setpoint(accel((4.0, 0, 0)), 0.0)
    assert cmd.state is SafetyState.DEGRADED and cmd.transition.reason == "filter too slow: braking"
    assert cmd.u_ned[0] == pytest.approx(-2.0)
    monkeypatch.undo()
    cmd = core.tick(0.02)  # the next step decides: filtering again
    assert cmd.state is SafetyState.FILTERING and cmd.transition.reason == "filtering setpoints"


def test_velocity_setpoint_is_reconverted_with_the_newest_state_every_tick():
    core = _core()
    core.intake.update(odometry((-3, 0, -1), (0.0, 0, 0)), 0.0)
    mask = 0b1101_1100_0111  # velocity only
    msg = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                                 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0)
    first, _ = core.on_setpoint(msg, 0.0)
    np.testing.assert_allclose(first.u_ned, [2.0, 0, 0])
    core.intake.update(odometry((-3, 0, -1), (0.8, 0, 0)), 0.02)
    np.testing.assert_allclose(core.tick(0.02).u_ned, [0.4, 0, 0])


def test_slow_setpoint_stream_cannot_carry_the_vehicle_through_a_wall():
    # Setpoints at 2 Hz pushing at a wall, safety tick at 50 Hz, double integrator.
    core = ControlCore(SafetyFilter(combine(wall(2.0, (-1.5, 1.5), (-2.5, 0.0))), FilterConfig()),
                       SafetyStateMachine(0.6, 0.2, 1.5), StateIntake(), GAINS)
    core.map_ready = True
    p, v, dt, min_gap = np.array([-1.0, 0.0, -1.0]), np.zeros(3), 0.02, np.inf
    for k in range(400):
        t = k * dt
        core.intake.update(odometry(p, v), t)
        cmd = core.on_setpoint(accel((3.0, 0, 0)), t)[0] if k % 25 == 0 else core.tick(t)
        u = cmd.u_ned if cmd.u_ned is not None else np.zeros(3)
        p, v = p + v * dt + 0.5 * u * dt * dt, v + u * dt
        min_gap = min(min_gap, 2.0 - p[0])
    assert min_gap >= 0.3 - 0.01  # robot radius + eps, less a zero-order-hold allowance


def test_daemon_counter_snapshot_has_every_link_and_stage():
    from companion.config import config_from_dict
    from companion.daemon import Daemon

    cfg = config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14998"},
                            "ground_stations": [{"name": "a", "url": "udpin:127.0.0.1:14997"},
                                                {"name": "b", "url": "udpout:127.0.0.1:14996"}]})
    snap = Daemon(cfg, None).counters_snapshot()
    assert set(snap["links"]) == {"vehicle", "a", "b"}
    assert {"rx_msgs", "rx_bytes", "crc_errors", "seq_gaps", "drops"} <= set(snap["links"]["a"])
    assert "forwarded" in snap["relay"] and "setpoints_filtered" in snap["daemon"]


def test_a_frame_that_does_not_decode_is_dropped_unless_the_table_relays_its_id_undecoded(monkeypatch):
    from companion.daemon import Daemon
    from companion.link.frames import FrameSplitter

    cfg = _daemon_config(14995)
    daemon = Daemon(cfg, None)
    mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    frame = FrameSplitter().feed(accel((3.0, 0, 0)).pack(mav), final=True)[0]
    hb = FrameSplitter().feed(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav), final=True)[0]

    class Broken:
        def decode(self, raw):
            raise mavlink.MAVError("payload does not decode")

    monkeypatch.setattr("companion.link.frames._decoder", lambda dialect: Broken())
    assert frame.message() is None and hb.message() is None
    assert daemon._intercept(frame, "gcs") is True
    assert daemon._intercept(hb, "gcs") is True  # fail closed: what does not decode is not relayed
    assert daemon.counters.refused == {"undecodable": 2}
    # REQUEST_EVENT (412) is outside the daemon's dialect: relayed by its id, undecoded.
    event = bytearray(hb.raw)
    event[7:10] = (412).to_bytes(3, "little")
    assert daemon._intercept(FrameSplitter().feed(bytes(event), final=True)[0], "gcs") is False


def test_status_file_round_trip_through_safer_splat_status(tmp_path, capsys):
    from companion.cli import main
    from companion.daemon import Daemon
    from companion.service.status_file import write_status

    cfg = _daemon_config(14993)
    path = tmp_path / "status.json"
    write_status(str(path), {"state": "idle", **Daemon(cfg, None).counters_snapshot()})
    assert main(["status", str(path)]) == 0
    out = capsys.readouterr().out
    assert "state idle" in out and "vehicle" in out and "gcs" in out and "crc_errors" in out
    path.write_text("{broken")
    assert main(["status", str(path)]) == 2
    assert "not a daemon status file" in capsys.readouterr().err


def test_only_the_autopilot_gives_the_vehicle_state():
    """PX4 forwards a VIO's own ODOMETRY (another component, another frame) on the companion's link:
    the daemon must not take it, nor any other component's, as the vehicle's state."""
    from companion.daemon import VEHICLE, Daemon
    from companion.link.frames import FrameSplitter

    cfg = _daemon_config(14991)
    daemon = Daemon(cfg, None)

    def frame_from(compid, msg):
        return FrameSplitter().feed(msg.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=compid)), final=True)[0]

    vio = mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
    assert daemon._intercept(frame_from(vio, odometry((0, 0, 487.7), (2.0, 0, 0))), VEHICLE) is False  # relayed
    assert daemon.intake.state is None and daemon.counters.state_messages == 0
    assert daemon._intercept(frame_from(1, odometry((1, 2, -1.5), (0.5, 0, 0))), VEHICLE) is False
    assert daemon.counters.state_messages == 1
    assert np.allclose(daemon.intake.state.position_ned, (1, 2, -1.5))
    daemon._intercept(frame_from(vio, odometry((0, 0, 487.7), (2.0, 0, 0))), VEHICLE)
    daemon._intercept(frame_from(200, mavlink.MAVLink_local_position_ned_message(0, 9, 9, 9, 0, 0, 0)), VEHICLE)
    assert np.allclose(daemon.intake.state.position_ned, (1, 2, -1.5)) and daemon.counters.state_messages == 1
    daemon._intercept(frame_from(vio, mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3)), VEHICLE)
    assert not daemon.vehicle_seen.is_set()  # a VIO's heartbeat is not the vehicle's


def test_a_setpoint_that_waited_longer_than_its_timeout_is_dropped_never_executed():
    """A frame as old as its timeout when the daemon takes it (a stalled loop, a backlog) would execute an
    old demand as if it were fresh: it is dropped and counted; a fresh one is stored for the decision."""
    import asyncio

    from companion.daemon import Daemon
    from companion.link.frames import FrameSplitter

    cfg = _daemon_config(14989)
    daemon = Daemon(cfg, None)
    raw = accel((3.0, 0, 0)).pack(mavlink.MAVLink(None, srcSystem=245, srcComponent=190))

    async def go():
        old = FrameSplitter().feed(raw, final=True)[0]
        old.received_s = daemon.clock() - 1.0  # setpoint_timeout_s is 0.5
        assert daemon._intercept(old, "gcs") is True  # taken: it goes nowhere
        assert daemon.counters.stale_setpoints == 1 and daemon.core._latest_setpoint[0] is None
        fresh = FrameSplitter().feed(raw, final=True)[0]
        assert daemon._intercept(fresh, "gcs") is True
        assert daemon.counters.stale_setpoints == 1 and daemon.core._latest_setpoint[0] is not None
        assert daemon._settle("gcs") is not None  # the GCS's next frame waits for this setpoint's decision

    asyncio.run(go())


def test_a_velocity_setpoint_cancels_the_vehicles_estimated_extra_acceleration():
    """The tracking law is the velocity loop under acceleration setpoints: with the predictor's estimate d
    of the vehicle's bias, u = k (v_sp - v) - d, so a zero velocity setpoint holds; an acceleration setpoint
    is the pilot's own and passes as sent."""
    from filter.actuation import ActuationModel, StatePredictor

    predictor = StatePredictor(ActuationModel(0.08, 0.18, 0.0, 1.0))
    core = ControlCore(SafetyFilter(combine(wall(20.0, (-1, 1), (-2, 0))), FilterConfig()),
                       SafetyStateMachine(0.5, 0.2, 1.5), StateIntake(), GAINS, predictor=predictor)
    core.map_ready = True
    core.intake.update(odometry((0, 0, -1), (0.0, 0, 0)), 0.0)
    predictor.disturbance = np.array([0.0, 0.0, -0.4])  # it climbs 0.4 m/s^2 on a zero command
    mask = 0b1101_1100_0111  # velocity only
    hover = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                                   0, 0, 0, 0.0, 0, 0, 0, 0, 0, 0, 0)
    cmd, _ = core.on_setpoint(hover, 0.0)
    np.testing.assert_allclose(cmd.u_ned, [0.0, 0.0, 0.4], atol=1e-9)
    np.testing.assert_allclose(cmd.u_des_ned, [0.0, 0.0, 0.0])  # the pilot's demand, as reported
    cmd, _ = core.on_setpoint(accel((0.0, 0.0, 0.0)), 0.02)
    np.testing.assert_allclose(cmd.u_ned, [0.0, 0.0, 0.0])


def test_a_velocity_setpoint_is_reached_on_a_vehicle_with_drag():
    """Closed loop with the vehicle the model describes (dv/dt = u - c v, c = 1 /s): the tracking law
    cancels the drag, so 1.5 m/s is reached; k (v_sp - v) alone would level off at k / (k + c) of it."""
    from filter.actuation import ActuationModel, StatePredictor

    drag = 1.0
    core = ControlCore(SafetyFilter(combine(wall(50.0, (-1, 1), (-2, 0))), FilterConfig()),
                       SafetyStateMachine(0.5, 0.2, 1.5), StateIntake(),
                       GAINS, predictor=StatePredictor(ActuationModel(0.0, 0.0, 0.0, drag)))
    core.map_ready = True
    mask = 0b1101_1100_0111  # velocity only
    forward = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                                     0, 0, 0, 1.5, 0, 0, 0, 0, 0, 0, 0)
    p, v, dt = np.array([0.0, 0.0, -1.0]), np.zeros(3), 0.005
    for k in range(1200):  # 6 s, the setpoint at 20 Hz, the vehicle integrated finely
        t = k * dt
        core.intake.update(odometry(tuple(p), tuple(v)), t)
        if k % 10 == 0:
            cmd, _ = core.on_setpoint(forward, t)
            core.sent(t, cmd.u_ned)
        p, v = p + v * dt, v + (cmd.u_ned - drag * v) * dt
    assert v[0] == pytest.approx(1.5, abs=0.02)
    k_vel = GAINS.velocity_tracking_gain_per_s
    assert abs(v[0] - 1.5 * k_vel / (k_vel + drag)) > 0.3  # what the uncompensated law reaches


def test_a_decision_that_raises_brakes_the_vehicle_and_is_counted():
    """core.tick raising on the control thread (a bug, a corrupt state) must not leave the vehicle on its last
    command: the tick gets the braking command u = -k v, counted as an overrun."""
    import asyncio

    from companion.daemon import Daemon

    cfg = _daemon_config(14987)
    daemon = Daemon(cfg, None)
    daemon.core.intake.update(odometry((0, 0, -1), (1.0, 0, 0)), daemon.clock())

    def broken(now_s):
        raise RuntimeError("corrupt state")

    daemon.core.tick = broken
    cmd = asyncio.run(daemon._decide(daemon.clock()))
    assert cmd.state is SafetyState.BRAKING and cmd.u_ned[0] < 0  # against the 1 m/s, not the last command
    assert daemon.counters.decision_overruns == 1


def _odometry_reset(p, v, reset_counter):
    msg = odometry(p, v)
    msg.reset_counter = reset_counter
    return msg


def test_an_estimator_reset_drops_the_record_of_sides():
    """Clear of a thin wall on its -x side, then past its plane inside the barrier: brought back (the record).
    The same jump with ODOMETRY's reset_counter changed is the estimate jumping, not the vehicle: no record."""
    for reset_counter, recovers in ((0, True), (1, False)):
        core = _core()
        core.intake.update(_odometry_reset((1.5, 0, -1), (0, 0, 0), 0), 0.0)
        core.on_setpoint(accel((0.0, 0, 0)), 0.0)
        core.intake.update(_odometry_reset((2.03, 0, -1), (0.3, 0, 0), reset_counter), 0.02)
        cmd = core.tick(0.02)
        assert cmd.result.status.startswith("recovering") == recovers, cmd.result
        assert core.intake.estimator_resets == reset_counter


def test_the_daemon_counts_a_recovery_and_tells_the_ground_station():
    daemon, sent = _daemon_at_a_wall(14985)
    t = daemon.clock()
    daemon.core.intake.update(odometry((1.5, 0, -1), (0, 0, 0)), t)
    daemon.core.on_setpoint(accel((0.0, 0, 0)), t)
    for k in (1, 2):  # past the wall's plane, inside its barrier
        daemon.core.intake.update(odometry((2.03, 0, -1), (0.3, 0, 0)), t + 0.02 * k)
        cmd = daemon.core.tick(t + 0.02 * k)
        assert cmd.result.status.startswith("recovering")
        daemon._apply(cmd)
    assert daemon.counters.recoveries == 2
    texts = [m.text for m, name in sent if m.get_type() == "STATUSTEXT" and "crossed a surface" in m.text]
    assert len(texts) == 1 and all(name == "gcs" for m, name in sent if m.get_type() == "STATUSTEXT")


def test_the_daemon_counts_filter_steps_over_the_time_budget_and_says_the_filter_is_too_slow(monkeypatch):
    daemon, sent = _daemon_at_a_wall(14983)
    t = daemon.clock()
    daemon.core.intake.update(odometry((0.0, 0, -1), (1.0, 0, 0)), t)
    daemon.core.on_setpoint(accel((2.0, 0, 0)), t)
    daemon._apply(daemon.core.tick(t))
    monkeypatch.setattr(daemon.core.filter, "filter", lambda p, v, u, d=None, resting=True, margin=0.0: daemon.core.filter.brake(
        v, STATUS_OVER_BUDGET))
    for k in (1, 2):
        daemon._apply(daemon.core.tick(t + 0.02 * k))
    assert daemon.counters.filter_too_slow == 2 and daemon.counters_snapshot()["daemon"]["filter_too_slow"] == 2
    texts = [m.text for m, name in sent if m.get_type() == "STATUSTEXT"]
    assert texts[-1] == "SafeSplat degraded: filter too slow: braking", texts
    setpoints = [m for m, name in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert len(setpoints) == 3 and setpoints[-1].afx < 0  # braking against the 1 m/s, not the 2 m/s^2 asked for
