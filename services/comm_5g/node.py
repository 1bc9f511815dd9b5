"""comm_5g on the network: the vehicle's OD4 LAN on one side, one or more WebSocket links to Hermes on the other.

Programmatic use (the demo and the tests run it in-process)::

    cfg = Comm5GConfig(cid=111, sender_stamp=0, hermes_urls=("ws://127.0.0.1:8080/v1/vehicles",),
                       whoami="XC90", vehicle_type="car", automation="autonomous", length=4.6,
                       intersection="scenarios/astazero-intersection.yaml", mcast_if="127.0.0.1")
    async with Comm5G(cfg) as comm:
        ...   # comm.counters(), comm.state_rtt(), comm.links

The adapter of :class:`~services.comm_5g.core.Comm5GCore`: an OD4 session feeds it the LAN inputs
(GeodeticWgs84Reading and GeodeticHeadingReading from ``gnss_id``, GroundSpeedReading from ``speed_id``,
AccelerationReading from ``accel_id``, ControllerState from ``controller_id``; None: any sender), a
``time_trigger`` at ``freq`` asks it for the status, one :class:`~services.comm_5g.link.HermesLink` per
Hermes URL carries its links, and a monitor task polls its timeouts every 25 ms.  Whatever the core returns
for the LAN is sent on the session.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import ssl
import time
from typing import Any

from odvd.codec import Envelope, TimeStamp
from odvd.errors import EncodeError
from odvd.messages import MessageSet, default_message_set
from odvd.session import OD4Session
from services.comm_5g.config import Comm5GConfig
from services.comm_5g.core import Comm5GCore, LinkInfo, Output
from services.comm_5g.link import HermesLink
from services.comm_5g.rtt import StateRttTracker

__all__ = ["Comm5G"]

log = logging.getLogger(__name__)

#: How often the monitor loop looks at link timeouts.
MONITOR_PERIOD = 0.025


class Comm5G:
    """The comm_5g service: LAN inputs -> VehicleStatus -> Hermes, and Hermes' updates -> LAN."""

    def __init__(self, config: Comm5GConfig, *, message_set: MessageSet | None = None) -> None:
        self.ms = message_set or default_message_set()
        self.core = Comm5GCore(config, message_set=self.ms)
        self.config = config
        self.od4 = OD4Session(
            config.cid, message_set=self.ms, mcast_if=config.mcast_if, ttl=config.ttl, sender_stamp=config.sender_stamp
        )
        self.ssl_context: ssl.SSLContext | None = None
        if any(u.startswith("wss://") for u in config.hermes_urls):
            self.ssl_context = ssl.create_default_context(cafile=config.tls_ca)
        self._links = [
            HermesLink(self.core, i, self._carry_out, ssl_context=self.ssl_context)
            for i in range(len(config.hermes_urls))
        ]
        self._tasks: list[asyncio.Task[Any]] = []
        #: (counters, state RTT) as of the last monitor pass, for readers in other threads (metrics)
        self.metrics_snapshot: tuple[dict[str, Any], dict[str, float]] = ({}, {})
        self._last_snapshot = -math.inf

    # --- lifecycle --------------------------------------------------------------------------------
    async def start(self) -> Comm5G:
        await self.od4.start()
        od4, cfg, core = self.od4, self.config, self.core
        od4.on("opendlv.proxy.GeodeticWgs84Reading", self._on_position)
        od4.on(
            "opendlv.proxy.GeodeticHeadingReading",
            lambda m, e: core.on_heading(e.sender_stamp, m.northHeading, time.monotonic()),
        )
        od4.on(
            "opendlv.proxy.GroundSpeedReading",
            lambda m, e: core.on_speed(e.sender_stamp, m.groundSpeed, time.monotonic()),
        )
        od4.on(
            "opendlv.proxy.AccelerationReading",
            lambda m, e: core.on_acceleration(e.sender_stamp, m.accelerationX, time.monotonic()),
        )
        od4.on(
            "cic.ControllerState",
            lambda m, e: core.on_controller(e.sender_stamp, m.mode, m.path, time.monotonic()),
        )
        for link in self._links:
            link.task = asyncio.create_task(link.run(), name=f"comm5g-link-{link.index}")
            self._tasks.append(link.task)
        self._tasks.append(asyncio.create_task(od4.time_trigger(cfg.freq, self._tick), name="comm5g-sender"))
        self._tasks.append(asyncio.create_task(self._monitor(), name="comm5g-monitor"))
        self._carry_out(core.start(time.monotonic(), TimeStamp.now()))
        log.info(
            "comm_5g %s (%s) on CID %d: %d Hermes link(s), %.1f Hz, intersection %s",
            cfg.whoami,
            core.identity,
            cfg.cid,
            len(self._links),
            cfg.freq,
            core.intersection.name,
        )
        return self

    async def close(self) -> None:
        for link in self._links:
            link.abort()
        pending = set(self._tasks)
        while pending:  # cancel until done: a cancellation can race with a connect that just completed
            for t in pending:
                t.cancel()
            _, pending = await asyncio.wait(pending, timeout=0.5)
        self._tasks.clear()
        out = self.core.stop(time.monotonic(), TimeStamp.now())
        if self.od4.running:
            with contextlib.suppress(Exception):
                self._carry_out(out)
        await self.od4.close()

    async def __aenter__(self) -> Comm5G:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # --- introspection ----------------------------------------------------------------------------
    @property
    def links(self) -> list[LinkInfo]:
        return self.core.links

    @property
    def rtt(self) -> StateRttTracker:
        return self.core.rtt

    @property
    def next_sequence(self) -> int:
        return self.core.next_sequence

    @property
    def link_session(self) -> int:
        return self.core.link_session

    def active_links(self, now: float | None = None) -> int:
        return self.core.active_links(time.monotonic() if now is None else now)

    def describe_links(self) -> str:
        return self.core.describe_links(time.monotonic())

    def state_rtt(self) -> dict[str, float]:
        """Latest state RTT and p50/p99 over the window (ms), and the software share (RTT minus tick wait)."""
        return self.core.state_rtt(time.monotonic())

    def counters(self) -> dict[str, Any]:
        """Every counter (for the health record and the metrics)."""
        out = self.core.counters(time.monotonic())
        for k, v in self.od4.counters.as_dict().items():
            out[f"od4_{k}"] = v
        return out

    # --- carrying out what the core decided -------------------------------------------------------
    def _carry_out(self, out: Output) -> None:
        send = self.od4.send_envelope
        for env in out.lan:
            try:
                send(env)
            except EncodeError as exc:  # the core returns only sendable Envelopes: should one not be, it alone
                self.core.lan_send_failed(env, exc)  # is lost (counted), never the ones after it
        for i in out.abort:
            self._links[i].abort()

    def _on_position(self, msg: Any, env: Envelope) -> None:
        sample = env.sample if not env.sample.is_zero() else env.received
        self.core.on_position(env.sender_stamp, msg.latitude, msg.longitude, sample.to_micros(), time.monotonic())

    def _tick(self) -> None:
        status = self.core.tick(time.monotonic(), time.time_ns() // 1000)
        if status is not None:
            frame, links = status
            for i in links:
                self._links[i].enqueue(frame)

    async def _monitor(self) -> None:
        while True:
            now = time.monotonic()
            self._carry_out(self.core.poll(now, TimeStamp.now()))
            if now - self._last_snapshot >= 0.5:
                self._last_snapshot = now
                self.metrics_snapshot = (self.counters(), self.state_rtt())
            await asyncio.sleep(MONITOR_PERIOD)
