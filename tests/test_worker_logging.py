"""The mapping worker's own log lines: JSON like the daemon's, on the daemon's stream (SPEC.md section 3)."""

import functools
import io
import json
import logging
import sys
import time

import pytest
import structlog
from structlog.testing import capture_logs

from companion.service.logging_setup import configure_logging, worker_log_setup
from mapping.gaussians import Gaussians
from mapping.worker import MappingWorker, WorkerConfig
from tests.perception_settings import online_map_settings


class LoggingMapper:
    """A mapper that logs on construction through structlog, as mapping code does in the worker
    (mapping.rasterize's rasterizer_backend): one info line and one debug line."""

    def __init__(self, config, prior):
        log = structlog.get_logger().bind(part="test_mapper")
        log.info("test_mapper_built", gaussians=0, h_min=float("inf"))
        log.debug("test_mapper_debug")
        self.g = Gaussians.empty()

    def add_keyframe(self, kf) -> int:
        return 0

    def refine(self, iterations: int) -> None:
        pass

    def gaussians(self) -> Gaussians:
        return self.g


@pytest.fixture(autouse=True)
def reset_logging(monkeypatch):
    import companion.service.logging_setup

    monkeypatch.setattr(companion.service.logging_setup, "_stream_name", companion.service.logging_setup._stream_name)
    yield
    structlog.reset_defaults()
    root = logging.getLogger()
    for h in [h for h in root.handlers if getattr(h, "_safer_splat", False)]:
        root.removeHandler(h)


def _run_worker(log_setup, timeout_s: float = 30.0) -> MappingWorker:
    """Start a worker with LoggingMapper, wait until it has built the mapper, stop it."""
    w = MappingWorker(WorkerConfig(mapper_factory=LoggingMapper, capacity=100, nice=0, idle_refine_calls=0,
                                   idle_wait_s=0.01, log_setup=log_setup))
    try:
        w.start()
        deadline = time.monotonic() + timeout_s
        while not w.ready and w.is_alive() and time.monotonic() < deadline:
            w.poll()
            time.sleep(0.01)
        assert w.ready, w.counters()
    finally:
        w.stop()
    return w


def _json_lines(text: str) -> list[dict]:
    recs = []
    for line in text.splitlines():
        if line.strip():
            rec = json.loads(line)  # every line is one JSON object: nothing else on the stream
            assert isinstance(rec, dict) and "event" in rec, line
            recs.append(rec)
    return recs


def test_the_workers_log_lines_are_json_on_stdout_at_the_daemons_level(capfd):
    configure_logging("info", io.StringIO())  # the parent's own lines elsewhere: stdout is the worker's
    _run_worker(worker_log_setup("info"))
    out, _ = capfd.readouterr()
    recs = _json_lines(out)
    built = [r for r in recs if r["event"] == "test_mapper_built"]
    assert len(built) == 1 and built[0]["level"] == "info" and built[0]["part"] == "test_mapper"
    assert built[0]["h_min"] == "inf" and built[0]["timestamp"].endswith("Z")  # the daemon's renderer
    assert not [r for r in recs if r["event"] == "test_mapper_debug"]  # below the level


def test_a_process_logging_to_stderr_gets_a_worker_logging_to_stderr(capfd):
    configure_logging("info", sys.stderr)  # as the bench commands do, to keep stdout for their figures
    _run_worker(worker_log_setup("info"))
    out, err = capfd.readouterr()
    assert out.strip() == ""
    events = [r["event"] for r in _json_lines(err)]
    assert "test_mapper_built" in events and "mapping_worker_started" in events


def test_a_failing_log_setup_is_reported_and_counted_and_the_worker_maps_on():
    w = MappingWorker(WorkerConfig(mapper_factory=LoggingMapper, capacity=100, nice=0, idle_wait_s=0.01,
                                   log_setup=functools.partial(configure_logging, "verbose")))
    with capture_logs() as logs:
        try:
            w.start()
            deadline = time.monotonic() + 30.0
            while not w.ready and w.is_alive() and time.monotonic() < deadline:
                w.poll()
                time.sleep(0.01)
            assert w.ready  # the mapper was built and takes keyframes despite the broken log set-up
            assert w.counters()["log_setup_errors"] == 1 and w.counters()["mapper_errors"] == 0
        finally:
            w.stop()
    assert w.counters()["restarts"] == 0 and "log level 'verbose' is invalid" in w.last_error
    errors = [e for e in logs if e["event"] == "mapping_error"]
    assert len(errors) == 1 and errors[0]["where"] == "log_setup" and errors[0]["log_level"] == "error"
    assert not [e for e in logs if e["event"] == "mapping_worker_fatal"]


def test_log_setup_must_be_callable():
    with pytest.raises(ValueError, match="log_setup"):
        WorkerConfig(log_setup="info")


def test_the_daemons_worker_gets_its_configured_log_level(monkeypatch):
    configure_logging("warning", io.StringIO())  # as `safer-splat run` does before making the daemon
    settings = online_map_settings(monkeypatch, {"map": {"source": "none"}, "logging": {"level": "debug"},
                                                 "sensors": {"depth": {"stream": "tcp:127.0.0.1:5600"}}})
    setup = settings["log_setup"]
    assert setup.args == worker_log_setup("debug").args == ("debug", "stdout")
    setup()  # what the worker runs: the daemon's JSON logging at the configured level
    assert structlog.get_config()["wrapper_class"] is structlog.make_filtering_bound_logger(logging.DEBUG)
