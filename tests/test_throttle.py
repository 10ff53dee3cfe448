"""companion.service.throttle against a brute-force replay of the rule on an event sequence."""

from __future__ import annotations

import numpy as np
import pytest

from companion.service.throttle import Throttle


def _expected(events: list[tuple[str, float]], period_s: float) -> list[int]:
    """The rule spelled out: a line when the key's last line is period_s old or older (or there was none);
    it stands for the events of that key since its last line."""
    out, last_line, since = [], {}, {}
    for key, t in events:
        since[key] = since.get(key, 0) + 1
        if key not in last_line or t - last_line[key] >= period_s:
            out.append(since.pop(key))
            last_line[key] = t
        else:
            out.append(0)
    return out


@pytest.mark.parametrize("seed", range(5))
def test_lines_and_their_counts_follow_the_rule_per_key(seed):
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.exponential(0.3, 400))
    events = [(str(k), float(t)) for k, t in zip(rng.integers(0, 3, 400), times)]
    th = Throttle(1.0)
    got = [th.due(k, t) for k, t in events]
    assert got == _expected(events, 1.0)
    # Every event is accounted for by exactly one line, except those held back after each key's last line.
    assert sum(got) + sum(th._held.values()) == len(events)


def test_the_first_event_goes_out_a_burst_is_held_and_the_next_line_counts_it():
    th = Throttle(1.0)
    assert th.due("a", 10.0) == 1
    assert [th.due("a", 10.0 + 0.1 * i) for i in range(1, 10)] == [0] * 9
    assert th.due("b", 10.5) == 1  # another key is not held by the first
    assert th.due("a", 11.0) == 10  # exactly one period later: the nine held back and this one


def test_a_zero_period_lets_every_line_out_and_a_bad_period_is_refused():
    th = Throttle(0.0)
    assert [th.due("a", 1.0) for _ in range(3)] == [1, 1, 1]
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="throttle period"):
            Throttle(bad)
