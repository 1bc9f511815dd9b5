"""comm_5g's configuration: what ``cic comm-5g`` fills from its flags and CIC_* variables."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from services.comm_5g.status import AUTOMATION, VEHICLE_TYPES
from services.common.geometry import Intersection
from services.common.hermes_protocol import MAX_SERVER_MESSAGE, normalise_name

__all__ = ["MAX_MESSAGE_SIZE", "SEND_QUEUE", "Comm5GConfig", "Comm5GError", "automation", "vehicle_type"]

#: Largest WebSocket message taken from Hermes (an update for ~5000 vehicles); above it the link closes (1009).
MAX_MESSAGE_SIZE = MAX_SERVER_MESSAGE
#: Statuses a link holds while its socket is backed up; the oldest is dropped first (counted).
SEND_QUEUE = 4


class Comm5GError(ValueError):
    """comm_5g's configuration is invalid."""


@dataclass(frozen=True)
class Comm5GConfig:
    """Everything comm_5g needs; ``cic comm-5g`` fills it from flags and CIC_* variables."""

    cid: int
    sender_stamp: int
    hermes_urls: Sequence[str]
    whoami: str
    vehicle_type: int | str  # 1..4 or car / truck / bus / emergency
    automation: int | str  # 1, 2 or autonomous / human
    length: float  # m
    intersection: Intersection | str | Path
    token: str = ""
    freq: float = 20.0  # statuses per second
    mcast_if: str | None = None
    ttl: int = 1
    # senderStamps of the LAN inputs (None: any sender)
    gnss_id: int | None = 0
    speed_id: int | None = None
    accel_id: int | None = None
    controller_id: int | None = None
    stale_input_ms: float = 500.0  # position/speed older than this: inputsStale
    path_name: str | None = None  # None: the path nearest to the vehicle
    # no update for this long: the link is inactive (3 ticks at 20 Hz, and one TCP retransmission: on 5G a
    # lost segment is an everyday event, not a dead link)
    link_timeout_ms: float = 400.0
    connection_timeout_ms: float = 500.0  # no update for this long: our statuses say connectionStatus 0
    silence_timeout_s: float = 2.0  # nothing at all for this long: drop the connection and reconnect
    failover_after_s: float = 1.0  # current serverEpoch silent this long: take another server's updates
    connect_timeout_s: float = 2.0  # TCP + WebSocket handshake + SubscribeAck
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 5.0
    inactive_period_s: float = 0.1  # LinkStatus(status=0) period while no link is active
    rtt_log_period_s: float = 10.0
    max_message_size: int = MAX_MESSAGE_SIZE
    send_queue: int = SEND_QUEUE
    tls_ca: str | None = None  # CA file to verify a wss:// Hermes (default: the system's)
    clock_max_uncertainty_ms: float = 120.0  # the clock offset's error bound over this: clockStatus uncertain
    clock_max_jump_ms: float = 20.0  # samples off the estimate by this beyond their bounds: clockStatus jumped
    clock_hold_s: float = 2.0  # a jumped clock is held as jumped this long after the new offset is steady

    def validate(self) -> None:
        if not self.hermes_urls:
            raise Comm5GError("at least one Hermes URL is needed")
        for url in self.hermes_urls:
            if not (url.startswith("ws://") or url.startswith("wss://")):
                raise Comm5GError(f"Hermes URL must be ws:// or wss://, got {url!r}")
        if len(set(self.hermes_urls)) != len(self.hermes_urls):
            raise Comm5GError("the same Hermes URL is given twice")
        if normalise_name(self.whoami) != self.whoami:
            raise Comm5GError(
                f"whoami must be 1..64 printable characters (NFC) without spaces, invisible characters "
                f"or commas, got {self.whoami!r}"
            )
        vehicle_type(self.vehicle_type)
        automation(self.automation)
        if not (math.isfinite(self.length) and 0 < self.length < 100):
            raise Comm5GError(f"length must be in (0, 100) m, got {self.length}")
        if not (math.isfinite(self.freq) and 0 < self.freq <= 1000):
            raise Comm5GError(f"freq must be in (0, 1000] Hz, got {self.freq}")
        if not 0 <= self.sender_stamp <= 0xFFFFFFFF:
            raise Comm5GError(f"sender stamp must fit uint32, got {self.sender_stamp}")
        for name in (
            "stale_input_ms",
            "link_timeout_ms",
            "connection_timeout_ms",
            "silence_timeout_s",
            "failover_after_s",
            "connect_timeout_s",
            "backoff_initial_s",
            "backoff_max_s",
            "inactive_period_s",
            "rtt_log_period_s",
            "clock_max_uncertainty_ms",
            "clock_max_jump_ms",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise Comm5GError(f"{name} must be positive, got {v}")
        if self.backoff_initial_s > self.backoff_max_s:
            raise Comm5GError("backoff_initial_s must not exceed backoff_max_s")
        if self.max_message_size < 1024 or self.send_queue < 1:
            raise Comm5GError("max_message_size must be >= 1024 and send_queue >= 1")


def vehicle_type(v: int | str) -> int:
    if isinstance(v, str):
        if v.lower() not in VEHICLE_TYPES:
            raise Comm5GError(f"vehicle type must be one of {sorted(VEHICLE_TYPES)}, got {v!r}")
        return VEHICLE_TYPES[v.lower()]
    if v not in VEHICLE_TYPES.values():
        raise Comm5GError(f"vehicle type must be 1..4, got {v!r}")
    return int(v)


def automation(v: int | str) -> int:
    if isinstance(v, str):
        if v.lower() not in AUTOMATION:
            raise Comm5GError(f"automation must be one of {sorted(AUTOMATION)}, got {v!r}")
        return AUTOMATION[v.lower()]
    if v not in AUTOMATION.values():
        raise Comm5GError(f"automation must be 1 or 2, got {v!r}")
    return int(v)
