"""One back-to-back suite for can_proxy and actuation over every CAN back-end this machine has.

``virtual`` runs everywhere; ``udp_multicast`` inside a private network namespace (test_netns.py);
``socketcan`` on vcan0 in the CI VM.  Every case uses real python-can buses, real OD4 sessions on 127.0.0.1
(CIDs 160-189) and the shipped DBC.  Nothing is mocked.
"""

from __future__ import annotations

import asyncio
import subprocess
import time
from typing import Any

import can
import pytest

from odvd.session import OD4Session
from services.actuation.core import ActuationLimits
from services.actuation.service import Actuation
from services.can_proxy.service import CanProxy
from services.common.canbus.mapping import CanMapping
from services.common.canbus.port import CAN_ERR_BUSOFF, CAN_ERR_CRTL, CanBusConfig, CanPort
from tests.support.devices import IN_EMULATED_VM, TIMING_SLACK, Collected, wait_for

M = CanMapping.load()
LO = "127.0.0.1"
WHEELS, DYN, PEDALS, DRIVER, CMD = 0x0B0, 0x0C0, 0x0D0, 0x0E0, 0x0A0


def readings(**values: float) -> list[tuple[int, bytes]]:
    return M.encode_readings(values)


# --- the port itself -----------------------------------------------------------------------------------


async def test_ports_back_to_back(can_bus: CanBusConfig, peer_factory: Any) -> None:
    a = await peer_factory(can_bus)
    b = await peer_factory(can_bus)
    for i in range(50):
        assert a.send(0x100 + i, bytes([i] * (i % 9)))
    assert b.send(0x7FF, b"\x01\x02")
    assert await wait_for(lambda: len(b.of(0x100 + 49)) == 1 and len(a.of(0x7FF)) == 1)
    got = [(m.arbitration_id, bytes(m.data)) for _, m in b.frames if 0x100 <= m.arbitration_id < 0x200]
    assert got == [(0x100 + i, bytes([i] * (i % 9))) for i in range(50)]  # all of them, in order
    assert a.port.counters.tx_frames == 50 and b.port.counters.rx_frames >= 50


# --- can_proxy --------------------------------------------------------------------------------------------


async def _proxy(cid: int, bus: CanBusConfig, sender: int = 1) -> CanProxy:
    proxy = await CanProxy(cid=cid, can=bus, sender_stamp=sender, mcast_if=LO).start()
    assert await proxy.port.wait_open(20.0 if IN_EMULATED_VM else 5.0)
    return proxy


async def test_can_proxy_decodes_through_the_dbc_and_publishes(
    can_bus: CanBusConfig, cid: int, od4_listener: tuple[OD4Session, Collected], peer_factory: Any
) -> None:
    _, col = od4_listener
    vehicle = await peer_factory(can_bus)
    proxy = await _proxy(cid, can_bus, sender=3)
    try:
        before = time.time()
        frames = readings(
            ground_speed=12.5,
            acceleration=-1.75,
            accelerator_pedal=0.2,
            brake_pedal=0.6,
            driver_override=1.0,
            automation_enable=1.0,
        )
        for fid, data in frames:
            vehicle.send(fid, data)
        assert await wait_for(lambda: len(col.of("opendlv.proxy.SwitchStateReading")) == 2)
        assert await wait_for(lambda: len(col.of("opendlv.proxy.PedalPositionReading")) == 2)
        ((spd, env),) = col.of("opendlv.proxy.GroundSpeedReading", 3)
        assert spd.groundSpeed == pytest.approx(12.5, abs=0.003)
        assert before - 0.5 <= env.sample.to_float() <= time.time() + 0.5  # the frame's receive time
        ((acc, _),) = col.of("opendlv.proxy.AccelerationReading", 3)
        assert acc.accelerationX == pytest.approx(-1.75, abs=1e-3)
        ((thr, _),) = col.of("opendlv.proxy.PedalPositionReading", 30)
        ((brk, _),) = col.of("opendlv.proxy.PedalPositionReading", 31)
        assert (thr.position, brk.position) == (pytest.approx(0.2), pytest.approx(0.6))
        ((ovr, _),) = col.of("opendlv.proxy.SwitchStateReading", 3)
        ((ena, _),) = col.of("opendlv.proxy.SwitchStateReading", 31)
        assert (ovr.state, ena.state) == (1, 1)
        assert proxy.counters["decode_errors"] == 0 and proxy.health()[0]
    finally:
        await proxy.close()


async def test_can_proxy_counts_garbage_and_error_frames_and_keeps_valid_traffic(
    can_bus: CanBusConfig, cid: int, od4_listener: tuple[OD4Session, Collected], peer_factory: Any
) -> None:
    _, col = od4_listener
    vehicle = await peer_factory(can_bus)
    proxy = await _proxy(cid, can_bus)
    try:
        ((fid, good),) = readings(ground_speed=5.0)
        vehicle.send(0x321, b"\xde\xad\xbe\xef")  # unknown id
        vehicle.send(0x7FF, b"")  # unknown id, empty
        vehicle.send(WHEELS, good[:3])  # a mapped message that is too short
        vehicle.send(DRIVER, b"")  # and another
        vehicle.port.send_message(can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, data=bytes(8)))
        vehicle.port.send_message(can.Message(arbitration_id=WHEELS, is_remote_frame=True, dlc=8))
        for i in range(20):
            vehicle.send(fid, M.encode_readings({"ground_speed": 5.0 + i})[0][1])
        assert await wait_for(lambda: len(col.of("opendlv.proxy.GroundSpeedReading", 1)) == 20)
        speeds = [m.groundSpeed for m, _ in col.of("opendlv.proxy.GroundSpeedReading", 1)]
        assert speeds == pytest.approx([5.0 + i for i in range(20)], abs=0.003)
        c = proxy.counters
        assert c["unknown_ids"] == 2 and c["decode_errors"] == 2
        assert c["error_frames"] == 1 and c["can_error_frames"] == 1
        assert c["remote_frames"] == 1
        assert c["can_reopens"] == 0  # an ordinary error frame is counted, not a reason to reopen
    finally:
        await proxy.close()


async def test_bus_off_reopens_with_backoff(
    can_bus: CanBusConfig, cid: int, od4_listener: tuple[OD4Session, Collected], peer_factory: Any
) -> None:
    _, col = od4_listener
    vehicle = await peer_factory(can_bus)
    proxy = await _proxy(cid, can_bus)
    try:
        vehicle.port.send_message(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)))
        assert await wait_for(lambda: proxy.counters["can_bus_off"] == 1)
        assert await wait_for(lambda: proxy.counters["can_reopens"] == 1, timeout=3.0)
        ((fid, data),) = readings(ground_speed=7.0)

        def resend() -> bool:
            vehicle.send(fid, data)
            return bool(col.of("opendlv.proxy.GroundSpeedReading", 1))

        assert await wait_for(resend, timeout=3.0, interval=0.05)  # decoding again after the reopen
    finally:
        await proxy.close()


async def test_closed_device_reopens_with_backoff(
    can_backend: str,
    can_bus: CanBusConfig,
    cid: int,
    od4_listener: tuple[OD4Session, Collected],
    peer_factory: Any,
) -> None:
    _, col = od4_listener
    proxy = await _proxy(cid, can_bus)
    try:
        if can_backend == "socketcan":
            # the interface goes down under the open socket (ENETDOWN), then comes back
            subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
            await wait_for(lambda: proxy.counters["can_receive_errors"] >= 1, timeout=3.0)
            subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
        else:
            proxy.port._bus.shutdown()  # the device disappears behind the proxy's back
        assert await wait_for(lambda: proxy.counters["can_receive_errors"] >= 1, timeout=3.0)
        assert await wait_for(lambda: proxy.counters["can_reopens"] >= 1, timeout=5.0)
        vehicle = await peer_factory(can_bus)
        ((fid, data),) = readings(ground_speed=3.0)

        def resend() -> bool:
            vehicle.send(fid, data)
            return bool(col.of("opendlv.proxy.GroundSpeedReading", 1))

        assert await wait_for(resend, timeout=3.0, interval=0.05)
    finally:
        await proxy.close()


@pytest.mark.vcan
async def test_deleted_interface_is_reopened_when_it_returns(
    cid: int, od4_listener: tuple[OD4Session, Collected], peer_factory: Any
) -> None:
    """socketcan only: vcan0 is deleted (ENODEV), opening fails for a while, then it is created again."""
    _, col = od4_listener
    bus = CanBusConfig("socketcan", "vcan0")
    proxy = await _proxy(cid, bus)
    opens = proxy.counters["can_opens"]
    try:
        subprocess.run(["ip", "link", "del", "vcan0"], check=True)
        assert await wait_for(lambda: proxy.counters["can_receive_errors"] >= 1, timeout=5.0)
        assert await wait_for(lambda: proxy.counters["can_open_failures"] >= 2, timeout=8.0)  # backing off
        assert not proxy.port.is_open and not proxy.health()[0]
        assert proxy.counters["can_opens"] == opens
    finally:
        subprocess.run(["ip", "link", "add", "dev", "vcan0", "type", "vcan"], check=False)
        subprocess.run(["ip", "link", "set", "up", "vcan0"], check=True)
    try:
        assert await wait_for(lambda: proxy.counters["can_opens"] > opens, timeout=10.0)  # within the 5 s backoff cap
        vehicle = await peer_factory(bus)
        ((fid, data),) = readings(ground_speed=4.0)

        def resend() -> bool:
            vehicle.send(fid, data)
            return bool(col.of("opendlv.proxy.GroundSpeedReading", 1))

        assert await wait_for(resend, timeout=3.0, interval=0.05)
    finally:
        await proxy.close()


# --- actuation ---------------------------------------------------------------------------------------------


def commands(peer: Any) -> list[tuple[float, Any]]:
    out = []
    for t, m in peer.of(CMD):
        c = M.decode_command(CMD, bytes(m.data))
        assert c is not None and c.checksum_ok
        out.append((t, c))
    return out


async def _actuation(cid: int, bus: CanBusConfig, **kw: Any) -> Actuation:
    act = await Actuation(cid=cid, can=bus, sender_stamp=2, mcast_if=LO, **kw).start()
    assert await act.port.wait_open(20.0 if IN_EMULATED_VM else 5.0)
    return act


def assert_jerk_limited(series: list[tuple[float, float]], jerk: float, slack: float = 2 * TIMING_SLACK) -> None:
    """Between any two frames the command changed by at most ``jerk`` times the time between their arrivals,
    give or take ``slack`` s of delivery jitter (frames can arrive in bursts on a loaded machine)."""
    for i, (t0, a0) in enumerate(series):
        for t1, a1 in series[i + 1 : i + 30]:
            assert abs(a1 - a0) <= jerk * (t1 - t0 + slack) + 1e-3, (t1 - t0, a0, a1)


class Requester:
    """Stands in for the controller: sends acceleration / deceleration requests at 50 Hz on OD4."""

    def __init__(self, od4: OD4Session) -> None:
        self.od4 = od4
        self.value = 0.0
        self.decel = False
        self.last_sent = 0.0
        self._task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        while True:
            ms = self.od4.messages
            if self.decel:
                self.od4.send(ms.new("opendlv.proxy.GroundDecelerationRequest", groundDeceleration=self.value))
            else:
                self.od4.send(ms.new("opendlv.proxy.GroundAccelerationRequest", groundAcceleration=self.value))
            self.last_sent = time.monotonic()
            await asyncio.sleep(0.02)

    def start(self) -> Requester:
        self._task = asyncio.create_task(self._run())
        return self

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None


async def test_actuation_encodes_limited_rate_limited_frames_at_its_rate(
    can_bus: CanBusConfig, cid: int, od4_listener: tuple[OD4Session, Collected], peer_factory: Any
) -> None:
    od4, col = od4_listener
    vehicle = await peer_factory(can_bus)
    req = Requester(od4)
    req.value = 5.0  # over the 2.0 limit
    req.start()
    act = await _actuation(cid, can_bus, limits=ActuationLimits(max_accel=2.0, max_jerk=5.0))
    try:
        await asyncio.sleep(1.0)
        cmds = commands(vehicle)
        assert (5 if IN_EMULATED_VM else 40) <= len(cmds) <= 60  # 50 Hz (ticks that overran are skipped)
        counters = [c.counter for _, c in cmds]
        assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:], strict=False))  # alive counter
        acc = [(t, c.acceleration) for t, c in cmds if c.mode == 1]
        assert max(a for _, a in acc) == pytest.approx(2.0, abs=1e-3)  # clamped
        assert_jerk_limited(acc, 5.0)
        assert all(c.enable for _, c in cmds[-10:])
        (st, _) = col.of("cic.ActuationStatus", 2)[-1]
        assert st.state == 0 and st.requestedAcceleration == pytest.approx(5.0)
        # deceleration requests brake, whatever their sign
        req.decel, req.value = True, -1.5
        await asyncio.sleep(0.8)
        assert commands(vehicle)[-1][1].acceleration == pytest.approx(-1.5, abs=1e-3)
    finally:
        await req.stop()
        await act.close()


async def test_watchdog_fires_within_the_timeout_plus_one_period(
    can_bus: CanBusConfig, cid: int, od4_listener: tuple[OD4Session, Collected], peer_factory: Any
) -> None:
    od4, col = od4_listener
    vehicle = await peer_factory(can_bus)
    req = Requester(od4)
    req.value = 1.0
    req.start()
    act = await _actuation(cid, can_bus, limits=ActuationLimits(max_jerk=5.0, safe_decel=3.0, watchdog_s=0.2))
    try:
        assert await wait_for(lambda: any(c.mode == 1 for _, c in commands(vehicle)), timeout=2.0)
        await asyncio.sleep(0.5)
        await req.stop()
        last = req.last_sent
        assert await wait_for(lambda: any(c.mode == 2 for _, c in commands(vehicle)), timeout=2.0)
        t_fire = next(t for t, c in commands(vehicle) if c.mode == 2)
        period = 1.0 / act.rate
        # 200 ms + one period, plus a little for delivery on a loaded 2-core machine
        assert 0.2 <= t_fire - last <= 0.2 + period + TIMING_SLACK, f"watchdog after {(t_fire - last) * 1e3:.0f} ms"
        await asyncio.sleep(1.2)  # from +1.0 to -3.0 at 5 m/s^3 takes 0.8 s
        safe = [(t, c.acceleration) for t, c in commands(vehicle) if t >= t_fire]
        assert min(a for _, a in safe) == pytest.approx(-3.0, abs=1e-3) and safe[-1][1] == pytest.approx(-3.0, abs=1e-3)
        assert_jerk_limited(safe, 5.0)  # the same jerk limit
        assert all(c.enable for t, c in commands(vehicle) if t >= t_fire)
        states = [m for m, _ in col.of("cic.ActuationStatus", 2)]
        assert states[-1].state == 2 and "watchdog" in states[-1].fault
        assert await wait_for(
            lambda: any("watchdog" in m.description for m, _ in col.of("opendlv.system.LogMessage", 2))
        )
        # requests resume: back to automation
        req.start()
        assert await wait_for(lambda: commands(vehicle)[-1][1].mode == 1, timeout=2.0)
    finally:
        await req.stop()
        await act.close()


async def test_driver_override_disarms_until_rearmed(
    can_bus: CanBusConfig, cid: int, od4_listener: tuple[OD4Session, Collected], peer_factory: Any
) -> None:
    od4, col = od4_listener
    vehicle = await peer_factory(can_bus)
    req = Requester(od4)
    req.value = 1.0
    req.start()
    act = await _actuation(cid, can_bus)

    def driver(override: float, enable: float = 1.0) -> None:
        ((fid, data),) = M.encode_readings({"driver_override": override, "automation_enable": enable})
        vehicle.send(fid, data)

    def last() -> Any:
        cs = commands(vehicle)
        return cs[-1][1] if cs else None

    def status() -> Any:
        s = col.of("cic.ActuationStatus", 2)
        return s[-1][0] if s else None

    def switch_request(state: int, sender: int) -> None:
        od4.send(od4.messages.new("opendlv.proxy.SwitchStateRequest", state=state), sender_stamp=sender)

    try:
        driver(0.0)
        assert await wait_for(lambda: last() is not None and last().enable and last().mode == 1)
        driver(1.0)  # the driver takes over
        assert await wait_for(lambda: last() is not None and not last().enable and last().acceleration == 0.0)
        assert await wait_for(lambda: status() is not None and status().state == 1)
        assert "override" in status().fault
        assert await wait_for(
            lambda: any("override" in m.description for m, _ in col.of("opendlv.system.LogMessage", 2))
        )
        switch_request(1, 2)  # re-arm refused while the override is still on
        await asyncio.sleep(0.2)
        assert not last().enable and act.counters["rearms_refused"] == 1
        driver(0.0)  # the override ends: still disarmed
        await asyncio.sleep(0.3)
        assert not last().enable and status().state == 1
        switch_request(1, 7)  # wrong senderStamp: not for this actuation
        await asyncio.sleep(0.2)
        assert not last().enable
        switch_request(1, 2)  # re-armed over OD4
        assert await wait_for(lambda: last().enable and last().mode == 1 and status().state == 0)
        driver(1.0)
        assert await wait_for(lambda: not last().enable)
        driver(0.0, enable=0.0)
        await asyncio.sleep(0.2)
        assert not last().enable
        driver(0.0, enable=1.0)  # re-armed by the automation enable switch's rising edge
        assert await wait_for(lambda: last().enable and status().state == 0)
        assert act.counters["overrides"] == 2 and act.counters["rearms"] == 2
    finally:
        await req.stop()
        await act.close()


async def test_dry_run_logs_instead_of_sending(
    can_bus: CanBusConfig, cid: int, od4_listener: tuple[OD4Session, Collected], peer_factory: Any
) -> None:
    od4, col = od4_listener
    vehicle = await peer_factory(can_bus)
    req = Requester(od4)
    req.value = 1.0
    req.start()
    act = await _actuation(cid, can_bus, dry_run=True)
    try:
        assert await wait_for(lambda: len(col.of("cic.ActuationStatus", 2)) >= 20)
        assert commands(vehicle) == [] and act.counters["can_tx_frames"] == 0
        st, _ = col.of("cic.ActuationStatus", 2)[-1]
        assert st.state == 3 and st.commandedAcceleration > 0
    finally:
        await req.stop()
        await act.close()


async def test_a_port_that_cannot_open_keeps_retrying(cid: int) -> None:
    """A socketcan device that does not exist: the service starts, reports unhealthy and backs off."""
    port = CanPort(CanBusConfig("socketcan", "cicnonexist0"), name="test", backoff_min=0.05, backoff_max=0.2)
    await port.start(wait_open=0.3)
    try:
        assert not port.is_open
        assert await wait_for(lambda: port.counters.open_failures >= 3, timeout=2.0)
        assert not port.send(0x100, b"")
        assert port.counters.dropped_closed == 1
    finally:
        await port.close()


async def test_a_failing_callback_is_counted_and_the_bus_goes_on(peer_factory: Any) -> None:
    cfg = CanBusConfig("virtual", "callback-errors")
    seen: list[int] = []

    def on(msg: can.Message) -> None:
        if msg.arbitration_id == 0x13:
            raise RuntimeError("a bug in the service")
        seen.append(msg.arbitration_id)

    port = await CanPort(cfg, on_frame=on, name="test").start()
    try:
        tx = await peer_factory(cfg)
        for fid in (0x10, 0x13, 0x14):
            tx.send(fid, b"")
        assert await wait_for(lambda: seen == [0x10, 0x14])
        assert port.counters.callback_errors == 1
    finally:
        await port.close()
