"""Fixtures of the device-service tests (a pytest plugin, loaded by tests/conftest.py): CAN back-ends, OD4
CIDs (160-189), collecting OD4 traffic.

The back-to-back CAN suite runs over every back-end this machine has:

* ``virtual`` -- python-can's in-process bus, everywhere;
* ``udp_multicast`` -- python-can's multicast bus across sockets.  It joins and sends on the default route
  and cannot pin an interface, so these cases run only inside a private network namespace:
  ``tests/services/test_netns.py`` re-runs the suite under ``unshare -n`` with ``CIC_DEVICES_NETNS=1``, where
  only they (and the closed-loop test, which asks for the ``in_netns`` fixture) are collected;
* ``udp_loopback`` -- the project's multicast bus pinned to 127.0.0.1 (what the demo uses), everywhere
  outside the namespace; like ``socketcan`` it has a file descriptor, so the port reads it on the event loop;
* ``socketcan`` on ``vcan0`` -- marked ``vcan``: it runs in the CI VM (``scripts/vm-run``) and skips, saying
  why, on a kernel without CAN (see tests/conftest.py).
"""

from __future__ import annotations

import asyncio
import itertools
import os
import uuid
from collections import defaultdict
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest

from odvd import Envelope
from odvd.session import OD4Session
from services.common.canbus.port import CanBusConfig

IN_NETNS = os.environ.get("CIC_DEVICES_NETNS") == "1"
# The CI VM runs without KVM (emulated CPUs, sharing the host's 2 cores): its event loops were seen late by up
# to 300 ms.  Timing bounds there are loose (the behaviour is still checked); the tight ones (the watchdog
# within 200 ms + one period, the 50 Hz rate, the jerk limit) are asserted on the host back-ends.
IN_EMULATED_VM = os.environ.get("CIC_IN_VM") == "1"
TIMING_SLACK = 0.8 if IN_EMULATED_VM else 0.025
NETNS_CAN_GROUP = "239.74.163.2"

BACKENDS = ["virtual", "udp_loopback", "udp_multicast", "socketcan"]
_ports = itertools.count(43200 + (os.getpid() % 500) * 4)
_cids = itertools.count(0)


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "can_backend" in metafunc.fixturenames:
        params = [pytest.param("virtual", id="virtual")]
        if IN_NETNS:
            params.append(pytest.param("udp_multicast", id="udp_multicast"))
        else:
            params.append(pytest.param("udp_loopback", id="udp_loopback"))
        params.append(pytest.param("socketcan", id="socketcan", marks=pytest.mark.vcan))
        metafunc.parametrize("can_backend", params)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Inside the namespace run only what needs it; outside, leave those out (test_netns.py runs them)."""
    keep, drop = [], []
    for item in items:
        callspec = getattr(item, "callspec", None)
        udp = callspec is not None and callspec.params.get("can_backend") == "udp_multicast"
        needs_netns = udp or "in_netns" in getattr(item, "fixturenames", ())
        (keep if needs_netns == IN_NETNS else drop).append(item)
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = keep


@pytest.fixture
def in_netns() -> None:
    """Marks a test that runs only inside the private network namespace (see test_netns.py)."""
    if not IN_NETNS:
        pytest.skip("runs inside a private network namespace (tests/services/test_netns.py)")


@pytest.fixture
def cid(request: pytest.FixtureRequest) -> int:
    """A CID of the device-service range (160-189) for this test: spread so that consecutive tests differ."""
    return 160 + next(_cids) % 30


def bus_config(backend: str) -> CanBusConfig:
    if backend == "virtual":
        return CanBusConfig("virtual", f"test-{uuid.uuid4().hex[:8]}")
    if backend == "udp_loopback":
        return CanBusConfig("udp_loopback", NETNS_CAN_GROUP, options={"port": next(_ports)})
    if backend == "udp_multicast":
        assert IN_NETNS, "udp_multicast only inside the private network namespace"
        return CanBusConfig("udp_multicast", NETNS_CAN_GROUP, options={"port": next(_ports)})
    if backend == "socketcan":
        return CanBusConfig("socketcan", "vcan0")
    raise ValueError(backend)


@pytest.fixture
def can_bus(can_backend: str) -> CanBusConfig:
    """A fresh bus of the parametrised back-end (one virtual channel / one UDP port per test)."""
    return bus_config(can_backend)


@dataclass
class Collected:
    envelopes: list[Envelope] = field(default_factory=list)
    by_type: dict[tuple[str, int], list[tuple[Any, Envelope]]] = field(default_factory=lambda: defaultdict(list))

    def of(self, name: str, sender: int | None = None) -> list[tuple[Any, Envelope]]:
        if sender is not None:
            return list(self.by_type.get((name, sender), []))
        return [x for (n, _), v in self.by_type.items() if n == name for x in v]

    def clear(self) -> None:
        self.envelopes.clear()
        self.by_type.clear()


@pytest.fixture
async def od4_listener(cid: int) -> AsyncIterator[tuple[OD4Session, Collected]]:
    """An OD4 session on 127.0.0.1 that records every message it receives, decoded."""
    col = Collected()
    async with OD4Session(cid, mcast_if="127.0.0.1", sender_stamp=99) as od4:

        def on_env(env: Envelope) -> None:
            col.envelopes.append(env)
            try:
                name = od4.messages.name_of(env.data_type)
                msg = od4.messages.unpack(env)
            except Exception:
                return
            col.by_type[(name, env.sender_stamp)].append((msg, env))

        od4.on_envelope(on_env)
        yield od4, col


async def wait_for(pred: Any, timeout: float = 3.0, interval: float = 0.01) -> bool:
    """Poll ``pred()`` until true or ``timeout`` s have passed (3 x in the emulated VM); returns the last value."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout * (3.0 if IN_EMULATED_VM else 1.0)
    while True:
        v = pred()
        if v or loop.time() > end:
            return bool(v)
        await asyncio.sleep(interval)


@pytest.fixture
def scenario_path() -> Iterator[str]:
    from pathlib import Path

    p = Path(__file__).resolve().parents[2] / "scenarios" / "astazero.yaml"
    yield str(p)


@dataclass
class Peer:
    """A test's own node on the bus: a real CanPort that records what it receives (with arrival times)."""

    port: Any
    frames: list[tuple[float, Any]] = field(default_factory=list)

    def of(self, frame_id: int) -> list[tuple[float, Any]]:
        return [(t, m) for t, m in self.frames if m.arbitration_id == frame_id and not m.is_error_frame]

    def send(self, frame_id: int, data: bytes) -> bool:
        return bool(self.port.send(frame_id, data))


@pytest.fixture
async def peer_factory() -> AsyncIterator[Any]:
    import time

    from services.common.canbus.port import CanPort

    made: list[Any] = []

    async def make(config: CanBusConfig) -> Peer:
        peer = Peer(port=None)
        port = CanPort(config, on_frame=lambda m: peer.frames.append((time.monotonic(), m)), name="test-peer")
        peer.port = port
        await port.start(wait_open=20.0 if IN_EMULATED_VM else 5.0)
        assert port.is_open, f"test peer could not open {config.describe()}"
        made.append(port)
        return peer

    yield make
    for p in made:
        await p.close()
