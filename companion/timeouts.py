"""A timeout on one await that never loses the caller's cancellation.

    data = await wait_for(reader.read(65536), idle_timeout_s)   # asyncio.TimeoutError when idle

`asyncio.wait_for` before Python 3.12 swallows a cancellation that arrives in the same loop iteration
as the awaited result: it returns the result, and the cancelled task runs on as if nothing had
happened (CPython gh-86296, bpo-42130). A loop that reads a busy stream through it (a read
completes every few iterations) then ignores the cancel that was meant to stop it, and whoever awaits
that task after cancelling it waits forever: the daemon's shutdown hung that way on its sensor tasks.
Here a cancellation always propagates, and the result that came with it is dropped (the bytes of that
read, the queue item taken then: nothing that a task on its way out still needs).
"""

from __future__ import annotations

import asyncio
from typing import Awaitable, TypeVar

T = TypeVar("T")


async def wait_for(aw: Awaitable[T], timeout_s: float) -> T:
    """The result of `aw`, or asyncio.TimeoutError after timeout_s (`aw` is then cancelled, and has
    finished when this returns: a StreamReader can be read again at once). Cancelling the caller
    cancels `aw` and always raises CancelledError in the caller."""
    inner = asyncio.ensure_future(aw)
    timed_out = False
    try:
        done, _ = await asyncio.wait({inner}, timeout=timeout_s)
        if not done:
            timed_out = True
            inner.cancel()
            await asyncio.wait({inner})
    except asyncio.CancelledError:
        inner.cancel()
        inner.add_done_callback(_retrieve)  # a result or error that came with the cancel is dropped
        raise
    if timed_out and inner.cancelled():
        raise asyncio.TimeoutError
    return inner.result()  # also when it finished before the timeout's cancel landed: nothing is lost


def _retrieve(task: asyncio.Future) -> None:
    if not task.cancelled():
        task.exception()  # marks it retrieved: no "exception was never retrieved" at garbage collection
