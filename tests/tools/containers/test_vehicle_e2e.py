"""One vehicle as a lab runs it: ``docker compose up`` of docker-compose.yml with the simulated hardware.

The repo's docker-compose.yml and deploy/compose.sim.yml, the .env of .env.example (the XC90) with only
the image, the project name and Hermes' host port changed, and the override's local Hermes
(``--profile hermes``), which is comm_5g's Hermes with the example as it is: every service comes up
healthy, gnss_proxy has a fix from the simulator, comm_5g's link is active, and Hermes' monitor shows the
XC90 driving.  Torn down at the end, also on failure.
"""

from __future__ import annotations

import asyncio
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tools.containers.engine import find_containers, health_of, read_health_record
from tools.net import free_port

from .conftest import REPO
from .monitor import watch

pytestmark = [pytest.mark.docker, pytest.mark.timeout(600)]

PROJECT = "cic-vehicle-test"


def test_one_simulated_vehicle_with_docker_compose_up(cic_image: str, docker_client: Any, tmp_path: Path) -> None:
    proj = tmp_path / "xc90"
    (proj / "deploy").mkdir(parents=True)
    shutil.copy(REPO / "docker-compose.yml", proj)
    shutil.copy(REPO / "deploy" / "compose.sim.yml", proj / "deploy")
    shutil.copytree(REPO / "scenarios", proj / "scenarios")
    port = free_port()
    # .env.example as it is, then what this machine needs: the image under test, a project name and a free
    # port of its own (other tests may run), a shorter start delay
    env = (REPO / ".env.example").read_text()
    env += f"\nCIC_IMAGE={cic_image}\nCOMPOSE_PROJECT_NAME={PROJECT}\nHERMES_PORT={port}\nSIM_START_DELAY=2\n"
    (proj / ".env").write_text(env)
    compose = [
        "docker",
        "compose",
        "-f",
        "docker-compose.yml",
        "-f",
        "deploy/compose.sim.yml",
        "--profile",
        "hermes",
    ]
    try:
        t0 = time.monotonic()
        r = subprocess.run([*compose, "up", "-d"], cwd=proj, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        pending: list[str] = []
        while time.monotonic() - t0 < 150:
            cs = find_containers(docker_client, project=PROJECT)
            pending = [c.name for c in cs if health_of(c.attrs) != "healthy"]
            if len(cs) == 7 and not pending:
                break
            time.sleep(2)
        assert not pending and len(cs) == 7, f"not healthy: {pending}"
        print(f"docker compose up (simulated XC90 + Hermes): healthy after {time.monotonic() - t0:.0f} s")
        by = {c.labels["cic.service"]: c for c in cs}
        assert all(c.labels.get("cic.vehicle") == "XC90" for k, c in by.items() if k != "hermes")
        assert (read_health_record(by["gnss_proxy"]) or {}).get("detail") == "fix"
        assert "1 of 1 Hermes link(s) active" in (read_health_record(by["comm_5g"]) or {}).get("detail", "")
        url = f"ws://127.0.0.1:{port}/v1/monitor"
        a = asyncio.run(watch(url, {}, seconds=1.0, timeout=30)).seen["XC90"]
        time.sleep(2.0)
        b = asyncio.run(watch(url, {}, seconds=1.0, timeout=30)).seen["XC90"]
        assert a["active"] and not b["inputsStale"] and b["pathPosition"] > a["pathPosition"] + 5.0
        r = subprocess.run(
            [sys.executable, "-m", "tools.cli", "vehicle", "--project", PROJECT, "status"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 0 and "XC90" in r.stdout, r.stdout + r.stderr
        assert "1 of 1 Hermes link(s) active" in r.stdout, r.stdout
    finally:
        subprocess.run([*compose, "down", "-t", "10", "--remove-orphans"], cwd=proj, capture_output=True, timeout=180)
        label = f"com.docker.compose.project={PROJECT}"
        left = [c.name for c in docker_client.containers.list(all=True, filters={"label": label})]
        assert not left, f"teardown left {left}"
