"""WebSocket frame parsing: ours (services.common.wsframe) against websockets' own parser, in the same run.

The load is the kind Hermes reads from vehicles: small masked binary frames (a 60-byte payload by default;
``--payload`` changes it), each with its own random masking key, handed to the parser one frame per ``feed``
and 20 frames per ``feed`` (a busy connection's reads).

* ours: ``FrameParser(require_mask=True).feed(chunk)``, events included;
* websockets: ``Frame.parse`` driven as ``websockets.protocol.Protocol.parse`` drives it (a generator loop
  reading from a ``websockets.streams.StreamReader``; ``feed_data`` then ``next``), frames included, the
  protocol's own per-frame handling (``recv_frame``) not;
* for scale, websockets' whole sans-I/O ``Protocol`` (``receive_data`` then ``events_received``), which is what
  Hermes would run per frame without a parser of its own.

All see the same bytes; every run checks that each parsed every frame.  Numbers are messages per second, best
of ``--repeat`` runs; the ratio is ours over ``Frame.parse``.

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_wsframe [--frames N] [--repeat R]
[--payload BYTES]``
(or ``PYTHONPATH=. .venv/bin/python -m benchmarks.bench_wsframe``).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Generator

from websockets.frames import Frame
from websockets.protocol import Protocol, Side
from websockets.streams import StreamReader

from benchmarks.support import best_of
from services.common.wsframe import OP_BINARY, FrameParser, encode_frame

BATCHES = (1, 20)


def chunks(n_frames: int, batch: int, payload: int) -> list[bytes]:
    frames = [encode_frame(OP_BINARY, os.urandom(payload), mask=os.urandom(4)) for _ in range(n_frames)]
    return [b"".join(frames[i : i + batch]) for i in range(0, n_frames, batch)]


def run_ours(data: list[bytes]) -> int:
    feed = FrameParser(require_mask=True).feed
    n = 0
    for chunk in data:
        n += len(feed(chunk))
    return n


def run_websockets(data: list[bytes]) -> int:
    reader = StreamReader()
    frames: list[Frame] = []

    def parse() -> Generator[None]:
        while True:
            frame = yield from Frame.parse(reader.read_exact, mask=True, max_size=1 << 20)
            frames.append(frame)

    parser = parse()
    next(parser)
    for chunk in data:
        reader.feed_data(chunk)
        next(parser)
    return len(frames)


def run_websockets_protocol(data: list[bytes]) -> int:
    proto = Protocol(Side.SERVER, max_size=1 << 20)
    n = 0
    for chunk in data:
        proto.receive_data(chunk)
        n += len(proto.events_received())
    return n


def best_rate(fn: Callable[[list[bytes]], int], data: list[bytes], n_frames: int, repeat: int) -> float:
    """Frames per second of the fastest of ``repeat`` runs over ``data``, after a warm-up; the parse is
    deterministic, so the last run's count stands for all: it must be ``n_frames``."""
    fn(data[: max(1, len(data) // 10)])  # warm-up
    dt, got = best_of(lambda: fn(data), repeat)
    if got != n_frames:
        raise SystemExit(f"{fn.__name__} parsed {got} of {n_frames} frames")
    return n_frames / dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=200_000, help="frames per run (default 200000)")
    ap.add_argument("--repeat", type=int, default=5, help="runs per case, best kept (default 5)")
    ap.add_argument("--payload", type=int, default=60, help="payload bytes per frame (default 60)")
    args = ap.parse_args()
    print(f"masked binary frames, {args.payload}-byte payload, {args.frames} per run, best of {args.repeat}")
    print(f"{'frames/feed':>11}  {'ours msg/s':>12}  {'Frame.parse msg/s':>17}  {'ratio':>6}  {'Protocol msg/s':>14}")
    for batch in BATCHES:
        data = chunks(args.frames, batch, args.payload)
        ours = best_rate(run_ours, data, args.frames, args.repeat)
        theirs = best_rate(run_websockets, data, args.frames, args.repeat)
        protocol = best_rate(run_websockets_protocol, data, args.frames, args.repeat)
        print(f"{batch:>11}  {ours:>12,.0f}  {theirs:>17,.0f}  {ours / theirs:>5.1f}x  {protocol:>14,.0f}")


if __name__ == "__main__":
    main()
