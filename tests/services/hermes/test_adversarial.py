"""Attacks on a real ``cic hermes`` process on loopback (issue 12), with three healthy vehicles driving beside.

One Hermes process (``--auth``, short timeouts and small send buffers, so that each attack shows within a
second or two) serves the whole module; a fleet of three vehicles (real websockets clients, in a thread of
their own) sends statuses at 20 Hz and records every traffic update.  Every attack case asserts:

* the process survives (still running, /healthz ok);
* every healthy vehicle kept at least 19 Hz of traffic updates through the attack (at least
  floor(19 x T) updates stamped inside the window of T >= 1.5 s), in order (by the updates'
  globalTimestamp and globalSequence, so a slow test client is not mistaken for a slow Hermes);
* Hermes' resident memory (sampled every 20 ms) grew by at most RSS_BOUND_MB;
* the documented close code or drop counter (read from /metrics) appeared.

Each case prints its figures (rounds of the attack, the lowest rate, RSS, Hermes' CPU share): run with -s.

Attackers speak raw WebSocket frames (services.common.wsframe) over asyncio streams, after the 101 and
pipelined with the handshake (Hermes holds those frames until its 101 is out, then charges them to the
budgets like any others).  The budgets on websockets' own frame parser (``fast_parser`` off) are in
test_budget.py.  Related cases elsewhere: TLS refusals and untrusted certificates are in
test_http.py::test_tls_serves_wss_and_https, redundant links in test_links.py, the fuzzed hub in
test_hub.py::test_fuzz_frame_handler_never_raises.
"""

from __future__ import annotations

import asyncio
import http.client
import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from prometheus_client.parser import text_string_to_metric_families
from websockets.asyncio.client import connect

from odvd import Envelope, TimeStamp, encode_frame, iter_frames
from odvd.varint import uvarint
from services.common.wsframe import (
    OP_BINARY,
    OP_CONT,
    OP_PING,
    OP_PONG,
    ControlFrame,
    DataMessage,
    FrameParser,
    WebSocketProtocolError,
)
from services.common.wsframe import encode_frame as ws_frame

from .helpers import ID_ACK, ID_STATUS, ID_TU, MS, now_us, status_frame, subscribe_frame

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parents[3]
HEALTHY = ("H0", "H1", "H2")
GROUP = "g"
CHURN = 300  # distinct whoamis in the churn case (each has a token)
NODE_ID_MEMORY = 100
RSS_BOUND_MB = 15.0  # growth allowed in one attack case
RSS_TOTAL_MB = 200.0
MIN_HZ = 19.0
MON = "mon-token"
MASK = b"\x5a\x17\xc3\x08"
NON_UTF8_FRAME = bytes.fromhex("0da41e000008d07312050a0341ff421a04080210002204080010002a04080210003000")


def token(whoami: str) -> str:
    return f"tok-{whoami.encode('utf-8').hex()}"


# -- the Hermes process and the healthy fleet -----------------------------------------------------------


@dataclass
class Record:
    gseq: int
    gts_us: int
    size: int
    data: bytes


class Fleet:
    """Healthy vehicles in a thread with its own event loop: 20 Hz statuses, every update recorded."""

    def __init__(self, url: str, names: tuple[str, ...]) -> None:
        self.url = url
        self.names = names
        self.records: dict[str, list[Record]] = {n: [] for n in names}
        self.errors: list[str] = []
        self.ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.thread = threading.Thread(target=self._run, name="healthy-fleet", daemon=True)

    def start(self) -> None:
        self.thread.start()
        assert self.ready.wait(20), f"the fleet did not start: {self.errors}"

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(10)

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        try:
            links = []
            for n in self.names:
                ws = await connect(self.url + "/v1/vehicles", compression=None, max_queue=None)
                await ws.send(subscribe_frame(n, intersection=GROUP, token=token(n)))
                ack = MS.unpack(next(iter_frames(await ws.recv())))
                assert ack.accepted, ack.reason
                links.append((n, ws))
            tasks = [asyncio.create_task(self._reader(n, ws)) for n, ws in links]
            tasks += [asyncio.create_task(self._sender(n, ws)) for n, ws in links]
            while not all(len(self.records[n]) >= 5 for n in self.names):
                await asyncio.sleep(0.05)
            self.ready.set()
            await self._stop.wait()
            for t in tasks:
                t.cancel()
            for _, ws in links:
                await ws.close()
        except Exception as exc:  # reported by the cases' checks
            self.errors.append(repr(exc))
            self.ready.set()

    async def _reader(self, name: str, ws: Any) -> None:
        recs = self.records[name]
        try:
            async for data in ws:
                env = next(iter_frames(data))
                if env.data_type == ID_TU:
                    tu = MS.unpack(env)
                    recs.append(Record(tu.globalSequence, tu.globalTimestamp, len(data), data))
        except Exception as exc:
            self.errors.append(f"{name} reader: {exc!r}")

    async def _sender(self, name: str, ws: Any) -> None:
        seq = 0
        try:
            while True:
                await ws.send(status_frame(name, seq, speedLongitudinal=10.0, length=4.6))
                seq += 1
                await asyncio.sleep(0.05)
        except Exception as exc:
            self.errors.append(f"{name} sender: {exc!r}")

    def check(self, t0: float, t1: float) -> float:
        """Every vehicle got >= MIN_HZ updates in [t0, t1] (Hermes' tick times), in order; the lowest rate."""
        assert not self.errors, self.errors
        lowest = 1e9
        deadline = time.time() + 3
        for n in self.names:
            while True:  # the updates of the window's end may still be on their way
                recs = list(self.records[n])
                if recs and recs[-1].gts_us / 1e6 >= t1 or time.time() > deadline:
                    break
                time.sleep(0.02)
            seqs = [r.gseq for r in recs]
            assert seqs == sorted(set(seqs)), f"{n}: updates reordered or repeated"
            inside = [r for r in recs if t0 <= r.gts_us / 1e6 <= t1]
            # at least MIN_HZ in whole updates: 20 Hz gives 20T or 20T + 1 of them, and a tick that lands
            # just past an edge of the window costs one; a stall of 100 ms in a 1.5 s window fails
            rate = len(inside) / (t1 - t0)
            gaps = [b.gseq - a.gseq for a, b in zip(inside, inside[1:], strict=False) if b.gseq != a.gseq + 1]
            assert len(inside) >= math.floor(MIN_HZ * (t1 - t0)), f"{n}: {rate:.1f} Hz over {t1 - t0:.2f} s {gaps}"
            lowest = min(lowest, rate)
        return lowest


@dataclass
class Hermes:
    proc: subprocess.Popen[str]
    port: int
    fleet: Fleet
    log: list[str] = field(default_factory=list)

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def rss_mb(self) -> float:
        text = Path(f"/proc/{self.proc.pid}/status").read_text()
        m = re.search(r"VmRSS:\s+(\d+) kB", text)
        assert m
        return int(m.group(1)) / 1024

    def cpu_seconds(self) -> float:
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rpartition(")")[2].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime

    def http(self, method: str, path: str, headers: dict[str, str] | None = None) -> tuple[int, bytes]:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=5)
        conn.request(method, path, headers=headers or {})
        r = conn.getresponse()
        out = r.status, r.read()
        conn.close()
        return out

    def metrics(self) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
        status, body = self.http("GET", "/metrics", {"Authorization": f"Bearer {MON}"})
        assert status == 200
        out = {}
        for fam in text_string_to_metric_families(body.decode()):
            for s in fam.samples:
                out[(s.name, tuple(sorted(s.labels.items())))] = s.value
        return out


def _auth_file(path: Path) -> None:
    names = [*HEALTHY, "ATK", "ATK2", "SLOW", "Å1", *(f"C{i}" for i in range(CHURN))]
    lines = ["tokens:", f'  - {{token: "{MON}", role: monitor}}', '  - {token: "op-token", role: operator}']
    lines += [f'  - {{token: "{token(n)}", role: vehicle, whoami: "{n}"}}' for n in names]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


@pytest.fixture(scope="module")
def hermes_proc(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Hermes]:
    d = tmp_path_factory.mktemp("adversarial")
    auth = d / "auth.yaml"
    _auth_file(auth)
    args = [
        *("--host", "127.0.0.1", "--port", "0", "--auth", str(auth)),
        *("--subscribe-timeout", "1", "--handshake-timeout", "1.5"),
        *("--queue-size", "8", "--send-buffer", "8192", "--write-limit", "8192"),
        *("--node-id-memory", str(NODE_ID_MEMORY)),
    ]
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "hermes", *args],
        cwd=ROOT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    lines: list[str] = []
    port = 0
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not port:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"Hermes listening on ws://127\.0\.0\.1:(\d+)", line)
        if m:
            port = int(m.group(1))
    if not port:
        proc.kill()
        raise AssertionError("Hermes did not start:\n" + "".join(lines))
    stderr = proc.stderr
    drain = threading.Thread(target=lambda: lines.extend(iter(stderr.readline, "")), daemon=True)
    drain.start()
    fleet = Fleet(f"ws://127.0.0.1:{port}", HEALTHY)
    fleet.start()
    h = Hermes(proc, port, fleet, lines)
    try:
        yield h
    finally:
        fleet.stop()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, "".join(lines[-30:])
    assert not [line for line in lines if "Traceback" in line], "".join(lines[-30:])


Metrics = dict[tuple[str, tuple[tuple[str, str], ...]], float]


@dataclass
class Outcome:
    result: Any
    delta: dict[tuple[str, tuple[tuple[str, str], ...]], float]
    rss_growth_mb: float  # the highest RSS sampled during the attack, over the RSS before it
    lowest_hz: float
    cpu_percent: float  # Hermes' CPU time over the attack's wall time

    def count(self, name: str, **labels: str) -> float:
        return self.delta.get((name, tuple(sorted(labels.items()))), 0.0)


def attack(h: Hermes, fn: Callable[[], Awaitable[Any]], *, min_window: float = 1.5) -> Outcome:
    """Run one attack against the shared Hermes and hold it to the suite's four checks."""
    assert h.proc.poll() is None
    m0, rss0, cpu0, t0 = h.metrics(), h.rss_mb(), h.cpu_seconds(), time.time()
    peak = [rss0]
    done = threading.Event()

    def sample() -> None:  # the peak, not only what is left once the attack is over
        while not done.wait(0.02):
            try:
                peak.append(h.rss_mb())
            except (OSError, AssertionError):
                return

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        result = asyncio.run(asyncio.wait_for(fn(), 30))
        while time.time() < t0 + min_window:
            time.sleep(0.05)
    finally:
        done.set()
        sampler.join()
    t1 = time.time()
    cpu = 100 * (h.cpu_seconds() - cpu0) / (t1 - t0)
    lowest = h.fleet.check(t0, t1)
    assert h.proc.poll() is None, "Hermes died"
    status, body = h.http("GET", "/healthz")
    assert status == 200 and json.loads(body) == {"ok": True}
    rss1 = max(*peak, h.rss_mb())
    n = len(result) if isinstance(result, list) else 1
    print(f"{n} rounds, {lowest:.1f} Hz lowest, RSS {rss0:.1f} -> {rss1:.1f} MB, CPU {cpu:.0f} % in {t1 - t0:.2f} s")
    assert rss1 - rss0 <= RSS_BOUND_MB and rss1 <= RSS_TOTAL_MB, (rss0, rss1)
    m1 = h.metrics()
    delta = {k: v - m0.get(k, 0.0) for k, v in m1.items()}
    return Outcome(result, delta, rss1 - rss0, lowest, cpu)


# -- raw WebSocket clients ------------------------------------------------------------------------------


def handshake(path: str = "/v1/vehicles") -> bytes:
    return (
        f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    ).encode()


def masked(payload: bytes, opcode: int = OP_BINARY, *, fin: bool = True) -> bytes:
    return ws_frame(opcode, payload, fin=fin, mask=MASK)


class Raw:
    """A raw WebSocket client: the handshake, then whatever frames a test writes; reads server frames."""

    def __init__(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        self.r, self.w = r, w
        self.parser = FrameParser(require_mask=False, max_message_size=1 << 22)
        self.messages: list[bytes] = []
        self.close_code: int | None = None
        self.eof = False

    @classmethod
    async def open(cls, port: int, *, first: bytes = b"", pipelined: bool = False, path: str = "/v1/vehicles") -> Raw:
        r, w = await asyncio.open_connection("127.0.0.1", port)
        w.write(handshake(path) + (first if pipelined else b""))
        head = await asyncio.wait_for(r.readuntil(b"\r\n\r\n"), 5)
        assert head.startswith(b"HTTP/1.1 101"), head
        if first and not pipelined:
            w.write(first)
        return cls(r, w)

    @classmethod
    async def subscribed(cls, port: int, whoami: str, *, pipelined: bool = False, **sub: Any) -> Raw:
        sub.setdefault("token", token(whoami))
        raw = await cls.open(port, first=masked(subscribe_frame(whoami, **sub)), pipelined=pipelined)
        ack = await raw.next_message()
        env = next(iter_frames(ack))
        assert env.data_type == ID_ACK and MS.unpack(env).accepted, MS.unpack(env).reason
        return raw

    def _feed(self, data: bytes) -> None:
        try:
            events = self.parser.feed(data)
        except WebSocketProtocolError as exc:
            events = exc.events
        for ev in events:
            if isinstance(ev, DataMessage):
                self.messages.append(ev.payload)
            elif isinstance(ev, ControlFrame) and ev.close_code is not None:
                self.close_code = ev.close_code

    async def read_some(self, timeout: float) -> bool:
        try:
            data = await asyncio.wait_for(self.r.read(65536), timeout)
        except (TimeoutError, ConnectionError):
            return False
        if not data:
            self.eof = True
            return False
        self._feed(data)
        return True

    async def next_message(self, timeout: float = 5.0) -> bytes:
        end = time.monotonic() + timeout
        while not self.messages:
            if self.eof or time.monotonic() > end:
                raise AssertionError(f"no message (close {self.close_code})")
            await self.read_some(end - time.monotonic())
        return self.messages.pop(0)

    async def until_closed(self, timeout: float = 5.0) -> int | None:
        """Read (and drop) until the server's close frame or EOF; the close code."""
        end = time.monotonic() + timeout
        while self.close_code is None and not self.eof and time.monotonic() < end:
            await self.read_some(end - time.monotonic())
        self.w.close()
        try:
            await self.w.wait_closed()
        except ConnectionError:
            pass
        return self.close_code

    async def flood(self, chunk: bytes, seconds: float = 3.0) -> tuple[int | None, float]:
        """Write ``chunk`` again and again until Hermes closes the connection; (close code, seconds taken)."""
        t0 = time.monotonic()

        async def writer() -> None:
            try:
                while time.monotonic() - t0 < seconds:
                    self.w.write(chunk)
                    await self.w.drain()
                    # drain() does not yield while the transport is under its high-water mark: without this,
                    # a Hermes that reads as fast as we write would leave the reader no turn to see its close
                    # frame before its linger runs out and it resets the connection (close code None)
                    await asyncio.sleep(0)
            except (ConnectionError, RuntimeError):
                pass

        task = asyncio.create_task(writer())
        code = await self.until_closed(seconds + 2)
        task.cancel()
        return code, time.monotonic() - t0


async def repeatedly(seconds: float, one: Callable[[], Awaitable[Any]], pause: float = 0.03) -> list[Any]:
    """The same attack again and again (a reconnecting attacker) for ``seconds``.  Each round is closed
    within milliseconds; the pause between rounds keeps this test's own client side (it shares the two
    cores with Hermes and the healthy fleet) from becoming the load that is measured."""
    out = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds or not out:
        out.append(await one())
        await asyncio.sleep(pause)
    return out


# -- frame floods: budgets --------------------------------------------------------------------------------

PINGS = masked(b"", OP_PING) * 5000
PONGS = masked(b"", OP_PONG) * 5000
EMPTY_CONTINUATIONS = masked(b"", OP_CONT, fin=False) * 5000
TINY_MESSAGES = masked(b"\x00") * 5000


@pytest.mark.parametrize("pipelined", [False, True], ids=["after-101", "pipelined"])
@pytest.mark.parametrize("subscribed", [False, True], ids=["before-subscribe", "after-subscribe"])
def test_ping_flood_closes_with_4430(hermes_proc: Hermes, subscribed: bool, pipelined: bool) -> None:
    async def one() -> tuple[int | None, float]:
        if subscribed:
            raw = await Raw.subscribed(hermes_proc.port, "ATK", pipelined=pipelined)
        else:
            raw = await Raw.open(
                hermes_proc.port, first=masked(b"", OP_PING) if pipelined else b"", pipelined=pipelined
            )
        return await raw.flood(PINGS)

    out = attack(hermes_proc, lambda: repeatedly(1.0, one))
    assert {code for code, _ in out.result} == {4430}
    assert max(t for _, t in out.result) < 1.0  # closed at once, not after a timeout
    assert out.count("hermes_closed_total", reason="budget") == len(out.result)


def test_a_failed_connection_whose_peer_never_closes_is_aborted(hermes_proc: Hermes) -> None:
    """After its 4430 an attacker keeps its socket open and reads nothing: Hermes aborts the connection
    within a second (FAIL_LINGER), so that it holds no place among max_clients nor its whoami."""

    def vehicles_open() -> float:
        return hermes_proc.metrics()[("hermes_connections_open", (("kind", "vehicle"),))]

    async def main() -> tuple[int | None, float, float]:
        raws = [await Raw.subscribed(hermes_proc.port, f"C{i}") for i in range(5)]
        before = vehicles_open()
        for raw in raws:
            raw.w.write(PINGS)
        t0 = time.monotonic()
        codes = set()
        for raw in raws:
            while raw.close_code is None and time.monotonic() - t0 < 3:
                await raw.read_some(0.2)
            codes.add(raw.close_code)
        while vehicles_open() > before - len(raws) and time.monotonic() - t0 < 4:
            await asyncio.sleep(0.1)
        took = time.monotonic() - t0
        for raw in raws:
            raw.w.close()
        return codes.pop() if len(codes) == 1 else None, before - vehicles_open(), took

    out = attack(hermes_proc, main)
    code, gone, took = out.result
    assert code == 4430 and gone == 5 and took < 2.5, out.result


def test_a_monitor_that_floods_is_closed_with_4430(hermes_proc: Hermes) -> None:
    """A monitor only reads: what it sends is dropped, and a flood of it is over the monitor budget."""

    async def one() -> tuple[int | None, float]:
        raw = await Raw.open(hermes_proc.port, path=f"/v1/monitor?token={MON}")
        return await raw.flood(PINGS + TINY_MESSAGES)

    out = attack(hermes_proc, lambda: repeatedly(1.0, one))
    assert {code for code, _ in out.result} == {4430}
    assert out.count("hermes_closed_total", reason="budget") == len(out.result)


def test_pong_flood_closes_with_4430(hermes_proc: Hermes) -> None:
    async def one() -> tuple[int | None, float]:
        raw = await Raw.subscribed(hermes_proc.port, "ATK")
        return await raw.flood(PONGS)

    out = attack(hermes_proc, lambda: repeatedly(1.0, one))
    assert {code for code, _ in out.result} == {4430}
    assert out.count("hermes_closed_total", reason="budget") == len(out.result)


@pytest.mark.parametrize(
    ("subscribed", "pipelined"),
    [(True, False), (False, True), (True, True)],
    ids=["after-subscribe", "before-subscribe-pipelined", "after-subscribe-pipelined"],
)
def test_empty_continuation_frames_close_with_4430(hermes_proc: Hermes, subscribed: bool, pipelined: bool) -> None:
    start = masked(b"x", OP_BINARY, fin=False)

    async def one() -> tuple[int | None, float]:
        if subscribed:
            raw = await Raw.subscribed(hermes_proc.port, "ATK", pipelined=pipelined)
            raw.w.write(start)
        else:
            raw = await Raw.open(hermes_proc.port, first=start, pipelined=pipelined)
        return await raw.flood(EMPTY_CONTINUATIONS)

    out = attack(hermes_proc, lambda: repeatedly(1.0, one))
    assert {code for code, _ in out.result} == {4430}
    assert out.count("hermes_closed_total", reason="budget") == len(out.result)


def test_fragment_flood_closes_with_4430(hermes_proc: Hermes) -> None:
    one_message = masked(b"a", OP_BINARY, fin=False) + masked(b"b", OP_CONT, fin=False) * 48 + masked(b"c", OP_CONT)

    async def one() -> tuple[int | None, float]:
        raw = await Raw.subscribed(hermes_proc.port, "ATK")
        return await raw.flood(one_message * 20)

    out = attack(hermes_proc, lambda: repeatedly(1.0, one))
    assert {code for code, _ in out.result} == {4430}


def test_data_frame_flood_closes_with_4430(hermes_proc: Hermes) -> None:
    async def one() -> tuple[int | None, float]:
        raw = await Raw.subscribed(hermes_proc.port, "ATK")
        return await raw.flood(TINY_MESSAGES)

    out = attack(hermes_proc, lambda: repeatedly(1.0, one))
    assert {code for code, _ in out.result} == {4430}


def test_a_status_flood_is_rate_limited_then_closed(hermes_proc: Hermes) -> None:
    statuses = b"".join(masked(status_frame("ATK", i)) for i in range(400))

    async def one() -> tuple[int | None, float]:
        raw = await Raw.subscribed(hermes_proc.port, "ATK")
        return await raw.flood(statuses)

    out = attack(hermes_proc, lambda: repeatedly(1.0, one))
    assert {code for code, _ in out.result} <= {4429, 4430}
    assert out.count("hermes_dropped_total", reason="rate_limited") > 0


# -- bad messages -----------------------------------------------------------------------------------------


def test_oversize_messages_close_with_1009_before_and_after_subscribe(hermes_proc: Hermes) -> None:
    async def main() -> list[int | None]:
        codes = []
        raw = await Raw.open(hermes_proc.port, first=masked(b"\x0d\xa4" + b"\x00" * 9000))  # > 8 KiB unsubscribed
        codes.append(await raw.until_closed())
        # subscribed, the limit is 64 KiB: a 9000-byte message (over the unsubscribed 8 KiB) is only malformed
        raw = await Raw.subscribed(hermes_proc.port, "ATK2")
        raw.w.write(masked(b"\x0d\xa4" + b"\x00" * 9000))
        codes.append(await raw.until_closed(timeout=0.5))
        raw = await Raw.subscribed(hermes_proc.port, "ATK")
        raw.w.write(masked(b"\x0d\xa4" + b"\x00" * 70000))
        codes.append(await raw.until_closed())
        return codes

    out = attack(hermes_proc, main)
    assert out.result == [1009, None, 1009]
    assert out.count("hermes_closed_total", reason="oversize") == 2


def test_persistent_malformed_messages_close_with_4400(hermes_proc: Hermes) -> None:
    async def main() -> int | None:
        raw = await Raw.subscribed(hermes_proc.port, "ATK")
        for i in range(40):
            raw.w.write(masked(b"\x0d\xa4" + bytes([i]) * 12))
        return await raw.until_closed()

    out = attack(hermes_proc, main)
    assert out.result == 4400
    assert out.count("hermes_closed_total", reason="malformed") == 1
    assert out.count("hermes_dropped_total", reason="malformed") >= 10


def test_out_of_range_statuses_are_dropped_and_never_reach_the_others(hermes_proc: Hermes) -> None:
    bad_fields: list[dict[str, Any]] = [
        {"latitude": 91.0},
        {"longitude": float("nan")},
        {"speedLongitudinal": 1e30},
        {"length": -3.0},
        {"localTimestamp": -1},
        {"sampleTimestamp": 2**62},
        {"clockOffset": -(2**62)},
        {"vehicleType": 200},
        {"heading": float("inf")},
    ]

    async def main() -> list[float]:
        raw = await Raw.subscribed(hermes_proc.port, "ATK", intersection=GROUP)
        raw.w.write(masked(status_frame("ATK", 0, latitude=57.5)))
        for i, bad in enumerate(bad_fields * 5, start=1):
            raw.w.write(masked(status_frame("ATK", i, **{"latitude": 57.6, **bad})))
        await asyncio.sleep(0.3)
        rec = hermes_proc.fleet.records["H0"][-1]
        envs = list(iter_frames(rec.data))
        lats = [MS.unpack(e).latitude for e in envs[1:] if MS.unpack(e).whoami == "ATK"]
        raw.w.close()
        return lats

    out = attack(hermes_proc, main)
    assert out.result == [57.5]  # the others still get ATK's last good status
    assert out.count("hermes_dropped_total", reason="out_of_range") == len(bad_fields) * 5


def test_padded_statuses_never_make_the_others_updates_grow(hermes_proc: Hermes) -> None:
    """Unknown fields, a repeated whoami, and a whoami in another normal form (decomposed Å): Hermes forwards
    its own encoding, so the others' updates stay the size they are with the plain status."""
    base = {"localTimestamp": 1_700_000_000_000_000, "latitude": 57.7, "longitude": 12.7}

    def padded(seq: int, pad: bytes, whoami: str = "Å1") -> bytes:
        payload = MS.encode(MS.new("cic.VehicleStatus", whoami=whoami, localSequence=seq, **base)) + pad
        ts = TimeStamp.from_micros(now_us())
        return masked(encode_frame(Envelope(ID_STATUS, payload, ts, sample=ts)))

    async def main() -> tuple[int, list[int]]:
        raw = await Raw.subscribed(hermes_proc.port, "Å1", intersection=GROUP)
        raw.w.write(padded(0, b""))
        await asyncio.sleep(0.3)
        plain = hermes_proc.fleet.records["H0"][-1].size
        t_pad = time.time()
        pads = [
            b"\xfa\x06" + uvarint(30000) + b"x" * 30000,  # field 111: 30 KB the schema does not have
            b"\x0a\x40" + b"Z" * 64,  # whoami again: the first one wins
            b"\xa8\x1f\x01" * 2000,  # field 501, 2000 times
        ]
        for seq in range(1, 31):
            raw.w.write(padded(seq, pads[seq % 3], "A\u030a1" if seq % 2 else "Å1"))
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.2)
        sizes = [r.size for r in hermes_proc.fleet.records["H0"] if r.gts_us / 1e6 > t_pad]
        raw.w.close()
        return plain, sizes

    out = attack(hermes_proc, main)
    plain, sizes = out.result
    assert sizes and max(sizes) <= plain + 4, (plain, max(sizes))  # +4: the varints of a growing sequence
    assert out.count("hermes_statuses_accepted_total") >= 30 + 3 * 20 - 10


def test_the_non_utf8_frame_as_subscribe_and_as_status(hermes_proc: Hermes) -> None:
    async def main() -> tuple[bool, int | None, float]:
        raw = await Raw.open(hermes_proc.port, first=masked(NON_UTF8_FRAME))
        ack = MS.unpack(next(iter_frames(await raw.next_message())))
        code = await raw.until_closed()
        raw = await Raw.subscribed(hermes_proc.port, "ATK")
        status = encode_frame(Envelope(ID_STATUS, b"\x0a\x03A\xffB", TimeStamp(1, 0)))
        raw.w.write(masked(status) + masked(NON_UTF8_FRAME))
        await asyncio.sleep(0.2)
        raw.w.close()
        # a Subscribe whose token is not UTF-8: refused at once (it raised and hung until the timeout)
        t0 = time.monotonic()
        sub = MS.encode(MS.new("cic.Subscribe", whoami="ATK2")) + b"\x32\x02\xff\xfe"
        raw = await Raw.open(hermes_proc.port, first=masked(encode_frame(Envelope(7400, sub, TimeStamp(1, 0)))))
        code2 = await raw.until_closed()
        return bool(ack.accepted), code if code == code2 else None, time.monotonic() - t0

    out = attack(hermes_proc, main)
    accepted, code, took = out.result
    assert not accepted and code == 4400 and took < 0.8  # faster than the 1 s subscribe timeout
    assert out.count("hermes_dropped_total", reason="malformed") == 1
    assert out.count("hermes_dropped_total", reason="unexpected_type") == 1
    assert out.count("hermes_closed_total", reason="protocol") == 2
    assert out.count("hermes_handler_errors_total") == 0


# -- identities -----------------------------------------------------------------------------------------


def test_look_alike_names_duplicates_spoofing_and_backwards_sequences(hermes_proc: Hermes) -> None:
    async def main() -> dict[str, Any]:
        res: dict[str, Any] = {}
        # an invisible character: not a name (4400), even with a valid token
        raw = await Raw.open(hermes_proc.port, first=masked(subscribe_frame("H0\u200b", token=token("H0"))))
        res["zwsp"] = await raw.until_closed()
        first = await Raw.subscribed(hermes_proc.port, "Å1")
        # the same name in another normal form is the same vehicle: refused as a duplicate
        lookalike = subscribe_frame("A\u030a1", token=token("Å1"))
        raw = await Raw.open(hermes_proc.port, first=masked(lookalike))
        res["nfc"] = await raw.until_closed()
        # a stolen token: the whoami is connected, 4409, the healthy one keeps its link
        raw = await Raw.open(hermes_proc.port, first=masked(subscribe_frame("H1", token=token("H1"))))
        res["duplicate"] = await raw.until_closed()
        # spoofing another's whoami, and going backwards in sequence
        first.w.write(masked(status_frame("Å1", 10)))
        first.w.write(masked(status_frame("H2", 11, latitude=1.0)))
        for seq in (9, 10, 3):
            first.w.write(masked(status_frame("Å1", seq)))
        await asyncio.sleep(0.2)
        first.w.close()
        return res

    out = attack(hermes_proc, main)
    assert out.result == {"zwsp": 4400, "nfc": 4409, "duplicate": 4409}
    assert out.count("hermes_dropped_total", reason="spoofed") == 1
    assert out.count("hermes_dropped_total", reason="out_of_sequence") == 3
    assert out.count("hermes_closed_total", reason="duplicate_whoami") == 2
    latest = hermes_proc.fleet.records["H0"][-1].data
    assert all(MS.unpack(e).latitude != 1.0 for e in list(iter_frames(latest))[1:])  # the spoof reached no one


def test_whoami_churn_keeps_memory_bounded(hermes_proc: Hermes) -> None:
    async def main() -> None:
        sem = asyncio.Semaphore(8)

        async def one(i: int) -> None:
            async with sem:
                raw = await Raw.subscribed(hermes_proc.port, f"C{i}")
                raw.w.write(masked(status_frame(f"C{i}", 0)))
                raw.w.close()

        await asyncio.gather(*(one(i) for i in range(CHURN)))
        await asyncio.sleep(0.3)

    out = attack(hermes_proc, main)
    assert out.count("hermes_subscriptions_total") == CHURN
    m = hermes_proc.metrics()
    assert m[("hermes_node_ids_remembered", ())] == NODE_ID_MEMORY
    assert m[("hermes_vehicles_subscribed", ())] == len(HEALTHY)
    assert out.rss_growth_mb < 5


# -- slow and silent clients --------------------------------------------------------------------------------


def test_a_slow_consumer_loses_only_its_own_updates(hermes_proc: Hermes) -> None:
    async def main() -> None:
        import socket

        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
        sock.connect(("127.0.0.1", hermes_proc.port))
        sock.setblocking(False)
        r, w = await asyncio.open_connection(sock=sock, limit=512)  # the reader stops at 2 x limit
        w.write(handshake())
        await r.readuntil(b"\r\n\r\n")
        w.write(masked(subscribe_frame("SLOW", intersection=GROUP, token=token("SLOW"))))
        w.write(masked(status_frame("SLOW", 0)))
        # never read again: the updates pile up in Hermes' queue for this client, oldest dropped first
        t0 = time.monotonic()
        while time.monotonic() - t0 < 6:
            m = hermes_proc.metrics()
            if m.get(("hermes_client_dropped_total", (("client", "SLOW"), ("kind", "vehicle"))), 0) > 0:
                break
            await asyncio.sleep(0.2)
        w.close()

    out = attack(hermes_proc, main)
    assert out.count("hermes_dropped_total", reason="queue_overflow") > 0


def test_slowloris_and_silent_websockets_are_closed_by_the_timeouts(hermes_proc: Hermes) -> None:
    async def trickle(request: bytes) -> float:
        r, w = await asyncio.open_connection("127.0.0.1", hermes_proc.port)
        t0 = time.monotonic()

        async def feed() -> None:
            try:
                for b in request:
                    w.write(bytes([b]))
                    await asyncio.sleep(0.1)
            except ConnectionError:
                pass

        task = asyncio.create_task(feed())
        try:
            await asyncio.wait_for(r.read(), 5)
        except ConnectionError:
            pass
        task.cancel()
        w.close()
        return time.monotonic() - t0

    async def silent() -> tuple[int | None, float]:
        t0 = time.monotonic()
        raw = await Raw.open(hermes_proc.port)
        return await raw.until_closed(), time.monotonic() - t0

    async def main() -> tuple[list[float], list[tuple[int | None, float]]]:
        get = b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + b"X-Slow: " + b"a" * 60 + b"\r\n\r\n"
        post = b"POST /v1/control HTTP/1.1\r\nHost: x\r\nContent-Length: 50\r\n\r\n" + b"{" * 50
        slow = [trickle(get) for _ in range(20)] + [trickle(post) for _ in range(20)]
        results = await asyncio.gather(asyncio.gather(*slow), asyncio.gather(*(silent() for _ in range(20))))
        return results[0], results[1]

    out = attack(hermes_proc, main)
    slow, silent_ = out.result
    assert max(slow) < 3.0  # the 1.5 s handshake timeout, not the trickle's 9 s
    assert {code for code, _ in silent_} == {4400} and max(t for _, t in silent_) < 3.0
    assert out.count("hermes_closed_total", reason="subscribe_timeout") == 20


# -- HTTP -------------------------------------------------------------------------------------------------

NESTED = b"[" * 20000 + b"]" * 20000
HTTP_CASES: list[tuple[str, bytes, int]] = [
    ("duplicate Content-Length", b"POST /v1/control HTTP/1.1\r\nContent-Length: 2\r\nContent-Length: 2\r\n\r\n{}", 400),
    (
        "duplicate Authorization (POST)",
        b"POST /v1/control HTTP/1.1\r\nAuthorization: Bearer op-token\r\nAuthorization: Bearer x\r\n"
        b"Content-Length: 2\r\n\r\n{}",
        400,
    ),
    (
        "deeply nested JSON",
        b"POST /v1/control HTTP/1.1\r\nAuthorization: Bearer op-token\r\nContent-Length: "
        + str(len(NESTED)).encode()
        + b"\r\n\r\n"
        + NESTED,
        400,
    ),
    (
        "duplicate Authorization (GET /metrics)",
        b"GET /metrics HTTP/1.1\r\nAuthorization: Bearer mon-token\r\nAuthorization: Bearer x\r\n\r\n",
        400,
    ),
    ("Content-Length +2", b"POST /v1/control HTTP/1.1\r\nContent-Length: +2\r\n\r\n{}", 400),
    ("Content-Length 0_2", b"POST /v1/control HTTP/1.1\r\nContent-Length: 0_2\r\n\r\n{}", 400),
    ("POST head over 16 KiB in one read", b"POST /v1/control HTTP/1.1\r\nX: " + b"a" * 17000 + b"\r\n\r\n", 431),
    ("GET head over 16 KiB in one read", b"GET /healthz HTTP/1.1\r\nX: " + b"a" * 17000 + b"\r\n\r\n", 431),
    ("body over 64 KiB", b"POST /v1/control HTTP/1.1\r\nContent-Length: 70000\r\n\r\n", 413),
    ("malformed GET request line", b"GET /healthz HTTP/1.1 trailing\r\n\r\n", 400),
    ("GET with a body", b"GET /healthz HTTP/1.1\r\nContent-Length: 3\r\n\r\nabc", 400),
    ("GET with duplicate Host", b"GET /healthz HTTP/1.1\r\nHost: a\r\nHost: b\r\n\r\n", 400),
    ("path traversal", b"GET /static/../server.py HTTP/1.1\r\n\r\n", 404),
    ("encoded path traversal", b"GET /static/%2e%2e/hub.py HTTP/1.1\r\n\r\n", 404),
    ("absolute static path", b"GET /static//etc/passwd HTTP/1.1\r\n\r\n", 404),
    ("metrics without a token", b"GET /metrics HTTP/1.1\r\n\r\n", 401),
    ("control without an operator token", b"POST /v1/control HTTP/1.1\r\nContent-Length: 2\r\n\r\n{}", 401),
]


def test_every_http_error_is_an_answer(hermes_proc: Hermes) -> None:
    async def one(request: bytes) -> int:
        r, w = await asyncio.open_connection("127.0.0.1", hermes_proc.port)
        w.write(request)
        head = await asyncio.wait_for(r.read(200), 5)  # a dropped connection reads b"" here
        w.close()
        m = re.match(rb"HTTP/1\.1 (\d{3}) ", head)
        return int(m.group(1)) if m else 0

    async def main() -> list[int]:
        return [await one(req) for _, req, _ in HTTP_CASES]

    out = attack(hermes_proc, main)
    got = {name: status for (name, _, _), status in zip(HTTP_CASES, out.result, strict=True)}
    assert got == {name: want for name, _, want in HTTP_CASES}


def test_refusals_without_tokens(hermes_proc: Hermes) -> None:
    async def main() -> dict[str, Any]:
        res: dict[str, Any] = {}
        raw = await Raw.open(hermes_proc.port, first=masked(subscribe_frame("ATK", token="wrong")))
        res["bad token"] = await raw.until_closed()
        raw = await Raw.open(hermes_proc.port, first=masked(subscribe_frame("ATK", token=token("H0"))))
        res["another's token"] = await raw.until_closed()
        raw = await Raw.open(hermes_proc.port, path="/v1/monitor")
        res["monitor without token"] = await raw.until_closed()
        return res

    out = attack(hermes_proc, main)
    assert out.result == {"bad token": 4401, "another's token": 4401, "monitor without token": 4401}
    status, body = hermes_proc.http("GET", "/healthz")
    assert status == 200 and json.loads(body) == {"ok": True}  # no whoami without a monitor token
    status, body = hermes_proc.http("GET", "/healthz", {"Authorization": f"Bearer {MON}"})
    assert set(json.loads(body)["groups"][GROUP]) >= set(HEALTHY)
