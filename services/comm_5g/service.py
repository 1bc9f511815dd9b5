"""``cic comm-5g``: the vehicle's 5G link between its OD4 LAN and Hermes, wrapped in the service runtime.

    cic comm-5g --cid=111 --id=0 --hermes ws://edge:8080/v1/vehicles --whoami XC90 --vehicle-type car \\
        --automation autonomous --length 4.6 --intersection scenarios/astazero-intersection.yaml
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import logging
from typing import Any

from services.comm_5g.config import Comm5GConfig, Comm5GError
from services.comm_5g.node import Comm5G
from services.comm_5g.status import AUTOMATION, VEHICLE_TYPES
from services.common import lan
from services.common.geometry import Intersection, IntersectionError
from services.common.runtime import ConfigError, Health, add_od4_args, positive_float, run_service, service_parser

__all__ = ["build_parser", "config_from_args", "main", "run"]

log = logging.getLogger(__name__)


def _stamp(text: str) -> int | None:
    """A senderStamp, or 'any' / -1 for any sender."""
    if text.lower() in ("any", "-1", ""):
        return None
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"senderStamp must be an integer or 'any', got {text!r}") from None
    if not 0 <= v <= 0xFFFFFFFF:
        raise argparse.ArgumentTypeError(f"senderStamp must fit uint32, got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("cic comm-5g", "the vehicle's 5G link: its OD4 LAN <-> Hermes")
    add_od4_args(p, freq=20.0)
    p.add_argument(
        "--hermes",
        action="append",
        default=[],
        metavar="URL",
        help="Hermes endpoint ws[s]://HOST:PORT/v1/vehicles; give two for redundant links",
    )
    p.add_argument("--whoami", required=True, help="the vehicle's name in the group (unique)")
    p.add_argument("--vehicle-type", choices=sorted(VEHICLE_TYPES), required=True)
    p.add_argument("--automation", choices=sorted(AUTOMATION), required=True)
    p.add_argument("--length", type=positive_float, required=True, help="vehicle length in m")
    p.add_argument("--intersection", required=True, metavar="FILE", help="intersection YAML file")
    p.add_argument("--path", default=None, help="the vehicle's path in the intersection file (default: nearest)")
    p.add_argument("--token", default="", help="the vehicle's Hermes token")
    p.add_argument("--tls-ca", default=None, metavar="FILE", help="CA certificates to verify a wss:// Hermes")
    p.add_argument(
        "--gnss-id",
        type=_stamp,
        default=lan.GNSS,
        help="senderStamp of GeodeticWgs84Reading/GeodeticHeadingReading (default 0; 'any')",
    )
    p.add_argument(
        "--speed-id", type=_stamp, default=None, help="senderStamp of the GroundSpeedReading to use (default: any)"
    )
    p.add_argument(
        "--accel-id", type=_stamp, default=None, help="senderStamp of the AccelerationReading to use (default: any)"
    )
    p.add_argument(
        "--controller-id",
        type=_stamp,
        default=None,
        help="senderStamp of the controller's cic.ControllerState (default: any)",
    )
    p.add_argument(
        "--input-max-age-ms",
        type=positive_float,
        default=500.0,
        help="position or speed older than this: the status says inputsStale (default 500)",
    )
    p.add_argument(
        "--link-timeout-ms",
        type=positive_float,
        default=Comm5GConfig.link_timeout_ms,
        help=f"no traffic update for this long: the link is inactive (default {Comm5GConfig.link_timeout_ms:g})",
    )
    p.add_argument(
        "--silence-timeout",
        type=positive_float,
        default=2.0,
        help="nothing from Hermes for this many s: reconnect (default 2)",
    )
    p.add_argument("--metrics-port", type=int, default=None, help="serve Prometheus metrics on this port")
    p.add_argument("--metrics-host", default="127.0.0.1", help="address of the metrics server (default 127.0.0.1)")
    return p


def config_from_args(args: argparse.Namespace) -> Comm5GConfig:
    if not args.hermes:
        raise ConfigError("give at least one --hermes URL")
    try:
        intersection = Intersection.load(args.intersection)
        if args.path is not None:
            intersection.path(args.path)
    except IntersectionError as exc:
        raise ConfigError(str(exc)) from exc
    cfg = Comm5GConfig(
        cid=args.cid,
        sender_stamp=args.id,
        hermes_urls=tuple(args.hermes),
        whoami=args.whoami,
        vehicle_type=args.vehicle_type,
        automation=args.automation,
        length=args.length,
        intersection=intersection,
        token=args.token,
        freq=args.freq,
        mcast_if=args.mcast_if,
        ttl=args.ttl,
        gnss_id=args.gnss_id,
        speed_id=args.speed_id,
        accel_id=args.accel_id,
        controller_id=args.controller_id,
        stale_input_ms=args.input_max_age_ms,
        path_name=args.path,
        link_timeout_ms=args.link_timeout_ms,
        silence_timeout_s=args.silence_timeout,
        tls_ca=args.tls_ca,
    )
    try:
        cfg.validate()
    except Comm5GError as exc:
        raise ConfigError(str(exc)) from exc
    if args.metrics_port is not None and not 0 <= args.metrics_port <= 65535:
        raise ConfigError(f"metrics port must be in 0..65535, got {args.metrics_port}")
    return cfg


async def run(args: argparse.Namespace, stop: asyncio.Event, health: Health) -> int:
    cfg = config_from_args(args)
    comm = Comm5G(cfg)
    metrics: Any = None
    async with comm:
        # everything built at start-up (modules, message classes, the intersection) lives as long as the
        # service: take it out of the garbage collector's scans, which otherwise pause the link now and then
        gc.freeze()
        health.counter_sources.append(comm.counters)
        if args.metrics_port is not None:
            from services.comm_5g.metrics import serve_metrics

            try:
                metrics = serve_metrics(comm, args.metrics_host, args.metrics_port)
            except OSError as exc:
                raise ConfigError(f"cannot serve metrics on {args.metrics_host}:{args.metrics_port}: {exc}") from exc
        try:
            while not stop.is_set():
                health.set(True, comm.describe_links())
                try:
                    await asyncio.wait_for(stop.wait(), 1.0)
                except TimeoutError:
                    pass
        finally:
            if metrics is not None:
                metrics.shutdown()
    return 0


def main(argv: list[str]) -> int:
    return run_service(build_parser(), run, argv, service="comm-5g")
