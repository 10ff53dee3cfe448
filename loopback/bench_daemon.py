"""`safer-splat bench daemon`: setpoint latency added by the daemon (GCS in -> vehicle out).

Two processes, one per core of the companion CPU:

* the **server** (a spawned child) runs the real `Daemon` (vehicle `udpout` and GCS `udpin` links on
  127.0.0.1, the `wall` scene's map) in its own asyncio loop. On a command from the driver it swaps
  `daemon.relay.intercept` between the daemon's interceptor and "take nothing": the second is the
  *plain relay path*, the same `Relay`, the same links and the same background tasks (heartbeat,
  telemetry, an idle safety tick), only without interception and filtering;
* the **driver** (this process) plays both peers from one thread with non-blocking sockets: the
  vehicle (HEARTBEAT 1 Hz and ODOMETRY 50 Hz from 1/1, LOCAL_NED position 23 m south of the wall, at
  rest, so the filter passes every command unchanged) and the GCS (acceleration-only setpoints,
  type_mask 3135, target 1/1, at 50 Hz). Other traffic is NAMED_VALUE_FLOAT, half broadcast by the
  GCS towards the vehicle, half by the vehicle towards the GCS, `--other-rate` msg/s in all.

Why two processes: sharing one interpreter (threads) would make the daemon's loop and the peers'
timestamping wait on each other's GIL, which adds latency that is neither the daemon's nor the
relay's; in its own process the daemon runs as it does on the drone. Send and receive times are
both taken in the driver with `time.perf_counter`, so no clock crosses a process boundary; the
driver runs with its garbage collector off (its pauses are not the daemon's). The daemon process is
left exactly as deployed.

Correlation: the daemon re-packs setpoints (its own sequence, time_boot_ms, component 191), so each
setpoint carries a unique (afx, afy), multiples of 1/1024 m/s^2 in [0.5, 1.5) (exact in float32);
far from obstacles the filter returns them bit for bit. A setpoint's latency is from just before its
sendto at the GCS socket to its first arrival, with the same accelerations, at the vehicle socket
(the safety tick re-sends the held command at 50 Hz; those repeats are counted, not timed).

The two paths alternate in `--rounds` segments (daemon first), `--seconds` in all per path, so slow
drift of the machine's load hits both. Between segments traffic stops, in-flight frames drain and
the mode is switched while the vehicle telemetry keeps flowing. Messages lost = sent - received at
the far peer, per stream and per path.
"""

from __future__ import annotations

import gc
import json
import math
import multiprocessing as mp
import select
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

SETPOINT_HZ = 50.0
ODOMETRY_HZ = 50.0
HEARTBEAT_HZ = 1.0
UPLINK_SHARE = 0.5  # share of --other-rate sent by the GCS towards the vehicle; the rest comes back
SCENE = "wall"
VEHICLE_POS_NED = (-20.0, 0.0, -1.5)  # the wall's face is at x = 2.95 m: 23 m away, at rest
GCS_ID = (245, 190)
VEHICLE_ID = (1, 1)
COMPANION_COMP = 191
ACCEL_ONLY_MASK = 3135
TARGET_ADDED_P99_MS = 3.0
TARGET_OTHER_RATE_HZ = 1000.0  # judged with 1 % slack: segment edges cut a few messages
DRAIN_S = 0.3
SETTLE_S = 0.3
WARMUP_S = 1.0
IDLE_WAIT_S = 10.0

_MSG_HEARTBEAT, _MSG_SETPOINT, _MSG_NAMED_FLOAT, _MSG_ODOMETRY = 0, 84, 251, 331
_SETPOINT_LEN = 53  # SET_POSITION_TARGET_LOCAL_NED payload; MAVLink 2 trims trailing zeros
_SP_STRUCT = struct.Struct("<I11fHBBB")  # time_boot_ms, x..yaw_rate, type_mask, target sys/comp, frame


def setpoint_accel(i: int) -> tuple[float, float]:
    """The unique (afx, afy) of setpoint number i (float32-exact, never (0, 0))."""
    return 0.5 + ((i >> 10) & 1023) / 1024.0, 0.5 + (i & 1023) / 1024.0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- the server: the daemon in its own process ---------------------------------------------------


def _snapshot(daemon) -> dict:
    return {
        "daemon": {k: v for k, v in vars(daemon.counters).items() if not isinstance(v, dict)},
        "refused": sum(daemon.counters.refused.values()),
        "state": daemon.core.machine.state.value,
        "relay": daemon.relay.counters.as_dict(),
        "links": {name: ep.counters.as_dict() for name, ep in daemon.relay.endpoints.items()},
    }


def _serve(vehicle_port: int, conn) -> None:
    import asyncio

    from companion.config import config_from_dict
    from companion.daemon import Daemon
    from companion.perception.map_source import load_map
    from companion.service.logging_setup import configure_logging

    configure_logging("error", stream=sys.stderr)  # keep the figures' stdout clean
    gcs_port = _free_udp_port()
    cfg = config_from_dict({
        "vehicle": {"url": f"udpout:127.0.0.1:{vehicle_port}"},
        "ground_stations": [{"name": "gcs", "url": f"udpin:127.0.0.1:{gcs_port}"}],
        "map": {"source": "scene", "scene": SCENE},
    })
    daemon = Daemon(cfg, load_map("scene", scene=SCENE))

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        task = asyncio.create_task(daemon.run(stop))
        while not daemon.links_up:
            await asyncio.sleep(0.01)
        modes = {"daemon": daemon.relay.intercept, "relay": lambda frame, endpoint: False}

        async def set_mode(mode: str) -> dict:
            daemon.relay.intercept = modes[mode]
            return _snapshot(daemon)

        def commands() -> None:  # the pipe is only touched from this thread
            conn.send({"gcs_port": gcs_port, "map_size": daemon.safety_filter.map_size})
            while True:
                cmd, arg = conn.recv()
                if cmd == "stop":
                    loop.call_soon_threadsafe(stop.set)
                    return
                conn.send(asyncio.run_coroutine_threadsafe(set_mode(arg), loop).result())

        thread = threading.Thread(target=commands, daemon=True)
        thread.start()
        await task
        conn.send(_snapshot(daemon))

    asyncio.run(main())


# -- the driver: vehicle and GCS peers ----------------------------------------------------------


class _Ticker:
    """Sends at `rate_hz` on a fixed schedule from `start`, catching up after a stall."""

    def __init__(self, rate_hz: float, start: float):
        self.period = 1.0 / rate_hz if rate_hz > 0 else math.inf
        self.start, self.n = start, 0

    @property
    def next(self) -> float:
        return self.start + self.n * self.period


@dataclass
class _PathStats:
    seconds: float = 0.0
    sp_sent: int = 0
    sp_matched: int = 0
    sp_exact: int = 0
    sp_repeats: int = 0
    sp_brakes: int = 0
    sp_unmatched: int = 0
    sp_from_daemon: int = 0
    sp_from_gcs: int = 0
    up_sent: int = 0
    up_received: int = 0
    down_sent: int = 0
    down_received: int = 0
    latencies: list = field(default_factory=list)
    latency_index: list = field(default_factory=list)  # the setpoint's number within its segment
    counters: list = field(default_factory=list)  # (before, after) server snapshots per segment


class _Peers:
    def __init__(self):
        from pymavlink.dialects.v20 import common as mavlink

        self.mavlink = mavlink
        self.vsock = self._socket()
        self.gsock = self._socket()
        self.vmav = mavlink.MAVLink(None, srcSystem=VEHICLE_ID[0], srcComponent=VEHICLE_ID[1])
        self.gmav = mavlink.MAVLink(None, srcSystem=GCS_ID[0], srcComponent=GCS_ID[1])
        self.daemon_vehicle_addr = None  # learned from the daemon's first datagram (its heartbeat)
        self.gcs_addr = None
        self.t0 = time.perf_counter()
        self.tickers = {k: _Ticker(r, self.t0) for k, r in
                        (("odometry", ODOMETRY_HZ), ("heartbeat", HEARTBEAT_HZ), ("gcs_heartbeat", HEARTBEAT_HZ))}
        self.sp_index = 0
        self.pending: dict[tuple[float, float], float] = {}
        self.matched: set[tuple[float, float]] = set()
        self.path: _PathStats | None = None
        self.telemetry = {"odometry_sent": 0, "odometry_received": 0, "heartbeat_sent": 0, "heartbeat_received": 0,
                          "daemon_own_to_gcs": 0, "daemon_own_to_vehicle": 0}
        self.tx_errors = 0

    @staticmethod
    def _socket() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        return s

    def close(self) -> None:
        self.vsock.close()
        self.gsock.close()

    # sending

    def _send(self, sock, raw: bytes, addr) -> bool:
        if addr is None:
            return False
        try:
            sock.sendto(raw, addr)
            return True
        except OSError:
            self.tx_errors += 1
            return False

    def _to_daemon_from_vehicle(self, msg) -> bool:
        return self._send(self.vsock, msg.pack(self.vmav), self.daemon_vehicle_addr)

    def _to_daemon_from_gcs(self, msg) -> bool:
        return self._send(self.gsock, msg.pack(self.gmav), self.gcs_addr)

    def _ms(self) -> int:
        return int((time.perf_counter() - self.t0) * 1000) & 0xFFFFFFFF

    def _send_due(self, now: float) -> None:
        m = self.mavlink

        def due(name: str) -> bool:  # one frame of this stream is due now; a stopped stream is never due
            tk = self.tickers.get(name)
            if tk is None or tk.next > now:
                return False
            tk.n += 1
            return True

        while due("odometry"):
            msg = m.MAVLink_odometry_message(
                self._ms() * 1000, m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_LOCAL_NED, *VEHICLE_POS_NED, [1.0, 0.0, 0.0, 0.0],
                0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [math.nan] * 21, [math.nan] * 21, 0, m.MAV_ESTIMATOR_TYPE_VIO, 100)
            self.telemetry["odometry_sent"] += self._to_daemon_from_vehicle(msg)
        while due("heartbeat"):
            msg = m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, m.MAV_STATE_ACTIVE, 3)
            self.telemetry["heartbeat_sent"] += self._to_daemon_from_vehicle(msg)
        while due("gcs_heartbeat"):
            self._to_daemon_from_gcs(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        p = self.path
        if p is None:
            return
        while due("setpoint"):
            afx, afy = setpoint_accel(self.sp_index)
            self.sp_index += 1
            raw = m.MAVLink_set_position_target_local_ned_message(
                self._ms(), 1, 1, m.MAV_FRAME_LOCAL_NED, ACCEL_ONLY_MASK, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                afx, afy, 0.0, 0.0, 0.0).pack(self.gmav)
            sent_at = time.perf_counter()
            if self._send(self.gsock, raw, self.gcs_addr):
                self.pending[(afx, afy)] = sent_at
                p.sp_sent += 1
        while due("uplink"):
            msg = m.MAVLink_named_value_float_message(self._ms(), b"bench_up", float(p.up_sent))
            p.up_sent += self._to_daemon_from_gcs(msg)
        while due("downlink"):
            msg = m.MAVLink_named_value_float_message(self._ms(), b"bench_dn", float(p.down_sent))
            p.down_sent += self._to_daemon_from_vehicle(msg)

    # receiving

    def _drain(self, sock) -> list:
        got = []
        while True:
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return got
            except OSError:  # ICMP port unreachable reported on a UDP socket: keep reading
                continue
            got.append((time.perf_counter(), data, addr))

    def _on_vehicle_rx(self, t: float, data: bytes, addr) -> None:
        if len(data) < 12 or data[0] != 0xFD:
            return
        if self.daemon_vehicle_addr is None:
            self.daemon_vehicle_addr = addr
        src = (data[5], data[6])
        msgid = data[7] | data[8] << 8 | data[9] << 16
        p = self.path
        if msgid == _MSG_SETPOINT:
            payload = data[10:10 + data[1]].ljust(_SETPOINT_LEN, b"\0")
            f = _SP_STRUCT.unpack_from(payload)
            key = (f[7], f[8])
            sent_at = self.pending.pop(key, None)
            if p is None:
                return
            if sent_at is not None:
                self.matched.add(key)
                p.sp_matched += 1
                p.latencies.append(t - sent_at)
                p.latency_index.append(self.sp_index_in_segment(sent_at))
                exact = f[9] == 0.0 and f[12] == ACCEL_ONLY_MASK and f[13:16] == (1, 1, 1)  # LOCAL_NED
                p.sp_exact += exact
                if src == GCS_ID:
                    p.sp_from_gcs += 1
                elif src == (VEHICLE_ID[0], COMPANION_COMP):
                    p.sp_from_daemon += 1
            elif key in self.matched:
                p.sp_repeats += 1  # the safety tick re-sending the held command
            elif f[7] == 0.0 and f[8] == 0.0 and f[9] == 0.0:
                p.sp_brakes += 1  # braking at rest after the stream stopped: u = -k v = 0
            else:
                p.sp_unmatched += 1
        elif msgid == _MSG_NAMED_FLOAT and src == GCS_ID and p is not None:
            p.up_received += 1
        elif src[1] == COMPANION_COMP:
            self.telemetry["daemon_own_to_vehicle"] += 1

    def _on_gcs_rx(self, t: float, data: bytes, addr) -> None:
        if len(data) < 12 or data[0] != 0xFD:
            return
        src = (data[5], data[6])
        msgid = data[7] | data[8] << 8 | data[9] << 16
        if src == VEHICLE_ID:
            if msgid == _MSG_NAMED_FLOAT:
                if self.path is not None:
                    self.path.down_received += 1
            elif msgid == _MSG_ODOMETRY:
                self.telemetry["odometry_received"] += 1
            elif msgid == _MSG_HEARTBEAT:
                self.telemetry["heartbeat_received"] += 1
        elif src[1] == COMPANION_COMP:
            self.telemetry["daemon_own_to_gcs"] += 1

    def pump(self, until: float, conn=None):
        """Send what is due and receive until `until` (or, with conn, until the server replies)."""
        socks = [self.vsock, self.gsock]
        if conn is not None:
            socks.append(conn)
        while True:
            now = time.perf_counter()
            if now >= until:
                return None
            self._send_due(now)
            nxt = min([tk.next for tk in self.tickers.values()] + [until])
            ready, _, _ = select.select(socks, [], [], max(0.0, nxt - time.perf_counter()))
            for sock in ready:
                if sock is self.vsock:
                    for item in self._drain(sock):
                        self._on_vehicle_rx(*item)
                elif sock is self.gsock:
                    for item in self._drain(sock):
                        self._on_gcs_rx(*item)
                else:
                    return conn.recv()

    def sp_index_in_segment(self, sent_at: float) -> int:
        return round((sent_at - self.tickers["setpoint"].start) * SETPOINT_HZ) if "setpoint" in self.tickers else -1

    def start_traffic(self, path: _PathStats, other_rate_hz: float) -> None:
        now = time.perf_counter()
        self.tickers["setpoint"] = _Ticker(SETPOINT_HZ, now)
        self.tickers["uplink"] = _Ticker(other_rate_hz * UPLINK_SHARE, now)
        self.tickers["downlink"] = _Ticker(other_rate_hz * (1.0 - UPLINK_SHARE), now)
        self.path = path

    def stop_traffic(self) -> None:
        for k in ("setpoint", "uplink", "downlink"):
            self.tickers.pop(k, None)


def _percentiles_ms(lat: list) -> dict:
    if not lat:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None, "mean_ms": None}
    a = np.asarray(lat) * 1e3
    return {"p50_ms": round(float(np.percentile(a, 50)), 4), "p99_ms": round(float(np.percentile(a, 99)), 4),
            "max_ms": round(float(a.max()), 4), "mean_ms": round(float(a.mean()), 4)}


def _counter_delta(pairs: list, section: str) -> dict:
    out: dict = {}
    for before, after in pairs:
        if section == "links":
            for name, c in after["links"].items():
                d = out.setdefault(name, {})
                for k in ("drops", "rx_drops", "unsent", "tx_errors", "crc_errors"):
                    d[k] = d.get(k, 0) + c[k] - before["links"][name][k]
        else:
            for k, v in after[section].items():
                out[k] = out.get(k, 0) + v - before[section][k]
    return out


def _path_report(p: _PathStats) -> dict:
    secs = p.seconds or math.nan
    other_sent = p.up_sent + p.down_sent
    other_received = p.up_received + p.down_received
    r = {
        "seconds": round(p.seconds, 3),
        **_percentiles_ms(p.latencies),
        "slowest": [{"ms": round(p.latencies[i] * 1e3, 3), "setpoint_in_segment": p.latency_index[i]}
                    for i in np.argsort(p.latencies)[::-1][:8]],
        "setpoints": {"sent": p.sp_sent, "received": p.sp_matched, "lost": p.sp_sent - p.sp_matched,
                      "exact_accel": p.sp_exact, "from_daemon": p.sp_from_daemon, "from_gcs": p.sp_from_gcs,
                      "tick_repeats": p.sp_repeats, "brake_commands": p.sp_brakes, "unmatched": p.sp_unmatched,
                      "rate_hz": round(p.sp_sent / secs, 1)},
        "other_gcs_to_vehicle": {"sent": p.up_sent, "received": p.up_received, "lost": p.up_sent - p.up_received},
        "other_vehicle_to_gcs": {"sent": p.down_sent, "received": p.down_received,
                                 "lost": p.down_sent - p.down_received},
        "other": {"sent": other_sent, "received": other_received, "lost": other_sent - other_received,
                  "sent_rate_hz": round(other_sent / secs, 1), "relayed_rate_hz": round(other_received / secs, 1)},
        "relay_counters": _counter_delta(p.counters, "relay"),
        "daemon_counters": _counter_delta(p.counters, "daemon"),
        "link_counters": _counter_delta(p.counters, "links"),
    }
    return r


def run(seconds: float = 10.0, other_rate_hz: float = 1000.0, rounds: int = 5, as_json: bool = False,
        quiet: bool = False) -> dict:
    """Run the benchmark and print its figures; returns the report."""
    if seconds <= 0 or other_rate_hz < 0 or rounds < 1:
        raise ValueError("seconds must be > 0, other rate >= 0 and rounds >= 1")
    peers = _Peers()
    ctx = mp.get_context("spawn")
    conn, child_conn = ctx.Pipe()
    proc = ctx.Process(target=_serve, args=(peers.vsock.getsockname()[1], child_conn), daemon=True)
    proc.start()
    paths = {"daemon": _PathStats(), "relay": _PathStats()}
    stopped = False
    gc_was_enabled = gc.isenabled()
    gc.disable()  # the driver's own collector pauses would be timed as latency of both paths
    try:
        if not conn.poll(60):
            raise RuntimeError("the daemon process did not start within 60 s")
        hello = conn.recv()
        peers.gcs_addr = ("127.0.0.1", hello["gcs_port"])
        deadline = time.perf_counter() + 20
        while peers.daemon_vehicle_addr is None:  # its first heartbeat tells us where it sends from
            peers.pump(time.perf_counter() + 0.05)
            if time.perf_counter() > deadline:
                raise RuntimeError("no datagram from the daemon's vehicle link within 20 s")
        peers.tickers = {k: _Ticker(1.0 / tk.period, time.perf_counter()) for k, tk in peers.tickers.items()}
        peers.pump(time.perf_counter() + WARMUP_S)  # routes learnt, GCS peer known, odometry fresh
        segment = seconds / rounds
        for _ in range(rounds):
            for name in ("daemon", "relay"):
                p = paths[name]
                if not quiet:
                    print(f"bench daemon: {name} path, {segment:.1f} s ...", file=sys.stderr, flush=True)
                conn.send(("mode", name))
                before = peers.pump(math.inf, conn)
                peers.pump(time.perf_counter() + SETTLE_S)  # fresh odometry in the daemon before setpoints
                t_start = time.perf_counter()
                peers.start_traffic(p, other_rate_hz)
                peers.pump(t_start + segment)
                p.seconds += time.perf_counter() - t_start
                peers.stop_traffic()
                peers.pump(time.perf_counter() + DRAIN_S)  # in-flight frames still count for this path
                # The daemon holds the last command, then brakes, for setpoint_timeout_s + brake_hover_s
                # after the stream stops: that belongs to its path, and must not run into the baseline.
                idle_by = time.perf_counter() + IDLE_WAIT_S
                while True:
                    conn.send(("mode", name))  # a no-op switch: the counters (and state) now
                    after = peers.pump(math.inf, conn)
                    if after["state"] == "idle" or time.perf_counter() > idle_by:
                        break
                    peers.pump(time.perf_counter() + 0.1)
                peers.path = None
                peers.pending.clear()
                p.counters.append((before, after))
        # The vehicle's telemetry stops and drains before the daemon does: a frame sent into a daemon that is
        # shutting down is not a relay loss.
        peers.tickers.clear()
        peers.pump(time.perf_counter() + DRAIN_S)
        conn.send(("stop", None))
        stopped = True
        final = peers.pump(time.perf_counter() + 20, conn)
    finally:
        if gc_was_enabled:
            gc.enable()
        if not stopped and proc.is_alive():
            try:
                conn.send(("stop", None))
            except OSError:
                pass
        proc.join(20)
        if proc.is_alive():
            proc.terminate()
            proc.join(5)
        peers.close()

    d, r = _path_report(paths["daemon"]), _path_report(paths["relay"])
    added = {k: (round(d[k] - r[k], 4) if d[k] is not None and r[k] is not None else None)
             for k in ("p50_ms", "p99_ms")}
    tel = peers.telemetry
    other_rate = min(d["other"]["relayed_rate_hz"], r["other"]["relayed_rate_hz"])
    lost = d["setpoints"]["lost"] + d["other"]["lost"] + r["setpoints"]["lost"] + r["other"]["lost"]
    report = {
        "parameters": {"seconds": seconds, "other_rate_hz": other_rate_hz, "rounds": rounds,
                       "segment_s": round(seconds / rounds, 3), "setpoint_hz": SETPOINT_HZ,
                       "odometry_hz": ODOMETRY_HZ, "uplink_share": UPLINK_SHARE, "scene": SCENE,
                       "map_size": hello["map_size"], "vehicle_position_ned_m": list(VEHICLE_POS_NED),
                       "transport": "udp 127.0.0.1, daemon in its own process"},
        "daemon": d,
        "relay": r,
        "added_p50_ms": added["p50_ms"],
        "added_p99_ms": added["p99_ms"],
        "vehicle_telemetry": {**tel, "odometry_lost": tel["odometry_sent"] - tel["odometry_received"],
                              "heartbeat_lost": tel["heartbeat_sent"] - tel["heartbeat_received"]},
        "driver_tx_errors": peers.tx_errors,
        "daemon_final": final["daemon"] if final else None,
        "target": {"added_p99_ms_max": TARGET_ADDED_P99_MS, "other_rate_hz_min": TARGET_OTHER_RATE_HZ,
                   "lost": 0,
                   "met": bool(added["p99_ms"] is not None and added["p99_ms"] <= TARGET_ADDED_P99_MS
                               and other_rate >= 0.99 * TARGET_OTHER_RATE_HZ and lost == 0)},
    }
    if as_json:
        print(json.dumps(report))
    elif not quiet:
        print(format_table(report))
    return report


def format_table(rep: dict) -> str:
    p = rep["parameters"]

    def ms(v):
        return f"{v:8.3f}" if v is not None else "     n/a"

    lines = [
        f"safer-splat bench daemon --seconds {p['seconds']:g} --other-rate {p['other_rate_hz']:g} "
        f"--rounds {p['rounds']}",
        f"setpoints {p['setpoint_hz']:g} Hz (accel only, GCS -> vehicle), odometry {p['odometry_hz']:g} Hz, "
        f"other traffic {p['other_rate_hz']:g} msg/s ({p['uplink_share']:.0%} GCS->vehicle), "
        f"map '{p['scene']}' {p['map_size']} Gaussians, {p['rounds']} alternating segments of {p['segment_s']:g} s",
        f"{'path':<8} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'sp sent':>8} {'sp lost':>8} {'exact':>6} "
        f"{'other sent':>10} {'other lost':>10} {'relayed/s':>9}",
    ]
    for name in ("daemon", "relay"):
        r = rep[name]
        sp, o = r["setpoints"], r["other"]
        lines.append(f"{name:<8} {ms(r['p50_ms'])} {ms(r['p99_ms'])} {ms(r['max_ms'])} {sp['sent']:>8} "
                     f"{sp['lost']:>8} {sp['exact_accel']:>6} {o['sent']:>10} {o['lost']:>10} "
                     f"{o['relayed_rate_hz']:>9.0f}")
    t = rep["vehicle_telemetry"]
    lines += [
        f"added by interception + filtering: p50 {ms(rep['added_p50_ms']).strip()} ms, "
        f"p99 {ms(rep['added_p99_ms']).strip()} ms",
        f"vehicle telemetry relayed: odometry {t['odometry_received']}/{t['odometry_sent']}, "
        f"heartbeat {t['heartbeat_received']}/{t['heartbeat_sent']}; "
        f"daemon setpoints modified by the filter: {rep['daemon']['daemon_counters'].get('setpoints_modified', 0)}",
        f"target: added p99 <= {rep['target']['added_p99_ms_max']:g} ms with >= "
        f"{rep['target']['other_rate_hz_min']:g} msg/s relayed, 0 lost: {'met' if rep['target']['met'] else 'NOT met'}",
    ]
    return "\n".join(lines)
