"""Soak of a real ``cic hermes`` on 127.0.0.1: healthy vehicles with churn, and hostile clients (issue 12, item 7).

``--vehicles`` healthy vehicles (default 500) in groups of ``--group-size`` (10) send a ``cic.VehicleStatus`` at
20 Hz for ``--minutes`` (10).  Every minute ``--churn`` of them (10 %) leave (a close frame) and as many new
ones subscribe in their place.  One hostile client per 50 vehicles (at least one) joins a group of healthy
vehicles and rotates through the attacks below, one connection per attack, each for at most
``--attack-seconds`` (12 s) or until Hermes closes it:

==================== =========================================================== ====================
attack               what the client sends                                       expected
==================== =========================================================== ====================
ping_flood           ping frames as fast as it can, after Subscribe               4430 (frame budget)
empty_continuations  a binary frame without FIN, then empty continuations         4430 (frame budget)
fragment_flood       1-byte fragments of one message, never FIN                   4430 (frame budget)
data_flood           statuses at ~5000/s (over the data frame budget)             4430 (frame budget)
rate_abuse           statuses at ~400/s (under the budget, over the rate limit)   4429 (rate limit)
oversize             one 70,000-byte message                                      1009
malformed            garbage frames at 50/s                                       4400
out_of_range         NaN position, 1e9 m/s, a time before 1970, 6 KB of padding    stays open, dropped
padded_status        statuses padded to 60 KB (under the 64 KiB message limit)    stays open
non_utf8_whoami      a Subscribe whose whoami is not UTF-8                        4400
no_subscribe         the WebSocket handshake, then nothing                        4400 (5 s)
slowloris            an HTTP request head, one byte a second                      closed (10 s, no code)
==================== =========================================================== ====================

The budget code 4430 (``CLOSE_BUDGET``) is new in issue 12: a Hermes without per-connection frame budgets
may close a flood another way (1009 for too many fragments) or not at all; the table printed at the end
shows each attack's expected and observed closes, so either is plain to see.

Reported: for the healthy vehicles, updates lost and reordered (from the globalSequence each one received),
the update rate each saw (min / p1 / median), the largest status frame received (a hostile status must not
make the others' larger), closes by Hermes; Hermes' RSS at start, middle and end (flat within 10 %) and its
drop counters.  Everything runs on 127.0.0.1.

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_soak [--vehicles N] [--minutes M]
[--procs P] [--json FILE]``
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import math
import multiprocessing as mp
import os
import random
import signal
import sys
import time
from collections import Counter
from typing import Any

from benchmarks.bench_hermes import start_hermes
from benchmarks.hermes_load import ID_TU, MS, SimVehicle, Stats, client_frame
from benchmarks.support import calibrate, hermes_metrics, pct, proc_cpu, proc_rss_mb, status_frame
from odvd import FrameError, TimeStamp, frame_payload, split_frames
from services.common.wsframe import (
    OP_BINARY,
    OP_CLOSE,
    OP_CONT,
    OP_PING,
    OP_PONG,
    DataMessage,
    FrameParser,
    WebSocketProtocolError,
    encode_close,
    encode_frame,
)

ZERO_MASK = b"\x00\x00\x00\x00"
RATE = 20.0

#: attack -> the close Hermes should answer it with ("open": it must stay open, its frames dropped)
EXPECTED: dict[str, str] = {
    "ping_flood": "4430",
    "empty_continuations": "4430",
    "fragment_flood": "4430",
    "data_flood": "4430",
    "rate_abuse": "4429",
    "oversize": "1009",
    "malformed": "4400",
    "out_of_range": "open",
    "padded_status": "open",
    "non_utf8_whoami": "4400",
    "no_subscribe": "4400",
    "slowloris": "closed",
}
ATTACKS = tuple(EXPECTED)


# --- healthy vehicles --------------------------------------------------------------------------------
class Healthy(SimVehicle):
    """A vehicle link that checks every update it receives: globalSequence one above the last (else lost or
    reordered), the size of every status frame in it, and that Hermes never closes it."""

    def __init__(self, stats: Stats, host: str, port: int, whoami: str, group: str) -> None:
        super().__init__(stats, host, port, whoami, group, False)
        self.lost = 0
        self.reordered = 0
        self.n_updates = 0
        self.t_first = 0.0
        self.t_last = 0.0
        self.max_status = 0
        self.server_close: int | None = None
        self.leaving = False
        self.dropped = False

    def data_received(self, data: bytes) -> None:
        if self.state == "handshake":
            super().data_received(data)
            return
        try:
            events = self.parser.feed(data)
        except WebSocketProtocolError as exc:
            events = exc.events
            self.stats.errors.append(f"{self.whoami}: {exc.reason}")
        for ev in events:
            if isinstance(ev, DataMessage):
                self.on_message(ev.payload)
            elif ev.opcode == OP_PING and self.transport is not None:  # Hermes' keepalive
                self.transport.write(client_frame(ev.payload, OP_PONG))
            elif ev.opcode == OP_CLOSE:
                if not self.leaving:
                    self.server_close = ev.close_code
                if self.transport is not None:
                    self.transport.close()

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.leaving and self.server_close is None and self.state == "active":
            self.dropped = True
        super().connection_lost(exc)

    def on_message(self, m: bytes) -> None:
        now = time.time()
        try:
            env, tu = MS.decode_frame(m)
            spans = list(split_frames(m))
        except FrameError as exc:
            self.stats.errors.append(f"{self.whoami}: {exc}")
            return
        if env.data_type != ID_TU or tu is None or self.state != "active":
            if not self.accepted.done():
                super().on_message(m)  # the SubscribeAck
            return
        gseq = tu.globalSequence
        last = self.last_gseq
        if last >= 0:
            if gseq <= last:
                self.reordered += 1
                return
            self.lost += gseq - last - 1
        else:
            self.t_first = now
        self.last_gseq = gseq
        self.n_updates += 1
        self.t_last = now
        for start, end in spans[1:]:
            if end - start + 5 > self.max_status:
                self.max_status = end - start + 5

    def leave(self) -> None:
        self.leaving = True
        if self.transport is not None and not self.closed:
            self.transport.write(encode_close(1000, "leaving", mask=ZERO_MASK))
            self.transport.close()

    def summary(self) -> dict[str, Any]:
        span = self.t_last - self.t_first
        return {
            "updates": self.n_updates,
            "lost": self.lost,
            "reordered": self.reordered,
            "rate": (self.n_updates - 1) / span if span > 1.0 else float("nan"),
            "max_status": self.max_status,
            "server_close": self.server_close,
            "dropped": self.dropped,
        }


async def healthy_worker(cfg: dict[str, Any], conn: Any) -> None:
    loop = asyncio.get_running_loop()
    stats = Stats()
    host, port = cfg["host"], cfg["port"]
    rng = random.Random(cfg["seed"])
    next_id = iter(cfg["spare_ids"])
    active: list[Healthy] = []
    left: list[Healthy] = []
    group_of: dict[int, str] = {}

    async def connect_one(i: int, group: str) -> Healthy | None:
        for attempt in range(5):
            try:
                _t, p = await loop.create_connection(lambda: Healthy(stats, host, port, f"S{i:06d}", group), host, port)
            except OSError:
                await asyncio.sleep(0.5 + attempt)
                continue
            # not wait_for: a late SubscribeAck must find its future still there (a busy machine is slow)
            await asyncio.wait((p.accepted,), timeout=60)
            if p.accepted.done() and p.accepted.exception() is None:
                return p
            if p.transport is not None:
                p.transport.close()  # frees the whoami for the next attempt
            await asyncio.sleep(0.5 + attempt)
        stats.errors.append(f"S{i:06d}: could not subscribe")
        return None

    ids = cfg["ids"]
    for i in ids:
        group_of[i] = f"g{i // cfg['group_size']}"
    for batch in range(0, len(ids), 50):
        got = await asyncio.gather(*(connect_one(i, group_of[i]) for i in ids[batch : batch + 50]))
        active += [p for p in got if p is not None]
    conn.send(("ready", len(active)))
    t_start, t_end = await loop.run_in_executor(None, conn.recv)
    stats.t_start, stats.t_end = t_start, t_end
    joined = 0
    churn_tasks: list[asyncio.Task[None]] = []

    async def replace(group: str) -> None:
        nonlocal joined
        p = await connect_one(next(next_id), group)
        if p is not None:
            active.append(p)
            joined += 1

    period = 1.0 / RATE / 10
    nxt = loop.time()
    k = 0
    next_churn = t_start + 60.0
    cpu0 = time.process_time()
    while time.time() < t_end:
        for v in active[k::10]:
            v.send_status()
        k = (k + 1) % 10
        if time.time() >= next_churn:
            next_churn += 60.0
            n = max(1, round(cfg["churn"] * len(active)))
            for v in rng.sample(active, min(n, len(active))):
                active.remove(v)
                v.leave()
                left.append(v)
                churn_tasks.append(asyncio.create_task(replace(v.group)))
        nxt += period
        d = nxt - loop.time()
        if d > 0:
            await asyncio.sleep(d)
        elif d < -0.1:
            nxt = loop.time()
    await asyncio.gather(*churn_tasks, return_exceptions=True)
    result = {
        "vehicles": [v.summary() for v in active + left],
        "joined": joined,
        "left": len(left),
        "errors": stats.errors[:20],
        "n_errors": len(stats.errors),
        "cpu": time.process_time() - cpu0,
    }
    for v in active:
        v.leave()
    conn.send(("done", result))


# --- hostile clients ---------------------------------------------------------------------------------
class Hostile:
    """One raw connection to Hermes for one attack: the HTTP upgrade by hand, then whatever the attack sends;
    a reader notes the close code Hermes sends (or that the connection ended without one)."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None
        self.code: str | None = None  # "4430", "eof", "reset", ...
        self.ended = asyncio.Event()
        self.acked = asyncio.Event()  # a data message came (the SubscribeAck)
        self._task: asyncio.Task[None] | None = None

    async def open_tcp(self) -> None:
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)

    def request(self) -> bytes:
        key = base64.b64encode(os.urandom(16)).decode()
        return (
            f"GET /v1/vehicles HTTP/1.1\r\nHost: {self.host}:{self.port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()

    async def handshake(self) -> None:
        await self.open_tcp()
        assert self.reader is not None and self.writer is not None
        self.writer.write(self.request())
        head = await asyncio.wait_for(self.reader.readuntil(b"\r\n\r\n"), 15)
        if not head.startswith(b"HTTP/1.1 101"):
            raise ConnectionError(head[:60].decode("latin-1"))
        self._task = asyncio.create_task(self._read())

    async def _read(self) -> None:
        assert self.reader is not None
        parser = FrameParser(require_mask=False, max_message_size=1 << 24)
        try:
            while True:
                data = await self.reader.read(65536)
                if not data:
                    self.code = self.code or "eof"
                    return
                try:
                    events = parser.feed(data)
                except WebSocketProtocolError as exc:
                    self.code = f"bad frame {exc.code}"
                    return
                for ev in events:
                    if isinstance(ev, DataMessage):
                        self.acked.set()
                    elif ev.opcode == OP_CLOSE:
                        self.code = str(ev.close_code)
                        return
        except (ConnectionError, OSError):
            self.code = self.code or "reset"
        finally:
            self.ended.set()

    async def subscribe(self, whoami: str, group: str) -> None:
        sub = MS.new("cic.Subscribe", whoami=whoami, vehicleType=1, automation=1, length=4.6, intersection=group)
        await self.send(client_frame(MS.frame(sub)))
        with contextlib.suppress(TimeoutError):  # the attack is on a subscribed link: its budgets, not the first
            await asyncio.wait_for(self.acked.wait(), 10)

    async def send(self, data: bytes) -> bool:
        """Write and drain; False once the connection is gone."""
        if self.ended.is_set() or self.writer is None:
            return False
        try:
            self.writer.write(data)
            await asyncio.wait_for(self.writer.drain(), 2.0)
        except (ConnectionError, OSError):
            return False
        except TimeoutError:  # backed up: Hermes stopped reading (it may be closing)
            return not self.ended.is_set()
        return not self.ended.is_set()

    async def wait(self, seconds: float) -> str:
        try:
            await asyncio.wait_for(self.ended.wait(), seconds)
        except TimeoutError:
            return "open"
        return self.code or "eof"

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        if self._task is not None:
            self._task.cancel()


def _padded(frame: bytes, size: int) -> bytes:
    """The status frame with an unknown field of ``size`` bytes appended to its payload."""
    env_payload = MS.decode_frame(frame)[0].payload
    pad = bytes((0xFA, 0x3E)) + _uv(size) + bytes(size)  # field 999, wire type 2
    us = int(time.time() * 1e6)
    ts = TimeStamp.from_micros(us)
    return frame_payload(MS.id_of("cic.VehicleStatus"), env_payload + pad, sent=ts, sample=ts)


def _uv(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


async def attack(name: str, h: Hostile, whoami: str, group: str, limit: float) -> str:
    """Run one attack on a new connection; the close Hermes answered with (or "open")."""
    t_end = time.monotonic() + limit
    if name == "slowloris":
        await h.open_tcp()
        assert h.writer is not None and h.reader is not None
        req = h.request()
        reader = h.reader

        async def watch() -> None:
            try:
                data = await reader.read(1)
                h.code = "eof" if not data else f"answered {data!r}"
            except (ConnectionError, OSError):
                h.code = "reset"
            h.ended.set()

        h._task = asyncio.create_task(watch())
        for b in req:
            if not await h.send(bytes((b,))) or time.monotonic() > t_end:
                break
            if await h.wait(1.0) != "open":
                break
        observed = await h.wait(max(0.0, t_end - time.monotonic()))
        return "closed" if observed in ("eof", "reset") else observed  # before any handshake: no close code
    await h.handshake()
    if name == "no_subscribe":
        return await h.wait(limit)
    if name == "non_utf8_whoami":
        sub = MS.new("cic.Subscribe", whoami="AxB", vehicleType=1, automation=1, length=4.6, intersection=group)
        frame = MS.frame(sub).replace(b"\x03AxB", b"\x03A\xffB", 1)
        await h.send(client_frame(frame))
        return await h.wait(limit)
    await h.subscribe(whoami, group)
    if name == "ping_flood":
        batch = client_frame(b"p", OP_PING) * 500
        while time.monotonic() < t_end and await h.send(batch):
            await asyncio.sleep(0)
    elif name == "empty_continuations":
        await h.send(encode_frame(OP_BINARY, b"", fin=False, mask=ZERO_MASK))
        batch = encode_frame(OP_CONT, b"", fin=False, mask=ZERO_MASK) * 500
        while time.monotonic() < t_end and await h.send(batch):
            await asyncio.sleep(0)
    elif name == "fragment_flood":
        await h.send(encode_frame(OP_BINARY, b"\x0d", fin=False, mask=ZERO_MASK))
        batch = encode_frame(OP_CONT, b"\x00", fin=False, mask=ZERO_MASK) * 500
        while time.monotonic() < t_end and await h.send(batch):
            await asyncio.sleep(0)
    elif name == "data_flood":
        seq = 0
        while time.monotonic() < t_end:
            batch = b"".join(client_frame(status_frame(whoami, seq + i)) for i in range(50))
            seq += 50
            if not await h.send(batch):
                break
            await asyncio.sleep(0.01)
    elif name == "rate_abuse":
        seq = 0
        while time.monotonic() < t_end:
            batch = b"".join(client_frame(status_frame(whoami, seq + i)) for i in range(20))
            seq += 20
            if not await h.send(batch):
                break
            await asyncio.sleep(0.05)
    elif name == "oversize":
        await h.send(client_frame(bytes(70_000)))
    elif name == "malformed":
        rng = random.Random(whoami)
        while time.monotonic() < t_end:
            if not await h.send(client_frame(b"\x0d\xa4\x08\x00\x00" + rng.randbytes(8))):
                break
            await asyncio.sleep(0.02)
    elif name in ("out_of_range", "padded_status"):
        seq = 0
        kinds = (
            lambda s: _padded(status_frame(whoami, s), 6_000 if name == "out_of_range" else 60_000),
            lambda s: status_frame(whoami, s, latitude=math.nan),
            lambda s: status_frame(whoami, s, speedLongitudinal=1e9),
            lambda s: status_frame(whoami, s, localTimestamp=-(2**62)),
        )
        t_stop = min(t_end, time.monotonic() + 6.0)  # stays open if all is well: six seconds of it will do
        while time.monotonic() < t_stop:
            kind = kinds[0] if name == "padded_status" else kinds[seq % len(kinds)]
            if not await h.send(client_frame(kind(seq))):
                break
            seq += 1
            await asyncio.sleep(1.0 / RATE)
        return await h.wait(0.5)
    return await h.wait(max(0.5, t_end - time.monotonic()))


async def hostile_worker(cfg: dict[str, Any], conn: Any) -> None:
    host, port = cfg["host"], cfg["port"]
    conn.send(("ready", len(cfg["groups"])))
    loop = asyncio.get_running_loop()
    t_start, t_end = await loop.run_in_executor(None, conn.recv)
    await asyncio.sleep(max(0.0, t_start - time.time()))
    log: list[tuple[str, str, float]] = []

    async def one(k: int, group: str) -> None:
        n = 0
        while True:
            name = ATTACKS[(k + n) % len(ATTACKS)]
            # the slowloris waits out Hermes' handshake timeout (10 s)
            longest = max(cfg["attack_seconds"], 15.0) if name == "slowloris" else cfg["attack_seconds"]
            if time.time() + longest > t_end:
                break  # an attack cut short by the end of the run would show as "open" without Hermes' answer
            h = Hostile(host, port)
            t0 = time.monotonic()
            limit = longest
            try:
                observed = await attack(name, h, f"H{k}-{n}", group, limit)
            except (ConnectionError, OSError, TimeoutError, asyncio.IncompleteReadError) as exc:
                observed = f"error {type(exc).__name__}"
            finally:
                h.close()
            log.append((name, observed, time.monotonic() - t0))
            n += 1
            await asyncio.sleep(0.5)

    await asyncio.gather(*(one(k, g) for k, g in enumerate(cfg["groups"])))
    conn.send(("done", {"attacks": log}))


def _worker(kind: str, cfg: dict[str, Any], conn: Any) -> None:
    try:
        asyncio.run(healthy_worker(cfg, conn) if kind == "healthy" else hostile_worker(cfg, conn))
    except Exception as exc:  # report, do not hang the parent
        conn.send(("error", repr(exc)))


# --- the run -----------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> dict[str, Any]:
    n = args.vehicles
    hermes, port, log_lines = start_hermes("periodic", RATE, None)
    ctx = mp.get_context("spawn")
    workers = []
    n_groups = math.ceil(n / args.group_size)
    n_hostile = max(1, n // args.hostile_every) if args.hostile_every else 0
    hostile_groups = [f"g{(k * n_groups) // n_hostile}" for k in range(n_hostile)]
    spare = 10 * n + 1000  # ids of the vehicles that join in place of those that leave
    try:
        for p in range(args.procs):
            parent, child = ctx.Pipe()
            cfg = {
                "host": "127.0.0.1",
                "port": port,
                "ids": list(range(p, n, args.procs)),
                "spare_ids": list(range(spare + p * 100_000, spare + (p + 1) * 100_000)),
                "group_size": args.group_size,
                "churn": args.churn,
                "seed": args.seed + p,
            }
            w = ctx.Process(target=_worker, args=("healthy", cfg, child), daemon=True)
            w.start()
            workers.append((w, parent))
        parent, child = ctx.Pipe()
        hcfg = {"host": "127.0.0.1", "port": port, "groups": hostile_groups, "attack_seconds": args.attack_seconds}
        hw = ctx.Process(target=_worker, args=("hostile", hcfg, child), daemon=True)
        hw.start()
        workers.append((hw, parent))
        for _w, c in workers:
            if not c.poll(max(180.0, 0.5 * n)):
                raise RuntimeError("a load worker did not connect its vehicles in time")
            kind, info = c.recv()
            if kind != "ready":
                raise RuntimeError(f"load worker failed: {info}; Hermes said: {''.join(log_lines[-5:])}")
        t_start = time.time() + 5.0
        t_end = t_start + 60.0 * args.minutes
        for _w, c in workers:
            c.send((t_start, t_end))
        rss: list[tuple[float, float]] = []
        cpu0 = None
        while time.time() < t_end:
            now = time.time()
            if now >= t_start:
                rss.append((now - t_start, proc_rss_mb(hermes.pid)[0]))
                if cpu0 is None:
                    cpu0 = (proc_cpu(hermes.pid), now)
            time.sleep(min(5.0, max(0.1, t_end - time.time())))
        rss.append((time.time() - t_start, proc_rss_mb(hermes.pid)[0]))
        cpu1 = (proc_cpu(hermes.pid), time.time())
        counters = hermes_metrics(port)
        results = []
        for _w, c in workers:
            if not c.poll(120):
                raise RuntimeError("a load worker did not report")
            kind, info = c.recv()
            if kind != "done":
                raise RuntimeError(f"load worker failed: {info}")
            results.append(info)
        alive = hermes.poll() is None
    finally:
        for w, _c in workers:
            w.join(timeout=10)
            if w.is_alive():
                w.kill()
        hermes.send_signal(signal.SIGTERM)
        try:
            hermes.wait(timeout=30)
        except Exception:
            hermes.kill()
    healthy = [v for r in results[:-1] for v in r["vehicles"]]
    attacks = results[-1]["attacks"]
    rates = [v["rate"] for v in healthy if not math.isnan(v["rate"])]
    warm = min(60.0, 6.0 * args.minutes)  # the first minute (a tenth of a short run): buffers and caches fill
    first_rss = rss[0][1]
    start_rss = next((v for t, v in rss if t >= warm), rss[-1][1])
    mid_rss = min(rss, key=lambda s: abs(s[0] - 30.0 * args.minutes))[1]
    end_rss = rss[-1][1]
    per_attack: dict[str, Counter[str]] = {a: Counter() for a in ATTACKS}
    seconds: dict[str, list[float]] = {a: [] for a in ATTACKS}
    for name, observed, secs in attacks:
        per_attack[name][observed] += 1
        seconds[name].append(secs)
    assert cpu0 is not None
    return {
        "vehicles": n,
        "minutes": args.minutes,
        "group_size": args.group_size,
        "hostile_clients": n_hostile,
        "calibrate_ms": args.calibrate_ms,
        "healthy_links": len(healthy),
        "joined": sum(r["joined"] for r in results[:-1]),
        "left": sum(r["left"] for r in results[:-1]),
        "lost": sum(v["lost"] for v in healthy),
        "reordered": sum(v["reordered"] for v in healthy),
        "updates": sum(v["updates"] for v in healthy),
        "rate_min": min(rates) if rates else float("nan"),
        "rate_p1": pct(rates, 1),
        "rate_median": pct(rates, 50),
        "max_status_frame": max((v["max_status"] for v in healthy), default=0),
        "healthy_closed_by_hermes": Counter(str(v["server_close"]) for v in healthy if v["server_close"] is not None),
        "healthy_dropped": sum(1 for v in healthy if v["dropped"]),
        "healthy_errors": sum(r["n_errors"] for r in results[:-1]),
        "error_samples": [e for r in results[:-1] for e in r["errors"]][:10],
        "rss_mb": {
            "first": first_rss,
            "warm_s": warm,
            "start": start_rss,
            "middle": mid_rss,
            "end": end_rss,
            "max": max(s[1] for s in rss),
        },
        "rss_samples": rss,
        "hermes_alive": alive,
        "hermes_cpu": (cpu1[0] - cpu0[0]) / (cpu1[1] - cpu0[1]),
        "attacks": {a: dict(c) for a, c in per_attack.items()},
        "attack_seconds": {a: (sum(s) / len(s) if s else float("nan")) for a, s in seconds.items()},
        "hermes_counters": {
            k: v
            for k, v in counters.items()
            if k.startswith(("hermes_dropped", "hermes_closed", "hermes_rejected", "hermes_ticks_skipped"))
        },
    }


def report(r: dict[str, Any]) -> bool:
    rss = r["rss_mb"]
    flat = max(abs(rss["middle"] - rss["start"]), abs(rss["end"] - rss["start"])) / rss["start"]
    print(
        f"{r['vehicles']} vehicles, {r['minutes']} min, groups of {r['group_size']}, {r['hostile_clients']} hostile "
        f"clients; calibrate {r['calibrate_ms']:.0f} ms (higher: a busier machine)"
    )
    print(
        f"healthy links {r['healthy_links']} ({r['left']} left, {r['joined']} joined); updates {r['updates']}, "
        f"lost {r['lost']}, reordered {r['reordered']}"
    )
    print(
        f"update rate per healthy link: min {r['rate_min']:.2f}, p1 {r['rate_p1']:.2f}, median "
        f"{r['rate_median']:.2f} Hz; largest status frame received {r['max_status_frame']} bytes"
    )
    print(
        f"healthy links closed by Hermes: {dict(r['healthy_closed_by_hermes']) or 0}, dropped: "
        f"{r['healthy_dropped']}, client errors: {r['healthy_errors']} {r['error_samples'][:3]}"
    )
    print(
        f"Hermes RSS: {rss['first']:.1f} MB when the run began; start (after {rss['warm_s']:.0f} s) "
        f"{rss['start']:.1f}, middle {rss['middle']:.1f}, end {rss['end']:.1f}, max {rss['max']:.1f} "
        f"({100 * flat:.1f} % from start); CPU {100 * r['hermes_cpu']:.0f} %; alive: {r['hermes_alive']}"
    )
    print(f"{'attack':<21} {'expected':>9}  {'observed (count)':<44} mean s")
    ok_attacks = True
    for a in ATTACKS:
        obs = r["attacks"][a]
        text = ", ".join(f"{k} x{v}" for k, v in sorted(obs.items())) or "not run"
        good = bool(obs) and set(obs) == {EXPECTED[a]}
        ok_attacks = ok_attacks and good
        print(f"{a:<21} {EXPECTED[a]:>9}  {text:<44} {r['attack_seconds'][a]:.1f}  {'ok' if good else 'DIFFERS'}")
    print("Hermes counters:", {k: v for k, v in r["hermes_counters"].items() if v})
    healthy_ok = (
        r["lost"] == 0 and r["reordered"] == 0 and not r["healthy_closed_by_hermes"] and r["healthy_dropped"] == 0
    )
    return healthy_ok and flat <= 0.10 and r["hermes_alive"] and ok_attacks


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=500)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--group-size", type=int, default=10)
    ap.add_argument("--churn", type=float, default=0.10, help="share of the vehicles replaced every minute")
    ap.add_argument("--attack-seconds", type=float, default=12.0, help="longest one attack runs")
    ap.add_argument("--procs", type=int, default=2, help="processes for the healthy vehicles")
    ap.add_argument(
        "--hostile-every", type=int, default=50, help="one hostile client per this many vehicles (0: none, a control)"
    )
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--json", help="write the figures to this file")
    args = ap.parse_args(argv)
    args.calibrate_ms = calibrate()
    r = run(args)
    ok = report(r)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(r, fh, indent=1, default=str)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
