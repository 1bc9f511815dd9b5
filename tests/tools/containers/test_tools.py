"""The deploy tools without an engine: the swap's create body, OD4 rates, the fleet plan, and clear errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tools.containers.engine import DeployError
from tools.containers.fleet import FleetPlan, fleet_compose, project_name
from tools.containers.swap import LABEL_SWAPPED_FROM, replacement_config
from tools.containers.vehicle import od4_rates

from .conftest import REPO

IMAGE = {
    "Config": {
        "Env": ["PATH=/opt/cic/bin:/usr/bin", "CIC_HEALTH_FILE=/tmp/cic-health.json"],
        "Cmd": ["--help"],
        "Entrypoint": ["cic"],
        "User": "cic",
        "WorkingDir": "/home/cic",
        "Labels": {"org.opencontainers.image.title": "cic"},
        "Healthcheck": {"Test": ["CMD", "cic", "health"]},
    }
}


def _container(**host: object) -> dict:
    return {
        "Id": "0123456789abcdef0123",
        "Image": "sha256:old",
        "Config": {
            "Image": "cic:latest",
            "Env": [*IMAGE["Config"]["Env"], "CIC_CID=111", "CIC_MCAST_IF="],
            "Cmd": ["gnss-proxy", "--id", "0", "--nmea-tcp", "vehicle-sim:5000"],
            "Entrypoint": ["cic"],
            "User": "cic",
            "WorkingDir": "/home/cic",
            "Labels": {
                "org.opencontainers.image.title": "cic",
                "com.docker.compose.project": "p",
                "com.docker.compose.service": "xc90-gnss_proxy",
                "cic.service": "gnss_proxy",
            },
            "Healthcheck": {"Test": ["CMD", "cic", "health"]},
        },
        "HostConfig": {"NetworkMode": "p_lan_xc90", "RestartPolicy": {"Name": "unless-stopped"}, **host},
        "NetworkSettings": {
            "Networks": {
                "p_lan_xc90": {"Aliases": ["p-xc90-gnss_proxy-1", "xc90-gnss_proxy", "0123456789ab"]},
                "p_g5": {"Aliases": ["xc90-gnss_proxy"], "IPAMConfig": {"IPv4Address": "172.30.0.9"}},
            }
        },
    }


def test_a_replacement_keeps_what_compose_gave_and_drops_what_the_old_image_gave() -> None:
    rep = replacement_config(_container(), IMAGE, "opendlv-device-gps-nmea:v0.0.8")
    body = rep.config
    assert body["Image"] == "opendlv-device-gps-nmea:v0.0.8"
    assert body["Env"] == ["CIC_CID=111", "CIC_MCAST_IF="]  # not the cic image's PATH
    assert body["Cmd"] == ["gnss-proxy", "--id", "0", "--nmea-tcp", "vehicle-sim:5000"]  # compose's command
    assert "Entrypoint" not in body and "User" not in body and "Healthcheck" not in body  # the new image's own
    assert body["Labels"]["com.docker.compose.service"] == "xc90-gnss_proxy"
    assert "org.opencontainers.image.title" not in body["Labels"]
    assert body["Labels"][LABEL_SWAPPED_FROM] == "cic:latest"
    assert body["HostConfig"]["RestartPolicy"] == {"Name": "unless-stopped"}
    # the network NetworkMode names goes in at create time, with the aliases but not the old container's id
    assert body["HostConfig"]["NetworkMode"] == "p_lan_xc90"
    assert body["NetworkingConfig"] == {
        "EndpointsConfig": {"p_lan_xc90": {"Aliases": ["p-xc90-gnss_proxy-1", "xc90-gnss_proxy"]}}
    }
    assert rep.extra_networks == [
        ("p_g5", {"Aliases": ["xc90-gnss_proxy"], "IPAMConfig": {"IPv4Address": "172.30.0.9"}})
    ]


def test_a_replacement_with_its_own_command_on_the_host_network() -> None:
    old = _container(NetworkMode="host")
    del old["NetworkSettings"]["Networks"]["p_g5"]
    rep = replacement_config(old, IMAGE, "gps:1", command=["--cid=111", "--nmea_ip=10.0.0.5"], entrypoint=["/gps"])
    assert rep.config["Cmd"] == ["--cid=111", "--nmea_ip=10.0.0.5"]
    assert rep.config["Entrypoint"] == ["/gps"]
    assert rep.config["HostConfig"]["NetworkMode"] == "host"
    assert "NetworkingConfig" not in rep.config and rep.extra_networks == []


def test_a_compose_healthcheck_stays_with_the_service() -> None:
    old = _container()
    old["Config"]["Healthcheck"] = {"Test": ["CMD-SHELL", "test -s /var/lib/cic/x.rec"]}
    rep = replacement_config(old, IMAGE, "other:1")
    assert rep.config["Healthcheck"] == {"Test": ["CMD-SHELL", "test -s /var/lib/cic/x.rec"]}


def test_od4_rates_from_two_health_records() -> None:
    a = {"ts": 10.0, "counters": {"sent": 100, "received": 50, "od4_sent": 7, "can_tx_frames": 3, "ok": True}}
    b = {
        "ts": 12.0,
        "counters": {"sent": 140, "received": 50, "od4_sent": 27, "can_tx_frames": 9, "ok": False},
    }
    assert od4_rates(a, b, 2.0) == {"sent": 20.0, "received": 0.0, "od4_sent": 10.0}
    assert od4_rates(None, b, 2.0) == {} and od4_rates(a, b, 0.0) == {}


def test_the_fleet_plan_of_the_paper_scenario() -> None:
    plan = FleetPlan.from_scenario(REPO / "scenarios" / "astazero.yaml", cid_base=221)
    assert [(v.whoami, v.cid, v.automation, v.path) for v in plan.vehicles] == [
        ("FH16", 221, "human", "south_north"),
        ("XC90", 222, "autonomous", "west_east"),
        ("S90", 223, "autonomous", "north_south"),
    ]
    doc = fleet_compose(plan, law_flags=["--predict"])
    assert len(doc["services"]) == 1 + 3 * 7
    assert "--predict" in doc["services"]["s90-controller"]["command"]
    assert project_name("Fleet of AstaZero!") == "fleet-of-astazero"
    with pytest.raises(DeployError, match="outside 1..254"):
        FleetPlan.from_scenario(REPO / "scenarios" / "astazero.yaml", cid_base=253)


def test_the_sites_plan_assigns_the_vehicles_to_the_sites_in_turn() -> None:
    scenario = REPO / "scenarios" / "astazero.yaml"
    plan = FleetPlan.from_scenario(scenario, sites=2)
    assert plan.sites == ("e1", "e2")
    assert [(v.whoami, v.site) for v in plan.vehicles] == [("FH16", "e1"), ("XC90", "e2"), ("S90", "e1")]
    doc = fleet_compose(plan)
    assert len(doc["services"]) == 1 + 2 + 3 * 7  # nats, a Hermes per site, the vehicles
    assert "hermes" not in doc["services"] and "g5" not in doc["networks"]
    assert set(doc["services"]["s90-comm_5g"]["networks"]) == {"lan_s90", "g5_e1"}
    assert doc["services"]["s90-comm_5g"]["depends_on"] == ["hermes-e1"]
    # more sites than vehicles: the last one has none, and still follows the intersection
    assert [v.site for v in FleetPlan.from_scenario(scenario, sites=4).vehicles] == ["e1", "e2", "e3"]
    assert FleetPlan.from_scenario(scenario).sites == ()
    with pytest.raises(DeployError, match="--sites"):
        FleetPlan.from_scenario(scenario, sites=-1)
    with pytest.raises(DeployError, match="--sites"):
        FleetPlan.from_scenario(scenario, sites=17)


def test_without_an_engine_the_tools_say_so(tmp_path: Path) -> None:
    env = dict(os.environ, DOCKER_HOST=f"unix://{tmp_path}/no-such.sock", PYTHONPATH=str(REPO))
    cic = [sys.executable, "-m", "tools.cli"]
    r = subprocess.run([*cic, "vehicle", "status"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no Docker engine" in r.stderr
    r = subprocess.run(
        [*cic, "fleet", "up", str(tmp_path / "none.yaml")], env=env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and "none.yaml" in r.stderr


def test_status_listen_counts_the_lan_traffic_per_sender() -> None:
    """`cic vehicle status --listen ADDR`: envelopes per second per (senderStamp, message), CID 209 on lo."""
    import asyncio

    from odvd import default_message_set
    from odvd.session import OD4Session
    from tools.containers.vehicle import _listen

    ms = default_message_set()

    async def run() -> dict:
        async with OD4Session(209, mcast_if="127.0.0.1", sender_stamp=4) as tx:
            task = asyncio.create_task(_listen(209, "127.0.0.1", 1.0))
            await asyncio.sleep(0.1)
            for _ in range(20):
                tx.send(ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=1.0), sender_stamp=1)
                tx.send(ms.new("cic.LinkStatus", status=1))
                await asyncio.sleep(0.02)
            return await task

    rates = asyncio.run(run())
    assert rates[(1, "opendlv.proxy.GroundSpeedReading")] == pytest.approx(20.0)
    assert rates[(4, "cic.LinkStatus")] == pytest.approx(20.0)


def test_the_first_swap_records_what_compose_ran_and_back_restores_it() -> None:
    from tools.containers.swap import ORIGINAL_LABELS, original_of

    first = replacement_config(_container(), IMAGE, "opendlv:1", command=["--cid=111", "--id=0"])
    labels = first.config["Labels"]
    orig = original_of(labels)
    assert orig.image == "cic:latest"
    assert orig.command == ["gnss-proxy", "--id", "0", "--nmea-tcp", "vehicle-sim:5000"]  # compose's
    assert orig.entrypoint is None  # the cic image's own
    # a second swap (from the OpenDLV container) keeps the record of the first, not of the OpenDLV one
    swapped = _container()
    swapped["Config"] = {**swapped["Config"], "Image": "opendlv:1", "Cmd": ["--cid=111"], "Labels": labels}
    second = replacement_config(swapped, {"Config": {"Labels": {}}}, "opendlv:2")
    assert original_of(second.config["Labels"]) == orig
    # back: compose's image and command, and no trace of the swaps
    back = replacement_config(swapped, {"Config": {}}, orig.image, command=orig.command, restore=True)
    assert back.config["Cmd"] == orig.command and back.config["Image"] == "cic:latest"
    assert not set(ORIGINAL_LABELS) & set(back.config["Labels"])
    assert back.config["Labels"]["com.docker.compose.service"] == "xc90-gnss_proxy"
    # compose had left the image's own command: back gives the image's own, not the swapped one's flags
    own = replacement_config(swapped, {"Config": {}}, "cic:latest", restore=True).config
    assert "Cmd" not in own and "Entrypoint" not in own
    with pytest.raises(DeployError, match="never swapped"):
        original_of(back.config["Labels"])
    with pytest.raises(DeployError, match="docker compose up -d SERVICE"):
        original_of({LABEL_SWAPPED_FROM: "cic:latest"})  # an older record, without the command
    with pytest.raises(DeployError, match="damaged"):
        original_of({**labels, "cic.swapped-from.cmd": "[not json"})
    with pytest.raises(DeployError, match="list of strings"):
        original_of({**labels, "cic.swapped-from.cmd": '{"a": 1}'})
