"""The services' nearest-rank percentile."""

from __future__ import annotations

import math
from pathlib import Path

from odvd import default_message_set
from services.common.stats import percentile

ms = default_message_set()
ROOT = Path(__file__).resolve().parents[3]
INTERSECTION = ROOT / "scenarios" / "astazero-intersection.yaml"


def test_percentile_nearest_rank() -> None:
    v = sorted(range(1, 11))
    assert percentile(v, 50) == 5 and percentile(v, 99) == 10 and percentile(v, 0) == 1
    assert math.isnan(percentile([], 50))
