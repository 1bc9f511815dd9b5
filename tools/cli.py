"""``cic``: one console script, one subcommand per tool or microservice (imported only when used)."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

#: subcommand -> ("module:function", one-line help).  Each function takes argv (list[str]) and returns an exit code.
COMMANDS: dict[str, tuple[str, str]] = {
    "odvd": ("odvd.tools:odvd_main", "message specifications: `cic odvd proto|check|stubs FILE.odvd...`"),
    "od4": ("odvd.tools:od4_main", "OD4 sessions and recordings: record, replay, dump, send, rec2csv"),
    "health": ("services.common.health:health_main", "health probe for a docker HEALTHCHECK"),
    "hermes": ("services.hermes.service:main", "the Hermes traffic manager (edge server)"),
    "comm-5g": ("services.comm_5g.service:main", "the vehicle's 5G link between its OD4 LAN and Hermes"),
    "controller": ("services.controller.service:main", "the finite-time distributed crossing controller"),
    "sim": ("tools.sim.cli:main", "closed-loop simulation of a crossing scenario"),
    "gnss-proxy": ("services.gnss_proxy.service:main", "GNSS receiver (NMEA) to OD4"),
    "can-proxy": ("services.can_proxy.service:main", "vehicle CAN bus (DBC) to OD4"),
    "actuation": ("services.actuation.service:main", "acceleration requests to CAN, with limits and a watchdog"),
    "vehicle-sim": ("services.vehicle_sim.service:main", "one simulated vehicle speaking NMEA and CAN"),
    "demo": ("tools.demo.main:main", "the paper's three-vehicle crossing, live, as local processes"),
    "report": ("tools.analysis.report:main", "metrics.json and the figures of a crossing from its recordings"),
    "vehicle": ("tools.containers.vehicle:main", "a vehicle's containers (status, swap) and its pre-flight check"),
    "fleet": ("tools.containers.fleet:main", "bring a fleet scenario up or down with Docker"),
}


def _usage() -> str:
    width = max(len(c) for c in COMMANDS)
    lines = ["usage: cic COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"cic: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    target, _ = COMMANDS[name]
    module_name, func_name = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            print(f"cic: command {name!r} is not available in this build ({exc})", file=sys.stderr)
            return 2
        raise
    return int(getattr(module, func_name)(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
