"""Fixtures of the comm_5g tests: OD4 CIDs from this suite's range (120-139) and an asyncio runner."""

from __future__ import annotations

import asyncio
import itertools
from collections.abc import Callable, Coroutine, Iterator
from typing import Any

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


@pytest.fixture
def run() -> Iterator[Callable[..., Any]]:
    """``run(coro, timeout=30)``: run a coroutine on a fresh event loop, failing it after ``timeout`` s."""

    def runner(coro: Coroutine[Any, Any, Any], timeout: float = 30.0) -> Any:
        async def bounded() -> Any:
            return await asyncio.wait_for(coro, timeout)

        return asyncio.run(bounded())

    yield runner
