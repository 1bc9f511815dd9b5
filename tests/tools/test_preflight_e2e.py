"""``cic vehicle check`` against live demo vehicles: Hermes and two vehicles' services as ``cic demo`` starts
them (all on 127.0.0.1), then faults injected through vehicle_sim's control socket and by stopping actuation.

The autonomous XC90 (CID 217, armed) takes the faults; the human-driven FH16 (CID 218, its actuation in dry
run) stands parked just past the intersection and must pass as it is: a human-driven vehicle's pre-flight.
The vehicles are started once for the module.  Each case runs the check as a user does (``cic vehicle check``
in its own process) and restores what it broke; each case first waits for the vehicle to be healthy, and
asserts that it is.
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
CID = 217  # deploy/demo test range 190-230 (the demo tests use 200-209, the fleet 221-223); FH16: 218
WHOAMI = "XC90"
HUMAN = "FH16"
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
    whoami: str
    cid: int
    path: str | None  # --path of the check (None: the check matches it by position and heading)

    def child_pid(self, name: str) -> int:
        return next(c.pid for c in self.demo.procs.children if c.name == f"{self.whoami}-{name}")

    def logs(self) -> str:
        return "\n".join(f"--- {c.name}\n{c.tail(8)}" for c in self.demo.procs.children)


def _scenario(tmp: Path) -> Path:
    """The paper's scenario with XC90, slow enough to stay on its path for the whole module, and FH16 parked
    past the conflict area (it has crossed: no platoon member, so XC90 drives as if alone).  A scenario's
    vehicles start inside the cooperation zone, so FH16 cannot be parked outside it."""
    doc = yaml.safe_load((REPO / "scenarios" / "astazero.yaml").read_text())
    doc["intersection"] = str(REPO / "scenarios" / "astazero-intersection.yaml")
    xc90 = next(v for v in doc["vehicles"] if v["whoami"] == WHOAMI)
    xc90.update(p0=-280.0, v0=6.0)  # 680 m of path ahead: about two minutes
    fh16 = next(v for v in doc["vehicles"] if v["whoami"] == HUMAN)
    assert fh16["automation"] == "human"
    fh16.update(p0=60.0, v0=0.0)  # its rear 52 m past the conflict area's exit (7.7 m): idle, crossed
    doc["vehicles"] = [xc90, fh16]  # CIDs 217, 218
    path = tmp / "two-vehicles.yaml"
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
def vehicles(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Vehicle]]:
    tmp = tmp_path_factory.mktemp("preflight")
    scenario_file = _scenario(tmp)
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
        yield {
            v.whoami: Vehicle(
                demo,
                plan.intersection_file,
                _control_port(plan.health_file(f"{v.whoami}-vehicle_sim")),
                v.whoami,
                v.cid,
                "west_east" if v.whoami == WHOAMI else None,
            )
            for v in plan.vehicles
        }
    finally:
        demo.procs.stop_all()


@pytest.fixture
def vehicle(vehicles: dict[str, Vehicle]) -> Vehicle:
    """XC90, autonomous and armed; it takes the faults."""
    return vehicles[WHOAMI]


def healthy(v: Vehicle) -> Run:
    """The check once it passes (each case starts from a healthy vehicle: the one before restored it)."""
    run = check_until(v, lambda r: r.rc == 0)
    assert run.rc == 0, f"{v.whoami} not healthy to start with:\n{run.text}{v.logs()}"
    return run


def check(v: Vehicle) -> Run:
    cmd = [
        sys.executable,
        "-m",
        "tools.cli",
        "vehicle",
        "check",
        "--cid",
        str(v.cid),
        "--intersection",
        str(v.intersection),
        *(["--path", v.path] if v.path else []),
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
    healthy(vehicle)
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
    healthy(vehicle)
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
    healthy(vehicle)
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


def test_a_driver_override_fails_the_actuation_line_until_re_armed(vehicle: Vehicle) -> None:
    healthy(vehicle)
    control(vehicle, "driver override on")
    try:
        time.sleep(0.5)
        run = check(vehicle)
    finally:
        control(vehicle, "driver override off")
        control(vehicle, "driver enable off")  # off -> on re-arms the actuation (vehicle_sim's control socket)
        time.sleep(0.1)
        control(vehicle, "driver enable on")
    print(run.text)
    assert run.rc == 1
    assert run.lines["actuation"] == "FAIL disarmed: driver override", run.text
    assert run.ok("gnss fix") and run.ok("speed") and run.ok("5g link"), run.text
    again = check_until(vehicle, lambda r: r.ok("actuation"), timeout=10.0)
    assert again.ok("actuation") and again.lines["actuation"].startswith("ok armed, watchdog fed"), again.text


def test_a_parked_human_driven_vehicle_passes_with_its_dry_run_actuation(vehicles: dict[str, Vehicle]) -> None:
    """FH16's controller requests nothing, so its dry-run actuation's watchdog has tripped: that is expected.
    Without --path, the check tells south_north from north_south (the same road) by the GNSS heading."""
    truck = vehicles[HUMAN]
    run = healthy(truck)
    print(run.text)
    assert run.lines["actuation"].startswith(
        "ok dry run, human-driven (controller idle, no requests sent): no requests expected"
    ), run.text
    assert run.lines["on path"].startswith("ok 0.0 m from south_north, path position 60.0 m"), run.text
    assert run.lines["on path"].endswith("(by position and GNSS heading)"), run.text
    assert "CAN 0.00 m/s, GNSS 0.00 m/s" in run.lines["speed"], run.text
