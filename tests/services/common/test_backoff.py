"""Reconnect backoff: growth, jitter and bounds."""

from __future__ import annotations

import random
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from odvd import default_message_set
from services.common.backoff import Backoff

ms = default_message_set()
ROOT = Path(__file__).resolve().parents[3]
INTERSECTION = ROOT / "scenarios" / "astazero-intersection.yaml"


def test_backoff_grows_with_jitter_within_bounds() -> None:
    b = Backoff(0.1, 5.0, rng=random.Random(3))
    delays = [b.next() for _ in range(12)]
    assert all(0.1 <= d <= 5.0 for d in delays)
    assert delays[0] == pytest.approx(0.1)  # the first retry is quick
    assert max(delays[8:]) > 2.5  # reaches the cap region
    assert len(set(delays[6:])) > 1  # jittered, not a fixed value
    b.reset()
    assert b.next() == pytest.approx(0.1)


@given(st.integers(0, 200), st.floats(0.0, 1.0))
def test_backoff_bounds(n: int, jitter: float) -> None:
    b = Backoff(0.1, 5.0, jitter=jitter, rng=random.Random(n))
    for _ in range(n % 40):
        d = b.next()
        assert 0.1 <= d <= 5.0


def test_backoff_refuses_bad_settings() -> None:
    with pytest.raises(ValueError):
        Backoff(0.0, 1.0)
    with pytest.raises(ValueError):
        Backoff(2.0, 1.0)
    with pytest.raises(ValueError):
        Backoff(0.1, 1.0, jitter=2)
