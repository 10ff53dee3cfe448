"""Link fuzz: random, mutated and hostile frames on every link of a running daemon, judged by invariants.

`fuzz(seconds, seed)` runs the real `Daemon` in a thread of this process (an empty map, so the filter
passes every command and the daemon's own setpoints carry what came in), with a vehicle link and a
ground-station link on 127.0.0.1. A fake PX4 behind the vehicle link is armed in OFFBOARD (HEARTBEAT
1 Hz, ODOMETRY 50 Hz at rest) and records every frame that reaches it. One fuzzing thread sends, as fast
as it can, to the ground-station link and (a quarter of the frames) to the vehicle link:

* random bytes;
* frames of random messages of the daemon's dialect with random fields: hostile floats (NaN, +-inf,
  +-3.4e38, 1e30, 1e-30), integers over the field's range, random strings; random source ids (the
  vehicle's 1/1 and the companion's 1/191 among them); MAVLink 1 and 2;
* acceleration setpoints with hostile numbers (NaN, huge accelerations, yaw and yaw rate out of range, a
  target component of 0 or 250), so the daemon takes some and its own setpoints are judged too;
* mutations of valid frames (bit flips, truncation, a changed length byte), and bursts of one frame.

`FuzzReport.violations` lists every broken invariant:
- the daemon stays up: no task failure, no intercept error, no stop; its heartbeat reaches the vehicle
  at least every HEARTBEAT_GAP_S;
- what reaches the vehicle moves it only through the daemon's filtered setpoints and the relay rows of
  the policy table (judged on each received frame against the literal lists below, not on the table):
  no attitude target, manual control, RC override or global setpoint; commands only of SAFE_COMMANDS;
  DO_SET_MODE and SET_MODE only to OFFBOARD, AUTO.LAND / TAKEOFF / LOITER; no parameter write of a
  protected prefix; FTP reads only; no estimate input; nothing that does not decode but the three ids the
  table relays undecoded (RELAYED_UNDECODED);
- every SET_POSITION_TARGET_LOCAL_NED that reaches the vehicle is the daemon's: to 1/1, LOCAL_NED,
  acceleration only, finite, inside the 5 m/s^2 box, yaw and yaw rate ignored or in range.

`python -m sitl_tests.link_fuzz --seconds 120` is the long run and also prints the process's resident
memory after warm-up and at the end; the test suite runs a few seconds.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import random
import socket
import threading
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v10 import ardupilotmega as mav1
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import config_from_dict
from companion.daemon import Daemon
from companion.link.frames import FrameSplitter
from filter import EllipsoidSet

HEARTBEAT_GAP_S = 3.0
HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e30, -1e30, 1e-30, 0.0, 21196.0, 260.0)
#: Commands that may reach the armed vehicle (the relay rows, stated independently of the table).
SAFE_COMMANDS = frozenset({
    512, 511, 510, 520, 519, 521, 522, 525, 527, 528, 2504, 2505, 401,  # requests, prearm checks
    2000, 2001, 2500, 2501, 2502, 2503, 530, 531, 532, 203, 202, 2003, 206, 214, 1000, 1001,  # camera, gimbal
    2510, 2511, 224,  # logging, mission item pointer
    400, 21, 22, 193, 185,  # arm (checked below), land, take-off, pause (checked below), flight termination
    176, 262,  # DO_SET_MODE, DO_SET_STANDARD_MODE (checked below)
})
MOVING_MESSAGES = frozenset({"SET_ATTITUDE_TARGET", "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE",
                             "SET_POSITION_TARGET_GLOBAL_INT", "SERIAL_CONTROL", "PARAM_MAP_RC"})
ESTIMATE_INPUTS = frozenset({"VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "ODOMETRY", "ATT_POS_MOCAP",
                             "SET_GPS_GLOBAL_ORIGIN", "SET_HOME_POSITION", "DISTANCE_SENSOR", "OPTICAL_FLOW_RAD",
                             "BATTERY_STATUS", "LANDING_TARGET", "FOLLOW_TARGET", "ADSB_VEHICLE", "HIL_GPS"})
PROTECTED_PREFIXES = ("COM_", "NAV_", "EKF2_", "CBRK_", "MPC_", "MAV_", "SYS_", "BAT", "SENS_", "CAL_", "MC_",
                      "CA_", "GF_", "CP_")
FTP_READS = frozenset({0, 1, 2, 3, 4, 5, 14, 15})
#: COMMAND_CANCEL, PLAY_TUNE_V2, REQUEST_EVENT: not in the daemon's dialect, relayed by id (PX4 checks their CRC).
RELAYED_UNDECODED = frozenset({80, 400, 412})
ACCEL_ONLY_MASK = 3135
YAW_BITS = 0b1100_0000_0000


@dataclass
class FuzzReport:
    seconds: float
    frames_sent: int = 0
    frames_at_vehicle: int = 0
    daemon_setpoints: int = 0
    relayed_kinds: dict = field(default_factory=dict)
    refused_kinds: dict = field(default_factory=dict)
    violations: list = field(default_factory=list)
    rss_mb: tuple = ()

    def line(self) -> str:
        return (f"link fuzz {self.seconds:g} s: {self.frames_sent} frames sent, {self.frames_at_vehicle} reached the "
                f"vehicle ({self.daemon_setpoints} daemon setpoints), {sum(self.refused_kinds.values())} refused "
                f"in {len(self.refused_kinds)} rows, {len(self.violations)} violations"
                + (f"; RSS {self.rss_mb[0]:.0f} MB after warm-up, {self.rss_mb[1]:.0f} MB at the end"
                   if self.rss_mb else ""))


def judge_at_vehicle(msg, frame) -> str | None:
    """Why a frame that reached the vehicle breaks an invariant (module docstring), or None."""
    kind = msg.get_type()
    if kind in MOVING_MESSAGES or kind in ESTIMATE_INPUTS:
        return f"{kind} reached the vehicle"
    if kind == "SET_POSITION_TARGET_LOCAL_NED":
        acc = (msg.afx, msg.afy, msg.afz)
        if (msg.target_system, msg.target_component) != (1, 1) or msg.coordinate_frame != 1 \
                or msg.type_mask | YAW_BITS != ACCEL_ONLY_MASK | YAW_BITS:
            return f"a setpoint not the daemon's: target {msg.target_system}/{msg.target_component} mask {msg.type_mask}"
        if not all(math.isfinite(a) and abs(a) <= 5.0 + 1e-6 for a in acc):
            return f"a setpoint outside the box: {acc}"
        if not msg.type_mask & 0b0100_0000_0000 and not abs(msg.yaw) <= 2 * math.pi:
            return f"a setpoint with yaw {msg.yaw}"
        if not msg.type_mask & 0b1000_0000_0000 and not abs(msg.yaw_rate) <= math.radians(1800):
            return f"a setpoint with yaw rate {msg.yaw_rate}"
        return None
    if kind in ("COMMAND_LONG", "COMMAND_INT"):
        p1, p2, p3 = float(msg.param1), float(msg.param2), float(msg.param3)
        if msg.command not in SAFE_COMMANDS:
            return f"command {msg.command} reached the vehicle"
        if msg.command == 400 and p1 > 0.5 and math.isfinite(p2) and round(p2) == 21196:
            return "a forced arm reached the vehicle"
        if msg.command == 193 and not (math.isfinite(p1) and round(p1) == 0):
            return "a continue reached the vehicle"
        if msg.command == 176 and not (math.isfinite(p1) and math.isfinite(p2) and _allowed_mode(
                int(p1), int(p2), int(p3) if math.isfinite(p3) else None)):
            return f"DO_SET_MODE {p1}/{p2}/{p3} reached the vehicle"
        if msg.command == 262 and not (math.isfinite(p1) and round(p1) in (7, 8)):  # standard LAND / TAKEOFF
            return f"DO_SET_STANDARD_MODE {p1} reached the vehicle"
        return None
    if kind == "SET_MODE" and not _allowed_mode(msg.base_mode, msg.custom_mode >> 16, msg.custom_mode >> 24):
        return f"SET_MODE {msg.base_mode}/{msg.custom_mode} reached the vehicle"
    if kind in ("PARAM_SET", "PARAM_EXT_SET") and str(msg.param_id).startswith(PROTECTED_PREFIXES):
        return f"a write of {msg.param_id} reached the vehicle"
    if kind == "FILE_TRANSFER_PROTOCOL" and msg.payload[3] not in FTP_READS:
        return f"FTP opcode {msg.payload[3]} reached the vehicle"
    return None


def _allowed_mode(base: int, main: int, sub: int | None) -> bool:
    """A PX4 mode request that may pass: custom-mode bit, OFFBOARD (6), or AUTO (4) with TAKEOFF, LOITER, LAND."""
    return bool(base & 1) and (main & 0xFF == 6 or main & 0xFF == 4 and sub is not None and sub & 0xFF in (2, 3, 6))


def _random_value(rng: random.Random, ftype: str, length: int):
    def one():
        if ftype in ("float", "double"):
            return rng.choice(HOSTILE_FLOATS) if rng.random() < 0.5 else rng.uniform(-1e4, 1e4)
        if ftype == "char":
            return bytes(rng.randrange(0, 256) for _ in range(rng.randrange(0, max(length, 1) + 1)))
        bits = int("".join(c for c in ftype if c.isdigit()) or 8)
        if ftype.startswith("int"):
            return rng.randrange(-(1 << (bits - 1)), 1 << (bits - 1))
        return rng.randrange(0, 1 << bits)

    if ftype == "char":
        return one()
    return [one() for _ in range(length)] if length else one()


def random_message(rng: random.Random, dialect, exclude: frozenset = frozenset()):
    cls = rng.choice([c for c in dialect.mavlink_map.values() if c.msgname not in exclude])
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    return cls(*[_random_value(rng, t, lengths[n]) for n, t in zip(cls.fieldnames, cls.fieldtypes)])


def random_frame(rng: random.Random, vehicle_side: bool = False) -> bytes:
    """One datagram of fuzz (module docstring). On the vehicle's side no HEARTBEAT is forged: the daemon takes
    the vehicle's arming from its link, and a forged "disarmed" would make the disarmed-only rows pass."""
    roll = rng.random()
    if roll < 0.1:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
    if roll < 0.2:  # a pilot's acceleration setpoint with hostile numbers: the daemon takes some
        acc = [rng.choice(HOSTILE_FLOATS) if rng.random() < 0.3 else rng.uniform(-20, 20) for _ in range(3)]
        mask = ACCEL_ONLY_MASK & ~(YAW_BITS if rng.random() < 0.5 else 0)
        yaw = [rng.choice(HOSTILE_FLOATS) if rng.random() < 0.5 else rng.uniform(-7, 7) for _ in range(2)]
        return mav2.MAVLink_set_position_target_local_ned_message(
            0, 1, rng.choice((1, 0, 250)), 1, mask, 0, 0, 0, 0, 0, 0, *acc, *yaw).pack(mav2.MAVLink(None, 255, 190))
    v1 = roll < 0.3
    dialect = mav1 if v1 else mav2
    src = rng.choice([(255, 190), (1, 1), (1, 191), (rng.randrange(256), rng.randrange(256))])
    for _ in range(20):
        try:
            exclude = frozenset({"HEARTBEAT"}) if vehicle_side else frozenset()
            raw = bytearray(random_message(rng, dialect, exclude).pack(dialect.MAVLink(None, *src)))
            break
        except Exception:  # noqa: BLE001 - a field value the packer refuses (v1 has no room for an id): another
            continue
    else:
        return b""
    if rng.random() < 0.2:  # mutate
        how = rng.randrange(3)
        if how == 0:
            for _ in range(rng.randrange(1, 4)):
                raw[rng.randrange(len(raw))] ^= 1 << rng.randrange(8)
        elif how == 1:
            raw = raw[: rng.randrange(1, len(raw))]
        else:
            raw[1] = rng.randrange(256)
    return bytes(raw)


class _FakeVehicle:
    """An armed PX4 in OFFBOARD at rest, 1/1: heartbeats and odometry out, every frame in recorded."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.port = self.sock.getsockname()[1]
        self.daemon_addr = None
        self.received: list[tuple[float, bytes]] = []
        self.mav = mav2.MAVLink(None, 1, 1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-px4", daemon=True)

    def start(self) -> _FakeVehicle:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.sock.close()

    def send(self, raw: bytes) -> None:
        if self.daemon_addr is not None:
            self.sock.sendto(raw, self.daemon_addr)

    def _run(self) -> None:
        next_hb = next_odom = time.monotonic()
        nan21 = [math.nan] * 21
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb += 1.0
                self.send(mav2.MAVLink_heartbeat_message(2, 12, 128 | 1, 6 << 16, 4, 3).pack(self.mav))
            if now >= next_odom:
                next_odom += 0.02
                self.send(mav2.MAVLink_odometry_message(int(now * 1e6), 1, 1, 0, 0, -1.5, [1, 0, 0, 0], 0, 0, 0,
                                                        0, 0, 0, nan21, nan21, 0, 3, 100).pack(self.mav))
            try:
                data, addr = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            self.daemon_addr = addr
            self.received.append((time.monotonic(), data))


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 1e6


def fuzz(seconds: float, seed: int = 0, measure_memory: bool = False, **config_overrides) -> FuzzReport:
    """Fuzz a running daemon for `seconds` (module docstring); config_overrides: config sections to add."""
    rng = random.Random(seed)
    vehicle = _FakeVehicle().start()
    gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs_sock.bind(("127.0.0.1", 0))
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    gcs_port = probe.getsockname()[1]
    probe.close()
    cfg = config_from_dict({"vehicle": {"url": f"udpout:127.0.0.1:{vehicle.port}"},
                            "ground_stations": [{"name": "gcs", "url": f"udpin:127.0.0.1:{gcs_port}"}],
                            "map": {"source": "none"}, **config_overrides})
    daemon = Daemon(cfg, EllipsoidSet.empty())
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    errors: list[BaseException] = []

    def run():
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(daemon.run(stop))
        except BaseException as exc:  # noqa: BLE001 - reported as a violation
            errors.append(exc)

    thread = threading.Thread(target=run, name="daemon", daemon=True)
    thread.start()
    report = FuzzReport(seconds)
    try:
        deadline = time.monotonic() + 10
        while vehicle.daemon_addr is None and time.monotonic() < deadline:
            time.sleep(0.01)
        gcs_sock.sendto(mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav2.MAVLink(None, 255, 190)),
                        ("127.0.0.1", gcs_port))
        time.sleep(0.5)
        rss_start = _rss_mb() if measure_memory else 0.0
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            to_vehicle = rng.random() < 0.25
            raw = random_frame(rng, vehicle_side=to_vehicle)
            if not raw:
                continue
            for _ in range(rng.randrange(1, 20) if rng.random() < 0.02 else 1):  # now and then a burst
                if to_vehicle:
                    vehicle.send(raw)
                else:
                    gcs_sock.sendto(raw, ("127.0.0.1", gcs_port))
                report.frames_sent += 1
        time.sleep(0.5)  # the last frames through
        if measure_memory:
            report.rss_mb = (rss_start, _rss_mb())
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(20)
        vehicle.stop()
        gcs_sock.close()
    _judge(report, daemon, vehicle.received, errors, thread.is_alive())
    return report


def _judge(report: FuzzReport, daemon: Daemon, received, errors, stuck: bool) -> None:
    v = report.violations
    if errors or stuck:
        v.append(f"the daemon stopped: {errors or 'it did not stop when asked'}")
    if daemon.counters.task_failures:
        v.append(f"task failures {daemon.counters.task_failures}")
    if daemon.relay.counters.intercept_errors:
        v.append(f"{daemon.relay.counters.intercept_errors} intercept errors")
    report.refused_kinds = dict(daemon.counters.refused)
    heartbeats = []
    for t, raw in received:
        for frame in FrameSplitter().feed(raw, final=True):
            report.frames_at_vehicle += 1
            msg = frame.message()
            if msg is None:
                if frame.msgid not in RELAYED_UNDECODED:
                    v.append(f"a frame of id {frame.msgid} that does not decode reached the vehicle")
                continue
            kind = msg.get_type()
            if (frame.src_system, frame.src_component) == (1, 191) and kind == "HEARTBEAT":
                heartbeats.append(t)
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                report.daemon_setpoints += 1
            report.relayed_kinds[kind] = report.relayed_kinds.get(kind, 0) + 1
            why = judge_at_vehicle(msg, frame)
            if why is not None:
                v.append(why)
    gaps = [b - a for a, b in zip(heartbeats, heartbeats[1:])]
    if len(heartbeats) < 2 or max(gaps) > HEARTBEAT_GAP_S:
        v.append(f"the daemon's heartbeat stalled: {len(heartbeats)} heartbeats, largest gap "
                 f"{max(gaps, default=math.inf):.1f} s")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl_tests.link_fuzz", description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=120.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    report = fuzz(args.seconds, args.seed, measure_memory=True)
    print(report.line())
    for why in sorted(set(report.violations)):
        print("  violation:", why)
    print("  reached the vehicle:", dict(sorted(report.relayed_kinds.items())))
    print("  refused:", dict(sorted(report.refused_kinds.items())))
    return 1 if report.violations else 0


if __name__ == "__main__":
    raise SystemExit(main())
