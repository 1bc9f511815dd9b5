"""The send-only OD4 session of the proxies: an OD4Session peer gets exactly what it sends; it joins nothing."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from odvd import TimeStamp, default_message_set
from odvd.errors import EncodeError
from odvd.session import OD4Session
from services.common.publisher import Od4Publisher

CID = 187  # the device-service range of tests/support/devices.py

pytestmark = pytest.mark.timeout(30)


async def test_a_peer_receives_what_it_sends() -> None:
    ms = default_message_set()
    got: list[tuple[float, int, int]] = []
    done = asyncio.Event()

    def on(msg: Any, env: Any) -> None:
        got.append((msg.groundSpeed, env.sender_stamp, env.sample.to_micros()))
        done.set()

    async with (
        OD4Session(CID, mcast_if="127.0.0.1") as peer,
        Od4Publisher(CID, mcast_if="127.0.0.1", sender_stamp=7) as pub,
    ):
        peer.on("opendlv.proxy.GroundSpeedReading", on)
        for _ in range(50):  # until the peer's membership is in place
            env = pub.send(ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=3.5), sample=TimeStamp(12, 34))
            try:
                await asyncio.wait_for(done.wait(), 0.1)
                break
            except TimeoutError:
                continue
        assert got and got[0] == (3.5, 7, 12_000_034)
        assert env.sender_stamp == 7
        assert pub.counters.sent >= 1 and pub.counters.received == 0
    assert not pub.running


async def test_oversized_frames_and_sending_before_start() -> None:
    pub = Od4Publisher(CID, mcast_if="127.0.0.1")
    with pytest.raises(RuntimeError):
        pub.send_frame(b"x")
    await pub.start()
    try:
        with pytest.raises(EncodeError):
            pub.send_frame(bytes(70_000))
    finally:
        await pub.close()
    with pytest.raises(ValueError):
        Od4Publisher(CID, ttl=300)
