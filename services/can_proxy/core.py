"""The CAN proxy's pure core: CAN frames in, OD4 readings out, through the DBC mapping.

:meth:`CanDecoder.frame` takes one frame (id, data, flags, time) and returns the readings to publish.
Unknown identifiers are ignored (counted); frames of mapped messages that do not decode are counted and
dropped; error frames are counted.  Nothing here touches a socket.

What is published (``id`` = the service's ``--id``):

====================  =============================================  ===================
reading (mapping)     OD4 message                                    senderStamp
====================  =============================================  ===================
ground_speed          opendlv.proxy.GroundSpeedReading (m/s)          id
acceleration          opendlv.proxy.AccelerationReading (accelerationX, m/s^2)  id
accelerator_pedal     opendlv.proxy.PedalPositionReading (0..1)       10 * id + 0
brake_pedal           opendlv.proxy.PedalPositionReading (0..1)       10 * id + 1
driver_override       opendlv.proxy.SwitchStateReading (1 = overridden)  id
automation_enable     opendlv.proxy.SwitchStateReading (1 = enabled)  10 * id + 1
====================  =============================================  ===================
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from services.common.canbus.mapping import CanMapping, DecodeFailure
from services.common.counters import Counters

__all__ = ["CanDecoder", "DecoderCounters", "Publication", "publication_for"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Publication:
    message: str  # OD4 message name
    fields: dict[str, Any]
    sender_stamp: int
    sample: float  # s since the epoch (the frame's receive time)


@dataclass
class DecoderCounters(Counters):
    frames: int = 0
    decoded: int = 0
    unknown_ids: int = 0  # not in the mapping: ignored
    other_frames: int = 0  # mapped messages that carry no reading (the actuation's command): ignored
    decode_errors: int = 0
    error_frames: int = 0
    remote_frames: int = 0
    published: int = 0


def publication_for(kind: str, value: float, sender_id: int, sample: float) -> Publication:
    """The OD4 message for one reading (see the module table)."""
    if kind == "ground_speed":
        return Publication("opendlv.proxy.GroundSpeedReading", {"groundSpeed": value}, sender_id, sample)
    if kind == "acceleration":
        return Publication("opendlv.proxy.AccelerationReading", {"accelerationX": value}, sender_id, sample)
    if kind == "accelerator_pedal":
        return Publication("opendlv.proxy.PedalPositionReading", {"position": value}, 10 * sender_id, sample)
    if kind == "brake_pedal":
        return Publication("opendlv.proxy.PedalPositionReading", {"position": value}, 10 * sender_id + 1, sample)
    state = 1 if value >= 0.5 else 0
    if kind == "driver_override":
        return Publication("opendlv.proxy.SwitchStateReading", {"state": state}, sender_id, sample)
    if kind == "automation_enable":
        return Publication("opendlv.proxy.SwitchStateReading", {"state": state}, 10 * sender_id + 1, sample)
    raise ValueError(f"unknown reading kind {kind!r}")


class CanDecoder:
    """Stateless apart from its counters: one frame -> the publications it carries."""

    def __init__(self, mapping: CanMapping, *, sender_id: int = 1) -> None:
        self.mapping = mapping
        self.sender_id = sender_id
        self.counters = DecoderCounters()

    def frame(
        self,
        frame_id: int,
        data: bytes,
        *,
        t: float,
        is_extended: bool = False,
        is_error: bool = False,
        is_remote: bool = False,
    ) -> list[Publication]:
        c = self.counters
        c.frames += 1
        if is_error:
            c.error_frames += 1
            return []
        if is_remote:
            c.remote_frames += 1
            return []
        try:
            readings = self.mapping.decode_readings(frame_id, data, is_extended)
        except DecodeFailure as exc:
            c.decode_errors += 1
            log.debug("frame 0x%X does not decode: %s", frame_id, exc)
            return []
        if readings is None:
            if self.mapping.knows(frame_id, is_extended):
                c.other_frames += 1
            else:
                c.unknown_ids += 1
            return []
        c.decoded += 1
        out = [publication_for(k, v, self.sender_id, t) for k, v in readings.items()]
        c.published += len(out)
        return out
