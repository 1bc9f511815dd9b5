"""``cic vehicle-sim``: one simulated vehicle that feeds the device services the bytes real hardware would.

It runs the longitudinal plant of :mod:`services.vehicle_sim.plant` along the vehicle's path from the
intersection file, starting from the scenario's initial conditions, and

* serves NMEA 0183 (GGA, RMC, VTG, HDT; valid checksums; positions from the path geometry; fix time =
  simulated UTC) at ``--nmea-rate`` (10 Hz) as a TCP server (``--nmea-tcp-port``, like a receiver's
  Ethernet port) and/or to a UDP address (``--nmea-udp HOST:PORT``);
* writes the wheel-speed and dynamics frames of the DBC mapping at ``--can-rate`` (50 Hz; pedals and driver
  switches every 5th tick) on any python-can bus, and reads the actuation's command frames;
* takes faults on demand over a line-based control socket on 127.0.0.1 (``--control-port``, see
  :mod:`services.vehicle_sim.control`) or on a schedule (``--fault NAME[:ARG]@START[:END]``).

Time: the wall-clock rates stay as given; each wall second advances the simulation by ``--time-scale`` s.
``--start-delay`` waits before the vehicle starts (nothing is served meanwhile); simulated UTC starts at
the wall clock of that moment.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import socket
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.common.canbus.flags import add_can_args, can_config_from_args, mapping_from_args
from services.common.canbus.mapping import CanMapping, DecodeFailure, MappingError
from services.common.canbus.port import CanBusConfig, CanConfigError, CanPort
from services.common.runtime import ConfigError, Health, run_service, service_parser
from services.vehicle_sim.control import ControlError, ControlServer, parse_control
from services.vehicle_sim.plant import FaultWindow, SpeedProfile, VehicleModel, parse_fault_spec

if TYPE_CHECKING:
    import can

__all__ = ["NmeaTcpServer", "VehicleSim", "build_parser", "load_vehicle", "main", "run"]

log = logging.getLogger(__name__)

MAX_CLIENT_BUFFER = 64 * 1024  # bytes queued to a slow NMEA client before it is dropped


def load_vehicle(
    scenario: str | Path,
    whoami: str,
    *,
    intersection: str | Path | None = None,
    **model_kwargs: Any,
) -> VehicleModel:
    """The :class:`VehicleModel` of vehicle ``whoami`` in a scenario file (see scenarios/astazero.yaml)."""
    from services.common.geometry import Intersection, IntersectionError
    from services.common.scenario import Scenario, ScenarioError

    try:
        sc = Scenario.load(scenario)
    except (ScenarioError, IntersectionError) as exc:
        raise ConfigError(str(exc)) from exc
    spec = next((v for v in sc.vehicles if v.whoami == whoami), None)
    if spec is None:
        raise ConfigError(f"{scenario}: no vehicle {whoami!r} (vehicles: {', '.join(sc.names)})")
    inter = sc.intersection
    if intersection is not None:
        try:
            inter = Intersection.load(intersection)
        except IntersectionError as exc:
            raise ConfigError(str(exc)) from exc
    if spec.path not in inter.paths:
        raise ConfigError(f"{inter.source}: no path {spec.path!r} for vehicle {whoami}")
    return VehicleModel(
        whoami=spec.whoami,
        path=inter.path(spec.path),
        intersection=inter,
        p0=spec.p0,
        v0=spec.v0,
        tau=spec.tau,
        a_max=spec.a_max,
        b_max=spec.b_max,
        human=spec.human,
        speed_profile=SpeedProfile(spec.v0, spec.speed_profile),
        **model_kwargs,
    )


class NmeaTcpServer:
    """Serves the NMEA stream to every connected client, as a receiver's TCP port does."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        self.host, self.port = host, port
        self._server: asyncio.Server | None = None
        self._clients: set[asyncio.StreamWriter] = set()
        self.connects = 0
        self.slow_clients = 0

    async def start(self) -> None:
        try:
            self._server = await asyncio.start_server(self._client, self.host, self.port)
        except OSError as exc:
            raise ConfigError(f"cannot serve NMEA on TCP {self.host}:{self.port}: {exc}") from exc
        self.port = self._server.sockets[0].getsockname()[1]
        log.info("serving NMEA on TCP %s:%d", self.host, self.port)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connects += 1
        self._clients.add(writer)
        log.debug("NMEA client %s connected", writer.get_extra_info("peername"))
        try:
            while await reader.read(1024):  # receivers ignore what clients send; wait for EOF
                pass
        except (OSError, ConnectionError):
            pass
        finally:
            self._clients.discard(writer)
            writer.close()

    def send(self, data: bytes) -> None:
        for w in list(self._clients):
            if w.is_closing():
                self._clients.discard(w)
                continue
            if w.transport.get_write_buffer_size() > MAX_CLIENT_BUFFER:
                self.slow_clients += 1
                log.info("dropping slow NMEA client %s", w.get_extra_info("peername"))
                self._clients.discard(w)
                w.close()
                continue
            w.write(data)

    def drop_clients(self) -> None:
        for w in list(self._clients):
            w.close()
        self._clients.clear()

    @property
    def clients(self) -> int:
        return len(self._clients)

    async def close(self) -> None:
        self.drop_clients()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None


class VehicleSim:
    """One simulated vehicle as a component: ``await start()`` ... ``await close()``, or ``await run(stop)``."""

    def __init__(
        self,
        *,
        model: VehicleModel,
        nmea_tcp: tuple[str, int] | None = ("127.0.0.1", 0),
        nmea_udp: tuple[str, int] | None = None,
        can: CanBusConfig | str | None = None,
        mapping: CanMapping | str | Path | None = None,
        nmea_rate: float = 10.0,
        can_rate: float = 50.0,
        time_scale: float = 1.0,
        start_delay: float = 0.0,
        duration: float | None = None,
        control: tuple[str, int] | None = None,
        epoch_utc: float | None = None,
    ) -> None:
        if not nmea_rate > 0 or not can_rate > 0 or not time_scale > 0 or start_delay < 0:
            raise ConfigError("rates and time scale must be positive, the start delay >= 0")
        self.model = model
        self.nmea_rate, self.can_rate = nmea_rate, can_rate
        self.time_scale, self.start_delay, self.duration = time_scale, start_delay, duration
        self.epoch_utc_arg = epoch_utc
        self.epoch_utc = 0.0
        self.tcp = NmeaTcpServer(*nmea_tcp) if nmea_tcp is not None else None
        self.udp_target = nmea_udp
        self._udp: socket.socket | None = None
        self.udp_send_errors = 0
        self.mapping: CanMapping | None = None
        self.port: CanPort | None = None
        if can is not None:
            try:
                self.mapping = mapping if isinstance(mapping, CanMapping) else CanMapping.load(mapping)
            except MappingError as exc:
                raise ConfigError(str(exc)) from exc
            self.port = CanPort(CanBusConfig.parse(can), on_frame=self._on_frame, name=f"vehicle-sim {model.whoami}")
        self.control = ControlServer(self, *control) if control is not None else None
        self._tasks: list[asyncio.Task[None]] = []
        self._t0: float | None = None  # loop time when the vehicle started
        self._tick = 0
        self.started = asyncio.Event()
        self.finished = asyncio.Event()

    @classmethod
    def from_scenario(
        cls,
        scenario: str | Path,
        whoami: str,
        *,
        intersection: str | Path | None = None,
        faults: Sequence[str] = (),
        seed: int = 0,
        **kwargs: Any,
    ) -> VehicleSim:
        """``VehicleSim.from_scenario("scenarios/astazero.yaml", "XC90", can=CanBusConfig(...), time_scale=5)``."""
        model = load_vehicle(scenario, whoami, intersection=intersection, seed=seed, schedule=_schedule(faults))
        return cls(model=model, **kwargs)

    # -- time -------------------------------------------------------------------------------------------
    def sim_time(self) -> float:
        if self._t0 is None:
            return 0.0
        return (asyncio.get_running_loop().time() - self._t0) * self.time_scale

    def _advance(self) -> None:
        self.model.advance(self.sim_time(), time.monotonic())

    # -- CAN in ------------------------------------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        if self.mapping is None or self._t0 is None:
            return
        try:
            frame = self.mapping.decode_command(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
        except DecodeFailure:
            self.model.counters.decode_errors += 1
            return
        if frame is None:
            return
        self._advance()  # the previous command holds up to now
        self.model.command(frame, time.monotonic())

    # -- loops -----------------------------------------------------------------------------------------
    async def _every(self, rate: float, fn: Any) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / rate
        next_t = loop.time()
        while True:
            fn()
            next_t += period
            now = loop.time()
            if now > next_t:  # overrun: skip the missed ticks
                next_t = now + period - ((now - next_t) % period)
            await asyncio.sleep(max(0.0, next_t - loop.time()))

    def _nmea_tick(self) -> None:
        self._advance()
        lines = self.model.nmea_epoch(self.epoch_utc)
        if not lines:
            return
        data = b"".join(lines)
        if self.tcp is not None:
            self.tcp.send(data)
        if self._udp is not None and self.udp_target is not None:
            try:
                self._udp.sendto(data, self.udp_target)
            except OSError as exc:
                self.udp_send_errors += 1
                log.debug("NMEA UDP send failed: %s", exc)

    def _can_tick(self) -> None:
        self._advance()
        if self.port is None or self.mapping is None:
            self.model.counters.can_ticks += 1
            return
        for frame_id, data in self.model.can_frames(self.mapping, self._tick):
            self.port.send(frame_id, data)
        self._tick += 1

    async def _main(self) -> None:
        if self.start_delay > 0:
            log.info("%s: starting in %.1f s", self.model.whoami, self.start_delay)
            await asyncio.sleep(self.start_delay)
        loop = asyncio.get_running_loop()
        self._t0 = loop.time()
        self.epoch_utc = time.time() if self.epoch_utc_arg is None else self.epoch_utc_arg
        self.started.set()
        log.info(
            "%s: %s vehicle on path %s from p=%.1f m at %.2f m/s (time scale %g)",
            self.model.whoami,
            "human-driven" if self.model.human else "autonomous",
            self.model.path.name,
            self.model.p0,
            self.model.v0,
            self.time_scale,
        )
        tasks = [
            asyncio.create_task(self._every(self.nmea_rate, self._nmea_tick), name="nmea"),
            asyncio.create_task(self._every(self.can_rate, self._can_tick), name="can"),
        ]
        try:
            if self.duration:
                while self.sim_time() < self.duration:
                    await asyncio.sleep(0.05)
                self.finished.set()
            else:
                await asyncio.Event().wait()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    # -- faults ----------------------------------------------------------------------------------------
    def set_fault(self, name: str, on: bool, arg: str | None = None) -> None:
        self.model.set_fault(name, on, arg)
        log.info("%s: fault %s %s%s", self.model.whoami, name, "on" if on else "off", f" ({arg})" if arg else "")

    def apply_control(self, line: str) -> dict[str, Any]:
        """Run one control-socket command; returns the JSON-able reply."""
        try:
            cmd = parse_control(line)
        except ControlError as exc:
            return {"ok": False, "error": str(exc)}
        if cmd.verb == "status":
            return {"ok": True, **self.status()}
        try:
            self.set_fault(cmd.fault, cmd.on, cmd.arg)
        except ValueError as exc:
            return {"ok": False, "error": str(exc)}
        return {"ok": True, "faults": self.model.faults.as_dict()}

    def status(self) -> dict[str, Any]:
        self._advance()
        return {
            "whoami": self.model.whoami,
            "started": self._t0 is not None,
            **self.model.state(),
            "automated": self.model.automated,
            "faults": self.model.faults.as_dict(),
        }

    # -- lifecycle -------------------------------------------------------------------------------------
    async def start(self) -> VehicleSim:
        if self.tcp is not None:
            await self.tcp.start()
        if self.udp_target is not None:
            self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._udp.setblocking(False)
        if self.port is not None:
            try:
                await self.port.start()
            except CanConfigError as exc:
                await self.close()
                raise ConfigError(str(exc)) from exc
        if self.control is not None:
            await self.control.start()
        self._tasks.append(asyncio.create_task(self._main(), name=f"vehicle-sim {self.model.whoami}"))
        return self

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        if self.control is not None:
            await self.control.close()
        if self.tcp is not None:
            await self.tcp.close()
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        if self.port is not None:
            await self.port.close()

    async def run(self, stop: asyncio.Event) -> None:
        await self.start()
        try:
            stopper = asyncio.ensure_future(stop.wait())
            finished = asyncio.ensure_future(self.finished.wait())
            await asyncio.wait({stopper, finished}, return_when=asyncio.FIRST_COMPLETED)
            stopper.cancel()
            finished.cancel()
        finally:
            await self.close()

    @property
    def nmea_port(self) -> int | None:
        return None if self.tcp is None else self.tcp.port

    @property
    def control_port(self) -> int | None:
        return None if self.control is None else self.control.port

    @property
    def counters(self) -> dict[str, Any]:
        d: dict[str, Any] = dict(self.model.counters.as_dict())
        d.update({f"sim_damaged_{k}": v for k, v in self.model.corruptor.counts.items()})
        if self.tcp is not None:
            d.update(
                nmea_tcp_port=self.tcp.port,
                nmea_clients=self.tcp.clients,
                nmea_connects=self.tcp.connects,
                nmea_slow_clients=self.tcp.slow_clients,
            )
        d["nmea_udp_send_errors"] = self.udp_send_errors
        if self.control is not None:
            d["control_port"] = self.control.port
        if self.port is not None:
            d.update(self.port.counters.as_dict())
        d.update({f"state_{k}": round(v, 4) for k, v in self.model.state().items()})
        return d


def _host_port(text: str, flag: str) -> tuple[str, int]:
    host, sep, port_s = text.rpartition(":")
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"{flag}: expected HOST:PORT, got {text!r}") from None
    if not sep or not host or not 0 < port <= 65535:
        raise ConfigError(f"{flag}: expected HOST:PORT, got {text!r}")
    return host, port


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("cic vehicle-sim", "one simulated vehicle: NMEA receiver, CAN bus and longitudinal plant")
    p.add_argument("--scenario", required=True, help="scenario file (e.g. scenarios/astazero.yaml)")
    p.add_argument("--vehicle", required=True, help="whoami of the vehicle in the scenario (e.g. XC90)")
    p.add_argument("--intersection", default=None, help="intersection file (default: the scenario's)")
    g = p.add_argument_group("NMEA")
    g.add_argument("--nmea-tcp-port", type=int, default=None, help="serve NMEA on this TCP port (0: ephemeral)")
    g.add_argument("--nmea-host", default="127.0.0.1", help="address the NMEA TCP server binds (default 127.0.0.1)")
    g.add_argument("--nmea-udp", default=None, metavar="HOST:PORT", help="send NMEA datagrams to HOST:PORT")
    g.add_argument("--nmea-rate", type=float, default=10.0, help="NMEA epochs per second, 10..20 (default 10)")
    g.add_argument("--gnss-quality", type=int, default=4, help="GGA fix quality (default 4, RTK fixed)")
    g.add_argument("--no-hdt", action="store_true", help="no HDT (a single-antenna receiver)")
    g.add_argument("--with-gns", action="store_true", help="also send GNS")
    add_can_args(p, default_interface="virtual", default_channel="cic")
    p.add_argument("--can-rate", type=float, default=50.0, help="wheel-speed/dynamics frames per second, 50..100")
    p.add_argument("--no-can", action="store_true", help="no CAN bus at all")
    t = p.add_argument_group("time and faults")
    t.add_argument("--time-scale", type=float, default=1.0, help="simulated seconds per wall second (default 1)")
    t.add_argument("--start-delay", type=float, default=0.0, help="wall seconds before the vehicle starts")
    t.add_argument("--duration", type=float, default=0.0, help="simulated seconds to run (0: until stopped)")
    t.add_argument(
        "--control-port",
        type=int,
        default=None,
        help="fault-injection control socket on 127.0.0.1 (0: ephemeral; default: none)",
    )
    t.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="NAME[:ARG]@START[:END]",
        help="scheduled fault in simulated seconds, e.g. gnss-dropout:nofix@10:15 (repeatable)",
    )
    t.add_argument("--seed", type=int, default=0, help="seed of the NMEA corruption")
    return p


def _schedule(specs: Sequence[str]) -> list[FaultWindow]:
    out = []
    for s in specs:
        try:
            out.append(parse_fault_spec(s))
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
    return out


async def run(args: argparse.Namespace, stop: asyncio.Event, health: Health) -> int:
    if not 1.0 <= args.nmea_rate <= 50.0:
        raise ConfigError(f"--nmea-rate must be in 1..50 Hz, got {args.nmea_rate}")
    if not 1.0 <= args.can_rate <= 1000.0:
        raise ConfigError(f"--can-rate must be in 1..1000 Hz, got {args.can_rate}")
    if args.nmea_tcp_port is None and args.nmea_udp is None:
        log.warning("no --nmea-tcp-port and no --nmea-udp: no NMEA is served")
    model = load_vehicle(
        args.scenario,
        args.vehicle,
        intersection=args.intersection,
        gnss_quality=args.gnss_quality,
        with_hdt=not args.no_hdt,
        with_gns=args.with_gns,
        seed=args.seed,
        schedule=_schedule(args.fault),
    )
    sim = VehicleSim(
        model=model,
        nmea_tcp=None if args.nmea_tcp_port is None else (args.nmea_host, args.nmea_tcp_port),
        nmea_udp=None if args.nmea_udp is None else _host_port(args.nmea_udp, "--nmea-udp"),
        can=None if args.no_can else can_config_from_args(args),
        mapping=None if args.no_can else mapping_from_args(args),
        nmea_rate=args.nmea_rate,
        can_rate=args.can_rate,
        time_scale=args.time_scale,
        start_delay=args.start_delay,
        duration=args.duration or None,
        control=None if args.control_port is None else ("127.0.0.1", args.control_port),
    )
    health.counter_sources.append(lambda: sim.counters)

    def status() -> tuple[bool, str]:
        return True, f"{model.whoami} {'running' if sim.started.is_set() else 'waiting for the start'}"

    health.status_source = status
    await sim.run(stop)
    log.info("%s: finished at %s", model.whoami, json.dumps(model.state()))
    return 0


def main(argv: list[str]) -> int:
    return run_service(build_parser(), run, argv)
