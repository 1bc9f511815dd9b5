"""The DBC mapping (pure): the shipped DBC loads, frames round-trip, a lab's own DBC works by YAML alone."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cantools
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.canbus.mapping import (
    DEFAULT_MAPPING,
    CanMapping,
    DecodeFailure,
    MappingError,
    checksum8,
    crc8_sae_j1850,
)
from services.common.canbus.port import CanConfigError, parse_can_options

M = CanMapping.load()


def test_shipped_dbc_is_real_dbc_with_the_expected_messages() -> None:
    db = cantools.database.load_file(str(DEFAULT_MAPPING.parent / "cic.dbc"))
    names = {m.name: (m.frame_id, m.length, m.cycle_time) for m in db.messages}
    assert names == {
        "AccelerationRequest": (0x0A0, 8, 20),
        "WheelSpeeds": (0x0B0, 8, 20),
        "VehicleDynamics": (0x0C0, 8, 20),
        "PedalPositions": (0x0D0, 4, 100),
        "DriverStatus": (0x0E0, 2, 100),
    }
    assert set(M.readings) == {
        "ground_speed",
        "acceleration",
        "accelerator_pedal",
        "brake_pedal",
        "driver_override",
        "automation_enable",
    }


def test_crc8_check_values() -> None:
    assert crc8_sae_j1850(b"123456789") == 0x4B  # the catalogued check value of CRC-8/SAE-J1850
    assert crc8_sae_j1850(b"") == 0x00
    assert checksum8(b"\x01\x02\x04", "xor8") == 7 and checksum8(b"\xff\x02", "sum8") == 1
    with pytest.raises(MappingError):
        checksum8(b"", "md5")


def test_wheel_speed_frame_bytes_and_decoding() -> None:
    frames = dict(M.encode_readings({"ground_speed": 10.0}))
    data = frames[0x0B0]
    assert data == bytes.fromhex("100e100e100e100e")  # 36.00 km/h = 3600 = 0x0E10, little endian, 4 wheels
    assert M.decode_readings(0x0B0, data) == {"ground_speed": pytest.approx(10.0)}
    # the mean of four different wheels
    raw = (3500).to_bytes(2, "little") + (3600).to_bytes(2, "little") + (3700).to_bytes(2, "little") * 2
    assert M.decode_readings(0x0B0, raw)["ground_speed"] == pytest.approx(36.25 / 3.6)


def test_negative_acceleration_and_pedals_and_switches() -> None:
    frames = dict(
        M.encode_readings(
            {
                "acceleration": -3.25,
                "accelerator_pedal": 0.4,
                "brake_pedal": 1.0,
                "driver_override": 1.0,
                "automation_enable": 0.0,
            },
            counter=18,
        )
    )
    assert M.decode_readings(0x0C0, frames[0x0C0]) == {"acceleration": pytest.approx(-3.25)}
    assert frames[0x0C0][6] & 0x0F == 18 % 16  # alive counter
    assert M.decode_readings(0x0D0, frames[0x0D0]) == {
        "accelerator_pedal": pytest.approx(0.4),
        "brake_pedal": pytest.approx(1.0),
    }
    assert M.decode_readings(0x0E0, frames[0x0E0]) == {"driver_override": 1.0, "automation_enable": 0.0}


def test_driver_switches_come_only_from_the_frame_that_carries_them() -> None:
    frames = dict(M.encode_readings({"ground_speed": 10.0, "driver_override": 1.0, "automation_enable": 0.0}))
    assert M.decode_driver(0x0E0, frames[0x0E0]) == (True, False)
    assert M.decode_driver(0x0B0, frames[0x0B0]) is None  # speed: not looked into
    assert M.decode_driver(0x0E0, frames[0x0E0], is_extended=True) is None
    with pytest.raises(DecodeFailure):
        M.decode_driver(0x0E0, b"\x00")  # short
    # a lab's mapping with only the override switch: enable stays unknown
    only = CanMapping(M.db, {k: v for k, v in M.readings.items() if k != "automation_enable"}, M.command)
    assert only.decode_driver(0x0E0, frames[0x0E0]) == (True, None)


def test_values_outside_the_signal_range_are_clamped_not_wrapped() -> None:
    frames = dict(M.encode_readings({"ground_speed": -5.0, "acceleration": 1e6}))
    assert M.decode_readings(0x0B0, frames[0x0B0]) == {"ground_speed": 0.0}
    assert M.decode_readings(0x0C0, frames[0x0C0])["acceleration"] == pytest.approx(32.767)


def test_command_frame_counter_and_checksum() -> None:
    fid, data = M.encode_command(-2.5, enable=True, mode=1, counter=17)
    assert fid == 0x0A0 and len(data) == 8
    assert data[7] == crc8_sae_j1850(data[:7])
    cmd = M.decode_command(fid, data)
    assert cmd is not None
    assert (cmd.acceleration, cmd.enable, cmd.mode, cmd.counter, cmd.checksum_ok) == (-2.5, True, 1, 1, True)
    bad = bytearray(data)
    bad[1] ^= 0x01
    damaged = M.decode_command(fid, bytes(bad))
    assert damaged is not None and not damaged.checksum_ok
    off = M.decode_command(*M.encode_command(0.0, enable=False, mode=0, counter=0))
    assert off is not None and (off.enable, off.mode) == (False, 0)
    assert M.decode_command(0x0B0, data) is None  # not the command message
    assert M.decode_readings(0x0A0, data) is None  # the command carries no reading


def test_command_is_clamped_to_the_signal_range() -> None:
    cmd = M.decode_command(*M.encode_command(-50.0, enable=True))
    assert cmd is not None and cmd.acceleration == -10.0


def test_unknown_ids_short_frames_and_extended_ids() -> None:
    assert M.decode_readings(0x123, b"\x00" * 8) is None
    assert M.decode_readings(0x0B0, b"\x00" * 8, is_extended=True) is None  # 0xB0 is a standard id here
    with pytest.raises(DecodeFailure):
        M.decode_readings(0x0B0, b"\x00" * 3)
    with pytest.raises(DecodeFailure):
        M.decode_command(0x0A0, b"\x00")


@settings(max_examples=200, deadline=None)
@given(v=st.floats(0.0, 180.0), a=st.floats(-32.0, 32.0), req=st.floats(-10.0, 10.0), ctr=st.integers(0, 1000))
def test_round_trip_properties(v: float, a: float, req: float, ctr: int) -> None:
    frames = dict(M.encode_readings({"ground_speed": v, "acceleration": a}, counter=ctr))
    assert M.decode_readings(0x0B0, frames[0x0B0])["ground_speed"] == pytest.approx(v, abs=0.01 / 3.6 / 2 + 1e-9)
    assert M.decode_readings(0x0C0, frames[0x0C0])["acceleration"] == pytest.approx(a, abs=0.0005 + 1e-9)
    cmd = M.decode_command(*M.encode_command(req, enable=True, counter=ctr))
    assert cmd is not None and cmd.checksum_ok and cmd.counter == ctr % 16
    assert cmd.acceleration == pytest.approx(req, abs=0.0005 + 1e-9)


@settings(max_examples=200, deadline=None)
@given(fid=st.sampled_from([0x0A0, 0x0B0, 0x0C0, 0x0D0, 0x0E0, 0x7FF, 0]), data=st.binary(max_size=8))
def test_random_frames_decode_or_fail_cleanly(fid: int, data: bytes) -> None:
    for fn in (M.decode_readings, M.decode_command):
        try:
            r = fn(fid, data)
        except DecodeFailure:
            continue
        if isinstance(r, dict):
            assert all(math.isfinite(x) for x in r.values())


# --- a lab's own DBC ----------------------------------------------------------------------------------

LAB_DBC = """VERSION ""

NS_ :

BS_:

BU_: GW ADAS

BO_ 2566849534 VehSpd: 8 GW
 SG_ VehSpdMph : 7|16@0+ (0.005,0) [0|300] "mph" ADAS

BO_ 1280 Imu: 8 GW
 SG_ AccX_g : 0|16@1- (0.0001,0) [-3|3] "g" ADAS

BO_ 1536 LongCmd: 8 ADAS
 SG_ DecelCmd : 0|16@1+ (0.001,-20) [-20|45.535] "m/s^2" GW
 SG_ Active : 16|8@1+ (1,0) [0|255] "" GW
 SG_ Heartbeat : 24|8@1+ (1,0) [0|255] "" GW
 SG_ Crc : 32|8@1+ (1,0) [0|255] "" GW
 SG_ Magic : 40|8@1+ (1,0) [0|255] "" GW
"""


def _lab_mapping(tmp_path: Path, **override: object) -> Path:
    (tmp_path / "lab.dbc").write_text(LAB_DBC)
    doc: dict[str, object] = {
        "dbc": "lab.dbc",
        "readings": {
            "ground_speed": {"message": "VehSpd", "signals": ["VehSpdMph"], "scale": 0.44704},
            "acceleration": {"message": "Imu", "signal": "AccX_g", "scale": 9.80665},
        },
        "command": {
            "message": "LongCmd",
            "acceleration": {"signal": "DecelCmd", "scale": -1.0},  # the lab's signal is a deceleration
            "enable": "Active",
            "counter": "Heartbeat",
            "checksum": {"signal": "Crc", "algorithm": "xor8"},
            "constants": {"Magic": 0x5A},
        },
    }
    doc.update(override)
    p = tmp_path / "lab-mapping.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def test_a_labs_own_dbc_works_through_the_mapping_alone(tmp_path: Path) -> None:
    m = CanMapping.load(_lab_mapping(tmp_path))
    frames = dict(m.encode_readings({"ground_speed": 20.0, "acceleration": -2.0}))
    vfid = 2566849534 & 0x1FFFFFFF
    assert set(frames) == {vfid, 1280}
    assert m.decode_readings(vfid, frames[vfid], is_extended=True)["ground_speed"] == pytest.approx(20.0, abs=2e-3)
    assert m.decode_readings(1280, frames[1280])["acceleration"] == pytest.approx(-2.0, abs=1e-3)
    fid, data = m.encode_command(-3.0, enable=True, counter=300)
    assert fid == 1536 and data[5] == 0x5A and data[3] == 300 % 256
    assert int.from_bytes(data[0:2], "little") == round((3.0 + 20) / 0.001)  # deceleration 3.0 in the lab's units
    cmd = m.decode_command(fid, data)
    assert cmd is not None and cmd.checksum_ok and cmd.acceleration == pytest.approx(-3.0)


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ({"readings": {"ground_speed": {"message": "Nope", "signals": ["X"]}}}, "no message 'Nope'"),
        ({"readings": {"ground_speed": {"message": "VehSpd", "signals": ["X"]}}}, "no signal 'X'"),
        ({"readings": {"warp_speed": {"message": "VehSpd", "signals": ["VehSpdMph"]}}}, "unknown reading"),
        ({"readings": {"ground_speed": {"message": "VehSpd", "signals": ["VehSpdMph"], "scale": 0}}}, "must not be 0"),
        ({"readings": {"ground_speed": {"message": "VehSpd", "signals": ["VehSpdMph"], "combine": "avg"}}}, "combine"),
        (
            {"command": {"message": "LongCmd", "acceleration": {"signal": "DecelCmd"}, "checksum": "Active2"}},
            "no signal 'Active2'",
        ),
        (
            {
                "command": {
                    "message": "LongCmd",
                    "acceleration": {"signal": "DecelCmd"},
                    "checksum": {"signal": "Crc", "algorithm": "crc32"},
                }
            },
            "algorithm",
        ),
        (
            {"command": {"message": "LongCmd", "acceleration": {"signal": "DecelCmd"}, "checksum": "DecelCmd"}},
            "byte-aligned 8-bit",
        ),
        ({"dbc": "missing.dbc"}, "cannot read"),
        ({"extra": 1}, "unknown key"),
    ],
)
def test_bad_mappings_give_clear_errors(tmp_path: Path, override: dict[str, object], needle: str) -> None:
    with pytest.raises(MappingError, match=needle.replace("(", r"\(")):
        CanMapping.load(_lab_mapping(tmp_path, **override))


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(MappingError, match="cannot read"):
        CanMapping.load(tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text("readings: [\n")
    with pytest.raises(MappingError, match="invalid YAML"):
        CanMapping.load(tmp_path / "bad.yaml")
    (tmp_path / "bad.dbc").write_text("this is not a DBC at all\nBO_ x y z\n")
    with pytest.raises(MappingError, match="not a valid DBC"):
        CanMapping.load(dbc=tmp_path / "bad.dbc")


def test_can_options() -> None:
    assert parse_can_options(["port=43114", "fd=false", "name=x", "ratio=0.5"]) == {
        "port": 43114,
        "fd": False,
        "name": "x",
        "ratio": 0.5,
    }
    with pytest.raises(CanConfigError):
        parse_can_options(["novalue"])


# --- the memos of cantools' results: always what a mapping with empty memos gives ----------------------
def _fresh(m: CanMapping) -> CanMapping:
    return CanMapping(m.db, m.readings, m.command, m.counters, source=m.source, dbc_path=m.dbc_path)


def _outcome(fn: Callable[..., object], *args: object, **kw: object) -> tuple[object, ...]:
    try:
        return ("ok", fn(*args, **kw))
    except Exception as exc:
        return ("raised", type(exc), str(exc))


_VALUE = st.one_of(st.sampled_from([0.0, -0.0, 1.5, 10.0, -3.25, math.nan, math.inf, 1e9]), st.floats())
_KINDS = ["ground_speed", "acceleration", "accelerator_pedal", "brake_pedal", "driver_override", "automation_enable"]
_OP = st.one_of(
    st.tuples(st.just("encode_readings"), st.dictionaries(st.sampled_from(_KINDS), _VALUE), st.integers(0, 40)),
    st.tuples(st.just("encode_command"), _VALUE, st.booleans(), st.integers(0, 3), st.integers(0, 40)),
    st.tuples(
        st.sampled_from(["decode_readings", "decode_command", "decode_driver"]),
        st.sampled_from([0x0A0, 0x0B0, 0x0C0, 0x0D0, 0x0E0, 0x123]),
        st.one_of(st.sampled_from([b"\x00" * 8, b"\x01\x00", b"\xff" * 8, b"\x00" * 3]), st.binary(max_size=9)),
    ),
)


def _apply(m: CanMapping, op: tuple[Any, ...]) -> tuple[object, ...]:
    name = op[0]
    if name == "encode_readings":
        return _outcome(m.encode_readings, op[1], counter=op[2])
    if name == "encode_command":
        return _outcome(m.encode_command, op[1], enable=op[2], mode=op[3], counter=op[4])
    return _outcome(getattr(m, str(name)), op[1], op[2])


@settings(max_examples=200, deadline=None)
@given(st.lists(_OP, max_size=30))
def test_remembered_results_equal_a_fresh_mapping(ops: list[tuple[Any, ...]]) -> None:
    m = _fresh(M)
    for op in ops:
        got, want = _apply(m, op), _apply(_fresh(M), op)
        assert got == want, op
        if got[0] == "ok" and isinstance(got[1], dict):
            got[1]["ground_speed"] = -1.0  # the caller's dict is its own: the memo's is not touched
    for op in ops:  # and again, now from the memos
        assert _apply(m, op) == _apply(_fresh(M), op), op


def test_remembered_results_tell_frames_and_messages_apart() -> None:
    """Every input that differs in one part only (a byte, the id, the counter, the message) after another."""
    ops: list[tuple[Any, ...]] = []
    for fid in (0x0A0, 0x0B0, 0x0C0, 0x0D0, 0x0E0):
        for data in (b"\x00" * 8, b"\xff" * 8, b"\x00" * 7 + b"\x01", b"\x01" + b"\x00" * 7, b"\x03\x00"):
            ops += [(name, fid, data) for name in ("decode_readings", "decode_command", "decode_driver")]
    for counter in (0, 1, 2, 17):
        for acc in (0.0, -0.0, 1.5):
            ops.append(("encode_command", acc, True, 1, counter))
            ops.append(("encode_readings", dict.fromkeys(_KINDS, acc), counter))
            ops += [("encode_readings", {k: acc}, counter) for k in _KINDS]
    m = _fresh(M)
    for op in ops + ops:
        assert _apply(m, op) == _apply(_fresh(M), op), op


FLOAT_DBC = """VERSION ""

NS_ :

BS_:

BU_: GW

BO_ 1280 Imu: 8 GW
 SG_ AccX : 0|32@1- (1,0) [-1000|1000] "m/s^2" GW

SIG_VALTYPE_ 1280 AccX : 1;
"""


def test_a_float_signal_keeps_the_sign_of_zero(tmp_path: Path) -> None:
    (tmp_path / "f.dbc").write_text(FLOAT_DBC)
    doc = {"dbc": "f.dbc", "readings": {"acceleration": {"message": "Imu", "signal": "AccX"}}}
    p = tmp_path / "f.yaml"
    p.write_text(yaml.safe_dump(doc))
    m = CanMapping.load(p)
    plus = m.encode_readings({"acceleration": 0.0})
    minus = m.encode_readings({"acceleration": -0.0})  # 0.0 == -0.0: the memo must not answer for it
    assert plus != minus and minus == _fresh(m).encode_readings({"acceleration": -0.0})
