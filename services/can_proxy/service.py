"""``cic can-proxy``: the vehicle's CAN bus to OD4 (see :mod:`services.can_proxy.core` for what it publishes).

The bus is any python-can interface (``--can-interface socketcan|udp_multicast|virtual|pcan|...``,
``--can-channel``, ``--bitrate``, ``--can-option KEY=VALUE`` for the interface's other settings); frames are
decoded with cantools through the DBC and the signal mapping (``--can-mapping``, ``--dbc``).  Going from the
simulator to a real bus is a change of these flags only.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from odvd import TimeStamp
from odvd.session import OD4Session
from services.can_proxy.core import CanDecoder, Publication
from services.common import lan
from services.common.canbus.flags import add_can_args, can_config_from_args, mapping_from_args
from services.common.canbus.mapping import CanMapping, MappingError
from services.common.canbus.port import CanBusConfig, CanConfigError, CanPort
from services.common.runtime import Component, ConfigError, Health, add_od4_args, run_service, service_parser

if TYPE_CHECKING:
    import can

__all__ = ["CanProxy", "add_can_args", "build_parser", "can_config_from_args", "main", "mapping_from_args", "run"]

log = logging.getLogger(__name__)

FRESH_S = 1.0


def _sample_time(msg: can.Message) -> float:
    ts = float(msg.timestamp or 0.0)
    now = time.time()
    return ts if abs(now - ts) < 60.0 else now  # a bus without wall-clock timestamps


class CanProxy(Component):
    """The CAN proxy as a component: ``await start()`` ... ``await close()``, or ``await run(stop)``."""

    def __init__(
        self,
        *,
        cid: int,
        can: CanBusConfig | str,
        mapping: CanMapping | str | Path | None = None,
        sender_stamp: int = 1,
        mcast_if: str | None = None,
        ttl: int = 1,
        od4: OD4Session | None = None,
    ) -> None:
        try:
            self.mapping = mapping if isinstance(mapping, CanMapping) else CanMapping.load(mapping)
        except MappingError as exc:
            raise ConfigError(str(exc)) from exc
        self.cid = cid
        self.sender_stamp = sender_stamp
        self.decoder = CanDecoder(self.mapping, sender_id=sender_stamp)
        self.port = CanPort(
            CanBusConfig.parse(can), on_frame=self._on_frame, on_error_frame=self._on_error_frame, name="can-proxy"
        )
        self._od4 = od4
        self._own_od4 = od4 is None
        self._mcast_if, self._ttl = mcast_if, ttl
        self.last_decoded = 0.0
        self.publish_errors = 0

    def _on_frame(self, msg: can.Message) -> None:
        pubs = self.decoder.frame(
            msg.arbitration_id,
            bytes(msg.data),
            t=_sample_time(msg),
            is_extended=msg.is_extended_id,
            is_remote=msg.is_remote_frame,
        )
        if pubs:
            self.last_decoded = time.time()
        for p in pubs:
            self._publish(p)

    def _on_error_frame(self, msg: can.Message) -> None:
        self.decoder.frame(msg.arbitration_id, bytes(msg.data), t=_sample_time(msg), is_error=True)

    def _publish(self, p: Publication) -> None:
        od4 = self._od4
        if od4 is None or not od4.running:
            return
        try:
            od4.send(
                od4.messages.new(p.message, **p.fields),
                sender_stamp=p.sender_stamp,
                sample=TimeStamp.from_float(p.sample),
            )
        except (ValueError, OverflowError) as exc:
            self.publish_errors += 1
            log.debug("cannot publish %r: %s", p, exc)

    async def start(self) -> CanProxy:
        if self._od4 is None:
            # it only publishes: a send-only session is not woken for every datagram on the LAN
            self._od4 = await OD4Session(
                self.cid, mcast_if=self._mcast_if, ttl=self._ttl, sender_stamp=self.sender_stamp, receive=False
            ).start()
        try:
            await self.port.start()
        except CanConfigError as exc:
            await self.close()
            raise ConfigError(str(exc)) from exc
        log.info(
            "CAN proxy on CID %d, senderStamp %d, bus %s, DBC %s",
            self.cid,
            self.sender_stamp,
            self.port.config.describe(),
            self.mapping.dbc_path,
        )
        return self

    async def close(self) -> None:
        await self.port.close()
        if self._own_od4 and self._od4 is not None:
            await self._od4.close()
            self._od4 = None

    @property
    def counters(self) -> dict[str, Any]:
        d: dict[str, Any] = dict(self.decoder.counters.as_dict())
        d.update(self.port.counters.as_dict())
        d["publish_errors"] = self.publish_errors
        if self._od4 is not None:
            d.update({f"od4_{k}": v for k, v in self._od4.counters.as_dict().items()})
        return d

    def health(self) -> tuple[bool, str]:
        if not self.port.is_open:
            return False, f"CAN bus {self.port.config.describe()} not open"
        if time.time() - self.last_decoded > FRESH_S:
            return True, "bus open, no mapped frames"
        return True, "receiving"


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("cic can-proxy", "vehicle CAN bus (python-can + DBC) to OD4")
    add_od4_args(p)
    p.set_defaults(id=lan.CAN)
    add_can_args(p)
    return p


async def run(args: argparse.Namespace, stop: asyncio.Event, health: Health) -> int:
    proxy = CanProxy(
        cid=args.cid,
        can=can_config_from_args(args),
        mapping=mapping_from_args(args),
        sender_stamp=args.id,
        mcast_if=args.mcast_if,
        ttl=args.ttl,
    )
    health.counter_sources.append(lambda: proxy.counters)
    health.status_source = proxy.health
    await proxy.run(stop)
    return 0


def main(argv: list[str]) -> int:
    return run_service(build_parser(), run, argv)
