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


# --- field access ---------------------------------------------------------------------------------------
# pynmea2 converts a field each time it is read, through NMEASentence.__getattr__; the handlers below read
# the fields through _field instead: the same rule (the field's converter, None for an empty field, the raw
# text when the converter fails), with the look-up done once per sentence type and field, and the results
# of the costly pure converters (fix time, date: strptime) and of pynmea2's degrees-minutes conversion
# remembered per raw text (the GGA and RMC of one epoch carry the same time and position).
_NO_CONVERTER = object()
_FIELDS: dict[tuple[type, str], tuple[int, Any, bool]] = {}  # (type, field) -> (index, converter, memo?)
_MEMO_MAX = 64
_CONVERTED: dict[tuple[Any, str], Any] = {}  # (converter, raw text) -> its result, for _MEMO_CONVERTERS
_MEMO_CONVERTERS: frozenset[Any] = frozenset()
_DEGREES: dict[str, float] = {}  # raw ddmm.mmmm -> pynmea2's dm_to_sd
_dm_to_sd: Any = None
_pynmea2: Any = None


def _load_pynmea2() -> Any:
    global _pynmea2, _dm_to_sd, _MEMO_CONVERTERS
    import pynmea2  # imported on first use (STYLE: optional deps at use)
    from pynmea2 import nmea_utils

    _dm_to_sd = nmea_utils.dm_to_sd
    _MEMO_CONVERTERS = frozenset((nmea_utils.timestamp, nmea_utils.datestamp))
    _pynmea2 = pynmea2
    return pynmea2


def _field_spec(cls: Any, name: str) -> tuple[int, Any, bool]:
    try:
        i = cls.name_to_idx[name]
    except KeyError:
        raise AttributeError(name) from None  # as pynmea2: not a field of this sentence type
    f = cls.fields[i]
    conv = f[2] if len(f) >= 3 else _NO_CONVERTER
    spec = _FIELDS[(cls, name)] = (i, conv, conv in _MEMO_CONVERTERS)
    return spec


def _field(m: Any, name: str) -> Any:
    """``getattr(m, name)`` for a field of a parsed pynmea2 sentence, as NMEASentence.__getattr__ gives it."""
    spec = _FIELDS.get((type(m), name))
    i, conv, memo = spec if spec is not None else _field_spec(type(m), name)
    data = m.data
    v = data[i] if i < len(data) else ""
    if conv is _NO_CONVERTER:
        return v
    if v == "":
        return None
    if memo:
        key = (conv, v)
        try:
            return _CONVERTED[key]
        except KeyError:
            pass
        if len(_CONVERTED) >= _MEMO_MAX:
            _CONVERTED.clear()
        r = _CONVERTED[key] = _convert(conv, v)
        return r
    return _convert(conv, v)


def _convert(conv: Any, v: str) -> Any:
    try:
        return conv(v)
    except:  # noqa: E722  # pynmea2's own rule: whatever fails, the raw text
        return v


def _degrees(dm: str) -> float:
    """pynmea2's dm_to_sd (ValueError for a value that is not ddmm.mmm), remembered per text."""
    v = _DEGREES.get(dm)
    if v is None:
        v = float(_dm_to_sd(dm))
        if len(_DEGREES) >= _MEMO_MAX:
            _DEGREES.clear()
        _DEGREES[dm] = v
    return v


def _field_or(m: Any, name: str, default: Any) -> Any:
    """``getattr(m, name, default)`` for a field name (the default when the sentence type has no such field)."""
    try:
        return _field(m, name)
    except AttributeError:
        return default


def _tod(m: Any) -> _dt.time:
    t = _field_or(m, "timestamp", None)
    if not isinstance(t, _dt.time):
        raise _Invalid(f"bad time field {t!r}")
    return t


def _latlon(m: Any) -> tuple[float, float]:
    lat_text, lon_text = _field(m, "lat"), _field(m, "lon")
    lat_dir, lon_dir = _field(m, "lat_dir"), _field(m, "lon_dir")
    if not lat_text or not lon_text or lat_dir not in ("N", "S") or lon_dir not in ("E", "W"):
        raise _Invalid("empty position fields")
    # pynmea2's LatLonFix.latitude / .longitude: dm_to_sd, signed by the direction
    lat = _degrees(lat_text) if lat_dir == "N" else -_degrees(lat_text)
    lon = _degrees(lon_text) if lon_dir == "E" else -_degrees(lon_text)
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


_EPOCH_ORDINAL = _dt.date(1970, 1, 1).toordinal()


def _utc_seconds(date: _dt.date, us_of_day: int) -> float:
    """``datetime.combine(date, time of day, tzinfo=UTC).timestamp()``, in integers: exactly what datetime
    computes (whole microseconds since the epoch, one correctly rounded division), without the objects."""
    return ((date.toordinal() - _EPOCH_ORDINAL) * 86_400_000_000 + us_of_day) / 1_000_000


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
        pynmea2 = _pynmea2 or _load_pynmea2()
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
        return key, _utc_seconds(date, key)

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
        q = _field(m, "gps_qual")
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
        date = _field(m, "datestamp")
        if date is not None and not isinstance(date, _dt.date):
            raise _Invalid(f"bad date field {date!r}")
        status = _field(m, "status")
        if status not in ("A", "V"):
            raise _Invalid(f"bad status {status!r}")
        if date is not None:
            self._date = date
            self._date_key = ((tod.hour * 60 + tod.minute) * 60 + tod.second) * 1_000_000 + tod.microsecond
        e = self._enter(tod, date, now)
        mode = _field_or(m, "mode_indicator", "") or ""
        if status == "V" or mode == "N":
            return self._lost(e)
        lat, lon = _latlon(m)
        knots = _opt_float(_field(m, "spd_over_grnd"))
        out = self._position(e, lat, lon)
        course = _course(_opt_float(_field(m, "true_course")))
        out += self._speed_course(e, None if knots is None else knots * _KNOT, course)
        return out

    def _gns(self, m: Any, now: float) -> list[Reading]:
        tod = _tod(m)
        mode = str(_field(m, "mode_indicator") or "")
        e = self._enter(tod, None, now)
        if not mode or all(ch == "N" for ch in mode):
            return self._lost(e)
        lat, lon = _latlon(m)
        return self._position(e, lat, lon)

    def _vtg(self, m: Any, now: float) -> list[Reading]:
        e = self._epoch
        if (_field_or(m, "faa_mode", "") or "") == "N":
            return []
        kmph = _opt_float(_field(m, "spd_over_grnd_kmph"))
        if kmph is not None:
            speed: float | None = kmph / 3.6
        else:
            kts = _opt_float(_field(m, "spd_over_grnd_kts"))
            speed = None if kts is None else kts * _KNOT
        course = _course(_opt_float(_field(m, "true_track")))
        if e is None:
            return []
        return self._speed_course(e, speed, course)

    def _hdt(self, m: Any, now: float) -> list[Reading]:
        e = self._epoch
        heading = _course(_opt_float(_field(m, "heading")))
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
