"""One vehicle as a lab runs it: ``docker compose up`` of docker-compose.yml with the simulated hardware.

The repo's docker-compose.yml and deploy/compose.sim.yml, the .env of .env.example (the XC90) with only
the image, the project name, Hermes' host port and the simulator's start delay changed (and, in the
vehicle's own copy of the scenario, XC90 farther out and slower, so that it is still approaching through
the swaps), and the override's local Hermes
(``--profile hermes``), which is comm_5g's Hermes with the example as it is: every service comes up
healthy, gnss_proxy has a fix from the simulator, comm_5g's link is active, and Hermes' monitor shows the
XC90 driving.  Then gnss_proxy is swapped for the real OpenDLV one (scripts/build-opendlv-image) and back
with ``cic vehicle swap``, with Hermes' monitor followed throughout: XC90 stays fresh and moving, with no
stale stretch longer than the swap.  Torn down at the end, also on failure.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml
from websockets.asyncio.client import connect

from tools.containers.engine import find_containers, health_of, read_health_record
from tools.net import free_port

from .conftest import REPO
from .monitor import watch

pytestmark = [pytest.mark.docker, pytest.mark.timeout(600)]

PROJECT = "cic-vehicle-test"


@dataclass
class Sample:
    t: float  # this process's monotonic clock
    fresh: bool  # XC90 at Hermes: active, with fresh inputs
    position: float | None


async def _follow(url: str, whoami: str, samples: list[Sample], stop: asyncio.Event) -> None:
    """Every traffic update of ``whoami``'s intersection on Hermes' monitor until ``stop`` (the monitor gets
    every intersection's): is ``whoami`` there, active, with fresh inputs."""
    group: str | None = None
    async with connect(url, open_timeout=20, max_size=2**22) as ws:
        while not stop.is_set():
            try:
                doc = json.loads(await asyncio.wait_for(ws.recv(), timeout=0.5))
            except TimeoutError:
                continue
            v = next((v for v in doc.get("vehicles", []) if v.get("whoami") == whoami), None)
            if group is None and v is not None:
                group = doc.get("intersection")
            if group is None or doc.get("intersection") != group:
                continue
            fresh = v is not None and bool(v.get("active")) and not v.get("inputsStale")
            samples.append(Sample(time.monotonic(), fresh, None if v is None else v.get("pathPosition")))


def _longest_stale(samples: list[Sample]) -> float:
    """The longest time between two fresh samples (or from a fresh one to a stale end)."""
    longest, last = 0.0, samples[0].t
    for s in samples:
        if s.fresh:
            longest, last = max(longest, s.t - last), s.t
    return max(longest, samples[-1].t - last)


async def _swap_watched(
    cmd: list[str], url: str, after_s: float
) -> tuple[subprocess.CompletedProcess[str], float, list[Sample]]:
    """Run ``cic vehicle swap`` while following the monitor (from before it until ``after_s`` s after)."""
    samples: list[Sample] = []
    stop = asyncio.Event()
    follower = asyncio.create_task(_follow(url, "XC90", samples, stop))
    await asyncio.sleep(1.0)
    t0 = time.monotonic()
    proc = await asyncio.create_subprocess_exec(
        *cmd, cwd=REPO, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    out, err = await asyncio.wait_for(proc.communicate(), timeout=300)
    took = time.monotonic() - t0
    await asyncio.sleep(after_s)
    stop.set()
    await follower
    rc = proc.returncode if proc.returncode is not None else -1
    return subprocess.CompletedProcess(cmd, rc, out.decode(), err.decode()), took, samples


def test_one_simulated_vehicle_with_docker_compose_up(
    cic_image: str, opendlv_gnss_image: str, docker_client: Any, tmp_path: Path
) -> None:
    proj = tmp_path / "xc90"
    (proj / "deploy").mkdir(parents=True)
    shutil.copy(REPO / "docker-compose.yml", proj)
    shutil.copy(REPO / "deploy" / "compose.sim.yml", proj / "deploy")
    shutil.copytree(REPO / "scenarios", proj / "scenarios")
    # the vehicle's own copy of the paper scenario: XC90 farther out and slower (290 m at 5 m/s, not 235 at
    # 9.7), so that it is still approaching through both swaps below
    doc = yaml.safe_load((proj / "scenarios" / "astazero.yaml").read_text())
    xc90 = next(v for v in doc["vehicles"] if v["whoami"] == "XC90")
    xc90.update(p0=-290.0, v0=5.0)
    (proj / "scenarios" / "astazero.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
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

        # the real OpenDLV GNSS proxy in gnss_proxy's place, fed by the simulator's NMEA (libcluon's TCP client
        # takes an IPv4 address only), on the vehicle's bridge network; then back to ours
        nets = by["vehicle_sim"].attrs["NetworkSettings"]["Networks"]
        sim_ip = next(iter(nets.values()))["IPAddress"]
        vehicle = [sys.executable, "-m", "tools.cli", "vehicle", "--project", PROJECT]
        flags = ["--cid=111", "--id=0", f"--nmea_ip={sim_ip}", "--nmea_port=5000"]
        swap = [*vehicle, "swap", "gnss_proxy", opendlv_gnss_image, "--timeout", "60", "--command", *flags]
        r, took, samples = asyncio.run(_swap_watched(swap, url, after_s=4.0))
        assert r.returncode == 0, r.stdout + r.stderr
        real = find_containers(docker_client, project=PROJECT, service="gnss_proxy")[0]
        assert real.attrs["Config"]["Image"] == opendlv_gnss_image and real.status == "running"
        assert real.attrs["Config"]["Cmd"] == flags
        gap = _longest_stale(samples)
        print(f"swap to {opendlv_gnss_image}: {took:.1f} s; the longest stale stretch at Hermes {gap:.2f} s")
        assert gap <= took, f"XC90 stale at Hermes for {gap:.1f} s, longer than the swap ({took:.1f} s)"
        end = [s for s in samples if s.t > samples[-1].t - 3.0]
        trace = [(round(x.t - samples[0].t, 1), x.fresh, x.position) for x in samples[::10]]
        assert all(s.fresh for s in end), f"XC90 not fresh at Hermes after the swap: {trace}"
        assert end[-1].position is not None and end[0].position is not None
        assert end[-1].position > end[0].position + 5.0  # moving, on the real proxy's positions alone

        r, took, samples = asyncio.run(_swap_watched([*vehicle, "swap", "gnss_proxy", "--back"], url, after_s=4.0))
        assert r.returncode == 0, r.stdout + r.stderr
        ours = find_containers(docker_client, project=PROJECT, service="gnss_proxy")[0]
        assert ours.attrs["Config"]["Image"] == cic_image and health_of(ours.attrs) == "healthy"
        assert ours.attrs["Config"]["Cmd"][:3] == ["gnss-proxy", "--id", "0"]
        assert not any(k.startswith("cic.swapped-from") for k in ours.labels)
        assert (read_health_record(ours) or {}).get("detail") == "fix"
        gap = _longest_stale(samples)
        print(f"swap back: {took:.1f} s; the longest stale stretch at Hermes {gap:.2f} s")
        assert gap <= took and all(s.fresh for s in samples if s.t > samples[-1].t - 3.0)
    finally:
        subprocess.run([*compose, "down", "-t", "10", "--remove-orphans"], cwd=proj, capture_output=True, timeout=180)
        label = f"com.docker.compose.project={PROJECT}"
        left = [c.name for c in docker_client.containers.list(all=True, filters={"label": label})]
        assert not left, f"teardown left {left}"
