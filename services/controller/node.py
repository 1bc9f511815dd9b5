"""The controller service as a component on an OD4 session: the adapter of
:class:`~services.controller.core.ControllerCore` (and the programmatic form of ``cic controller``).

Every reading the session receives goes to the core with the wall-clock time; ``od4.time_trigger`` calls
:meth:`ControllerNode.tick` at ``freq``, which steps the core and publishes what the step decided: the
acceleration or deceleration request, ``cic.ControllerState`` and, on a mode change, a LogMessage.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from dataclasses import replace
from pathlib import Path as FsPath
from typing import Any

from google.protobuf.message import Message

from odvd import Envelope, TimeStamp
from odvd.session import OD4Session
from services.common.geometry import Intersection
from services.common.runtime import Component
from services.controller.core import REQ_ACCEL, REQ_DECEL, ControllerConfig, ControllerCore, StepResult
from services.controller.safety import Mode

__all__ = ["ControllerNode"]

log = logging.getLogger(__name__)


def _ts(t: TimeStamp) -> float | None:
    return None if t.is_zero() else t.to_float()


class ControllerNode(Component):
    """The controller service as a component on an OD4 session.

    ``await node.start()`` ... ``await node.close()``, or ``await node.run(stop)``.  ``intersection`` is an
    :class:`Intersection` or the path of its YAML file; ``od4`` may be an already started session to share.
    """

    def __init__(
        self,
        *,
        cid: int,
        intersection: Intersection | str | FsPath,
        whoami: str | None = None,
        config: ControllerConfig | None = None,
        sender_stamp: int = 0,
        gnss_id: int = 0,
        can_id: int = 1,
        mcast_if: str | None = None,
        ttl: int = 1,
        od4: OD4Session | None = None,
        **settings: Any,
    ) -> None:
        inter = intersection if isinstance(intersection, Intersection) else Intersection.load(intersection)
        if config is None:
            if whoami is None:
                raise ValueError("give whoami (or a ControllerConfig)")
            config = ControllerConfig(whoami=whoami, **settings)
        elif whoami is not None or settings:
            changes: dict[str, Any] = dict(settings)
            if whoami is not None:
                changes["whoami"] = whoami
            config = replace(config, **changes)
        if gnss_id == can_id:
            raise ValueError(f"gnss_id and can_id must differ (both {gnss_id}): GroundSpeedReading comes from both")
        self.cfg = config
        self.core = ControllerCore(config, inter)
        self.cid = cid
        self.sender_stamp = sender_stamp
        self.gnss_id = gnss_id
        self.can_id = can_id
        self._mcast_if, self._ttl = mcast_if, ttl
        self._od4 = od4
        self._own_od4 = od4 is None
        self._task: asyncio.Task[None] | None = None
        self._cls: dict[str, Any] = {}
        self.step_ms_max = 0.0
        self.step_ms_sum = 0.0
        self.tick_errors = 0
        self.publish_errors = 0
        self.requests_sent = 0
        self.last_tick = 0.0

    # -- properties -----------------------------------------------------------------------------------
    @property
    def od4(self) -> OD4Session | None:
        return self._od4

    @property
    def mode(self) -> Mode:
        return self.core.last.mode if self.core.last is not None else Mode.IDLE

    @property
    def rank(self) -> int:
        return self.core.last.rank if self.core.last is not None else -1

    @property
    def counters(self) -> dict[str, Any]:
        d: dict[str, Any] = dict(self.core.counters)
        steps = max(1, d["steps"])
        d.update(
            tick_errors=self.tick_errors,
            publish_errors=self.publish_errors,
            requests_sent=self.requests_sent,
            step_ms_max=round(self.step_ms_max, 3),
            step_ms_mean=round(self.step_ms_sum / steps, 3),
        )
        if self._od4 is not None:
            d.update({f"od4_{k}": v for k, v in self._od4.counters.as_dict().items()})
        return d

    def status(self) -> dict[str, Any]:
        """Mode, rank and staleness for the health record."""
        now = time.time()
        last = self.core.last
        d: dict[str, Any] = {
            "mode": self.mode.name.lower(),
            "rank": self.rank,
            "platoon_size": last.platoon_size if last else 0,
            "order": ",".join(last.order) if last else "",
            "path": self.core.path_name,
            "path_position": None if last is None or math.isnan(last.p) else round(last.p, 2),
            "speed_source": self.core.speed_source_in_use(now),
            "reason": self.core.reason,
        }
        d.update(self.core.staleness_ms(now))
        return d

    def health(self) -> tuple[bool, str]:
        if self._task is None or self._task.done():
            return False, "control loop not running"
        if time.monotonic() - self.last_tick > 1.0:
            return False, "control loop stalled"
        last = self.core.last
        if last is None:
            return True, "starting"
        return True, f"{last.mode.name.lower()}, rank {last.rank}/{last.platoon_size}: {self.core.reason}"

    # -- inputs ---------------------------------------------------------------------------------------
    def _subscribe(self, od4: OD4Session) -> None:
        core = self.core

        def on_wgs84(msg: Any, env: Envelope) -> None:
            if env.sender_stamp == self.gnss_id:
                core.on_wgs84(float(msg.latitude), float(msg.longitude), _ts(env.sample), time.time())

        def on_heading(msg: Any, env: Envelope) -> None:
            if env.sender_stamp == self.gnss_id:
                core.on_heading(float(msg.northHeading), _ts(env.sample), time.time())

        def on_speed(msg: Any, env: Envelope) -> None:
            if env.sender_stamp == self.can_id:
                core.on_speed("can", float(msg.groundSpeed), _ts(env.sample), time.time())
            elif env.sender_stamp == self.gnss_id:
                core.on_speed("gnss", float(msg.groundSpeed), _ts(env.sample), time.time())

        def on_accel(msg: Any, env: Envelope) -> None:
            if env.sender_stamp == self.can_id:
                core.on_acceleration(float(msg.accelerationX), _ts(env.sample), time.time())

        def on_neighbour(msg: Message, env: Envelope) -> None:
            core.on_neighbour(msg, env.sender_stamp, _ts(env.sample), time.time())

        def on_traffic(msg: Message, env: Envelope) -> None:
            core.on_traffic_update(msg, time.time())

        def on_link(msg: Any, env: Envelope) -> None:
            core.on_link_message(msg, time.time())

        od4.on("opendlv.proxy.GeodeticWgs84Reading", on_wgs84)
        od4.on("opendlv.proxy.GeodeticHeadingReading", on_heading)
        od4.on("opendlv.proxy.GroundSpeedReading", on_speed)
        od4.on("opendlv.proxy.AccelerationReading", on_accel)
        od4.on("cic.NeighbourState", on_neighbour)
        od4.on("cic.TrafficUpdate", on_traffic)
        od4.on("cic.LinkStatus", on_link)

    # -- outputs --------------------------------------------------------------------------------------
    def _send(self, name: str, **fields: Any) -> bool:
        od4 = self._od4
        if od4 is None or not od4.running:
            return False
        cls = self._cls.get(name)
        if cls is None:
            cls = self._cls[name] = od4.messages.cls(name)
        try:
            od4.send(cls(**fields), sender_stamp=self.sender_stamp)
        except (ValueError, TypeError, OverflowError) as exc:
            self.publish_errors += 1
            log.debug("cannot publish %s: %s", name, exc)
            return False
        return True

    def _publish(self, res: StepResult) -> None:
        if res.request:
            if res.u >= 0.0:
                ok = self._send(REQ_ACCEL, groundAcceleration=res.u)
            else:
                ok = self._send(REQ_DECEL, groundDeceleration=-res.u)
            self.requests_sent += ok
        if not math.isfinite(res.p):
            return  # no own position yet: a ControllerState would claim one (comm_5g uses its pathPosition)
        self._send(
            "cic.ControllerState",
            pathPosition=res.p,
            platoonRank=res.rank,
            mode=int(res.mode),
            platoonSize=res.platoon_size,
            acceleration=res.u,
            spacingError=res.spacing_error,
            reason=res.reason[:240],
            path=self.core.path_name or "",
        )
        ev = res.event
        if ev is not None:
            change = f"{ev.from_mode.name.lower()} -> {ev.to_mode.name.lower()}"
            text = f"{self.cfg.whoami}: mode {change}: {ev.reason}"
            log.info("%s", text)
            level = 4 if ev.to_mode in (Mode.FALLBACK, Mode.FALLBACK_CONTINUE) else 6  # syslog warning / info
            self._send("opendlv.system.LogMessage", level=level, description=text[:480])

    def tick(self) -> None:
        """One step and its publications (what ``time_trigger`` calls); never raises."""
        t0 = time.perf_counter()
        self.last_tick = time.monotonic()
        try:
            res = self.core.step(time.time())
            self._publish(res)
        except Exception:  # the loop must go on: count, log once, ask for a stop
            self.tick_errors += 1
            if self.tick_errors == 1:
                log.exception("controller step failed (logged once; see tick_errors)")
            if not self.cfg.human:
                self._send(REQ_DECEL, groundDeceleration=self.cfg.comfort_decel)
        ms = (time.perf_counter() - t0) * 1000.0
        self.step_ms_sum += ms
        self.step_ms_max = max(self.step_ms_max, ms)

    # -- lifecycle ------------------------------------------------------------------------------------
    async def start(self) -> ControllerNode:
        if self._od4 is None:
            self._od4 = await OD4Session(
                self.cid, mcast_if=self._mcast_if, ttl=self._ttl, sender_stamp=self.sender_stamp
            ).start()
        self._subscribe(self._od4)
        od4 = self._od4
        self.last_tick = time.monotonic()
        self._task = asyncio.create_task(od4.time_trigger(self.cfg.freq, self.tick), name="controller-step")
        log.info(
            "controller %s (%s) on CID %d, senderStamp %d, %.0f Hz, path %s, intersection %s",
            self.cfg.whoami,
            self.cfg.automation,
            self.cid,
            self.sender_stamp,
            self.cfg.freq,
            self.cfg.path or "nearest",
            self.core.inter.name,
        )
        return self

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._own_od4 and self._od4 is not None:
            await self._od4.close()
            self._od4 = None
