"""The deployed-code closed loop (``cic sim``'s default model): the services' own sans-I/O cores on a simulated
clock, with only the transports and the clocks replaced.

Per vehicle, as ``cic demo`` runs it (the same rates, senderStamps and settings):

* the simulated vehicle (:class:`~services.vehicle_sim.plant.VehicleModel`: plant with actuator lag, NMEA
  epochs at 10 Hz with fix-time stamps, CAN frames at 50 Hz through the DBC, command frames read back);
* gnss_proxy's NMEA decoder and can_proxy's DBC decoder;
* the controller core (virtual platoon, the consensus law, the safety supervisor) at 50 Hz;
* the actuation core (limits, rate limit, watchdog) at 50 Hz, its command frames back to the vehicle;
* comm_5g's core (status builder, sequence filter, replay, state RTT, clock offset) with one link;

and Hermes' hub, ticking at 20 Hz.  What replaces the transports:

* the vehicle LAN (OD4): a delivery after ``lan_ms``;
* NMEA (TCP) and CAN: a delivery after ``nmea_ms`` / ``can_ms``;
* the 5G link (WebSocket over TCP): one FIFO per direction, ``uplink_ms`` / ``downlink_ms`` plus jitter that
  never reorders; a lost segment is sent again after ``rto_ms`` and holds back what follows it (TCP's
  head-of-line blocking), so "loss" delays, it never drops; an outage holds everything until it ends;
* the clocks: a vehicle's clock is the true time plus its ``clock_offsets_ms`` (its services, and the fix
  times its simulated receiver writes, are on it); Hermes' clock is the true time.

Everything that decides is the services' code; every run is deterministic for its seed.
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from odvd import Envelope, TimeStamp, default_message_set
from services.actuation.core import ActuationCore, ActuationLimits
from services.can_proxy.core import CanDecoder, Publication
from services.comm_5g.config import Comm5GConfig
from services.comm_5g.core import Comm5GCore, Output
from services.common import lan as stamps
from services.common.canbus.mapping import CanMapping
from services.common.nmea import LineFramer
from services.common.scenario import Scenario, VehicleSpec
from services.controller.core import ControllerConfig, ControllerCore, StepResult
from services.controller.law import LawConfig
from services.controller.safety import Mode
from services.gnss_proxy.core import Heading, NmeaDecoder, Position, Speed
from services.hermes.hub import Client, Hub
from services.vehicle_sim.plant import SpeedProfile, VehicleModel
from tools.analysis.metrics import SimResult
from tools.analysis.recordings import order_from_ranks

__all__ = ["DeployedRun", "NetworkModel", "RunSpec", "fallback_outcome", "simulate_deployed"]

T0 = 1_800_000_000.0  # true time of the vehicles' start (s since the epoch)
CONTROLLER_HZ = 50.0
ACTUATION_HZ = 50.0
COMM_HZ = 20.0
NMEA_HZ = 10.0
CAN_HZ = 50.0
POLL_S = 0.025  # comm_5g's monitor loop
RECORD_HZ = 50.0
WARMUP_S = 1.0  # the services run this long before the vehicles start (the demo's start delay)
MS = default_message_set()
ID_NEIGHBOUR = MS.id_of("cic.NeighbourState")
ID_UPDATE = MS.id_of("cic.TrafficUpdate")
ID_LINK = MS.id_of("cic.LinkStatus")


@dataclass(frozen=True)
class NetworkModel:
    """The transports of one run (ms)."""

    uplink_ms: float = 0.0  # vehicle -> Hermes, one way
    downlink_ms: float = 0.0  # Hermes -> vehicle, one way
    jitter_ms: float = 0.0  # uniform +- on each direction's delay (never reorders: TCP)
    loss: float = 0.0  # probability that a segment is lost and sent again after rto_ms
    rto_ms: float = 200.0  # TCP's retransmission timeout (Linux's minimum)
    lan_ms: float = 0.2  # OD4 multicast on the vehicle LAN
    nmea_ms: float = 2.0  # the receiver's NMEA over TCP to gnss_proxy
    can_ms: float = 0.3  # a CAN frame on the bus

    def __post_init__(self) -> None:
        for name in ("uplink_ms", "downlink_ms", "jitter_ms", "rto_ms", "lan_ms", "nmea_ms", "can_ms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        if not 0 <= self.loss < 1:
            raise ValueError(f"loss must be in [0, 1), got {self.loss}")

    @classmethod
    def state_rtt(cls, rtt_ms: float, **kw: Any) -> NetworkModel:
        """A symmetric link whose network round trip is ``rtt_ms`` (the paper's 70 ms: 35 + 35)."""
        return cls(uplink_ms=rtt_ms / 2, downlink_ms=rtt_ms / 2, **kw)


@dataclass(frozen=True)
class RunSpec:
    """One run: the scenario's vehicles with these starts, this network, these clocks and faults."""

    p0: tuple[float, ...] | None = None  # per vehicle (None: the scenario's)
    v0: tuple[float, ...] | None = None
    network: NetworkModel = field(default_factory=NetworkModel)
    clock_offsets_ms: tuple[float, ...] | None = None  # per vehicle (None: all 0)
    hermes_phase_s: float | None = None  # Hermes' tick phase in [0, 1/rate) (None: random)
    outage: tuple[float, float] | None = None  # (start s, duration s) of a 5G outage of every vehicle
    human_profiles: dict[str, tuple[tuple[float, float], ...]] | None = None  # whoami -> speed profile
    duration_s: float | None = None  # most scenario seconds (None: the scenario's)
    seed: int = 0


@dataclass
class VehicleTrace:
    modes: list[tuple[float, int]] = field(default_factory=list)  # (t, mode) at each change
    reasons: list[str] = field(default_factory=list)
    rank_t: list[float] = field(default_factory=list)  # (t, platoon rank) at each change
    rank: list[int] = field(default_factory=list)
    rtt_ms: list[float] = field(default_factory=list)
    updates: int = 0
    clock_offset_ms: float = math.nan
    clock_error_ms: float = math.nan  # estimated offset minus the true one


@dataclass
class DeployedRun:
    result: SimResult
    traces: dict[str, VehicleTrace]
    counters: dict[str, dict[str, Any]]
    sim_s: float


# --- the event loop -----------------------------------------------------------------------------------
class _Loop:
    def __init__(self) -> None:
        self.t = -WARMUP_S
        self._q: list[tuple[float, int, Callable[..., object], tuple[Any, ...]]] = []
        self._seq = itertools.count()

    def at(self, t: float, fn: Callable[..., object], *args: Any) -> None:
        heapq.heappush(self._q, (t, next(self._seq), fn, args))

    def every(self, period: float, phase: float, fn: Callable[[], object]) -> None:
        def tick() -> None:
            fn()
            self.at(self.t + period, tick)

        self.at(self.t + phase, tick)

    def run_until(self, t_end: float, stop: Callable[[], bool]) -> None:
        q = self._q
        pop = heapq.heappop
        while q:
            t, _, fn, args = q[0]
            if t > t_end:
                break
            pop(q)
            self.t = t
            fn(*args)
            if stop():
                break


class _Pipe:
    """One direction of a TCP connection: in order, delayed, lossy by retransmission, cut by outages."""

    def __init__(
        self,
        loop: _Loop,
        delay_s: float,
        jitter_s: float,
        loss: float,
        rto_s: float,
        rng: random.Random,
        outage: tuple[float, float] | None,
    ) -> None:
        self.loop, self.delay, self.jitter, self.loss, self.rto, self.rng = loop, delay_s, jitter_s, loss, rto_s, rng
        self.outage = outage
        self.last = -math.inf

    def send(self, deliver: Callable[..., object], *args: Any) -> None:
        t = self.loop.t
        d = self.delay + (self.rng.uniform(-self.jitter, self.jitter) if self.jitter else 0.0)
        while self.loss and self.rng.random() < self.loss:
            d += self.rto  # lost: sent again one retransmission timeout later
        arrive = t + max(0.0, d)
        if self.outage is not None:
            o0, length = self.outage
            o1 = o0 + length
            if o0 <= arrive and t < o1:  # in flight during the outage: held until the link is back
                arrive = max(arrive, o1 + max(0.0, self.delay))
        arrive = max(arrive, self.last)  # TCP delivers in order
        self.last = arrive
        self.loop.at(arrive, deliver, *args)


class _Transport:
    """Hermes' Transport: what the hub sends a vehicle link goes down that link's pipe."""

    def __init__(self) -> None:
        self.links: dict[int, Callable[[bytes | str], None]] = {}  # id(Client) -> deliver

    def fanout(self, clients: Sequence[Client], message: bytes | str) -> None:
        for c in clients:
            send = self.links.get(id(c))
            if send is not None:
                send(message)

    def close(self, client: Client, code: int, reason: str) -> None:  # pragma: no cover - not in a healthy run
        self.links.pop(id(client), None)


# --- one vehicle -------------------------------------------------------------------------------------
class _Vehicle:
    def __init__(
        self, sim: _Sim, i: int, vs: VehicleSpec, p0: float, v0: float, offset_s: float, profile: SpeedProfile | None
    ) -> None:
        self.sim = sim
        self.spec = vs
        self.i = i
        self.whoami = vs.whoami
        self.offset = offset_s
        sc = sim.scenario
        inter = sc.intersection
        loop = sim.loop
        rng = sim.rng
        self.human = vs.human
        self.model = VehicleModel(
            vs.whoami,
            inter.path(vs.path),
            inter,
            p0,
            v0,
            tau=vs.tau,
            a_max=vs.a_max,
            b_max=vs.b_max,
            human=vs.human,
            speed_profile=profile,
            seed=sim.spec.seed + i,
        )
        self.mapping = sim.mapping
        self.framer = LineFramer()
        self.nmea = NmeaDecoder()
        self.can = CanDecoder(self.mapping, sender_id=stamps.CAN)
        self.actuation = ActuationCore(ActuationLimits(), dry_run=vs.human, start_time=loop.t)
        ccfg = ControllerConfig(
            whoami=vs.whoami,
            length=vs.length,
            automation="human" if vs.human else "autonomous",
            path=vs.path,
            law=sim.law,
            a_max=vs.a_max,
            b_max=vs.b_max,
            r_cz=sc.r_cz,
        )
        self.controller = ControllerCore(ccfg, inter)
        ccomm = Comm5GConfig(
            cid=1,
            sender_stamp=stamps.COMM_5G,
            hermes_urls=("ws://hermes/v1/vehicles",),
            whoami=vs.whoami,
            vehicle_type=vs.type if vs.type in ("car", "truck", "bus") else "car",
            automation=vs.automation,
            length=vs.length,
            intersection=inter,
            gnss_id=stamps.GNSS,
            controller_id=stamps.CONTROLLER,
            path_name=vs.path,
        )
        self.comm = Comm5GCore(ccomm, message_set=MS, link_session=1000 + i, rng_backoff=random.Random(rng.random()))
        self.trace = VehicleTrace()
        self.can_tick = 0
        self.counter = 0
        self.moving = False
        self.client: Client | None = None
        net = sim.spec.network
        out = sim.spec.outage
        self.up = _Pipe(loop, net.uplink_ms / 1e3, net.jitter_ms / 1e3, net.loss, net.rto_ms / 1e3, rng, out)
        self.down = _Pipe(loop, net.downlink_ms / 1e3, net.jitter_ms / 1e3, net.loss, net.rto_ms / 1e3, rng, out)
        self.lan_s = net.lan_ms / 1e3
        self.last_mode = -1

    # clocks ---------------------------------------------------------------------------------------
    def wall(self) -> float:
        """This vehicle's wall clock (s since the epoch)."""
        return T0 + self.sim.loop.t + self.offset

    def mono(self) -> float:
        return self.sim.loop.t

    def wall_ts(self) -> TimeStamp:
        return TimeStamp.from_float(self.wall())

    # the LAN -------------------------------------------------------------------------------------------
    def lan(self, fn: Callable[..., object], *args: Any) -> None:
        self.sim.loop.at(self.sim.loop.t + self.lan_s, fn, *args)

    def start(self) -> None:
        loop, rng = self.sim.loop, self.sim.rng
        loop.every(1 / CONTROLLER_HZ, rng.uniform(0, 1 / CONTROLLER_HZ), self.controller_tick)
        loop.every(1 / ACTUATION_HZ, rng.uniform(0, 1 / ACTUATION_HZ), self.actuation_tick)
        loop.every(1 / COMM_HZ, rng.uniform(0, 1 / COMM_HZ), self.comm_tick)
        loop.every(POLL_S, rng.uniform(0, POLL_S), self.comm_poll)
        self._carry_out(self.comm.start(self.mono(), self.wall_ts()))
        self.connect()
        # the simulated vehicle starts at t = 0 (its receiver and its CAN then send)
        loop.at(0.0, self.vehicle_start)

    def vehicle_start(self) -> None:
        loop, rng = self.sim.loop, self.sim.rng
        self.moving = True
        self.t_start = loop.t
        self.epoch_utc = self.wall()  # the receiver's time of the start, on this vehicle's clock
        loop.every(1 / NMEA_HZ, rng.uniform(0, 1 / NMEA_HZ), self.nmea_tick)
        loop.every(1 / CAN_HZ, rng.uniform(0, 1 / CAN_HZ), self.can_tick_fn)

    def advance(self) -> None:
        if self.moving:
            self.model.advance(self.sim.loop.t - self.t_start, self.mono())

    # the simulated vehicle ------------------------------------------------------------------------------
    def nmea_tick(self) -> None:
        self.advance()
        data = b"".join(self.model.nmea_epoch(self.epoch_utc))
        if data:
            self.sim.loop.at(self.sim.loop.t + self.sim.spec.network.nmea_ms / 1e3, self.gnss_in, data)

    def can_tick_fn(self) -> None:
        self.advance()
        frames = self.model.can_frames(self.mapping, self.can_tick)
        self.can_tick += 1
        if frames:
            self.sim.loop.at(self.sim.loop.t + self.sim.spec.network.can_ms / 1e3, self.can_in, frames)

    # gnss_proxy --------------------------------------------------------------------------------------------
    def gnss_in(self, data: bytes) -> None:
        now = self.wall()
        readings = [r for line in self.framer.feed(data) for r in self.nmea.feed(line, now)]
        if readings:  # one OD4 packet each, all sent at once: they arrive together
            self.lan(self.gnss_readings, readings)

    def gnss_readings(self, readings: list[Position | Heading | Speed]) -> None:
        now, mono = self.wall(), self.mono()
        c, m = self.controller, self.comm
        for r in readings:
            if isinstance(r, Position):
                c.on_wgs84(r.lat, r.lon, r.time, now)
                m.on_position(stamps.GNSS, r.lat, r.lon, int(round(r.time * 1e6)), mono)
            elif isinstance(r, Heading):
                c.on_heading(r.heading, r.time, now)
                m.on_heading(stamps.GNSS, r.heading, mono)
            else:
                c.on_speed("gnss", r.speed, r.time, now)
                m.on_speed(stamps.GNSS, r.speed, mono)

    # can_proxy and the actuation's CAN input -------------------------------------------------------------
    def can_in(self, frames: list[tuple[int, bytes]]) -> None:
        t_sample = self.wall()
        pubs = [p for frame_id, data in frames for p in self.can.frame(frame_id, data, t=t_sample)]
        if pubs:  # one OD4 packet each, all sent at once: they arrive together
            self.lan(self.can_readings, pubs)
        for frame_id, data in frames:  # actuation reads the same bus
            got = self.mapping.decode_driver(frame_id, data)
            if got is not None and got != (None, None):
                self.actuation.driver(override=got[0], enable=got[1], t=self.mono())

    def can_readings(self, pubs: list[Publication]) -> None:
        now, mono = self.wall(), self.mono()
        for p in pubs:
            if p.message == "opendlv.proxy.GroundSpeedReading":
                v = float(p.fields["groundSpeed"])
                self.controller.on_speed("can", v, p.sample, now)
                self.comm.on_speed(stamps.CAN, v, mono)
            elif p.message == "opendlv.proxy.AccelerationReading":
                a = float(p.fields["accelerationX"])
                self.controller.on_acceleration(a, p.sample, now)
                self.comm.on_acceleration(stamps.CAN, a, mono)

    # the controller ----------------------------------------------------------------------------------------
    def controller_tick(self) -> None:
        res: StepResult = self.controller.step(self.wall())
        tr = self.trace
        if res.mode != self.last_mode:
            self.last_mode = int(res.mode)
            tr.modes.append((self.sim.loop.t, int(res.mode)))
            tr.reasons.append(res.reason)
        if not tr.rank or res.rank != tr.rank[-1]:
            tr.rank_t.append(self.sim.loop.t)
            tr.rank.append(res.rank)
        if res.request:
            self.lan(self.actuation_request, res.u)
        if math.isfinite(res.p):
            self.lan(self.controller_state, int(res.mode), self.controller.path_name or "")

    def controller_state(self, mode: int, path: str) -> None:
        self.comm.on_controller(stamps.CONTROLLER, mode, path, self.mono())

    def actuation_request(self, u: float) -> None:
        if u >= 0:
            self.actuation.request(u, self.mono())
        else:
            self.actuation.request_deceleration(-u, self.mono())

    # actuation -----------------------------------------------------------------------------------------------
    def actuation_tick(self) -> None:
        out = self.actuation.step(self.mono())
        frame_id, data = self.mapping.encode_command(
            out.commanded, enable=out.enable, mode=int(out.mode), counter=self.counter
        )
        self.counter += 1
        if out.send:
            self.sim.loop.at(self.sim.loop.t + self.sim.spec.network.can_ms / 1e3, self.command_in, frame_id, data)

    def command_in(self, frame_id: int, data: bytes) -> None:
        frame = self.mapping.decode_command(frame_id, data)
        if frame is not None and self.moving:
            self.advance()  # the previous command holds up to now
            self.model.command(frame, self.mono())

    # comm_5g ------------------------------------------------------------------------------------------------
    def connect(self) -> None:
        """Link 0 to Hermes: the WebSocket is open (the handshake is not modelled), Subscribe goes up."""
        comm, hub = self.comm, self.sim.hub
        comm.link_connecting(0, self.mono())
        client = Client("vehicle", peer=self.whoami)
        self.client = client
        hub.connect(client)
        self.sim.transport.links[id(client)] = self.to_vehicle
        self.up.send(hub.on_message, client, comm.link_open(0, self.mono()))

    def to_vehicle(self, message: bytes | str) -> None:
        self.down.send(self.from_hermes, message)

    def comm_tick(self) -> None:
        got = self.comm.tick(self.mono(), int(round(self.wall() * 1e6)))
        if got is not None and self.client is not None:
            self.up.send(self.sim.hub.on_message, self.client, got[0])

    def comm_poll(self) -> None:
        self._carry_out(self.comm.poll(self.mono(), self.wall_ts()))

    def from_hermes(self, message: bytes | str) -> None:
        out = self.comm.on_message(0, message, self.mono(), self.wall_ts())
        self._carry_out(out)

    def _carry_out(self, out: Output) -> None:
        if out.lan:
            self.lan(self.lan_in, out.lan)

    def lan_in(self, envelopes: Sequence[Envelope]) -> None:
        """What comm_5g put on the LAN (sent at once, so arriving together), as the controller's OD4
        callbacks take it."""
        now = self.wall()
        c = self.controller
        for env in envelopes:
            msg = MS.unpack(env)
            dt = env.data_type
            if dt == ID_NEIGHBOUR:
                c.on_neighbour(msg, env.sender_stamp, None if env.sample.is_zero() else env.sample.to_float(), now)
            elif dt == ID_UPDATE:
                c.on_traffic_update(msg, now)
                self.trace.updates += 1
            elif dt == ID_LINK:
                c.on_link_message(msg, now)


class _Sim:
    def __init__(self, scenario: Scenario, spec: RunSpec, law: LawConfig) -> None:
        self.scenario = scenario
        self.spec = spec
        self.law = law
        self.rng = random.Random(spec.seed)
        self.loop = _Loop()
        self.mapping = _mapping()
        self.transport = _Transport()
        rate = 20.0
        self.hub = Hub(
            self.transport,
            rate=rate,
            mono=lambda: self.loop.t,
            wall_us=lambda: int(round((T0 + self.loop.t) * 1e6)),
            server_epoch=int(T0 * 1e6),
            groups=[scenario.intersection.name],
        )
        n = len(scenario.vehicles)
        p0 = spec.p0 or tuple(v.p0 for v in scenario.vehicles)
        v0 = spec.v0 or tuple(v.v0 for v in scenario.vehicles)
        offs = spec.clock_offsets_ms or (0.0,) * n
        if len(p0) != n or len(v0) != n or len(offs) != n:
            raise ValueError(f"p0, v0 and clock offsets need one value per vehicle ({n})")
        self.vehicles: list[_Vehicle] = []
        for i, vs in enumerate(scenario.vehicles):
            prof_pts = (spec.human_profiles or {}).get(vs.whoami) or vs.speed_profile
            profile = SpeedProfile(v0[i], prof_pts) if prof_pts else None
            self.vehicles.append(_Vehicle(self, i, vs, p0[i], v0[i], offs[i] / 1e3, profile))
        phase = spec.hermes_phase_s if spec.hermes_phase_s is not None else self.rng.uniform(0, 1 / rate)
        self.loop.every(1 / rate, phase % (1 / rate), self.hub.tick)
        for v in self.vehicles:
            v.start()


_MAPPING: CanMapping | None = None


def _mapping() -> CanMapping:
    global _MAPPING
    if _MAPPING is None:
        _MAPPING = CanMapping.load()
    return _MAPPING


def simulate_deployed(
    scenario: Scenario,
    spec: RunSpec | None = None,
    *,
    law: LawConfig | None = None,
    record_hz: float = RECORD_HZ,
    margin_s: float = 1.0,
) -> DeployedRun:
    """One run of the deployed code (see the module doc); stops ``margin_s`` after the last vehicle crossed."""
    spec = spec or RunSpec()
    law_cfg = law or LawConfig.from_mapping(scenario.law, source=scenario.source)
    sim = _Sim(scenario, spec, law_cfg)
    loop = sim.loop
    duration = spec.duration_s if spec.duration_s is not None else scenario.duration_s
    vehicles = sim.vehicles
    n = len(vehicles)
    exits = [float(scenario.intersection.path(v.spec.path).ca_exit) + v.spec.length for v in vehicles]
    rows: list[list[float]] = []
    times: list[float] = []
    crossed_at: list[float | None] = [None]

    def record() -> None:
        if loop.t < 0:
            return
        row = []
        for v in vehicles:
            v.advance()
            pl = v.model.plant
            row += [pl.p, pl.v, pl.a, v.model.u]
        rows.append(row)
        times.append(loop.t)
        if crossed_at[0] is None and all(v.model.plant.p > x for v, x in zip(vehicles, exits, strict=True)):
            crossed_at[0] = loop.t

    loop.every(1 / record_hz, WARMUP_S % (1 / record_hz), record)
    loop.run_until(duration, lambda: crossed_at[0] is not None and loop.t >= crossed_at[0] + margin_s)
    arr = np.asarray(rows, dtype=np.float64).reshape(len(rows), n, 4)
    p = arr[:, None, :, 0]
    # the order the controllers agreed on (from their starts if they never all had a rank)
    order = order_from_ranks([(v.trace.rank_t, v.trace.rank) for v in vehicles]) or _platoon_order(
        scenario, [v.model.p0 for v in vehicles]
    )
    res = SimResult(
        t=np.asarray(times) - times[0],
        p=p,
        v=arr[:, None, :, 1],
        a=arr[:, None, :, 2],
        u=arr[:, None, :, 3],
        order=np.asarray([order], dtype=np.intp),
        names=[v.whoami for v in vehicles],
        length=np.array([v.spec.length for v in vehicles]),
        human=np.array([v.human for v in vehicles]),
        ca_entry=np.array([float(scenario.intersection.path(v.spec.path).ca_entry) for v in vehicles]),
        ca_exit=np.array([float(scenario.intersection.path(v.spec.path).ca_exit) for v in vehicles]),
        p0=p[:1, 0],
        v0=arr[:1, :, 1],
        law=law_cfg,
    )
    traces = {}
    for v in vehicles:
        tr = v.trace
        tr.rtt_ms = [s.rtt * 1e3 for s in v.comm.rtt.samples()]
        est = v.comm.clock.estimate(loop.t)
        if est.ok:
            tr.clock_offset_ms = est.offset_us / 1e3
            tr.clock_error_ms = est.offset_us / 1e3 + v.offset * 1e3  # true offset: Hermes - vehicle = -offset
        traces[v.whoami] = tr
    counters = {
        v.whoami: {**v.controller.counters, **{f"comm_{k}": x for k, x in v.comm.counters(loop.t).items()}}
        for v in vehicles
    }
    counters["hermes"] = dict(sim.hub.counters)
    return DeployedRun(res, traces, counters, loop.t)


def _platoon_order(scenario: Scenario, p0: Sequence[float]) -> list[int]:
    from services.controller.platoon import MemberInfo, virtual_platoon_order

    infos = [
        MemberInfo(v.whoami, float(p), v.length, float(scenario.intersection.path(v.path).ca_exit))
        for v, p in zip(scenario.vehicles, p0, strict=True)
    ]
    idx = {v.whoami: i for i, v in enumerate(scenario.vehicles)}
    return [idx[w] for w in virtual_platoon_order(infos)]


def fallback_outcome(run: DeployedRun) -> str:
    """What the fallback did in a run, once the platoon had formed (the fallback while the services come up,
    before the first cooperative step, is not counted): "none", "recovered" (back to cooperative),
    "continued" (it could not stop before the conflict area and crossed) or "stopped" (it stayed stopped)."""
    worst = "none"
    for tr in run.traces.values():
        modes = [m for _, m in tr.modes]
        if Mode.COOPERATIVE not in modes:
            continue
        after = modes[modes.index(Mode.COOPERATIVE) :]
        if Mode.FALLBACK_CONTINUE in after:
            return "continued"
        if Mode.FALLBACK in after:
            i = after.index(Mode.FALLBACK)
            worst = "recovered" if Mode.COOPERATIVE in after[i:] else "stopped"
    return worst
