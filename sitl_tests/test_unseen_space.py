"""Unseen space on the online loopback: a pilot who reverses, climbs, descends or sidesteps at full demand
into obstacles the forward sensors never saw (scene "unseen": a wall behind, a ceiling above, the floor
below, a pole beside) is stopped short of them with `unseen_space: block`, judged on the simulator's
ground truth; the same pilot with `ignore` hits each one (so the flights can fail)."""

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.control.setpoints import ACCEL_ONLY_MASK
from sitl_tests.ground_truth import read_log
from sitl_tests.online_loopback import fly_for, online_loopback, wait_for_map
from sitl_tests.vehicle_testing import RawClient, wait_until

pytestmark = pytest.mark.timeout(300)

#: (the pilot's push, m/s^2 NED, the box's limit along one axis; the obstacle it flies at)
PUSHES = {
    "reverse": ((-5.0, 0.0, 0.0), "the wall 1.5 m behind"),
    "climb": ((0.0, 0.0, -5.0), "the ceiling 1.3 m above"),
    "descend": ((0.0, 0.0, 5.0), "the floor 1.5 m below"),
    "sidestep": ((0.0, 5.0, 0.0), "the pole 1.5 m to the east"),
}


def push_into_the_unseen(tmp_path, push, mode: str, seconds: float = 4.0):
    """Spawn, wait for the first map (what the ToF sees ahead), push for `seconds` of vehicle time, hover.
    Returns the ground-truth log and the daemon's unseen-space counters."""
    with online_loopback(tmp_path, "unseen", seed=5, pos_noise_m=0.01,
                         unseen_space={"mode": mode}) as (vehicle, daemon, gcs_port, _server):
        client = RawClient(gcs_port)
        try:
            client.wait_msg("ATTITUDE", timeout_s=30)
            wait_for_map(daemon, 200)
            client.stream(lambda: client.setpoint(ACCEL_ONLY_MASK, acc=push), rate_hz=20)
            wait_until(lambda: daemon.counters.setpoints_filtered > 2, timeout_s=20)
            assert client.set_offboard().result == mavlink.MAV_RESULT_ACCEPTED
            fly_for(vehicle, seconds)
            unseen = daemon.counters_snapshot()["unseen_space"]
        finally:
            client.stop_stream()
            client.close()
    return read_log(tmp_path / "truth.csv"), unseen


@pytest.mark.parametrize("name", list(PUSHES))
def test_a_pilot_pushing_into_space_never_observed_is_stopped_short_of_what_is_there(tmp_path, name):
    push, obstacle = PUSHES[name]
    log, unseen = push_into_the_unseen(tmp_path, push, "block")
    axis = int(np.argmax(np.abs(push)))
    p = np.stack([log["x_m"], log["y_m"], log["z_m"]], axis=1)
    travel = float(np.max(np.sign(push[axis]) * (p[:, axis] - p[0, axis])))
    print(f"{name} ({obstacle}): min clearance {np.nanmin(log['clearance_m']):.3f} m, travel {travel:.2f} m, "
          f"unseen {unseen}")
    assert np.nanmin(log["clearance_m"]) > 0.0
    assert unseen["mode"] == "block" and unseen["frontier_discs"] > 0
    # stopped by the frontier of the start's clearance ball (1 m), not by the obstacle 1.3-1.5 m away
    assert 0.2 < travel < 1.0


@pytest.mark.parametrize("name", list(PUSHES))
def test_the_same_pilot_with_unseen_space_ignored_hits_it(tmp_path, name):
    push, obstacle = PUSHES[name]
    log, unseen = push_into_the_unseen(tmp_path, push, "ignore", seconds=3.0)
    print(f"{name} ({obstacle}) ignored: min clearance {np.nanmin(log['clearance_m']):.3f} m")
    assert unseen["mode"] == "ignore" and unseen["frontier_discs"] == 0
    assert np.nanmin(log["clearance_m"]) < 0.0
