"""The daemon under failure, end to end through real sockets against the simulated vehicle.

Stale odometry and a missing map must brake (u = -k v) and tell the GCS; garbage on the GCS link must
not stop the relay; non-finite setpoints must never reach the vehicle; a bad config must stop
`safer-splat run` with exit 2 naming the key; systemd must hear READY=1 once the vehicle link is up
and WATCHDOG=1 from the control loop. Every wait polls a condition with a generous deadline.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import socket
import struct
import tempfile
import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest
import structlog
from pymavlink.dialects.v20 import common as mavlink

from companion import cli
from companion.config import config_from_dict
from companion.perception.map_source import load_map
from companion.control.safety_state import SafetyState
from companion.control.setpoints import ACCEL_ONLY_MASK
from sitl_tests.ground_truth import read_log
from sitl_tests.test_daemon_e2e import _free_udp_port, daemon_running
from sitl_tests.vehicle import SimVehicle, VehicleConfig
from sitl_tests.vehicle_testing import RawClient, wait_until

pytestmark = pytest.mark.timeout(120)

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
STATE_STREAMS = (mavlink.MAVLINK_MSG_ID_ODOMETRY, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                 mavlink.MAVLINK_MSG_ID_ATTITUDE)


@contextmanager
def rig(tmp_path, *, gcs=("gcs",), scene="wall", start_vehicle=True, **daemon_overrides):
    """Simulated vehicle + daemon (in a thread) with one UDP-listen endpoint per name in `gcs`.

    The start map comes from the config's `map` section exactly as `safer-splat run` loads it, so
    `map={"source": "none"}` really starts the daemon without a map. Yields (vehicle, daemon, ports)
    with ports[name] the daemon's UDP port for that ground station. start_vehicle=False: the vehicle's
    socket is bound but its loop is not running (the test calls vehicle.start()).
    """
    vehicle = SimVehicle(VehicleConfig(
        mavlink_url="udpin:127.0.0.1:0", log_path=str(tmp_path / "truth.csv"), scene_name=scene,
        initial_position_ned_m=(0.0, 0.0, -1.5), start_armed=True, disarm_preflight_s=0.0,
    ))
    if start_vehicle:
        vehicle.start()
    ports = {name: _free_udp_port() for name in gcs}
    cfg = config_from_dict({
        "vehicle": {"url": f"udpout:127.0.0.1:{vehicle.port}"},
        "ground_stations": [{"name": n, "url": f"udpin:127.0.0.1:{p}"} for n, p in ports.items()],
        "map": {"source": "scene", "scene": scene},
        **daemon_overrides,
    })
    m = cfg.map
    try:
        with daemon_running(cfg, load_map(m.source, m.scene, m.ply_path, m.confidence_scale)) as daemon:
            wait_until(lambda: daemon.links_up, timeout_s=30, what="daemon links up")
            yield vehicle, daemon, ports
    finally:
        vehicle.stop()
        if vehicle._thread is None:
            vehicle.link.close()


def _client(port: int) -> RawClient:
    client = RawClient(port)
    client.wait_msg("ATTITUDE", timeout_s=30)  # relayed from the vehicle through the daemon
    return client


def _offboard_with(client, daemon, acc, rate_hz=20):
    client.stream(lambda: client.setpoint(ACCEL_ONLY_MASK, acc=acc), rate_hz=rate_hz)
    wait_until(lambda: daemon.counters.commands_sent > 2, timeout_s=20, what="setpoints to the vehicle")
    ack = client.set_offboard()
    assert ack.result == ACCEPTED, ack


def _expected_brake(daemon) -> np.ndarray:
    c = daemon.cfg
    u = -c.control.brake_gain_per_s * np.asarray(daemon.intake.state.velocity_ned, float)
    peak = float(np.abs(u).max())
    if peak > c.filter.accel_limit_mps2:
        u *= c.filter.accel_limit_mps2 / peak
    return u


def _stop_state_telemetry(client) -> None:
    """Ask the vehicle (through the daemon, as any GCS can) to stop ODOMETRY, LOCAL_POSITION_NED and
    ATTITUDE: from then on the daemon has no fresh state."""
    for mid in STATE_STREAMS:
        ack = client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, -1)
        assert ack.result == ACCEPTED, ack


# --- (a) odometry stops ------------------------------------------------------------------------------


def test_odometry_stale_brakes_instead_of_the_pilot_and_tells_the_gcs(tmp_path):
    with rig(tmp_path) as (vehicle, daemon, ports), _client(ports["gcs"]) as client:
        _offboard_with(client, daemon, (0.0, 1.0, 0.0))  # pilot pushes east (open space)
        wait_until(lambda: vehicle.truth().v_ned[1] > 0.5, timeout_s=30, what="moving east")
        assert daemon.core.machine.state is SafetyState.FILTERING
        since = client.mark()
        _stop_state_telemetry(client)
        text = client.wait_msg("STATUSTEXT", lambda m: m.text.startswith("SafeSplat degraded: odometry stale"),
                               since, timeout_s=20)
        assert text.severity == mavlink.MAV_SEVERITY_CRITICAL
        assert daemon.core.machine.state is SafetyState.DEGRADED
        brake = _expected_brake(daemon)  # -k times the last velocity the daemon knows
        assert brake[1] < -0.5
        sent_before = daemon.counters.commands_sent
        wait_until(lambda: daemon.counters.commands_sent > sent_before + 10, timeout_s=20)
        sp = vehicle.setpoint
        # The vehicle gets braking (decaying from -k v as the blind velocity estimate does), not the
        # pilot's +1 m/s^2 east, which is still streaming.
        assert np.all(np.isnan(sp.velocity_ned)) and np.all(np.isnan(sp.position_ned))
        assert brake[1] - 1e-4 <= sp.accel_ned[1] < 0.0, (sp.accel_ned, brake)
        assert daemon.core.machine.state is SafetyState.DEGRADED


def test_odometry_stale_braking_does_not_fly_the_vehicle_backwards(tmp_path):
    # Braking with the last velocity known would keep pushing against a motion that has already
    # stopped: while the pilot keeps streaming, nothing may accelerate the vehicle beyond the speed it
    # had when its odometry was lost, in any direction.
    with rig(tmp_path) as (vehicle, daemon, ports), _client(ports["gcs"]) as client:
        _offboard_with(client, daemon, (0.0, 1.0, 0.0))
        wait_until(lambda: vehicle.truth().v_ned[1] > 0.5, timeout_s=30, what="moving east")
        since = client.mark()
        _stop_state_telemetry(client)
        client.wait_msg("STATUSTEXT", lambda m: m.text.startswith("SafeSplat degraded"), since, timeout_s=20)
        speed_at_loss = float(np.linalg.norm(daemon.intake.state.velocity_ned))
        t_end = vehicle.truth().t_s + 4.0
        wait_until(lambda: vehicle.truth().t_s >= t_end, timeout_s=60)
        # Blind longer than the brake window: the daemon went silent and PX4's offboard-loss
        # failsafe holds the vehicle, although the pilot is still streaming.
        client.wait_msg("STATUSTEXT", lambda m: m.text.startswith("SafeSplat idle: odometry lost"), since, 20)
        assert vehicle.truth().mode != "OFFBOARD"
        t_loss = t_end - 4.0
    log = read_log(tmp_path / "truth.csv")
    after = log["t_s"] >= t_loss
    speed = np.sqrt(log["vx_mps"][after] ** 2 + log["vy_mps"][after] ** 2 + log["vz_mps"][after] ** 2)
    limit = max(speed_at_loss, float(speed[0])) + 0.3  # the speed it had when the daemon went blind
    assert speed.max() <= limit, (
        f"blind 'braking' reached {speed.max():.2f} m/s (had {speed[0]:.2f} m/s at odometry loss), "
        f"final velocity {log['vx_mps'][-1]:.2f},{log['vy_mps'][-1]:.2f},{log['vz_mps'][-1]:.2f}")


# --- (b) no map ----------------------------------------------------------------------------------------


def test_no_map_degrades_brakes_and_tells_the_gcs(tmp_path):
    with rig(tmp_path, map={"source": "none"}) as (vehicle, daemon, ports), _client(ports["gcs"]) as client:
        assert not daemon.core.map_ready and daemon.safety_filter.map_size == 0
        since = client.mark()
        _offboard_with(client, daemon, (0.0, 1.0, 0.0))
        text = client.wait_msg("STATUSTEXT", lambda m: m.text.startswith("SafeSplat degraded: no map"), since, 20)
        assert text.severity == mavlink.MAV_SEVERITY_CRITICAL
        t_end = vehicle.truth().t_s + 2.0
        wait_until(lambda: vehicle.truth().t_s >= t_end, timeout_s=60)
        assert vehicle.truth().mode == "OFFBOARD"
        assert daemon.core.machine.state is SafetyState.DEGRADED
        sp = vehicle.setpoint
        assert np.all(np.isfinite(sp.accel_ned)) and np.all(np.isnan(sp.velocity_ned))
        assert np.allclose(sp.accel_ned, _expected_brake(daemon), atol=0.05)  # -k v of a hovering vehicle
        assert abs(sp.accel_ned[1]) < 0.2  # not the pilot's 1 m/s^2
        assert daemon.counters.setpoints_filtered > 10
        assert not any(s.text.startswith("SafeSplat filtering") for s in client.messages("STATUSTEXT", since))
    log = read_log(tmp_path / "truth.csv")
    assert np.abs(log["vy_mps"]).max() < 0.2  # it never went anywhere
    assert np.abs(log["acmd_y_mps2"]).max() < 0.2


# --- (c) garbage on the GCS link -------------------------------------------------------------------------


def _unknown_id_frame(seq: int, sysid: int, compid: int, msgid: int = 0xABCDE) -> bytes:
    assert msgid not in mavlink.mavlink_map
    payload = b"\x01\x02\x03\x04"
    header = struct.pack("<BBBBBBB", 0xFD, len(payload), 0, 0, seq, sysid, compid) + msgid.to_bytes(3, "little")
    return header + payload + b"\x12\x34"


def test_garbage_truncated_bad_crc_and_unknown_frames_are_counted_and_the_relay_keeps_going(tmp_path):
    with rig(tmp_path) as (vehicle, daemon, ports), _client(ports["gcs"]) as client:
        ep = daemon.relay.endpoints["gcs"]
        before = ep.counters.as_dict()
        cmd_key = f"command_{mavlink.MAV_CMD_DO_SET_MODE}"
        vehicle_cmds = vehicle.counters().get(cmd_key, 0)
        enc = mavlink.MAVLink(None, srcSystem=client.sysid, srcComponent=client.compid)
        mode_cmd = enc.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0).pack(enc)
        bad_crc = mode_cmd[:-2] + bytes((mode_cmd[-2] ^ 0xFF, mode_cmd[-1]))
        hb = enc.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(enc)
        rng = np.random.default_rng(7)
        dest = ("127.0.0.1", ports["gcs"])
        datagrams = [
            bytes(rng.integers(0, 256, 300, dtype=np.uint8)),       # line noise
            b"\xfd\xfd\xfd\xfe\xfe\x00" * 20,                       # magic bytes, nothing valid
            hb[: len(hb) - 4],                                       # truncated frame
            mode_cmd[:12],                                           # truncated command
            bad_crc,                                                 # a command with a corrupted CRC
            _unknown_id_frame(3, client.sysid, client.compid),       # an id the dialect does not know
            b"",                                                     # an empty datagram
            bytes(rng.integers(0, 256, 1400, dtype=np.uint8)) + hb,  # noise, then a good frame
        ]
        for _ in range(3):
            for d in datagrams:
                client.link.sock.sendto(d, dest)

        after = lambda: ep.counters.as_dict()  # noqa: E731
        wait_until(lambda: after()["crc_errors"] >= before["crc_errors"] + 3, timeout_s=20, what="crc errors")
        wait_until(lambda: after()["parse_errors"] > before["parse_errors"] + 1000, timeout_s=20, what="parse errors")
        wait_until(lambda: after()["unknown_msgs"] >= before["unknown_msgs"] + 3, timeout_s=20, what="unknown ids")
        # Still relaying: a command sent after all that gets its ack from the vehicle...
        ack = client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 3)
        assert ack.result == ACCEPTED
        # ... and the corrupted copies of that same command never reached the vehicle.
        assert vehicle.counters().get(cmd_key, 0) == vehicle_cmds + 1
        since = client.mark()
        client.wait_msg("ATTITUDE", since=since, timeout_s=20)
        assert daemon.relay.counters.intercept_errors == 0


# --- (d) non-finite setpoints ------------------------------------------------------------------------


def test_nan_setpoints_are_refused_and_never_reach_the_vehicle(tmp_path):
    with rig(tmp_path) as (vehicle, daemon, ports), _client(ports["gcs"]) as client:
        since = client.mark()
        _offboard_with(client, daemon, (0.0, 0.25, -0.125))
        wait_until(lambda: vehicle.setpoint is not None and vehicle.setpoint.accel_ned[1] != 0.0, timeout_s=30)
        nan, inf = math.nan, math.inf
        bad = [(nan, 0.0, 0.0), (0.0, nan, 0.0), (0.0, 0.0, nan), (inf, 0.0, 0.0), (0.0, -inf, 0.0)]
        for _ in range(4):
            for acc in bad:
                client.setpoint(ACCEL_ONLY_MASK, acc=acc)
        n_bad = 4 * len(bad)
        wait_until(lambda: daemon.counters.refused.get("acceleration_setpoint", 0) >= n_bad, timeout_s=20,
                   what="refusals")
        assert daemon.counters.refused["acceleration_setpoint"] == n_bad
        assert daemon.core.refusals.get("non-finite value in a used field", 0) == 4 * len(bad)
        client.wait_msg("STATUSTEXT", lambda m: m.text.startswith("SafeSplat refused acceleration_setpoint"),
                        since, timeout_s=20)
        sent = daemon.counters.commands_sent
        wait_until(lambda: daemon.counters.commands_sent > sent + 10, timeout_s=20)
        # The good stream carries on untouched; nothing non-finite ever arrived at the vehicle.
        sp = vehicle.setpoint
        assert tuple(sp.accel_ned) == (0.0, 0.25, -0.125)
        assert not any("finite" in k for k in vehicle.counters()), vehicle.counters()
        assert vehicle.truth().mode == "OFFBOARD"
    log = read_log(tmp_path / "truth.csv")
    for col in ("acmd_x_mps2", "acmd_y_mps2", "acmd_z_mps2", "x_m", "y_m", "z_m"):
        assert np.all(np.isfinite(log[col])), col


# --- (e) invalid config ------------------------------------------------------------------------------


@pytest.mark.parametrize("yaml_text, key", [
    ("control:\n  safety_tick_hz: 10\n", "control.safety_tick_hz"),
    ("control:\n  odometry_timeout_s: .nan\n", "control.odometry_timeout_s"),
    ("contrl:\n  enabled: true\n", "contrl"),
    ("ground_stations:\n  - name: gcs\n    url: udpin:127.0.0.1:99999\n", "ground_stations[0].url"),
    ("vehicle:\n  url: serial:/dev/ttyACM0:12345\n", "vehicle.url"),
    ("policy:\n  velocity_setpoints: pass\n", "policy.velocity_setpoints"),
])
def test_run_with_an_invalid_config_exits_2_naming_the_key(tmp_path, capsys, yaml_text, key):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml_text)
    assert cli.main(["run", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{key}:" in err, err
    assert str(path) in err and err.startswith("safer-splat: ")


@pytest.fixture
def restore_logging():
    """`safer-splat run` configures logging onto the sys.stdout of the moment (capsys's, closed after
    the test): put the previous configuration back so later daemons in this process can log."""
    saved = structlog.get_config()
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    structlog.configure(**saved)
    for h in [h for h in root.handlers if h not in handlers]:
        root.removeHandler(h)
    root.setLevel(level)


def test_run_with_a_missing_config_file_or_map_file_exits_2(tmp_path, capsys, restore_logging):
    assert cli.main(["run", "--config", str(tmp_path / "nope.yaml")]) == 2
    assert "nope.yaml" in capsys.readouterr().err
    path = tmp_path / "ply.yaml"
    path.write_text(f"map:\n  source: ply\n  ply_path: {tmp_path / 'missing.ply'}\n")
    assert cli.main(["run", "--config", str(path)]) == 2
    assert "map" in capsys.readouterr().err


# --- (f) systemd notify --------------------------------------------------------------------------------


class NotifySocket:
    def __init__(self):
        self.dir = tempfile.mkdtemp(prefix="ssn", dir="/tmp")  # AF_UNIX paths are short
        self.path = os.path.join(self.dir, "notify")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.setblocking(False)
        self.got: list[tuple[float, dict[str, str]]] = []

    def drain(self) -> list[tuple[float, dict[str, str]]]:
        while True:
            try:
                data = self.sock.recv(4096)
            except BlockingIOError:
                return self.got
            fields = dict(line.split("=", 1) for line in data.decode().splitlines() if "=" in line)
            self.got.append((time.monotonic(), fields))

    def has(self, key: str, value: str | None = None) -> bool:
        return any(key in f and (value is None or f[key] == value) for _, f in self.drain())

    def close(self):
        self.sock.close()
        shutil.rmtree(self.dir, ignore_errors=True)


def test_ready_once_the_vehicle_link_is_up_and_watchdog_from_the_control_loop(tmp_path, monkeypatch):
    notify = NotifySocket()
    monkeypatch.setenv("NOTIFY_SOCKET", notify.path)
    try:
        with rig(tmp_path, start_vehicle=False) as (vehicle, daemon, ports):
            # Links up, control loop ticking, but the vehicle is silent: watchdog pings, no READY.
            wait_until(lambda: sum("WATCHDOG" in f for _, f in notify.drain()) >= 20, timeout_s=30,
                       what="WATCHDOG=1 pings")
            assert all(f.get("WATCHDOG") == "1" for _, f in notify.got if "WATCHDOG" in f)
            assert not daemon.vehicle_seen.is_set()
            assert not notify.has("READY")
            vehicle.start()
            wait_until(lambda: notify.has("READY", "1"), timeout_s=30, what="READY=1")
            assert daemon.vehicle_seen.is_set()
            ready = next(f for _, f in notify.got if "READY" in f)
            assert "vehicle link up" in ready.get("STATUS", "")
            n = len(notify.got)
            wait_until(lambda: sum("WATCHDOG" in f for _, f in notify.drain()[n:]) >= 10, timeout_s=30,
                       what="WATCHDOG=1 after READY")
        assert notify.has("STOPPING", "1")
    finally:
        notify.close()


def test_a_ground_station_hears_the_autopilot_before_the_companion(tmp_path):
    """MAVSDK takes a system as connected on its first HEARTBEAT and learns that it is PX4 only from the
    autopilot's: the companion's HEARTBEAT must never reach a GCS first, nor while the vehicle is silent."""
    def source(m):
        return m.get_srcSystem(), m.get_srcComponent()

    with rig(tmp_path, start_vehicle=False) as (vehicle, daemon, ports):
        with RawClient(ports["gcs"]) as client:
            time.sleep(3.0)  # three companion heartbeat periods with the vehicle silent
            assert client.messages("HEARTBEAT") == []
            vehicle.start()
            assert source(client.wait_msg("HEARTBEAT")) == (1, 1)
            client.wait_msg("HEARTBEAT", lambda m: source(m) == (1, 191))  # and then the companion's
        for sysid in (246, 247, 248):  # ground stations that join later, at any phase of the two heartbeats
            with RawClient(ports["gcs"], sysid=sysid) as late:
                assert source(late.wait_msg("HEARTBEAT")) == (1, 1)
                late.wait_msg("HEARTBEAT", lambda m: source(m) == (1, 191))


def test_a_filter_stuck_past_its_budget_brakes_the_vehicle_while_relaying_and_heartbeats_go_on(tmp_path):
    """The filter runs on the control thread with a time budget: while it hangs, the event loop sends
    u = -k v on every tick, counts the overruns, and keeps relaying and sending heartbeats."""
    with rig(tmp_path) as (vehicle, daemon, ports), RawClient(ports["gcs"]) as client:
        client.wait_msg("ATTITUDE", timeout_s=30)
        _offboard_with(client, daemon, (0.0, 0.5, 0.0))
        real, stuck = daemon.safety_filter.filter, threading.Event()

        def hanging(*args, **kwargs):
            if stuck.is_set():
                time.sleep(0.5)  # far past the 20 ms budget, as the slack QP once was
            return real(*args, **kwargs)

        daemon.safety_filter.filter = hanging
        stuck.set()
        since = client.mark()
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            time.sleep(0.05)
        stuck.clear()
        assert daemon.counters.decision_overruns >= 20  # every tick while stuck braked
        assert len(client.messages("ATTITUDE", since)) > 20  # relaying went on
        assert any(m.get_srcComponent() == 191 for m in client.messages("HEARTBEAT", since))
        sp = vehicle.setpoint
        assert sp is not None and sp.accel_ned[1] <= 0.0  # the vehicle was told to brake, not the +0.5 asked
