"""The daemon's shutdown is bounded: a mapping stop that never returns is logged and left behind on a
thread that cannot hold the process (the loop's default executor would: asyncio.run joins it at its
end, the interpreter again at exit)."""

from __future__ import annotations

import asyncio
import threading

import pytest
from structlog.testing import capture_logs

import companion.daemon as daemon_module
from companion.config import config_from_dict
from companion.daemon import Daemon

pytestmark = pytest.mark.timeout(60)


def test_a_mapping_stop_that_never_returns_is_logged_and_left_on_a_daemon_thread(monkeypatch):
    monkeypatch.setattr(daemon_module, "SHUTDOWN_MAPPING_S", 0.2)
    daemon = Daemon(config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14979"},
                                      "ground_stations": [{"name": "gcs", "url": "udpin:127.0.0.1:14978"}]}), None)
    release = threading.Event()
    stuck_on = []

    def stop_that_hangs():
        stuck_on.append(threading.current_thread())
        release.wait(10.0)

    daemon.perception.stop = stop_that_hangs

    async def main():
        stop = asyncio.Event()
        run = asyncio.create_task(daemon.run(stop))
        while not daemon.links_up:
            await asyncio.sleep(0.01)
        stop.set()
        await run

    try:
        with capture_logs() as lines:
            asyncio.run(main())  # returns although the stop still hangs
        thread = stuck_on[0]
        assert thread.daemon and thread.is_alive()
        events = [line["event"] for line in lines]
        assert "online_mapping_stop_stuck" in events and events[-1] == "daemon_stopped"
    finally:
        release.set()


def test_a_mapping_stop_that_fails_reaches_the_awaiting_task():
    async def main():
        def fails():
            raise ValueError("worker handle broken")

        with pytest.raises(ValueError, match="worker handle broken"):
            await daemon_module.on_daemon_thread(fails, "test")
        return await daemon_module.on_daemon_thread(lambda: 42, "test")

    assert asyncio.run(main()) == 42
