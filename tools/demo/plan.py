"""The plan of a ``cic demo`` run: each vehicle's CID, ports and emulated 5G link, and the command line of
every child process it starts.  Pure: nothing here starts a process or opens a socket (the NMEA ports are
only chosen free).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.common import lan
from tools.net import free_port
from tools.opendlv import PROGRAM as OPENDLV_GNSS

__all__ = [
    "CAN_GROUP",
    "OPENDLV_GNSS",
    "DemoPlan",
    "LinkShape",
    "SitePlan",
    "VehiclePlan",
    "child_commands",
    "hermes_command",
    "law_flags",
    "nats_command",
    "plan_demo",
]

CAN_GROUP = "239.74.163.2"
CAN_PORT_BASE = 43100  # + CID: each vehicle its own CAN bus
SIM_START_DELAY_S = 3.0  # real seconds from the simulators' release to the vehicles' start (gnss_proxy connects)
MAX_SITES = 8


@dataclass(frozen=True)
class SitePlan:
    """One Hermes site of a ``--sites N`` demo: its name in the cluster, its port on 127.0.0.1 (0: any) and
    the vehicles attached to it."""

    name: str
    port: int
    whoamis: tuple[str, ...]


@dataclass(frozen=True)
class LinkShape:
    """The emulated 5G link of every vehicle (scenario ms)."""

    uplink_ms: float = 0.0
    downlink_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    rto_ms: float = 200.0

    def __post_init__(self) -> None:
        for name in ("uplink_ms", "downlink_ms", "jitter_ms"):
            v = getattr(self, name)
            if not (v == v and 0.0 <= v <= 10_000.0):
                raise ValueError(f"--{name.replace('_', '-')} must be in 0..10000, got {v}")
        if not 0.0 <= self.loss < 1.0 or not 0.0 < self.rto_ms <= 10_000.0:
            raise ValueError(f"--loss must be in [0, 1) and --rto-ms in (0, 10000], got {self.loss}, {self.rto_ms}")

    @property
    def emulated(self) -> bool:
        return bool(self.uplink_ms or self.downlink_ms or self.jitter_ms or self.loss)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> LinkShape:
        half = (args.delay_ms or 0.0) / 2.0
        return cls(
            uplink_ms=half if args.uplink_delay_ms is None else args.uplink_delay_ms,
            downlink_ms=half if args.downlink_delay_ms is None else args.downlink_delay_ms,
            jitter_ms=args.jitter_ms,
            loss=args.loss,
            rto_ms=args.rto_ms,
        )


@dataclass
class VehiclePlan:
    whoami: str
    cid: int
    vehicle_type: str
    automation: str
    length: float
    path: str
    can_port: int
    nmea_port: int

    @property
    def human(self) -> bool:
        return self.automation == "human"


@dataclass
class DemoPlan:
    scenario_file: Path
    intersection_file: Path
    out: Path
    vehicles: list[VehiclePlan]
    time_scale: float
    hermes_port: int
    law_flags: tuple[str, ...] = ()
    link: LinkShape = LinkShape()
    #: the real OpenDLV GNSS proxy (opendlv-device-gps-nmea) in place of ``cic gnss-proxy``, if set
    gnss_binary: Path | None = None
    #: with more than one, every site its own ``cic hermes --nats --site``, all on one nats-server
    sites: tuple[SitePlan, ...] = ()
    nats_port: int = 0

    @property
    def multi_site(self) -> bool:
        return len(self.sites) > 1

    @property
    def nats_url(self) -> str:
        return f"nats://127.0.0.1:{self.nats_port}"

    def site_of(self, whoami: str) -> SitePlan:
        return next(s for s in self.sites if whoami in s.whoamis)

    def hermes_log(self, site: SitePlan | None = None) -> Path:
        return self.out / ("hermes.log" if site is None or not self.multi_site else f"hermes-{site.name}.log")

    @property
    def gnss(self) -> str:
        return "cic gnss-proxy" if self.gnss_binary is None else OPENDLV_GNSS

    def health_file(self, name: str) -> Path:
        return self.out / "health" / f"{name}.json"

    def rec_file(self, v: VehiclePlan) -> Path:
        return self.out / f"{v.whoami}.rec"


def _intersection_file(scenario_file: Path) -> Path:
    import yaml

    with open(scenario_file, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    ref = doc.get("intersection") if isinstance(doc, dict) else None
    if not isinstance(ref, str):
        raise ValueError(f"{scenario_file}: the demo needs 'intersection' to name a file")
    return (scenario_file.parent / ref).resolve()


_FLAG_OF_LAW_KEY = {"j_max": "jerk-max"}  # LawConfig fields whose cic controller flag has another name


def law_flags(overrides: Mapping[str, Any]) -> tuple[str, ...]:
    """``cic controller`` flags of law overrides (``{"eps_p": 1.0}`` -> ``--eps-p 1``)."""
    out: list[str] = []
    for key, value in overrides.items():
        flag = "--" + _FLAG_OF_LAW_KEY.get(key, key.replace("_", "-"))
        if isinstance(value, bool):
            out.append(flag if value else "--no-" + flag[2:])
        else:
            out += [flag, f"{value:g}" if isinstance(value, float) else str(value)]
    return tuple(out)


def plan_demo(
    scenario: Any,
    scenario_file: Path,
    out: Path,
    *,
    cid_base: int,
    time_scale: float,
    port: int,
    law_overrides: dict[str, Any] | None = None,
    link: LinkShape | None = None,
    gnss_binary: Path | None = None,
    sites: int = 1,
) -> DemoPlan:
    """``sites``: the number of Hermes sites; vehicle k is attached to site k mod ``sites`` (``e1``, ``e2``, ...),
    the first site on ``port``, the others on any free port."""
    if not 1 <= sites <= MAX_SITES:
        raise ValueError(f"--sites must be in 1..{MAX_SITES}, got {sites}")
    vehicles = []
    for i, vs in enumerate(scenario.vehicles):
        cid = cid_base + i
        if not 1 <= cid <= 254:
            raise ValueError(f"--cid-base {cid_base}: CID {cid} of {vs.whoami} is outside 1..254")
        vtype = vs.type if vs.type in ("car", "truck", "bus", "emergency") else "car"
        vehicles.append(
            VehiclePlan(vs.whoami, cid, vtype, vs.automation, vs.length, vs.path, CAN_PORT_BASE + cid, free_port())
        )
    inter = _intersection_file(scenario_file)
    flags = law_flags(law_overrides or {})
    if gnss_binary is not None and time_scale != 1.0:
        raise ValueError(f"{OPENDLV_GNSS} runs on the real clock: the demo with it needs --time-scale 1")
    site_plans: tuple[SitePlan, ...] = ()
    if sites > 1:
        site_plans = tuple(
            SitePlan(f"e{k + 1}", port if k == 0 else 0, tuple(v.whoami for v in vehicles[k::sites]))
            for k in range(sites)
        )
    return DemoPlan(
        scenario_file.resolve(),
        inter,
        out.resolve(),
        vehicles,
        time_scale,
        port,
        flags,
        link or LinkShape(),
        gnss_binary,
        site_plans,
        free_port() if site_plans else 0,
    )


def hermes_command(plan: DemoPlan, log_file: Path, health_file: Path, *, site: SitePlan | None = None) -> list[str]:
    """The ``cic hermes`` argv of a demo: on 127.0.0.1 at the plan's port, with its intersection for the
    monitor page; with ``site``, that site of the cluster on the plan's nats-server, at the site's port."""
    argv = [
        "hermes",
        "--host",
        "127.0.0.1",
        "--port",
        str(plan.hermes_port if site is None else site.port),
        "--intersection",
        str(plan.intersection_file),
        "--log",
        str(log_file),
        "--health-file",
        str(health_file),
    ]
    if site is not None:
        argv += ["--nats", plan.nats_url, "--site", site.name]
    return argv


def nats_command(plan: DemoPlan, binary: Path) -> list[str]:
    """The nats-server argv of a ``--sites`` demo: on 127.0.0.1 only, JetStream on (the sites' leases and
    whoami registry), its store in the output folder."""
    return [
        str(binary),
        "-a",
        "127.0.0.1",
        "-p",
        str(plan.nats_port),
        "-n",
        "cic-demo",
        "-js",
        "-sd",
        str(plan.out / "nats"),
    ]


def child_commands(
    plan: DemoPlan, hermes_url: str | Mapping[str, str], *, verbose: bool = False
) -> list[tuple[str, list[str]]]:
    """(name, cic argv) of every vehicle's children, in start order (the simulators come last); with
    ``plan.gnss_binary``, each gnss_proxy's is that program's whole argv instead.
    ``hermes_url``: Hermes' base URL, or each vehicle's (through its link emulator)."""
    sc, inter = str(plan.scenario_file), str(plan.intersection_file)
    common = ["--mcast-if", "127.0.0.1"] + (["--verbose"] if verbose else [])
    out: list[tuple[str, list[str]]] = []
    sims: list[tuple[str, list[str]]] = []
    for v in plan.vehicles:
        w, cid = v.whoami, str(v.cid)
        can = [
            "--can-interface",
            "udp_loopback",
            "--can-channel",
            CAN_GROUP,
            "--can-option",
            f"port={v.can_port}",
        ]

        def service(name: str, sub: str, sender: int, *flags: str, w: str = w, cid: str = cid) -> tuple[str, list[str]]:
            hf = ["--health-file", str(plan.health_file(f"{w}-{name}"))]
            return f"{w}-{name}", [sub, "--cid", cid, "--id", str(sender), *common, *flags, *hf]

        rec = ["od4", "record", "--cid", cid, "--mcast-if", "127.0.0.1", "-o", str(plan.rec_file(v))]
        out.append((f"{w}-recorder", rec))
        if plan.gnss_binary is None:
            out.append(service("gnss_proxy", "gnss-proxy", lan.GNSS, "--nmea-tcp", f"127.0.0.1:{v.nmea_port}"))
        else:  # the real one: its own flags, no health file (the demo waits for its OD4 traffic instead)
            nmea = ["--nmea_ip=127.0.0.1", f"--nmea_port={v.nmea_port}"]
            out.append((f"{w}-gnss_proxy", [str(plan.gnss_binary), f"--cid={cid}", f"--id={lan.GNSS}", *nmea]))
        out.append(service("can_proxy", "can-proxy", lan.CAN, *can))
        # a human-driven vehicle: the actuation only logs (--dry-run), nothing may command it
        dry = ["--dry-run"] if v.human else []
        out.append(
            service("actuation", "actuation", lan.ACTUATION, *can, "--request-sender", str(lan.CONTROLLER), *dry)
        )
        ids = ["--gnss-id", str(lan.GNSS), "--can-id", str(lan.CAN)]
        out.append(
            service(
                "controller",
                "controller",
                lan.CONTROLLER,
                "--scenario",
                sc,
                "--intersection",
                inter,
                "--whoami",
                w,
                *ids,
                *plan.law_flags,
            )
        )
        vehicle = [
            "--whoami",
            w,
            "--vehicle-type",
            v.vehicle_type,
            "--automation",
            v.automation,
            "--length",
            f"{v.length:g}",
            "--path",
            v.path,
        ]
        base = hermes_url if isinstance(hermes_url, str) else hermes_url[w]
        link = [
            "--hermes",
            f"{base}/v1/vehicles",
            "--intersection",
            inter,
            "--gnss-id",
            str(lan.GNSS),
            "--controller-id",
            str(lan.CONTROLLER),
        ]
        out.append(service("comm_5g", "comm-5g", lan.COMM_5G, *vehicle, *link))
        delay = f"{SIM_START_DELAY_S * plan.time_scale:g}"  # warped seconds
        sim = [
            "vehicle-sim",
            "--scenario",
            sc,
            "--vehicle",
            w,
            "--intersection",
            inter,
            "--nmea-host",
            "127.0.0.1",
            "--nmea-tcp-port",
            str(v.nmea_port),
            *can,
            "--start-delay",
            delay,
            "--control-port",  # fault injection on 127.0.0.1; its port is in the health record
            "0",
            "--health-file",
            str(plan.health_file(f"{w}-vehicle_sim")),
        ]
        sims.append((f"{w}-vehicle_sim", sim + (["--verbose"] if verbose else [])))
    return out + sims
