"""The peer bench_hermes measures Hermes against: a relay built on websockets alone, with no logic.

It accepts the same clients as Hermes.  A client's first message is its ``cic.Subscribe`` (read once, for the
group it names), answered with one pre-encoded ``cic.SubscribeAck``.  After that, every message a client sends
replaces its last one, and every 1/rate seconds each client is sent its group's last messages, joined in one
WebSocket message.  No check, no decode, no re-encode, no staleness, no sequence: what is left is the cost of
websockets' public API (``async for`` to read, ``broadcast`` to write) and of the event loop, which any server
on websockets pays.  Same server options as Hermes: no compression, the same keepalive, same backlog.

Run by bench_hermes (``--peer``); alone: ``.venv/bin/python -m benchmarks.bare_relay --port 8765``.  It
prints ``listening on ws://127.0.0.1:PORT`` on stderr, as Hermes does, and serves 127.0.0.1 only.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys

from websockets.asyncio.server import ServerConnection, broadcast, serve

from odvd import default_message_set

MS = default_message_set()
ACK = MS.frame(MS.new("cic.SubscribeAck", accepted=True, nodeId=0))


async def relay(port: int, rate: float, use_uvloop: bool) -> None:
    groups: dict[str, dict[ServerConnection, bytes]] = {}

    async def handler(ws: ServerConnection) -> None:
        first = await ws.recv()
        _env, sub = MS.decode_frame(first if isinstance(first, bytes) else first.encode())
        members = groups.setdefault(sub.intersection, {})
        await ws.send(ACK)
        members[ws] = b""
        try:
            async for m in ws:
                members[ws] = m if isinstance(m, bytes) else m.encode()
        finally:
            del members[ws]

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    async with serve(
        handler, "127.0.0.1", port, compression=None, max_queue=None, ping_interval=20.0, backlog=1024
    ) as server:
        bound = server.sockets[0].getsockname()[1]
        print(f"bare relay listening on ws://127.0.0.1:{bound} (uvloop {use_uvloop})", file=sys.stderr, flush=True)
        period = 1.0 / rate
        nxt = loop.time()
        while not stop.is_set():
            nxt += period
            delay = nxt - loop.time()
            if delay < -period:  # far behind: start the schedule again rather than burst
                nxt = loop.time()
            try:
                await asyncio.wait_for(stop.wait(), max(0.0, delay))
            except TimeoutError:
                pass
            for members in groups.values():
                msg = b"".join(members.values())
                if msg:
                    broadcast(members, msg)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--event-loop", choices=("asyncio", "uvloop"), default="asyncio")
    args = p.parse_args(argv)
    if args.event_loop == "uvloop":
        import uvloop

        uvloop.run(relay(args.port, args.rate, True))
    else:
        asyncio.run(relay(args.port, args.rate, False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
