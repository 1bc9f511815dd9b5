"""/v1/vehicles against a real Hermes on loopback, with real WebSocket clients."""

from __future__ import annotations

import asyncio
import statistics
from collections.abc import Awaitable, Callable
from typing import Any

import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from odvd import iter_frames
from services.hermes.server import HermesConfig, HermesServer

from .helpers import ID_ACK, ID_STATUS, ID_TU, MS, VehicleLink, status_frame, subscribe_frame

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("both_event_loops")]  # Hermes runs on either loop


def arun(fn: Callable[[], Awaitable[Any]]) -> Any:
    return asyncio.run(asyncio.wait_for(fn(), 45))


def hermes(**kw: Any) -> HermesServer:
    return HermesServer(HermesConfig(host="127.0.0.1", port=0, **kw))


async def closed_code(ws: Any, timeout: float = 5.0) -> int | None:
    """Read until the server closes the connection; the close code it sent."""
    try:
        async with asyncio.timeout(timeout):
            async for _ in ws:
                pass
    except ConnectionClosed:
        pass
    return ws.close_code


# -- subscription ---------------------------------------------------------------------------------------


def test_subscribe_ack_node_id_and_epoch() -> None:
    async def main() -> None:
        async with hermes() as h:
            assert h.url.startswith("ws://127.0.0.1:") and h.port > 0
            a = VehicleLink(h.url, "XC90")
            ack = await a.open()
            assert ack.accepted and ack.reason == "" and ack.serverEpoch == h.server_epoch
            b = VehicleLink(h.url, "S90")
            ack_b = await b.open()
            assert ack_b.nodeId not in (0, ack.nodeId)
            await a.close()
            await asyncio.sleep(0.05)
            again = VehicleLink(h.url, "XC90")
            assert (await again.open()).nodeId == ack.nodeId  # the same whoami gets its nodeId back
            await again.close()
            await b.close()
            assert h.counters["subscriptions"] == 3

    arun(main)


def test_server_epoch_is_new_and_larger_at_every_start() -> None:
    async def main() -> None:
        async with hermes() as h1:
            e1 = h1.server_epoch
        async with hermes() as h2:
            assert h2.server_epoch > e1
            upd = None
            async with VehicleLink(h2.url, "XC90") as v:
                upd = await v.recv_update()
            assert upd.tu.serverEpoch == h2.server_epoch

    arun(main)


def test_duplicate_whoami_is_refused_with_4409_and_the_first_link_keeps_working() -> None:
    async def main() -> None:
        async with hermes() as h:
            first = VehicleLink(h.url, "XC90")
            await first.open()
            dup = VehicleLink(h.url, "XC90")
            ack = await dup.open(expect_accept=False)
            assert not ack.accepted and "already connected" in ack.reason
            assert await closed_code(dup.ws) == 4409
            assert h.counters["rejected_duplicate_whoami"] == 1
            await first.send_status()
            upd = await first.update_after()
            assert upd.tu.connectedNodes == 1
            await first.close()

    arun(main)


def test_first_frame_must_be_subscribe() -> None:
    async def main() -> None:
        async with hermes() as h:
            speed = MS.frame(MS.new("opendlv.proxy.GroundSpeedReading", groundSpeed=1.0))
            cases: list[bytes | str] = [status_frame("XC90", 0), b"\x00garbage", "a text message", speed]
            for first in cases:
                async with connect(h.url + "/v1/vehicles") as ws:
                    await ws.send(first)
                    data = await ws.recv()
                    env = next(iter_frames(data))
                    assert env.data_type == ID_ACK and not MS.unpack(env).accepted
                    assert await closed_code(ws) == 4400, first
            assert h.counters["rejected_protocol"] == len(cases)

    arun(main)


def test_subscribe_timeout_closes_with_4400() -> None:
    async def main() -> None:
        async with hermes(subscribe_timeout=0.3) as h:
            async with connect(h.url + "/v1/vehicles") as ws:
                assert await closed_code(ws) == 4400
            assert h.counters["closed_subscribe_timeout"] == 1

    arun(main)


def test_bad_names_are_refused() -> None:
    async def main() -> None:
        async with hermes() as h:
            for whoami, inter in (("", ""), ("a,b", ""), ("x" * 65, ""), ("ok", "two words")):
                async with connect(h.url + "/v1/vehicles") as ws:
                    await ws.send(subscribe_frame(whoami, intersection=inter))
                    assert not MS.unpack(next(iter_frames(await ws.recv()))).accepted
                    assert await closed_code(ws) == 4400

    arun(main)


def test_tokens_bind_vehicles_to_their_whoami(auth_file: str) -> None:
    async def main() -> None:
        async with hermes(auth_file=auth_file) as h:
            for whoami, token in (("XC90", ""), ("XC90", "wrong"), ("S90", "vehicle-xc90"), ("XC90", "monitor-1")):
                link = VehicleLink(h.url, whoami, token=token)
                ack = await link.open(expect_accept=False)
                assert not ack.accepted and ack.reason == "bad or missing token"
                assert await closed_code(link.ws) == 4401
            assert h.counters["rejected_bad_token"] == 4
            async with VehicleLink(h.url, "XC90", token="vehicle-xc90") as ok:
                assert ok.ack.accepted
                await ok.send_status()
                assert (await ok.update_after()).tu.connectedNodes == 1

    arun(main)


# -- statuses -------------------------------------------------------------------------------------------


def test_spoofed_whoami_is_dropped_and_counted() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            async with VehicleLink(h.url, "XC90") as a, VehicleLink(h.url, "S90") as b:
                await a.send_status(speedLongitudinal=5.0)
                assert a.ws is not None
                await a.ws.send(status_frame("S90", 100, speedLongitudinal=99.0))  # a pretends to be S90
                await b.send_status(speedLongitudinal=7.0)
                await asyncio.sleep(0.1)
                upd = await b.update_after()
                speeds = {s.whoami: round(s.speedLongitudinal, 1) for s in upd.statuses}
                assert speeds == {"XC90": 5.0, "S90": 7.0}
                assert h.counters["dropped_spoofed"] == 1

    arun(main)


def test_late_or_duplicate_sequence_is_dropped_and_a_new_subscription_restarts_at_zero() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            async with VehicleLink(h.url, "XC90") as v:
                assert v.ws is not None
                for seq, speed in ((0, 1.0), (5, 2.0), (5, 3.0), (4, 4.0), (6, 5.0), (2, 6.0)):
                    await v.ws.send(status_frame("XC90", seq, speedLongitudinal=speed))
                await asyncio.sleep(0.1)
                upd = await v.update_after()
                (own,) = upd.statuses
                assert (own.localSequence, round(own.speedLongitudinal)) == (6, 5)
                assert h.counters["dropped_out_of_sequence"] == 3
                assert h.counters["statuses_accepted"] == 3
            await asyncio.sleep(0.05)
            async with VehicleLink(h.url, "XC90") as v2:  # a new subscription: 0 is fine again
                await v2.send_status(speedLongitudinal=8.0)
                await asyncio.sleep(0.05)
                upd = await v2.update_after()
                assert [(s.localSequence, round(s.speedLongitudinal)) for s in upd.statuses] == [(0, 8)]
            assert h.counters["dropped_out_of_sequence"] == 3

    arun(main)


def test_own_status_comes_back_byte_unchanged_with_node_id_as_sender_stamp() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            async with VehicleLink(h.url, "XC90") as v:
                frame = status_frame(
                    "XC90", 0, latitude=57.78311, longitude=12.78022, heading=1.5, speedLongitudinal=9.7, latency=14.5
                )
                sent = next(iter_frames(frame))
                assert v.ws is not None
                await v.ws.send(frame)
                await asyncio.sleep(0.05)
                upd = await v.update_after()
                assert upd.tu.vehicleCount == 1 and upd.envelopes[0].sender_stamp == 0
                env = upd.envelopes[1]
                assert env.data_type == ID_STATUS and env.sender_stamp == v.ack.nodeId
                assert env.payload == sent.payload and env.sent == sent.sent and env.sample == sent.sample
                assert not env.received.is_zero()  # Hermes stamps when it received the status

    arun(main)


def test_connected_nodes_and_groups() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            a = [VehicleLink(h.url, f"A{i}", intersection="north") for i in range(3)]
            b = VehicleLink(h.url, "B0", intersection="south")
            c = VehicleLink(h.url, "C0")  # empty intersection: group "default"
            for link in (*a, b, c):
                await link.open()
                await link.send_status()
            await asyncio.sleep(0.1)
            ua = await a[0].update_after()
            assert ua.tu.connectedNodes == 3 and ua.tu.intersection == "north" and ua.tu.vehicleCount == 3
            assert sorted(s.whoami for s in ua.statuses) == ["A0", "A1", "A2"]
            assert {e.sender_stamp for e in ua.envelopes[1:]} == {link.ack.nodeId for link in a}
            ub = await b.update_after()
            assert ub.tu.connectedNodes == 1 and [s.whoami for s in ub.statuses] == ["B0"]
            uc = await c.update_after()
            assert uc.tu.intersection == "default" and [s.whoami for s in uc.statuses] == ["C0"]
            await a[2].close()  # a vehicle that disconnects is removed
            await asyncio.sleep(0.05)
            ua = await a[0].update_after()
            assert ua.tu.connectedNodes == 2 and sorted(s.whoami for s in ua.statuses) == ["A0", "A1"]
            for link in (*a[:2], b, c):
                await link.close()

    arun(main)


def test_update_cadence_and_global_sequence() -> None:
    async def main() -> None:
        async with hermes(rate=20) as h:
            async with VehicleLink(h.url, "XC90") as v:
                await v.send_status()
                ups = [await v.recv_update() for _ in range(41)]
        seqs = [u.tu.globalSequence for u in ups]
        assert all(b == a + 1 for a, b in zip(seqs, seqs[1:], strict=False)), seqs
        stamps = [u.tu.globalTimestamp for u in ups]
        assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
        intervals = [(b - a) / 1e6 for a, b in zip(stamps, stamps[1:], strict=False)]
        assert abs(statistics.mean(intervals) - 0.05) <= 0.005  # within +-10 % of 1/rate
        rx = [u.received for u in ups]
        assert abs((rx[-1] - rx[0]) / 40 - 0.05) <= 0.005  # what the client sees, too
        assert all(u.tu.serverEpoch == ups[0].tu.serverEpoch for u in ups)

    arun(main)


def test_global_sequence_starts_at_zero() -> None:
    async def main() -> None:
        async with hermes(rate=5) as h:
            async with VehicleLink(h.url, "XC90") as v:  # subscribed before the first tick (0.2 s)
                upd = await v.recv_update()
            assert upd.tu.globalSequence == 0

    arun(main)


def test_stale_vehicle_is_sent_inactive_and_leaves_connected_nodes() -> None:
    async def main() -> None:
        async with hermes(rate=50, stale_ms=200) as h:
            async with VehicleLink(h.url, "XC90") as quiet, VehicleLink(h.url, "S90") as talker:
                await quiet.send_status(speedLongitudinal=3.0)
                await talker.send_status()
                await asyncio.sleep(0.05)
                upd = await talker.update_after()
                assert upd.tu.connectedNodes == 2
                assert all(s.connectionStatus == 1 for s in upd.statuses)
                for _ in range(8):  # 0.4 s: talker keeps sending, quiet does not
                    await talker.send_status()
                    await asyncio.sleep(0.05)
                upd = await talker.update_after()
                st = {s.whoami: s for s in upd.statuses}
                assert upd.tu.connectedNodes == 1 and upd.tu.vehicleCount == 2
                assert st["XC90"].connectionStatus == 0 and round(st["XC90"].speedLongitudinal) == 3
                assert st["S90"].connectionStatus == 1
                await quiet.send_status()  # fresh again
                await asyncio.sleep(0.02)
                upd = await talker.update_after()
                assert upd.tu.connectedNodes == 2

    arun(main)


def test_relay_immediate_forwards_each_status_at_once() -> None:
    async def main() -> None:
        async with hermes(rate=1, relay="immediate") as h:  # 1 Hz ticks: a relay cannot be a tick
            async with (
                VehicleLink(h.url, "XC90", intersection="x") as a,
                VehicleLink(h.url, "S90", intersection="x") as b,
                VehicleLink(h.url, "FH16", intersection="y") as c,
            ):
                assert a.ws is not None and b.ws is not None and c.ws is not None
                await a.send_status(speedLongitudinal=4.0)
                for link in (a, b):
                    data = await asyncio.wait_for(link.ws.recv(), 0.5)
                    envs = list(iter_frames(data))
                    while envs[0].data_type == ID_TU:  # a tick may come first
                        envs = list(iter_frames(await asyncio.wait_for(link.ws.recv(), 0.5)))
                    assert len(envs) == 1 and envs[0].data_type == ID_STATUS
                    assert envs[0].sender_stamp == a.ack.nodeId
                with pytest.raises(TimeoutError):  # another group gets no relay
                    while True:
                        data = await asyncio.wait_for(c.ws.recv(), 0.2)
                        assert next(iter_frames(data)).data_type == ID_TU
                assert h.counters["relays_sent"] == 2

    arun(main)


def test_periodic_mode_sends_no_relays() -> None:
    async def main() -> None:
        async with hermes(rate=2) as h:
            async with VehicleLink(h.url, "XC90") as a:
                await a.send_status()
                upd = await a.recv_update()  # the next thing is a whole update
                assert upd.tu.vehicleCount in (0, 1)
            assert h.counters["relays_sent"] == 0

    arun(main)


def test_unexpected_message_types_are_dropped_and_counted() -> None:
    async def main() -> None:
        async with hermes() as h:
            async with VehicleLink(h.url, "XC90") as v:
                assert v.ws is not None
                await v.ws.send(MS.frame(MS.new("opendlv.proxy.GroundSpeedReading", groundSpeed=1.0)))
                await v.ws.send(subscribe_frame("S90"))  # a second Subscribe on the same link
                await v.send_status()
                await asyncio.sleep(0.1)
                upd = await v.update_after()
                assert [s.whoami for s in upd.statuses] == ["XC90"]
            assert h.counters["dropped_unexpected"] == 2

    arun(main)


def test_several_frames_in_one_message() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            async with connect(h.url + "/v1/vehicles") as ws:
                await ws.send(subscribe_frame("XC90") + status_frame("XC90", 0) + status_frame("XC90", 1))
                assert MS.unpack(next(iter_frames(await ws.recv()))).accepted
                await asyncio.sleep(0.05)
            assert h.counters["statuses_accepted"] == 2

    arun(main)
