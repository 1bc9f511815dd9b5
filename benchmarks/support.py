"""What the benchmarks share: process CPU and memory from /proc, rates and timings, Hermes' own metrics.

Benchmarks run from the repository root as modules, so this module and the project import without
``sys.path`` tricks: ``.venv/bin/python -m benchmarks.bench_wire`` (every ``bench_*.py`` says how it is run).
"""

from __future__ import annotations

import os
import socket
import sys
import time
import urllib.request
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

from odvd import TimeStamp, default_message_set
from services.common.stats import percentile
from tests.support.hermes import plausible_status
from tools.net import free_port

__all__ = [
    "PY",
    "REPO",
    "best_of",
    "calibrate",
    "free_port",
    "hermes_metrics",
    "pct",
    "proc_cpu",
    "proc_cpu_split",
    "proc_rss_mb",
    "rate_for",
    "rate_of",
    "status_frame",
    "wait_port",
]

_MS = default_message_set()
REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
_CLK_TCK = os.sysconf("SC_CLK_TCK")
T = TypeVar("T")


def pct(values: Sequence[float], q: float) -> float:
    """Nearest-rank percentile (q in 0..100) of unsorted values; NaN for none."""
    return percentile(sorted(values), q)


def proc_cpu(pid: int) -> float:
    """utime + stime of a process (Linux /proc), in seconds; NaN if it is gone."""
    user, system = proc_cpu_split(pid)
    return user + system


def proc_cpu_split(pid: int) -> tuple[float, float]:
    """(utime, stime) of a process (Linux /proc), in seconds: its own code, and the kernel's on its behalf
    (system calls, and on loopback the TCP work of the receiving side too); NaNs if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan"), float("nan")
    return int(fields[11]) / _CLK_TCK, int(fields[12]) / _CLK_TCK


def proc_rss_mb(pid: int) -> tuple[float, float]:
    """(resident set, its peak) of a process in MB."""
    rss = hwm = 0.0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1]) / 1024
        elif line.startswith("VmHWM:"):
            hwm = int(line.split()[1]) / 1024
    return rss, hwm


def rate_of(fn: Callable[[int], object], n: int, repeat: int = 3) -> float:
    """Best of ``repeat`` runs of ``fn(n)`` (n operations each), in operations per second, after a warm-up."""
    fn(min(n, 2000))
    best = 0.0
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(n)
        best = max(best, n / (time.perf_counter() - t0))
    return best


def rate_for(fn: Callable[[], int], seconds: float) -> float:
    """Calls ``fn`` (which returns how many items it did) for about ``seconds``; items per second."""
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        n += fn()
    return n / (time.perf_counter() - t0)


def best_of(fn: Callable[[], T], n: int, *, clock: Callable[[], float] = time.perf_counter) -> tuple[float, T]:
    """(shortest time, the last result) of ``n`` calls of ``fn`` (n >= 1), on ``clock``: wall time by
    default, ``time.process_time`` for this process's CPU time."""
    t0 = clock()
    out = fn()
    best = clock() - t0
    for _ in range(n - 1):
        t0 = clock()
        out = fn()
        best = min(best, clock() - t0)
    return best, out


def status_frame(whoami: str, seq: int, **fields: Any) -> bytes:
    """A plausible ``cic.VehicleStatus`` frame of a moving car (the tests' :func:`plausible_status`), stamped
    now; ``fields`` override."""
    us = time.time_ns() // 1000
    return _MS.frame(plausible_status(whoami, seq, us, **fields), sent=TimeStamp.from_micros(us))


def calibrate() -> float:
    """ms for a fixed CPU loop: higher when other processes share the CPUs (printed beside the figures)."""
    t0 = time.perf_counter()
    x = 0
    for i in range(300_000):
        x += i % 7
    return (time.perf_counter() - t0) * 1000.0


def wait_port(port: int, timeout: float = 10.0) -> None:
    """Wait until something listens on 127.0.0.1:``port``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port}")


def hermes_metrics(port: int, *, timeout: float = 30.0) -> dict[str, float]:
    """Hermes' own numbers from GET /metrics (``name[label...]`` -> value); {} if it does not answer."""
    from prometheus_client.parser import text_string_to_metric_families

    try:  # an overloaded Hermes answers late; a missing number is reported as such, not as a crash
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=timeout).read().decode()
    except OSError:
        return {}
    out: dict[str, float] = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            if s.name.startswith("hermes_client_"):
                continue
            out[s.name + "".join(f"[{v}]" for v in s.labels.values())] = s.value
    return out
