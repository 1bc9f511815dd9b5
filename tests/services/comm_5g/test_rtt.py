"""State RTT: status sent -> the same status seen again in an update."""

from __future__ import annotations

import math
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from odvd import default_message_set
from services.comm_5g.rtt import StateRttTracker
from services.common.stats import percentile

ms = default_message_set()
ROOT = Path(__file__).resolve().parents[3]
INTERSECTION = ROOT / "scenarios" / "astazero-intersection.yaml"


def test_state_rtt_first_copy_counts() -> None:
    t = StateRttTracker(window=10.0)
    t.sent(111, 1.000, 1_000_000)
    t.sent(111, 1.001, 1_001_000)  # the same status on a second link: the first send counts
    s = t.received(111, 1.030, tick_us=1_020_000)
    assert s is not None and math.isclose(s.rtt, 0.030) and math.isclose(s.tick_wait, 0.020)
    assert math.isclose(s.software, 0.010)
    assert t.received(111, 1.040) is None  # a later copy
    assert t.received(999, 1.040) is None  # never sent
    assert math.isclose(t.latest_ms, 30.0)
    t.sent(112, 2.0, 2_000_000)
    s2 = t.received(112, 2.004)  # immediate relay: no tick wait
    assert s2 is not None and s2.tick_wait == 0 and math.isclose(s2.software, 0.004)


def test_state_rtt_percentiles_window_and_expiry() -> None:
    t = StateRttTracker(window=10.0, pending_ttl=1.0, max_pending=100)
    for i in range(100):
        t.sent(i, i * 0.05, 0)
        t.received(i, i * 0.05 + (i + 1) / 1000)
    n, p50, p99 = t.stats(5.0)
    assert n == 100 and math.isclose(p50, 50.0) and math.isclose(p99, 99.0)
    n, _, _ = t.stats(5.0 + 10.0 - 2.0)  # the first samples left the window
    assert 0 < n < 100
    assert t.stats(100.0)[0] == 0 and math.isnan(t.stats(100.0)[1])
    t.sent(1000, 200.0, 0)
    t.received(5, 201.5)  # expiry runs
    assert t.pending == 0 and t.expired == 1
    for i in range(150):
        t.sent(2000 + i, 300.0, 0)
    assert t.pending == 100


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.5), st.floats(0.0, 0.2)), min_size=1, max_size=300))
def test_state_rtt_percentiles_match_a_full_sort(steps: list[tuple[float, float]]) -> None:
    """The window is kept sorted incrementally (stats run at every update): same answer as sorting it."""
    t = StateRttTracker(window=2.0)
    now = 0.0
    for i, (gap, rtt) in enumerate(steps):
        now += gap
        t.sent(i, now - rtt, 0)
        t.received(i, now)
        n, p50, p99 = t.stats(now)
        window = sorted(s.rtt for s in t.samples())
        assert n == len(window)
        assert p50 == percentile(window, 50) * 1e3 and p99 == percentile(window, 99) * 1e3
