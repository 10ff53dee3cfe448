"""MAVLink links: every transport is the same kind of object, an endpoint.

    await ep.start()          open (stream links keep reconnecting in the background)
    ep.send(raw) -> bool      never blocks: a congested link drops the frame and counts it
    async for frame in ep.frames(): ...   complete, CRC-checked frames as received
    ep.counters               LinkCounters, per endpoint, like mavlink-router's statistics
    await ep.close()

Endpoints only move bytes and split them into frames; routing lives in companion.link.router. Data flows
one way: link -> FrameSplitter -> queue -> (relay) -> another link's send().
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import socket
import time
from collections.abc import AsyncIterator
from dataclasses import asdict, dataclass
from types import ModuleType
from typing import Any

from companion.link.frames import Frame, FrameSplitter, SplitStats, _default_dialect
from companion.service.timeouts import open_connection

log = logging.getLogger(__name__)

_CLOSED: Any = object()


@dataclass
class LinkCounters(SplitStats):
    """Per-endpoint statistics; they only ever grow.

    rx_msgs / rx_bytes: frames accepted / bytes read. tx_msgs / tx_bytes: frames / bytes handed to the
    OS (a UDP server counts one per peer). seq_gaps: MAVLink sequence numbers skipped, per source
    (system, component). drops: frames not sent because the link was congested (write buffer over its
    limit). unsent: frames not sent because there was nothing to send to (not connected, no peer).
    rx_drops: received frames dropped because nobody consumed the receive queue. tx_errors: OS errors
    reported on send (e.g. ICMP port unreachable). connects / disconnects: stream link sessions.
    Plus SplitStats: crc_errors, parse_errors (garbage bytes), unknown_msgs.
    """

    rx_msgs: int = 0
    rx_bytes: int = 0
    tx_msgs: int = 0
    tx_bytes: int = 0
    seq_gaps: int = 0
    drops: int = 0
    unsent: int = 0
    rx_drops: int = 0
    tx_errors: int = 0
    connects: int = 0
    disconnects: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class BaseEndpoint:
    """Shared receive path: split bytes into frames, count, track sequence gaps, queue frames."""

    def __init__(self, name: str, *, dialect: ModuleType = _default_dialect, rx_queue_size: int = 8192) -> None:
        self.name = name
        self.counters = LinkCounters()
        self._dialect = dialect
        self._splitter = FrameSplitter(dialect, self.counters)
        self._rx: asyncio.Queue[Frame] = asyncio.Queue(maxsize=rx_queue_size)
        self._last_seq: dict[tuple[int, int], int] = {}
        self._closed = False

    async def start(self) -> None:
        raise NotImplementedError

    async def close(self) -> None:
        self._closed = True
        self._end_frames()

    def send(self, raw: bytes) -> bool:
        raise NotImplementedError

    async def frames(self) -> AsyncIterator[Frame]:
        """Received frames, in arrival order, until the endpoint is closed."""
        while True:
            frame = await self._rx.get()
            if frame is _CLOSED:
                self._rx.put_nowait(_CLOSED)  # let any other reader end too
                return
            yield frame

    def _ingest(self, data: bytes, final: bool) -> None:
        c = self.counters
        c.rx_bytes += len(data)
        for frame in self._splitter.feed(data, final=final):
            c.rx_msgs += 1
            key = (frame.src_system, frame.src_component)
            last = self._last_seq.get(key)
            if last is not None:
                c.seq_gaps += (frame.seq - last - 1) & 0xFF
            self._last_seq[key] = frame.seq
            try:
                self._rx.put_nowait(frame)
            except asyncio.QueueFull:
                c.rx_drops += 1

    def _end_frames(self) -> None:
        while True:
            try:
                self._rx.put_nowait(_CLOSED)
                return
            except asyncio.QueueFull:
                self._rx.get_nowait()
                self.counters.rx_drops += 1

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, endpoint: _UdpEndpoint) -> None:
        self.endpoint = endpoint

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.endpoint._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.endpoint.counters.tx_errors += 1


class _UdpEndpoint(BaseEndpoint):
    def __init__(
        self,
        name: str,
        host: str,
        port: int,
        *,
        max_write_buffer_bytes: int = 256 * 1024,
        socket_buffer_bytes: int = 4 * 1024 * 1024,
        **kw: Any,
    ) -> None:
        super().__init__(name, **kw)
        self.host = host
        self.port = port
        self.max_write_buffer_bytes = max_write_buffer_bytes
        self.socket_buffer_bytes = socket_buffer_bytes
        self._transport: asyncio.DatagramTransport | None = None

    def _tune(self) -> None:
        sock = self._transport.get_extra_info("socket") if self._transport else None
        if sock is None or not self.socket_buffer_bytes:
            return
        for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
            try:  # bursts of small datagrams overflow the kernel default before the loop drains them
                sock.setsockopt(socket.SOL_SOCKET, opt, self.socket_buffer_bytes)
            except OSError:
                pass

    @property
    def local_address(self) -> tuple[str, int]:
        assert self._transport is not None, "start() first"
        return self._transport.get_extra_info("sockname")[:2]

    def _on_datagram(self, data: bytes, addr: Any) -> None:
        self._ingest(data, final=True)

    def _sendto(self, raw: bytes, addr: Any) -> bool:
        t = self._transport
        if t is None or t.is_closing():
            self.counters.unsent += 1
            return False
        if t.get_write_buffer_size() > self.max_write_buffer_bytes:
            self.counters.drops += 1
            return False
        t.sendto(raw, addr)
        self.counters.tx_msgs += 1
        self.counters.tx_bytes += len(raw)
        return True

    async def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        await super().close()


class UdpServerEndpoint(_UdpEndpoint):
    """Listens on host:port (port 0: any free port, see `local_address`); learns peers from the
    datagrams it receives and sends to every peer heard within `peer_timeout_s` (mavlink-router's UDP
    server mode: a WiFi GCS that connects to the companion)."""

    def __init__(self, name: str, host: str, port: int, *, peer_timeout_s: float = 10.0, **kw: Any) -> None:
        super().__init__(name, host, port, **kw)
        self.peer_timeout_s = peer_timeout_s
        self.peers: dict[Any, float] = {}  # address -> time.monotonic() of its last datagram

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Datagrams(self), local_addr=(self.host, self.port)
        )
        self._tune()

    def _on_datagram(self, data: bytes, addr: Any) -> None:
        self.peers[addr] = time.monotonic()
        self._ingest(data, final=True)

    def send(self, raw: bytes) -> bool:
        now = time.monotonic()
        sent = False
        for addr, seen in list(self.peers.items()):
            if now - seen > self.peer_timeout_s:
                del self.peers[addr]
                continue
            sent = self._sendto(raw, addr) or sent
        if not self.peers:
            self.counters.unsent += 1
        return sent


class UdpClientEndpoint(_UdpEndpoint):
    """Sends to a fixed host:port and receives the replies from that address (e.g. PX4 SITL, or a
    GCS at a known address)."""

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Datagrams(self), remote_addr=(self.host, self.port)
        )
        self._tune()

    def send(self, raw: bytes) -> bool:
        return self._sendto(raw, None)


class _StreamEndpoint(BaseEndpoint):
    """A byte stream that comes and goes: reopened with exponential backoff until closed."""

    def __init__(
        self,
        name: str,
        *,
        backoff_initial_s: float = 0.2,
        backoff_max_s: float = 5.0,
        max_write_buffer_bytes: int = 256 * 1024,
        **kw: Any,
    ) -> None:
        super().__init__(name, **kw)
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.max_write_buffer_bytes = max_write_buffer_bytes
        self._task: asyncio.Task[None] | None = None
        self._up = asyncio.Event()

    @property
    def connected(self) -> bool:
        return self._up.is_set()

    async def wait_connected(self) -> None:
        await self._up.wait()

    async def start(self) -> None:
        self._closed = False
        self._task = asyncio.create_task(self._run(), name=f"link:{self.name}")

    async def close(self) -> None:
        self._closed = True
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        await super().close()

    async def _run(self) -> None:
        backoff = self.backoff_initial_s
        while not self._closed:
            try:
                await self._session_open()
            except (OSError, asyncio.TimeoutError, ValueError) as exc:
                log.debug("link_open_failed endpoint=%s error=%s", self.name, exc)
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2.0, self.backoff_max_s)
                continue
            backoff = self.backoff_initial_s
            self._splitter.reset()  # a partial frame from the last session is worthless now
            self.counters.connects += 1
            self._up.set()
            try:
                await self._session_run()
            except OSError as exc:
                log.debug("link_lost endpoint=%s error=%s", self.name, exc)
            finally:
                self._up.clear()
                self._session_close()
                self.counters.disconnects += 1
            if not self._closed:
                await asyncio.sleep(self.backoff_initial_s)

    async def _session_open(self) -> None:
        raise NotImplementedError

    async def _session_run(self) -> None:
        raise NotImplementedError

    def _session_close(self) -> None:
        raise NotImplementedError


class TcpClientEndpoint(_StreamEndpoint):
    """Connects to host:port and reconnects with backoff whenever the connection fails or drops."""

    def __init__(self, name: str, host: str, port: int, *, connect_timeout_s: float = 3.0, **kw: Any) -> None:
        super().__init__(name, **kw)
        self.host = host
        self.port = port
        self.connect_timeout_s = connect_timeout_s
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def _session_open(self) -> None:
        self._reader, self._writer = await open_connection(self.host, self.port, self.connect_timeout_s)
        sock = self._writer.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    async def _session_run(self) -> None:
        assert self._reader is not None
        while True:
            data = await self._reader.read(65536)
            if not data:
                return
            self._ingest(data, final=False)

    def _session_close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._reader = self._writer = None

    def send(self, raw: bytes) -> bool:
        w = self._writer
        if w is None or w.is_closing():
            self.counters.unsent += 1
            return False
        if w.transport.get_write_buffer_size() > self.max_write_buffer_bytes:
            self.counters.drops += 1
            return False
        w.write(raw)
        self.counters.tx_msgs += 1
        self.counters.tx_bytes += len(raw)
        return True


class SerialEndpoint(_StreamEndpoint):
    """A serial device (e.g. /dev/ttyAMA0 to the PX4 TELEM2 port), raw 8N1 at `baud`, read from the
    event loop; reopened with backoff when the device disappears (USB unplug) and comes back.

    Uses the POSIX tty interface (termios) directly, so pyserial is not needed on Linux."""

    def __init__(self, name: str, device: str, baud: int = 921600, **kw: Any) -> None:
        super().__init__(name, **kw)
        self.device = device
        self.baud = baud
        self._fd: int | None = None
        self._out = bytearray()
        self._lost: asyncio.Event | None = None

    async def _session_open(self) -> None:
        import termios  # POSIX only; imported here so the module loads everywhere

        speed = getattr(termios, f"B{self.baud}", None)
        if speed is None:
            raise ValueError(f"baud {self.baud} is not a termios speed on this system")
        fd = os.open(self.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            attrs = termios.tcgetattr(fd)
            attrs[0] = 0  # iflag: no CR/LF mangling, no XON/XOFF
            attrs[1] = 0  # oflag
            attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL  # cflag: 8N1, ignore modem lines
            attrs[3] = 0  # lflag: no echo, no canonical mode, no signals
            attrs[4] = attrs[5] = speed
            attrs[6][termios.VMIN] = 0
            attrs[6][termios.VTIME] = 0
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        self._out.clear()
        self._lost = asyncio.Event()
        asyncio.get_running_loop().add_reader(fd, self._on_readable)

    async def _session_run(self) -> None:
        assert self._lost is not None
        await self._lost.wait()

    def _session_close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        loop = asyncio.get_running_loop()
        loop.remove_reader(fd)
        loop.remove_writer(fd)
        try:
            os.close(fd)
        except OSError:
            pass
        self._out.clear()

    def _mark_lost(self) -> None:
        if self._lost is not None:
            self._lost.set()

    def _on_readable(self) -> None:
        if self._fd is None:
            return
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError:  # EIO: the device went away (USB unplug, pty master closed)
            self._mark_lost()
            asyncio.get_running_loop().remove_reader(self._fd)
            return
        if not data:
            self._mark_lost()
            asyncio.get_running_loop().remove_reader(self._fd)
            return
        self._ingest(data, final=False)

    def _flush(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            n = os.write(fd, self._out)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self.counters.tx_errors += 1
            if exc.errno in (errno.EIO, errno.ENXIO, errno.ENODEV, errno.EBADF):
                self._mark_lost()
            return
        del self._out[:n]
        loop = asyncio.get_running_loop()
        if self._out:
            loop.add_writer(fd, self._flush)
        else:
            loop.remove_writer(fd)

    def send(self, raw: bytes) -> bool:
        if self._fd is None or (self._lost is not None and self._lost.is_set()):
            self.counters.unsent += 1
            return False
        if len(self._out) + len(raw) > self.max_write_buffer_bytes:
            self.counters.drops += 1  # whole frames only: a partial frame would be garbage on the wire
            return False
        idle = not self._out
        self._out += raw
        self.counters.tx_msgs += 1
        self.counters.tx_bytes += len(raw)
        if idle:
            self._flush()
        return True


def endpoint_for(name: str, url):
    """The endpoint for a link URL (companion.link.url.LinkUrl) (udpin = listen, udpout = send to, tcp = connect, serial)."""
    if url.kind == "udpin":
        return UdpServerEndpoint(name, url.host, url.port)
    if url.kind == "udpout":
        return UdpClientEndpoint(name, url.host, url.port)
    if url.kind == "tcp":
        return TcpClientEndpoint(name, url.host, url.port)
    if url.kind == "serial":
        return SerialEndpoint(name, url.device, url.baud)
    raise ValueError(f"unsupported link kind {url.kind!r}")
