"""The mission end to end: no map at start, the map built online from the simulated sensors, and a
pilot pushing at the wall cannot crash the vehicle (judged on ground truth)."""

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.setpoints import ACCEL_ONLY_MASK
from sitl_tests.ground_truth import read_log
from sitl_tests.online_loopback import back_off, online_loopback, wait_for_map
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
            away = -2.0 * np.asarray(push) / np.linalg.norm(push)
            back_off(client, vehicle, tuple(away))  # then the stream stops: PX4's hold is not the companion's
            counters = daemon.perception.counters()
        finally:
            client.stop_stream()
            client.close()
    log = read_log(tmp_path / "truth.csv")
    assert np.nanmin(log["clearance_m"]) >= 0.0
    assert log["x_m"].max() > 1.5  # the pilot got close to the wall face at 3 m, it was not stopped far away
    assert counters["keyframes_submitted"] >= 1 and counters["mapping"]["snapshots_applied"] >= 1
    assert (tmp_path / "map.ply").exists()  # saved on shutdown
