"""UDP MAVLink endpoint of the simulated vehicle, with pymavlink's URL conventions.

``udpin:HOST:PORT`` listens (PORT 0 picks a free port, see ``port``) and replies to every peer it
has heard from in the last ``peer_timeout_s``, so a companion daemon and a test client can both talk
to the vehicle at once, as through a MAVLink router. ``udpout:HOST:PORT`` sends to a listening peer
(e.g. a daemon or MAVSDK on ``udpin://``) from an ephemeral port and receives its replies.
``udp:`` is ``udpin:`` as in pymavlink. Every message received carries ``arrival_monotonic_s``, the
``time.monotonic()`` at which its datagram was read.
"""

from __future__ import annotations

import select
import socket
import time

from pymavlink.dialects.v20 import common as mavlink


def parse_url(url: str) -> tuple[str, str, int]:
    """'udpin:127.0.0.1:14540' -> ('udpin', '127.0.0.1', 14540)."""
    try:
        kind, host, port = url.split(":")
        port_n = int(port)
    except ValueError:
        raise ValueError(f"mavlink url {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT") from None
    kind = {"udp": "udpin"}.get(kind, kind)
    if kind not in ("udpin", "udpout"):
        raise ValueError(f"mavlink url {url!r}: only udpin:, udp: and udpout: are supported")
    return kind, host, port_n


class UdpLink:
    """One UDP socket; ``write`` (used by a pymavlink MAVLink encoder) sends to all live peers."""

    def __init__(self, url: str, peer_timeout_s: float = 30.0):
        self.kind, host, port = parse_url(url)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.peer_timeout_s = peer_timeout_s
        self._peers: dict[tuple[str, int], float] = {}
        self._fixed_peer: tuple[str, int] | None = None
        self._parsers: dict[tuple[str, int], mavlink.MAVLink] = {}
        if self.kind == "udpin":
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
        else:
            self.sock.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
            self._fixed_peer = (host, port)
        self.sock.setblocking(False)
        self.tx_errors = 0
        self.rx_bad = 0

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def peers(self) -> list[tuple[str, int]]:
        now = time.monotonic()
        live = [a for a, t in self._peers.items() if now - t <= self.peer_timeout_s]
        if self._fixed_peer is not None and self._fixed_peer not in live:
            live.append(self._fixed_peer)
        return live

    def write(self, buf: bytes) -> None:
        for addr in self.peers():
            try:
                self.sock.sendto(buf, addr)
            except OSError:
                self.tx_errors += 1

    def recv(self, timeout_s: float) -> list[tuple[object, tuple[str, int]]]:
        """Messages that arrive within timeout_s (returns as soon as some arrive)."""
        out = []
        r, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        if not r:
            return out
        for _ in range(256):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            now = time.monotonic()
            self._peers[addr] = now
            parser = self._parsers.get(addr)
            if parser is None:
                parser = mavlink.MAVLink(None)
                parser.robust_parsing = True
                self._parsers[addr] = parser
            try:
                msgs = parser.parse_buffer(data) or []
            except mavlink.MAVError:
                self.rx_bad += 1
                continue
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.rx_bad += 1
                    continue
                m.arrival_monotonic_s = now
                out.append((m, addr))
        return out

    def close(self) -> None:
        self.sock.close()
