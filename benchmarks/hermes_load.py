"""Load-generator worker for bench_hermes.py: many simulated vehicle links in one process.

Each vehicle is a minimal WebSocket client on a raw asyncio protocol (the websockets client costs several
times more CPU per message, and the load generator shares the machine with Hermes).  It subscribes, sends a
``cic.VehicleStatus`` at 20 Hz (phases staggered across vehicles), and measures on every traffic update:

* tick-to-receipt: receipt wall time minus the update's globalTimestamp (same host clock);
* state RTT: time from sending a status to first seeing it come back (its payload bytes are found in an
  update, or in a relay message in ``--relay immediate``);
* the update rate and gaps in globalSequence per client.

Client frames are masked with an all-zero key: legal on the wire (RFC 6455 §5.3 asks for unpredictable keys
to protect proxies, which a loopback benchmark does not have) and it keeps masking out of the measurement.
"""

from __future__ import annotations

import asyncio
import base64
import os
import time
from array import array
from collections import deque
from typing import Any

from odvd import FrameError, TimeStamp, default_message_set, frame_payload
from services.common.wsframe import (
    OP_BINARY,
    OP_CLOSE,
    OP_PING,
    OP_PONG,
    DataMessage,
    FrameParser,
    WebSocketProtocolError,
    encode_frame,
)

MS = default_message_set()
ID_TU = MS.id_of("cic.TrafficUpdate")
ID_STATUS = MS.id_of("cic.VehicleStatus")
ID_ACK = MS.id_of("cic.SubscribeAck")
STATUS = MS.cls("cic.VehicleStatus")
_ZERO_MASK = b"\x00\x00\x00\x00"


def client_frame(payload: bytes, opcode: int = OP_BINARY) -> bytes:
    return encode_frame(opcode, payload, mask=_ZERO_MASK)


class Stats:
    def __init__(self) -> None:
        self.t_start = 0.0  # wall-clock window in which samples count
        self.t_end = 0.0
        self.delays = array("d")  # ms
        self.rtts = array("d")  # ms
        self.errors: list[str] = []

    def in_window(self, t: float) -> bool:
        return self.t_start <= t < self.t_end


class SimVehicle(asyncio.Protocol):
    def __init__(self, stats: Stats, host: str, port: int, whoami: str, group: str, relay: bool) -> None:
        self.stats = stats
        self.host, self.port = host, port
        self.whoami = whoami
        self.group = group
        self.relay = relay
        self.transport: asyncio.Transport | None = None
        self.buf = bytearray()
        self.parser = FrameParser(require_mask=False)
        self.state = "handshake"
        self.node_id = 0
        self.accepted = asyncio.get_running_loop().create_future()
        self.closed = False
        self.seq = 0
        self.pending: deque[tuple[int, float, bytes]] = deque(maxlen=16)
        self.msg = STATUS(
            whoami=whoami,
            vehicleType=1,
            automation=1,
            latitude=57.783,
            longitude=12.78,
            heading=0.5,
            speedLongitudinal=10.0,
            length=4.6,
            connectionStatus=1,
        )
        self.updates = 0
        self.last_gseq = -1
        self.gaps = 0

    # -- connection ---------------------------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        key = base64.b64encode(os.urandom(16)).decode()
        req = (
            f"GET /v1/vehicles HTTP/1.1\r\nHost: {self.host}:{self.port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )
        self.transport.write(req.encode())

    def connection_lost(self, exc: Exception | None) -> None:
        self.closed = True
        if not self.accepted.done():
            self.accepted.set_exception(ConnectionError(f"{self.whoami}: connection lost"))

    def data_received(self, data: bytes) -> None:
        buf = self.buf
        buf += data
        if self.state == "handshake":
            end = buf.find(b"\r\n\r\n")
            if end < 0:
                return
            if not buf.startswith(b"HTTP/1.1 101"):
                self.accepted.set_exception(ConnectionError(bytes(buf[:80]).decode("latin-1")))
                return
            del buf[: end + 4]
            self.state = "subscribing"
            sub = MS.new(
                "cic.Subscribe", whoami=self.whoami, vehicleType=1, automation=1, length=4.6, intersection=self.group
            )
            assert self.transport is not None
            self.transport.write(client_frame(MS.frame(sub)))
        try:
            events = self.parser.feed(bytes(buf))
        except WebSocketProtocolError as exc:
            events = exc.events
            self.stats.errors.append(f"{self.whoami}: {exc.reason}")
        buf.clear()
        for ev in events:
            if isinstance(ev, DataMessage):
                self.on_message(ev.payload)
            elif ev.opcode == OP_PING and self.transport is not None:
                self.transport.write(client_frame(ev.payload, OP_PONG))
            elif ev.opcode == OP_CLOSE:
                self.stats.errors.append(f"{self.whoami}: closed {ev.close_code}")
                if self.transport is not None:
                    self.transport.close()

    # -- messages -----------------------------------------------------------------------------------
    def on_message(self, m: bytes) -> None:
        now = time.time()
        try:
            env, msg = MS.decode_frame(m)  # the message's first frame
        except FrameError as exc:
            self.stats.errors.append(f"{self.whoami}: {exc}")
            return
        dt = env.data_type
        if dt == ID_TU:
            tu = msg
            stats = self.stats
            gseq = tu.globalSequence
            if self.last_gseq >= 0 and gseq != self.last_gseq + 1:
                self.gaps += gseq - self.last_gseq - 1
            self.last_gseq = gseq
            if stats.t_start <= now < stats.t_end:
                self.updates += 1
                stats.delays.append((now - tu.globalTimestamp * 1e-6) * 1000.0)
                if not self.relay:
                    self._rtt(m, now)
        elif dt == ID_STATUS:
            if env.sender_stamp == self.node_id and self.stats.in_window(now):
                self._rtt(m, now)
        elif dt == ID_ACK and self.state == "subscribing":
            ack = msg
            if ack.accepted:
                self.node_id = ack.nodeId
                self.state = "active"
                self.accepted.set_result(True)
            else:
                self.accepted.set_exception(ConnectionError(f"{self.whoami}: {ack.reason}"))

    def _rtt(self, m: bytes, now: float) -> None:
        pending = self.pending
        for i in range(len(pending) - 1, -1, -1):
            seq, t_sent, payload = pending[i]
            if payload in m:
                self.stats.rtts.append((now - t_sent) * 1000.0)
                for _ in range(i + 1):  # this one and every older one are done
                    pending.popleft()
                return

    def send_status(self) -> None:
        if self.state != "active" or self.closed or self.transport is None:
            return
        t = time.time()
        us = int(t * 1e6)
        msg = self.msg
        msg.localSequence = self.seq
        msg.localTimestamp = us
        payload = MS.encode(msg)
        ts = TimeStamp.from_micros(us)
        self.transport.write(client_frame(frame_payload(ID_STATUS, payload, sent=ts, sample=ts)))
        self.pending.append((self.seq, t, payload))
        self.seq += 1


async def run_worker(cfg: dict[str, Any], conn: Any) -> None:
    """Connect this worker's vehicles, report ready, run until the window ends, send back the results."""
    loop = asyncio.get_running_loop()
    stats = Stats()
    host, port = cfg["host"], cfg["port"]
    relay = cfg["relay"] == "immediate"
    vehicles: list[SimVehicle] = []
    ids = cfg["ids"]
    group_size = cfg["group_size"]

    async def connect_one(i: int) -> SimVehicle:
        for attempt in range(4):  # a busy machine may time a handshake out: try again, as comm_5g would
            _t, p = await loop.create_connection(
                lambda: SimVehicle(stats, host, port, f"V{i:05d}", f"g{i // group_size}", relay), host, port
            )
            try:
                await p.accepted
                return p
            except ConnectionError:
                if attempt == 3:
                    raise
                await asyncio.sleep(0.5)
        raise AssertionError("unreachable")

    for batch in range(0, len(ids), 50):
        vehicles += await asyncio.gather(*(connect_one(i) for i in ids[batch : batch + 50]))
    conn.send(("ready", len(vehicles)))
    t_start, t_end = await loop.run_in_executor(None, conn.recv)
    stats.t_start, stats.t_end = t_start, t_end
    rate = cfg["rate"]
    phases = 10
    buckets = [vehicles[k::phases] for k in range(phases)]
    period = 1.0 / rate / phases
    nxt = loop.time()
    k = 0
    cpu0 = time.process_time()
    late = 0
    while time.time() < t_end + 0.3:
        for v in buckets[k]:
            v.send_status()
        k = (k + 1) % phases
        nxt += period
        d = nxt - loop.time()
        if d > 0:
            await asyncio.sleep(d)
        else:
            late += 1
            if d < -0.1:
                nxt = loop.time()
    cpu = time.process_time() - cpu0
    window = t_end - t_start
    result = {
        "rates": [v.updates / window for v in vehicles],
        "gaps": sum(v.gaps for v in vehicles),
        "delays": stats.delays.tobytes(),
        "rtts": stats.rtts.tobytes(),
        "errors": stats.errors[:20],
        "n_errors": len(stats.errors),
        "cpu": cpu,
        "wall": time.time() - t_start,
        "late_send_slots": late,
    }
    for v in vehicles:
        if v.transport is not None:
            v.transport.close()
    conn.send(("done", result))


def worker_main(cfg: dict[str, Any], conn: Any) -> None:
    try:
        asyncio.run(run_worker(cfg, conn))
    except Exception as exc:  # report, do not hang the parent
        conn.send(("error", repr(exc)))
