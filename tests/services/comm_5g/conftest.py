"""Fixtures of the comm_5g tests: OD4 CIDs from this suite's range (120-139)."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import pytest

#: The OD4 CIDs this test suite may use (other suites run concurrently on this machine).
CID_RANGE = range(120, 140)
_cids = itertools.cycle(CID_RANGE)


@pytest.fixture
def cid() -> int:
    """A CID of this suite's range, a different one for each test (round robin)."""
    return next(_cids)


@pytest.fixture
def cids() -> Callable[[int], list[int]]:
    """``cids(n)``: n distinct CIDs of this suite's range."""

    def take(n: int) -> list[int]:
        assert n <= len(CID_RANGE)
        return [next(_cids) for _ in range(n)]

    return take
