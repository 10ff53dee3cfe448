"""The simulated vehicle as a process: CLI, udpout links, JSON logs, clean shutdown on SIGTERM/SIGINT."""

from __future__ import annotations

import json
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_tests.ground_truth import read_log
from sitl_tests.mavlink_link import UdpLink, parse_url
from sitl_tests.vehicle_cli import spawn_vehicle_process
from sitl_tests.vehicle_testing import wait_until

pytestmark = pytest.mark.timeout(90)

REPO = Path(__file__).resolve().parents[1]


class Listener:
    """A ground-station-side udpin endpoint that the vehicle sends to (udpout)."""

    def __init__(self):
        self.link = UdpLink("udpin:127.0.0.1:0")
        self.mav = mavlink.MAVLink(self.link, srcSystem=245, srcComponent=190)
        self.msgs: list = []

    def pump(self):
        self.msgs.extend(m for m, _ in self.link.recv(0.05))
        return self.msgs

    def first(self, kind, cond=lambda m: True):
        for m in self.pump():
            if m.get_type() == kind and cond(m):
                return m
        return None


def test_parse_url_accepts_pymavlink_forms():
    assert parse_url("udpin:127.0.0.1:14540") == ("udpin", "127.0.0.1", 14540)
    assert parse_url("udp:0.0.0.0:14550") == ("udpin", "0.0.0.0", 14550)
    assert parse_url("udpout:127.0.0.1:14580") == ("udpout", "127.0.0.1", 14580)
    with pytest.raises(ValueError):
        parse_url("tcp:127.0.0.1:5760")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_cli_vehicle_flies_over_udpout_and_stops_cleanly(tmp_path, sig):
    gcs = Listener()
    log_path = tmp_path / "truth.csv"
    proc = spawn_vehicle_process(
        ["--mavlink", f"udpout:127.0.0.1:{gcs.link.port}", "--sysid", "3", "--position", "1,2,-3",
         "--start-armed", "--log", str(log_path), "--pos-noise", "0.01", "--latency", "0.05",
         "--seed", "1"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        hb = wait_until(lambda: gcs.first("HEARTBEAT"), 30.0, what="heartbeat")
        assert hb.get_srcSystem() == 3 and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        gcs.mav.command_long_send(3, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                  mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        ack = wait_until(lambda: gcs.first("COMMAND_ACK"), 30.0, what="ack")
        assert (ack.target_system, ack.target_component, ack.result) == (245, 190, 0)
        lp = wait_until(lambda: gcs.first("LOCAL_POSITION_NED"), 30.0, what="position")
        assert abs(lp.x - 1.0) < 0.1 and abs(lp.z + 3.0) < 0.1
        wait_until(lambda: log_path.exists() and len(read_log(log_path)["t_s"]) > 10, what="log rows")
    finally:
        proc.send_signal(sig)
        try:
            out, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
        gcs.link.close()
    assert proc.returncode == 0, err
    events = [json.loads(line)["event"] for line in out.splitlines() if line.startswith("{")]
    assert events[0] == "vehicle_started" and events[-1] == "vehicle_stopped"
    log = read_log(log_path)
    assert (log["armed"] == 1).all() and (log["mode"] == "AUTO.LOITER").all()
    assert abs(log["z_m"][-1] + 3.0) < 0.05


def test_latency_delays_reported_state(tmp_path):
    from sitl_tests.vehicle import SimVehicle, VehicleConfig
    from sitl_tests.vehicle_testing import RawClient

    cfg = VehicleConfig(mavlink_url="udpin:127.0.0.1:0", telemetry_latency_s=0.2,
                        initial_position_ned_m=(0.0, 0.0, -5.0), log_path=str(tmp_path / "t.csv"))
    with SimVehicle(cfg) as v, RawClient(v.port) as c:
        # Falling (disarmed in the air) makes every instant's position different.
        odo = c.wait_msg("ODOMETRY", lambda m: m.time_usec > 300_000)
        t_now = v.truth().t_s
        assert t_now - odo.time_usec * 1e-6 >= 0.2 - 1e-9
        log = wait_until(lambda: (lg := read_log(cfg.log_path))["t_s"][-1] >= odo.time_usec * 1e-6 and lg)
        i = int(abs(log["t_s"] - odo.time_usec * 1e-6).argmin())
        assert abs(log["z_m"][i] - odo.z) < 1e-4


def test_cli_scene_sets_spawn_and_logs_clearance(tmp_path):
    pytest.importorskip("sitl_tests.scenes")
    from sitl_tests.vehicle import SimVehicle
    from sitl_tests.vehicle_cli import build_parser, config_from_args

    args = build_parser().parse_args(
        ["--mavlink", "udpin:127.0.0.1:0", "--scene", "wall", "--at-scene-spawn", "--start-armed",
         "--log", str(tmp_path / "t.csv"), "--radius", "0.25"])
    cfg = config_from_args(args)
    assert cfg.scene is not None
    spawn = np.asarray(cfg.scene.spawn_ned, float)
    with SimVehicle(cfg) as v:
        wait_until(lambda: v.truth().min_clearance_m is not None, what="clearance")
        expected = float(cfg.scene.signed_distance(spawn.reshape(1, 3))[0]) - 0.25
        assert np.allclose(v.truth().p_ned, spawn)
        assert v.truth().clearance_m == pytest.approx(expected)


def test_cli_profile_selects_the_dynamics_and_single_options_override_it():
    from sitl_tests.dynamics import PROFILES
    from sitl_tests.vehicle_cli import build_parser, config_from_args

    default = config_from_args(build_parser().parse_args([])).dynamics
    assert default == PROFILES["ideal"]
    px4 = config_from_args(build_parser().parse_args(["--profile", "px4_sih", "--accel-tau", "0.3", "--seed", "4"]))
    want = PROFILES["px4_sih"]
    assert px4.dynamics.accel_time_constant_s == 0.3 and px4.dynamics.seed == 4
    assert (px4.dynamics.latency_s, px4.dynamics.drag_per_s, px4.dynamics.bias_mps2) == (
        want.latency_s, want.drag_per_s, want.bias_mps2)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--profile", "no_such_vehicle"])
