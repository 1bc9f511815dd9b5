"""The frame budgets: on their own (I/O-free: leaky buckets per frame kind, phases, the defaults' order),
then on a real Hermes on loopback, on both frame parsers, before and after Subscribe."""

from __future__ import annotations

import asyncio

import pytest

from services.common.hermes_protocol import CLOSE_BUDGET
from services.common.wsframe import (
    OP_BINARY,
    OP_CONT,
    OP_PING,
    OP_PONG,
    ControlFrame,
    FrameCounters,
    FrameParser,
    WebSocketProtocolError,
)
from services.common.wsframe import encode_frame as ws_frame
from services.hermes.budget import KINDS, MONITOR, PRE_SUBSCRIBE, VEHICLE, Budget, FrameBudgets, FrameMeter

from .helpers import status_frame, subscribe_frame
from .test_protocol import arun, hermes


def _add(c: FrameCounters, kind: str, n: int) -> None:
    setattr(c, kind, getattr(c, kind) + n)
    if kind == "continuation":  # a continuation frame is also a fragment
        c.fragments += n


def test_each_kind_has_its_own_bucket_burst_then_rate() -> None:
    for kind in KINDS:
        budgets = FrameBudgets(**{k: Budget(rate=10.0, burst=5.0) for k in KINDS})
        meter = FrameMeter(budgets, now=0.0)
        c = FrameCounters()
        _add(c, kind, 5)
        assert meter.charge(c, 0.0) is None, kind  # the burst
        _add(c, kind, 1)
        assert meter.charge(c, 0.0) == kind  # one more at once: over
        meter = FrameMeter(budgets, now=0.0)
        c = FrameCounters()
        for i in range(1, 101):  # 10 per second, for 10 s: the sustained rate is fine
            _add(c, kind, 1)
            assert meter.charge(c, i * 0.1) is None, (kind, i)


def test_counts_are_cumulative_and_charged_once() -> None:
    meter = FrameMeter(FrameBudgets(**{k: Budget(rate=0.0, burst=3.0) for k in KINDS}), now=0.0)
    c = FrameCounters(data=3)
    assert meter.charge(c, 0.0) is None
    assert meter.charge(c, 1.0) is None  # the same counts again: nothing new
    c.data += 1
    assert meter.charge(c, 2.0) == "data"


def test_switching_phase_keeps_the_level_and_changes_the_limit() -> None:
    meter = FrameMeter(PRE_SUBSCRIBE, now=0.0)
    c = FrameCounters(ping=int(PRE_SUBSCRIBE.ping.burst))
    assert meter.charge(c, 0.0) is None
    meter.switch(VEHICLE)
    c.ping += 5
    assert meter.charge(c, 0.0) is None  # the subscribed budget holds more
    meter.switch(PRE_SUBSCRIBE)
    c.ping += 1
    assert meter.charge(c, 0.0) == "ping"


def test_before_subscribe_every_budget_is_the_smallest() -> None:
    for kind in KINDS:
        pre, veh, mon = (getattr(b, kind) for b in (PRE_SUBSCRIBE, VEHICLE, MONITOR))
        assert pre.burst <= min(veh.burst, mon.burst) and pre.rate <= min(veh.rate, mon.rate), kind
    assert PRE_SUBSCRIBE.max_message is not None and PRE_SUBSCRIBE.max_message <= 8192
    # a vehicle's normal traffic (20 statuses/s, a keepalive ping per 20 s) is far inside its budget
    assert VEHICLE.data.rate >= 20 * 20 and VEHICLE.ping.burst >= 2


def test_a_budget_needs_a_burst() -> None:
    with pytest.raises(ValueError):
        Budget(rate=1.0, burst=0.0)


# -- on a real Hermes, on both frame parsers --------------------------------------------------------------

_MASK = b"\x01\x02\x03\x04"


def _frames(kind: str, n: int) -> bytes:
    """``n`` frames of one kind, each within its budget alone (a continuation after a first fragment)."""
    if kind == "data":  # statuses (beyond the hub's rate limit they are dropped, not closed, for 3 s)
        return b"".join(ws_frame(OP_BINARY, status_frame("V", i), mask=_MASK) for i in range(n))
    if kind == "ping":
        return ws_frame(OP_PING, b"", mask=_MASK) * n
    if kind == "pong":
        return ws_frame(OP_PONG, b"", mask=_MASK) * n
    first = ws_frame(OP_BINARY, b"x", fin=False, mask=_MASK)
    return first + ws_frame(OP_CONT, b"", fin=False, mask=_MASK) * n  # continuation and fragments


async def _raw_link(port: int, first: bytes = b"") -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    r, w = await asyncio.open_connection("127.0.0.1", port)
    w.write(
        b"GET /v1/vehicles HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    head = await asyncio.wait_for(r.readuntil(b"\r\n\r\n"), 5)
    assert head.startswith(b"HTTP/1.1 101"), head
    if first:
        w.write(ws_frame(OP_BINARY, first, mask=_MASK))
    return r, w


async def _close_code(r: asyncio.StreamReader, timeout: float = 3.0) -> int | None:
    parser = FrameParser(require_mask=False)
    end = asyncio.get_running_loop().time() + timeout
    while (left := end - asyncio.get_running_loop().time()) > 0:
        try:
            data = await asyncio.wait_for(r.read(65536), left)
        except (TimeoutError, ConnectionError):
            return None
        if not data:
            return None
        try:
            events = parser.feed(data)
        except WebSocketProtocolError as exc:
            events = exc.events
        for ev in events:
            if isinstance(ev, ControlFrame) and ev.close_code is not None:
                return ev.close_code
    return None


# Data frames before the Subscribe are not here: the first one that is not a Subscribe is a 4400 of its own
# (test_adversarial.py has the floods before Subscribe, the data one on Hermes' parser).
CASES = [("data", True), *((kind, sub) for kind in ("continuation", "ping", "pong") for sub in (False, True))]


@pytest.mark.parametrize("fast", [True, False], ids=["hermes-parser", "websockets-parser"])
@pytest.mark.parametrize(
    ("kind", "subscribed"), CASES, ids=[f"{k}-{'after' if s else 'before'}-subscribe" for k, s in CASES]
)
def test_a_burst_over_a_budget_closes_with_4430_and_within_it_does_not(fast: bool, subscribed: bool, kind: str) -> None:
    """Within its budget a kind of frame is served; one burst over it is 4430, on either parser, and the
    connection is counted closed for its budget (fragments are charged with continuations here)."""
    phase = VEHICLE if subscribed else PRE_SUBSCRIBE
    burst = int(getattr(phase, kind).burst)
    if kind == "continuation":
        burst = min(burst, int(phase.fragments.burst)) - 1  # the first fragment counts as a fragment too

    async def main() -> None:
        async with hermes(fast_parser=fast) as h:
            sub = subscribe_frame("V") if subscribed else b""
            for n, want in ((burst, None), (3 * burst + 60, CLOSE_BUDGET)):
                r, w = await _raw_link(h.port, sub)
                if subscribed:  # the ack: the link is subscribed before the burst
                    await asyncio.wait_for(r.read(4096), 5)
                w.write(_frames(kind, n))
                assert await _close_code(r, 0.5 if want is None else 3.0) == want, (kind, n)
                w.close()
                await asyncio.sleep(0.05)
            assert h.counters["closed_budget"] == 1
            assert all(c.link.fast is fast for c in h.hub.clients)

    arun(main)
