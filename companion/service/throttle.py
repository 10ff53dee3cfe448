"""Rate-limited log lines and ground-station texts: at most one per key every period.

A daemon that logs every refused frame or every late decision floods the journal and the GCS console at
the rate of the fault. `Throttle.due(key, now)` says whether a line for `key` may go out now and how many
events it stands for (this one and those held back since the last line); the counters that count every
event are kept by the caller.
"""

from __future__ import annotations

import math


class Throttle:
    """At most one line per key every period_s (s, on the caller's monotonic clock)."""

    def __init__(self, period_s: float):
        if not period_s >= 0.0:
            raise ValueError(f"a throttle period is >= 0 s, got {period_s!r}")
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def due(self, key: str, now: float) -> int:
        """0 when a line for `key` went out less than period_s ago (this event is held back); otherwise the
        number of events the line now stands for, this one included (>= 1)."""
        if now - self._last.get(key, -math.inf) < self.period_s:
            self._held[key] = self._held.get(key, 0) + 1
            return 0
        self._last[key] = now
        return self._held.pop(key, 0) + 1
