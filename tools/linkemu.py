"""A user-space link emulator: a TCP proxy that adds delay, jitter, stalls and cuts.

This kernel has no netem, so tests, benchmarks and the demo put a :class:`LinkEmulator` between a client
(comm_5g) and a server (Hermes) instead::

    async with LinkEmulator(target_host="127.0.0.1", target_port=hermes.port, delay_ms=20) as emu:
        url = f"ws://127.0.0.1:{emu.port}/v1/vehicles"
        ...
        emu.set_delay(50, jitter_ms=5)   # both directions
        emu.set_loss(0.05)               # 5 % of the segments are lost: each comes again one RTO later
        emu.stall(0.5)                   # hold every byte for 0.5 s (a radio stall: the TCP stays open)
        emu.cut(refuse_for=1.0)          # reset every connection, refuse new ones for 1 s (a link loss)

Each direction of each connection is a FIFO: a chunk read at time t is due at t + delay + jitter, and is
released at max(its due time, the previous chunk's release), so jitter never reorders bytes within a TCP
stream (as on a real link, where TCP delivers in order).  Jitter is uniform in [-jitter, +jitter] around
the delay, clamped at zero.  Loss is what TCP makes of it: a chunk "lost" (with probability ``loss``, again
for each retransmission) is due one retransmission timeout (``rto_ms``, Linux's minimum 200 ms) later, and
holds back every byte behind it; nothing is dropped.  A direction buffers at most ``max_buffer`` bytes;
above that it stops reading, so TCP back-pressure reaches the sender as it would through a slow link.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
from collections import deque
from dataclasses import dataclass
from typing import Literal

from services.common.counters import Counters

__all__ = ["Direction", "LinkCounters", "LinkEmulator"]

log = logging.getLogger(__name__)

Direction = Literal["up", "down", "both"]
#: Bytes read from a socket at a time.
CHUNK_SIZE = 65536
#: Bytes a direction may hold before it stops reading from its source.
DEFAULT_MAX_BUFFER = 16 * 1024 * 1024


@dataclass
class LinkCounters(Counters):
    connections: int = 0
    active: int = 0
    refused: int = 0
    connect_failures: int = 0
    cuts: int = 0
    stalls: int = 0
    bytes_up: int = 0
    bytes_down: int = 0
    chunks_up: int = 0
    chunks_down: int = 0


@dataclass
class _Shape:
    delay: float = 0.0  # s
    jitter: float = 0.0  # s
    loss: float = 0.0  # probability that a chunk is lost (and sent again rto later)
    rto: float = 0.2  # s

    def due(self, now: float, rng: random.Random) -> float:
        d = self.delay + rng.uniform(-self.jitter, self.jitter) if self.jitter else self.delay
        while self.loss and rng.random() < self.loss:
            d += self.rto
        return now + max(0.0, d)


class _Pipe:
    """One direction of one proxied connection: read, hold until due, write, in order."""

    def __init__(
        self,
        emu: LinkEmulator,
        name: Literal["up", "down"],
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
    ) -> None:
        self.emu = emu
        self.name = name
        self.reader = reader
        self.writer = writer
        self.queue: deque[tuple[float, bytes | None]] = deque()  # (release time, chunk or None = EOF)
        self.buffered = 0
        self.last_release = 0.0
        self.wakeup = asyncio.Event()
        self.space = asyncio.Event()
        self.space.set()

    async def read_loop(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            while True:
                await self.space.wait()
                chunk = await self.reader.read(CHUNK_SIZE)
                due = self.emu.due(self.name, loop.time())
                release = max(due, self.last_release)
                self.last_release = release
                if not chunk:
                    self.queue.append((release, None))
                    self.wakeup.set()
                    return
                self._count(len(chunk))
                self.queue.append((release, chunk))
                self.buffered += len(chunk)
                if self.buffered >= self.emu.max_buffer:
                    self.space.clear()
                self.wakeup.set()
        except (ConnectionError, OSError):
            self.queue.append((self.last_release, None))
            self.wakeup.set()

    def _count(self, n: int) -> None:
        c = self.emu.counters
        if self.name == "up":
            c.bytes_up += n
            c.chunks_up += 1
        else:
            c.bytes_down += n
            c.chunks_down += 1

    async def write_loop(self) -> None:
        while True:
            while not self.queue:
                self.wakeup.clear()
                await self.wakeup.wait()
            release, chunk = self.queue[0]
            await self.emu.wait_until(release)
            self.queue.popleft()
            if chunk is None:
                with contextlib.suppress(OSError, RuntimeError):
                    if self.writer.can_write_eof():
                        self.writer.write_eof()
                return
            self.buffered -= len(chunk)
            if self.buffered < self.emu.max_buffer:
                self.space.set()
            self.writer.write(chunk)
            await self.writer.drain()


class _Connection:
    def __init__(self, emu: LinkEmulator, client: tuple[asyncio.StreamReader, asyncio.StreamWriter]) -> None:
        self.emu = emu
        self.client_reader, self.client_writer = client
        self.server_writer: asyncio.StreamWriter | None = None
        self.tasks: list[asyncio.Task[None]] = []

    async def run(self) -> None:
        emu = self.emu
        try:
            server_reader, server_writer = await asyncio.open_connection(emu.target_host, emu.target_port)
        except OSError as exc:
            emu.counters.connect_failures += 1
            log.debug("link emulator: cannot reach %s:%d: %s", emu.target_host, emu.target_port, exc)
            self.abort()
            return
        self.server_writer = server_writer
        up = _Pipe(emu, "up", self.client_reader, server_writer)
        down = _Pipe(emu, "down", server_reader, self.client_writer)
        self.tasks = [
            asyncio.create_task(t) for t in (up.read_loop(), up.write_loop(), down.read_loop(), down.write_loop())
        ]
        # the connection ends when both directions have delivered their EOF, or when one side fails
        writers = {self.tasks[1], self.tasks[3]}
        try:
            while writers:
                done, _ = await asyncio.wait(writers, return_when=asyncio.FIRST_COMPLETED)
                for t in done:
                    writers.discard(t)
                    if not t.cancelled() and t.exception() is not None:
                        writers.clear()
        finally:
            self.abort()

    def abort(self) -> None:
        """Reset both sides now (what a cut does)."""
        for t in self.tasks:
            t.cancel()
        for w in (self.client_writer, self.server_writer):
            if w is not None:
                w.transport.abort()


class LinkEmulator:
    """A delaying TCP proxy from ``listen_host:listen_port`` to ``target_host:target_port``.

    ``delay_ms``/``jitter_ms`` apply to both directions; :meth:`set_delay` changes them (per direction:
    ``"up"`` is client to server, ``"down"`` server to client) for bytes read from then on.
    """

    def __init__(
        self,
        listen_host: str = "127.0.0.1",
        listen_port: int = 0,
        *,
        target_host: str = "127.0.0.1",
        target_port: int,
        delay_ms: float = 0.0,
        jitter_ms: float = 0.0,
        loss: float = 0.0,
        rto_ms: float = 200.0,
        max_buffer: int = DEFAULT_MAX_BUFFER,
        seed: int | None = None,
    ) -> None:
        self.listen_host = listen_host
        self.listen_port = listen_port
        self.target_host = target_host
        self.target_port = target_port
        if max_buffer <= 0:
            raise ValueError(f"max_buffer must be positive, got {max_buffer}")
        self.max_buffer = max_buffer
        self.counters = LinkCounters()
        self._shape: dict[str, _Shape] = {"up": _Shape(), "down": _Shape()}
        self._rng = random.Random(seed)
        self._server: asyncio.Server | None = None
        self._connections: set[_Connection] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        self._stalled_until = 0.0
        self._stall_changed = asyncio.Event()
        self._refuse_until = 0.0
        self.set_delay(delay_ms, jitter_ms)
        self.set_loss(loss, rto_ms)

    # --- lifecycle --------------------------------------------------------------------------------
    async def start(self) -> LinkEmulator:
        self._server = await asyncio.start_server(self._accept, self.listen_host, self.listen_port)
        self.listen_port = self._server.sockets[0].getsockname()[1]
        log.debug(
            "link emulator %s:%d -> %s:%d", self.listen_host, self.listen_port, self.target_host, self.target_port
        )
        return self

    async def close(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.close()
        for conn in list(self._connections):
            conn.abort()
        if self._tasks:  # the handlers end once their connection is aborted
            _, pending = await asyncio.wait(list(self._tasks), timeout=1.0)
            for t in pending:
                t.cancel()
        if server is not None:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1.0):
                    await server.wait_closed()

    async def __aenter__(self) -> LinkEmulator:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def port(self) -> int:
        return self.listen_port

    @property
    def host(self) -> str:
        return self.listen_host

    # --- shaping ----------------------------------------------------------------------------------
    def set_delay(self, delay_ms: float, jitter_ms: float = 0.0, direction: Direction = "both") -> None:
        """One-way delay and jitter (ms) of a direction, for bytes read from now on."""
        if delay_ms < 0 or jitter_ms < 0:
            raise ValueError(f"delay and jitter must be >= 0, got {delay_ms}, {jitter_ms}")
        for name in ("up", "down") if direction == "both" else (direction,):
            shape = self._shape[name]
            shape.delay = delay_ms / 1e3
            shape.jitter = jitter_ms / 1e3

    def set_loss(self, loss: float, rto_ms: float = 200.0, direction: Direction = "both") -> None:
        """Segment loss of a direction, as TCP turns it into delay: a lost chunk is due ``rto_ms`` later."""
        if not 0.0 <= loss < 1.0 or not rto_ms > 0:
            raise ValueError(f"loss must be in [0, 1) and rto_ms > 0, got {loss}, {rto_ms}")
        for name in ("up", "down") if direction == "both" else (direction,):
            self._shape[name].loss = loss
            self._shape[name].rto = rto_ms / 1e3

    def delay_ms(self, direction: Literal["up", "down"] = "up") -> float:
        return self._shape[direction].delay * 1e3

    def due(self, direction: Literal["up", "down"], now: float) -> float:
        """When a chunk read at ``now`` (loop time) in ``direction`` is due: its delay, jitter and loss."""
        return self._shape[direction].due(now, self._rng)

    async def wait_until(self, release: float) -> None:
        """Return at loop time ``release``, or later while a stall holds the link (one started or extended
        meanwhile holds it too)."""
        loop = asyncio.get_running_loop()
        while (hold := max(release, self._stalled_until) - loop.time()) > 0:
            self._stall_changed.clear()  # wake early if the stall ends or changes
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(hold):
                    await self._stall_changed.wait()

    def stall(self, seconds: float | None = None) -> None:
        """Hold every byte, both directions, for ``seconds`` (None: until :meth:`resume`).  TCP stays open."""
        loop = asyncio.get_running_loop()
        self._stalled_until = float("inf") if seconds is None else loop.time() + seconds
        self.counters.stalls += 1
        self._stall_changed.set()

    def resume(self) -> None:
        """End a stall: held bytes go out (each no earlier than its due time)."""
        self._stalled_until = 0.0
        self._stall_changed.set()

    @property
    def stalled(self) -> bool:
        return self._stalled_until > asyncio.get_running_loop().time()

    def cut(self, refuse_for: float = 0.0) -> None:
        """Reset every connection now (both sides get a RST); refuse new ones for ``refuse_for`` seconds."""
        self.counters.cuts += 1
        if refuse_for > 0:
            self._refuse_until = asyncio.get_running_loop().time() + refuse_for
        for conn in list(self._connections):
            conn.abort()

    # --- connections ------------------------------------------------------------------------------
    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if asyncio.get_running_loop().time() < self._refuse_until:
            self.counters.refused += 1
            writer.transport.abort()
            return
        conn = _Connection(self, (reader, writer))
        self.counters.connections += 1
        self.counters.active += 1
        self._connections.add(conn)
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        try:
            await conn.run()
        except asyncio.CancelledError:
            # asyncio.streams owns this task and calls task.exception() on it: end it normally
            conn.abort()
        finally:
            self.counters.active -= 1
            self._connections.discard(conn)
            if task is not None:
                self._tasks.discard(task)
