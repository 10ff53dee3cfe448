"""Work that must not hold the process: a call on a daemon thread of its own, awaited as a future."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable


def on_daemon_thread(fn: Callable[[], object], name: str) -> asyncio.Future:
    """A future of fn(), run on a daemon thread of its own. Not the loop's default executor: its
    threads are joined when asyncio.run ends and again at interpreter exit, so a call that never
    returns there would hold the process after the bounded shutdown gave up on it."""
    loop = asyncio.get_running_loop()
    fut = loop.create_future()

    def settle(ok: bool, value) -> None:
        if fut.done():  # the awaiting task gave up on it (timeout)
            return
        if ok:
            fut.set_result(value)
        else:
            fut.set_exception(value)

    def run() -> None:
        try:
            ok, value = True, fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the awaiting task
            ok, value = False, exc
        try:
            loop.call_soon_threadsafe(settle, ok, value)
        except RuntimeError:  # the loop is closed: nobody waits any more
            pass

    threading.Thread(target=run, name=name, daemon=True).start()
    return fut
