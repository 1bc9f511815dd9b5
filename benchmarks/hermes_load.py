"""Load generator for bench_hermes.py: a bulk fleet that costs little, and a few probes that measure.

The generator shares the machine (2 cores here) with the server under test, so most vehicles are a
:class:`BulkFleet`: plain non-blocking sockets in one process, no event loop, no parsing.  Each bulk vehicle
subscribes once, then sends a pre-encoded ``cic.VehicleStatus`` frame at 20 Hz (phases staggered across
vehicles) in which only the 4 bytes of localSequence change, and reads what it is sent every
``read_every`` seconds, walking WebSocket frame headers only: it counts data frames (its update rate),
answers pings and notices closes, and never decodes OD4 or protobuf.

A few vehicles are probes (:class:`SimVehicle`, in their own asyncio process): minimal WebSocket clients on a
raw asyncio protocol that parse everything.  Each probe subscribes, sends a status at 20 Hz, and measures on
every traffic update:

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
import multiprocessing as mp
import os
import socket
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

    ports: dict[int, int] = cfg.get("ports") or {}  # a vehicle's own server (several Hermes sites)

    async def connect_one(i: int) -> SimVehicle:
        at = ports.get(i, port)
        for attempt in range(4):  # a busy machine may time a handshake out: try again, as comm_5g would
            _t, p = await loop.create_connection(
                lambda: SimVehicle(stats, host, at, f"V{i:05d}", f"g{i // group_size}", relay), host, at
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
    cpu0 = 0.0
    started = False
    seq0 = seq1 = -1
    cpu1 = 0.0
    late = 0
    while time.time() < t_end + 0.3:
        if not started and time.time() >= t_start:
            started, cpu0 = True, time.process_time()
            seq0 = sum(v.seq for v in vehicles)
        if seq1 < 0 and time.time() >= t_end:
            seq1, cpu1 = sum(v.seq for v in vehicles), time.process_time()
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
    cpu = (cpu1 if seq1 >= 0 else time.process_time()) - cpu0  # within the window
    window = t_end - t_start
    result = {
        "rates": [v.updates / window for v in vehicles],
        "gaps": sum(v.gaps for v in vehicles),
        "delays": stats.delays.tobytes(),
        "rtts": stats.rtts.tobytes(),
        "errors": stats.errors[:20],
        "n_errors": len(stats.errors),
        "cpu": cpu,
        "sent": (seq1 if seq1 >= 0 else sum(v.seq for v in vehicles)) - seq0 if started else 0,  # in the window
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


# -- the bulk fleet ---------------------------------------------------------------------------------------

#: localSequence starts here: every value up to 2**28 - 1 is a 4-byte varint, so a status frame keeps its
#: length and only those 4 bytes change from one status to the next
_SEQ0 = 1 << 21
_SEQ_SENTINEL = 0x0ABCDEF


def _varint4(n: int) -> bytes:
    """``n`` (2**21 <= n < 2**28) as protobuf writes it: 4 bytes."""
    return bytes(((n & 0x7F) | 0x80, ((n >> 7) & 0x7F) | 0x80, ((n >> 14) & 0x7F) | 0x80, n >> 21))


def status_template(whoami: str) -> tuple[bytearray, int]:
    """(a client WebSocket frame carrying one status of ``whoami``, the offset of its localSequence bytes).

    The status is built and framed by the project's encoder once; sending it again with a new localSequence
    is a 4-byte write.  Its timestamps stay as built: Hermes checks their range, not their age."""
    from tests.support.hermes import plausible_status

    us = time.time_ns() // 1000
    msg = plausible_status(whoami, _SEQ_SENTINEL, us)
    ts = TimeStamp.from_micros(us)
    frame = client_frame(frame_payload(ID_STATUS, MS.encode(msg), sent=ts, sample=ts))
    marker = _varint4(_SEQ_SENTINEL)
    at = frame.find(marker)
    if at < 0 or frame.find(marker, at + 1) >= 0:
        raise AssertionError("the localSequence bytes are not unique in the status frame")
    return bytearray(frame), at


class _Bulk:
    """One bulk vehicle: its socket, its status frame and what it has read."""

    __slots__ = ("frame", "frames", "hdr", "pong", "seq", "seq_at", "skip", "sock", "whoami")

    def __init__(self, whoami: str, sock: socket.socket) -> None:
        self.whoami = whoami
        self.sock = sock
        self.frame, self.seq_at = status_template(whoami)
        self.seq = _SEQ0
        self.frames = 0  # data frames read (each one traffic update in periodic mode, or one relay message)
        self.skip = 0  # payload bytes of the current frame still to skip
        self.hdr = b""  # a frame header split across reads
        self.pong: bytes | None = None  # the payload of a ping to answer, when it arrives split


def _handshake(sock: socket.socket, host: str, port: int) -> bytes:
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET /v1/vehicles HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    buf = b""
    while b"\r\n\r\n" not in buf:
        chunk = sock.recv(4096)
        if not chunk:
            raise ConnectionError("closed during the handshake")
        buf += chunk
    head, rest = buf.split(b"\r\n\r\n", 1)
    if not head.startswith(b"HTTP/1.1 101"):
        raise ConnectionError(head[:80].decode("latin-1"))
    return rest


def _subscribe(sock: socket.socket, rest: bytes, whoami: str, group: str) -> None:
    """Subscribe and wait for the Ack, with the project's parsers: this happens once per vehicle."""
    sub = MS.new("cic.Subscribe", whoami=whoami, vehicleType=1, automation=1, length=4.6, intersection=group)
    sock.sendall(client_frame(MS.frame(sub)))
    parser = FrameParser(require_mask=False)
    data = rest
    while True:
        for ev in parser.feed(data):
            if isinstance(ev, DataMessage):
                env, msg = MS.decode_frame(ev.payload)
                if env.data_type == ID_ACK:
                    if not msg.accepted:
                        raise ConnectionError(f"{whoami}: {msg.reason}")
                    return
            elif ev.opcode == OP_CLOSE:
                raise ConnectionError(f"{whoami}: closed {ev.close_code}")
        data = sock.recv(65536)
        if not data:
            raise ConnectionError(f"{whoami}: closed before its Ack")


class BulkFleet:
    """Many vehicles in one process at little CPU: see the module's docstring."""

    def __init__(
        self,
        host: str,
        port: int,
        names: list[tuple[str, str]] | list[tuple[str, str, int]],
        *,
        read_every: float = 0.2,
    ) -> None:
        self.host, self.port = host, port
        self.names = names  # (whoami, group) or (whoami, group, the port of its own server)
        self.read_every = read_every
        self.vehicles: list[_Bulk] = []
        self.errors: list[str] = []
        self.closed = 0
        self.sent = 0
        self._buf = bytearray(1 << 18)
        self._view = memoryview(self._buf)

    def connect(self) -> None:
        for name in self.names:
            whoami, group = name[0], name[1]
            port = name[2] if len(name) > 2 else self.port
            for attempt in range(4):  # a busy machine may time a handshake out: try again, as comm_5g would
                sock = socket.create_connection((self.host, port), timeout=30)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                try:
                    _subscribe(sock, _handshake(sock, self.host, port), whoami, group)
                    break
                except (ConnectionError, OSError):
                    sock.close()
                    if attempt == 3:
                        raise
                    time.sleep(0.5)
            sock.setblocking(False)
            self.vehicles.append(_Bulk(whoami, sock))

    def send(self, v: _Bulk) -> None:
        frame, at = v.frame, v.seq_at
        n = v.seq = v.seq + 1
        frame[at] = (n & 0x7F) | 0x80
        frame[at + 1] = ((n >> 7) & 0x7F) | 0x80
        frame[at + 2] = ((n >> 14) & 0x7F) | 0x80
        frame[at + 3] = n >> 21
        try:
            sent = v.sock.send(frame)
        except BlockingIOError:
            sent = 0
        except OSError as exc:
            self._lost(v, repr(exc))
            return
        if sent != len(frame):  # the kernel's buffer is full: the server does not read; count, do not queue
            self.errors.append(f"{v.whoami}: short send {sent}/{len(frame)}")
        else:
            self.sent += 1

    def read(self, v: _Bulk) -> None:
        """Everything ``v`` has been sent since the last read, walked frame header by frame header."""
        buf, view = self._buf, self._view
        while True:
            try:
                n = v.sock.recv_into(buf)
            except BlockingIOError:
                return
            except OSError as exc:
                self._lost(v, repr(exc))
                return
            if n == 0:
                self._lost(v, "closed by the server")
                return
            self._walk(v, view[:n])
            if n < len(buf):
                return

    def _walk(self, v: _Bulk, data: memoryview) -> None:
        pos, end = 0, len(data)
        skip = v.skip
        if skip:
            if v.pong is not None:  # the rest of a ping's payload
                take = min(skip, end)
                v.pong += bytes(data[:take])
                if take == skip:
                    self._pong(v, v.pong)
                    v.pong = None
            if skip >= end:
                v.skip = skip - end
                return
            pos = skip
        if v.hdr:  # a header split across reads: put it back in front
            data = memoryview(v.hdr + bytes(data[pos:]))
            pos, end = 0, len(data)
            v.hdr = b""
        while pos < end:
            if end - pos < 2:
                v.hdr = bytes(data[pos:])
                break
            b0, b1 = data[pos], data[pos + 1]
            length = b1 & 0x7F
            h = 2
            if length == 126:
                h = 4
            elif length == 127:
                h = 10
            if end - pos < h:
                v.hdr = bytes(data[pos:])
                break
            if h == 4:
                length = int.from_bytes(data[pos + 2 : pos + 4], "big")
            elif h == 10:
                length = int.from_bytes(data[pos + 2 : pos + 10], "big")
            op = b0 & 0x0F
            pos += h
            if op in (OP_BINARY, 0):
                if b0 & 0x80:
                    v.frames += 1
            elif op == OP_PING:
                if end - pos >= length:
                    self._pong(v, bytes(data[pos : pos + length]))
                else:
                    v.pong = bytes(data[pos:end])
            elif op == OP_CLOSE:
                self._lost(v, "close frame from the server")
                return
            else:
                self.errors.append(f"{v.whoami}: unexpected opcode {op}")
            pos += length
        v.skip = pos - end if pos > end else 0
        if v.pong is not None and v.skip == 0:
            self._pong(v, v.pong)
            v.pong = None

    def _pong(self, v: _Bulk, payload: bytes) -> None:
        try:
            v.sock.send(client_frame(payload, OP_PONG))
        except OSError as exc:
            self._lost(v, repr(exc))

    def _lost(self, v: _Bulk, why: str) -> None:
        if v.sock.fileno() >= 0:
            self.closed += 1
            self.errors.append(f"{v.whoami}: {why}")
            v.sock.close()

    def run(self, t_start: float, t_end: float, rate: float, phases: int = 10) -> dict[str, Any]:
        """Send and read until ``t_end`` (+0.3 s); rates are counted between the read passes nearest the
        window's ends (at most one update off over the window)."""
        vs = [v for v in self.vehicles]
        slots = [vs[k::phases] for k in range(phases)]
        period = 1.0 / rate / phases
        reads_per_pass = max(1, round(self.read_every / period))
        readers = [vs[k::reads_per_pass] for k in range(reads_per_pass)]
        first: dict[int, tuple[int, float]] = {}
        last: dict[int, tuple[int, float]] = {}
        sent0, sent1 = 0, -1
        cpu0 = cpu1 = 0.0
        started = False
        late = 0
        k = r = 0
        nxt = time.monotonic()
        while True:
            now = time.time()
            if now >= t_end + 0.3:
                break
            if not started and now >= t_start:
                started, cpu0, sent0 = True, time.process_time(), self.sent
            if sent1 < 0 and now >= t_end:
                sent1, cpu1 = self.sent, time.process_time()
            for v in slots[k]:
                if v.sock.fileno() >= 0:
                    self.send(v)
            for v in readers[r]:
                if v.sock.fileno() >= 0:
                    self.read(v)
                    t = time.time()
                    if t_start <= t < t_end:
                        first.setdefault(id(v), (v.frames, t))
                        last[id(v)] = (v.frames, t)
            k = (k + 1) % phases
            r = (r + 1) % reads_per_pass
            nxt += period
            d = nxt - time.monotonic()
            if d > 0:
                time.sleep(d)
            else:
                late += 1
                if d < -0.1:
                    nxt = time.monotonic()
        cpu = (cpu1 if sent1 >= 0 else time.process_time()) - cpu0  # within the window
        rates = []
        for v in vs:
            a, b = first.get(id(v)), last.get(id(v))
            rates.append((b[0] - a[0]) / (b[1] - a[1]) if a and b and b[1] > a[1] else 0.0)
        return {
            "rates": rates,
            "cpu": cpu,
            "sent": (sent1 if sent1 >= 0 else self.sent) - sent0,  # within the window
            "late_send_slots": late,
            "errors": self.errors[:20],
            "n_errors": len(self.errors),
            "closed": self.closed,
        }

    def close(self) -> None:
        for v in self.vehicles:
            v.sock.close()


def bulk_main(cfg: dict[str, Any], conn: Any) -> None:
    """Process entry of a bulk fleet: connect, report ready, run the window, report."""
    try:
        fleet = BulkFleet(cfg["host"], cfg["port"], cfg["names"], read_every=cfg.get("read_every", 0.2))
        fleet.connect()
        conn.send(("ready", len(fleet.vehicles)))
        t_start, t_end = conn.recv()
        result = fleet.run(t_start, t_end, cfg["rate"])
        fleet.close()
        conn.send(("done", result))
    except Exception as exc:  # report, do not hang the parent
        conn.send(("error", repr(exc)))


class LoadWorkers:
    """The load generator's processes (probes, bulk fleets), spawned, started together, and collected."""

    def __init__(self) -> None:
        self._ctx = mp.get_context("spawn")
        self.workers: list[tuple[Any, Any]] = []

    def start(self, target: Any, cfg: dict[str, Any]) -> None:
        """A process running ``target(cfg, conn)`` (:func:`worker_main` or :func:`bulk_main`)."""
        parent, child = self._ctx.Pipe()
        w = self._ctx.Process(target=target, args=(cfg, child), daemon=True)
        w.start()
        self.workers.append((w, parent))

    def ready(self, timeout: float, why: str = "") -> None:
        """Wait until every worker has connected its vehicles."""
        for _w, conn in self.workers:
            if not conn.poll(timeout):
                raise RuntimeError(f"a load worker did not connect its vehicles in {timeout:.0f} s")
            kind, info = conn.recv()
            if kind != "ready":
                raise RuntimeError(f"load worker failed: {info}{why}")

    def go(self, t_start: float, t_end: float) -> None:
        for _w, conn in self.workers:
            conn.send((t_start, t_end))

    def results(self, timeout: float = 60.0) -> list[dict[str, Any]]:
        """Every worker's report, in the order they were started."""
        out = []
        for _w, conn in self.workers:
            if not conn.poll(timeout):
                raise RuntimeError("a load worker did not report")
            kind, info = conn.recv()
            if kind != "done":
                raise RuntimeError(f"load worker failed: {info}")
            out.append(info)
        return out

    def stop(self) -> None:
        for w, _conn in self.workers:
            w.join(timeout=10)
            if w.is_alive():
                w.kill()
