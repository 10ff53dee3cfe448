"""The systemd notification protocol (sd_notify(3)) without libsystemd.

systemd passes a unix datagram socket in $NOTIFY_SOCKET (a path, or an abstract-namespace name when it
starts with '@'); a service with Type=notify sends newline-separated KEY=VALUE assignments to it:
READY=1 once it serves, WATCHDOG=1 at least every WatchdogSec (else systemd kills and restarts it),
STATUS=... for `systemctl status`, STOPPING=1 when it shuts down.

Every function is a no-op returning False when $NOTIFY_SOCKET is unset (run from a shell, in tests),
and never raises: a notification that cannot be sent must not take the control loop down with it.
The socket is non-blocking for the same reason: a full receive queue drops the ping (returns False)
instead of stalling a control tick.

Usage, in the daemon:
    sdnotify.status("links up, waiting for odometry"); sdnotify.ready()
    period = sdnotify.watchdog_interval_s()          # None: no watchdog configured
    ... every control tick, at most every period / 2:  sdnotify.watchdog()
    sdnotify.stopping()
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


def _address(env: Mapping[str, str]) -> str | None:
    addr = env.get("NOTIFY_SOCKET", "")
    if addr.startswith("@"):
        return "\0" + addr[1:]
    if addr.startswith("/"):
        return addr
    return None  # unset, or a transport this module does not speak (vsock:)


def notify(state: str, env: Mapping[str, str] | None = None) -> bool:
    """Send `state` (e.g. "READY=1\\nSTATUS=ok") to $NOTIFY_SOCKET; True when it was sent."""
    addr = _address(os.environ if env is None else env)
    if addr is None:
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            sock.setblocking(False)
            sock.sendto(state.encode("utf-8", "replace"), addr)
        return True
    except OSError:
        return False


def ready(status_text: str | None = None) -> bool:
    """READY=1: the service is up (Type=notify units count as started from here)."""
    return notify("READY=1" + (f"\nSTATUS={_one_line(status_text)}" if status_text is not None else ""))


def watchdog() -> bool:
    """WATCHDOG=1: the keep-alive ping; send it from the loop whose hanging should restart the service."""
    return notify("WATCHDOG=1")


def status(text: str) -> bool:
    """STATUS=text: one line shown by `systemctl status`."""
    return notify(f"STATUS={_one_line(text)}")


def stopping() -> bool:
    """STOPPING=1: the service is shutting down."""
    return notify("STOPPING=1")


def extend_timeout(seconds: float) -> bool:
    """EXTEND_TIMEOUT_USEC: ask for more start-up (or stop) time, e.g. while a large prior map loads."""
    return notify(f"EXTEND_TIMEOUT_USEC={max(0, int(seconds * 1e6))}")


def watchdog_interval_s(env: Mapping[str, str] | None = None) -> float | None:
    """The watchdog timeout systemd enforces (WatchdogSec), in s, or None when there is none for us.

    None when $WATCHDOG_USEC is unset, not a positive integer, or $WATCHDOG_PID names another process
    (the variables were inherited, e.g. by a child). Ping at about half of it (sd_watchdog_enabled(3)).
    """
    env = os.environ if env is None else env
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid is not None:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    return usec / 1e6


def _one_line(text: str) -> str:
    # A newline would start a new assignment: STATUS=x\nREADY=1 must not be possible from a message.
    return " ".join(str(text).splitlines())
