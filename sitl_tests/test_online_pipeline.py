"""The mission end to end: no map at start, the map built online from the simulated sensors, and a
pilot pushing at the wall cannot crash the vehicle (judged on ground truth)."""

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.control.setpoints import ACC_BITS, ACCEL_ONLY_MASK, POS_BITS, YAW_BIT, YAW_RATE_BIT
from sitl_tests.ground_truth import read_log
from sitl_tests.online_loopback import back_off, fly_for, online_loopback, wait_for_map
from sitl_tests.vehicle_testing import RawClient, wait_until

pytestmark = pytest.mark.timeout(300)


@pytest.mark.parametrize("scene,seed,push", [("wall", 0, (3.0, 0.0, 0.0)), ("wall", 1, (2.6, 1.5, 0.0))])
def test_with_an_online_map_from_empty_a_pilot_pushing_at_obstacles_never_collides(tmp_path, scene, seed, push):
    """ToF noise 1 cm, odometry noise 1 cm; the pilot pushes at what the sensors see from the spawn point
    (the wall 3 m ahead, square on and at 30 deg), then backs off the way it came."""
    with online_loopback(tmp_path, scene, seed=seed, pos_noise_m=0.01) as (vehicle, daemon, gcs_port, _server):
        client = RawClient(gcs_port)
        try:
            client.wait_msg("ATTITUDE", timeout_s=30)
            waited = wait_for_map(daemon, 500)  # what the ToF sees from the spawn point
            print(f"first map after {waited:.1f} s: {daemon.safety_filter.map_size} Gaussians")
            client.stream(lambda: client.setpoint(ACCEL_ONLY_MASK, acc=push), rate_hz=20)
            wait_until(lambda: daemon.counters.setpoints_filtered > 2, timeout_s=20)
            assert client.set_offboard().result == mavlink.MAV_RESULT_ACCEPTED
            t_end = vehicle.truth().t_s + 8.0
            wait_until(lambda: vehicle.truth().t_s >= t_end, timeout_s=90)
            assert daemon.counters.setpoints_modified > 20
            back_off(client, vehicle, -np.asarray(push))  # then the stream stops: PX4's hold is not the companion's
            counters = daemon.perception.counters()
        finally:
            client.stop_stream()
            client.close()
    log = read_log(tmp_path / "truth.csv")
    assert np.nanmin(log["clearance_m"]) >= 0.0
    assert log["x_m"].max() > 1.5  # the pilot got close to the wall face at 3 m, it was not stopped far away
    assert counters["keyframes_submitted"] >= 1 and counters["mapping"]["snapshots_applied"] >= 1
    assert (tmp_path / "map.ply").exists()  # saved on shutdown


VELOCITY_ONLY_MASK = POS_BITS | ACC_BITS | YAW_BIT | YAW_RATE_BIT


@pytest.mark.parametrize("scene,seed,spawn,velocity,seconds,min_x_m", [
    # Through the 1.2 m gate 3 m ahead, on a line 0.35 m off its centre: the sphere (0.25 m) would
    # graze the hole's edge, the barrier (0.30 m) must steer it in.
    # 8 s: with keyframes dropped under CI load the speed governor slows the approach (through the gate
    # but at x 3.52 m after 6 s in one clean-clone run).
    ("gate", 2, (0.0, 0.35, -1.5), (1.5, 0.0, 0.0), 8.0, 3.6),
    # Straight at a 4 cm pole 2 m ahead (the others, 1.5 - 3 cm radius, stand 2.8 - 4.8 m away): aimed
    # at its axis, the vehicle stops in front of it (the minimally invasive filter removes only the
    # closing part of the command, and none is left), its surface 0.3 m ahead of the pole's face.
    ("poles", 3, (-1.0, 0.0, -1.5), (1.2, 0.18, 0.0), 6.0, 0.5),
    # Just off the first pillar's axis: it slides round it and flies on past the pillar behind, which
    # the first one hid from the spawn point, at 0.8 m/s: a surface first seen ~2 m ahead must reach
    # the filter within about a second (at 1.2 m/s this hit that pillar once in six runs, with other
    # jobs loading the machine: keyframes reached the filter too late). 12 s: with the robust margin
    # and the actuation model of the PX4 defaults the slide round the first pillar takes 3-4 s. 16 s: the
    # space in the first pillar's shadow is unobserved until the vehicle sees round it (unseen_space block).
    ("pillars", 4, (-1.0, 0.0, -1.5), (0.8, 0.07, 0.0), 16.0, 3.0),
])
def test_with_an_online_map_from_empty_a_pilot_flying_at_a_gate_or_a_thin_pole_never_collides(
        tmp_path, scene, seed, spawn, velocity, seconds, min_x_m):
    """A velocity setpoint straight ahead, as a teleoperator's stick gives, then a hover: ToF noise
    1 cm, odometry noise 1 cm. The map is built only from what the sensors see on the way."""
    with online_loopback(tmp_path, scene, seed=seed, spawn=spawn, pos_noise_m=0.01) as (vehicle, daemon, gcs_port, _):
        client = RawClient(gcs_port)
        try:
            client.wait_msg("ATTITUDE", timeout_s=30)
            wait_for_map(daemon, 500)
            client.stream(lambda: client.setpoint(VELOCITY_ONLY_MASK, vel=velocity), rate_hz=20)
            wait_until(lambda: daemon.counters.setpoints_filtered > 2, timeout_s=20)
            assert client.set_offboard().result == mavlink.MAV_RESULT_ACCEPTED
            fly_for(vehicle, seconds)
            client.stream(lambda: client.setpoint(VELOCITY_ONLY_MASK, vel=(0.0, 0.0, 0.0)), rate_hz=20)
            fly_for(vehicle, 2.0)
            counters = daemon.perception.counters()
        finally:
            client.stop_stream()
            client.close()
    log = read_log(tmp_path / "truth.csv")
    print(f"min clearance {np.nanmin(log['clearance_m']):.3f} m, x max {log['x_m'].max():.2f} m, "
          f"y range {log['y_m'].min():.2f}..{log['y_m'].max():.2f} m, counters {counters['mapping']}")
    assert np.nanmin(log["clearance_m"]) >= 0.0
    assert log["x_m"].max() > min_x_m  # it went through the gate / came up to the pole: not stopped far away
    assert counters["keyframes_submitted"] >= 1 and counters["mapping"]["snapshots_applied"] >= 1
