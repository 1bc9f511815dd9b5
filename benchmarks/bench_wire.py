"""Wire-layer benchmark: ours against pycluon (libcluon), measured in the same run.

1. Codec: GeodeticWgs84Reading OD4 frames per second, encode and decode.  pycluon has no codec call of its
   own in Python (its Envelope codec is C++ behind its OD4Session), so the peer is what a Python program
   using pycluon decodes and encodes with: the protobuf (upb, C) classes pycluon's importer generates from
   libcluon's own cluon_data_structures.odvd and our .odvd (cluon-msc + protoc), with every field set so
   the bytes are libcluon's.  Each column (one line each in the output too):
   - encode ours: ``encode_frame(Envelope(19, ms.encode(msg), sent, {0,0}, sample, 3))`` -- payload,
     Envelope and the 5-byte OD4 header; msg built per frame.
   - encode pycluon: ``Envelope(...fields...).SerializeToString()`` with pycluon's classes, the payload
     serialized first, plus the 5-byte header -- the same 59 bytes (checked); msg built per frame.
   - decode ours: ``ms.decode_frame(frame)`` (header checked, Envelope and payload decoded with libcluon's
     rules: first value wins, ODVD defaults, narrow integers), then ``msg.latitude``.
   - decode pycluon, framed (the reference of the >= 1.0x goal): the same job with pycluon's classes:
     the header's magic and length checked, ``Envelope.FromString(body)``, the payload class looked up by
     ``dataType``, ``FromString(serializedData)``, then ``.latitude``.  protobuf's rules (last value wins),
     so it does less than ours: it would decode od4-wire.md's D3 vector wrong.
   - decode pycluon, body only (shown for comparison, the reference before issue 13): the Envelope bytes
     without header, the payload class known in advance.
2. Send (inside the namespace below): messages per second through each session's send, the two sessions
   alive side by side on loopback multicast, their timed loops interleaved, best of 3.  Messages are built
   before the timed loop for both.
   - send ours: ``OD4Session.send(msg)`` -- payload, Envelope with sent = sample = now and senderStamp,
     frame, one datagram to 225.0.0.80 (the returned Envelope included).
   - send pycluon: per message ``msg.SerializeToString()``, one reused ``pycluon.Envelope`` refilled
     (serialized_data, sent_at = sampled_at = ``datetime.now()``), ``pycluon.OD4Session.send(env)``
     (libcluon encodes the Envelope and sends it) -- the cheapest correct way to send with pycluon.
   Both sessions also receive (their own receivers are joined to their groups): pycluon's receiver
   thread reads and drops its own datagrams meanwhile; ours does not run during the timed loop.
3. Loopback: send-to-receive latency at 1 kHz over multicast, sender and receiver in separate processes,
   ours (OD4Session) and libcluon's (pycluon.OD4Session).  pycluon cannot pin an interface, so this part
   runs inside a private network namespace (unshare -n, root), where only loopback exists.

Run: ``.venv/bin/python -m benchmarks.bench_wire [--seconds S] [--rate HZ]``
"""

from __future__ import annotations

import argparse
import asyncio
import datetime
import json
import os
import shutil
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.support import REPO, pct, rate_of
from odvd import TimeStamp, default_message_set, encode_frame
from odvd.codec import Envelope

NETNS = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def pycluon_classes() -> dict[str, type]:
    import pycluon
    from pycluon.importer import import_odvd

    os.environ["PATH"] = f"{Path(sys.executable).parent}:{os.environ['PATH']}"
    tmp = Path(tempfile.mkdtemp())
    out: dict[str, type] = {}
    sources = [
        Path(pycluon.__file__).parent / "resources" / "cluon_data_structures.odvd",
        REPO / "odvd" / "opendlv-standard.odvd",
    ]
    for src in sources:
        dst = tmp / src.name.replace("-", "_")
        shutil.copy(src, dst)
        mod = import_odvd(dst)
        out.update({k: getattr(mod, k) for k in dir(mod) if not k.startswith("_")})
    return out


def codec_bench(n: int) -> dict[str, float]:
    ms = default_message_set()
    pb = pycluon_classes()
    Geo, Env = pb["opendlv_proxy_GeodeticWgs84Reading"], pb["cluon_data_Envelope"]
    TS = pb["cluon_data_TimeStamp"]
    by_id = {19: Geo}  # a decoder picks the payload class by dataType
    sent, sample = TimeStamp(1704067200, 123456), TimeStamp(1704067200, 100000)
    header = struct.Struct("<BI").pack

    ours_geo = ms.cls("opendlv.proxy.GeodeticWgs84Reading")
    zero = TimeStamp(0, 0)

    def ours_encode(k: int) -> None:
        for i in range(k):
            msg = ours_geo(latitude=57.7 + i * 1e-9, longitude=11.9)
            encode_frame(Envelope(19, ms.encode(msg), sent, zero, sample, 3))

    def ref_envelope(lat: float) -> bytes:
        payload = Geo(latitude=lat, longitude=11.9).SerializeToString()
        body: bytes = Env(
            dataType=19,
            serializedData=payload,
            sent=TS(seconds=1704067200, microseconds=123456),
            received=TS(seconds=0, microseconds=0),
            sampleTimeStamp=TS(seconds=1704067200, microseconds=100000),
            senderStamp=3,
        ).SerializeToString()
        return header(0x0D, len(body) << 8 | 0xA4) + body

    def ref_encode(k: int) -> None:
        for i in range(k):
            ref_envelope(57.7 + i * 1e-9)

    frame = encode_frame(
        Envelope(
            19,
            ms.encode(ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=57.7, longitude=11.9)),
            sent,
            TimeStamp(0, 0),
            sample,
            3,
        )
    )
    body = frame[5:]
    assert ref_envelope(57.7) == frame, "pycluon's classes and ours must produce the same bytes"

    def ours_decode(k: int) -> None:
        for _ in range(k):
            env, msg = ms.decode_frame(frame)
            msg.latitude  # noqa: B018

    def ref_decode(k: int) -> None:
        for _ in range(k):
            f = frame
            if f[0] != 0x0D or f[1] != 0xA4:
                raise ValueError("not an OD4 frame")
            end = 5 + (f[2] | f[3] << 8 | f[4] << 16)
            if end > len(f):
                raise ValueError("truncated OD4 frame")
            e = Env.FromString(f[5:end])
            by_id[e.dataType].FromString(e.serializedData).latitude  # noqa: B018

    def ref_decode_body(k: int) -> None:
        for _ in range(k):
            e = Env.FromString(body)
            Geo.FromString(e.serializedData).latitude  # noqa: B018

    return {
        "encode_ours": rate_of(ours_encode, n),
        "encode_pycluon": rate_of(ref_encode, n),
        "decode_ours": rate_of(ours_decode, n),
        "decode_pycluon": rate_of(ref_decode, n),
        "decode_pycluon_body": rate_of(ref_decode_body, n),
    }


# --- send throughput, run inside the namespace ------------------------------------------------------


def send_bench(n: int, cid_ours: int, cid_ref: int) -> dict[str, float]:
    """Messages per second through each session's own send, the two sessions alive side by side, their
    timed loops interleaved (ours, pycluon, ours, ...) and the best of 3 kept for each."""
    import pycluon

    from odvd.session import OD4Session

    ms = default_message_set()
    pb = pycluon_classes()
    ours_msgs = [
        ms.cls("opendlv.proxy.GeodeticWgs84Reading")(latitude=57.7 + i * 1e-9, longitude=11.9) for i in range(n)
    ]
    ref_msgs = [pb["opendlv_proxy_GeodeticWgs84Reading"](latitude=57.7 + i * 1e-9, longitude=11.9) for i in range(n)]
    ref = pycluon.OD4Session(cid_ref)

    def ref_send(msgs: list) -> None:
        env = pycluon.Envelope()  # one Envelope, refilled: the cheapest correct use of pycluon's send
        env.data_type = 19
        env.sender_stamp = 3
        send = ref.send
        now = datetime.datetime.now
        for m in msgs:
            env.serialized_data = m.SerializeToString()
            t = now()
            env.sent_at = t
            env.sampled_at = t
            send(env)

    async def run() -> dict[str, float]:
        best = {"send_ours": 0.0, "send_pycluon": 0.0}
        async with OD4Session(cid_ours, mcast_if="127.0.0.1", sender_stamp=3) as od4:
            send = od4.send
            for m in ours_msgs[:2000]:
                send(m)
            ref_send(ref_msgs[:2000])
            for _ in range(3):
                t0 = time.perf_counter()
                for m in ours_msgs:
                    send(m)
                best["send_ours"] = max(best["send_ours"], n / (time.perf_counter() - t0))
                await asyncio.sleep(0.05)  # let our receiver drain what it got
                t0 = time.perf_counter()
                ref_send(ref_msgs)
                best["send_pycluon"] = max(best["send_pycluon"], n / (time.perf_counter() - t0))
                await asyncio.sleep(0.05)
            assert od4.counters.send_errors == 0
        return best

    return asyncio.run(run())


# --- loopback latency, run inside the namespace -----------------------------------------------------


def receiver_ours(cid: int, count: int) -> None:
    from odvd.session import OD4Session

    async def main() -> None:
        lat: list[float] = []
        done = asyncio.Event()

        def on(msg, env) -> None:  # latitude carries the sender's time.monotonic()
            lat.append(time.monotonic() - msg.latitude)
            if len(lat) >= count:
                done.set()

        async with OD4Session(cid, mcast_if="127.0.0.1") as od4:
            od4.on("opendlv.proxy.GeodeticWgs84Reading", on)
            print("ready", flush=True)
            try:
                await asyncio.wait_for(done.wait(), timeout=count / 200 + 20)
            except TimeoutError:
                pass
        print(json.dumps(lat), flush=True)

    asyncio.run(main())


def sender_ours(cid: int, count: int, hz: float) -> None:
    from odvd.session import OD4Session

    async def main() -> None:
        ms = default_message_set()
        async with OD4Session(cid, mcast_if="127.0.0.1") as od4:
            n = 0

            def tick() -> bool:
                nonlocal n
                od4.send(ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=time.monotonic(), longitude=1.0))
                n += 1
                return n < count

            await od4.time_trigger(hz, tick)

    asyncio.run(main())


def receiver_ref(cid: int, count: int) -> None:
    import pycluon

    pb = pycluon_classes()
    Geo = pb["opendlv_proxy_GeodeticWgs84Reading"]
    lat: list[float] = []

    def on(env) -> None:
        if env.data_type == 19:
            lat.append(time.monotonic() - Geo.FromString(env.serialized_data).latitude)

    session = pycluon.OD4Session(cid, on)
    print("ready", flush=True)
    deadline = time.monotonic() + count / 200 + 20
    while len(lat) < count and time.monotonic() < deadline:
        time.sleep(0.01)
    del session
    print(json.dumps(lat), flush=True)


def sender_ref(cid: int, count: int, hz: float) -> None:
    import pycluon

    pb = pycluon_classes()
    Geo = pb["opendlv_proxy_GeodeticWgs84Reading"]
    session = pycluon.OD4Session(cid)
    period = 1.0 / hz
    t_next = time.monotonic()
    for _ in range(count):
        env = pycluon.Envelope()
        env.data_type = 19
        env.sender_stamp = 0
        now = datetime.datetime.now()
        env.sent_at = now
        env.sampled_at = now
        env.serialized_data = Geo(latitude=time.monotonic(), longitude=1.0).SerializeToString()
        session.send(env)
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))


def loopback_pair(kind: str, seconds: float, hz: float, cid: int) -> dict[str, float]:
    count = int(seconds * hz)
    me = [sys.executable, "-m", "benchmarks.bench_wire"]
    env = dict(os.environ, TZ="UTC", PYTHONPATH=str(REPO))
    rx = subprocess.Popen(
        [*me, f"--role=rx-{kind}", f"--cid={cid}", f"--count={count}"], stdout=subprocess.PIPE, text=True, env=env
    )
    assert rx.stdout is not None
    assert rx.stdout.readline().strip() == "ready"
    time.sleep(0.3)
    subprocess.run([*me, f"--role=tx-{kind}", f"--cid={cid}", f"--count={count}", f"--rate={hz}"], check=True, env=env)
    out, _ = rx.communicate(timeout=60)
    lat = [x * 1e3 for x in json.loads(out.strip().splitlines()[-1])]
    warm = lat[int(len(lat) * 0.05) :]  # drop the first 5 % (process start-up, first page faults)
    return {
        "received": len(lat),
        "sent": count,
        "p50_ms": statistics.median(warm),
        "p99_ms": pct(warm, 99),
        "max_ms": max(warm),
    }


def in_netns() -> bool:
    return os.environ.get("CIC_BENCH_NETNS") == "1"


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--role", default="")
    p.add_argument("--cid", type=int, default=80)
    p.add_argument("--count", type=int, default=0)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--codec-n", type=int, default=50000)
    p.add_argument("--send-n", type=int, default=20000)
    args = p.parse_args()
    roles = {
        "rx-ours": lambda: receiver_ours(args.cid, args.count),
        "rx-ref": lambda: receiver_ref(args.cid, args.count),
        "tx-ours": lambda: sender_ours(args.cid, args.count, args.rate),
        "tx-ref": lambda: sender_ref(args.cid, args.count, args.rate),
    }
    if args.role:
        roles[args.role]()
        return 0
    if not in_netns():
        c = codec_bench(args.codec_n)
        print(f"codec, GeodeticWgs84Reading OD4 frames, best of 3 x {args.codec_n} (messages/s):")
        rows = (
            ("encode", "encode_ours", "encode_pycluon"),
            ("decode", "decode_ours", "decode_pycluon"),
            ("decode vs body-only", "decode_ours", "decode_pycluon_body"),
        )
        for op, a, b in rows:
            ours, ref = c[a], c[b]
            print(f"  {op:20s} ours {ours:>10,.0f}   pycluon {ref:>10,.0f}   ratio {ours / ref:.2f}x")
        print("  encode: ours = encode_frame(Envelope(...)) with the payload; pycluon = its protobuf classes' Envelope")
        print("          SerializeToString() with the payload, plus the 5-byte header (same bytes)")
        print(
            "  decode: ours = ms.decode_frame(frame) (libcluon's rules); pycluon = header checked, Envelope.FromString,"
        )
        print("          payload class by dataType, FromString (protobuf's rules); body-only = no header, class known")
        print("loopback send-to-receive (inside unshare -n) ...", flush=True)
        r = subprocess.run(
            [
                "unshare",
                "-n",
                "sh",
                "-c",
                NETNS + ' && exec "$@"',
                "sh",
                sys.executable,
                "-m",
                "benchmarks.bench_wire",
                f"--seconds={args.seconds}",
                f"--rate={args.rate}",
                f"--send-n={args.send_n}",
            ],
            env=dict(os.environ, CIC_BENCH_NETNS="1"),
        )
        return r.returncode
    sb = send_bench(args.send_n, 80, 81)  # the CIDs of the loopback part, which runs after this
    print(f"send, GeodeticWgs84Reading on loopback multicast, best of 3 x {args.send_n} (messages/s):")
    ours, ref = sb["send_ours"], sb["send_pycluon"]
    print(f"  send                 ours {ours:>10,.0f}   pycluon {ref:>10,.0f}   ratio {ours / ref:.2f}x")
    print("  send: ours = OD4Session.send(msg) (payload, Envelope with sent = sample = now, frame, datagram);")
    print(
        "        pycluon = msg.SerializeToString(), a reused pycluon.Envelope refilled, pycluon.OD4Session.send",
        flush=True,
    )
    print(f"loopback multicast, {args.rate:.0f} Hz for {args.seconds:.0f} s, separate sender/receiver processes:")
    res = {}
    for kind, cid in (("ours", 80), ("ref", 81)):  # CIDs no test suite uses
        res[kind] = loopback_pair(kind, args.seconds, args.rate, cid)
        r = res[kind]
        name = "ours   " if kind == "ours" else "pycluon"
        print(
            f"  {name}: received {r['received']}/{r['sent']}  p50 {r['p50_ms']:.3f} ms  p99 {r['p99_ms']:.3f} ms"
            f"  max {r['max_ms']:.3f} ms"
        )
    print(f"  p99 ratio (pycluon / ours): {res['ref']['p99_ms'] / res['ours']['p99_ms']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
