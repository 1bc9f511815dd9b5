"""Fixtures of the controller service tests: OD4 CIDs of this suite's range (140-159), an asyncio runner."""

from __future__ import annotations

import asyncio
import itertools
from collections.abc import Callable, Coroutine, Iterator
from typing import Any

import pytest

#: The OD4 CIDs this test suite may use (other suites run concurrently on this machine).
CID_RANGE = range(140, 160)
_cids = itertools.cycle(CID_RANGE)


@pytest.fixture
def cid() -> int:
    """A CID of this suite's range, a different one for each test (round robin)."""
    return next(_cids)


@pytest.fixture
def run() -> Iterator[Callable[..., Any]]:
    """``run(coro, timeout=30)``: run a coroutine on a fresh event loop, failing it after ``timeout`` s."""

    def runner(coro: Coroutine[Any, Any, Any], timeout: float = 30.0) -> Any:
        async def bounded() -> Any:
            return await asyncio.wait_for(coro, timeout)

        return asyncio.run(bounded())

    yield runner
