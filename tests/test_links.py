"""Real links on 127.0.0.1: a relay between two ground stations and a vehicle, TCP reconnects, a serial
device (a pty). The peers are plain sockets speaking pymavlink-packed MAVLink. Nothing here asserts on
speed: every wait is for a condition, with a generous timeout."""

from __future__ import annotations

import asyncio
import os
import socket
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.link.endpoints import SerialEndpoint, TcpClientEndpoint, UdpClientEndpoint, UdpServerEndpoint
from companion.link.router import Relay

from .fake_connections import hold_connects

pytestmark = pytest.mark.timeout(60)

LOCALHOST = "127.0.0.1"


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 45))


async def until(cond, timeout_s: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.005)


class Encoder:
    def __init__(self, sys_id: int, comp_id: int) -> None:
        self.mav = mav2.MAVLink(None, srcSystem=sys_id, srcComponent=comp_id)

    def pack(self, msg) -> bytes:
        raw = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return raw

    def heartbeat(self) -> bytes:
        return self.pack(mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))

    def command_long(self, ts: int, tc: int) -> bytes:
        return self.pack(mav2.MAVLink_command_long_message(ts, tc, 400, 0, 1, 0, 0, 0, 0, 0, 0))

    def attitude(self, i: int) -> bytes:
        return self.pack(mav2.MAVLink_attitude_message(i, 0.1, 0.2, 0.3, 0, 0, 0))

    def accel_setpoint(self, ts: int = 1, tc: int = 1, afx: float = 0.5) -> bytes:
        return self.pack(mav2.MAVLink_set_position_target_local_ned_message(
            0, ts, tc, 1, 0x0C38, 0, 0, 0, 0, 0, 0, afx, 0, 0, 0, 0))


class Peer:
    """A ground station or vehicle: a plain UDP socket; everything it receives is kept, in order."""

    def __init__(self, sys_id: int, comp_id: int) -> None:
        self.enc = Encoder(sys_id, comp_id)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self.sock.bind((LOCALHOST, 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.got: list[bytes] = []
        self._parser = mav2.MAVLink(None)
        self.msgs: list = []
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        loop = asyncio.get_running_loop()
        loop.add_reader(self.sock.fileno(), self._readable)

    def _readable(self) -> None:
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return
            self.got.append(data)
            self.msgs += self._parser.parse_buffer(data) or []

    def sendto(self, raw: bytes, addr) -> None:
        self.sock.sendto(raw, addr)

    def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.sock.fileno())
        self.sock.close()


async def three_party_relay(intercept=None):
    """gcs1 connects to the companion's UDP server; gcs2 and the vehicle are at known addresses."""
    gcs1, gcs2, vehicle = Peer(255, 190), Peer(254, 190), Peer(1, 1)
    eps = [
        UdpServerEndpoint("gcs_wifi", LOCALHOST, 0),
        UdpClientEndpoint("gcs2", LOCALHOST, gcs2.port),
        UdpClientEndpoint("vehicle", LOCALHOST, vehicle.port),
    ]
    relay = Relay(eps, intercept=intercept)
    await relay.start()
    for p in (gcs1, gcs2, vehicle):
        p.start()
    addr = {e.name: e.local_address for e in eps}
    gcs1.to = addr["gcs_wifi"]
    gcs2.to = addr["gcs2"]
    vehicle.to = addr["vehicle"]
    # everyone says hello, so the route table and the UDP server's peer list are filled
    hellos = {p: p.enc.heartbeat() for p in (gcs1, gcs2, vehicle)}
    for p, hb in hellos.items():
        p.sendto(hb, p.to)
    for p in (gcs1, gcs2, vehicle):
        others = [hb for q, hb in hellos.items() if q is not p]
        await until(lambda p=p, others=others: all(hb in p.got for hb in others), what="hellos")
    return relay, gcs1, gcs2, vehicle, hellos


async def close_all(relay, *peers):
    await relay.close()
    for p in peers:
        p.close()


def test_udp_relay_forwards_both_ways_bit_for_bit_without_duplicates():
    async def main():
        relay, gcs1, gcs2, vehicle, hellos = await three_party_relay()
        for p in (gcs1, gcs2, vehicle):
            assert sorted(p.got) == sorted(hb for q, hb in hellos.items() if q is not p)
            assert len(p.got) == 2  # nothing echoed back, nothing twice
        assert relay.table.carries("gcs_wifi", 255, 190) and relay.table.carries("vehicle", 1, 1)
        assert sorted(m.get_srcSystem() for m in vehicle.msgs) == [254, 255]  # pymavlink reads them
        await close_all(relay, gcs1, gcs2, vehicle)

    run(main())


def test_targeted_messages_go_only_where_the_target_lives():
    async def main():
        relay, gcs1, gcs2, vehicle, _ = await three_party_relay()
        for p in (gcs1, gcs2, vehicle):
            p.got.clear()
        cmd = gcs1.enc.command_long(1, 1)
        gcs1.sendto(cmd, gcs1.to)
        first = gcs1.enc.heartbeat()  # broadcast, sent after: once gcs2 has it, cmd would have been there
        gcs1.sendto(first, gcs1.to)
        await until(lambda: first in gcs2.got and first in vehicle.got, what="sentinel")
        assert vehicle.got == [cmd, first]
        assert gcs2.got == [first]

        ack = vehicle.enc.pack(mav2.MAVLink_command_ack_message(400, 0, 0, 0, 254, 190))
        vehicle.sendto(ack, vehicle.to)
        sentinel = vehicle.enc.heartbeat()
        vehicle.sendto(sentinel, vehicle.to)
        await until(lambda: sentinel in gcs1.got and sentinel in gcs2.got, what="sentinel")
        assert gcs2.got == [first, ack, sentinel] and gcs1.got == [sentinel]

        # a target nobody has heard from is flooded to everyone else
        flood = gcs1.enc.command_long(42, 1)
        gcs1.sendto(flood, gcs1.to)
        await until(lambda: flood in gcs2.got and flood in vehicle.got, what="flood")
        assert flood not in gcs1.got
        await close_all(relay, gcs1, gcs2, vehicle)

    run(main())


def test_burst_of_thousands_of_messages_is_relayed_with_none_lost():
    n = 3000

    async def main():
        relay, gcs1, gcs2, vehicle, _ = await three_party_relay()
        for p in (gcs1, gcs2, vehicle):
            p.got.clear()
        telemetry = [vehicle.enc.attitude(i) for i in range(n)]
        commands = [gcs1.enc.accel_setpoint(afx=i * 1e-3) for i in range(n // 3)]
        t0 = time.monotonic()
        for k in range(0, n, 100):  # 100-message bursts, back to back, both directions at once
            for raw in telemetry[k:k + 100]:
                vehicle.sendto(raw, vehicle.to)
            for raw in commands[k // 3:(k + 100) // 3]:
                gcs1.sendto(raw, gcs1.to)
            await asyncio.sleep(0.01)
        await until(lambda: len(gcs1.got) >= n and len(gcs2.got) >= n
                    and len(vehicle.got) >= len(commands), timeout_s=30, what="burst")
        elapsed = time.monotonic() - t0
        assert gcs1.got == telemetry  # in order, bit for bit, once each
        assert gcs2.got == telemetry  # the setpoints target the vehicle: none leak to the other GCS
        assert vehicle.got == commands
        veh = relay.endpoints["vehicle"].counters
        assert veh.rx_msgs == n + 1 and veh.seq_gaps == 0 and veh.crc_errors == 0 and veh.rx_drops == 0
        for name in ("gcs_wifi", "gcs2", "vehicle"):
            c = relay.endpoints[name].counters
            assert c.drops == 0 and c.unsent == 0
        print(f"relayed {n + len(commands)} msgs ({2 * n + len(commands)} copies) in {elapsed:.2f} s")
        await close_all(relay, gcs1, gcs2, vehicle)

    run(main())


def test_garbage_bad_crc_and_truncated_datagrams_do_not_stop_the_relay():
    async def main():
        relay, gcs1, gcs2, vehicle, _ = await three_party_relay()
        for p in (gcs1, gcs2, vehicle):
            p.got.clear()
        good = vehicle.enc.heartbeat()
        bad_crc = bytearray(vehicle.enc.attitude(1))
        bad_crc[-3] ^= 0xFF
        unknown = b"\xfd\x03\x00\x00\x07\x01\x01\xee\xee\x0e" + b"abc" + b"\x00\x00"
        for junk in (os.urandom(500), b"\xfd" * 300, b"\xfe\xff", bytes(bad_crc), good[:12], b"", unknown):
            vehicle.sendto(junk, vehicle.to)
        vehicle.sendto(good, vehicle.to)
        await until(lambda: good in gcs1.got and good in gcs2.got, what="good frame after garbage")
        assert gcs1.got == [unknown, good]  # unknown ids pass through as raw frames, like mavlink-router
        c = relay.endpoints["vehicle"].counters
        assert c.crc_errors >= 1 and c.parse_errors >= 800 and c.unknown_msgs == 1
        # and it keeps working
        cmd = gcs1.enc.command_long(1, 1)
        gcs1.sendto(cmd, gcs1.to)
        await until(lambda: cmd in vehicle.got, what="command after garbage")
        await close_all(relay, gcs1, gcs2, vehicle)

    run(main())


def test_intercepted_setpoint_never_reaches_the_vehicle_and_daemon_sends_its_own():
    async def main():
        taken = []

        def intercept(frame, endpoint):
            if frame.msgid == mav2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
                taken.append((endpoint, frame.message().afx))
                return True
            return False

        relay, gcs1, gcs2, vehicle, _ = await three_party_relay(intercept)
        vehicle.got.clear()
        gcs1.sendto(gcs1.enc.accel_setpoint(afx=9.0), gcs1.to)
        await until(lambda: taken, what="intercept")
        own = Encoder(1, 191).accel_setpoint(afx=0.25)
        assert relay.send_own(own) == ["vehicle"]
        await until(lambda: vehicle.got, what="own setpoint")
        assert vehicle.got == [own] and taken == [("gcs_wifi", 9.0)]
        assert relay.counters.intercepted == 1
        await close_all(relay, gcs1, gcs2, vehicle)

    run(main())


def test_udp_server_sends_to_every_recent_peer_and_forgets_silent_ones():
    async def main():
        ep = UdpServerEndpoint("gcs", LOCALHOST, 0, peer_timeout_s=0.3)
        await ep.start()
        a, b = Peer(255, 190), Peer(250, 190)
        a.start(), b.start()
        assert ep.send(b"x") is False and ep.counters.unsent == 1  # nobody to send to yet
        a.sendto(a.enc.heartbeat(), ep.local_address)
        b.sendto(b.enc.heartbeat(), ep.local_address)
        await until(lambda: len(ep.peers) == 2, what="two peers")
        hb = Encoder(1, 1).heartbeat()
        assert ep.send(hb)
        await until(lambda: a.got == [hb] and b.got == [hb], what="both peers")
        await asyncio.sleep(0.4)
        a.sendto(a.enc.heartbeat(), ep.local_address)
        await until(lambda: ep.counters.rx_msgs == 3, what="a again")
        hb2 = Encoder(1, 1).heartbeat()
        ep.send(hb2)
        await until(lambda: hb2 in a.got, what="a only")
        assert b.got == [hb] and len(ep.peers) == 1
        await ep.close()
        a.close(), b.close()

    run(main())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((LOCALHOST, 0))
        return s.getsockname()[1]


def test_tcp_client_reconnects_with_backoff_and_relays_raw_frames():
    async def main():
        port = _free_port()
        ep = TcpClientEndpoint("tcp", LOCALHOST, port, backoff_initial_s=0.05, backoff_max_s=0.2)
        await ep.start()
        frames = ep.frames()
        assert ep.send(b"early") is False and ep.counters.unsent == 1
        await asyncio.sleep(0.2)  # a few failed connects, none fatal
        sessions: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []

        async def handler(reader, writer):
            sessions.append((reader, writer))

        server = await asyncio.start_server(handler, LOCALHOST, port)
        await until(lambda: ep.connected and sessions, what="connect")
        enc = Encoder(1, 1)
        hb = enc.heartbeat()
        _, w = sessions[0]
        w.write(hb[:7])
        await w.drain()
        await asyncio.sleep(0.05)
        w.write(hb[7:])
        got = await asyncio.wait_for(anext(frames), 10)
        assert got.raw == hb
        cmd = Encoder(255, 190).command_long(1, 1)
        assert ep.send(cmd)
        assert await asyncio.wait_for(sessions[0][0].readexactly(len(cmd)), 10) == cmd
        w.close()  # the far end drops us
        await until(lambda: ep.counters.disconnects == 1 and len(sessions) == 2, what="reconnect")
        await until(lambda: ep.connected, what="connected again")
        hb2 = enc.heartbeat()
        sessions[1][1].write(hb2)
        assert (await asyncio.wait_for(anext(frames), 10)).raw == hb2
        assert ep.counters.connects == 2 and ep.counters.seq_gaps == 0
        await ep.close()
        server.close()
        await server.wait_closed()

    run(main())


def test_a_tcp_connection_that_opens_as_the_link_is_closed_is_closed_too(monkeypatch):
    writer, opened = hold_connects(monkeypatch)

    async def main():
        ep = TcpClientEndpoint("tcp", LOCALHOST, 9)
        await ep.start()
        await until(lambda: opened, what="connect")
        opened[0].set_result((asyncio.StreamReader(), writer))  # the connect completes ...
        await ep.close()  # ... in the loop iteration of the close's cancel
        return ep

    ep = run(main())
    assert writer.closed and not ep.connected and ep.counters.connects == 0


def test_serial_device_frames_both_ways_and_reopens_when_it_comes_back(tmp_path):
    async def main():
        link = tmp_path / "ttyPX4"
        m1, s1 = os.openpty()
        os.symlink(os.ttyname(s1), link)
        ep = SerialEndpoint("px4", str(link), 921600, backoff_initial_s=0.05, backoff_max_s=0.2)
        await ep.start()
        frames = ep.frames()
        await until(lambda: ep.connected, what="serial open")
        os.close(s1)
        enc = Encoder(1, 1)
        hb = enc.heartbeat()
        os.write(m1, b"\x00noise" + hb)
        assert (await asyncio.wait_for(anext(frames), 10)).raw == hb
        cmd = Encoder(255, 190).command_long(1, 1)
        assert ep.send(cmd)
        os.set_blocking(m1, False)
        out = b""

        def read_master():
            nonlocal out
            try:
                out += os.read(m1, 4096)
            except BlockingIOError:
                pass
            return out == cmd

        await until(read_master, what="bytes on the wire")
        # unplug: the device goes away, the endpoint notices and keeps trying
        os.close(m1)
        await until(lambda: ep.counters.disconnects == 1, what="unplug noticed")
        assert ep.send(cmd) is False
        # plug back in (a new pty behind the same path)
        m2, s2 = os.openpty()
        os.unlink(link)
        os.symlink(os.ttyname(s2), link)
        await until(lambda: ep.connected and ep.counters.connects == 2, what="reopen")
        hb2 = enc.heartbeat()
        os.write(m2, hb2)
        assert (await asyncio.wait_for(anext(frames), 10)).raw == hb2
        assert ep.counters.parse_errors == 6
        await ep.close()
        os.close(s2)
        os.close(m2)

    run(main())
