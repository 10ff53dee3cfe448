"""The whole online loopback for tests and the demo: a simulated vehicle with its true pose, the
simulator's sensor server rendering RGB + ToF at that pose over TCP, and a daemon with online mapping
that starts from an empty map.

    with online_loopback(tmp_path, "wall") as (vehicle, daemon, gcs_port):
        ...   # fly through gcs_port (RawClient or MAVSDK); judge on tmp_path / "truth.csv"
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
import weakref
from contextlib import contextmanager

import numpy as np

from companion.config import config_from_dict
from companion.daemon import Daemon

from .dynamics import profile
from .scenes import load_scene
from .sensor_server import SensorServer, SensorServerConfig
from .sensors import SensorRig, default_tof
from .vehicle import VehicleConfig
from .vehicle_pose import PosedSimVehicle
from .vehicle_testing import wait_until


#: The loopback's vehicle: the simulator calibrated against PX4 SITL (sitl_tests.dynamics); "ideal" is the
#: double integrator the loopback was first built on.
LOOPBACK_PROFILE = "px4_sih"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mount_config(sensor) -> dict:
    """A sensor of the rig as the daemon's `sensors.*.mount` config section."""
    k = sensor.intrinsics
    return {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
            "R_body_to_cam": [list(map(float, r)) for r in sensor.R_body_to_cam],
            "t_cam_in_body_m": [float(x) for x in sensor.t_cam_in_body_m]}


class _Thread:
    """An asyncio loop on its own thread, for a coroutine that runs until stopped."""

    def __init__(self, name: str):
        self.loop = asyncio.new_event_loop()
        self.errors: list[BaseException] = []
        self.thread = threading.Thread(target=self.loop.run_forever, name=name, daemon=True)
        self.thread.start()

    def run(self, coro, timeout_s: float = 30.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)


@contextmanager
def online_loopback(out_dir, scene: str = "wall", seed: int = 0, tof_noise_m: float = 0.01, sensor_hz: float = 5.0,
                    spawn=None, pos_noise_m: float = 0.005, recorder=None, vehicle_profile: str = LOOPBACK_PROFILE,
                    **daemon_overrides):
    """Vehicle (dynamics `vehicle_profile`, see sitl_tests.dynamics; logs ground truth to
    out_dir/truth.csv) + sensor server + daemon (empty map, online mapping; `recorder` sees every
    command, see Daemon). Yields (vehicle, daemon, gcs_port, server)."""
    scene_obj = load_scene(scene)
    spawn = tuple(float(x) for x in (spawn if spawn is not None else scene_obj.spawn_ned))
    vehicle = PosedSimVehicle(VehicleConfig(
        mavlink_url="udpin:127.0.0.1:0", log_path=str(out_dir / "truth.csv"), scene_name=scene,
        initial_position_ned_m=spawn, start_armed=True, disarm_preflight_s=0.0,
        dynamics=profile(vehicle_profile, process_noise_mps_sqrt_s=0.05, seed=seed), sensor_seed=seed,
        pos_noise_m=pos_noise_m, vel_noise_mps=0.01,
    )).start()
    rig = SensorRig(scene_obj, tof=default_tof(noise_std_m=tof_noise_m), seed=seed)
    sensors = _Thread("sensor-server")
    server = SensorServer(rig, vehicle.true_pose, SensorServerConfig(rate_hz=sensor_hz))
    _server_loops[server] = sensors.loop
    daemon_thread = None
    try:
        port = sensors.run(server.start())
        gcs_port = free_udp_port()
        cfg = config_from_dict({
            "vehicle": {"url": f"udpout:127.0.0.1:{vehicle.port}"},
            "ground_stations": [{"name": "pilot", "url": f"udpin:127.0.0.1:{gcs_port}"}],
            "map": {"source": "none"},
            "sensors": {"depth": {"stream": f"tcp:127.0.0.1:{port}", "mount": mount_config(rig.tof)},
                        "camera": {"mount": mount_config(rig.rgb)}},
            "mapping": {"capacity": 400_000, "publish_max_hz": 2.0, "nice": 5,
                        "save_path": str(out_dir / "map.ply")},
            "logging": {"level": "warning"},
            **daemon_overrides,
            # The simulated ToF returns every surface within its 4 m (no dark or absorbing ones): a pixel
            # without a return saw nothing within its range.
            "unseen_space": {"no_return_free_m": rig.tof.max_range_m, **daemon_overrides.get("unseen_space", {})},
        })
        daemon = Daemon(cfg, None, recorder=recorder)
        daemon_thread = _Thread("daemon")
        stop = asyncio.Event()
        runner = asyncio.run_coroutine_threadsafe(daemon.run(stop), daemon_thread.loop)
        wait_until(lambda: daemon.links_up, timeout_s=30)
        try:
            yield vehicle, daemon, gcs_port, server
        finally:
            daemon_thread.loop.call_soon_threadsafe(stop.set)
            runner.result(120)
        # Every flight of the loopback also checks that the daemon ran and stopped cleanly.
        assert not daemon.counters.task_failures and not daemon.counters.shutdown_steps_failed, \
            (daemon.counters.task_failures, daemon.counters.shutdown_steps_failed)
    finally:
        try:
            sensors.run(server.close())
        finally:
            sensors.stop()
            if daemon_thread is not None:
                daemon_thread.stop()
            vehicle.stop()


#: The loop each loopback's sensor server runs on (its coroutines must run there).
_server_loops: "weakref.WeakKeyDictionary[SensorServer, asyncio.AbstractEventLoop]" = weakref.WeakKeyDictionary()


def stop_sensor_server(server: SensorServer, timeout_s: float = 30.0) -> None:
    """Stop an online_loopback's sensor server mid-flight, from any thread: it stops rendering, drops
    its clients and stops listening, so the daemon's camera and ToF streams stop and do not come
    back. (Leaving the loopback closes it again, which is harmless.)"""
    asyncio.run_coroutine_threadsafe(server.close(), _server_loops[server]).result(timeout_s)


def wait_for_map(daemon, min_size: int, timeout_s: float = 120.0) -> float:
    """Wait until the filter holds a map of at least min_size Gaussians; returns the seconds waited."""
    t0 = time.monotonic()
    wait_until(lambda: daemon.safety_filter.map_size >= min_size, timeout_s=timeout_s)
    return time.monotonic() - t0


def fly_for(vehicle, seconds: float) -> None:
    """Wait until `seconds` of vehicle time have passed (generous wall-clock deadline)."""
    t_end = vehicle.truth().t_s + seconds
    wait_until(lambda: vehicle.truth().t_s >= t_end, timeout_s=20 * seconds + 30, what="vehicle time")


def back_off(client, vehicle, away, seconds: float = 1.5, speed_mps: float = 0.3, gain_per_s: float = 2.0,
             max_accel_mps2: float = 2.0) -> None:
    """The pilot flies back from the obstacle at a walking pace before it stops streaming: acceleration
    setpoints that bring the vehicle's velocity to `speed_mps` along `away` (a direction, any length),
    u = gain (v_back - v) clipped to `max_accel_mps2`, for `seconds` of vehicle time. The pilot watches
    the vehicle (ground truth), as a person on the field would.

    Why: when the stream stops, the daemon brakes and hands over to PX4's offboard-loss failsafe (hold),
    which is outside the companion's authority (SPEC.md section 6), so the vehicle must not be left
    holding a few cm from a wall, where the simulator's hold (no position control, process noise) alone
    would drift it in. Why slowly: the camera looks ahead, so what is behind the vehicle may never have
    been seen, and the filter cannot keep it out of what it has not seen (README, unseen space); a
    retreat of a few tens of cm stays in space the vehicle has just flown through."""
    from companion.control.setpoints import ACCEL_ONLY_MASK

    d = np.asarray(away, dtype=float)
    v_back = speed_mps * d / np.linalg.norm(d)

    def one():
        a = gain_per_s * (v_back - vehicle.truth().v_ned)
        n = float(np.linalg.norm(a))
        if n > max_accel_mps2:
            a *= max_accel_mps2 / n
        client.setpoint(ACCEL_ONLY_MASK, acc=tuple(float(x) for x in a))

    client.stream(one, rate_hz=20)
    fly_for(vehicle, seconds)
