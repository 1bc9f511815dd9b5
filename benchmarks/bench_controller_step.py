"""Profile of one controller step (run on demand; pytest does not collect it).

Measures :meth:`ControllerCore.step` (platoon update, safety decision, the law with its cached graph,
spacing error) for the paper's 3 vehicles and for larger platoons, plus the step with its publications
on a real loopback OD4 session (:meth:`ControllerNode.tick`), and prints the cost against the 50 Hz budget.

Run: ``.venv/bin/python -m benchmarks.bench_controller_step [--steps N] [--profile]``
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import pstats
import sys
import time

from benchmarks.support import REPO, pct
from odvd import default_message_set
from services.common.geometry import Intersection
from services.controller.core import ControllerConfig, ControllerCore
from services.controller.node import ControllerNode
from services.controller.safety import Mode

MS = default_message_set()
INTER = Intersection.load(REPO / "scenarios" / "astazero-intersection.yaml")
BUDGET_MS = 20.0  # one period at 50 Hz


def make_core(n: int) -> tuple[ControllerCore, list[str]]:
    """The XC90 with ``n - 1`` neighbours on the other roads, all fresh at t = 0."""
    core = ControllerCore(ControllerConfig(whoami="XC90", path="west_east"), INTER)
    paths = ["south_north", "north_south"]
    names = []
    for k in range(n - 1):
        w = f"V{k:03d}"
        names.append(w)
        path = paths[k % 2]
        p = -40.0 - 250.0 * (k + 1) / n  # all inside the cooperation zone
        lat, lon = INTER.wgs84_at(path, p)
        msg = MS.new(
            "cic.NeighbourState",
            status=dict(
                whoami=w,
                automation=1,
                latitude=lat,
                longitude=lon,
                speedLongitudinal=10.0,
                pathPosition=p,
                length=4.6,
                localSequence=1,
                sampleTimestamp=1,
            ),
            nodeId=k + 1,
            sampleTimestamp=1,
            clockStatus=1,
            globalSequence=1,
            serverEpoch=1,
            active=True,
        )
        core.on_neighbour(msg, k + 1, 0.0, 0.0)
    return core, names


def refresh(core: ControllerCore, t: float) -> None:
    """Make every input fresh at ``t`` without the cost of decoding (that is the callbacks' share)."""
    core._fix_t = t
    core._fix_new = True
    core._speed["can"].t_valid = t
    core._speed["can"].value = 10.0
    core.on_link_status(1, t)
    for nb in core.neighbours.values():
        nb.t_valid = t


def bench_core(n: int, steps: int) -> float:
    core, _ = make_core(n)
    lat, lon = INTER.wgs84_at("west_east", -235.0)
    core.on_wgs84(lat, lon, 0.0, 0.0)
    t = 1.0
    refresh(core, t)
    assert core.step(t).mode == Mode.COOPERATIVE
    times = []
    for k in range(steps):
        t = 1.0 + 0.02 * (k + 1)
        refresh(core, t)
        t0 = time.perf_counter()
        res = core.step(t)
        times.append(time.perf_counter() - t0)
    assert res.mode == Mode.COOPERATIVE and res.platoon_size == n
    med, p99, best = pct(times, 50) * 1e3, pct(times, 99) * 1e3, min(times) * 1e3
    print(
        f"core step, {n:3d} vehicles: median {med * 1e3:7.1f} us, p99 {p99 * 1e3:7.1f} us, "
        f"best {best * 1e3:7.1f} us; median {med / BUDGET_MS * 100:5.2f} % of a 50 Hz period"
    )
    return med


async def bench_tick(steps: int) -> float:
    node = ControllerNode(cid=159, intersection=INTER, whoami="XC90", path="west_east", mcast_if="127.0.0.1")
    core, _ = make_core(3)
    node.core = core
    core.on_wgs84(*INTER.wgs84_at("west_east", -235.0), 0.0, 0.0)
    await node.start()
    node._task.cancel() if node._task else None  # drive the ticks ourselves
    times = []
    for _ in range(steps):
        refresh(core, time.time())
        t0 = time.perf_counter()
        node.tick()
        times.append(time.perf_counter() - t0)
    await node.close()
    med, p99 = pct(times, 50) * 1e3, pct(times, 99) * 1e3
    print(
        f"tick (step + request + ControllerState sent on OD4), 3 vehicles: median {med * 1e3:7.1f} us, "
        f"p99 {p99 * 1e3:7.1f} us"
    )
    return med


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--profile", action="store_true", help="cProfile the 3-vehicle step")
    args = ap.parse_args()
    for n in (3, 10, 30, 100):
        bench_core(n, args.steps if n <= 30 else args.steps // 4)
    asyncio.run(bench_tick(args.steps))
    if args.profile:
        core, _ = make_core(3)
        core.on_wgs84(*INTER.wgs84_at("west_east", -235.0), 0.0, 0.0)

        def loop() -> None:
            for k in range(args.steps):
                t = 1.0 + 0.02 * k
                refresh(core, t)
                core.step(t)

        prof = cProfile.Profile()
        prof.runcall(loop)
        pstats.Stats(prof).sort_stats("tottime").print_stats(15)
    return 0


if __name__ == "__main__":
    sys.exit(main())
