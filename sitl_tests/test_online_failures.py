"""Failures of the online pipeline mid-flight (SPEC.md section 5, crash handling; section 6, stale
sensors), end to end: a pilot pushes at the wall of the `wall` scene while the map is being built
online (ToF noise on), and something breaks. Safety is judged on the ground truth, over the whole
flight (the pilot backs off before it stops streaming, see `back_off`).

1. The mapping worker is killed (SIGKILL): the filter keeps the last map (its size never drops to 0),
   the worker is restarted from the last snapshot and maps again, the GCS hears about it, no collision.
2. The camera + ToF stream stops (the simulator's sensor server goes away): the GCS hears that the
   stream stopped, no keyframe is made any more, the map stops growing, and the filter keeps
   protecting against what is mapped: no collision.
"""

import os
import signal
import threading

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.control.setpoints import ACCEL_ONLY_MASK
from sitl_tests.ground_truth import read_log
from sitl_tests.online_loopback import back_off, fly_for, online_loopback, stop_sensor_server, wait_for_map
from sitl_tests.vehicle_testing import RawClient, wait_until

pytestmark = pytest.mark.timeout(300)

PUSH_MPS2 = (3.0, 0.0, 0.0)  # straight at the wall face (x = 3 m, the vehicle starts at x = 0)
BACK_OFF = (-1.0, 0.0, 0.0)  # away from the wall before the stream stops (see back_off)


class MapSizeSampler:
    """Samples the filter's map size at 50 Hz on a thread until stopped."""

    def __init__(self, daemon):
        self.daemon = daemon
        self.sizes: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sizes.append(self.daemon.safety_filter.map_size)
            self._stop.wait(0.02)

    def __enter__(self) -> "MapSizeSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)


def statustexts(client: RawClient) -> list[str]:
    return [m.text for m in client.messages("STATUSTEXT")]


def start_push(client: RawClient, daemon) -> None:
    """Stream acceleration setpoints at the wall and switch the vehicle to offboard."""
    client.stream(lambda: client.setpoint(ACCEL_ONLY_MASK, acc=PUSH_MPS2), rate_hz=20)
    wait_until(lambda: daemon.counters.setpoints_filtered > 2, timeout_s=20, what="setpoints through the filter")
    assert client.set_offboard().result == mavlink.MAV_RESULT_ACCEPTED


def test_mapping_worker_killed_mid_flight_filter_keeps_last_map_worker_restarts_no_collision(tmp_path):
    with online_loopback(tmp_path, "wall", tof_noise_m=0.01) as (vehicle, daemon, gcs_port, _server):
        client = RawClient(gcs_port)  # its heartbeat makes the daemon learn this GCS: STATUSTEXT reach it
        try:
            client.wait_msg("ATTITUDE", timeout_s=30)
            wait_for_map(daemon, 500)
            mapping = daemon.perception.online
            start_push(client, daemon)
            fly_for(vehicle, 1.0)  # mid-push: moving towards the wall
            pid = mapping.worker.pid
            version_at_kill = mapping.worker.reader.latest_version()
            with MapSizeSampler(daemon) as sampler:
                os.kill(pid, signal.SIGKILL)
                wait_until(lambda: mapping.worker.counters()["restarts"] >= 1, timeout_s=30, what="worker restart")
                wait_until(lambda: mapping.worker.ready and mapping.worker.pid != pid, timeout_s=90,
                           what="restarted worker ready")
                # The restarted worker maps again: a snapshot newer than the one the killed worker left.
                wait_until(lambda: mapping.follower.applied_version > version_at_kill, timeout_s=90,
                           what="a snapshot from the restarted worker")
                wait_until(lambda: any("restarted" in t for t in statustexts(client)), timeout_s=20,
                           what="STATUSTEXT about the restart")
                fly_for(vehicle, 3.0)  # still pushing against the wall
            back_off(client, vehicle, BACK_OFF)
            counters = daemon.perception.counters()["mapping"]
            modified = daemon.counters.setpoints_modified
        finally:
            client.stop_stream()
            client.close()
    log = read_log(tmp_path / "truth.csv")
    print(f"map sizes after the kill: min {min(sampler.sizes)}, max {max(sampler.sizes)} "
          f"({len(sampler.sizes)} samples); restarts {counters['restarts']}; "
          f"min clearance {np.nanmin(log['clearance_m']):.3f} m")
    assert len(sampler.sizes) > 50 and min(sampler.sizes) > 0  # the filter never lost its map
    assert counters["restarts"] >= 1 and counters["last_exitcode"] == -signal.SIGKILL
    restart_texts = [t for t in statustexts(client) if "restarted" in t]
    assert restart_texts and "mapping worker" in restart_texts[0]
    assert modified > 20  # the filter was holding the vehicle back, not idle
    assert np.nanmin(log["clearance_m"]) >= 0.0
    assert log["x_m"].max() > 1.5  # the pilot got close to the wall; it was not stopped far away


def test_sensor_stream_stops_mid_flight_map_stops_growing_filter_still_protects(tmp_path):
    with online_loopback(tmp_path, "wall", tof_noise_m=0.01) as (vehicle, daemon, gcs_port, server):
        client = RawClient(gcs_port)
        try:
            client.wait_msg("ATTITUDE", timeout_s=30)
            wait_for_map(daemon, 500)
            perception = daemon.perception
            follower = perception.online.follower
            start_push(client, daemon)
            fly_for(vehicle, 1.0)
            stop_sensor_server(server)
            wait_until(lambda: any("stream stopped" in t for t in statustexts(client)), timeout_s=30,
                       what="STATUSTEXT: stream stopped")
            keyframes_at_stale = perception.keyframes_submitted
            worker = perception.online.worker

            def backlog_mapped() -> bool:
                # Keyframes made before the stream stopped may still wait for the worker; once it has
                # mapped them all and the filter holds that snapshot, nothing new can reach the map.
                c = worker.counters()
                return (c["queued"] == 0 and c["keyframes_mapped"] == c["sent"]
                        and follower.applied_version == worker.reader.latest_version())

            wait_until(backlog_mapped, timeout_s=150, what="the keyframe backlog mapped")
            size_after_last = daemon.safety_filter.map_size
            with MapSizeSampler(daemon) as sampler:
                fly_for(vehicle, 5.0)  # still pushing at the wall, against what is mapped
            size_end = daemon.safety_filter.map_size
            back_off(client, vehicle, BACK_OFF)
            keyframes_end = perception.keyframes_submitted
            stale = perception.counters()["stale"]
            modified = daemon.counters.setpoints_modified
        finally:
            client.stop_stream()
            client.close()
    log = read_log(tmp_path / "truth.csv")
    print(f"map {size_after_last} Gaussians once the backlog was mapped, {size_end} at the end; keyframes "
          f"{keyframes_at_stale} -> {keyframes_end}; min clearance {np.nanmin(log['clearance_m']):.3f} m")
    assert "tof" in stale
    assert keyframes_end == keyframes_at_stale  # no frames, no keyframes: no new surfaces in the map
    # The map stopped growing: the same size all along (the worker may still refine what it has).
    assert len(sampler.sizes) > 50 and min(sampler.sizes) == max(sampler.sizes) == size_end == size_after_last > 0
    assert modified > 20
    assert np.nanmin(log["clearance_m"]) >= 0.0
    assert log["x_m"].max() > 1.5
