"""The GNSS proxy's pure core: NMEA lines in, position / heading / speed readings out.

No I/O, no clock: :meth:`NmeaDecoder.feed` takes a line and "now" (only used to date a GGA/GNS fix before
the first RMC has given the date) and returns the readings to publish, each stamped with its **fix time**.

Rules:

* pynmea2 parses GGA, RMC, VTG, HDT and GNS, with the checksum required (strict).
* A bad or missing checksum, a line that is not NMEA, a field that does not convert (pynmea2 leaves such
  fields as strings), or a value out of range is counted and skipped.  Other valid sentence types are
  counted as ``unsupported`` and skipped.
* Sentences of one epoch (same fix time of day) publish at most one position, one heading and one speed.
  VTG and HDT carry no time: they belong to the epoch of the latest GGA/RMC/GNS.
* A lost fix (GGA quality 0, RMC status V, GNS mode N) publishes nothing for that epoch, not even the
  VTG/HDT that follow it.
* The date of a fix comes from the latest RMC; before the first RMC, a GGA/GNS fix is dated by the host's
  clock (UTC), which is right for a live receiver (a replayed old log has its first fix misdated).
* Heading: HDT (true heading, dual antenna) when the receiver sends it; otherwise the course over ground
  from RMC/VTG, but only above :data:`MIN_COURSE_SPEED` (a course is meaningless at standstill).
  Radians clockwise from north in [0, 2 pi), as OpenDLV's GNSS proxies publish it.  (In the first epoch,
  before any HDT was seen, a course-derived heading may go out and then the HDT's.)
"""

from __future__ import annotations

import datetime as _dt
import logging
import math
from dataclasses import dataclass, field
from typing import Any

from services.common.counters import Counters

__all__ = [
    "MIN_COURSE_SPEED",
    "DecoderCounters",
    "Heading",
    "NmeaDecoder",
    "Position",
    "Reading",
    "Speed",
]

log = logging.getLogger(__name__)

MIN_COURSE_SPEED = 0.5  # m/s
HDT_HOLD_S = 2.0  # s of fix time during which an HDT suppresses course-derived headings
_KNOT = 1852.0 / 3600.0
_UTC = _dt.UTC


@dataclass(frozen=True)
class Position:
    lat: float
    lon: float
    time: float  # fix time, s since the Unix epoch


@dataclass(frozen=True)
class Heading:
    heading: float  # rad clockwise from north, [0, 2 pi)
    time: float


@dataclass(frozen=True)
class Speed:
    speed: float  # m/s over ground
    time: float


Reading = Position | Heading | Speed


@dataclass
class DecoderCounters(Counters):
    sentences: int = 0  # lines handed in
    decoded: int = 0  # supported sentences that passed every check
    bad_checksum: int = 0
    garbage: int = 0  # not NMEA, or not ASCII
    invalid_fields: int = 0  # valid checksum, but a field that does not convert or is out of range
    unsupported: int = 0  # valid sentences of other types
    no_fix: int = 0  # epochs (sentences) reporting no fix
    positions: int = 0
    headings: int = 0
    speeds: int = 0


class _Invalid(ValueError):
    pass


def _tod(m: Any) -> _dt.time:
    t = getattr(m, "timestamp", None)
    if not isinstance(t, _dt.time):
        raise _Invalid(f"bad time field {t!r}")
    return t


def _latlon(m: Any) -> tuple[float, float]:
    if not m.lat or not m.lon or m.lat_dir not in ("N", "S") or m.lon_dir not in ("E", "W"):
        raise _Invalid("empty position fields")
    lat, lon = float(m.latitude), float(m.longitude)
    if not (math.isfinite(lat) and math.isfinite(lon) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise _Invalid(f"position out of range ({lat}, {lon})")
    return lat, lon


def _opt_float(value: Any) -> float | None:
    if value is None or value == "":
        return None
    v = float(value)
    if not math.isfinite(v):
        raise _Invalid(f"non-finite value {value!r}")
    return v


def _course(deg: float | None) -> float | None:
    if deg is None:
        return None
    if not 0.0 <= deg <= 360.0:
        raise _Invalid(f"course/heading out of range: {deg}")
    return math.radians(deg) % (2.0 * math.pi)


@dataclass
class _Epoch:
    key: int  # microseconds of the day
    time: float  # s since epoch
    valid: bool = True
    done: set[str] = field(default_factory=set)


class NmeaDecoder:
    """Stateful NMEA decoder; see the module doc for the rules."""

    def __init__(self, *, min_course_speed: float = MIN_COURSE_SPEED) -> None:
        self.min_course_speed = min_course_speed
        self.counters = DecoderCounters()
        self._epoch: _Epoch | None = None
        self._date: _dt.date | None = None  # from the latest RMC
        self._date_key: int = 0  # time of day (us) of that RMC
        self._hdt_time: float = -math.inf  # fix time of the latest HDT

    # -- input ------------------------------------------------------------------------------------
    def feed(self, line: bytes | str, now: float) -> list[Reading]:
        """Decode one line (terminator optional); returns the readings it completes."""
        import pynmea2  # imported on first use (STYLE: optional deps at use)

        c = self.counters
        c.sentences += 1
        if isinstance(line, bytes):
            try:
                text = line.decode("ascii").strip()
            except UnicodeDecodeError:
                c.garbage += 1
                return []
        else:
            text = line.strip()
        if not text.startswith(("$", "!")):
            c.garbage += 1
            return []
        try:
            m = pynmea2.parse(text, check=True)
        except pynmea2.ChecksumError:
            c.bad_checksum += 1
            log.debug("bad checksum: %r", text)
            return []
        except (pynmea2.ParseError, ValueError, TypeError, AttributeError, IndexError):
            c.garbage += 1
            log.debug("unparseable: %r", text)
            return []
        kind = type(m).__name__
        handler = _HANDLERS.get(kind)
        if handler is None:
            c.unsupported += 1
            return []
        try:
            out = handler(self, m, now)
        except (_Invalid, ValueError, TypeError, AttributeError, ArithmeticError) as exc:
            c.invalid_fields += 1
            log.debug("invalid %s fields (%s): %r", kind, exc, text)
            return []
        c.decoded += 1
        for r in out:
            if isinstance(r, Position):
                c.positions += 1
            elif isinstance(r, Heading):
                c.headings += 1
            else:
                c.speeds += 1
        return out

    # -- epochs -----------------------------------------------------------------------------------
    def _fix_time(self, tod: _dt.time, date: _dt.date | None, now: float) -> tuple[int, float]:
        key = ((tod.hour * 60 + tod.minute) * 60 + tod.second) * 1_000_000 + tod.microsecond
        if date is None:
            if self._date is not None:
                date = self._date
                if key < self._date_key - 43_200_000_000:  # past midnight since that RMC
                    date = date + _dt.timedelta(days=1)
            else:
                now_dt = _dt.datetime.fromtimestamp(now, _UTC)
                date = now_dt.date()
                now_key = ((now_dt.hour * 60 + now_dt.minute) * 60 + now_dt.second) * 1_000_000
                if key - now_key > 43_200_000_000:
                    date -= _dt.timedelta(days=1)
                elif now_key - key > 43_200_000_000:
                    date += _dt.timedelta(days=1)
        t = _dt.datetime.combine(date, tod.replace(tzinfo=None), tzinfo=_UTC).timestamp()
        return key, t

    def _enter(self, tod: _dt.time, date: _dt.date | None, now: float) -> _Epoch:
        key, t = self._fix_time(tod, date, now)
        e = self._epoch
        if e is None or e.key != key:
            e = _Epoch(key, t)
            self._epoch = e
        return e

    def _lost(self, e: _Epoch) -> list[Reading]:
        e.valid = False
        self.counters.no_fix += 1
        return []

    def _position(self, e: _Epoch, lat: float, lon: float) -> list[Reading]:
        if not e.valid or "pos" in e.done:
            return []
        e.done.add("pos")
        return [Position(lat, lon, e.time)]

    def _speed_course(self, e: _Epoch, speed: float | None, course: float | None) -> list[Reading]:
        out: list[Reading] = []
        if not e.valid:
            return out
        if speed is not None:
            if speed < 0.0:
                raise _Invalid(f"negative speed {speed}")
            if "speed" not in e.done:
                e.done.add("speed")
                out.append(Speed(speed, e.time))
        if (
            course is not None
            and speed is not None
            and speed >= self.min_course_speed
            and e.time - self._hdt_time > HDT_HOLD_S
            and "heading" not in e.done
        ):
            e.done.add("heading")
            out.append(Heading(course, e.time))
        return out

    # -- sentences --------------------------------------------------------------------------------
    def _gga(self, m: Any, now: float) -> list[Reading]:
        tod = _tod(m)
        q = m.gps_qual
        if isinstance(q, str):
            if q.strip() != "":
                raise _Invalid(f"bad quality field {q!r}")
            q = 0
        if not isinstance(q, int) or q < 0:
            raise _Invalid(f"bad quality {q!r}")
        if q == 0:
            return self._lost(self._enter(tod, None, now))
        lat, lon = _latlon(m)
        return self._position(self._enter(tod, None, now), lat, lon)

    def _rmc(self, m: Any, now: float) -> list[Reading]:
        tod = _tod(m)
        date = m.datestamp
        if date is not None and not isinstance(date, _dt.date):
            raise _Invalid(f"bad date field {date!r}")
        if m.status not in ("A", "V"):
            raise _Invalid(f"bad status {m.status!r}")
        if date is not None:
            self._date = date
            self._date_key = ((tod.hour * 60 + tod.minute) * 60 + tod.second) * 1_000_000 + tod.microsecond
        e = self._enter(tod, date, now)
        mode = getattr(m, "mode_indicator", "") or ""
        if m.status == "V" or mode == "N":
            return self._lost(e)
        lat, lon = _latlon(m)
        knots = _opt_float(m.spd_over_grnd)
        out = self._position(e, lat, lon)
        out += self._speed_course(e, None if knots is None else knots * _KNOT, _course(_opt_float(m.true_course)))
        return out

    def _gns(self, m: Any, now: float) -> list[Reading]:
        tod = _tod(m)
        mode = str(m.mode_indicator or "")
        e = self._enter(tod, None, now)
        if not mode or all(ch == "N" for ch in mode):
            return self._lost(e)
        lat, lon = _latlon(m)
        return self._position(e, lat, lon)

    def _vtg(self, m: Any, now: float) -> list[Reading]:
        e = self._epoch
        if (getattr(m, "faa_mode", "") or "") == "N":
            return []
        kmph = _opt_float(m.spd_over_grnd_kmph)
        if kmph is not None:
            speed: float | None = kmph / 3.6
        else:
            kts = _opt_float(m.spd_over_grnd_kts)
            speed = None if kts is None else kts * _KNOT
        course = _course(_opt_float(m.true_track))
        if e is None:
            return []
        return self._speed_course(e, speed, course)

    def _hdt(self, m: Any, now: float) -> list[Reading]:
        e = self._epoch
        heading = _course(_opt_float(m.heading))
        if e is None or heading is None or not e.valid:
            return []
        self._hdt_time = e.time
        if "hdt" in e.done:
            return []
        e.done.update(("heading", "hdt"))  # may follow a course-derived heading in the receiver's first epoch
        return [Heading(heading, e.time)]


_HANDLERS = {
    "GGA": NmeaDecoder._gga,
    "RMC": NmeaDecoder._rmc,
    "GNS": NmeaDecoder._gns,
    "VTG": NmeaDecoder._vtg,
    "HDT": NmeaDecoder._hdt,
}
