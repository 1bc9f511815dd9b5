"""``cic odvd ...`` and ``cic od4 ...``: message specifications, live sessions and recordings from the shell.

- ``cic odvd proto FILE.odvd``: the proto2 text ``cluon-msc --proto`` prints.
- ``cic odvd check FILE.odvd...``: parse files together as one message set; list the messages
- ``cic odvd stubs FILE.odvd... --out DIR``: write typing.Protocol modules of the messages (see odvd.stubs)
- ``cic od4 record --cid N -o F.rec [--count K] [--timeout S]``
- ``cic od4 replay F.rec --cid N [--nodelay]``: sample-time order, real-time spacing (gaps capped at 1 s)
- ``cic od4 dump --cid N [--count K] [--timeout S]`` or ``cic od4 dump F.rec``: one JSON object a line
- ``cic od4 send --cid N --type NAME --json '{...}' [--id S]``
- ``cic od4 rec2csv F.rec [--out DIR]``: the files and columns of cluon-rec2csv

Every od4 command takes ``--odvd PATH`` (repeatable; default: the project's message set) and ``--mcast-if``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from odvd.codec import Envelope
from odvd.errors import EncodeError, FrameError, OdvdError, UnknownMessageError, WireError
from odvd.flags import normalise_flags
from odvd.messages import MessageSet, load_message_set
from odvd.rec import RecordingWriter, read_recording, sample_time_order, to_csv_tables
from odvd.schema import load_odvd, to_proto
from odvd.stubs import write_stubs

__all__ = ["envelope_json", "od4_main", "odvd_main"]


def odvd_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="cic odvd", description="ODVD message specifications")
    sub = p.add_subparsers(dest="cmd", required=True)
    proto = sub.add_parser("proto", help="print the proto2 text that cluon-msc --proto writes")
    proto.add_argument("file")
    check = sub.add_parser("check", help="parse files together as one message set; list the messages")
    check.add_argument("files", nargs="+")
    stubs = sub.add_parser("stubs", help="write typing.Protocol modules of the messages, one per namespace")
    stubs.add_argument("files", nargs="+")
    stubs.add_argument("--out", required=True, help="folder of the modules (the project's: odvd/types)")
    args = p.parse_args(list(argv))
    try:
        if args.cmd == "proto":
            sys.stdout.write(to_proto(load_odvd(args.file)))
        elif args.cmd == "stubs":
            for path in write_stubs(args.files, args.out):
                print(path)
        else:
            ms = MessageSet.from_files(args.files)
            for name in ms.names:
                print(f"{ms.id_of(name):>6}  {name}")
    except OdvdError as exc:
        print(f"cic odvd: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # the output folder
        print(f"cic odvd {args.cmd}: {exc}", file=sys.stderr)
        return 1
    return 0


def envelope_json(env: Envelope, ms: MessageSet) -> dict[str, Any]:
    """The JSON form of an Envelope that ``cic od4 dump`` prints."""
    doc: dict[str, Any] = {
        "dataType": env.data_type,
        "type": None,
        "senderStamp": env.sender_stamp,
        "sent": env.sent.to_float(),
        "received": env.received.to_float(),
        "sampleTimeStamp": env.sample.to_float(),
        "message": None,
    }
    try:
        doc["type"] = ms.name_of(env.data_type)
        doc["message"] = ms.to_dict(ms.unpack(env))
    except UnknownMessageError:
        doc["payload"] = env.payload.hex()
    except FrameError as exc:
        doc["payload"] = env.payload.hex()
        doc["error"] = str(exc)
    return doc


class _Undecodable:
    """Counts the envelopes whose payload does not decode, with one clear line on stderr for each."""

    def __init__(self, cmd: str) -> None:
        self.cmd = cmd
        self.bad = 0

    def line(self, env: Envelope, ms: MessageSet) -> str:
        """The JSON line of ``env`` for stdout (``error`` set for a bad payload, which is also counted)."""
        doc = envelope_json(env, ms)
        if "error" in doc:
            self._report(env, ms, doc["error"])
        return json.dumps(doc)

    def skipped(self, env: Envelope, exc: FrameError, ms: MessageSet) -> None:
        self._report(env, ms, str(exc))

    def _report(self, env: Envelope, ms: MessageSet, error: str) -> None:
        self.bad += 1
        name = f"{ms.name_of(env.data_type)} ({env.data_type})" if env.data_type in ms else f"dataType {env.data_type}"
        print(
            f"cic od4 {self.cmd}: undecodable payload #{self.bad}: {name} from senderStamp {env.sender_stamp}, "
            f"sampled at {env.sample.to_float():.6f}: {error}",
            file=sys.stderr,
        )

    def summary(self) -> None:
        if self.bad:
            left = "left out" if self.cmd == "rec2csv" else "printed with the payload in hex and the error"
            print(f"cic od4 {self.cmd}: {self.bad} envelope(s) with an undecodable payload, {left}", file=sys.stderr)


def _common(p: argparse.ArgumentParser, *, live: bool) -> None:
    p.add_argument("--odvd", action="append", default=[], help="message specification (repeatable)")
    if live:
        p.add_argument("--cid", type=int, required=True, help="OD4 session id (1..254)")
        p.add_argument("--mcast-if", default=None, help="multicast interface address (127.0.0.1: this host only)")
        p.add_argument("--ttl", type=int, default=1)


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cic od4", description="OD4 sessions and .rec recordings")
    sub = p.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("record", help="record a session to a .rec file (until Ctrl-C, --count or --timeout)")
    _common(rec, live=True)
    rec.add_argument("-o", "--output", required=True)
    rec.add_argument("--count", type=int, default=0)
    rec.add_argument("--timeout", type=float, default=0.0)
    rep = sub.add_parser("replay", help="send a recording to a session in sample-time order")
    _common(rep, live=True)
    rep.add_argument("file")
    rep.add_argument("--nodelay", action="store_true", help="send as fast as possible")
    dump = sub.add_parser("dump", help="print envelopes as JSON lines, from a session or a .rec file")
    _common(dump, live=False)
    dump.add_argument("file", nargs="?")
    dump.add_argument("--cid", type=int, default=None)
    dump.add_argument("--mcast-if", default=None)
    dump.add_argument("--ttl", type=int, default=1)
    dump.add_argument("--count", type=int, default=0)
    dump.add_argument("--timeout", type=float, default=0.0)
    send = sub.add_parser("send", help="send one message given as JSON")
    _common(send, live=True)
    send.add_argument("--type", required=True, help="full message name, e.g. opendlv.proxy.GroundSpeedReading")
    send.add_argument("--json", default="{}", help="field values")
    send.add_argument("--id", type=int, default=0, help="senderStamp")
    csv = sub.add_parser("rec2csv", help="write cluon-rec2csv's CSV files of a recording")
    _common(csv, live=False)
    csv.add_argument("file")
    csv.add_argument("--out", default=".", help="folder for the CSV files")
    csv.add_argument("--mcast-if", default=None, help=argparse.SUPPRESS)
    return p


async def _live(args: argparse.Namespace, ms: MessageSet) -> int:
    from odvd.session import OD4Session

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    async with OD4Session(args.cid, message_set=ms, mcast_if=args.mcast_if, ttl=args.ttl) as od4:
        if args.cmd == "send":
            msg = ms.from_dict(args.type, json.loads(args.json))
            od4.send(msg, sender_stamp=args.id)
            await asyncio.sleep(0.05)  # let the datagram leave before the socket closes
            return 0
        if args.cmd == "replay":
            envs = sample_time_order(read_recording(args.file, strict=False))
            prev = None
            for env in envs:
                if stop.is_set():
                    break
                if prev is not None and not args.nodelay:
                    gap = (env.sample.to_micros() - prev) * 1e-6
                    if gap > 0:
                        try:
                            await asyncio.wait_for(stop.wait(), timeout=min(gap, 1.0))
                        except TimeoutError:
                            pass
                prev = env.sample.to_micros()
                od4.send_envelope(env)
                if args.nodelay:
                    await asyncio.sleep(0)
            print(f"replayed {od4.counters.sent} envelopes", file=sys.stderr)
            return 0
        count = 0
        writer = RecordingWriter(args.output) if args.cmd == "record" else None

        tally = _Undecodable(args.cmd)

        def on_env(env: Envelope) -> None:
            nonlocal count
            if writer is not None:
                writer.write(env)  # as received: a recording keeps a bad payload for whoever looks at it later
            else:
                print(tally.line(env, ms), flush=True)
            count += 1
            if args.count and count >= args.count:
                stop.set()

        od4.on_envelope(on_env)
        try:
            if args.timeout:
                await asyncio.wait_for(stop.wait(), timeout=args.timeout)
            else:
                await stop.wait()
        except TimeoutError:
            pass
        finally:
            if writer is not None:
                writer.close()
                print(f"recorded {writer.count} envelopes to {args.output}", file=sys.stderr)
            tally.summary()
            bad = od4.counters.dropped_malformed
            if bad:
                print(
                    f"cic od4 {args.cmd}: {bad} malformed datagram(s) or payload(s) on CID {args.cid} (a datagram that "
                    "is not an OD4 frame is dropped; an Envelope with a bad payload is kept)",
                    file=sys.stderr,
                )
        return 0


def od4_main(argv: Sequence[str]) -> int:
    args = _build_parser().parse_args(normalise_flags(argv))
    try:
        ms = load_message_set(args.odvd)
        if args.cmd == "dump" and args.file:
            tally = _Undecodable("dump")
            for env in read_recording(args.file, strict=False):
                print(tally.line(env, ms))
            tally.summary()
            return 0
        if args.cmd == "rec2csv":
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            tally = _Undecodable("rec2csv")
            tables = to_csv_tables(
                read_recording(args.file, strict=False), ms, on_skip=lambda e, x: tally.skipped(e, x, ms)
            )
            for name, text in tables.items():
                (out / name).write_text(text)
                print(out / name)
            tally.summary()
            return 0
        if args.cmd == "dump" and args.cid is None:
            print("cic od4 dump: give a .rec file or --cid", file=sys.stderr)
            return 2
        return asyncio.run(_live(args, ms))
    except (WireError, ValueError, OSError) as exc:
        kind = "bad message" if isinstance(exc, (EncodeError, json.JSONDecodeError)) else "error"
        print(f"cic od4 {args.cmd}: {kind}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
