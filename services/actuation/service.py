"""``cic actuation``: longitudinal requests from OD4 to the vehicle's CAN bus, with limits and a watchdog.

Subscribes to ``opendlv.proxy.GroundAccelerationRequest`` / ``GroundDecelerationRequest`` (any senderStamp,
or only ``--request-sender``) and to ``opendlv.proxy.SwitchStateRequest`` with senderStamp ``--id``
(state 1 re-arms, 0 disarms).  Reads the driver switches (override, automation enable) from CAN.
Every ``1/--freq`` s (default 50 Hz) it sends the command frame of the mapping (acceleration, enable,
mode, alive counter, checksum) and publishes ``cic.ActuationStatus``; a fault (watchdog, override) also
goes out as ``opendlv.system.LogMessage``.  See :mod:`services.actuation.core` for the rules.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from odvd import typed
from odvd.session import OD4Session
from odvd.types.cic import ActuationStatus
from odvd.types.opendlv_system import LogMessage
from services.actuation.core import ActuationCore, ActuationLimits, ActuationOutput, ActuationState
from services.common import lan
from services.common.canbus.flags import add_can_args, can_config_from_args, mapping_from_args
from services.common.canbus.mapping import CanMapping, DecodeFailure, MappingError
from services.common.canbus.port import CanBusConfig, CanConfigError, CanPort
from services.common.runtime import Component, ConfigError, Health, add_od4_args, run_service, service_parser

if TYPE_CHECKING:
    import can
    from google.protobuf.message import Message

    from odvd import Envelope

__all__ = ["Actuation", "build_parser", "main", "run"]

log = logging.getLogger(__name__)

DRY_RUN_LOG_PERIOD_S = 1.0


class Actuation(Component):
    """The actuation service as a component: ``await start()`` ... ``await close()``, or ``await run(stop)``."""

    def __init__(
        self,
        *,
        cid: int,
        can: CanBusConfig | str,
        mapping: CanMapping | str | Path | None = None,
        sender_stamp: int = 2,
        rate: float = 50.0,
        limits: ActuationLimits | None = None,
        dry_run: bool = False,
        start_armed: bool = True,
        request_sender: int | None = None,
        mcast_if: str | None = None,
        ttl: int = 1,
        od4: OD4Session | None = None,
    ) -> None:
        try:
            self.mapping = mapping if isinstance(mapping, CanMapping) else CanMapping.load(mapping)
        except MappingError as exc:
            raise ConfigError(str(exc)) from exc
        if self.mapping.command is None:
            raise ConfigError(f"{self.mapping.source}: the mapping has no command message for actuation")
        if not rate > 0:
            raise ConfigError(f"rate must be positive, got {rate}")
        self.cid = cid
        self.sender_stamp = sender_stamp
        self.rate = rate
        self.request_sender = request_sender
        self.core = ActuationCore(
            limits or ActuationLimits(), dry_run=dry_run, start_time=time.monotonic(), start_armed=start_armed
        )
        self.port = CanPort(CanBusConfig.parse(can), on_frame=self._on_frame, name="actuation")
        self._od4 = od4
        self._own_od4 = od4 is None
        self._mcast_if, self._ttl = mcast_if, ttl
        self._task: asyncio.Task[None] | None = None
        self._counter = 0
        self._last_dry_log = 0.0
        self.last_output: ActuationOutput | None = None
        self.can_decode_errors = 0
        self.ignored_requests = 0
        self.frames_sent = 0
        self.frames_not_sent = 0

    # -- inputs -----------------------------------------------------------------------------------------
    def _sender_ok(self, env: Envelope) -> bool:
        if self.request_sender is not None and env.sender_stamp != self.request_sender:
            self.ignored_requests += 1
            return False
        return True

    def _on_accel(self, msg: Message, env: Envelope) -> None:
        if self._sender_ok(env):
            self.core.request(float(msg.groundAcceleration), time.monotonic())

    def _on_decel(self, msg: Message, env: Envelope) -> None:
        if self._sender_ok(env):
            self.core.request_deceleration(float(msg.groundDeceleration), time.monotonic())

    def _on_switch(self, msg: Message, env: Envelope) -> None:
        if env.sender_stamp != self.sender_stamp:
            return
        state = int(msg.state)
        if state == 1:
            self.core.rearm(time.monotonic(), source="SwitchStateRequest")
        elif state == 0:
            self.core.disarm(time.monotonic(), reason="SwitchStateRequest")

    def _on_frame(self, msg: can.Message) -> None:
        try:
            got = self.mapping.decode_driver(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
        except DecodeFailure as exc:
            self.can_decode_errors += 1
            log.debug("CAN frame 0x%X does not decode: %s", msg.arbitration_id, exc)
            return
        if got is None or got == (None, None):
            return
        self.core.driver(override=got[0], enable=got[1], t=time.monotonic())

    # -- the fixed-rate loop ------------------------------------------------------------------------------
    def tick(self) -> ActuationOutput:
        out = self.core.step(time.monotonic())
        self.last_output = out
        frame_id, data = self.mapping.encode_command(
            out.commanded, enable=out.enable, mode=int(out.mode), counter=self._counter
        )
        self._counter += 1
        if out.send:
            if self.port.send(frame_id, data):
                self.frames_sent += 1
            else:
                self.frames_not_sent += 1
        else:
            log.debug(
                "dry run: would send 0x%X %s (a=%.3f, enable=%d, mode=%d)",
                frame_id,
                data.hex(),
                out.commanded,
                out.enable,
                out.mode,
            )
            now = time.monotonic()
            if now - self._last_dry_log >= DRY_RUN_LOG_PERIOD_S:
                self._last_dry_log = now
                log.info(
                    "dry run: commanding %.3f m/s^2 (requested %.3f, enable %d, mode %d%s)",
                    out.commanded,
                    out.requested,
                    out.enable,
                    out.mode,
                    f", fault: {out.fault}" if out.fault else "",
                )
        od4 = self._od4
        if od4 is not None and od4.running:
            ms = od4.messages
            status = typed.new(
                ms,
                ActuationStatus,
                state=int(out.state),
                commandedAcceleration=out.commanded,
                requestedAcceleration=out.requested,
                fault=out.fault,
            )
            od4.send(typed.as_message(status))
            for ev in out.events:
                note = typed.new(ms, LogMessage, level=ev.level, description=f"actuation: {ev.text}")
                od4.send(typed.as_message(note))
        for ev in out.events:
            log.log(logging.WARNING if ev.level <= 4 else logging.INFO, "%s", ev.text)
        return out

    def _tick(self) -> None:
        self.tick()

    async def _loop(self) -> None:
        assert self._od4 is not None
        await self._od4.time_trigger(self.rate, self._tick)

    # -- lifecycle ----------------------------------------------------------------------------------------
    async def start(self) -> Actuation:
        if self._od4 is None:
            self._od4 = await OD4Session(
                self.cid, mcast_if=self._mcast_if, ttl=self._ttl, sender_stamp=self.sender_stamp
            ).start()
        od4 = self._od4
        od4.on("opendlv.proxy.GroundAccelerationRequest", self._on_accel)
        od4.on("opendlv.proxy.GroundDecelerationRequest", self._on_decel)
        od4.on("opendlv.proxy.SwitchStateRequest", self._on_switch)
        try:
            await self.port.start()
        except CanConfigError as exc:
            await self.close()
            raise ConfigError(str(exc)) from exc
        self.core.reset(time.monotonic())  # the watchdog counts from now, not from construction
        self._task = asyncio.create_task(self._loop(), name="actuation loop")
        log.info(
            "actuation on CID %d, senderStamp %d, bus %s, %g Hz, watchdog %.0f ms%s",
            self.cid,
            self.sender_stamp,
            self.port.config.describe(),
            self.rate,
            self.core.limits.watchdog_s * 1e3,
            ", DRY RUN" if self.core.dry_run else "",
        )
        return self

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
        await self.port.close()
        if self._own_od4 and self._od4 is not None:
            await self._od4.close()
            self._od4 = None

    @property
    def state(self) -> ActuationState | None:
        return None if self.last_output is None else self.last_output.state

    @property
    def counters(self) -> dict[str, Any]:
        d: dict[str, Any] = dict(self.core.counters.as_dict())
        d.update(self.port.counters.as_dict())
        d.update(
            frames_sent=self.frames_sent,
            frames_not_sent=self.frames_not_sent,
            can_decode_errors=self.can_decode_errors,
            ignored_requests=self.ignored_requests,
        )
        if self._od4 is not None:
            d.update({f"od4_{k}": v for k, v in self._od4.counters.as_dict().items()})
        return d

    def health(self) -> tuple[bool, str]:
        out = self.last_output
        if out is None:
            return False, "starting"
        if not self.port.is_open and not self.core.dry_run:
            return False, f"CAN bus {self.port.config.describe()} not open"
        return True, f"{out.state.name.lower()}" + (f": {out.fault}" if out.fault else "")


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("cic actuation", "longitudinal acceleration requests (OD4) to the vehicle's CAN bus")
    add_od4_args(p, freq=50.0)
    p.set_defaults(id=lan.ACTUATION)
    add_can_args(p)
    g = p.add_argument_group("limits and safety")
    g.add_argument(
        "--watchdog-ms", type=float, default=200.0, help="no request for this long: safe deceleration (default 200)"
    )
    g.add_argument("--safe-decel", type=float, default=3.0, help="watchdog deceleration, m/s^2 (default 3.0)")
    g.add_argument("--max-accel", type=float, default=2.0, help="acceleration limit, m/s^2 (default 2.0)")
    g.add_argument("--max-decel", type=float, default=6.0, help="deceleration limit, m/s^2 (default 6.0)")
    g.add_argument("--max-jerk", type=float, default=5.0, help="rate limit of the command, m/s^3 (default 5.0)")
    g.add_argument(
        "--latch-watchdog", action="store_true", help="after a watchdog trip, stay in safe stop until re-armed"
    )
    g.add_argument(
        "--start-disarmed",
        action="store_true",
        help="start disarmed: wait for a SwitchStateRequest (state 1, senderStamp --id) or an enable edge",
    )
    g.add_argument(
        "--request-sender", type=int, default=None, help="accept requests only from this senderStamp (default: any)"
    )
    g.add_argument("--dry-run", action="store_true", help="log the commands instead of sending them")
    return p


async def run(args: argparse.Namespace, stop: asyncio.Event, health: Health) -> int:
    try:
        limits = ActuationLimits(
            max_accel=args.max_accel,
            max_decel=args.max_decel,
            max_jerk=args.max_jerk,
            safe_decel=args.safe_decel,
            watchdog_s=args.watchdog_ms / 1e3,
            latch_watchdog=args.latch_watchdog,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    act = Actuation(
        cid=args.cid,
        can=can_config_from_args(args),
        mapping=mapping_from_args(args),
        sender_stamp=args.id,
        rate=args.freq,
        limits=limits,
        dry_run=args.dry_run,
        start_armed=not args.start_disarmed,
        request_sender=args.request_sender,
        mcast_if=args.mcast_if,
        ttl=args.ttl,
    )
    health.counter_sources.append(lambda: act.counters)
    health.status_source = act.health
    await act.run(stop)
    return 0


def main(argv: list[str]) -> int:
    return run_service(build_parser(), run, argv)
