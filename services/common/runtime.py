"""The runtime every microservice shares: OpenDLV-style flags, environment overrides, logging, signals, health.

A service is ``async def run(args, stop: asyncio.Event, health: Health) -> int``; its entry point is
``def main(argv) -> int: return run_service(parser, run, argv)``.  Only entry points read flags and the
environment; everything below them takes keyword arguments.

Flags:
- OpenDLV's ``--cid --id --freq --verbose`` plus ``--mcast-if`` and ``--ttl`` (:func:`add_od4_args`);
- both ``--key=value`` and ``--key value`` work, and ``--key_name`` is read as ``--key-name``
  (OpenDLV microservices use underscores);
- every flag can also come from the environment as ``CIC_<FLAG>`` (``--mcast-if`` → ``CIC_MCAST_IF``),
  which is how docker compose configures a service; a flag on the command line wins.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
import sys
import time
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import Any

from odvd.flags import normalise_flags
from services.common.health import check_health, default_health_file, health_main

__all__ = [
    "ENV_PREFIX",
    "Component",
    "ConfigError",
    "Health",
    "add_od4_args",
    "check_health",
    "configure_logging",
    "health_main",
    "parse_args",
    "loop_factory",
    "port_number",
    "positive_float",
    "run_service",
    "service_parser",
]

ENV_PREFIX = "CIC_"
log = logging.getLogger(__name__)


class ConfigError(ValueError):
    """A service's configuration (flags, environment, files) is invalid."""


EVENT_LOOPS = ("asyncio", "uvloop")
READY_POLL_S = 0.01  # how often Health.run looks at a starting service's status source
READY_TIMEOUT_S = 5.0  # and for how long, at most


def service_parser(prog: str, description: str, *, event_loop: str = "asyncio") -> argparse.ArgumentParser:
    """An argument parser with the logging, health and event-loop flags every service takes.

    ``event_loop`` is the service's own default; ``--event-loop`` overrides it.  Every service defaults to
    asyncio: uvloop saved Hermes 4 to 10 µs per status at 100 vehicles in bench_hermes, nothing at 500, and
    at 2000 its HTTP endpoints answered too late for the benchmark to read them (README, Hermes)."""
    p = argparse.ArgumentParser(prog=prog, description=description, allow_abbrev=False)
    p.set_defaults(_event_loop_default=event_loop)
    p.add_argument(
        "--event-loop",
        choices=EVENT_LOOPS,
        default=None,
        help=f"asyncio's own loop, or uvloop (libuv); default {event_loop}, or asyncio where an event loop "
        "policy is installed (the demo's clock warp)",
    )
    p.add_argument(
        "--verbose",
        nargs="?",
        type=int,
        const=1,
        default=0,
        help="more logging: --verbose (or --verbose=1) for debug detail",
    )
    p.add_argument("--log-format", choices=("text", "json"), default="text", help="log line format")
    p.add_argument("--health-file", default=None, help="health record file (default: one per service in the temp dir)")
    return p


def add_od4_args(p: argparse.ArgumentParser, *, freq: float | None = None, cid_required: bool = True) -> None:
    """OpenDLV's session flags: --cid, --id, --freq, plus --mcast-if and --ttl."""
    p.add_argument("--cid", type=_cid, required=cid_required, help="OD4 session id (1..254): group 225.0.0.CID")
    p.add_argument("--id", type=int, default=0, help="senderStamp of what this service sends")
    if freq is not None:
        p.add_argument("--freq", type=positive_float, default=freq, help=f"loop rate in Hz (default {freq})")
    p.add_argument(
        "--mcast-if", default=None, help="interface address for OD4 multicast; 127.0.0.1 keeps traffic on this host"
    )
    p.add_argument("--ttl", type=int, default=1, help="multicast TTL (libcluon leaves the kernel default, 1)")


def _cid(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"CID must be an integer, got {text!r}") from None
    if not 1 <= v <= 254:
        raise argparse.ArgumentTypeError(f"CID must be in 1..254, got {v}")
    return v


def positive_float(text: str) -> float:
    """argparse type: a number above zero."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {v}")
    return v


def port_number(text: str) -> int:
    """argparse type: a TCP/UDP port, 0..65535 (0: any free port)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port must be an integer, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 0..65535, got {v}")
    return v


def env_name(option: str) -> str:
    return ENV_PREFIX + option.lstrip("-").replace("-", "_").upper()


def parse_args(
    p: argparse.ArgumentParser, argv: Sequence[str] | None = None, *, environ: dict[str, str] | None = None
) -> argparse.Namespace:
    """Parse flags; ``CIC_<FLAG>`` environment variables give the values of flags not on the command line."""
    environ = dict(os.environ if environ is None else environ)
    for action in p._actions:
        long = [o for o in action.option_strings if o.startswith("--")]
        if not long or action.dest == "help":
            continue
        value = environ.get(env_name(long[0]))
        if value is None or value == "":
            continue
        if isinstance(action, argparse._StoreTrueAction):
            action.default = value.lower() in ("1", "true", "yes", "on")
        elif isinstance(action, argparse._AppendAction):
            action.default = [_convert(p, action, v) for v in value.split(",") if v]
        else:
            action.default = _convert(p, action, value)
        action.required = False
    return p.parse_args(normalise_flags(sys.argv[1:] if argv is None else argv))


def _convert(p: argparse.ArgumentParser, action: argparse.Action, value: str) -> Any:
    try:
        v = action.type(value) if callable(action.type) else value
    except (argparse.ArgumentTypeError, ValueError, TypeError) as exc:
        p.error(f"environment {env_name(action.option_strings[-1])}={value!r}: {exc}")
    if action.choices is not None and v not in action.choices:
        p.error(f"environment {env_name(action.option_strings[-1])}={value!r}: not one of {list(action.choices)}")
    return v


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        doc: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        extra = getattr(record, "fields", None)
        if isinstance(extra, dict):
            doc.update(extra)
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


def configure_logging(verbose: int = 0, fmt: str = "text") -> None:
    handler = logging.StreamHandler(sys.stderr)
    if fmt == "json":
        handler.setFormatter(_JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(logging.DEBUG if verbose else logging.INFO)


class Health:
    """A service's health record, written to a file about every second while the service's loop runs.

    ``cic health --file F`` (the docker HEALTHCHECK) reads it: healthy if it is fresh and ``ok`` is true.
    """

    def __init__(self, service: str, path: Path | None = None) -> None:
        self.service = service
        self.path = path or default_health_file(service)
        self.ok = True
        self.detail = "starting"
        self.counters: dict[str, Any] = {}
        self.counter_sources: list[Callable[[], dict[str, Any]]] = []
        #: if set, called before every write for (ok, detail): a service's own view of its health
        self.status_source: Callable[[], tuple[bool, str]] | None = None

    def set(self, ok: bool, detail: str = "") -> None:
        self.ok = ok
        self.detail = detail

    def write(self) -> None:
        if self.status_source is not None:
            try:
                self.ok, self.detail = self.status_source()
            except Exception as exc:  # a broken status source is itself a fault worth reporting
                self.ok, self.detail = False, f"health status source failed: {exc!r}"
        counters = dict(self.counters)
        for src in self.counter_sources:
            try:
                counters.update(src())
            except Exception:  # a broken counter source must not stop the health record
                log.debug("health counter source failed", exc_info=True)
        doc = {
            "service": self.service,
            "pid": os.getpid(),
            "ok": self.ok,
            "detail": self.detail,
            "ts": time.time(),
            "counters": counters,
        }
        tmp = self.path.with_name(self.path.name + f".{os.getpid()}.tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(doc, default=str))
            os.replace(tmp, self.path)
        except OSError as exc:
            log.debug("cannot write health file %s: %s", self.path, exc)

    def _source_ok(self) -> bool:
        """Whether the status source says ok now (False: no source yet, or a broken one; write reports it)."""
        if self.status_source is None:
            return False
        try:
            return bool(self.status_source()[0])
        except Exception:
            return False

    async def run(self, period: float = 1.0, *, ready_timeout: float = READY_TIMEOUT_S) -> None:
        """Write the record every ``period`` s; while the service starts (at most ``ready_timeout`` s), also
        the moment its status source first says ok, so that the record says ok when the service is, not up to
        a period later (the first record is written before the service is up)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + ready_timeout
        self.write()
        next_at = loop.time() + period
        while loop.time() < deadline:
            await asyncio.sleep(READY_POLL_S)
            ready = self._source_ok()
            if ready or loop.time() >= next_at:
                self.write()
                next_at = loop.time() + period
            if ready:
                break
        while True:
            await asyncio.sleep(max(0.0, next_at - loop.time()))
            self.write()
            next_at = loop.time() + period


class Component:
    """A service's programmatic part: ``async start()`` and ``async close()``; this adds ``run(stop)``
    (start, wait for ``stop``, close, even on error) and ``async with``."""

    async def start(self) -> Any:
        raise NotImplementedError

    async def close(self) -> None:
        raise NotImplementedError

    async def run(self, stop: asyncio.Event) -> None:
        await self.start()
        try:
            await stop.wait()
        finally:
            await self.close()

    async def __aenter__(self) -> Any:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


ServiceMain = Callable[[argparse.Namespace, asyncio.Event, Health], Awaitable[int | None]]


def run_service(
    p: argparse.ArgumentParser, main: ServiceMain, argv: Sequence[str] | None = None, *, service: str | None = None
) -> int:
    """Parse flags, set up logging and signals, and run ``main`` until it returns or SIGINT/SIGTERM arrives."""
    args = parse_args(p, argv)
    configure_logging(args.verbose, args.log_format)
    name = service or p.prog.replace("cic ", "")
    health = Health(name, Path(args.health_file) if args.health_file else None)

    async def runner() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        health_task = asyncio.create_task(health.run())
        svc_log = logging.getLogger(main.__module__)  # the service module's own logger (its __name__)
        svc_log.info("starting (event loop: %s)", "uvloop" if type(loop).__module__.startswith("uvloop") else "asyncio")
        try:
            rc = await main(args, stop, health)
        except ConfigError as exc:
            svc_log.error("configuration error: %s", exc)
            return 2
        finally:
            health_task.cancel()
            health.set(False, "stopped")
            health.write()
        svc_log.info("stopped")
        return int(rc or 0)

    try:
        factory = loop_factory(getattr(args, "event_loop", None), getattr(args, "_event_loop_default", "asyncio"))
    except ConfigError as exc:
        logging.getLogger(main.__module__).error("configuration error: %s", exc)
        return 2
    try:
        with asyncio.Runner(loop_factory=factory) as r:
            return r.run(runner())
    except KeyboardInterrupt:
        return 130


def loop_factory(choice: str | None, default: str = "asyncio") -> Callable[[], asyncio.AbstractEventLoop] | None:
    """The event loop a service runs on: ``choice`` (``--event-loop``), else ``default`` unless an event loop
    policy is installed (then that policy's loop: the demo's clock warp needs its own selector).  None means
    asyncio's policy, as ``asyncio.run`` does.  uvloop asked for and not installed is a ConfigError."""
    explicit = choice is not None
    if choice is None:
        custom = type(asyncio.get_event_loop_policy()) is not asyncio.DefaultEventLoopPolicy
        choice = "asyncio" if custom else default
    if choice == "asyncio":
        return None
    try:
        import uvloop
    except ImportError as exc:
        if not explicit:  # the service's default, where the package is missing: say so and go on
            log.warning("uvloop is not installed: running on asyncio's own loop")
            return None
        raise ConfigError("--event-loop uvloop: the uvloop package is not installed") from exc
    return uvloop.new_event_loop
