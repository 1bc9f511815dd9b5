"""Suite-wide settings: where the reference peer lives, and skips that say why."""

from __future__ import annotations

import asyncio
import os
import sys
from collections.abc import Callable, Coroutine, Iterator
from pathlib import Path
from typing import Any

import pytest

#: the CAN back-ends, CIDs and OD4 collectors of the device-service tests
pytest_plugins = ["tests.support.devices"]

REPO = Path(__file__).resolve().parent.parent
ARTIFACTS = REPO / "artifacts"


def _pycluon_bin() -> Path | None:
    try:
        import pycluon
    except ImportError:
        return None
    return Path(pycluon.__file__).parent / "bin"


@pytest.fixture(scope="session")
def pycluon_bin() -> Path:
    """Folder of libcluon's tools bundled with pycluon (called directly: its console scripts break binary stdout)."""
    path = _pycluon_bin()
    if path is None or not (path / "cluon-msc").exists():
        pytest.fail("pycluon (the libcluon reference peer) is a test dependency and must be installed")
    return path


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


@pytest.fixture(scope="session")
def python_exe() -> str:
    return sys.executable


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """vcan tests need SocketCAN; on a machine without it they skip and say so (CI runs them in a VM)."""
    if os.environ.get("CIC_REQUIRE_VCAN") == "1":
        return
    import socket

    have = False
    if hasattr(socket, "AF_CAN"):
        try:
            s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
            try:
                s.bind(("vcan0",))
                have = True
            finally:
                s.close()
        except OSError:
            have = False
    if have:
        return
    reason = "needs SocketCAN vcan0, which this kernel lacks; CI runs these in a VM (scripts/vm-run)"
    skip = pytest.mark.skip(reason=reason)
    for item in items:
        if "vcan" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def cic() -> list[str]:
    """The command line that runs the project's ``cic`` console script with this interpreter."""
    return [sys.executable, "-m", "tools.cli"]


@pytest.fixture
def run() -> Iterator[Callable[..., Any]]:
    """``run(coro, timeout=30)``: run a coroutine on a fresh event loop, failing it after ``timeout`` s."""

    def runner(coro: Coroutine[Any, Any, Any], timeout: float = 30.0) -> Any:
        async def bounded() -> Any:
            return await asyncio.wait_for(coro, timeout)

        return asyncio.run(bounded())

    yield runner
