"""can_proxy's sans-I/O core: frames encoded by the real packaged DBC (cantools), decoded by CanDecoder.

The service around it (python-can buses, OD4 publishing) is tested back to back with actuation in
tests/services/common/canbus/test_port.py; here only the decisions: what each frame publishes, under which
senderStamp, and what is counted and dropped.
"""

from __future__ import annotations

import pytest

from services.can_proxy.core import CanDecoder, Publication, publication_for
from services.common.canbus.mapping import CanMapping

MAPPING = CanMapping.load()
T = 1_800_000_000.25


def _decode(values: dict[str, float], *, sender_id: int = 3) -> tuple[CanDecoder, list[Publication]]:
    dec = CanDecoder(MAPPING, sender_id=sender_id)
    out: list[Publication] = []
    for frame_id, data in MAPPING.encode_readings(values, counter=5):
        out += dec.frame(frame_id, data, t=T)
    return dec, out


def test_every_reading_is_published_as_its_od4_message_with_its_sender_stamp() -> None:
    dec, pubs = _decode(
        {
            "ground_speed": 12.5,
            "acceleration": -1.25,
            "accelerator_pedal": 0.4,
            "brake_pedal": 0.0,
            "driver_override": 1.0,
            "automation_enable": 0.0,
        }
    )
    by = {(p.message, p.sender_stamp): p for p in pubs}
    assert len(by) == len(pubs) == 6
    assert by["opendlv.proxy.GroundSpeedReading", 3].fields["groundSpeed"] == pytest.approx(12.5, abs=0.03)
    assert by["opendlv.proxy.AccelerationReading", 3].fields["accelerationX"] == pytest.approx(-1.25, abs=0.01)
    assert by["opendlv.proxy.PedalPositionReading", 30].fields["position"] == pytest.approx(0.4, abs=0.01)
    assert by["opendlv.proxy.PedalPositionReading", 31].fields["position"] == pytest.approx(0.0, abs=0.01)
    assert by["opendlv.proxy.SwitchStateReading", 3].fields == {"state": 1}
    assert by["opendlv.proxy.SwitchStateReading", 31].fields == {"state": 0}
    assert all(p.sample == T for p in pubs)  # the frame's receive time, not the decode time
    c = dec.counters
    assert (c.frames, c.decoded, c.published) == (4, 4, 6)  # four messages carry the six readings
    assert c.unknown_ids == c.decode_errors == c.other_frames == 0


def test_unknown_ids_commands_error_and_remote_frames_are_counted_and_publish_nothing() -> None:
    dec = CanDecoder(MAPPING, sender_id=1)
    cmd_id, cmd = MAPPING.encode_command(1.0, enable=True)
    assert dec.frame(0x7FF, b"\x00" * 8, t=T) == []
    assert dec.frame(0x7FF, b"\x00" * 8, t=T, is_extended=True) == []
    assert dec.frame(cmd_id, cmd, t=T) == []  # actuation's own command on the same bus
    assert dec.frame(0, b"", t=T, is_error=True) == []
    (speed_id, _), *_ = MAPPING.encode_readings({"ground_speed": 1.0})
    assert dec.frame(speed_id, b"", t=T, is_remote=True) == []
    c = dec.counters
    assert (c.frames, c.unknown_ids, c.other_frames, c.error_frames, c.remote_frames) == (5, 2, 1, 1, 1)
    assert c.decoded == c.published == 0


def test_a_frame_that_does_not_decode_is_one_counted_drop_and_the_next_valid_frame_still_decodes() -> None:
    dec = CanDecoder(MAPPING, sender_id=2)
    (speed_id, good), *_ = MAPPING.encode_readings({"ground_speed": 8.0})
    assert dec.frame(speed_id, good[:2], t=T) == []  # truncated payload
    assert dec.counters.decode_errors == 1
    (pub,) = dec.frame(speed_id, good, t=T + 0.02)
    assert pub.message == "opendlv.proxy.GroundSpeedReading" and pub.sender_stamp == 2
    assert pub.fields["groundSpeed"] == pytest.approx(8.0, abs=0.03)
    assert dec.counters.as_dict()["decoded"] == 1


def test_switch_readings_are_thresholded_and_an_unknown_kind_is_an_error() -> None:
    assert publication_for("driver_override", 0.49, 4, T).fields == {"state": 0}
    assert publication_for("driver_override", 0.5, 4, T).fields == {"state": 1}
    with pytest.raises(ValueError, match="unknown reading kind"):
        publication_for("wiper_speed", 1.0, 4, T)
