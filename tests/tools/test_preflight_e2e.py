"""``cic vehicle check`` against a live demo vehicle: Hermes and one vehicle's services as ``cic demo`` starts
them (all on 127.0.0.1), then faults injected through vehicle_sim's control socket and by stopping actuation.

The vehicle is started once for the module.  Each case runs the check as a user does (``cic vehicle check``
in its own process) and restores what it broke; the next case first waits for the vehicle to be healthy again.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from services.common.scenario import Scenario
from services.controller.law import ROBUST_LAW
from tools.demo.main import Demo
from tools.demo.plan import plan_demo

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parents[2]
CID = 217  # deploy/demo test range 190-230 (the demo tests use 200-209, the fleet 221-223)
WHOAMI = "XC90"
CHECK_SECONDS = 2.0
READY_TIMEOUT_S = 30.0  # real seconds for comm_5g to subscribe and estimate its clock offset


@dataclass
class Run:
    rc: int
    lines: dict[str, str]  # check name -> "ok"/"FAIL" and its reason
    text: str

    def ok(self, name: str) -> bool:
        return self.lines[name].startswith("ok")


@dataclass
class Vehicle:
    demo: Demo
    intersection: Path
    control_port: int

    def child_pid(self, name: str) -> int:
        return next(c.pid for c in self.demo.procs.children if c.name == f"{WHOAMI}-{name}")

    def logs(self) -> str:
        return "\n".join(f"--- {c.name}\n{c.tail(8)}" for c in self.demo.procs.children)


def _one_vehicle_scenario(tmp: Path) -> Path:
    """The paper's scenario with XC90 alone, slow enough to stay on its path for the whole module."""
    doc = yaml.safe_load((REPO / "scenarios" / "astazero.yaml").read_text())
    doc["intersection"] = str(REPO / "scenarios" / "astazero-intersection.yaml")
    xc90 = next(v for v in doc["vehicles"] if v["whoami"] == WHOAMI)
    xc90.update(p0=-280.0, v0=6.0)  # 680 m of path ahead: about two minutes
    doc["vehicles"] = [xc90]
    path = tmp / "one-vehicle.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def _control_port(health_file: Path, timeout: float = 10.0) -> int:
    """vehicle_sim's control port, from its health record (0 until the socket listens)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with contextlib.suppress(OSError, ValueError, KeyError):
            port = int(json.loads(health_file.read_text())["counters"]["control_port"])
            if port:
                return port
        time.sleep(0.1)
    raise AssertionError(f"no control port in {health_file}")


@pytest.fixture(scope="module")
def vehicle(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Vehicle]:
    tmp = tmp_path_factory.mktemp("preflight")
    scenario_file = _one_vehicle_scenario(tmp)
    scenario = Scenario.load(scenario_file)
    plan = plan_demo(
        scenario, scenario_file, tmp / "demo", cid_base=CID, time_scale=1.0, port=0, law_overrides=dict(ROBUST_LAW)
    )
    demo = Demo(argparse.Namespace(verbose=False), scenario, plan)

    async def up() -> None:
        await demo.start_hermes()
        await demo.start_vehicles()

    try:
        asyncio.run(up())
        yield Vehicle(demo, plan.intersection_file, _control_port(plan.health_file(f"{WHOAMI}-vehicle_sim")))
    finally:
        demo.procs.stop_all()


def check(v: Vehicle) -> Run:
    cmd = [
        sys.executable,
        "-m",
        "tools.cli",
        "vehicle",
        "check",
        "--cid",
        str(CID),
        "--intersection",
        str(v.intersection),
        "--path",
        "west_east",
        "--mcast-if",
        "127.0.0.1",
        "--seconds",
        f"{CHECK_SECONDS:g}",
    ]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=30)
    lines = {}
    for line in p.stdout.splitlines()[:-1]:  # the last line is the summary
        status, rest = line.split(None, 1)
        name, reason = rest.split("  ", 1)
        lines[name.strip()] = f"{status} {reason.strip()}"
    return Run(p.returncode, lines, p.stdout + p.stderr)


def check_until(v: Vehicle, done: Callable[[Run], bool], timeout: float = READY_TIMEOUT_S) -> Run:
    """Run the check until ``done`` holds for its result (or time is up: the last result)."""
    end = time.monotonic() + timeout
    while True:
        run = check(v)
        if done(run) or time.monotonic() > end:
            return run


def control(v: Vehicle, command: str) -> None:
    with socket.create_connection(("127.0.0.1", v.control_port), timeout=5) as s:
        s.sendall(command.encode() + b"\n")
        reply = json.loads(s.makefile().readline())
    assert reply.get("ok"), (command, reply)


def test_a_healthy_demo_vehicle_passes_every_check(vehicle: Vehicle) -> None:
    t0 = time.monotonic()
    run = check_until(vehicle, lambda r: r.rc == 0)
    print(f"all checks ok {time.monotonic() - t0:.1f} s after the vehicle was up:\n{run.text}")
    assert run.rc == 0, run.text + vehicle.logs()
    assert list(run.lines) == ["gnss fix", "on path", "speed", "actuation", "5g link", "subscription", "clock"]
    assert all(v.startswith("ok ") for v in run.lines.values()), run.text
    assert "Hermes accepted: nodeId " in run.lines["subscription"]
    assert "state RTT " in run.lines["5g link"] and "from west_east" in run.lines["on path"]
    assert run.text.splitlines()[-1].startswith("ok: 7 of 7 checks passed")


def test_a_gnss_dropout_fails_the_gnss_line(vehicle: Vehicle) -> None:
    check_until(vehicle, lambda r: r.rc == 0)
    control(vehicle, "fault gnss-dropout on")
    try:
        time.sleep(0.5)
        run = check(vehicle)
    finally:
        control(vehicle, "fault gnss-dropout off")
    print(run.text)
    assert run.rc == 1
    assert run.lines["gnss fix"].startswith("FAIL "), run.text
    assert "ago (limit 1 s)" in run.lines["gnss fix"] or "no GeodeticWgs84Reading" in run.lines["gnss fix"]
    assert run.lines["on path"] == "FAIL no fresh, plausible GNSS fix to place the vehicle"
    assert run.ok("actuation") and run.ok("subscription"), run.text


def test_can_silence_fails_the_speed_line(vehicle: Vehicle) -> None:
    check_until(vehicle, lambda r: r.rc == 0)
    control(vehicle, "fault can-silence on")
    try:
        time.sleep(0.5)
        run = check(vehicle)
    finally:
        control(vehicle, "fault can-silence off")
    print(run.text)
    assert run.rc == 1
    assert run.lines["speed"].startswith("FAIL "), run.text
    assert "CAN GroundSpeedReading (senderStamp 1)" in run.lines["speed"]
    assert run.ok("gnss fix") and run.ok("on path") and run.ok("subscription"), run.text


def test_a_stopped_actuation_fails_the_actuation_line(vehicle: Vehicle) -> None:
    check_until(vehicle, lambda r: r.rc == 0)
    group = os.getpgid(vehicle.child_pid("actuation"))
    os.killpg(group, signal.SIGSTOP)
    try:
        time.sleep(0.5)
        run = check(vehicle)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(group, signal.SIGCONT)
    print(run.text)
    assert run.rc == 1
    assert run.lines["actuation"].startswith("FAIL "), run.text
    assert "stopped: latest ActuationStatus" in run.lines["actuation"] or "no cic.ActuationStatus" in run.text
    assert run.ok("gnss fix") and run.ok("speed") and run.ok("5g link"), run.text
    # and it comes back
    again = check_until(vehicle, lambda r: r.ok("actuation"), timeout=10.0)
    assert again.ok("actuation"), again.text
