"""The link emulator, between a real TCP client and a real TCP echo server on loopback."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import AsyncIterator

import pytest

from tools.linkemu import LinkEmulator


@contextlib.asynccontextmanager
async def echo_server() -> AsyncIterator[int]:
    """A TCP server on 127.0.0.1 that writes back what it reads; yields its port."""

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while data := await reader.read(65536):
                writer.write(data)
                await writer.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    try:
        yield server.sockets[0].getsockname()[1]
    finally:
        server.close()


async def round_trip(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, data: bytes) -> float:
    t0 = time.perf_counter()
    writer.write(data)
    await writer.drain()
    await reader.readexactly(len(data))
    return time.perf_counter() - t0


def test_bytes_pass_unchanged_both_ways(run) -> None:
    async def main() -> None:
        payload = os.urandom(1_000_000)
        async with echo_server() as port, LinkEmulator(target_port=port) as emu:
            reader, writer = await asyncio.open_connection("127.0.0.1", emu.port)
            writer.write(payload)
            await writer.drain()
            got = await reader.readexactly(len(payload))
            assert got == payload
            assert emu.counters.bytes_up == len(payload) and emu.counters.bytes_down == len(payload)
            assert emu.counters.connections == 1 and emu.counters.active == 1
            writer.close()

    run(main())


def test_delay_adds_to_the_round_trip(run) -> None:
    async def main() -> None:
        async with echo_server() as port, LinkEmulator(target_port=port) as emu:
            reader, writer = await asyncio.open_connection("127.0.0.1", emu.port)
            base = min([await round_trip(reader, writer, b"x") for _ in range(5)])
            emu.set_delay(30)
            rtts = [await round_trip(reader, writer, b"y") for _ in range(5)]
            assert base < 0.01
            assert all(0.060 <= r < 0.060 + 0.030 for r in rtts), rtts
            emu.set_delay(0)
            emu.set_delay(40, direction="down")
            rtt = await round_trip(reader, writer, b"z")
            assert 0.040 <= rtt < 0.040 + 0.030, rtt
            assert emu.delay_ms("up") == 0 and emu.delay_ms("down") == 40
            writer.close()

    run(main())


def test_jitter_never_reorders_bytes(run) -> None:
    async def main() -> None:
        async with echo_server() as port, LinkEmulator(target_port=port, delay_ms=10, jitter_ms=10, seed=1) as emu:
            reader, writer = await asyncio.open_connection("127.0.0.1", emu.port)
            sent = b""
            for i in range(300):
                chunk = f"{i:05d};".encode()
                sent += chunk
                writer.write(chunk)
                await writer.drain()
                await asyncio.sleep(0.0005)  # separate reads, so each chunk gets its own jitter
            got = await reader.readexactly(len(sent))
            assert got == sent
            assert emu.counters.chunks_up > 50  # the proxy did see many separate chunks
            writer.close()

    run(main())


def test_loss_is_a_retransmission_later_never_a_gap(run) -> None:
    """30 % of the chunks are lost on the way up: every byte still arrives, in order, and the lost ones (and
    what waits behind them) one RTO (100 ms here) later."""

    async def main() -> None:
        async with echo_server() as port, LinkEmulator(target_port=port, loss=0.3, rto_ms=100, seed=3) as emu:
            emu.set_loss(0.0, direction="down")
            reader, writer = await asyncio.open_connection("127.0.0.1", emu.port)
            rtts = [await round_trip(reader, writer, f"{i:04d}".encode()) for i in range(40)]
            late = [r for r in rtts if r >= 0.1]
            assert 4 <= len(late) <= 24, rtts  # about 30 % of 40
            assert all(r < 0.03 or r >= 0.1 for r in rtts), rtts  # on time, or one (or more) RTO late
            assert max(rtts) >= 0.1 and min(rtts) < 0.01
            writer.close()

    run(main())


def test_stall_holds_bytes_and_keeps_the_connection(run) -> None:
    async def main() -> None:
        async with echo_server() as port, LinkEmulator(target_port=port) as emu:
            reader, writer = await asyncio.open_connection("127.0.0.1", emu.port)
            await round_trip(reader, writer, b"a")
            emu.stall(0.3)
            assert emu.stalled
            t0 = time.perf_counter()
            writer.write(b"held")
            await writer.drain()
            with pytest.raises(TimeoutError):
                await asyncio.wait_for(reader.readexactly(4), 0.2)
            assert await reader.readexactly(4) == b"held"
            assert 0.3 <= time.perf_counter() - t0 < 0.45
            # an open-ended stall ends with resume()
            emu.stall()
            writer.write(b"more")
            await writer.drain()
            with pytest.raises(TimeoutError):
                await asyncio.wait_for(reader.readexactly(4), 0.15)
            emu.resume()
            assert await asyncio.wait_for(reader.readexactly(4), 0.5) == b"more"
            assert emu.counters.connections == 1 and emu.counters.stalls == 2
            writer.close()

    run(main())


def test_cut_resets_connections_and_refuses_for_a_while(run) -> None:
    async def main() -> None:
        async with echo_server() as port, LinkEmulator(target_port=port) as emu:
            reader, writer = await asyncio.open_connection("127.0.0.1", emu.port)
            await round_trip(reader, writer, b"a")
            emu.cut(refuse_for=0.4)
            with pytest.raises((ConnectionError, asyncio.IncompleteReadError)):
                await asyncio.wait_for(reader.readexactly(1), 1.0)
            # refused meanwhile: the connection is accepted and reset at once
            r2, w2 = await asyncio.open_connection("127.0.0.1", emu.port)
            with pytest.raises((ConnectionError, asyncio.IncompleteReadError)):
                w2.write(b"b")
                await w2.drain()
                await asyncio.wait_for(r2.readexactly(1), 1.0)
            assert emu.counters.refused == 1
            await asyncio.sleep(0.45)
            r3, w3 = await asyncio.open_connection("127.0.0.1", emu.port)
            assert await round_trip(r3, w3, b"c") < 0.1
            assert emu.counters.cuts == 1 and emu.counters.connections == 2
            w3.close()

    run(main())


def test_target_down_closes_the_client(run) -> None:
    async def main() -> None:
        async with echo_server() as port:
            pass  # the port is now closed
        async with LinkEmulator(target_port=port) as emu:
            reader, writer = await asyncio.open_connection("127.0.0.1", emu.port)
            with pytest.raises((ConnectionError, asyncio.IncompleteReadError)):
                await asyncio.wait_for(reader.readexactly(1), 1.0)
            assert emu.counters.connect_failures == 1
            writer.close()

    run(main())


def test_end_of_stream_passes_after_the_delayed_bytes(run) -> None:
    async def main() -> None:
        async with echo_server() as port, LinkEmulator(target_port=port, delay_ms=20) as emu:
            reader, writer = await asyncio.open_connection("127.0.0.1", emu.port)
            writer.write(b"last words")
            writer.write_eof()
            assert await asyncio.wait_for(reader.read(), 1.0) == b"last words"
            writer.close()
            await asyncio.sleep(0.05)
            assert emu.counters.active == 0

    run(main())


def test_a_full_buffer_pushes_back_on_the_sender(run) -> None:
    async def main() -> None:
        async with echo_server() as port, LinkEmulator(target_port=port, max_buffer=64 * 1024) as emu:
            reader, writer = await asyncio.open_connection("127.0.0.1", emu.port)
            emu.stall()
            block = b"\0" * 65536
            written = 0
            with pytest.raises(TimeoutError):
                while True:  # the kernel buffers fill once the emulator stops reading; drain() then blocks
                    writer.write(block)
                    written += len(block)
                    await asyncio.wait_for(writer.drain(), 0.2)
                    assert written < 256 * 1024 * 1024, "no back-pressure"
            assert emu.counters.bytes_up < written
            emu.resume()
            got = 0
            while got < written:
                got += len(await asyncio.wait_for(reader.read(1 << 20), 2.0))
            assert got == written
            writer.close()

    run(main())


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError):
        LinkEmulator(target_port=1, delay_ms=-1)
    with pytest.raises(ValueError):
        LinkEmulator(target_port=1, max_buffer=0)
    with pytest.raises(ValueError):
        LinkEmulator(target_port=1, loss=1.0)
    with pytest.raises(ValueError):
        LinkEmulator(target_port=1, loss=0.1, rto_ms=0)
