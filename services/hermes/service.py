"""``cic hermes``: the edge traffic manager, wrapped in the service runtime (flags, CIC_* env, health, signals)."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import gc
import logging

from services.common.runtime import ConfigError, Health, port_number, positive_float, run_service, service_parser
from services.hermes.hub import HubLimits
from services.hermes.server import WEBSOCKETS_LOG, HermesConfig, HermesServer

__all__ = ["build_parser", "config_from_args", "main", "run"]


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("cic hermes", "Hermes: the edge traffic manager every vehicle's 5G link connects to")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=port_number, default=8080, help="TCP port (0: any free port; default 8080)")
    p.add_argument("--rate", type=positive_float, default=20.0, help="traffic updates per second (default 20)")
    p.add_argument(
        "--stale-ms",
        type=positive_float,
        default=500.0,
        help="a vehicle with no status for this long is sent as inactive (default 500)",
    )
    p.add_argument(
        "--relay",
        choices=("periodic", "immediate"),
        default="periodic",
        help="immediate: also forward each accepted status to its group at once",
    )
    p.add_argument(
        "--auth",
        default=None,
        metavar="FILE",
        help="YAML token file (roles vehicle/monitor/operator); without it Hermes runs open",
    )
    p.add_argument("--tls-cert", default=None, metavar="FILE", help="PEM certificate: serve wss:// and https://")
    p.add_argument("--tls-key", default=None, metavar="FILE", help="PEM private key for --tls-cert")
    p.add_argument(
        "--intersection",
        action="append",
        default=[],
        metavar="FILE",
        help="intersection YAML file for the monitor page (repeatable)",
    )
    p.add_argument("--log", default=None, metavar="FILE", help="JSON-lines event log (subscriptions, closes, control)")
    p.add_argument("--max-message-size", type=int, default=65536, help="largest incoming message in bytes")
    p.add_argument("--queue-size", type=int, default=64, help="updates queued per backed-up client")
    p.add_argument("--max-clients", type=int, default=10000, help="most connections at once")
    p.add_argument(
        "--subscribe-timeout",
        type=positive_float,
        default=3.0,
        help="s after the handshake by which a vehicle link must have subscribed (else 4400; default 3)",
    )
    p.add_argument(
        "--handshake-timeout",
        type=positive_float,
        default=10.0,
        help="s from the TCP connection to the end of the WebSocket handshake or HTTP request (default 10)",
    )
    p.add_argument(
        "--write-limit", type=int, default=64 * 1024, help="bytes buffered per client before its queue is used"
    )
    p.add_argument("--send-buffer", type=int, default=256 * 1024, help="SO_SNDBUF per client (0: kernel default)")
    p.add_argument(
        "--node-id-memory",
        type=int,
        default=HubLimits().node_id_memory,
        help="vehicles that left whose nodeId is kept for their return (default 10000)",
    )
    p.add_argument(
        "--nats",
        default="",
        metavar="URL[,URL...]",
        help="share intersection groups with other Hermes sites over these NATS servers (needs --site)",
    )
    p.add_argument("--site", default="", help="this site's name in the cluster (letters, digits, '-', '_')")
    p.add_argument(
        "--nats-replicas", type=int, default=1, help="replicas of the JetStream key-value buckets (default 1)"
    )
    return p


def config_from_args(args: argparse.Namespace) -> HermesConfig:
    return HermesConfig(
        host=args.host,
        port=args.port,
        rate=args.rate,
        stale_ms=args.stale_ms,
        relay=args.relay,
        auth_file=args.auth,
        tls_cert=args.tls_cert,
        tls_key=args.tls_key,
        intersections=tuple(args.intersection),
        log_file=args.log,
        max_message_size=args.max_message_size,
        queue_size=args.queue_size,
        max_clients=args.max_clients,
        subscribe_timeout=args.subscribe_timeout,
        handshake_timeout=args.handshake_timeout,
        write_limit=args.write_limit,
        send_buffer=args.send_buffer or None,
        limits=dataclasses.replace(HubLimits(), node_id_memory=max(0, args.node_id_memory)),
        nats=tuple(u.strip() for u in args.nats.split(",") if u.strip()),
        site=args.site,
        nats_replicas=max(1, args.nats_replicas),
    )


async def run(args: argparse.Namespace, stop: asyncio.Event, health: Health) -> int:
    if not args.verbose:
        WEBSOCKETS_LOG.setLevel(logging.WARNING)
    cfg = config_from_args(args)
    try:
        server = HermesServer(cfg)
        await server.start()
    except OSError as exc:
        raise ConfigError(f"cannot listen on {cfg.host}:{cfg.port}: {exc}") from exc
    # Everything loaded so far (modules, message classes) lives as long as the process: keep it out of the
    # collector's full passes, which otherwise walk it and show up as tick jitter.
    gc.freeze()
    try:
        health.counter_sources.append(lambda: dict(server.counters))
        health.set(True, f"serving {server.url}")
        if server.cluster is not None:
            site = cfg.site

            def status() -> tuple[bool, str]:
                info = server.cluster_info() or {}
                if info.get("cutOff"):
                    return False, f"site {site} cut off from NATS: its vehicles get inactive updates"
                if info.get("silent"):
                    return False, f"site {site}: no owner's updates for {', '.join(info['silent'][:5])}"
                return True, f"serving {server.url} as site {site} (owns {len(info.get('owned', []))} groups)"

            health.status_source = status
        await stop.wait()
    finally:
        await server.close()
    return 0


def main(argv: list[str]) -> int:
    return run_service(build_parser(), run, argv)
