"""``cic vehicle status|swap|check``: a vehicle's containers through the docker SDK, and its pre-flight check.

``cic vehicle status`` lists the vehicle's containers (the ``cic.service`` label), their state, health,
restarts, and each service's OD4 message rates, measured from the service runtime's health record (the
counters of its OD4 session) sampled twice, ``--interval`` s apart.  Images that keep no cic health record
(an OpenDLV device image) show ``-``; ``--listen ADDR`` also joins the vehicle's OD4 session on the
interface address ADDR and counts what each sender puts on the LAN.

``cic vehicle check --cid N --intersection FILE`` is the pre-flight check (see :mod:`tools.preflight`): it
listens on the vehicle LAN for ``--seconds`` and prints one ok/FAIL line per check (GNSS fix, on a path,
CAN vs GNSS speed, actuation, 5G link, Hermes subscription, clock offset); it needs no Docker.

``cic vehicle swap SERVICE IMAGE [--command ARG...]`` replaces one service's container (see
:mod:`tools.containers.swap`); the vehicle's other containers keep running.  ``--command`` takes every
argument after it as the new command (for an OpenDLV image: its flags).  ``cic vehicle swap SERVICE --back``
returns to what compose ran before the first swap (its image, command and entrypoint, recorded in the
swapped container's labels).

Which containers: ``--project`` (compose project; default ``$COMPOSE_PROJECT_NAME``, else the only project
with cic containers) and ``--vehicle`` (whoami; needed when the project holds several vehicles, as a fleet
does).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from odvd.flags import normalise_flags
from tools.containers.engine import (
    LABEL_PROJECT,
    LABEL_SERVICE,
    LABEL_VEHICLE,
    DeployError,
    connect,
    container_env,
    find_containers,
    health_detail,
    health_of,
    read_health_record,
)
from tools.containers.swap import original_of, swap_container

if TYPE_CHECKING:
    from docker import DockerClient
    from docker.models.containers import Container

__all__ = ["build_parser", "main", "od4_rates", "service_rows"]

RATE_KEYS = ("sent", "received")


def build_parser() -> argparse.ArgumentParser:
    from tools.preflight import add_arguments as add_check_arguments

    p = argparse.ArgumentParser(
        prog="cic vehicle", description="a vehicle's containers: status, swap; its pre-flight check on the LAN"
    )
    p.add_argument("--project", default=None, help="compose project (default: $COMPOSE_PROJECT_NAME or the only one)")
    p.add_argument("--vehicle", default=None, help="whoami of the vehicle (needed in a fleet project)")
    sub = p.add_subparsers(dest="cmd", required=True)
    st = sub.add_parser("status", help="containers, health, restarts and OD4 message rates")
    st.add_argument("--interval", type=float, default=1.0, help="seconds between the two counter samples")
    st.add_argument(
        "--listen", metavar="ADDR", default=None, help="also count the LAN's OD4 traffic per sender, on ADDR"
    )
    st.add_argument("--cid", type=int, default=None, help="OD4 session for --listen (default: the services' CIC_CID)")
    st.add_argument("--json", action="store_true", help="one JSON document instead of a table")
    sw = sub.add_parser("swap", help="replace one service's container with another image; roll back if unhealthy")
    sw.add_argument("service", help="service name (gnss_proxy, can_proxy, comm_5g, controller, actuation, ...)")
    sw.add_argument(
        "image", nargs="?", default=None, help="image to run in its place (must be on this machine unless --pull)"
    )
    sw.add_argument(
        "--back",
        action="store_true",
        help="instead of an image: back to what compose ran before the first swap (its image, command, entrypoint)",
    )
    sw.add_argument("--timeout", type=float, default=60.0, help="seconds the new container has to become healthy")
    sw.add_argument(
        "--settle",
        type=float,
        default=5.0,
        help="image without a HEALTHCHECK: seconds it must run without exiting",
    )
    sw.add_argument("--entrypoint", default=None, help="new entrypoint (default: the new image's)")
    sw.add_argument("--keep-old", action="store_true", help="keep the old container (stopped) after a swap")
    sw.add_argument("--pull", action="store_true", help="pull the image if it is not on this machine")
    sw.add_argument(
        "--command",
        nargs=argparse.REMAINDER,
        default=None,
        help="new command: every argument after --command",
    )
    ck = sub.add_parser(
        "check", help="pre-flight check on the vehicle LAN (no Docker): one ok/FAIL line per check, exit 0 if all pass"
    )
    add_check_arguments(ck)
    return p


def _project(cl: DockerClient, project: str | None, vehicle: str | None) -> str:
    if project:
        return project
    env = os.environ.get("COMPOSE_PROJECT_NAME")
    if env:
        return env
    projects = {c.labels.get(LABEL_PROJECT, "") for c in find_containers(cl, vehicle=vehicle)}
    projects.discard("")
    if len(projects) == 1:
        return projects.pop()
    if not projects:
        raise DeployError("no cic containers on this engine (is the vehicle up? docker compose up -d)")
    raise DeployError(f"several compose projects hold cic containers ({', '.join(sorted(projects))}): give --project")


def _vehicle_containers(cl: DockerClient, project: str, vehicle: str | None) -> list[Container]:
    found = find_containers(cl, project=project, vehicle=vehicle)
    if not found:
        raise DeployError(
            f"no cic containers in project {project!r}" + (f" for vehicle {vehicle!r}" if vehicle else "")
        )
    return found


def od4_rates(before: dict[str, Any] | None, after: dict[str, Any] | None, dt: float) -> dict[str, float]:
    """Per-second rates of the OD4 counters (``sent``, ``received``, ``<prefix>_sent``...) of two records."""
    if not before or not after or dt <= 0:
        return {}
    c0, c1 = before.get("counters") or {}, after.get("counters") or {}
    out: dict[str, float] = {}
    for key, v1 in c1.items():
        v0 = c0.get(key)
        if not isinstance(v1, int) or not isinstance(v0, int) or isinstance(v1, bool):
            continue
        if key in RATE_KEYS or key.endswith(tuple("_" + k for k in RATE_KEYS)):
            out[key] = max(0, v1 - v0) / dt
    return out


def service_rows(containers: Sequence[Container], interval: float) -> list[dict[str, Any]]:
    """One row per container: name, service, vehicle, image, state, health, restarts and OD4 rates."""
    t0 = time.monotonic()
    first = {c.id: read_health_record(c) for c in containers}
    rest = interval - (time.monotonic() - t0)
    if rest > 0:
        time.sleep(rest)
    t1 = time.monotonic()
    rows = []
    for c in containers:
        c.reload()
        second = read_health_record(c)
        b, a = first.get(c.id), second
        dt = (float(a["ts"]) - float(b["ts"])) if a and b and "ts" in a and "ts" in b else (t1 - t0)
        rates = od4_rates(b, a, dt)
        attrs = c.attrs
        rows.append(
            {
                "vehicle": c.labels.get(LABEL_VEHICLE, ""),
                "service": c.labels.get(LABEL_SERVICE, ""),
                "container": c.name,
                "image": (attrs.get("Config") or {}).get("Image", ""),
                "state": c.status,
                "health": health_of(attrs),
                "health_detail": health_detail(attrs),
                "restarts": int(attrs.get("RestartCount") or 0),
                "started": (attrs.get("State") or {}).get("StartedAt", ""),
                "od4_sent_per_s": sum(v for k, v in rates.items() if k.endswith("sent")) if rates else None,
                "od4_received_per_s": sum(v for k, v in rates.items() if k.endswith("received")) if rates else None,
                "rates": rates,
                "detail": (a or {}).get("detail"),
            }
        )
    return rows


def _fmt_rate(v: float | None) -> str:
    return "-" if v is None else f"{v:.0f}"


def print_table(rows: Sequence[dict[str, Any]], out: Any = sys.stdout) -> None:
    head = ("VEHICLE", "SERVICE", "STATE", "HEALTH", "RESTARTS", "OD4 OUT/s", "OD4 IN/s", "IMAGE", "DETAIL")
    body = [
        (
            r["vehicle"],
            r["service"],
            r["state"],
            r["health"],
            str(r["restarts"]),
            _fmt_rate(r["od4_sent_per_s"]),
            _fmt_rate(r["od4_received_per_s"]),
            r["image"],
            str(r["detail"] or r["health_detail"] or ""),
        )
        for r in rows
    ]
    widths = [max(len(h), *(len(row[i]) for row in body)) if body else len(h) for i, h in enumerate(head)]
    for row in (head, *body):
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip(), file=out)


async def _listen(cid: int, addr: str, seconds: float) -> dict[tuple[int, str], float]:
    """Envelopes per second on OD4 session ``cid`` per (senderStamp, message name), joined on ``addr``."""
    from odvd import default_message_set
    from odvd.errors import UnknownMessageError
    from odvd.session import OD4Session

    ms = default_message_set()
    counts: dict[tuple[int, str], int] = {}

    def on_env(env: Any) -> None:
        try:
            name = ms.name_of(env.data_type)
        except UnknownMessageError:
            name = f"#{env.data_type}"
        key = (int(env.sender_stamp), name)
        counts[key] = counts.get(key, 0) + 1

    async with OD4Session(cid, mcast_if=addr) as od4:
        od4.on_envelope(on_env)
        await asyncio.sleep(seconds)
    return {k: v / seconds for k, v in sorted(counts.items())}


def _status(cl: DockerClient, args: argparse.Namespace) -> int:
    project = _project(cl, args.project, args.vehicle)
    containers = _vehicle_containers(cl, project, args.vehicle)
    rows = service_rows(containers, max(0.2, args.interval))
    lan: dict[tuple[int, str], float] = {}
    if args.listen:
        cid = args.cid
        if cid is None:
            cids = {container_env(c.attrs).get("CIC_CID") for c in containers} - {None, ""}
            if len(cids) != 1:
                raise DeployError("give --cid: the containers do not name one CIC_CID")
            cid = int(str(cids.pop()))
        lan = asyncio.run(_listen(cid, args.listen, max(0.5, args.interval)))
    if args.json:
        doc: dict[str, Any] = {"project": project, "containers": rows}
        if args.listen:
            doc["lan"] = [{"senderStamp": s, "message": m, "per_s": round(r, 2)} for (s, m), r in lan.items()]
        print(json.dumps(doc, indent=2))
    else:
        print(f"project {project}" + (f", vehicle {args.vehicle}" if args.vehicle else ""))
        print_table(rows)
        if args.listen:
            print(f"\nOD4 traffic on the LAN ({args.listen}):")
            for (stamp, name), rate in lan.items():
                print(f"  sender {stamp:>5}  {name:<40} {rate:7.1f}/s")
    bad = [r for r in rows if r["state"] != "running" or r["health"] == "unhealthy"]
    return 1 if bad else 0


def _swap(cl: DockerClient, args: argparse.Namespace) -> int:
    project = _project(cl, args.project, args.vehicle)
    found = find_containers(cl, project=project, vehicle=args.vehicle, service=args.service)
    if not found:
        raise DeployError(f"no container of service {args.service!r} in project {project!r}")
    if len(found) > 1:
        vehicles = sorted({c.labels.get(LABEL_VEHICLE, "?") for c in found})
        raise DeployError(
            f"{len(found)} containers of service {args.service!r} ({', '.join(vehicles)}): give --vehicle"
        )
    entry = [args.entrypoint] if args.entrypoint else None
    image, command = args.image, args.command
    if args.back == (image is not None):
        raise DeployError("swap takes an IMAGE or --back, one of the two")
    if args.back:
        if command is not None or entry is not None:
            raise DeployError("swap --back restores compose's own command and entrypoint: no --command/--entrypoint")
        orig = original_of(dict(found[0].labels))
        image, command, entry = orig.image, orig.command, orig.entrypoint
    res = swap_container(
        cl,
        found[0],
        image,
        command=command,
        entrypoint=entry,
        restore=args.back,
        timeout=args.timeout,
        settle=args.settle,
        keep_old=args.keep_old,
        pull=args.pull,
    )
    print(res.message)
    return 0 if res.ok else 1


def main(argv: Sequence[str]) -> int:
    args = build_parser().parse_args(_normalise(list(argv)))
    if args.cmd == "check":
        from tools.preflight import run as run_check

        try:
            return run_check(args)
        except KeyboardInterrupt:
            return 130
    try:
        cl = connect()
        return _status(cl, args) if args.cmd == "status" else _swap(cl, args)
    except DeployError as exc:
        print(f"cic vehicle: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _normalise(argv: list[str]) -> list[str]:
    """Flag spelling as elsewhere (``--key_name``), but never inside the new command after ``--command``."""
    if "--command" in argv:
        i = argv.index("--command")
        return normalise_flags(argv[: i + 1]) + argv[i + 1 :]
    return normalise_flags(argv)
