"""Logging: structlog, one JSON object per line on stdout (journald keeps them; `journalctl -o cat`).

Every line has "timestamp" (ISO 8601, UTC), "level", "event" (one event name per line) and the
key=value context of the call:
    log = structlog.get_logger().bind(part="router")
    log.info("link_up", link="gcs", url="udpin:0.0.0.0:14550")
    {"part": "router", "link": "gcs", "url": "udpin:0.0.0.0:14550", "event": "link_up", "level": "info",
     "timestamp": "2025-01-01T12:00:00.000000Z"}

Non-finite floats (h_min is +inf in free space) become the strings "inf", "-inf", "nan", so that every
line is strict JSON; numpy scalars and arrays become numbers and lists. Messages of the standard
`logging` module (asyncio's "Task exception was never retrieved", libraries) go through the same
renderer, so stdout holds nothing but JSON lines.

The mapping worker is a spawned process with no logging configuration of its own: the daemon hands it
`worker_log_setup(level)` (mapping.worker.WorkerConfig.log_setup), so its lines are JSON too, on the
same stream as this process's.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import sys
from typing import Any, TextIO

import structlog

LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}
#: Where this process's last configure_logging call sent the lines: "stderr" for sys.stderr (the bench
#: commands keep stdout for their figures), else "stdout" (a spawned process has no other stream to share).
_stream_name = "stdout"


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if hasattr(value, "tolist") and hasattr(value, "dtype"):  # numpy scalar or array
        return _finite(value.tolist())
    return value


def _strict_json_values(_logger, _method, event_dict: dict) -> dict:
    return {k: _finite(v) for k, v in event_dict.items()}


def _dumps(obj: Any, **kw) -> str:
    kw.setdefault("default", str)
    try:
        return json.dumps(obj, allow_nan=False, **kw)
    except ValueError:  # a NaN _strict_json_values could not reach: a log call must never raise
        return json.dumps(obj, **kw)


class _NeverRaising:
    """A text stream wrapper whose writes never raise (a closed or broken stdout must not take the
    control loop down with it); lines that could not be written are counted."""

    def __init__(self, stream: TextIO):
        self.stream = stream
        self.lost_lines = 0

    def write(self, text: str) -> int:
        try:
            return self.stream.write(text)
        except (OSError, ValueError):
            self.lost_lines += 1
            return 0

    def flush(self) -> None:
        try:
            self.stream.flush()
        except (OSError, ValueError):
            pass


def configure_logging(level: str = "info", stream: TextIO | None = None) -> None:
    """Send structlog and stdlib logging at `level` and above (debug|info|warning|error) to `stream`
    (default: sys.stdout at call time) as JSON lines. Calling it again reconfigures."""
    if level not in LEVELS:
        raise ValueError(f"log level {level!r} is invalid: must be one of {', '.join(LEVELS)}")
    levelno = LEVELS[level]
    global _stream_name
    _stream_name = "stderr" if stream is not None and stream is sys.stderr else "stdout"
    stream = _NeverRaising(sys.stdout if stream is None else stream)
    shared = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]
    structlog.configure(
        processors=[*shared, structlog.processors.StackInfoRenderer(), structlog.processors.format_exc_info,
                    _strict_json_values, structlog.processors.JSONRenderer(serializer=_dumps)],
        wrapper_class=structlog.make_filtering_bound_logger(levelno),
        logger_factory=structlog.PrintLoggerFactory(file=stream),
        # Not cached: module-level loggers made before this call must pick up the configuration.
        cache_logger_on_first_use=False,
    )

    formatter = structlog.stdlib.ProcessorFormatter(
        foreign_pre_chain=[*shared, structlog.stdlib.add_logger_name, structlog.stdlib.ExtraAdder()],
        processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, structlog.processors.format_exc_info,
                    _strict_json_values, structlog.processors.JSONRenderer(serializer=_dumps)],
    )
    handler = logging.StreamHandler(stream)
    handler.setFormatter(formatter)
    handler._safer_splat = True  # ours, to replace on reconfiguration without touching other handlers
    root = logging.getLogger()
    for old in [h for h in root.handlers if getattr(h, "_safer_splat", False)]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(levelno)


def _configure_named(level: str, stream_name: str) -> None:
    configure_logging(level, sys.stderr if stream_name == "stderr" else None)


def worker_log_setup(level: str) -> functools.partial:
    """A picklable callable for a spawned process (mapping.worker.WorkerConfig.log_setup) that
    configures its logging like this process's: JSON lines at `level`, on that process's stderr if
    this process's last configure_logging call sent its lines to sys.stderr, else on its stdout."""
    if level not in LEVELS:
        raise ValueError(f"log level {level!r} is invalid: must be one of {', '.join(LEVELS)}")
    return functools.partial(_configure_named, level, _stream_name)
