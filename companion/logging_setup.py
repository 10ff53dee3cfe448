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
"""

from __future__ import annotations

import json
import logging
import math
import sys
from typing import Any, TextIO

import structlog

LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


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
        processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, _strict_json_values,
                    structlog.processors.JSONRenderer(serializer=_dumps)],
    )
    handler = logging.StreamHandler(stream)
    handler.setFormatter(formatter)
    handler._safer_splat = True  # ours, to replace on reconfiguration without touching other handlers
    root = logging.getLogger()
    for old in [h for h in root.handlers if getattr(h, "_safer_splat", False)]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(levelno)
