"""The image and compose files as docker reads them (``docker compose config``: no engine needed)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from .conftest import REPO, compose_or_skip

VEHICLE_SERVICES = {"gnss_proxy", "can_proxy", "comm_5g", "controller", "actuation"}


def _config(tmp: Path, *files: str, env: dict[str, str] | None = None, profile: str | None = None) -> dict:
    """``docker compose config`` of the repo's files, with ``env`` as the project's .env."""
    compose_or_skip()
    proj = tmp / "vehicle"
    proj.mkdir(exist_ok=True)
    for f in files:
        (proj / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / f, proj / f)
    (proj / ".env").write_text("".join(f"{k}={v}\n" for k, v in (env or {}).items()))
    cmd = ["docker", "compose", *sum((["-f", f] for f in files), [])]
    if profile:
        cmd += ["--profile", profile]
    r = subprocess.run([*cmd, "config", "--format", "json"], cwd=proj, capture_output=True, text=True)
    if r.returncode != 0:
        raise AssertionError(r.stderr)
    return json.loads(r.stdout)


def _example_env() -> dict[str, str]:
    env = {}
    for line in (REPO / ".env.example").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            k, _, v = line.partition("=")
            env[k] = v
    return env


def test_dockerfile_builds_offline_from_a_wheelhouse_as_a_non_root_user() -> None:
    text = (REPO / "Dockerfile").read_text()
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11-slim$", text, re.M)
    assert "FROM ${BASE_IMAGE}" in text
    installs = re.findall(r"pip install[^\n]*(?:\\\n[^\n]*)*", text)
    assert installs and all("--no-index" in i for i in installs), installs
    assert re.search(r'^ENTRYPOINT \["cic"\]$', text, re.M)
    assert re.search(r'^HEALTHCHECK .*CMD \["cic", "health"\]$', text, re.M)
    assert "CIC_HEALTH_FILE=" in text
    users = re.findall(r"^USER (\S+)$", text, re.M)
    assert users and users[-1] not in ("root", "0")
    ignore = (REPO / ".dockerignore").read_text()
    assert "wheelhouse/deps/" in ignore and ".venv" not in ignore.replace("!", "")  # everything else excluded


def test_no_package_host_is_written_into_the_build_files() -> None:
    for name in (
        "Dockerfile",
        "scripts/build-wheelhouse",
        "scripts/build-image",
        "docker-compose.yml",
        "deploy/compose.sim.yml",
        "deploy/fleet.yml",
    ):
        text = (REPO / name).read_text()
        urls = [u for u in re.findall(r"https?://[^\s\"')]+", text) if not u.startswith("http://127.0.0.1")]
        assert not urls, f"{name} names {urls}"


def test_the_vehicle_compose_file_with_the_example_env(tmp_path: Path) -> None:
    doc = _config(tmp_path, "docker-compose.yml", env=_example_env())
    services = doc["services"]
    assert set(services) == VEHICLE_SERVICES
    for name, s in services.items():
        assert s["network_mode"] == "host", name  # the OpenDLV convention: the vehicle LAN is the host's
        assert s["labels"]["cic.service"] == name and s["labels"]["cic.vehicle"] == "XC90"
        assert s["environment"]["CIC_CID"] == "111"
        assert s["command"][0].replace("-", "_") == name
    assert services["can_proxy"]["environment"]["CIC_CAN_INTERFACE"] == "socketcan"
    assert services["actuation"]["environment"]["CIC_CAN_CHANNEL"] == "can0"
    assert services["comm_5g"]["environment"]["CIC_HERMES"].startswith("ws://")
    assert services["gnss_proxy"]["command"][-4:] == ["--nmea-serial", "/dev/gnss", "--baud", "115200"]
    assert services["gnss_proxy"]["devices"][0]["source"] == "/dev/ttyACM0"


def test_the_vehicle_compose_file_names_a_missing_setting(tmp_path: Path) -> None:
    env = _example_env()
    del env["CID"]
    with pytest.raises(AssertionError, match="CID"):
        _config(tmp_path, "docker-compose.yml", env=env)


def test_the_simulated_hardware_override(tmp_path: Path) -> None:
    doc = _config(tmp_path, "docker-compose.yml", "deploy/compose.sim.yml", env=_example_env(), profile="hermes")
    services = doc["services"]
    assert set(services) == VEHICLE_SERVICES | {"vehicle_sim", "hermes"}
    for name, s in services.items():
        assert "network_mode" not in s and set(s["networks"]) == {"lan"}, name  # off the host network
    assert doc["networks"]["lan"].get("internal") is not True  # udp_multicast needs a default route
    for name in ("can_proxy", "actuation", "vehicle_sim"):
        assert services[name]["environment"]["CIC_CAN_INTERFACE"] == "udp_multicast"
    assert services["gnss_proxy"]["command"][-2:] == ["--nmea-tcp", "vehicle_sim:5000"]
    assert not services["gnss_proxy"].get("devices")
    assert services["hermes"]["ports"][0]["host_ip"] == "127.0.0.1"
    # .env.example as it is: the simulated vehicle's Hermes is the local one, not HERMES_URL's 127.0.0.1,
    # which inside the bridge network is the comm_5g container itself
    assert services["comm_5g"]["environment"]["CIC_HERMES"] == "ws://hermes:8080/v1/vehicles"
    elsewhere = _example_env() | {"SIM_HERMES_URL": "wss://edge.example.test/v1/vehicles"}
    doc = _config(tmp_path, "docker-compose.yml", "deploy/compose.sim.yml", env=elsewhere)
    assert doc["services"]["comm_5g"]["environment"]["CIC_HERMES"] == "wss://edge.example.test/v1/vehicles"


def test_the_fleet_file_is_what_the_scenario_generates(tmp_path: Path) -> None:
    out = tmp_path / "fleet.yml"
    subprocess.run(
        [sys.executable, "-m", "tools.cli", "fleet", "compose", "scenarios/astazero.yaml", "-o", str(out)],
        cwd=REPO,
        check=True,
    )
    assert out.read_text().replace(str(out), "deploy/fleet.yml") == (REPO / "deploy" / "fleet.yml").read_text(), (
        "deploy/fleet.yml is stale: cic fleet compose scenarios/astazero.yaml -o deploy/fleet.yml"
    )


def test_the_fleet_keeps_multicast_inside_each_vehicle(tmp_path: Path) -> None:
    doc = yaml.safe_load((REPO / "deploy" / "fleet.yml").read_text())
    services, networks = doc["services"], doc["networks"]
    assert networks["g5"] == {"internal": True}
    lans = {n for n in networks if n.startswith("lan_")}
    assert lans == {"lan_fh16", "lan_xc90", "lan_s90"}
    cids = {}
    for name, s in services.items():
        nets = set(s["networks"])
        assert "network_mode" not in s, name
        kind = s["labels"]["cic.service"]
        if kind == "hermes":
            assert nets == {"g5", "edge"}
            assert s["ports"] == ["127.0.0.1:${CIC_HERMES_PORT:-8080}:8080"]
            continue
        vehicle = s["labels"]["cic.vehicle"]
        lan = f"lan_{vehicle.lower()}"
        # only comm_5g reaches the 5G network; nothing else leaves its vehicle's LAN
        assert nets == ({lan, "g5"} if kind == "comm_5g" else {lan}), name
        assert "ports" not in s, name
        if "--cid" in s["command"]:
            cids.setdefault(vehicle, set()).add(s["command"][s["command"].index("--cid") + 1])
    assert all(len(c) == 1 for c in cids.values()) and len({c.pop() for c in cids.values()}) == 3
    assert "--dry-run" in services["fh16-actuation"]["command"]  # the human-driven truck is never commanded
    assert "--dry-run" not in services["xc90-actuation"]["command"]
    # docker accepts it
    compose_or_skip()
    r = subprocess.run(
        ["docker", "compose", "-f", str(REPO / "deploy" / "fleet.yml"), "config", "-q"], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
