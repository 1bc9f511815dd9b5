"""NMEA helpers: checksum, sentence builders (checked by pynmea2, an independent parser), line framer."""

from __future__ import annotations

import datetime as dt
import math

import pynmea2
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.nmea import (
    Fix,
    LineFramer,
    checksum,
    format_lat,
    format_lon,
    gga,
    gns,
    hdt,
    receiver_sentences,
    rmc,
    sentence,
    vtg,
)

T = dt.datetime(2024, 5, 1, 12, 34, 56, 780000, tzinfo=dt.UTC)


def test_checksum_of_a_published_example() -> None:
    # the GGA example of the NMEA 0183 literature: *47
    assert checksum("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,") == 0x47
    assert sentence("GPHDT,274.07,T") == "$GPHDT,274.07,T*03"


def test_lat_lon_formatting() -> None:
    assert format_lat(48.1173, 3) == ("4807.038", "N")
    assert format_lon(11.516666666, 3) == ("01131.000", "E")
    assert format_lat(-33.5, 4) == ("3330.0000", "S")
    assert format_lon(-0.0001, 4) == ("00000.0060", "W")
    # minutes that round to 60 carry into the degrees
    assert format_lat(10.9999999999, 3) == ("1100.000", "N")


def test_builders_parse_with_pynmea2() -> None:
    f = Fix(time=T, lat=57.783, lon=12.78, alt=12.5, speed=10.0, course=math.pi / 2, heading=math.pi / 2)
    g = pynmea2.parse(gga(f), check=True)
    assert (g.gps_qual, round(g.latitude, 7), round(g.longitude, 7)) == (1, 57.783, 12.78)
    assert g.timestamp == dt.time(12, 34, 56, 780000, tzinfo=dt.UTC)
    r = pynmea2.parse(rmc(f), check=True)
    assert r.status == "A" and r.datestamp == dt.date(2024, 5, 1)
    assert r.spd_over_grnd == pytest.approx(10.0 * 3600 / 1852, abs=1e-3)
    assert r.true_course == pytest.approx(90.0)
    v = pynmea2.parse(vtg(f), check=True)
    assert v.spd_over_grnd_kmph == pytest.approx(36.0)
    h = pynmea2.parse(hdt(f) or "", check=True)
    assert float(h.heading) == pytest.approx(90.0)
    n = pynmea2.parse(gns(f), check=True)
    assert n.mode_indicator == "AA" and round(n.latitude, 7) == 57.783


def test_no_fix_sentences() -> None:
    f = Fix(time=T, lat=0.0, lon=0.0, quality=0)
    assert pynmea2.parse(gga(f), check=True).gps_qual == 0
    assert pynmea2.parse(rmc(f), check=True).status == "V"
    assert pynmea2.parse(vtg(f), check=True).faa_mode == "N"
    assert hdt(f) is None
    assert [s[3:6] for s in receiver_sentences(f)] == ["GGA", "RMC", "VTG"]


def test_receiver_sentences_fit_the_line_limit() -> None:
    f = Fix(time=T, lat=-89.999999, lon=-179.999999, alt=8848.86, speed=99.0, course=6.28, heading=6.28)
    for s in receiver_sentences(f, with_gns=True):
        assert len(s) + 2 <= 90, s


# --- framer -------------------------------------------------------------------------------------------

STREAM = b"$A*00\r\n$B*00\n$C*00\r$D"


def test_framer_whole_and_byte_by_byte() -> None:
    whole = LineFramer()
    assert whole.feed(STREAM) == [b"$A*00", b"$B*00", b"$C*00"]
    assert whole.flush() == [b"$D"]
    bytewise = LineFramer()
    out = []
    for b in STREAM:
        out += bytewise.feed(bytes([b]))
    assert out == [b"$A*00", b"$B*00", b"$C*00"]
    assert bytewise.flush() == [b"$D"]
    assert bytewise.counters.lines == 4 and bytewise.counters.bytes == len(STREAM)


def test_framer_drops_over_long_lines_whole_and_keeps_the_next() -> None:
    fr = LineFramer(max_line=16)
    out = fr.feed(b"$OK*00\r\n" + b"x" * 40)
    out += fr.feed(b"y" * 40 + b"\r\n$NEXT*00\r\n")
    assert out == [b"$OK*00", b"$NEXT*00"]
    assert fr.counters.too_long == 1
    # exactly at the limit is fine
    assert fr.feed(b"z" * 16 + b"\n") == [b"z" * 16]
    assert fr.feed(b"z" * 17 + b"\n") == []
    assert fr.counters.too_long == 2


def test_framer_rejects_a_silly_limit() -> None:
    with pytest.raises(ValueError):
        LineFramer(max_line=2)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=40), max_size=20), st.integers(1, 7))
def test_framer_chunking_does_not_change_the_lines(chunks: list[bytes], step: int) -> None:
    data = b"".join(chunks)
    a = LineFramer(max_line=32)
    expect = a.feed(data) + a.flush()
    b = LineFramer(max_line=32)
    got = []
    for i in range(0, len(data), step):
        got += b.feed(data[i : i + step])
    got += b.flush()
    assert got == expect
    assert all(len(x) <= 32 and b"\n" not in x and b"\r" not in x for x in got)
    assert a.counters.too_long == b.counters.too_long


def test_framer_reset_drops_the_partial_line() -> None:
    fr = LineFramer()
    assert fr.feed(b"$GPGGA,1234") == []
    fr.reset()
    assert fr.feed(b"$OK*00\n") == [b"$OK*00"] and fr.counters.lines == 1


def _reference_framer_feed(fr: LineFramer, data: bytes) -> list[bytes]:
    """The framer's general rule, a terminator at a time (what LineFramer.feed's split must equal)."""
    fr.counters.bytes += len(data)
    out: list[bytes] = []
    start = 0
    while start < len(data):
        ends = [i for i in (data.find(b"\n", start), data.find(b"\r", start)) if i >= 0]
        if not ends:
            fr._append(data[start:])
            break
        end = min(ends)
        fr._append(data[start:end])
        fr._finish_line(out)
        start = end + 1
    return out


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.lists(st.sampled_from([b"\r", b"\n", b"\r\n", b"$GPA*00", b"x" * 9, b"y" * 20, b""]), max_size=12).map(
            b"".join
        ),
        max_size=8,
    ),
    st.integers(8, 24),
)
def test_framer_split_equals_the_terminator_by_terminator_rule(chunks: list[bytes], limit: int) -> None:
    fast, ref = LineFramer(max_line=limit), LineFramer(max_line=limit)
    for chunk in chunks:
        assert fast.feed(chunk) == _reference_framer_feed(ref, chunk)
        assert fast.counters == ref.counters and fast._discarding == ref._discarding and fast._buf == ref._buf
    assert fast.flush() == ref.flush()
