"""The daemon's shutdown is bounded: a mapping stop that never returns is logged and left behind on a
thread that cannot hold the process (the loop's default executor would: asyncio.run joins it at its
end, the interpreter again at exit). Every step of it runs even when an earlier one fails: the failure
is logged (shutdown_step_failed) and counted."""

from __future__ import annotations

import asyncio
import threading

import pytest
from structlog.testing import capture_logs

import companion.daemon as daemon_module
from companion.config import config_from_dict
from companion.daemon import Daemon
from companion.service.threads import on_daemon_thread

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
            await on_daemon_thread(fails, "test")
        return await on_daemon_thread(lambda: 42, "test")

    assert asyncio.run(main()) == 42


STEPS = ("online_mapping_stop", "relay_close", "tlog_close")


@pytest.mark.parametrize("failing", STEPS)
def test_every_shutdown_step_runs_when_an_earlier_one_fails_and_the_failure_is_logged_and_counted(failing, tmp_path):
    daemon = Daemon(config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14977"},
                                      "ground_stations": [{"name": "gcs", "url": "udpin:127.0.0.1:14976"}],
                                      "telemetry": {"tlog_path": str(tmp_path / "flight.tlog")}}), None)
    ran = []

    def step(name, original):
        # The real step runs first, then the failing one raises: nothing is left open by the test.
        def fail_if_chosen():
            if name == failing:
                raise OSError(f"{name} broke")

        async def run_async(result):
            await result
            fail_if_chosen()

        def action():
            ran.append(name)
            result = original()
            if asyncio.iscoroutine(result):
                return run_async(result)
            fail_if_chosen()
            return result
        return action

    daemon.perception.stop = step("online_mapping_stop", daemon.perception.stop)
    daemon.relay.close = step("relay_close", daemon.relay.close)
    daemon.tlog.close = step("tlog_close", daemon.tlog.close)

    async def main():
        stop = asyncio.Event()
        run = asyncio.create_task(daemon.run(stop))
        while not daemon.links_up and not run.done():
            await asyncio.sleep(0.01)
        stop.set()
        await run  # does not raise: the failure is logged

    with capture_logs() as lines:
        asyncio.run(main())
    assert ran == list(STEPS)
    failed = [line for line in lines if line["event"] == "shutdown_step_failed"]
    assert [(f["step"], f["error"], f["log_level"]) for f in failed] == [(failing, f"OSError: {failing} broke", "error")]
    assert lines[-1]["event"] == "daemon_stopped"
    assert lines[-1]["daemon"]["shutdown_steps_failed"] == {failing: 1}


def test_a_daemon_task_that_raises_is_logged_counted_and_restarted(monkeypatch):
    monkeypatch.setattr(daemon_module, "TASK_RESTART_S", 0.01)
    daemon = Daemon(config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14977"},
                                      "ground_stations": [{"name": "gcs", "url": "udpin:127.0.0.1:14976"}]}), None)
    calls = []

    async def telemetry_that_fails_twice():
        calls.append(1)
        if len(calls) <= 2:
            raise ValueError("bad telemetry value")
        await asyncio.sleep(3600)

    daemon._telemetry = telemetry_that_fails_twice

    async def main():
        stop = asyncio.Event()
        run = asyncio.create_task(daemon.run(stop))
        while len(calls) < 3:
            await asyncio.sleep(0.01)
        stop.set()
        await run

    with capture_logs() as logs:
        asyncio.run(main())
    failed = [e for e in logs if e["event"] == "task_failed"]
    assert [e["task"] for e in failed] == ["telemetry", "telemetry"] and "bad telemetry value" in failed[0]["error"]
    assert daemon.counters.task_failures == {"telemetry": 2} and len(calls) == 3
