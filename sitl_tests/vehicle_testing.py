"""Test helpers for the simulated vehicle: a raw pymavlink client and condition waits.

``RawClient`` talks MAVLink 2 to the vehicle from its own UDP port and system/component id,
keeps every message it receives (a reader thread), and can stream setpoints in the background at
a fixed rate, like a teleop would. Waits poll a condition until a generous deadline; nothing here
asserts on wall-clock speed.
"""

from __future__ import annotations

import asyncio

import threading
import time
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

from sitl_tests import px4_protocol as px4
from sitl_tests.mavlink_link import UdpLink


def wait_until(cond: Callable[[], object], timeout_s: float = 20.0, poll_s: float = 0.02,
               what: str = "condition"):
    """Poll cond() until it is truthy; return its value or raise AssertionError at the deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


class RawClient:
    """A pymavlink client of the vehicle (udpout to its port).

    With `signing_key` it behaves like a GCS that enforces MAVLink 2 signing: everything it sends is
    signed by pymavlink (link id `link_id`), and a received frame is kept only if pymavlink's own
    check accepts it (valid signature, fresh timestamp; unsigned only RADIO_STATUS); `refused`
    counts the others.
    """

    def __init__(self, port: int, sysid: int = 245, compid: int = 190, host: str = "127.0.0.1",
                 signing_key: bytes | None = None, link_id: int = 1):
        self.link = UdpLink(f"udpout:{host}:{port}")
        self.mav = mavlink.MAVLink(self.link, srcSystem=sysid, srcComponent=compid)
        self.sysid, self.compid = sysid, compid
        self._verifier = None
        self.refused = 0
        if signing_key is not None:
            now = int((time.time() - 1420070400) * 1e5)
            self.mav.signing.secret_key = signing_key
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = now
            self.mav.signing.sign_outgoing = True
            self._verifier = mavlink.MAVLink(None)
            self._verifier.signing.secret_key = signing_key
            self._verifier.signing.timestamp = now
            self._verifier.signing.allow_unsigned_callback = (
                lambda mav, msgid: msgid == mavlink.MAVLINK_MSG_ID_RADIO_STATUS)
        self._msgs: list = []
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._stream: tuple[threading.Thread, threading.Event] | None = None
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.send(lambda m: m.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                got = self.link.recv(0.05)
            except OSError:
                return
            msgs = [m for m, _ in got]
            if self._verifier is not None:
                msgs = [v for v in map(self._verified, msgs) if v is not None]
            if msgs:
                with self._lock:
                    self._msgs.extend(msgs)

    def _verified(self, m):
        """The message as pymavlink decodes it with the signing key (get_signed() set), or None."""
        try:
            return self._verifier.decode(bytearray(m.get_msgbuf()))
        except mavlink.MAVError:
            self.refused += 1
            return None

    def close(self) -> None:
        self.stop_stream()
        self._stop.set()
        self._reader.join(2.0)
        self.link.close()

    def send(self, fn: Callable[[mavlink.MAVLink], None]) -> None:
        with self._send_lock:
            fn(self.mav)

    # --- receiving --------------------------------------------------------------------------

    def mark(self) -> int:
        """Index to pass as ``since`` to only see messages received from now on."""
        with self._lock:
            return len(self._msgs)

    def messages(self, kind: str, since: int = 0) -> list:
        with self._lock:
            return [m for m in self._msgs[since:] if m.get_type() == kind]

    def wait_msg(self, kind: str, cond: Callable = lambda m: True, since: int = 0,
                 timeout_s: float = 20.0):
        def find():
            for m in self.messages(kind, since):
                if cond(m):
                    return m
            return None

        return wait_until(find, timeout_s, what=kind)

    def latest(self, kind: str):
        ms = self.messages(kind)
        return ms[-1] if ms else None

    # --- commands ---------------------------------------------------------------------------

    def command(self, cmd: int, *params: float, target=(1, 1), timeout_s: float = 20.0):
        p = list(params) + [0.0] * (7 - len(params))
        since = self.mark()
        self.send(lambda m: m.command_long_send(target[0], target[1], cmd, 0, *p))
        # The vehicle sends to every peer; an ack is ours when it is addressed to us.
        return self.wait_msg("COMMAND_ACK", lambda a: a.command == cmd and self.is_mine(a), since, timeout_s)

    def is_mine(self, ack) -> bool:
        return (ack.target_system, ack.target_component) == (self.sysid, self.compid)

    def arm(self, force: bool = False):
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196 if force else 0)

    def disarm(self, force: bool = False):
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196 if force else 0)

    def set_mode(self, main: int, sub: int = 0):
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def set_offboard(self):
        return self.set_mode(px4.MainMode.OFFBOARD)

    # --- setpoints --------------------------------------------------------------------------

    def setpoint(self, type_mask: int, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0),
                 yaw: float = 0.0, yaw_rate: float = 0.0, frame: int = mavlink.MAV_FRAME_LOCAL_NED,
                 target=(1, 1)) -> None:
        self.send(lambda m: m.set_position_target_local_ned_send(
            0, target[0], target[1], frame, type_mask, *pos, *vel, *acc, yaw, yaw_rate))

    def stream(self, send_one: Callable[[], None], rate_hz: float = 20.0) -> None:
        """Call send_one at rate_hz in the background until stop_stream (replaces any stream)."""
        self.stop_stream()
        stop = threading.Event()

        def loop():
            period = 1.0 / rate_hz
            while not stop.is_set():
                send_one()
                stop.wait(period)

        t = threading.Thread(target=loop, daemon=True)
        t.start()
        self._stream = (t, stop)

    def stop_stream(self) -> None:
        if self._stream is not None:
            t, stop = self._stream
            stop.set()
            t.join(2.0)
            self._stream = None

    def __enter__(self) -> "RawClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


async def async_wait_for(cond, timeout_s: float = 30.0, poll_s: float = 0.05, what: str = "condition"):
    """Await cond() (a coroutine function) until it is truthy; return its value or raise at the deadline."""
    async def loop():
        while True:
            v = await cond()
            if v:
                return v
            await asyncio.sleep(poll_s)

    try:
        return await asyncio.wait_for(loop(), timeout_s)
    except asyncio.TimeoutError:
        raise AssertionError(f"timed out waiting for {what}") from None


async def arm_and_start_offboard(action, offboard, telemetry) -> None:
    """MAVSDK: arm, send a first (zero) acceleration setpoint as PX4 requires, start offboard, and
    wait until the vehicle reports OFFBOARD."""
    from mavsdk.asyncio.plugins.offboard import AccelerationNed
    from mavsdk.asyncio.plugins.telemetry import FlightMode

    await action.arm()
    await async_wait_for(telemetry.armed, what="armed telemetry")
    await offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
    await offboard.start()

    async def in_offboard():
        return await telemetry.flight_mode() == FlightMode.OFFBOARD

    await async_wait_for(in_offboard, what="offboard mode")
