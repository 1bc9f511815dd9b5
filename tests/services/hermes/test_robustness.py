"""Hostile and broken clients against a real Hermes: slow readers, oversize, malformed, floods, random bytes."""

from __future__ import annotations

import asyncio
import os
import random
import socket
import struct
from collections.abc import AsyncIterator

import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from odvd import Envelope, TimeStamp, encode_frame, iter_frames
from services.common.wsframe import encode_frame as ws_frame
from services.hermes.hub import HubLimits

from .helpers import ID_STATUS, MS, VehicleLink, status_frame, subscribe_frame
from .test_protocol import arun, closed_code, hermes

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("both_event_loops")]  # Hermes runs on either loop


def test_a_stalled_client_loses_its_own_oldest_updates_and_delays_no_one() -> None:
    async def main() -> None:
        async with hermes(rate=50, write_limit=2048, send_buffer=4096, queue_size=4) as h:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.connect(("127.0.0.1", h.port))
            slow = VehicleLink(h.url, "SLOW", intersection="g")
            await slow.open(sock=sock, max_queue=1)  # reads the ack, then nothing more
            await slow.send_status()
            fast = [VehicleLink(h.url, f"F{i}", intersection="g") for i in range(3)]
            for link in fast:
                await link.open()
                await link.send_status(latitude=57.0 + random.random())

            async def reader(link: VehicleLink) -> list[tuple[int, float]]:
                seen = []
                loop = asyncio.get_running_loop()
                t_end = loop.time() + 2.5
                while loop.time() < t_end:
                    upd = await link.recv_update()
                    seen.append((upd.tu.globalSequence, upd.received - upd.tu.globalTimestamp / 1e6))
                    if len(seen) % 5 == 0:
                        await link.send_status()
                return seen

            results = await asyncio.gather(*(reader(link) for link in fast))
            slow_client = h.hub.vehicles["SLOW"].client
            backlog = slow_client.link.backlog
            assert h.counters["dropped_queue_overflow"] > 0  # the stalled one lost updates...
            assert slow_client.link.queue_dropped == h.counters["dropped_queue_overflow"]  # ...only it
            assert backlog is not None and len(backlog) <= 4  # bounded
            for seen in results:
                seqs = [s for s, _ in seen]
                assert all(b == a + 1 for a, b in zip(seqs, seqs[1:], strict=False))  # no gap for the others
                assert len(seen) >= 0.9 * 2.5 * 50
                delays = sorted(d for _, d in seen[5:])
                assert delays[len(delays) // 2] < 0.02
            for link in fast:
                await link.close()
            assert slow.ws is not None
            slow.ws.transport.abort()  # the link's own transport: uvloop's holds a duplicate of sock's descriptor
            sock.close()

    arun(main)


BOTH_PARSERS = pytest.mark.parametrize("fast", [True, False], ids=["hermes-parser", "websockets-parser"])


@BOTH_PARSERS
def test_oversize_message_closes_with_1009_and_others_are_unaffected(fast: bool) -> None:
    async def main() -> None:
        async with hermes(max_message_size=4096, fast_parser=fast) as h:
            async with VehicleLink(h.url, "OK") as ok:
                big = VehicleLink(h.url, "BIG")
                await big.open()
                assert big.ws is not None
                assert all(c.link.fast is fast for c in h.hub.clients)
                await big.ws.send(b"\x0d\xa4" + b"\x00" * 5000)
                assert await closed_code(big.ws) == 1009
                await asyncio.sleep(0.05)
                assert h.counters["closed_oversize"] == 1
                await ok.send_status()
                assert (await ok.update_after()).tu.connectedNodes == 1

    arun(main)


@BOTH_PARSERS
def test_malformed_frames_are_counted_and_persistent_ones_close_with_4400(fast: bool) -> None:
    async def main() -> None:
        limits = HubLimits(malformed_limit=5, malformed_leak=0.5)
        async with hermes(limits=limits, rate=50, fast_parser=fast) as h:
            async with VehicleLink(h.url, "XC90") as v:
                assert v.ws is not None
                bad_envelope = b"\x0d\xa4\x03\x00\x00\xff\xff\xff"
                bad_payload = encode_frame(Envelope(ID_STATUS, b"\xff\xff\xff", TimeStamp(1, 0), sender_stamp=0))
                for bad in (b"junk", bad_envelope, bad_payload, b"\x0d\xa4\xff\x00\x00"):
                    await v.ws.send(bad)
                await v.send_status()  # valid traffic in between is never lost
                await asyncio.sleep(0.05)
                upd = await v.update_after()
                assert [s.whoami for s in upd.statuses] == ["XC90"]
                assert h.counters["dropped_malformed"] == 4 and h.counters["statuses_accepted"] == 1
                for _ in range(10):
                    await v.ws.send(os.urandom(30))
                assert await closed_code(v.ws) == 4400
            assert h.counters["closed_malformed"] == 1

    arun(main)


def test_a_good_frame_before_a_bad_one_in_the_same_message_is_kept() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            async with VehicleLink(h.url, "XC90") as v:
                assert v.ws is not None
                await v.ws.send(status_frame("XC90", 0) + b"\x0d\xa4\x50\x00\x00trunc")
                await asyncio.sleep(0.05)
                assert h.counters["statuses_accepted"] == 1 and h.counters["dropped_malformed"] == 1

    arun(main)


def test_rate_limit_drops_excess_and_sustained_abuse_closes_with_4429() -> None:
    async def main() -> None:
        limits = HubLimits(rate_limit=50, rate_burst=20, abuse_seconds=0.6)
        async with hermes(limits=limits, rate=20) as h:
            async with VehicleLink(h.url, "OK") as ok, VehicleLink(h.url, "FLOOD") as flood:
                assert flood.ws is not None
                for i in range(100):  # a burst: most are dropped, the link stays up
                    await flood.ws.send(status_frame("FLOOD", i))
                await asyncio.sleep(0.05)
                burst_dropped = h.counters["dropped_rate_limited"]
                assert 60 <= burst_dropped <= 85  # the burst (20, one spent on Subscribe) and a few refills pass
                assert h.counters["closed_rate_limit"] == 0
                await asyncio.sleep(1.2)  # a quiet second ends the episode

                async def keep_flooding() -> None:
                    assert flood.ws is not None
                    try:
                        for i in range(100, 100000):
                            await flood.ws.send(status_frame("FLOOD", i))
                            await asyncio.sleep(0.002)
                    except ConnectionClosed:
                        pass

                task = asyncio.create_task(keep_flooding())
                assert await closed_code(flood.ws, timeout=5) == 4429
                task.cancel()
                await ok.send_status()
                assert (await ok.update_after()).tu.connectedNodes >= 1
            assert h.counters["closed_rate_limit"] == 1

    arun(main)


@BOTH_PARSERS
def test_fragments_pings_and_big_frames(fast: bool) -> None:
    async def main() -> None:
        async with hermes(rate=50, fast_parser=fast, max_message_size=8192) as h:
            async with connect(h.url + "/v1/vehicles", compression=None) as ws:
                frame = subscribe_frame("XC90")

                async def pieces(data: bytes, step: int) -> AsyncIterator[bytes]:
                    for i in range(0, len(data), step):
                        yield data[i : i + step]
                        await asyncio.sleep(0)

                await ws.send(pieces(frame, 7))
                assert MS.unpack(next(iter_frames(await ws.recv()))).accepted
                latency = await asyncio.wait_for(await ws.ping(), 2)  # pings are answered
                assert latency < 1.0
                n = 8000 // len(status_frame("XC90", 0))  # as many statuses as fit one message under the limit
                big = b"".join(status_frame("XC90", i) for i in range(n))  # > 126 bytes: 16-bit length
                assert 126 < len(big) < 8192
                await ws.send(big)
                await ws.send(pieces(b"".join(status_frame("XC90", i) for i in range(n, n + 20)), 100))
                too_big = b"".join(status_frame("XC90", i) for i in range(200))
                await asyncio.sleep(0.05)
                assert h.counters["statuses_accepted"] == n + 20 and h.counters["dropped_malformed"] == 0
                try:
                    await ws.send(pieces(too_big, 1000))  # a fragmented message over the limit
                except ConnectionClosed:
                    pass
                assert await closed_code(ws) == 1009
            assert h.counters["subscriptions"] == 1

    arun(main)


def _random_message(rng: random.Random) -> bytes:
    kind = rng.randrange(6)
    if kind == 0:
        return rng.randbytes(rng.randrange(1, 200))
    if kind == 1:  # a plausible header with random Envelope bytes
        body = rng.randbytes(rng.randrange(0, 120))
        return b"\x0d\xa4" + struct.pack("<I", len(body))[:3] + body
    if kind == 2:  # a header that lies about the length
        return b"\x0d\xa4" + struct.pack("<I", rng.randrange(1 << 24))[:3] + rng.randbytes(rng.randrange(40))
    if kind == 3:  # a status Envelope with a random payload
        return encode_frame(Envelope(ID_STATUS, rng.randbytes(rng.randrange(80)), TimeStamp(1, 2), sender_stamp=3))
    if kind == 4:  # a valid status with a bit flipped
        b = bytearray(status_frame("FUZZ", rng.randrange(1000)))
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return bytes(b)
    return status_frame("FUZZ", rng.randrange(1 << 32))


def test_random_bytes_on_live_links_never_break_the_server() -> None:
    async def main() -> None:
        rng = random.Random(20240607)
        limits = HubLimits(malformed_limit=1e9, rate_limit=1e6, rate_burst=1e6)
        async with hermes(limits=limits, rate=50) as h:
            async with VehicleLink(h.url, "FUZZ") as fuzz, VehicleLink(h.url, "GOOD") as good:
                assert fuzz.ws is not None
                for _ in range(600):
                    await fuzz.ws.send(_random_message(rng))
                for _ in range(50):  # and on links that have not subscribed yet
                    async with connect(h.url + "/v1/vehicles") as raw:
                        await raw.send(_random_message(rng))
                        await closed_code(raw, timeout=2)
                await good.send_status()
                upd = await good.update_after()
                assert "GOOD" in [s.whoami for s in upd.statuses]
            assert h.counters["handler_errors"] == 0
            assert h.counters["dropped_malformed"] > 100

    arun(main)


def _masked(payload: bytes, opcode: int = 0x2, mask: bytes = b"\x11\x22\x33\x44", masked: bool = True) -> bytes:
    return ws_frame(opcode, payload, mask=mask if masked else None)


async def _raw(port: int, first: bytes) -> tuple[asyncio.StreamReader, asyncio.StreamWriter, bytes]:
    r, w = await asyncio.open_connection("127.0.0.1", port)
    w.write(
        b"GET /v1/vehicles HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n" + first
    )
    head = await asyncio.wait_for(r.readuntil(b"\r\n\r\n"), 5)
    assert head.startswith(b"HTTP/1.1 101")
    return r, w, head


def test_raw_clients_pipelined_subscribe_unmasked_and_bad_opcode() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            # a Subscribe sent with the handshake request (not allowed by RFC 6455, but handled)
            r, w, _ = await _raw(h.port, _masked(subscribe_frame("PIPE")))
            data = await asyncio.wait_for(r.read(2), 5)
            assert data[0] == 0x82
            await asyncio.sleep(0.05)
            assert "PIPE" in h.hub.vehicles
            w.close()
            for bad in (_masked(subscribe_frame("X"), masked=False), _masked(b"x", opcode=0x3)):
                r, w, _ = await _raw(h.port, b"")
                await asyncio.sleep(0.02)
                w.write(bad)
                frame = await asyncio.wait_for(r.read(64), 5)
                assert frame[0] == 0x88 and int.from_bytes(frame[2:4], "big") == 1002  # close: protocol error
                w.close()
            async with VehicleLink(h.url, "OK") as ok:
                await ok.send_status()
                assert (await ok.update_after()).tu.connectedNodes >= 1

    arun(main)
