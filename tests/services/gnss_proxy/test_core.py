"""The GNSS proxy's pure decoder: epochs, fix time, lost fix, bad input counted and skipped."""

from __future__ import annotations

import datetime as dt
import math
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.nmea import Fix, receiver_sentences, sentence
from services.gnss_proxy.core import Heading, NmeaDecoder, Position, Speed

T = dt.datetime(2024, 5, 1, 12, 0, 0, 100000, tzinfo=dt.UTC)
NOW = T.timestamp() + 0.05


def fix(t: dt.datetime = T, **kw: object) -> Fix:
    base: dict[str, object] = dict(
        time=t, lat=57.7831, lon=12.7802, speed=9.7, course=math.pi / 2, heading=math.pi / 2 + 0.01
    )
    base.update(kw)
    return Fix(**base)  # type: ignore[arg-type]


def feed_all(d: NmeaDecoder, lines: list[str], now: float = NOW) -> list[object]:
    out: list[object] = []
    for s in lines:
        out += d.feed(s, now)
    return out


def test_one_position_heading_and_speed_per_epoch_with_the_fix_time() -> None:
    d = NmeaDecoder()
    out = feed_all(d, receiver_sentences(fix(), with_gns=True))
    pos = [r for r in out if isinstance(r, Position)]
    spd = [r for r in out if isinstance(r, Speed)]
    hdg = [r for r in out if isinstance(r, Heading)]
    assert len(pos) == len(spd) == 1
    assert len(hdg) == 2 and hdg[-1].heading == pytest.approx(math.pi / 2 + 0.01, abs=1e-4)  # COG, then HDT
    assert pos[0].time == pytest.approx(T.timestamp()) and spd[0].time == pos[0].time == hdg[0].time
    assert (pos[0].lat, pos[0].lon) == pytest.approx((57.7831, 12.7802), abs=1e-7)
    assert spd[0].speed == pytest.approx(9.7, abs=1e-3)
    assert d.counters.decoded == 5 and d.counters.positions == 1


def test_hdt_is_preferred_over_the_course_once_seen() -> None:
    d = NmeaDecoder()
    feed_all(d, receiver_sentences(fix()))
    t2 = T + dt.timedelta(seconds=0.1)
    out = feed_all(d, receiver_sentences(fix(t2)))
    hdg = [r for r in out if isinstance(r, Heading)]
    assert len(hdg) == 1 and hdg[0].heading == pytest.approx(math.pi / 2 + 0.01, abs=1e-4)  # HDT, not COG


def test_course_heading_only_when_moving_and_without_hdt() -> None:
    d = NmeaDecoder()
    out = feed_all(d, receiver_sentences(fix(heading=None, speed=0.2), with_hdt=False))
    assert not [r for r in out if isinstance(r, Heading)]
    out = feed_all(d, receiver_sentences(fix(T + dt.timedelta(seconds=1), heading=None, speed=3.0), with_hdt=False))
    (h,) = [r for r in out if isinstance(r, Heading)]
    assert h.heading == pytest.approx(math.pi / 2, abs=1e-4)


def test_heading_range_is_zero_to_two_pi() -> None:
    d = NmeaDecoder()
    out = feed_all(d, receiver_sentences(fix(heading=-0.5, course=-0.5)))
    hs = [r.heading for r in out if isinstance(r, Heading)]
    assert hs and all(0 <= h < 2 * math.pi for h in hs)
    assert hs[-1] == pytest.approx(2 * math.pi - 0.5, abs=1e-4)


def test_a_lost_fix_publishes_nothing_not_even_vtg_or_hdt() -> None:
    d = NmeaDecoder()
    lost = receiver_sentences(fix(quality=0))
    lost.append(sentence("GNHDT,90.00,T"))  # a dual-antenna heading arriving after the lost fix
    lost.append(sentence("GNVTG,90.00,T,,M,19.438,N,36.000,K,A"))
    assert feed_all(d, lost) == []
    assert d.counters.no_fix == 2  # GGA quality 0 and RMC status V


def test_gns_mode_n_is_a_lost_fix() -> None:
    d = NmeaDecoder()
    assert d.feed(sentence("GNGNS,120000.10,,,,,NN,00,99.9,,,,"), NOW) == []
    assert d.counters.no_fix == 1
    out = d.feed(sentence("GNGNS,120000.20,5746.986000,N,01246.812000,E,AA,12,0.8,1.0,0.0,,"), NOW)
    assert len(out) == 1 and isinstance(out[0], Position)


def test_bad_checksum_garbage_invalid_fields_and_unsupported_are_counted() -> None:
    d = NmeaDecoder()
    good = receiver_sentences(fix())
    bad_ck = good[0][:-2] + ("00" if good[0][-2:] != "00" else "11")
    lines: list[bytes | str] = [
        bad_ck,
        good[0].split("*")[0],  # checksum missing (strict)
        b"\xff\xfe\x00garbage",
        "hello world",
        "$GNGGA,1x0000.10,5746.9860,N,01246.8120,E,1,12,0.8,1.0,M,0.0,M,,",  # no checksum either
        sentence("GNGGA,1x0000.10,5746.9860,N,01246.8120,E,1,12,0.8,1.0,M,0.0,M,,"),  # bad time, valid checksum
        sentence("GNGGA,120000.10,5746.9860,N,01246.8120,E,z,12,0.8,1.0,M,0.0,M,,"),  # bad quality
        sentence("GNGGA,120000.10,,,,,1,12,0.8,1.0,M,0.0,M,,"),  # quality 1 but no position
        sentence("GNGGA,120000.10,9146.9860,N,01246.8120,E,1,12,0.8,1.0,M,0.0,M,,"),  # latitude > 90
        sentence("GNHDT,400.0,T"),  # heading out of range (after a good epoch below)
        sentence("GPGSV,3,1,11,03,03,111,00,04,15,270,00,06,01,010,00,13,06,292,00"),
    ]
    assert feed_all(d, lines[:9]) == []  # type: ignore[arg-type]
    assert feed_all(d, good)  # valid traffic right after is not lost
    assert d.feed(lines[9], NOW) == [] and d.feed(lines[10], NOW) == []
    c = d.counters
    assert (c.bad_checksum, c.garbage, c.invalid_fields, c.unsupported) == (3, 2, 5, 1)
    assert c.positions == 1


def test_nan_speed_is_invalid() -> None:
    d = NmeaDecoder()
    out = d.feed(sentence("GNRMC,120000.10,A,5746.986000,N,01246.812000,E,nan,90.00,010524,,,A"), NOW)
    assert out == [] and d.counters.invalid_fields == 1


def test_date_from_rmc_and_midnight_rollover() -> None:
    d = NmeaDecoder()
    late = dt.datetime(2024, 5, 1, 23, 59, 59, 900000, tzinfo=dt.UTC)
    feed_all(d, receiver_sentences(fix(late)), now=0.0)  # "now" is useless: the RMC gives the date
    after = dt.datetime(2024, 5, 2, 0, 0, 0, 0, tzinfo=dt.UTC)
    out = d.feed(receiver_sentences(fix(after))[0], now=0.0)  # GGA alone: no date in it
    (p,) = out
    assert isinstance(p, Position) and p.time == pytest.approx(after.timestamp())


def test_gga_before_any_rmc_takes_the_date_from_now() -> None:
    d = NmeaDecoder()
    (p,) = d.feed(receiver_sentences(fix())[0], NOW)
    assert isinstance(p, Position) and p.time == pytest.approx(T.timestamp())
    # a receiver clock just before midnight while the host is just past it
    d2 = NmeaDecoder()
    t = dt.datetime(2024, 5, 1, 23, 59, 59, tzinfo=dt.UTC)
    (p2,) = d2.feed(receiver_sentences(fix(t))[0], t.timestamp() + 2.0)
    assert isinstance(p2, Position) and p2.time == pytest.approx(t.timestamp())


@settings(max_examples=150, deadline=None)
@given(
    lat=st.floats(-89.9, 89.9),
    lon=st.floats(-179.9, 179.9),
    speed=st.floats(0.0, 80.0),
    heading=st.floats(0.0, 2 * math.pi - 1e-3),
    micros=st.integers(0, 86_399_990_000),
)
def test_round_trip_through_sentences(lat: float, lon: float, speed: float, heading: float, micros: int) -> None:
    t = dt.datetime(2024, 5, 1, tzinfo=dt.UTC) + dt.timedelta(microseconds=micros - micros % 10_000)
    d = NmeaDecoder()
    out = feed_all(d, receiver_sentences(fix(t, lat=lat, lon=lon, speed=speed, heading=heading)), now=t.timestamp())
    (p,) = [r for r in out if isinstance(r, Position)]
    (s,) = [r for r in out if isinstance(r, Speed)]
    h = [r for r in out if isinstance(r, Heading)][-1]  # the HDT's (a course may precede it in epoch 1)
    assert p.lat == pytest.approx(lat, abs=2e-8) and p.lon == pytest.approx(lon, abs=2e-8)
    assert s.speed == pytest.approx(speed, abs=3e-4)
    dh = (h.heading - heading + math.pi) % (2 * math.pi) - math.pi
    assert abs(dh) < 1e-3
    assert p.time == pytest.approx(t.timestamp(), abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=120))
def test_random_bytes_never_raise(data: bytes) -> None:
    d = NmeaDecoder()
    d.feed(data, NOW)
    d.feed(b"$" + data, NOW)
    c = d.counters
    assert c.sentences == 2


# --- the decoder's field access equals pynmea2's own ---------------------------------------------------
def _latlon_reference(m: Any) -> tuple[float, float]:
    """The position through pynmea2's attributes (m.latitude: LatLonFix), as the decoder once read it."""
    if not m.lat or not m.lon or m.lat_dir not in ("N", "S") or m.lon_dir not in ("E", "W"):
        raise ValueError("empty position fields")
    lat, lon = float(m.latitude), float(m.longitude)
    if not (math.isfinite(lat) and math.isfinite(lon) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise ValueError(f"position out of range ({lat}, {lon})")
    return lat, lon


_FIELD_SAMPLES = ["", "0", "A", "V", "N", "S", "E", "W", "T", "x", "nan", "12", "1x", "120000.10", "010524", "320299"]
_FIELD_TEXT = st.one_of(
    st.sampled_from(_FIELD_SAMPLES),
    st.from_regex(r"\A[0-9]{1,5}\.[0-9]{1,6}\Z"),
    st.text(alphabet="0123456789.-+eE", max_size=10),
)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(["GGA", "RMC", "GNS", "VTG", "HDT"]), st.lists(_FIELD_TEXT, max_size=16))
def test_field_access_equals_pynmea2_getattr(kind: str, data: list[str]) -> None:
    import pynmea2

    from services.gnss_proxy import core

    core._pynmea2 or core._load_pynmea2()
    m = pynmea2.TalkerSentence.sentence_types[kind]("GN", kind, data)
    for _, name, *_ in type(m).fields:
        for _ in range(2):  # the second read may come from the memo
            got, want = core._field(m, name), getattr(m, name)
            assert type(got) is type(want) and (got == want or got != got and want != want), name
    with pytest.raises(AttributeError):
        core._field(m, "no_such_field")
    assert core._field_or(m, "no_such_field", "d") == "d"
    if isinstance(m, pynmea2.nmea_utils.LatLonFix):  # the decoder's position equals pynmea2's latitude/longitude
        try:
            want_pos: object = _latlon_reference(m)
        except ValueError:
            want_pos = "invalid"
        try:
            got_pos: object = core._latlon(m)
        except ValueError:
            got_pos = "invalid"
        assert got_pos == want_pos


@settings(max_examples=300, deadline=None)
@given(st.dates(), st.times())
def test_fix_time_in_integers_equals_datetime(date: dt.date, tod: dt.time) -> None:
    from services.gnss_proxy.core import _utc_seconds

    key = ((tod.hour * 60 + tod.minute) * 60 + tod.second) * 1_000_000 + tod.microsecond
    assert _utc_seconds(date, key) == dt.datetime.combine(date, tod, tzinfo=dt.UTC).timestamp()


def test_field_access_equals_pynmea2_getattr_for_every_field_and_sample() -> None:
    import pynmea2

    from services.gnss_proxy import core

    core._pynmea2 or core._load_pynmea2()
    for kind in ("GGA", "RMC", "GNS", "VTG", "HDT"):
        cls = pynmea2.TalkerSentence.sentence_types[kind]
        for i, (_, name, *_) in enumerate(cls.fields):
            for text in _FIELD_SAMPLES:
                m = cls("GN", kind, [""] * i + [text])
                got, want = core._field(m, name), getattr(m, name)
                assert type(got) is type(want) and (got == want or got != got and want != want), (kind, name, text)
