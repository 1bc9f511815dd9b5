"""Fixtures of the controller service tests: OD4 CIDs of this suite's range (140-159)."""

from __future__ import annotations

import itertools

import pytest

#: The OD4 CIDs this test suite may use (other suites run concurrently on this machine).
CID_RANGE = range(140, 160)
_cids = itertools.cycle(CID_RANGE)


@pytest.fixture
def cid() -> int:
    """A CID of this suite's range, a different one for each test (round robin)."""
    return next(_cids)
