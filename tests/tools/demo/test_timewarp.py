"""The demo's launcher: the clock warp (--time-scale) and the start barrier, in real child processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tools.demo.timewarp import ENV, START_FILE_ENV, WarpSpec, parse_spec, release

REPO = Path(__file__).resolve().parents[3]

PROBE = """
import asyncio, json, os, sys, time
real_time, real_mono = time.time, time.monotonic
from tools.demo.timewarp import install, parse_spec
install(parse_spec(os.environ["CIC_TIME_WARP"]))
w0, m0, r0 = time.time(), time.monotonic(), real_mono()
async def main():
    await asyncio.sleep(2.0)            # warped seconds
time.sleep(1.0)                         # warped seconds
asyncio.run(main())
print(json.dumps({"warped": time.time() - w0, "mono": time.monotonic() - m0, "real": real_mono() - r0,
                  "now_warped": time.time(), "now_real": real_time()}))
"""


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO)
    env.update(extra)
    return env


def test_spec_round_trip_and_bad_specs() -> None:
    spec = WarpSpec(2.5, 1_800_000_000.25, 1234.5)
    back = parse_spec(str(spec))
    assert (back.scale, back.wall_epoch, back.mono_epoch) == (2.5, 1_800_000_000.25, 1234.5)
    for bad in ("2", "a:b:c", "0:1:1", "1000:1:1"):
        with pytest.raises(ValueError):
            parse_spec(bad)


def test_a_warped_process_runs_its_sleeps_and_clocks_four_times_faster() -> None:
    spec = WarpSpec.now(4.0)
    out = subprocess.run(
        [sys.executable, "-c", PROBE],
        env=_env(**{ENV: str(spec)}),
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    )
    d = json.loads(out.stdout)
    assert d["warped"] == pytest.approx(3.0, abs=0.25) and d["mono"] == pytest.approx(3.0, abs=0.25)
    assert d["real"] == pytest.approx(0.75, abs=0.25)  # 3 warped seconds took 3/4 s
    # every process warps around the same epoch: its clock is where the spec puts it
    expect = spec.wall_epoch + (d["now_real"] - spec.wall_epoch) * 4.0
    assert d["now_warped"] == pytest.approx(expect, abs=0.05)


def test_children_wait_at_the_start_file_and_start_together(tmp_path: Path) -> None:
    """Two launchers of `cic health` (a quick subcommand) wait for the start file, then run at its time."""
    start = tmp_path / "start-at"
    env = _env(**{START_FILE_ENV: str(start)})
    cmd = [sys.executable, "-m", "tools.demo.timewarp", "health", "--file", str(tmp_path / "none.json")]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(2)]
    try:
        deadline = time.monotonic() + 20
        while len(list(tmp_path.glob("start-at.ready-*"))) < 2:
            assert time.monotonic() < deadline, "the launchers never got ready"
            assert all(p.poll() is None for p in procs)
            time.sleep(0.02)
        time.sleep(0.5)
        assert all(p.poll() is None for p in procs), "a launcher ran before the start time"
        at = time.time() + 0.4
        release(start, at)
        ended = []
        for p in procs:
            p.wait(timeout=10)
            ended.append(time.time())
        assert all(p.returncode == 1 for p in procs)  # `cic health` of a missing record: unhealthy
        assert all(at <= t < at + 1.5 for t in ended)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
