"""The paper's trial over three Hermes sites in Docker: ``cic fleet up scenarios/astazero.yaml --sites 3``.

The real images (the service image and the NATS image, both built offline) on the real engine: a nats-server and
three Hermes sites ``e1``, ``e2``, ``e3``, each with one of the vehicles (FH16, XC90, S90) on its own networks.  A
vehicle reaches only its own site; the test checks that each still has the other two in the same traffic updates
(one serverEpoch and globalSequence, recorded on every vehicle's LAN and shown by every site's monitor), that they
cross in the scenario's order with no two in the conflict area at once, that the networks keep the sites apart
but for the backhaul to NATS, and that ``cic fleet down`` leaves no container, network or volume behind.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from websockets.asyncio.client import connect

from odvd import default_message_set
from odvd.rec import read_recording
from services.common.scenario import Scenario
from tools.analysis.recordings import Track, crossing_metrics, load_track
from tools.net import free_port, port_free

from .conftest import REPO, fleet_running, unhealthy_containers

pytestmark = [pytest.mark.docker, pytest.mark.timeout(600)]

SCENARIO_FILE = REPO / "scenarios" / "astazero.yaml"
SCENARIO = Scenario.load(SCENARIO_FILE)
EXPECTED = [v.whoami for v in sorted(SCENARIO.vehicles, key=lambda v: -v.p0)]  # closest to the centre first
SITES = {"e1": "FH16", "e2": "XC90", "e3": "S90"}  # `--sites 3`: the vehicles in turn, one per site
PROJECT = "cic-fleet-sites-test"
MIN_SHARED_UPDATES = 400  # 20 s at 20 Hz (of the crossing's ~30 s) of updates every vehicle got with both others


@dataclass
class SitesFleet:
    out: Path
    port: int  # site e1's monitor; e2 and e3 count up

    def monitor(self, k: int) -> str:
        return f"ws://127.0.0.1:{self.port + k}/v1/monitor?intersection={SCENARIO.intersection.name}"


def _free_ports(n: int) -> int:
    """The first of ``n`` consecutive free TCP ports on 127.0.0.1."""
    for _ in range(50):
        first = free_port()
        if first + n <= 65535 and all(port_free(first + i) for i in range(1, n)):
            return first
    raise AssertionError(f"no {n} consecutive free ports on 127.0.0.1")


@pytest.fixture(scope="module")
def sites_fleet(
    cic_image: str, nats_image: str, docker_client: Any, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[SitesFleet]:
    out = tmp_path_factory.mktemp("fleet-sites")
    f = SitesFleet(out, _free_ports(len(SITES)))
    args = ["--sites", "3", "--image", cic_image, "--nats-image", nats_image, "--out", str(out)]
    args += ["--port", str(f.port), "--timeout", "240"]
    with fleet_running(docker_client, SCENARIO_FILE, PROJECT, args, up_timeout_s=420, label="cic fleet up --sites 3"):
        yield f


async def _documents(url: str, seconds: float) -> list[dict[str, Any]]:
    docs = []
    async with connect(url, open_timeout=20, max_size=2**22) as ws:
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            docs.append(json.loads(await asyncio.wait_for(ws.recv(), timeout=10)))
    return docs


async def _all_monitors(fleet: SitesFleet, seconds: float) -> list[list[dict[str, Any]]]:
    return list(await asyncio.gather(*(_documents(fleet.monitor(k), seconds) for k in range(len(SITES)))))


def _updates_on_the_lan(rec: Path) -> dict[tuple[int, int], set[str]]:
    """(serverEpoch, globalSequence) -> the whoamis comm_5g replayed on the vehicle's LAN from that update."""
    ms = default_message_set()
    neighbour = ms.id_of("cic.NeighbourState")
    by_update: dict[tuple[int, int], set[str]] = defaultdict(set)
    for env in read_recording(rec, strict=False):  # the recorder is still writing: its last frame may be cut
        if env.data_type == neighbour:
            m = ms.unpack(env)
            by_update[(int(m.serverEpoch), int(m.globalSequence))].add(str(m.status.whoami))
    return by_update


def _tracks(out: Path) -> list[Track]:
    tracks = []
    for v in SCENARIO.vehicles:
        project = lambda la, lo, pn=v.path: SCENARIO.intersection.path_position(pn, la, lo)  # noqa: E731
        tracks.append(load_track(out / f"{v.whoami}.rec", v.whoami, project, controller_id=3))
    return tracks


def _all_crossed(tracks: list[Track]) -> bool:
    for v, tr in zip(SCENARIO.vehicles, tracks, strict=True):
        ca_exit = float(SCENARIO.intersection.path(v.path).ca_exit)
        if not len(tr.pos_p) or tr.pos_p[-1] - v.length <= ca_exit:
            return False
    return True


def _owners(out: Path) -> list[tuple[float, str]]:
    """When (s after the vehicles started moving) which site became the intersection's owner, from the logs."""
    move_at = json.loads((out / "fleet.json").read_text())["move_at"]
    owners = []
    for site in SITES:
        for line in (out / f"hermes-{site}.log").read_text().splitlines():
            e = json.loads(line) if line.strip() else {}
            if e.get("event") == "owner" and e.get("intersection") == SCENARIO.intersection.name:
                owners.append((round(e["ts"] - move_at, 1), site))
    return sorted(owners)


def test_vehicles_at_three_sites_get_one_traffic_update_and_cross_in_order(
    sites_fleet: SitesFleet, docker_client: Any
) -> None:
    out = sites_fleet.out
    # every site's monitor: the site itself, all three vehicles active, each connected at its own site only
    per_site = asyncio.run(_all_monitors(sites_fleet, 3.0))
    updates: list[dict[tuple[int, int], list[tuple[str, int]]]] = []
    for (site, _), docs in zip(SITES.items(), per_site, strict=True):
        assert len(docs) >= 30, f"site {site}: {len(docs)} monitor documents in 3 s"  # 20 Hz
        assert {d["site"] for d in docs} == {site} and not any(d["cutOff"] for d in docs)
        last = {v["whoami"]: v for v in docs[-1]["vehicles"]}
        assert set(last) == set(SITES.values()), f"site {site} sees {sorted(last)}"
        for at, whoami in SITES.items():
            assert last[whoami]["sites"] == [at] and last[whoami]["active"], (site, last[whoami])
        updates.append(
            {
                (d["serverEpoch"], d["globalSequence"]): sorted((v["whoami"], v["nodeId"]) for v in d["vehicles"])
                for d in docs
            }
        )
    # one global sequence: the sites show the same updates (epoch, sequence), naming the same vehicles
    shared = set(updates[0]) & set(updates[1]) & set(updates[2])
    assert len(shared) >= 20, f"{len(shared)} updates shown at all three sites in 3 s"
    assert all(updates[0][k] == updates[1][k] == updates[2][k] for k in shared)

    # the crossing, from the vehicles' own recordings: the scenario's order, never two in the conflict area
    deadline = time.monotonic() + 120
    tracks = _tracks(out)
    while not _all_crossed(tracks):
        assert time.monotonic() < deadline, "the vehicles did not all cross within 120 s"
        time.sleep(2.0)
        tracks = _tracks(out)
    m = crossing_metrics(SCENARIO, tracks).metrics
    # a site that misses the owner's updates for 0.5 s takes the lease over (docs/scaling.md): on a host short
    # of CPU the owner changes, each time with a gap in the updates; the failure message shows when it did
    owners = _owners(out)
    why = f"{m['ca_occupancy']}; owner since (s after the start, site): {owners}"
    print(f"crossing over three sites: {why}")
    assert m["crossing_order"] == EXPECTED, why
    assert m["ca_conflicts"] == 0, why

    # on the vehicles' LANs, all through the crossing: every vehicle had the two others from the same traffic updates
    lans = {w: _updates_on_the_lan(out / f"{w}.rec") for w in SITES.values()}
    common = set.intersection(*(set(u) for u in lans.values()))
    full = [k for k in common if all(lans[w][k] == set(SITES.values()) - {w} for w in lans)]
    print(
        f"updates with both others on every LAN: {len(full)} (in {len({k[0] for k in full})} serverEpoch(s)); "
        + ", ".join(f"{w} recorded {len(u)}" for w, u in lans.items())
    )
    assert len(full) >= MIN_SHARED_UPDATES

    # every container running, healthy, never restarted (a Hermes that lost NATS would have): nats, the Hermes
    # sites, the vehicles
    bad = unhealthy_containers(docker_client, PROJECT, 1 + len(SITES) + 7 * len(SITES))
    assert not bad, bad

    # the networks: each site's g5 holds its Hermes and its vehicle's comm_5g; backhaul NATS and the Hermes sites
    nets = {
        n.name.removeprefix(f"{PROJECT}_"): n
        for n in docker_client.networks.list(filters={"label": f"com.docker.compose.project={PROJECT}"})
    }

    def members(name: str) -> set[str]:
        n = nets[name]
        n.reload()
        assert n.attrs["Internal"] is True, name
        return {c["Name"].removeprefix(f"{PROJECT}-").removesuffix("-1") for c in n.attrs["Containers"].values()}

    assert members("backhaul") == {"nats"} | {f"hermes-{s}" for s in SITES}
    for site, whoami in SITES.items():
        assert members(f"g5_{site}") == {f"hermes-{site}", f"{whoami.lower()}-comm_5g"}
    for site, whoami in SITES.items():  # each vehicle subscribed at its own site only
        events = [json.loads(x) for x in (out / f"hermes-{site}.log").read_text().splitlines() if x.strip()]
        subs = [e["whoami"] for e in events if e.get("event") == "subscribe"]
        assert subs and set(subs) == {whoami}, (site, subs)
