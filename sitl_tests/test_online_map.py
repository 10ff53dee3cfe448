"""companion.perception.online_map: keyframes -> worker process -> snapshots -> the filter's map, and a killed worker."""

import os
import signal
import time

import numpy as np
import pytest

from companion.perception.online_map import OnlineMap
from sitl_tests.flights import keyframe_from_rig, survey_rig
from sitl_tests.scenes import load_scene


def _wait(pred, timeout_s, step_s=0.05, poll=None):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if poll is not None:
            poll()
        if pred():
            return True
        time.sleep(step_s)
    return False


@pytest.fixture
def wall_keyframes():
    rig = survey_rig(load_scene("wall"), noise_std_m=0.01)
    yaws = [-0.3, 0.0, 0.3]
    return [keyframe_from_rig(rig, i, np.array([0.0, 0.0, -1.0]), np.array([np.cos(y / 2), 0, 0, np.sin(y / 2)]))
            for i, y in enumerate(yaws)]


def test_keyframes_reach_the_filter_and_a_killed_worker_restarts_from_the_last_map(wall_keyframes):
    maps = []
    online = OnlineMap.from_settings(maps.append, capacity=200_000, publish_max_hz=5.0, refine_iterations=2,
                                     torch_threads=1, nice=0, confidence_scale=1.0, prior_ply_path=None)
    events = []
    try:
        online.start()
        online.submit(wall_keyframes[0])
        assert _wait(lambda: maps and len(maps[-1]) > 100, 90, poll=lambda: events.extend(online.poll()))
        first = len(maps[-1])
        pid = online.worker.pid
        os.kill(pid, signal.SIGKILL)
        assert _wait(lambda: online.worker.pid not in (None, pid) and online.worker.ready, 90,
                     poll=lambda: events.extend(online.poll()))
        assert any("restarted" in e.text for e in events)
        assert len(maps[-1]) >= first  # the filter kept the last map throughout
        online.submit(wall_keyframes[2])  # a new view: the restarted worker grows the map it was seeded with
        assert _wait(lambda: len(maps[-1]) > first, 90, poll=lambda: events.extend(online.poll()))
        c = online.counters()
        assert c["restarts"] == 1 and c["snapshots_applied"] >= 2
    finally:
        online.stop()
