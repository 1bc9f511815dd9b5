"""The vehicle LAN's senderStamp layout: the ``--id`` of each of a vehicle's services on its OD4 session.

OpenDLV tells several instances of one message apart by the Envelope's senderStamp (the ``--id`` of the
service that sent it).  On one vehicle's LAN our services use these; a lab that runs an OpenDLV service in
place of one of ours gives it the same ``--id`` (or points the readers at its stamp with their ``--*-id``
flags).  comm_5g replays other vehicles' states with senderStamp = their Hermes nodeId, on message types
no device service sends.
"""

from __future__ import annotations

__all__ = ["ACTUATION", "CAN", "COMM_5G", "CONTROLLER", "GNSS", "SENDER_STAMPS"]

GNSS = 0  # gnss_proxy: GeodeticWgs84Reading, GeodeticHeadingReading, GroundSpeedReading
CAN = 1  # can_proxy: GroundSpeedReading, AccelerationReading, pedal and switch readings
ACTUATION = 2  # actuation: cic.ActuationStatus
CONTROLLER = 3  # controller: acceleration/deceleration requests, cic.ControllerState, LogMessage
COMM_5G = 4  # comm_5g: cic.TrafficUpdate summary, cic.LinkStatus

#: service name -> senderStamp
SENDER_STAMPS = {
    "gnss_proxy": GNSS,
    "can_proxy": CAN,
    "actuation": ACTUATION,
    "controller": CONTROLLER,
    "comm_5g": COMM_5G,
}
