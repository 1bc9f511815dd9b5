"""The paper's trial in Docker: the image built from the wheelhouse, ``cic fleet up scenarios/astazero.yaml``.

Fleet test: Hermes and the three vehicles (22 containers) come up; from Hermes' monitor and from the
vehicles' recordings: every vehicle subscribed, they cross in the scenario's order (FH16, XC90, S90) and
never two in the conflict area at once; every container is healthy and never restarted; the networks
keep each vehicle's multicast on its own LAN.  Swap test: XC90's gnss_proxy is replaced through
``cic vehicle swap`` by another image while the fleet runs, and the vehicle keeps working; a replacement
that cannot start is rolled back.  Everything is torn down at the end, also on failure.
"""

from __future__ import annotations

import asyncio
import io
import json
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from services.common.scenario import Scenario
from tools.analysis.recordings import crossing_metrics, load_track
from tools.containers.engine import find_containers, health_of, read_health_record
from tools.net import free_port

from .conftest import CIC, REPO, fleet_running, unhealthy_containers
from .monitor import watch

pytestmark = [pytest.mark.docker, pytest.mark.timeout(900)]

SCENARIO_FILE = REPO / "scenarios" / "astazero.yaml"
SCENARIO = Scenario.load(SCENARIO_FILE)
EXPECTED = [v.whoami for v in sorted(SCENARIO.vehicles, key=lambda v: -v.p0)]  # closest to the centre first
BOUNDS = {
    v.whoami: (
        float(SCENARIO.intersection.path(v.path).ca_entry),
        float(SCENARIO.intersection.path(v.path).ca_exit),
    )
    for v in SCENARIO.vehicles
}
PROJECT = "cic-fleet-test"


@dataclass
class Fleet:
    project: str
    out: Path
    port: int

    @property
    def monitor(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/monitor?intersection={SCENARIO.intersection.name}"


@pytest.fixture(scope="module")
def fleet(cic_image: str, docker_client: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    out = tmp_path_factory.mktemp("fleet")
    f = Fleet(PROJECT, out, free_port())
    args = ["--image", cic_image, "--out", str(out), "--port", str(f.port), "--timeout", "300"]
    with fleet_running(docker_client, SCENARIO_FILE, PROJECT, args, up_timeout_s=600, label="cic fleet up"):
        yield f


def test_the_fleet_crosses_in_order_and_every_container_is_healthy(fleet: Fleet, docker_client: Any) -> None:
    t0 = time.monotonic()
    view = asyncio.run(watch(fleet.monitor, BOUNDS, timeout=150))
    print(f"crossing watched for {time.monotonic() - t0:.0f} s: order {view.order()}, {view.documents} updates")
    # Hermes saw every vehicle, active, from its own comm_5g link
    assert set(view.seen) == set(EXPECTED)
    assert all(v["active"] and v["connectionStatus"] == 1 for v in view.seen.values())
    events = [json.loads(x) for x in (fleet.out / "hermes.log").read_text().splitlines() if x.strip()]
    assert sorted(e["whoami"] for e in events if e.get("event") == "subscribe") == sorted(EXPECTED)
    # the crossing, as the edge server saw it
    assert view.order() == EXPECTED
    assert view.overlaps() == []

    # ... and as the vehicles recorded it on their LANs
    tracks = []
    for v in SCENARIO.vehicles:
        project = lambda la, lo, pn=v.path: SCENARIO.intersection.path_position(pn, la, lo)  # noqa: E731
        tracks.append(load_track(fleet.out / f"{v.whoami}.rec", v.whoami, project, controller_id=3))
    m = crossing_metrics(SCENARIO, tracks).metrics
    assert m["crossing_order"] == EXPECTED, m["ca_occupancy"]
    assert m["ca_conflicts"] == 0, m["ca_occupancy"]
    for tr in tracks:  # each LAN carried only its own vehicle's services (plus comm_5g's neighbour replay)
        assert tr.by_type.get("cic.ControllerState", 0) > 100 and tr.by_type.get("cic.NeighbourState", 0) > 100

    # every container: running, healthy, never restarted
    bad = unhealthy_containers(docker_client, fleet.project, 1 + 7 * len(EXPECTED))
    assert not bad, bad

    # the networks: g5 (internal) joins Hermes and the comm_5g containers only; a LAN holds one vehicle
    nets = {
        n.name.removeprefix(f"{fleet.project}_"): n
        for n in docker_client.networks.list(filters={"label": f"com.docker.compose.project={fleet.project}"})
    }
    g5 = nets["g5"]
    g5.reload()
    assert g5.attrs["Internal"] is True
    on_g5 = {c["Name"] for c in g5.attrs["Containers"].values()}
    assert on_g5 == {f"{fleet.project}-hermes-1"} | {f"{fleet.project}-{w.lower()}-comm_5g-1" for w in EXPECTED}
    for w in EXPECTED:
        lan = nets[f"lan_{w.lower()}"]
        lan.reload()
        names = [c["Name"] for c in lan.attrs["Containers"].values()]
        assert len(names) == 7 and all(n.startswith(f"{fleet.project}-{w.lower()}-") for n in names), names
    containers = find_containers(docker_client, project=fleet.project)
    hermes = next(c for c in containers if c.labels.get("cic.service") == "hermes")
    bindings = [b for bs in hermes.attrs["NetworkSettings"]["Ports"].values() if bs for b in bs]
    assert bindings and all(b["HostIp"] == "127.0.0.1" for b in bindings)


def _xc90(docker_client: Any, project: str) -> dict[str, Any]:
    return {c.labels["cic.service"]: c for c in find_containers(docker_client, project=project, vehicle="XC90")}


def _keeps_working(fleet: Fleet) -> None:
    """XC90's statuses at Hermes keep coming, with fresh inputs and a moving position."""
    a = asyncio.run(watch(fleet.monitor, BOUNDS, seconds=1.0, timeout=30)).seen["XC90"]
    deadline = time.monotonic() + 30
    while True:
        b = asyncio.run(watch(fleet.monitor, BOUNDS, seconds=2.0, timeout=30)).seen["XC90"]
        if not b["inputsStale"] and b["active"] and b["localSequence"] > a["localSequence"]:
            break
        assert time.monotonic() < deadline, f"XC90 stale at Hermes: {b}"
    assert b["pathPosition"] > a["pathPosition"] + 5.0  # still driving (its simulator runs on past the end)


def test_swapping_a_service_keeps_the_vehicle_working(fleet: Fleet, docker_client: Any, cic_image: str) -> None:
    # "another image": a different image id, as an OpenDLV GPS image would be
    alt = f"cic-alt:{cic_image.split(':')[-1]}"
    dockerfile = f'FROM {cic_image}\nLABEL org.opencontainers.image.title="stand-in for another GNSS image"\n'
    docker_client.images.build(fileobj=io.BytesIO(dockerfile.encode()), tag=alt, rm=True)
    before = _xc90(docker_client, fleet.project)
    others = {k: (c.id, c.attrs["State"]["StartedAt"]) for k, c in before.items() if k != "gnss_proxy"}
    old_id = before["gnss_proxy"].id

    t0 = time.monotonic()
    swap = [
        *CIC,
        "vehicle",
        "--project",
        fleet.project,
        "--vehicle",
        "XC90",
        "swap",
        "gnss_proxy",
        alt,
        "--timeout",
        "90",
    ]
    r = subprocess.run(swap, cwd=REPO, capture_output=True, text=True, timeout=300)
    print(f"cic vehicle swap: {time.monotonic() - t0:.1f} s\n{r.stdout}")
    assert r.returncode == 0, r.stdout + r.stderr
    after = _xc90(docker_client, fleet.project)
    new = after["gnss_proxy"]
    assert new.id != old_id and new.name == before["gnss_proxy"].name
    assert new.attrs["Config"]["Image"] == alt and health_of(new.attrs) == "healthy"
    assert new.labels["com.docker.compose.project"] == fleet.project  # compose still knows it (down removes it)
    assert {k: (c.id, c.attrs["State"]["StartedAt"]) for k, c in after.items() if k != "gnss_proxy"} == others
    rec0 = read_health_record(new)
    _keeps_working(fleet)
    rec1 = read_health_record(new)
    assert rec0 and rec1 and rec1["counters"]["positions"] > rec0["counters"]["positions"]

    # a replacement that cannot start (a bad flag) is rolled back to the running one
    bad = [*swap[:-2], "--timeout", "30", "--command", "gnss-proxy", "--no-such-flag"]
    r = subprocess.run(bad, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "rolled back" in r.stdout, r.stdout + r.stderr
    back = _xc90(docker_client, fleet.project)["gnss_proxy"]
    assert back.id == new.id and back.status == "running" and health_of(back.attrs) == "healthy"
    _keeps_working(fleet)

    # cic vehicle status: every XC90 service up, and OD4 traffic from each cic service
    r = subprocess.run(
        [*CIC, "vehicle", "--project", fleet.project, "--vehicle", "XC90", "status", "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    rows = {row["service"]: row for row in json.loads(r.stdout)["containers"]}
    assert set(rows) == {
        "vehicle_sim",
        "gnss_proxy",
        "can_proxy",
        "actuation",
        "controller",
        "comm_5g",
        "recorder",
    }
    for name in ("gnss_proxy", "can_proxy", "actuation", "controller", "comm_5g"):
        assert rows[name]["health"] == "healthy" and rows[name]["od4_sent_per_s"] > 0, rows[name]
