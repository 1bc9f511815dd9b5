"""The load generator of bench_hermes: its bulk fleet must count what it is sent, answer pings and send
statuses Hermes accepts, or the benchmark's figures mean nothing."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest

from benchmarks.hermes_load import _SEQ0, BulkFleet, _Bulk, status_template
from odvd import default_message_set
from services.common.wsframe import OP_BINARY, OP_PING, OP_PONG, DataMessage, FrameParser, encode_frame
from services.hermes.server import HermesConfig, HermesServer

pytestmark = pytest.mark.timeout(60)
MS = default_message_set()


def _stream() -> tuple[bytes, int, list[bytes]]:
    """Server frames as Hermes sends them (unmasked): three data messages of the three length forms, a ping
    between them, and a fragmented message (two frames, one message)."""
    frames = [
        encode_frame(OP_BINARY, b"a" * 100),
        encode_frame(OP_PING, b"ping-1"),
        encode_frame(OP_BINARY, b"b" * 1000),
        encode_frame(OP_BINARY, b"c" * 70_000),
        encode_frame(OP_BINARY, b"d" * 10, fin=False),
        encode_frame(0, b"e" * 10),
        encode_frame(OP_PING, b""),
    ]
    return b"".join(frames), 4, [b"ping-1", b""]


@pytest.mark.parametrize("step", [1, 2, 3, 7, 100, 1499, 70_000, 1 << 20])
def test_the_header_walker_counts_messages_and_answers_pings_however_the_reads_split(step: int) -> None:
    data, messages, pings = _stream()
    a, b = socket.socketpair()
    with a, b:
        v = _Bulk("V1", a)
        fleet = BulkFleet("127.0.0.1", 1, [])
        for i in range(0, len(data), step):
            fleet._walk(v, memoryview(data[i : i + step]))
        assert v.frames == messages
        assert (v.skip, v.hdr, v.pong) == (0, b"", None)
        assert fleet.errors == [] and fleet.closed == 0
        b.settimeout(2)
        got = b""
        parser = FrameParser(require_mask=True)
        events: list[object] = []
        while len([e for e in events if getattr(e, "opcode", None) == OP_PONG]) < len(pings):
            got = b.recv(4096)
            events += parser.feed(got)
        assert [e.payload for e in events if getattr(e, "opcode", None) == OP_PONG] == pings


def test_the_status_template_is_the_encoders_frame_with_only_the_sequence_changed() -> None:
    frame, at = status_template("V00001")
    parser = FrameParser(require_mask=True)
    for seq in (_SEQ0, _SEQ0 + 1, _SEQ0 + 1000, (1 << 28) - 1):
        frame[at] = (seq & 0x7F) | 0x80
        frame[at + 1] = ((seq >> 7) & 0x7F) | 0x80
        frame[at + 2] = ((seq >> 14) & 0x7F) | 0x80
        frame[at + 3] = seq >> 21
        (ev,) = parser.feed(bytes(frame))
        assert isinstance(ev, DataMessage)
        env, msg = MS.decode_frame(ev.payload)
        assert (env.data_type, msg.whoami, msg.localSequence) == (MS.id_of("cic.VehicleStatus"), "V00001", seq)
        assert MS.encode(msg) == MS.decode_frame(ev.payload)[0].payload  # canonical: what Hermes' reader takes


def test_a_bulk_fleet_against_hermes_is_accepted_in_full_and_counts_its_updates() -> None:
    """A real Hermes on 127.0.0.1: every status of the fleet accepted (none out of sequence or malformed),
    and each vehicle's counted rate close to Hermes' 20 Hz."""
    ready = threading.Event()
    box: dict[str, object] = {}

    async def serve(stop: asyncio.Event) -> None:
        async with HermesServer(HermesConfig(host="127.0.0.1", port=0, rate=20.0)) as hermes:
            box["hermes"] = hermes
            ready.set()
            await stop.wait()

    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    t = threading.Thread(target=loop.run_until_complete, args=(serve(stop),), daemon=True)
    t.start()
    try:
        assert ready.wait(10)
        hermes = box["hermes"]
        assert isinstance(hermes, HermesServer)
        names = [(f"V{i:05d}", f"g{i // 3}") for i in range(6)]
        fleet = BulkFleet("127.0.0.1", hermes.port, names)
        fleet.connect()
        t0 = time.time()
        result = fleet.run(t0 + 0.5, t0 + 3.0, 20.0)
        fleet.close()
        counters = dict(hermes.counters)
    finally:
        loop.call_soon_threadsafe(stop.set)
        t.join(10)
    assert result["errors"] == [] and result["closed"] == 0
    assert 2.5 * 20 * 6 * 0.9 <= result["sent"] <= 2.5 * 20 * 6 * 1.1
    assert counters["statuses_accepted"] >= result["sent"]
    for bad in ("dropped_out_of_sequence", "dropped_out_of_range", "malformed", "dropped_spoofed"):
        assert counters.get(bad, 0) == 0, (bad, counters)
    assert all(18.5 <= r <= 21.5 for r in result["rates"]), result["rates"]
