"""companion.service.timeouts.wait_for: a cancellation that arrives together with the awaited result still
cancels the caller (asyncio.wait_for before Python 3.12 returned the result and lost it, which hung
the daemon's shutdown on its sensor tasks); a timeout cancels the awaitable and lets it finish first."""

from __future__ import annotations

import asyncio

import pytest

from companion.service.timeouts import open_connection, wait_for

from .fake_connections import connect_as_cancelled, hold_connects

pytestmark = pytest.mark.timeout(30)


def test_a_cancel_that_comes_with_the_result_still_cancels_the_caller():
    async def main():
        queue: asyncio.Queue = asyncio.Queue()
        went_on = []

        async def consumer():
            while True:
                try:
                    went_on.append(await wait_for(queue.get(), 10.0))
                except asyncio.TimeoutError:
                    pass

        task = asyncio.create_task(consumer())
        for _ in range(3):
            await asyncio.sleep(0)  # the consumer waits in queue.get()
        queue.put_nowait("item")  # its get() completes ...
        task.cancel()  # ... in the same loop iteration as the cancel
        done, _ = await asyncio.wait({task}, timeout=5.0)
        return done, task, went_on

    done, task, went_on = asyncio.run(main())
    assert done and task.cancelled() and went_on == []


def test_a_timeout_cancels_the_read_and_the_stream_can_be_read_again_at_once():
    async def main():
        reader = asyncio.StreamReader()
        with pytest.raises(asyncio.TimeoutError):
            await wait_for(reader.read(10), 0.01)
        reader.feed_data(b"abc")  # a second read would raise RuntimeError if the first still waited
        return await wait_for(reader.read(10), 5.0)

    assert asyncio.run(main()) == b"abc"


def test_the_result_and_the_error_of_the_awaitable_come_through():
    async def fails():
        raise ValueError("broken")

    async def main():
        assert await wait_for(asyncio.sleep(0, "done"), 5.0) == "done"
        with pytest.raises(ValueError, match="broken"):
            await wait_for(fails(), 5.0)

    asyncio.run(main())


def test_a_connection_that_opens_with_the_cancel_is_closed_before_the_cancel_reaches_the_caller(monkeypatch):
    writer, opened = hold_connects(monkeypatch)
    closed_at_cancel = []

    async def main():
        async def caller():
            try:
                await open_connection("127.0.0.1", 9, 10.0)
            except asyncio.CancelledError:
                closed_at_cancel.append(writer.closed)
                raise

        task = asyncio.create_task(caller())
        ended = await connect_as_cancelled(task, opened, writer)
        return ended, task

    done, task = asyncio.run(main())
    assert done and task.cancelled() and closed_at_cancel == [True]


def test_a_result_that_comes_after_the_cancel_is_discarded_and_a_cancelled_one_is_not():
    async def main():
        discarded = []
        gate = asyncio.Event()

        async def ignores_its_cancel():
            try:
                await gate.wait()
            except asyncio.CancelledError:
                pass  # e.g. a handshake that completes anyway
            await asyncio.sleep(0)
            return "late"

        for aw in (ignores_its_cancel(), asyncio.sleep(10.0)):
            task = asyncio.create_task(wait_for(aw, 10.0, discard=discarded.append))
            for _ in range(3):
                await asyncio.sleep(0)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            for _ in range(3):
                await asyncio.sleep(0)  # the late result arrives after the caller is gone
        assert await wait_for(asyncio.sleep(0, "kept"), 5.0, discard=discarded.append) == "kept"
        return discarded

    assert asyncio.run(main()) == ["late"]


def test_a_failing_discard_does_not_replace_the_callers_cancellation():
    async def main():
        reported = []
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(lambda _, context: reported.append(context["exception"]))
        got = asyncio.Event()

        def discard(_):
            raise OSError("close failed")

        async def value():
            await got.wait()
            return 1

        task = asyncio.create_task(wait_for(value(), 10.0, discard=discard))
        for _ in range(3):
            await asyncio.sleep(0)
        got.set()
        await asyncio.sleep(0)  # value() is scheduled to finish with the cancel below
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return reported

    reported = asyncio.run(main())
    assert [str(e) for e in reported] == ["close failed"]
