"""Where NMEA bytes come from: small back-ends behind one interface, picked by a config string.

=================  ======================================  ==================================================
config string      back-end                                behaviour
=================  ======================================  ==================================================
``nmea-tcp:H:P``   :class:`TcpSource` (client)             reconnects with backoff; reconnects after
                                                           ``idle_timeout`` s without data
``nmea-udp:[H:]P`` :class:`UdpSource`                      binds H (default 0.0.0.0); one datagram = whole
                                                           sentences
``serial:DEV[@B]`` :class:`SerialSource` (pyserial)        reader thread; reopens with backoff
``file:PATH``      :class:`FileSource`                     replays a log paced by its fix times
                                                           (``rate`` x real time, 0 = as fast as possible)
=================  ======================================  ==================================================

A source hands bytes to a :class:`ChunkSink`: ``feed`` for data, ``flush`` at the end of a datagram (the
bytes pending form a last line) and ``reset`` when a stream breaks (a partial line is dropped).
Back-end modules (pyserial) are imported only when used.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from services.common.backoff import Backoff
from services.common.counters import Counters

__all__ = [
    "ChunkSink",
    "FileSource",
    "NmeaSource",
    "SerialSource",
    "SourceCounters",
    "SourceError",
    "TcpSource",
    "UdpSource",
    "parse_source",
]

log = logging.getLogger(__name__)

MAX_DATAGRAM = 65535
READ_CHUNK = 4096


class SourceError(ValueError):
    """A source's configuration is invalid (bad config string, missing back-end package)."""


class ChunkSink(Protocol):
    def feed(self, data: bytes) -> None: ...
    def flush(self) -> None: ...
    def reset(self) -> None: ...


@dataclass
class SourceCounters(Counters):
    PREFIX = "source_"

    bytes: int = 0
    connects: int = 0
    disconnects: int = 0
    open_errors: int = 0
    read_errors: int = 0


class NmeaSource:
    """Base of the back-ends: ``await run(sink, stop)`` delivers bytes until ``stop`` is set (or EOF)."""

    kind = "?"

    def __init__(self) -> None:
        self.counters = SourceCounters()
        self.connected = False
        self.finished = False  # a file source at its end

    def describe(self) -> str:
        return self.kind

    async def run(self, sink: ChunkSink, stop: asyncio.Event) -> None:
        raise NotImplementedError


async def _sleep_or_stop(stop: asyncio.Event, delay: float) -> bool:
    """Sleep ``delay`` s; True if ``stop`` was set meanwhile."""
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), delay)
    return stop.is_set()


class TcpSource(NmeaSource):
    """TCP client to a receiver (or the simulator) that serves NMEA; reconnects with exponential backoff."""

    kind = "nmea-tcp"

    def __init__(
        self,
        host: str,
        port: int,
        *,
        reconnect_min: float = 0.1,
        reconnect_max: float = 5.0,
        connect_timeout: float = 3.0,
        idle_timeout: float | None = 5.0,
    ) -> None:
        super().__init__()
        self.host, self.port = host, port
        self.connect_timeout = connect_timeout
        self.idle_timeout = idle_timeout
        self._backoff = Backoff(reconnect_min, reconnect_max, jitter=0.0)

    def describe(self) -> str:
        return f"nmea-tcp:{self.host}:{self.port}"

    async def run(self, sink: ChunkSink, stop: asyncio.Event) -> None:
        logged_failure = False
        while not stop.is_set():
            try:
                reader, writer = await asyncio.wait_for(
                    asyncio.open_connection(self.host, self.port), self.connect_timeout
                )
            except (OSError, TimeoutError) as exc:
                self.counters.open_errors += 1
                if not logged_failure:
                    log.warning("cannot connect to NMEA server %s:%d: %s (retrying)", self.host, self.port, exc)
                    logged_failure = True
                if await _sleep_or_stop(stop, self._backoff.next()):
                    return
                continue
            logged_failure = False
            self._backoff.reset()
            self.counters.connects += 1
            self.connected = True
            log.info("connected to NMEA server %s:%d", self.host, self.port)
            try:
                await self._pump(reader, sink, stop)
            finally:
                self.connected = False
                sink.reset()
                writer.close()
                with contextlib.suppress(OSError, ConnectionError):
                    await writer.wait_closed()
            if not stop.is_set():
                self.counters.disconnects += 1
                log.info("NMEA server %s:%d closed the connection (reconnecting)", self.host, self.port)
                if await _sleep_or_stop(stop, self._backoff.next()):
                    return

    async def _pump(self, reader: asyncio.StreamReader, sink: ChunkSink, stop: asyncio.Event) -> None:
        stop_task = asyncio.ensure_future(stop.wait())
        try:
            while True:
                read = asyncio.ensure_future(reader.read(READ_CHUNK))
                done, _ = await asyncio.wait(
                    {read, stop_task}, timeout=self.idle_timeout, return_when=asyncio.FIRST_COMPLETED
                )
                if read not in done:
                    read.cancel()
                    with contextlib.suppress(asyncio.CancelledError, OSError, ConnectionError):
                        await read
                    if not stop_task.done():
                        log.info(
                            "no NMEA data for %.1f s from %s:%d (reconnecting)",
                            self.idle_timeout or 0,
                            self.host,
                            self.port,
                        )
                    return
                try:
                    data = read.result()
                except (OSError, ConnectionError) as exc:
                    self.counters.read_errors += 1
                    log.info("NMEA connection to %s:%d failed: %s", self.host, self.port, exc)
                    return
                if not data:
                    return
                self.counters.bytes += len(data)
                sink.feed(data)
        finally:
            stop_task.cancel()


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, source: UdpSource, sink: ChunkSink) -> None:
        self.source, self.sink = source, sink

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.source.counters.bytes += len(data)
        self.sink.feed(data)
        self.sink.flush()

    def error_received(self, exc: Exception) -> None:
        self.source.counters.read_errors += 1
        log.debug("NMEA UDP receive error: %s", exc)


class UdpSource(NmeaSource):
    """Receives NMEA datagrams on ``host:port`` (port 0: ephemeral; :attr:`port` tells which after start)."""

    kind = "nmea-udp"

    def __init__(self, port: int, host: str = "0.0.0.0") -> None:
        super().__init__()
        self.host, self.port = host, port
        self.bound = asyncio.Event()

    def describe(self) -> str:
        return f"nmea-udp:{self.host}:{self.port}"

    async def run(self, sink: ChunkSink, stop: asyncio.Event) -> None:
        loop = asyncio.get_running_loop()
        try:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _UdpProtocol(self, sink), local_addr=(self.host, self.port)
            )
        except OSError as exc:
            self.counters.open_errors += 1
            raise SourceError(f"cannot bind NMEA UDP {self.host}:{self.port}: {exc}") from exc
        self.port = transport.get_extra_info("sockname")[1]
        self.connected = True
        self.counters.connects += 1
        self.bound.set()
        log.info("receiving NMEA on UDP %s:%d", self.host, self.port)
        try:
            await stop.wait()
        finally:
            self.connected = False
            transport.close()


class SerialSource(NmeaSource):
    """A serial port (pyserial) read by a thread; reopens with backoff when the device goes away."""

    kind = "serial"

    def __init__(self, device: str, baud: int = 9600, *, reopen_min: float = 0.2, reopen_max: float = 5.0) -> None:
        super().__init__()
        self.device, self.baud = device, baud
        self._backoff = Backoff(reopen_min, reopen_max, jitter=0.0)
        try:
            import serial  # noqa: F401  (fail early with a clear error if pyserial is missing)
        except ImportError as exc:
            raise SourceError("the serial back-end needs the pyserial package") from exc

    def describe(self) -> str:
        return f"serial:{self.device}@{self.baud}"

    async def run(self, sink: ChunkSink, stop: asyncio.Event) -> None:
        loop = asyncio.get_running_loop()
        halt = threading.Event()
        thread = threading.Thread(
            target=self._reader, args=(loop, sink, halt), name=f"nmea-serial {self.device}", daemon=True
        )
        thread.start()
        try:
            await stop.wait()
        finally:
            halt.set()
            await asyncio.to_thread(thread.join, 2.0)

    def _reader(self, loop: asyncio.AbstractEventLoop, sink: ChunkSink, halt: threading.Event) -> None:
        import serial

        logged_failure = False
        while not halt.is_set():
            try:
                port = serial.Serial(self.device, self.baud, timeout=0.1)
            except (serial.SerialException, OSError, ValueError) as exc:
                self.counters.open_errors += 1
                if not logged_failure:
                    log.warning("cannot open serial NMEA device %s: %s (retrying)", self.device, exc)
                    logged_failure = True
                halt.wait(self._backoff.next())
                continue
            logged_failure = False
            self._backoff.reset()
            self.counters.connects += 1
            self.connected = True
            log.info("reading NMEA from %s at %d Bd", self.device, self.baud)
            try:
                while not halt.is_set():
                    try:
                        data = port.read(READ_CHUNK)
                    except (serial.SerialException, OSError) as exc:
                        self.counters.read_errors += 1
                        log.info("serial NMEA device %s failed: %s (reopening)", self.device, exc)
                        break
                    if data:
                        self.counters.bytes += len(data)
                        _post(loop, sink.feed, bytes(data))
            finally:
                self.connected = False
                with contextlib.suppress(Exception):
                    port.close()
                _post(loop, sink.reset)
            if not halt.is_set():
                self.counters.disconnects += 1
                halt.wait(self._backoff.next())


def _post(loop: asyncio.AbstractEventLoop, fn: Callable[..., None], *args: Any) -> None:
    with contextlib.suppress(RuntimeError):  # loop closed while shutting down
        loop.call_soon_threadsafe(fn, *args)


def _epoch_key(line: bytes) -> float | None:
    """Time of day (s) of a GGA/RMC/GNS line, cheaply, for pacing a replay; None for other lines."""
    if len(line) < 7 or line[0:1] != b"$" or line[3:6] not in (b"GGA", b"RMC", b"GNS"):
        return None
    parts = line.split(b",", 2)
    if len(parts) < 2 or len(parts[1]) < 6:
        return None
    f = parts[1]
    try:
        return int(f[0:2]) * 3600 + int(f[2:4]) * 60 + float(f[4:])
    except ValueError:
        return None


class FileSource(NmeaSource):
    """Replays an NMEA log, paced by the fix times in it: ``rate`` 1 = real time, 2 = twice as fast, 0 = flat out.

    Gaps over ``max_gap`` s (a log with holes) are not waited for.  ``loop`` replays the file forever.
    """

    kind = "file"

    def __init__(self, path: str | Path, *, rate: float = 1.0, loop: bool = False, max_gap: float = 10.0) -> None:
        super().__init__()
        if rate < 0:
            raise SourceError(f"replay rate must be >= 0, got {rate}")
        self.path = Path(path)
        self.rate = rate
        self.loop = loop
        self.max_gap = max_gap

    def describe(self) -> str:
        return f"file:{self.path}"

    async def run(self, sink: ChunkSink, stop: asyncio.Event) -> None:
        try:
            fh = open(self.path, "rb")  # noqa: SIM115 (closed below; the replay awaits between lines)
        except OSError as exc:
            self.counters.open_errors += 1
            raise SourceError(f"cannot open NMEA log {self.path}: {exc}") from exc
        self.connected = True
        self.counters.connects += 1
        log.info("replaying NMEA log %s at %s", self.path, f"{self.rate:g}x" if self.rate else "full speed")
        last: float | None = None
        try:
            while not stop.is_set():
                raw = fh.readline(READ_CHUNK)
                if not raw:
                    if self.loop:
                        fh.seek(0)
                        last = None
                        sink.reset()
                        continue
                    break
                key = _epoch_key(raw)
                if key is not None and self.rate > 0:
                    if last is not None and key != last:
                        gap = key - last
                        if gap < 0:
                            gap += 86400.0
                        if 0 < gap <= self.max_gap and await _sleep_or_stop(stop, gap / self.rate):
                            break
                    last = key
                self.counters.bytes += len(raw)
                sink.feed(raw)
                if self.rate == 0:
                    await asyncio.sleep(0)
            sink.flush()
        finally:
            fh.close()
            self.connected = False
            self.finished = True
        log.info("end of NMEA log %s", self.path)


def _host_port(text: str, what: str, *, default_host: str | None = None) -> tuple[str, int]:
    host, sep, port_s = text.rpartition(":")
    if not sep:
        if default_host is None:
            raise SourceError(f"{what}: expected HOST:PORT, got {text!r}")
        host, port_s = default_host, text
    host = host.strip("[]") or (default_host or "")
    try:
        port = int(port_s)
    except ValueError:
        raise SourceError(f"{what}: bad port {port_s!r}") from None
    if not 0 <= port <= 65535 or not host:
        raise SourceError(f"{what}: bad address {text!r}")
    return host, port


def parse_source(spec: str, *, rate: float = 1.0, baud: int = 9600) -> NmeaSource:
    """Build a source from a config string (see the module doc)."""
    kind, sep, rest = spec.partition(":")
    if not sep or not rest:
        raise SourceError(f"NMEA source {spec!r}: expected KIND:ADDRESS (nmea-tcp, nmea-udp, serial, file)")
    if kind == "nmea-tcp":
        host, port = _host_port(rest, "nmea-tcp")
        if port == 0:
            raise SourceError("nmea-tcp: port 0 is not a server port")
        return TcpSource(host, port)
    if kind == "nmea-udp":
        host, port = _host_port(rest, "nmea-udp", default_host="0.0.0.0")
        return UdpSource(port, host)
    if kind == "serial":
        dev, at, b = rest.partition("@")
        if at:
            try:
                baud = int(b)
            except ValueError:
                raise SourceError(f"serial: bad baud rate {b!r}") from None
        if baud <= 0:
            raise SourceError(f"serial: bad baud rate {baud}")
        return SerialSource(dev, baud)
    if kind == "file":
        return FileSource(rest, rate=rate)
    raise SourceError(f"unknown NMEA source kind {kind!r} (known: nmea-tcp, nmea-udp, serial, file)")
