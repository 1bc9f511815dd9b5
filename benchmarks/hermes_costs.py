"""Hermes' unit costs in CPU time, for bench_hermes.py's cost model (``--costs``).

Measured with ``time.process_time`` and the best of several repeats, so other load on the machine inflates
them far less than wall-clock numbers.  Units: microseconds of Hermes CPU.

* ``status``: one accepted cic.VehicleStatus through the hub (parse, checks, re-framing), no I/O;
* ``ws_parse_websockets`` / ``ws_parse_hermes``: one client frame through websockets' parser and Hermes' own;
* ``tick_group[g]``: building one group's update for g vehicles (TrafficUpdate + join), no I/O;
* ``send[bytes]``: writing one update to one client's loopback TCP socket (the kernel's share included).
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable
from typing import Any

from benchmarks.support import best_of, status_frame
from odvd import default_message_set
from services.hermes.hub import Client, Hub, HubLimits

MS = default_message_set()


class _NullTransport:
    def fanout(self, clients: Any, message: Any) -> None:
        pass

    def close(self, client: Any, code: int, reason: str) -> None:
        pass


def _cpu_us(fn: Callable[[], None], n: int, repeats: int = 7) -> float:
    """This process's CPU time per item (µs), the best of ``repeats`` calls of ``fn`` doing ``n`` items."""
    return best_of(fn, repeats, clock=time.process_time)[0] / n * 1e6


def hub_costs(group_sizes: tuple[int, ...] = (5, 10, 20, 50)) -> dict[str, float]:
    out: dict[str, float] = {}
    hub = Hub(_NullTransport(), limits=HubLimits(rate_limit=1e9, rate_burst=1e9))
    c = Client("vehicle")
    hub.connect(c)
    hub.on_message(c, MS.frame(MS.new("cic.Subscribe", whoami="XC90")))
    frames = [status_frame("XC90", i) for i in range(1, 20001)]

    def run_status() -> None:
        for f in frames:
            hub.on_message(c, f)
        assert c.vehicle is not None
        c.vehicle.last_seq = -1  # accept the same frames again next repeat

    out["status"] = _cpu_us(run_status, len(frames))
    for g in group_sizes:
        h = Hub(_NullTransport())
        for i in range(g):
            cl = Client("vehicle")
            h.connect(cl)
            h.on_message(cl, MS.frame(MS.new("cic.Subscribe", whoami=f"V{i}", intersection="x")))
            h.on_message(cl, status_frame(f"V{i}", 0))

        def run_tick(h: Hub = h, reps: int = 2000) -> None:
            for _ in range(reps):
                h.tick()

        out[f"tick_group[{g}]"] = _cpu_us(run_tick, 2000)  # (the empty "default" group costs next to nothing)
    return out


def parse_costs() -> dict[str, float]:
    from websockets.frames import Frame, Opcode
    from websockets.server import ServerProtocol

    from services.common.wsframe import FrameParser

    p = ServerProtocol(max_size=65536)
    p.receive_data(
        b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    p.send_response(p.accept(p.events_received()[0]))  # type: ignore[arg-type]
    frames = [Frame(Opcode.BINARY, status_frame("XC90", i)).serialize(mask=True) for i in range(5000)]

    def ws() -> None:
        for f in frames:
            p.receive_data(f)
            p.events_received()

    parser = FrameParser(require_mask=True)

    def own() -> None:
        feed = parser.feed
        for f in frames:
            feed(f)

    return {"ws_parse_websockets": _cpu_us(ws, len(frames)), "ws_parse_hermes": _cpu_us(own, len(frames))}


def send_costs(sizes: tuple[int, ...] = (400, 1400, 6500), clients: int = 200) -> dict[str, float]:
    async def main() -> dict[str, float]:
        loop = asyncio.get_running_loop()
        transports: list[asyncio.Transport] = []

        class P(asyncio.Protocol):
            def connection_made(self, t: asyncio.BaseTransport) -> None:
                transports.append(t)  # type: ignore[arg-type]

        server = await loop.create_server(P, "127.0.0.1", 0, backlog=1024)
        port = server.sockets[0].getsockname()[1]
        peers = []
        for _ in range(clients):
            s = socket.socket()
            s.setblocking(False)
            await loop.sock_connect(s, ("127.0.0.1", port))
            peers.append(s)
        while len(transports) < clients:
            await asyncio.sleep(0.01)

        def drain() -> None:
            for s in peers:
                try:
                    while s.recv(1 << 20):
                        pass
                except BlockingIOError:
                    pass

        out = {}
        for size in sizes:
            msg = b"x" * size
            best = float("inf")
            for _ in range(9):
                t = time.process_time()
                for tr in transports:
                    tr.write(msg)
                best = min(best, time.process_time() - t)
                drain()
            out[f"send[{size}]"] = best / clients * 1e6
        for s in peers:
            s.close()
        server.close()
        return out

    return asyncio.run(main())


def all_costs() -> dict[str, float]:
    return {**hub_costs(), **parse_costs(), **send_costs()}


if __name__ == "__main__":
    for k, v in all_costs().items():
        print(f"{k:>24}: {v:8.2f} us")
