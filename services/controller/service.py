"""``cic controller``: the finite-time distributed crossing controller of one vehicle, on OD4.

Inputs (vehicle LAN): the own GNSS fix, heading and speed from gnss_proxy (senderStamp ``--gnss-id``), the
wheel speed and acceleration from can_proxy (senderStamp ``--can-id``), and from comm_5g the other vehicles'
``cic.NeighbourState``, the control-side ``cic.TrafficUpdate`` and ``cic.LinkStatus``.

Outputs (senderStamp ``--id``), every 1/``--freq`` s: ``opendlv.proxy.GroundAccelerationRequest`` (u >= 0)
or ``opendlv.proxy.GroundDecelerationRequest`` (u < 0, as a positive magnitude) -- never with
``--automation human`` -- and ``cic.ControllerState`` (path position, platoon rank, mode, reason, ...);
every mode change also as an ``opendlv.system.LogMessage`` and an INFO log line.

Configuration: ``--intersection FILE`` (or the one named by ``--scenario FILE``), the vehicle (``--whoami``,
``--length``, ``--automation``, ``--path``), the law (``--alpha --h --r --include-length --topology``, the
robustness options ``--predict --eps-p --eps-v --jerk-max``) and the limits (``--a-max --b-max``).
``--scenario`` supplies the law section and, for the vehicle named by ``--whoami``, its path, length,
automation and limits; a flag given on the command line (or as ``CIC_<FLAG>``) wins over the scenario.
See :mod:`services.controller.node` for the behaviour.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
from dataclasses import fields, replace
from typing import Any

from services.common import lan
from services.common.geometry import Intersection, IntersectionError
from services.common.runtime import ConfigError, Health, add_od4_args, run_service, service_parser
from services.controller.core import ControllerConfig
from services.controller.law import LawConfig, LawError
from services.controller.node import ControllerNode

__all__ = ["build_parser", "main", "resolve_config", "run"]

log = logging.getLogger(__name__)

_DEFAULTS = ControllerConfig(whoami="-")
_LAW = LawConfig()


def _bool(text: Any) -> bool:
    if isinstance(text, bool):
        return text
    t = str(text).strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("cic controller", "the finite-time distributed crossing controller of one vehicle")
    add_od4_args(p, freq=50.0)
    g = p.add_argument_group("geometry and vehicle")
    g.add_argument("--intersection", metavar="FILE", help="intersection YAML (default: the scenario's)")
    g.add_argument("--scenario", metavar="FILE", help="scenario YAML: law parameters and this vehicle's entry")
    g.add_argument("--whoami", help="this vehicle's name (as in Hermes and the scenario); required")
    g.add_argument("--path", help="own path in the intersection file (default: nearest by projection and heading)")
    g.add_argument("--length", type=_finite, default=None, help=f"vehicle length, m (default {_DEFAULTS.length})")
    g.add_argument(
        "--automation",
        choices=("autonomous", "human"),
        default=None,
        help="human: state only, mode passive, never a request (default autonomous)",
    )
    g.add_argument(
        "--cooperation-zone-radius",
        type=_finite,
        default=None,
        metavar="M",
        help="override the intersection's (or scenario's) cooperation-zone radius",
    )
    i = p.add_argument_group("inputs")
    i.add_argument("--gnss-id", type=int, default=lan.GNSS, help="senderStamp of gnss_proxy's readings (default 0)")
    i.add_argument("--can-id", type=int, default=lan.CAN, help="senderStamp of can_proxy's readings (default 1)")
    i.add_argument(
        "--speed-source",
        choices=("auto", "can", "gnss"),
        default="auto",
        help="own speed: auto = CAN wheel speed if fresh, else GNSS (default)",
    )
    i.add_argument(
        "--age-from",
        choices=("sample", "receipt"),
        default="sample",
        help="data age from the older of sample and receipt times (sample; needs "
        "synchronised clocks, as GNSS-disciplined cars have) or receipt only",
    )
    lw = p.add_argument_group("consensus law (defaults: the paper's)")
    lw.add_argument("--alpha", type=_finite, default=None, help=f"exponent in (0, 1) (default {_LAW.alpha})")
    lw.add_argument("--h", type=_finite, default=None, help=f"time gap, s (default {_LAW.h})")
    lw.add_argument("--r", type=_finite, default=None, help=f"standstill distance, m (default {_LAW.r})")
    lw.add_argument(
        "--include-length",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="add the length of the vehicle ahead to each gap (default on)",
    )
    lw.add_argument("--topology", choices=("complete", "chain"), default=None, help="graph (default complete)")
    lw.add_argument(
        "--exponents",
        choices=("paper", "homogeneous"),
        default=None,
        help="homogeneous (default): sig(e)^a, sig(dv)^(2a/(1+a)), finite time; paper: the paper's "
        "sig(e)^(2a/(1+a)), sig(dv)^a",
    )
    lw.add_argument("--k-p", type=_finite, default=None, help="position gain (default 1)")
    lw.add_argument("--k-v", type=_finite, default=None, help="speed gain (default 1)")
    lw.add_argument(
        "--predict",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="predict neighbour states to the present (default off)",
    )
    lw.add_argument("--max-prediction-s", type=_finite, default=None, help="prediction horizon cap, s (default 1)")
    lw.add_argument("--eps-p", type=_finite, default=None, help="position boundary layer, m (default 0: exact)")
    lw.add_argument("--eps-v", type=_finite, default=None, help="speed boundary layer, m/s (default 0: exact)")
    lw.add_argument(
        "--jerk-max",
        type=_finite,
        default=None,
        help="command jerk limit, m/s^3 (default: the scenario's, else off = the exact law; "
        "pair it with --eps-p/--eps-v)",
    )
    lw.add_argument("--a-max", type=_finite, default=None, help=f"max acceleration, m/s^2 (default {_DEFAULTS.a_max})")
    lw.add_argument("--b-max", type=_finite, default=None, help=f"max deceleration, m/s^2 (default {_DEFAULTS.b_max})")
    s = p.add_argument_group("safety fallback")
    s.add_argument(
        "--stale-ms",
        type=_finite,
        default=_DEFAULTS.stale_ms,
        help="data older than this triggers the fallback (default 300)",
    )
    s.add_argument(
        "--max-link-delay-ms",
        type=_finite,
        default=_DEFAULTS.max_link_delay_ms,
        help="a neighbour's state may be --stale-ms older than the link's 99th-percentile state RTT "
        "(cic.LinkStatus, at most twice this); a link whose median state RTT exceeds this is itself a fallback "
        f"trigger (default {_DEFAULTS.max_link_delay_ms:.0f})",
    )
    s.add_argument(
        "--fallback-min-decel",
        type=_finite,
        default=_DEFAULTS.fallback_min_decel,
        help="the fallback brakes to stop before the conflict area: at least this hard, m/s^2 "
        f"(default {_DEFAULTS.fallback_min_decel:g})",
    )
    s.add_argument(
        "--fallback-stop-factor",
        type=_finite,
        default=_DEFAULTS.fallback_stop_factor,
        help="... and this many times harder than a stop at the entry line needs "
        f"(default {_DEFAULTS.fallback_stop_factor:g})",
    )
    s.add_argument(
        "--comfort-decel",
        type=_finite,
        default=_DEFAULTS.comfort_decel,
        help="the comfortable stop requested before the first own position and when the law fails, m/s^2 (default 2.5)",
    )
    s.add_argument(
        "--stop-margin",
        type=_finite,
        default=_DEFAULTS.stop_margin_m,
        help="stop this far before the conflict-area entry line, m (default 1)",
    )
    s.add_argument(
        "--recover-after-ms",
        type=_finite,
        default=_DEFAULTS.recover_after_ms,
        help="fresh data this long before back to cooperative (default 0)",
    )
    s.add_argument(
        "--forget-s",
        type=_finite,
        default=_DEFAULTS.forget_s,
        help="drop a silent member after this long, s (0: never; default 60)",
    )
    s.add_argument(
        "--cruise-speed",
        type=_finite,
        default=None,
        help="speed to track outside the platoon, m/s (default: hold speed)",
    )
    return p


def resolve_config(args: argparse.Namespace) -> tuple[ControllerConfig, Intersection]:
    """Flags + scenario -> the controller's configuration and intersection.  Raises ConfigError."""
    if not args.whoami:
        raise ConfigError("--whoami is required")
    inter: Intersection | None = None
    law_cfg = LawConfig()
    vehicle: dict[str, Any] = {}
    r_cz = None
    if args.scenario:
        from services.common.scenario import Scenario, ScenarioError

        try:
            sc = Scenario.load(args.scenario)
            law_cfg = LawConfig.from_mapping(sc.law, source=sc.source)
        except (ScenarioError, IntersectionError, LawError) as exc:
            raise ConfigError(str(exc)) from exc
        inter = sc.intersection
        r_cz = sc.r_cz
        for vs in sc.vehicles:
            if vs.whoami == args.whoami:
                vehicle = {
                    "path": vs.path,
                    "length": vs.length,
                    "automation": vs.automation,
                    "a_max": vs.a_max,
                    "b_max": vs.b_max,
                }
                break
        else:
            log.info("%s is not in scenario %s: using the scenario's law only", args.whoami, sc.name)
    if args.intersection:
        try:
            inter = Intersection.load(args.intersection)
        except IntersectionError as exc:
            raise ConfigError(str(exc)) from exc
    if inter is None:
        raise ConfigError("give --intersection FILE (or --scenario FILE)")
    overrides: dict[str, Any] = {}
    for name, attr in (
        ("alpha", "alpha"),
        ("h", "h"),
        ("r", "r"),
        ("topology", "topology"),
        ("k_p", "k_p"),
        ("k_v", "k_v"),
        ("max_prediction_s", "max_prediction_s"),
        ("eps_p", "eps_p"),
        ("eps_v", "eps_v"),
        ("exponents", "exponents"),
    ):
        v = getattr(args, name)
        if v is not None:
            overrides[attr] = v
    try:
        if args.include_length is not None:
            overrides["include_length"] = _bool(args.include_length)
        if args.predict is not None:
            overrides["predict"] = _bool(args.predict)
    except argparse.ArgumentTypeError as exc:
        raise ConfigError(str(exc)) from exc
    if args.jerk_max is not None:
        overrides["j_max"] = None if args.jerk_max == 0 else args.jerk_max
    try:
        law_cfg = replace(law_cfg, **overrides)
    except (LawError, ValueError) as exc:
        raise ConfigError(f"law: {exc}") from exc
    for key in ("path", "length", "automation", "a_max", "b_max"):
        v = getattr(args, key)
        if v is not None:
            vehicle[key] = v
    if args.cooperation_zone_radius is not None:
        r_cz = args.cooperation_zone_radius
    if vehicle.get("path") is not None and vehicle["path"] not in inter.paths:
        raise ConfigError(f"--path {vehicle['path']!r}: no such path in {inter.source} (have {sorted(inter.paths)})")
    known = {f.name for f in fields(ControllerConfig)}
    try:
        cfg = ControllerConfig(
            whoami=args.whoami,
            freq=args.freq,
            law=law_cfg,
            stale_ms=args.stale_ms,
            max_link_delay_ms=args.max_link_delay_ms,
            fallback_min_decel=args.fallback_min_decel,
            fallback_stop_factor=args.fallback_stop_factor,
            comfort_decel=args.comfort_decel,
            stop_margin_m=args.stop_margin,
            recover_after_ms=args.recover_after_ms,
            forget_s=args.forget_s,
            speed_source=args.speed_source,
            age_from=args.age_from,
            cruise_speed=args.cruise_speed,
            r_cz=r_cz,
            **{k: v for k, v in vehicle.items() if k in known},
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    if args.gnss_id == args.can_id:
        raise ConfigError(f"--gnss-id and --can-id must differ (both {args.gnss_id})")
    return cfg, inter


async def run(args: argparse.Namespace, stop: asyncio.Event, health: Health) -> int:
    cfg, inter = resolve_config(args)
    node = ControllerNode(
        cid=args.cid,
        intersection=inter,
        config=cfg,
        sender_stamp=args.id,
        gnss_id=args.gnss_id,
        can_id=args.can_id,
        mcast_if=args.mcast_if,
        ttl=args.ttl,
    )
    health.counter_sources.append(lambda: node.counters)
    health.counter_sources.append(node.status)
    health.status_source = node.health
    await node.run(stop)
    return 0


def main(argv: list[str]) -> int:
    return run_service(build_parser(), run, argv)
