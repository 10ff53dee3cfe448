"""A stand-in for asyncio.open_connection whose connects complete when the test says so."""

from __future__ import annotations

import asyncio


class FakeWriter:
    """Stands in for the asyncio.StreamWriter of an opened connection."""

    closed = False

    def close(self):
        self.closed = True


def hold_connects(monkeypatch) -> tuple[FakeWriter, list[asyncio.Future]]:
    """Patch asyncio.open_connection: each connect waits on a new future, appended to the list returned;
    resolve it with (reader, writer) to complete that connect. Returns (a writer to use, the futures)."""
    opened: list[asyncio.Future] = []

    async def connect(host, port):
        opened.append(asyncio.get_running_loop().create_future())
        return await opened[-1]

    monkeypatch.setattr(asyncio, "open_connection", connect)
    return FakeWriter(), opened


async def connect_as_cancelled(task: asyncio.Task, opened: list[asyncio.Future], writer: FakeWriter,
                               timeout_s: float = 5.0) -> bool:
    """Wait for `task`'s held connect, complete it and cancel `task` in the same loop iteration (the
    race a shutdown meets); True if the task then ended within timeout_s."""
    while not opened:
        await asyncio.sleep(0)
    opened[0].set_result((asyncio.StreamReader(), writer))  # the connect completes ...
    task.cancel()  # ... in the same loop iteration as the cancel
    done, _ = await asyncio.wait({task}, timeout=timeout_s)
    return bool(done)
