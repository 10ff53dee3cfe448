"""The status file `safer-splat status` reads (config telemetry.status_path): the daemon's last counters."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import structlog

log = structlog.get_logger("safer_splat")


def write_status(path: str, snapshot: dict) -> None:
    """Replace the status file atomically (write a sibling, then rename); errors are logged, not raised."""
    target = Path(path)
    tmp = target.with_name(target.name + ".tmp")
    try:
        tmp.write_text(json.dumps({"time_unix_s": time.time(), **snapshot}, default=str))
        os.replace(tmp, target)
    except OSError as exc:
        log.warning("status_write_failed", path=path, error=str(exc))
