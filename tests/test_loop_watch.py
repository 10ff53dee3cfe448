"""The daemon's loop watch: a callback that keeps the event loop busy is measured, counted and logged."""

from __future__ import annotations

import asyncio
import time

import pytest
from structlog.testing import capture_logs

from companion.config import config_from_dict
from companion.daemon import LOOP_PROBE_S, Daemon

pytestmark = pytest.mark.timeout(60)


def test_a_callback_that_blocks_the_loop_is_measured_counted_and_logged():
    daemon = Daemon(config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14975"},
                                      "ground_stations": [{"name": "gcs", "url": "udpin:127.0.0.1:14974"}]}), None)
    block_s = 0.06

    async def main():
        stop = asyncio.Event()
        run = asyncio.create_task(daemon.run(stop))
        await asyncio.sleep(0.2)  # the watch is running
        before = daemon.counters.loop_blocks
        time.sleep(block_s)  # the loop is held here: nothing else runs
        await asyncio.sleep(0.05)
        after = daemon.counters.loop_blocks
        stop.set()
        await run
        return before, after

    with capture_logs() as logs:
        before, after = asyncio.run(main())
    assert after >= before + 1
    # The block began at most one probe period after the watch's timer was armed.
    assert (block_s - LOOP_PROBE_S) * 1e3 <= daemon.counters.loop_late_max_ms < 1e3
    blocked = [e for e in logs if e["event"] == "event_loop_blocked"]
    assert blocked and blocked[0]["late_ms"] >= (block_s - LOOP_PROBE_S) * 1e3
