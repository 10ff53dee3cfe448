"""companion.timeouts.wait_for: a cancellation that arrives together with the awaited result still
cancels the caller (asyncio.wait_for before Python 3.12 returned the result and lost it, which hung
the daemon's shutdown on its sensor tasks); a timeout cancels the awaitable and lets it finish first."""

from __future__ import annotations

import asyncio

import pytest

from companion.timeouts import wait_for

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
