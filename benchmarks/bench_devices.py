"""Device-service benchmark: how much CPU the hardware paths cost, against the rates they must sustain.

    .venv/bin/python -m benchmarks.bench_devices [--seconds 1.0] [--json out.json]

1. gnss_proxy: NMEA lines decoded per second (framer + pynmea2 + epoch rules), clean and with 30 % damage;
   a receiver sends 4 sentences x 20 Hz = 80 lines/s, so the ratio says how much headroom there is.
2. can_proxy: frames decoded through the DBC mapping per second; the simulated vehicle sends
   2 x 50 + 2 x 10 = 120 frames/s.
3. actuation: core steps + command frame encodings per second (it needs 50/s).
4. vehicle_sim: plant + NMEA epoch + CAN frame encodings per simulated vehicle tick.
5. CanPort over python-can's ``virtual`` bus: frames per second from send to the asyncio callback.

Everything runs in this process; nothing touches the network.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from benchmarks.support import REPO, rate_for


def bench_nmea(seconds: float) -> dict[str, float]:
    import datetime as dt

    from services.common.nmea import Fix, LineFramer, receiver_sentences
    from services.gnss_proxy.core import NmeaDecoder
    from services.vehicle_sim.plant import NmeaCorruptor

    t0 = dt.datetime(2024, 5, 1, 12, 0, tzinfo=dt.UTC)
    epochs = [
        b"".join(
            s.encode() + b"\r\n"
            for s in receiver_sentences(
                Fix(
                    time=t0 + dt.timedelta(seconds=0.05 * i),
                    lat=57.78 + i * 1e-6,
                    lon=12.78,
                    speed=10.0,
                    course=1.0,
                    heading=1.0,
                )
            )
        )
        for i in range(200)
    ]
    corr = NmeaCorruptor(1)
    damaged = []
    for i, e in enumerate(epochs):
        lines = e.split(b"\r\n")[:-1]
        damaged.append(
            b"".join((corr.damage(ln.decode()) if (i + j) % 3 == 0 else ln) + b"\r\n" for j, ln in enumerate(lines))
        )

    def run(data: list[bytes]) -> Callable[[], int]:
        def go() -> int:
            fr, d = LineFramer(), NmeaDecoder()
            n = 0
            for chunk in data:
                for line in fr.feed(chunk):
                    d.feed(line, 0.0)
                    n += 1
            return n

        return go

    clean = rate_for(run(epochs), seconds)
    dirty = rate_for(run(damaged), seconds)
    return {"nmea_lines_per_s": clean, "nmea_damaged_lines_per_s": dirty, "nmea_ratio_vs_80_per_s": clean / 80.0}


def bench_can(seconds: float) -> dict[str, float]:
    from services.actuation.core import ActuationCore
    from services.can_proxy.core import CanDecoder
    from services.common.canbus.mapping import CanMapping

    m = CanMapping.load()
    frames = m.encode_readings(
        {
            "ground_speed": 10.0,
            "acceleration": -1.0,
            "accelerator_pedal": 0.1,
            "brake_pedal": 0.0,
            "driver_override": 0.0,
            "automation_enable": 1.0,
        }
    )
    dec = CanDecoder(m)

    def decode() -> int:
        for fid, data in frames:
            dec.frame(fid, data, t=0.0)
        return len(frames)

    core = ActuationCore()
    state = {"t": 0.0, "k": 0}

    def actuate() -> int:
        t = state["t"] = state["t"] + 0.02
        core.request(math.sin(t), t)
        out = core.step(t)
        m.encode_command(out.commanded, enable=out.enable, mode=int(out.mode), counter=state["k"])
        state["k"] += 1
        return 1

    d = rate_for(decode, seconds)
    a = rate_for(actuate, seconds)
    return {
        "can_frames_decoded_per_s": d,
        "can_ratio_vs_120_per_s": d / 120.0,
        "actuation_ticks_per_s": a,
        "actuation_ratio_vs_50_per_s": a / 50.0,
    }


def bench_sim(seconds: float) -> dict[str, float]:
    from services.common.canbus.mapping import CanMapping
    from services.vehicle_sim.service import load_vehicle

    model = load_vehicle(REPO / "scenarios" / "astazero.yaml", "XC90")
    m = CanMapping.load()
    state = {"t": 0.0, "k": 0}

    def tick() -> int:
        t = state["t"] = state["t"] + 0.02
        model.advance(t, t)
        m.encode_readings(model.can_readings(), counter=state["k"])
        if state["k"] % 5 == 0:
            model.nmea_epoch(1.7e9)
        state["k"] += 1
        return 1

    r = rate_for(tick, seconds)
    return {"sim_ticks_per_s": r, "sim_ratio_vs_50_per_s": r / 50.0}


async def _bench_port(seconds: float) -> dict[str, float]:
    from services.common.canbus.port import CanBusConfig, CanPort

    got = 0

    def on(_: Any) -> None:
        nonlocal got
        got += 1

    cfg = CanBusConfig("virtual", "bench")
    rx = await CanPort(cfg, on_frame=on, name="bench-rx").start()
    tx = await CanPort(cfg, name="bench-tx").start()
    t0 = time.perf_counter()
    sent = 0
    while time.perf_counter() - t0 < seconds:
        for _ in range(100):
            tx.send(0x0B0, b"\x00" * 8)
        sent += 100
        await asyncio.sleep(0)
    while got < sent and time.perf_counter() - t0 < seconds + 5:
        await asyncio.sleep(0.01)
    dt = time.perf_counter() - t0
    await tx.close()
    await rx.close()
    return {"port_frames_per_s": got / dt, "port_lost": float(sent - got)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    p.add_argument("--json", default=None, help="also write the numbers to this file")
    args = p.parse_args(argv)
    res: dict[str, float] = {}
    res.update(bench_nmea(args.seconds))
    res.update(bench_can(args.seconds))
    res.update(bench_sim(args.seconds))
    res.update(asyncio.run(_bench_port(args.seconds)))
    width = max(len(k) for k in res)
    for k, v in res.items():
        print(f"{k:<{width}}  {v:12.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
