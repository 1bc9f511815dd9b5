"""One simulated vehicle closed on one machine: vehicle_sim, gnss_proxy, can_proxy and actuation as real
``cic`` processes, CAN over python-can's ``udp_multicast``, OD4 on 127.0.0.1.

This runs inside a private network namespace (``udp_multicast`` cannot pin an interface; see test_netns.py).
The test itself stands in for the controller: it sends the GroundAccelerationRequest /
GroundDecelerationRequest a controller would, and checks that the speed can_proxy reports from the
simulator's wheel-speed frames follows.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from odvd.session import OD4Session
from tests.support.devices import NETNS_CAN_GROUP, Collected, wait_for

REPO = Path(__file__).resolve().parents[3]
CIC = [sys.executable, "-c", "import sys; from tools.cli import main; sys.exit(main())"]
LO = "127.0.0.1"
SPEED = "opendlv.proxy.GroundSpeedReading"


class Fleet:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, *args: str) -> Path:
        health = self.tmp / f"{name}.json"
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115 (closed with the process)
        self.procs[name] = subprocess.Popen(
            [*CIC, name, *args, f"--health-file={health}"], cwd=REPO, stdout=log, stderr=subprocess.STDOUT
        )
        return health

    def health(self, name: str) -> dict[str, Any] | None:
        try:
            return json.loads((self.tmp / f"{name}.json").read_text())
        except (OSError, ValueError):
            return None

    def logs(self) -> str:
        return "\n".join(f"--- {n}\n" + (self.tmp / f"{n}.log").read_text(errors="replace")[-3000:] for n in self.procs)

    def stop(self) -> dict[str, int | None]:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        rcs = {}
        for n, p in self.procs.items():
            try:
                rcs[n] = p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                rcs[n] = p.wait(5)
        return rcs


@pytest.fixture
def fleet(tmp_path: Path) -> Iterator[Fleet]:
    f = Fleet(tmp_path)
    yield f
    f.stop()


async def test_commanded_deceleration_slows_the_simulated_vehicle(
    in_netns: None, fleet: Fleet, cid: int, od4_listener: tuple[OD4Session, Collected], scenario_path: str
) -> None:
    od4, col = od4_listener
    can = ["--can-interface=udp_multicast", f"--can-channel={NETNS_CAN_GROUP}", "--can-option=port=43190"]
    od4_args = [f"--cid={cid}", f"--mcast-if={LO}"]
    fleet.start("vehicle-sim", f"--scenario={scenario_path}", "--vehicle=XC90", "--nmea-tcp-port=0", *can)
    assert await wait_for(
        lambda: (fleet.health("vehicle-sim") or {}).get("counters", {}).get("nmea_tcp_port"), timeout=20.0
    ), fleet.logs()
    nmea_port = fleet.health("vehicle-sim")["counters"]["nmea_tcp_port"]  # type: ignore[index]
    fleet.start("gnss-proxy", *od4_args, "--id=0", f"--nmea-tcp={LO}:{nmea_port}")
    fleet.start("can-proxy", *od4_args, "--id=1", *can)
    fleet.start("actuation", *od4_args, "--id=2", "--start-disarmed", *can)

    def can_speeds() -> list[float]:
        return [m.groundSpeed for m, _ in col.of(SPEED, 1)]

    assert await wait_for(lambda: len(can_speeds()) > 20 and len(col.of(SPEED, 0)) > 3, timeout=20.0), fleet.logs()
    assert await wait_for(lambda: bool(col.of("cic.ActuationStatus", 2)), timeout=10.0), fleet.logs()
    assert col.of("cic.ActuationStatus", 2)[-1][0].state == 1  # started disarmed: the vehicle holds its speed
    assert can_speeds()[-1] == pytest.approx(9.7, abs=0.01)

    async def request(name: str, field: str, value: float, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            od4.send(od4.messages.new(name, **{field: value}))
            await asyncio.sleep(0.02)

    # the controller's part: arm, hold (acceleration 0), then brake at 2 m/s^2
    od4.send(od4.messages.new("opendlv.proxy.SwitchStateRequest", state=1), sender_stamp=2)
    await request("opendlv.proxy.GroundAccelerationRequest", "groundAcceleration", 0.0, 0.6)
    assert col.of("cic.ActuationStatus", 2)[-1][0].state == 0
    v_hold = can_speeds()[-1]
    assert v_hold == pytest.approx(9.7, abs=0.02)
    t_brake = time.time()
    await request("opendlv.proxy.GroundDecelerationRequest", "groundDeceleration", 2.0, 1.5)
    after = [(env.sample.to_float(), m.groundSpeed) for m, env in col.of(SPEED, 1) if env.sample.to_float() > t_brake]
    v_end = after[-1][1]
    # 1.5 s at up to 2 m/s^2, less the jerk ramp (0.4 s) and the 0.3 s actuator lag: about 2.3 m/s slower
    assert 6.5 < v_end < 8.2, (v_hold, v_end)
    speeds = [v for _, v in after]
    assert all(b <= a + 0.01 for a, b in zip(speeds, speeds[1:], strict=False))  # it only slows down
    # the GNSS speed over ground from the simulator's NMEA tells the same story
    gnss_end = col.of(SPEED, 0)[-1][0].groundSpeed
    assert gnss_end == pytest.approx(v_end, abs=0.5)
    acc = [m.accelerationX for m, env in col.of("opendlv.proxy.AccelerationReading", 1)][-5:]
    assert all(-2.05 < a < -1.0 for a in acc)
    rcs = fleet.stop()
    assert rcs == {"vehicle-sim": 0, "gnss-proxy": 0, "can-proxy": 0, "actuation": 0}, fleet.logs()
