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
