"""MAVLink telemetry logs (.tlog): every frame prefixed by its time, the layout pymavlink and
MAVExplorer read (8-byte big-endian microseconds since the Unix epoch, then the raw frame)."""

from __future__ import annotations

import struct
import time
from pathlib import Path


class TlogWriter:
    """Append-only .tlog writer; write errors are counted, never raised (logging must not stop
    the daemon)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "ab", buffering=1 << 16)
        self.frames = 0
        self.errors = 0

    def write(self, raw: bytes, t_unix_s: float | None = None) -> None:
        t = time.time() if t_unix_s is None else t_unix_s
        try:
            self._file.write(struct.pack(">Q", int(t * 1e6)) + raw)
            self.frames += 1
        except (OSError, ValueError):
            self.errors += 1

    def close(self) -> None:
        try:
            self._file.close()
        except OSError:
            self.errors += 1
