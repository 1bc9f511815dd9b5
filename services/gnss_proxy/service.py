"""``cic gnss-proxy``: a GNSS receiver's NMEA stream to OD4.

Publishes, with senderStamp ``--id`` and the **fix time** as sample timestamp:
``opendlv.proxy.GeodeticWgs84Reading`` (degrees), ``opendlv.proxy.GeodeticHeadingReading`` (northHeading, rad
clockwise from north in [0, 2 pi)) and ``opendlv.proxy.GroundSpeedReading`` (m/s).

Back-ends (exactly one): ``--nmea-tcp HOST:PORT`` (client, reconnects), ``--nmea-udp [HOST:]PORT``,
``--nmea-serial DEV --baud B``, ``--nmea-file F [--rate X] [--loop]`` (replay; the service ends at the end
of the file unless ``--loop``).  Going from the simulator to a real receiver is a change of this flag only.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import time
from typing import Any

from odvd import TimeStamp, typed
from odvd.session import OD4Session
from odvd.types.opendlv_proxy import GeodeticHeadingReading, GeodeticWgs84Reading, GroundSpeedReading
from services.common.nmea import MAX_LINE, LineFramer
from services.common.runtime import ConfigError, Health, add_od4_args, run_service, service_parser
from services.gnss_proxy.core import Heading, NmeaDecoder, Position, Reading, Speed
from services.gnss_proxy.sources import FileSource, NmeaSource, SerialSource, SourceError, parse_source

__all__ = ["GnssProxy", "build_parser", "main", "run"]

log = logging.getLogger(__name__)

FIX_FRESH_S = 2.0


class GnssProxy:
    """The GNSS proxy as a component: ``await start()`` ... ``await close()``, or ``await run(stop)``.

    ``source`` is a config string (``nmea-tcp:127.0.0.1:5000``, ``nmea-udp:127.0.0.1:0``,
    ``serial:/dev/ttyUSB0@115200``, ``file:log.nmea``) or an :class:`NmeaSource`.
    ``od4`` may be an already started session to share.
    """

    def __init__(
        self,
        *,
        cid: int,
        source: str | NmeaSource,
        sender_stamp: int = 0,
        mcast_if: str | None = None,
        ttl: int = 1,
        max_line: int = MAX_LINE,
        replay_rate: float = 1.0,
        od4: OD4Session | None = None,
    ) -> None:
        try:
            self.source = parse_source(source, rate=replay_rate) if isinstance(source, str) else source
        except SourceError as exc:
            raise ConfigError(str(exc)) from exc
        self.cid = cid
        self.sender_stamp = sender_stamp
        self.decoder = NmeaDecoder()
        self.framer = LineFramer(max_line)
        self._od4 = od4
        self._own_od4 = od4 is None
        self._mcast_if, self._ttl = mcast_if, ttl
        self._stop = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self.last_fix_wall = 0.0
        self.publish_errors = 0

    # -- sink for the source ------------------------------------------------------------------------
    def feed(self, data: bytes) -> None:
        for line in self.framer.feed(data):
            self._line(line)

    def flush(self) -> None:
        for line in self.framer.flush():
            self._line(line)

    def reset(self) -> None:
        self.framer.reset()  # a partial line at a broken stream is dropped

    def _line(self, line: bytes) -> None:
        now = time.time()
        for r in self.decoder.feed(line, now):
            self._publish(r)
            if isinstance(r, Position):
                self.last_fix_wall = now

    def _publish(self, r: Reading) -> None:
        od4 = self._od4
        if od4 is None or not od4.running:
            return
        ms = od4.messages
        msg: GeodeticWgs84Reading | GeodeticHeadingReading | GroundSpeedReading
        if isinstance(r, Position):
            msg = typed.new(ms, GeodeticWgs84Reading, latitude=r.lat, longitude=r.lon)
        elif isinstance(r, Heading):
            msg = typed.new(ms, GeodeticHeadingReading, northHeading=r.heading)
        elif isinstance(r, Speed):
            msg = typed.new(ms, GroundSpeedReading, groundSpeed=r.speed)
        else:  # pragma: no cover
            return
        try:
            od4.send(typed.as_message(msg), sender_stamp=self.sender_stamp, sample=TimeStamp.from_float(r.time))
        except (ValueError, OverflowError) as exc:  # a fix time outside int32 seconds
            self.publish_errors += 1
            log.debug("cannot publish %r: %s", r, exc)

    # -- lifecycle ------------------------------------------------------------------------------------
    async def start(self) -> GnssProxy:
        if self._od4 is None:
            # it only publishes: a send-only session is not woken for every datagram on the LAN
            self._od4 = await OD4Session(
                self.cid, mcast_if=self._mcast_if, ttl=self._ttl, sender_stamp=self.sender_stamp, receive=False
            ).start()
        self._stop.clear()
        self._task = asyncio.create_task(self._run_source(), name=f"gnss-source {self.source.describe()}")
        log.info("GNSS proxy on CID %d, senderStamp %d, source %s", self.cid, self.sender_stamp, self.source.describe())
        return self

    async def _run_source(self) -> None:
        await self.source.run(self, self._stop)

    @property
    def done(self) -> bool:
        """True once the source has ended (end of a replayed file) or failed."""
        return self._task is not None and self._task.done()

    async def wait_done(self) -> None:
        if self._task is not None:
            await asyncio.shield(self._task)

    async def close(self) -> None:
        self._stop.set()
        if self._task is not None:
            with contextlib.suppress(asyncio.CancelledError, SourceError):
                await self._task
            self._task = None
        if self._own_od4 and self._od4 is not None:
            await self._od4.close()
            self._od4 = None

    async def run(self, stop: asyncio.Event) -> None:
        await self.start()
        try:
            stopper = asyncio.ensure_future(stop.wait())
            assert self._task is not None
            task = self._task
            await asyncio.wait({stopper, task}, return_when=asyncio.FIRST_COMPLETED)
            stopper.cancel()
            exc = task.exception() if task.done() and not task.cancelled() else None
            if exc is not None:
                raise exc
        finally:
            await self.close()

    @property
    def counters(self) -> dict[str, Any]:
        d: dict[str, Any] = dict(self.decoder.counters.as_dict())
        d["too_long"] = self.framer.counters.too_long
        d["lines"] = self.framer.counters.lines
        d["publish_errors"] = self.publish_errors
        d.update(self.source.counters.as_dict())
        if self._od4 is not None:
            d.update({f"od4_{k}": v for k, v in self._od4.counters.as_dict().items()})
        return d

    def health(self) -> tuple[bool, str]:
        if not self.source.connected and not self.source.finished:
            return False, f"not connected to {self.source.describe()}"
        fresh = time.time() - self.last_fix_wall < FIX_FRESH_S
        return True, "fix" if fresh else "connected, no fix"


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("cic gnss-proxy", "GNSS receiver (NMEA 0183) to OD4")
    add_od4_args(p)
    src = p.add_argument_group("NMEA source (exactly one)")
    src.add_argument("--nmea-tcp", metavar="HOST:PORT", help="TCP client to an NMEA server (reconnects)")
    src.add_argument("--nmea-udp", metavar="[HOST:]PORT", help="receive NMEA datagrams (HOST default 0.0.0.0)")
    src.add_argument("--nmea-serial", metavar="DEV", help="serial device (pyserial), e.g. /dev/ttyUSB0")
    src.add_argument("--baud", type=int, default=9600, help="serial baud rate (default 9600)")
    src.add_argument("--nmea-file", metavar="F", help="replay an NMEA log")
    src.add_argument(
        "--rate",
        type=float,
        default=1.0,
        help="replay speed: 1 = the log's pace (fix times), 2 = twice as fast, 0 = flat out",
    )
    src.add_argument("--loop", action="store_true", help="replay the log forever")
    p.add_argument(
        "--max-line", type=int, default=MAX_LINE, help=f"longest NMEA line accepted, in bytes (default {MAX_LINE})"
    )
    return p


def _source_from_args(args: argparse.Namespace) -> NmeaSource:
    chosen = [n for n in ("nmea_tcp", "nmea_udp", "nmea_serial", "nmea_file") if getattr(args, n)]
    if len(chosen) != 1:
        raise ConfigError("give exactly one of --nmea-tcp, --nmea-udp, --nmea-serial, --nmea-file")
    try:
        if args.nmea_tcp:
            return parse_source(f"nmea-tcp:{args.nmea_tcp}")
        if args.nmea_udp:
            return parse_source(f"nmea-udp:{args.nmea_udp}")
        if args.nmea_serial:
            if args.baud <= 0:
                raise SourceError(f"bad baud rate {args.baud}")
            return SerialSource(args.nmea_serial, args.baud)
        if args.rate < 0:
            raise SourceError(f"--rate must be >= 0, got {args.rate}")
        return FileSource(args.nmea_file, rate=args.rate, loop=args.loop)
    except SourceError as exc:
        raise ConfigError(str(exc)) from exc


async def run(args: argparse.Namespace, stop: asyncio.Event, health: Health) -> int:
    source = _source_from_args(args)
    if args.max_line < 16:
        raise ConfigError(f"--max-line must be at least 16, got {args.max_line}")
    proxy = GnssProxy(
        cid=args.cid, source=source, sender_stamp=args.id, mcast_if=args.mcast_if, ttl=args.ttl, max_line=args.max_line
    )
    health.counter_sources.append(lambda: proxy.counters)
    health.status_source = proxy.health
    try:
        await proxy.run(stop)
    except SourceError as exc:
        raise ConfigError(str(exc)) from exc
    return 0


def main(argv: list[str]) -> int:
    return run_service(build_parser(), run, argv)
