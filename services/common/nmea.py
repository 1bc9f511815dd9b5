"""NMEA 0183 helpers shared by the GNSS proxy (reading) and the vehicle simulator (writing).

I/O-free: a line framer that turns a byte stream into sentences with a named length limit, the XOR
checksum, and builders for the sentences a GNSS receiver sends (GGA, RMC, VTG, HDT, GNS).

NMEA 0183 caps a sentence at 82 characters including ``$`` and CR LF; high-precision receivers exceed that
slightly, so the framer's default limit (:data:`MAX_LINE`) is 128 bytes.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass

from services.common.counters import Counters

__all__ = [
    "KNOTS_PER_MPS",
    "MAX_LINE",
    "FramerCounters",
    "LineFramer",
    "Fix",
    "checksum",
    "format_lat",
    "format_lon",
    "sentence",
    "gga",
    "rmc",
    "vtg",
    "hdt",
    "gns",
    "receiver_sentences",
]

MAX_LINE = 128
KNOTS_PER_MPS = 3600.0 / 1852.0


def checksum(body: str) -> int:
    """XOR of the characters between ``$`` and ``*`` (``body`` excludes both)."""
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return c


def sentence(body: str) -> str:
    """``$<body>*HH`` (no line ending)."""
    return f"${body}*{checksum(body):02X}"


# --- line framing ----------------------------------------------------------------------------------


@dataclass
class FramerCounters(Counters):
    lines: int = 0
    too_long: int = 0
    bytes: int = 0


class LineFramer:
    """Split a byte stream into lines (``\\n``, ``\\r\\n`` or ``\\r`` terminated).

    A line longer than ``max_line`` bytes (terminator excluded) is counted in ``counters.too_long`` and
    dropped whole, up to its terminator; the buffer never holds more than ``max_line`` bytes.
    """

    def __init__(self, max_line: int = MAX_LINE) -> None:
        if max_line < 8:
            raise ValueError(f"max_line must be at least 8, got {max_line}")
        self.max_line = max_line
        self.counters = FramerCounters()
        self._buf = bytearray()
        self._discarding = False

    def feed(self, data: bytes) -> list[bytes]:
        """Feed bytes; returns the complete lines (without terminators, empty lines skipped)."""
        c = self.counters
        c.bytes += len(data)
        out: list[bytes] = []
        pieces = data.replace(b"\r", b"\n").split(b"\n")  # every piece but the last ends at a terminator
        last = pieces.pop()
        buf = self._buf
        limit = self.max_line
        for piece in pieces:
            if buf or self._discarding:  # a line begun in an earlier chunk, or being dropped
                self._append(piece)
                self._finish_line(out)
            elif not piece:
                continue  # an empty line (the \n of a \r\n)
            elif len(piece) > limit:
                c.too_long += 1  # dropped whole: it ends here
            else:
                out.append(bytes(piece))
                c.lines += 1
        self._append(last)
        return out

    def flush(self) -> list[bytes]:
        """End of a datagram or of the stream: the pending bytes (if any) form a last line."""
        out: list[bytes] = []
        self._finish_line(out)
        return out

    def reset(self) -> None:
        """A broken stream: the pending partial line is dropped (not counted as a line)."""
        self._buf.clear()
        self._discarding = False

    def _append(self, chunk: bytes) -> None:
        if self._discarding or not chunk:
            return
        if len(self._buf) + len(chunk) > self.max_line:
            self._buf.clear()
            self._discarding = True
            self.counters.too_long += 1
            return
        self._buf += chunk

    def _finish_line(self, out: list[bytes]) -> None:
        if self._discarding:
            self._discarding = False
            return
        if self._buf:
            out.append(bytes(self._buf))
            self.counters.lines += 1
            self._buf.clear()


# --- sentence builders -----------------------------------------------------------------------------


def _dm(value: float, deg_digits: int, decimals: int) -> str:
    a = abs(value)
    deg = int(a)
    minutes = round((a - deg) * 60.0, decimals)
    if minutes >= 60.0:
        deg += 1
        minutes -= 60.0
    return f"{deg:0{deg_digits}d}{minutes:0{3 + decimals}.{decimals}f}"


def format_lat(lat: float, decimals: int = 6) -> tuple[str, str]:
    """Latitude as NMEA ``ddmm.mmmmmm`` and ``N``/``S``."""
    return _dm(lat, 2, decimals), "N" if lat >= 0 else "S"


def format_lon(lon: float, decimals: int = 6) -> tuple[str, str]:
    """Longitude as NMEA ``dddmm.mmmmmm`` and ``E``/``W``."""
    return _dm(lon, 3, decimals), "E" if lon >= 0 else "W"


def _hms(t: _dt.datetime) -> str:
    return f"{t.hour:02d}{t.minute:02d}{t.second:02d}.{t.microsecond // 10000:02d}"


@dataclass(frozen=True)
class Fix:
    """What a receiver reports at one epoch. ``time`` is UTC; ``quality`` 0 means no fix."""

    time: _dt.datetime
    lat: float
    lon: float
    alt: float = 0.0
    speed: float = 0.0  # m/s over ground
    course: float = 0.0  # rad clockwise from north (course over ground)
    heading: float | None = None  # rad clockwise from north (true heading, dual antenna) or None
    quality: int = 1  # GGA quality: 0 none, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float
    satellites: int = 12
    hdop: float = 0.8
    talker: str = "GN"


def _deg(rad: float) -> float:
    d = math.degrees(rad) % 360.0
    return 0.0 if d >= 359.995 else d


def gga(f: Fix) -> str:
    if f.quality == 0:
        return sentence(f"{f.talker}GGA,{_hms(f.time)},,,,,0,00,99.9,,M,,M,,")
    lat, ns = format_lat(f.lat)
    lon, ew = format_lon(f.lon)
    return sentence(
        f"{f.talker}GGA,{_hms(f.time)},{lat},{ns},{lon},{ew},{f.quality},{f.satellites:02d},{f.hdop:.1f},"
        f"{f.alt:.2f},M,0.00,M,,"
    )


def rmc(f: Fix) -> str:
    date = f"{f.time.day:02d}{f.time.month:02d}{f.time.year % 100:02d}"
    if f.quality == 0:
        return sentence(f"{f.talker}RMC,{_hms(f.time)},V,,,,,,,{date},,,N")
    lat, ns = format_lat(f.lat)
    lon, ew = format_lon(f.lon)
    mode = "R" if f.quality == 4 else "F" if f.quality == 5 else "D" if f.quality == 2 else "A"
    return sentence(
        f"{f.talker}RMC,{_hms(f.time)},A,{lat},{ns},{lon},{ew},{f.speed * KNOTS_PER_MPS:.3f},"
        f"{_deg(f.course):.2f},{date},,,{mode}"
    )


def vtg(f: Fix) -> str:
    if f.quality == 0:
        return sentence(f"{f.talker}VTG,,T,,M,,N,,K,N")
    return sentence(f"{f.talker}VTG,{_deg(f.course):.2f},T,,M,{f.speed * KNOTS_PER_MPS:.3f},N,{f.speed * 3.6:.3f},K,A")


def hdt(f: Fix) -> str | None:
    if f.heading is None or f.quality == 0:
        return None
    return sentence(f"{f.talker}HDT,{_deg(f.heading):.2f},T")


def gns(f: Fix) -> str:
    if f.quality == 0:
        return sentence(f"{f.talker}GNS,{_hms(f.time)},,,,,NN,00,99.9,,,,")
    lat, ns = format_lat(f.lat)
    lon, ew = format_lon(f.lon)
    mode = {1: "A", 2: "D", 4: "R", 5: "F"}.get(f.quality, "A")
    return sentence(
        f"{f.talker}GNS,{_hms(f.time)},{lat},{ns},{lon},{ew},{mode * 2},{f.satellites:02d},{f.hdop:.1f},"
        f"{f.alt:.2f},0.00,,"
    )


def receiver_sentences(f: Fix, *, with_vtg: bool = True, with_hdt: bool = True, with_gns: bool = False) -> list[str]:
    """One epoch as a receiver sends it: GGA, RMC, then VTG, HDT (and GNS) if enabled."""
    out = [gga(f), rmc(f)]
    if with_vtg:
        out.append(vtg(f))
    if with_hdt:
        h = hdt(f)
        if h is not None:
            out.append(h)
    if with_gns:
        out.append(gns(f))
    return out
