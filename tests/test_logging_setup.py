"""Logs: one strict JSON object per line on stdout, with timestamp, level, event and context."""

import io
import json
import logging

import numpy as np
import pytest
import structlog

from companion.service.logging_setup import configure_logging


def _strict(line: str) -> dict:
    def no_constants(name):
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(line, parse_constant=no_constants)


@pytest.fixture
def stream():
    buf = io.StringIO()
    yield buf
    structlog.reset_defaults()
    root = logging.getLogger()
    for h in [h for h in root.handlers if getattr(h, "_safer_splat", False)]:
        root.removeHandler(h)


def test_log_line_is_json_with_event_level_timestamp_and_context(stream):
    configure_logging("info", stream)
    structlog.get_logger().info("link_up", link="gcs", port=14550, h_min=float("inf"), u=np.array([0.5, -1.0]))
    lines = stream.getvalue().splitlines()
    assert len(lines) == 1
    rec = _strict(lines[0])
    assert rec["event"] == "link_up" and rec["level"] == "info" and rec["timestamp"].endswith("Z")
    assert rec["link"] == "gcs" and rec["port"] == 14550 and rec["h_min"] == "inf" and rec["u"] == [0.5, -1.0]


def test_level_filters_and_reconfiguring_changes_it(stream):
    configure_logging("warning", stream)
    log = structlog.get_logger()
    log.info("quiet")
    log.warning("loud")
    configure_logging("debug", stream)
    log.debug("now_visible")
    assert [_strict(line)["event"] for line in stream.getvalue().splitlines()] == ["loud", "now_visible"]


def test_stdlib_logging_is_rendered_as_json_too(stream):
    configure_logging("info", stream)
    logging.getLogger("asyncio").error("Task exception was never retrieved")
    rec = _strict(stream.getvalue().splitlines()[-1])
    assert rec["event"] == "Task exception was never retrieved" and rec["level"] == "error"
    assert rec["logger"] == "asyncio"


def test_exceptions_are_inside_the_json_line(stream):
    configure_logging("info", stream)
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        structlog.get_logger().exception("filter_failed")
    lines = stream.getvalue().splitlines()
    assert len(lines) == 1 and "RuntimeError: boom" in _strict(lines[0])["exception"]


def test_a_stdlib_exception_carries_its_traceback_not_the_traceback_objects_repr(stream):
    configure_logging("info", stream)
    try:
        raise ValueError("cannot convert float NaN to integer")
    except ValueError:
        logging.getLogger("companion.link.router").exception("intercept_failed endpoint=%s", "gcs")
    rec = _strict(stream.getvalue().splitlines()[-1])
    assert "Traceback (most recent call last)" in rec["exception"] and "ValueError: cannot convert" in rec["exception"]
    assert "<traceback object" not in stream.getvalue()


def test_unknown_level_is_rejected():
    with pytest.raises(ValueError, match="verbose"):
        configure_logging("verbose")
