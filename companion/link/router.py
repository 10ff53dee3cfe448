"""Routing: which endpoints a frame goes to, decided in one pure function, and the relay that applies it.

The model is mavlink-router's: every endpoint remembers which (system id, component id) pairs it has
seen as the *source* of a frame, and a frame with a target is sent only where that target lives.

    destinations(table, from_endpoint, src_sys, src_comp, target_sys, target_comp, all_endpoints)

1. never back to `from_endpoint` (no echo, no loop between two GCS);
2. target_sys 0 is broadcast: every other endpoint;
3. a target (sys, comp) some endpoint has carried: those endpoints; target_comp 0 means any component
   of that system;
4. a target system some endpoint has carried but a component nobody has heard yet (a camera that has
   not spoken): the endpoints that carry that system, since components live behind their system's link;
5. a target system only the sender's own endpoint carries: nowhere (it is already there);
6. a target system nobody has heard from: every other endpoint (flood, so a vehicle not yet heard can
   still be reached).

Every destination appears once, in `all_endpoints` order.

MAVLink 2 signing (companion.link.signing) sits at both ends of the relay: a frame received on an endpoint
with a key is first admitted by that endpoint's `LinkSigning` (a refused frame goes nowhere: its
source is not learned, the intercept never sees it), and the bytes sent to an endpoint with a key
are chosen by `signing.relay_bytes` (relayed) or signed for it (the daemon's own frames).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Protocol

import structlog

from companion.link.frames import Frame, parse_frame
from companion.link.signing import LinkSigning, relay_bytes

log = logging.getLogger(__name__)
INTERCEPT_ERROR_LOG_S = 1.0  # an intercept that raises is logged at most this often (every one is counted)
events = structlog.get_logger("safer_splat")


@dataclass
class RouteTable:
    """Which (system, component) pairs each endpoint has been seen to carry as a source."""

    seen: dict[str, set[tuple[int, int]]] = field(default_factory=dict)

    def learn(self, endpoint: str, src_sys: int, src_comp: int) -> bool:
        """Record a source seen on `endpoint`; True if it was new there."""
        pairs = self.seen.setdefault(endpoint, set())
        key = (src_sys, src_comp)
        if key in pairs:
            return False
        pairs.add(key)
        return True

    def forget(self, endpoint: str) -> None:
        self.seen.pop(endpoint, None)

    def carries_system(self, endpoint: str, sys_id: int) -> bool:
        return any(s == sys_id for s, _ in self.seen.get(endpoint, ()))

    def carries(self, endpoint: str, sys_id: int, comp_id: int) -> bool:
        return (sys_id, comp_id) in self.seen.get(endpoint, ())


def destinations(
    table: RouteTable,
    from_endpoint: str | None,
    src_sys: int,
    src_comp: int,
    target_sys: int,
    target_comp: int,
    all_endpoints: Iterable[str],
) -> list[str]:
    """The endpoints a frame goes to (rules in the module docstring). `from_endpoint` None: the
    companion's own message, which may go anywhere. src_sys/src_comp are part of the signature, as in
    mavlink-router's accept_msg, though the rules above do not need them."""
    others = [e for e in dict.fromkeys(all_endpoints) if e != from_endpoint]
    if target_sys == 0:
        return others
    if target_comp != 0:
        exact = [e for e in others if table.carries(e, target_sys, target_comp)]
        if exact:
            return exact
    system = [e for e in others if table.carries_system(e, target_sys)]
    if system:
        return system
    if from_endpoint is not None and table.carries_system(from_endpoint, target_sys):
        return []  # the target lives behind the sender only: nowhere else to go
    return others


class Endpoint(Protocol):
    """What the relay needs from a link (companion.link.endpoints implements it)."""

    name: str

    async def start(self) -> None: ...

    async def close(self) -> None: ...

    def send(self, raw: bytes) -> bool: ...

    def frames(self) -> AsyncIterator[Frame]: ...


Intercept = Callable[[Frame, str], bool]
#: After a frame of an endpoint has been handled: something to wait for before that endpoint's next
#: frame (None: nothing). Keeps a GCS's frames in order where the intercept's work on one finishes later.
Settle = Callable[[str], "Awaitable[object] | None"]


def _take_none(frame: Frame, endpoint: str) -> bool:
    return False


@dataclass
class RelayCounters:
    """frames_in: frames received on all links. unauthenticated: frames an endpoint's signing refused
    (bad or missing signature, replayed; the per-endpoint reasons are in the signing counters).
    forwarded: frame copies handed to a link's send.
    tx_refused: copies a link refused (congested, not connected, no peer). intercepted: frames the
    daemon claimed. intercept_errors: frames dropped because the intercept raised (fail closed: a
    setpoint whose filtering crashed must not reach the vehicle). no_route: frames with no
    destination. own_sent / own_unparsable: the daemon's own messages."""

    frames_in: int = 0
    unauthenticated: int = 0
    forwarded: int = 0
    tx_refused: int = 0
    intercepted: int = 0
    intercept_errors: int = 0
    no_route: int = 0
    own_sent: int = 0
    own_unparsable: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class RelayCloseError(RuntimeError):
    """Some endpoints failed to close (every endpoint was still closed or tried); `failures` maps
    each failing endpoint's name to its exception."""

    def __init__(self, failures: dict[str, Exception]) -> None:
        self.failures = dict(failures)
        detail = ", ".join(f"{name} ({type(exc).__name__}: {exc})" for name, exc in self.failures.items())
        noun = "endpoint" if len(self.failures) == 1 else "endpoints"
        super().__init__(f"{len(self.failures)} {noun} failed to close: {detail}")


class Relay:
    """Forwards every frame received on any endpoint, unchanged, to `destinations(...)`.

    intercept(frame, from_endpoint) sees every frame first; returning True means the daemon takes it
    and it is not forwarded (the source is still learned). The daemon's own packed messages go out
    with `send_own`.

    signing: the `LinkSigning` of each endpoint that has a key; trusted: the endpoints whose unsigned
    frames the daemon signs for a signed endpoint (the vehicle link), see `signing.relay_bytes`.
    "Forwarded unchanged" then means: unchanged except for a signature where a signed link needs one.

    settle(endpoint), if given, is asked after every frame of an endpoint; what it returns is awaited
    before that endpoint's next frame (the daemon: a setpoint's filtered command goes out before the
    command that followed it, as PX4 needs for a switch to offboard). Other endpoints' frames go on.
    """

    def __init__(
        self,
        endpoints: Sequence[Endpoint],
        intercept: Intercept | None = None,
        table: RouteTable | None = None,
        signing: dict[str, LinkSigning] | None = None,
        trusted: Iterable[str] = (),
        settle: Settle | None = None,
    ) -> None:
        names = [e.name for e in endpoints]
        if len(set(names)) != len(names):
            raise ValueError(f"endpoint names must be unique, got {names}")
        self.endpoints: dict[str, Endpoint] = {e.name: e for e in endpoints}
        self.intercept: Intercept = intercept or _take_none
        self.table = table if table is not None else RouteTable()
        self.counters = RelayCounters()
        self.signing: dict[str, LinkSigning] = dict(signing or {})
        unknown = set(self.signing) - set(names)
        if unknown:
            raise ValueError(f"signing for endpoints that do not exist: {sorted(unknown)}")
        self.trusted = frozenset(trusted)
        self.settle = settle
        self._tasks: list[asyncio.Task[None]] = []
        self._intercept_error_logged_s = -math.inf

    async def start(self) -> None:
        for ep in self.endpoints.values():
            await ep.start()
        for ep in self.endpoints.values():
            self._tasks.append(asyncio.create_task(self._pump(ep), name=f"relay:{ep.name}"))

    async def close(self) -> None:
        """Stop the pumps and close every endpoint. An endpoint whose close raises is logged
        (endpoint_close_failed) and the others are still closed; then RelayCloseError names them all
        (the daemon's shutdown step logs and counts it as one failed step)."""
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except asyncio.CancelledError:
                pass
        self._tasks.clear()
        failures: dict[str, Exception] = {}
        for ep in self.endpoints.values():
            try:
                await ep.close()
            except Exception as exc:  # noqa: BLE001 - the other links must still be closed
                failures[ep.name] = exc
                events.error("endpoint_close_failed", endpoint=ep.name, error=f"{type(exc).__name__}: {exc}",
                             exc_info=exc)
        if failures:
            raise RelayCloseError(failures) from next(iter(failures.values()))

    async def _pump(self, ep: Endpoint) -> None:
        async for frame in ep.frames():
            try:
                self.handle(ep.name, frame)
                waiter = self.settle(ep.name) if self.settle is not None else None
                if waiter is not None:
                    await waiter
            except asyncio.CancelledError:
                raise
            except Exception:  # a bug here must not stop the link's traffic
                log.exception("relay_handle_failed endpoint=%s frame=%r", ep.name, frame)

    def handle(self, from_endpoint: str, frame: Frame) -> list[str]:
        """Admit (signing), learn, offer to the intercept, forward. Returns the endpoints the frame was sent to."""
        c = self.counters
        c.frames_in += 1
        guard = self.signing.get(from_endpoint)
        if guard is not None and not guard.admit(frame):
            c.unauthenticated += 1
            return []
        self.table.learn(from_endpoint, frame.src_system, frame.src_component)
        try:
            taken = self.intercept(frame, from_endpoint)
        except Exception:  # the frame goes nowhere; logged with its traceback at most once a second
            c.intercept_errors += 1
            now = time.monotonic()
            if now - self._intercept_error_logged_s >= INTERCEPT_ERROR_LOG_S:
                self._intercept_error_logged_s = now
                log.exception("intercept_failed endpoint=%s frame=%r count=%d", from_endpoint, frame,
                              c.intercept_errors)
            return []
        if taken:
            c.intercepted += 1
            return []
        return self._forward(from_endpoint, frame)

    def _forward(self, from_endpoint: str | None, frame: Frame) -> list[str]:
        dests = destinations(
            self.table, from_endpoint, frame.src_system, frame.src_component,
            frame.target_system, frame.target_component, self.endpoints,
        )
        if not dests:
            self.counters.no_route += 1
        source = self.signing.get(from_endpoint) if from_endpoint is not None else None
        for name in dests:
            dest = self.signing.get(name)
            if from_endpoint is None:
                raw = dest.sign(frame.raw) if dest is not None else frame.raw
            else:
                raw = relay_bytes(frame, source, dest, from_endpoint in self.trusted)
            if self.endpoints[name].send(raw):
                self.counters.forwarded += 1
            else:
                self.counters.tx_refused += 1
        return dests

    def send_own(self, raw: bytes, endpoint: str | None = None) -> list[str]:
        """Send one of the daemon's own packed (unsigned) messages: to `endpoint`, or routed by its
        target; signed for every endpoint that has a key."""
        if endpoint is not None:
            dest = self.signing.get(endpoint)
            ok = self.endpoints[endpoint].send(dest.sign(raw) if dest is not None else raw)
            self.counters.own_sent += 1
            if not ok:
                self.counters.tx_refused += 1
            return [endpoint] if ok else []
        frame = parse_frame(raw)
        if frame is None:
            self.counters.own_unparsable += 1
            return []
        self.counters.own_sent += 1
        return self._forward(None, frame)
