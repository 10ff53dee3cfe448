"""Shared by the loopback and PX4 SITL tests: the push-flight report printed at the end of a run."""

from __future__ import annotations

import pytest

_PUSH_LINES: list[str] = []


@pytest.fixture
def push_report():
    """Call with a line (sitl_tests.push_flights.PushResult.line()); every line is printed in the
    terminal summary, passed, failed or expected to fail alike."""
    return _PUSH_LINES.append


def pytest_terminal_summary(terminalreporter):
    if _PUSH_LINES:
        terminalreporter.section("push flights (ground truth)")
        for line in _PUSH_LINES:
            terminalreporter.write_line(line)
