"""Redundant links (two modems to one edge server) against a real Hermes on loopback, with real WebSocket clients."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Callable

import pytest
from prometheus_client.parser import text_string_to_metric_families

from odvd import iter_frames

from .helpers import ID_STATUS, ID_TU, VehicleLink, monitor_messages, status_frame
from .test_http import request
from .test_protocol import arun, closed_code, hermes

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("both_event_loops")]  # Hermes runs on either loop

SESSION = 0x5EED_0001_CAFE


async def until(cond: Callable[[], bool], timeout: float = 2.0) -> None:
    """Wait until the server has handled what the test sent (cond is read from the hub's counters or state)."""
    async with asyncio.timeout(timeout):
        while not cond():
            await asyncio.sleep(0.005)


def test_second_link_with_the_same_link_session_joins_with_the_same_node_id_and_gets_every_update() -> None:
    async def main() -> None:
        async with hermes(rate=20) as h:
            a = VehicleLink(h.url, "XC90", link_session=SESSION)
            b = VehicleLink(h.url, "XC90", link_session=SESSION)
            ack_a = await a.open()
            ack_b = await b.open()
            assert ack_b.accepted and ack_b.reason == ""
            assert ack_b.nodeId == ack_a.nodeId != 0 and ack_b.serverEpoch == h.server_epoch
            assert h.counters["subscriptions"] == 1 and h.counters["links_joined"] == 1
            await a.send_status(speedLongitudinal=3.0)
            await until(lambda: h.counters["statuses_accepted"] == 1)
            ua, ub = await a.update_after(), await b.update_after()
            while ua.tu.globalSequence != ub.tu.globalSequence:  # read on until both hold the same tick
                if ua.tu.globalSequence < ub.tu.globalSequence:
                    ua = await a.recv_update()
                else:
                    ub = await b.recv_update()
            for u in (ua, ub):  # one vehicle, not two: the links are one subscription
                assert u.tu.connectedNodes == 1 and u.tu.vehicleCount == 1
                assert u.envelopes[1].sender_stamp == ack_a.nodeId
            assert ua.envelopes[1].payload == ub.envelopes[1].payload
            (doc,) = await monitor_messages(h.url, 1)
            (veh,) = doc["vehicles"]
            assert veh["whoami"] == "XC90" and veh["links"] == 2
            _, _, data = await request(h, "GET", "/metrics")
            samples = {
                (s.name, tuple(sorted(s.labels.items()))): s.value
                for f in text_string_to_metric_families(data.decode())
                for s in f.samples
            }
            assert samples[("hermes_redundant_links", ())] == 1
            assert ("hermes_dropped_total", (("reason", "redundant_copy"),)) in samples
            queues = {labels for name, labels in samples if name == "hermes_client_queue_depth"}
            assert len(queues) == 2  # each link is its own client, with a label of its own
            await a.close()
            await b.close()

    arun(main)


def test_a_different_or_zero_link_session_is_refused_with_4409() -> None:
    async def main() -> None:
        async with hermes() as h:
            first = VehicleLink(h.url, "XC90", link_session=SESSION)
            await first.open()
            for session in (SESSION + 1, 0):
                other = VehicleLink(h.url, "XC90", link_session=session)
                ack = await other.open(expect_accept=False)
                assert not ack.accepted and "already connected" in ack.reason
                assert await closed_code(other.ws) == 4409
            assert h.counters["rejected_duplicate_whoami"] == 2
            # a vehicle that subscribed with linkSession 0 takes no second link, even one with 0
            z = VehicleLink(h.url, "S90")
            await z.open()
            z2 = VehicleLink(h.url, "S90")
            assert not (await z2.open(expect_accept=False)).accepted
            assert await closed_code(z2.ws) == 4409
            await first.send_status()
            upd = await first.update_after()
            assert upd.tu.connectedNodes == 1  # the first link keeps working
            await first.close()
            await z.close()

    arun(main)


def test_the_token_is_checked_before_the_link_session(auth_file: str) -> None:
    async def main() -> None:
        async with hermes(auth_file=auth_file) as h:
            first = VehicleLink(h.url, "XC90", token="vehicle-xc90", link_session=SESSION)
            await first.open()
            for token in ("", "vehicle-s90", "nope"):
                bad = VehicleLink(h.url, "XC90", token=token, link_session=SESSION)
                ack = await bad.open(expect_accept=False)
                assert not ack.accepted
                assert await closed_code(bad.ws) == 4401
            good = VehicleLink(h.url, "XC90", token="vehicle-xc90", link_session=SESSION)
            assert (await good.open()).nodeId == first.ack.nodeId
            assert h.counters["rejected_bad_token"] == 3 and h.counters["links_joined"] == 1
            await good.close()
            await first.close()

    arun(main)


def test_a_third_link_is_refused_with_4409_too_many_links() -> None:
    async def main() -> None:
        async with hermes() as h:
            a = VehicleLink(h.url, "XC90", link_session=SESSION)
            b = VehicleLink(h.url, "XC90", link_session=SESSION)
            await a.open()
            await b.open()
            c = VehicleLink(h.url, "XC90", link_session=SESSION)
            ack = await c.open(expect_accept=False)
            assert not ack.accepted and ack.reason == "too many links" and ack.nodeId == 0
            assert await closed_code(c.ws) == 4409
            assert h.counters["rejected_too_many_links"] == 1 and h.counters["rejected_duplicate_whoami"] == 0
            assert len(h.hub.vehicles["XC90"].links) == 2
            await a.send_status()
            for link in (a, b):  # both links still work
                assert (await link.update_after()).tu.connectedNodes == 1
            # with one link gone there is room for another again
            await b.close()
            await until(lambda: len(h.hub.vehicles["XC90"].links) == 1)
            d = VehicleLink(h.url, "XC90", link_session=SESSION)
            assert (await d.open()).nodeId == a.ack.nodeId
            await d.close()
            await a.close()

    arun(main)


def test_the_same_status_on_both_links_is_accepted_once_and_the_copy_counted_redundant() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            c = h.counters
            a = VehicleLink(h.url, "XC90", link_session=SESSION)
            await a.open()
            assert a.ws is not None
            for seq in range(3):  # the sequence before the second link joins
                await a.ws.send(status_frame("XC90", seq))
            await until(lambda: c["statuses_accepted"] == 3)
            b = VehicleLink(h.url, "XC90", link_session=SESSION)
            await b.open()
            assert b.ws is not None
            # joining does not restart the sequence: 0 on the new link is not a fresh start
            await b.ws.send(status_frame("XC90", 0))
            await b.ws.send(status_frame("XC90", 2))  # the copy of the last accepted one
            await until(lambda: c["dropped_redundant_copy"] == 2)
            assert c["statuses_accepted"] == 3 and c["dropped_out_of_sequence"] == 0
            frame = status_frame("XC90", 3, speedLongitudinal=7.0)
            await asyncio.gather(a.ws.send(frame), b.ws.send(frame))  # one status, sent on both links
            await until(lambda: c["dropped_redundant_copy"] == 3)
            assert c["statuses_accepted"] == 4 and c["dropped_out_of_sequence"] == 0
            await b.ws.send(status_frame("XC90", 4, speedLongitudinal=8.0))  # a later one on the second link
            await until(lambda: c["statuses_accepted"] == 5)
            await a.ws.send(status_frame("XC90", 4, speedLongitudinal=8.0))  # its copy, late, on the first
            await until(lambda: c["dropped_redundant_copy"] == 4)
            await b.ws.send(status_frame("XC90", 4))  # the same link twice is a duplicate, not redundancy
            await a.ws.send(status_frame("XC90", 1))  # and an old one again on the link it came on is late
            await until(lambda: c["dropped_out_of_sequence"] == 2)
            assert c["statuses_accepted"] == 5 and c["dropped_redundant_copy"] == 4
            upd = await a.update_after()
            (own,) = upd.statuses
            assert (own.localSequence, round(own.speedLongitudinal)) == (4, 8)
            await a.close()
            await b.close()

    arun(main)


def test_the_vehicle_stays_while_one_link_is_open_and_leaves_with_the_last() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            c = h.counters
            a = VehicleLink(h.url, "XC90", link_session=SESSION)
            b = VehicleLink(h.url, "XC90", link_session=SESSION)
            s90 = VehicleLink(h.url, "S90")
            for link in (a, b, s90):
                await link.open()
            for link in (a, s90):
                await link.send_status()
            await until(lambda: c["statuses_accepted"] == 2)
            assert (await s90.update_after()).tu.connectedNodes == 2
            await a.close()  # the first link, the one that subscribed, goes
            await until(lambda: len(h.hub.vehicles["XC90"].links) == 1)
            assert b.ws is not None
            await b.ws.send(status_frame("XC90", 1, speedLongitudinal=5.0))  # the sequence goes on
            await s90.send_status()
            await until(lambda: c["statuses_accepted"] == 4)
            for link in (b, s90):
                upd = await link.update_after()
                assert upd.tu.connectedNodes == 2 and upd.tu.vehicleCount == 2
                assert round(upd.by_node[a.ack.nodeId].speedLongitudinal) == 5
            (doc,) = await monitor_messages(h.url, 1)
            assert {v["whoami"]: v["links"] for v in doc["vehicles"]} == {"XC90": 1, "S90": 1}
            await b.close()
            await until(lambda: "XC90" not in h.hub.vehicles)
            await s90.send_status()
            upd = await s90.update_after()
            assert upd.tu.connectedNodes == 1 and list(upd.by_node) == [s90.ack.nodeId]
            # after the last link a Subscribe is a new subscription: same nodeId, sequence from 0 again
            again = VehicleLink(h.url, "XC90", link_session=SESSION + 1)
            assert (await again.open()).nodeId == a.ack.nodeId
            await again.send_status(speedLongitudinal=9.0)
            await until(lambda: c["statuses_accepted"] == 6)
            upd = await again.update_after()
            assert (upd.by_node[a.ack.nodeId].localSequence, upd.tu.connectedNodes) == (0, 2)
            assert c["dropped_out_of_sequence"] == 0 and c["subscriptions"] == 3
            await again.close()
            await s90.close()

    arun(main)


def test_a_stalled_second_link_does_not_delay_the_first() -> None:
    async def main() -> None:
        async with hermes(rate=50, write_limit=2048, send_buffer=4096, queue_size=4) as h:
            fast = VehicleLink(h.url, "XC90", intersection="g", link_session=SESSION)
            await fast.open()
            await fast.send_status()
            other = VehicleLink(h.url, "S90", intersection="g")
            await other.open()
            await other.send_status()
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.connect(("127.0.0.1", h.port))
            slow = VehicleLink(h.url, "XC90", intersection="g", link_session=SESSION)
            await slow.open(sock=sock, max_queue=1)  # reads the ack, then nothing more

            async def reader(link: VehicleLink) -> list[tuple[int, float]]:
                seen = []
                loop = asyncio.get_running_loop()
                t_end = loop.time() + 2.0
                while loop.time() < t_end:
                    upd = await link.recv_update()
                    seen.append((upd.tu.globalSequence, upd.received - upd.tu.globalTimestamp / 1e6))
                    if len(seen) % 5 == 0:
                        await link.send_status()
                return seen

            results = await asyncio.gather(reader(fast), reader(other))
            v = h.hub.vehicles["XC90"]
            assert len(v.links) == 2
            slow_ws = v.links[1].link
            assert slow_ws.queue_dropped > 0  # the stalled link lost its own oldest updates...
            assert slow_ws.queue_dropped == h.counters["dropped_queue_overflow"]  # ...and only it did
            assert len(slow_ws.backlog) <= 4
            for seen in results:
                seqs = [s for s, _ in seen]
                assert all(y == x + 1 for x, y in zip(seqs, seqs[1:], strict=False))  # no gap
                assert len(seen) >= 0.9 * 2.0 * 50
                delays = sorted(d for _, d in seen[5:])
                assert delays[len(delays) // 2] < 0.02
            await fast.close()
            await other.close()
            assert slow.ws is not None
            slow.ws.transport.abort()  # the link's own transport: uvloop's holds a duplicate of sock's descriptor
            sock.close()

    arun(main)


def test_relay_immediate_reaches_both_links() -> None:
    async def main() -> None:
        async with hermes(rate=1, relay="immediate") as h:  # 1 Hz ticks: a relay cannot be a tick
            a = VehicleLink(h.url, "XC90", intersection="x", link_session=SESSION)
            b = VehicleLink(h.url, "XC90", intersection="x", link_session=SESSION)
            s90 = VehicleLink(h.url, "S90", intersection="x")
            for link in (a, b, s90):
                await link.open()

            async def relay_of(link: VehicleLink) -> int:
                assert link.ws is not None
                while True:
                    data = await asyncio.wait_for(link.ws.recv(), 0.5)
                    assert isinstance(data, bytes)
                    envs = list(iter_frames(data))
                    if envs[0].data_type != ID_TU:  # a tick may come first
                        assert len(envs) == 1 and envs[0].data_type == ID_STATUS
                        return envs[0].sender_stamp

            await s90.send_status()
            assert [await relay_of(link) for link in (a, b, s90)] == [s90.ack.nodeId] * 3
            await b.send_status()  # the second link's status goes to everyone, both links included
            assert [await relay_of(link) for link in (a, b, s90)] == [a.ack.nodeId] * 3
            assert h.counters["relays_sent"] == 6
            for link in (a, b, s90):
                await link.close()

    arun(main)
