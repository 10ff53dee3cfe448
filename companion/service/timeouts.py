"""A timeout on one await that never loses the caller's cancellation.

    data = await wait_for(reader.read(65536), idle_timeout_s)   # asyncio.TimeoutError when idle

`asyncio.wait_for` before Python 3.12 swallows a cancellation that arrives in the same loop iteration
as the awaited result: it returns the result, and the cancelled task runs on as if nothing had
happened (CPython gh-86296, bpo-42130). A loop that reads a busy stream through it (a read
completes every few iterations) then ignores the cancel that was meant to stop it, and whoever awaits
that task after cancelling it waits forever: the daemon's shutdown hung that way on its sensor tasks.
Here a cancellation always propagates, and the result that came with it is dropped (the bytes of that
read, the queue item taken then: nothing that a task on its way out still needs), or handed to
`discard` when it holds something that must be released: a connection that opened as the caller was
cancelled is closed (`open_connection`), not left open with nobody to close it.
"""

from __future__ import annotations

import asyncio
from typing import Awaitable, Callable, TypeVar

T = TypeVar("T")


async def wait_for(aw: Awaitable[T], timeout_s: float, *, discard: Callable[[T], object] | None = None) -> T:
    """The result of `aw`, or asyncio.TimeoutError after timeout_s (`aw` is then cancelled, and has
    finished when this returns: a StreamReader can be read again at once). Cancelling the caller
    cancels `aw` and always raises CancelledError in the caller; a result of `aw` that comes anyway
    is passed to discard (before the CancelledError is raised when it came with the cancel)."""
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
        if inner.done():  # it finished in the loop iteration of the cancel
            _drop(inner, discard)
        else:  # it may still finish with a result, if it does not give in to its cancel
            inner.add_done_callback(lambda task: _drop(task, discard))
        raise
    if timed_out and inner.cancelled():
        raise asyncio.TimeoutError
    return inner.result()  # also when it finished before the timeout's cancel landed: nothing is lost


async def open_connection(host: str, port: int, timeout_s: float) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """asyncio.open_connection(host, port) within timeout_s (asyncio.TimeoutError). A connection that
    opens as the caller is cancelled is closed."""
    return await wait_for(asyncio.open_connection(host, port), timeout_s, discard=_close_connection)


def _close_connection(streams: tuple[asyncio.StreamReader, asyncio.StreamWriter]) -> None:
    streams[1].close()


def _drop(task: asyncio.Future, discard: Callable | None) -> None:
    """The outcome of a task whose caller was cancelled: an error is marked retrieved (no "exception was
    never retrieved" at garbage collection), a result goes to discard. An error of discard itself goes
    to the loop's exception handler: it must not replace the caller's CancelledError."""
    if task.cancelled() or task.exception() is not None or discard is None:
        return
    try:
        discard(task.result())
    except Exception as exc:  # noqa: BLE001 - reported, the cancellation goes on
        task.get_loop().call_exception_handler({"message": "discarding the result of a cancelled wait_for failed",
                                                "exception": exc, "future": task})
