"""Faster than real time for unmodified services: one clock warp shared by every process of the demo.

``python -m tools.demo.timewarp CIC-ARGS...`` (the demo's launcher of every child, see :func:`main`)
runs ``cic CIC-ARGS...`` with the process's clocks scaled by ``S`` around a common epoch, read from
``CIC_TIME_WARP=S:WALL_EPOCH:MONOTONIC_EPOCH``:

* ``time.time()`` (and ``time_ns``) becomes ``WALL_EPOCH + S * (real - WALL_EPOCH)``; ``time.monotonic()``
  and ``time.perf_counter()`` likewise around ``MONOTONIC_EPOCH``.  Every process gets the same epochs, so
  their timestamps agree with each other (an OD4 sample time from one is comparable with another's clock).
* ``time.sleep(d)`` sleeps ``d / S`` real seconds, and asyncio's event loop waits ``timeout / S`` in its
  selector, so every fixed-rate loop (``asyncio.sleep``, ``time_trigger``, timeouts) runs S times faster.

So a 20 Hz loop runs at 20 S real Hz, a 500 ms staleness bound is 500 / S real ms, and a measured round
trip is S times its real length.  Blocking socket timeouts and thread waits (``threading.Event.wait``)
stay in real time; the services use them only as upper bounds of a wait.  The warp is installed before
anything else is imported, so no module holds a reference to an unwarped clock.  ``S = 1`` (or no
``CIC_TIME_WARP``) installs nothing.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

__all__ = ["ENV", "START_ENV", "START_FILE_ENV", "WarpSpec", "install", "main", "parse_spec", "release"]

ENV = "CIC_TIME_WARP"
START_ENV = "CIC_START_AT"
PREIMPORT_ENV = "CIC_PREIMPORT"
START_FILE_ENV = "CIC_START_FILE"
START_FILE_TIMEOUT_S = 300.0


class WarpSpec:
    __slots__ = ("mono_epoch", "scale", "wall_epoch")

    def __init__(self, scale: float, wall_epoch: float, mono_epoch: float) -> None:
        self.scale, self.wall_epoch, self.mono_epoch = scale, wall_epoch, mono_epoch

    def __str__(self) -> str:
        return f"{self.scale!r}:{self.wall_epoch!r}:{self.mono_epoch!r}"

    @classmethod
    def now(cls, scale: float) -> WarpSpec:
        return cls(scale, time.time(), time.monotonic())


def parse_spec(text: str) -> WarpSpec:
    parts = text.split(":")
    if len(parts) != 3:
        raise ValueError(f"{ENV} must be SCALE:WALL_EPOCH:MONOTONIC_EPOCH, got {text!r}")
    try:
        scale, wall, mono = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"{ENV} must hold three numbers, got {text!r}") from None
    if not 0.05 <= scale <= 100.0:
        raise ValueError(f"{ENV}: time scale must be in 0.05..100, got {scale}")
    return WarpSpec(scale, wall, mono)


def install(spec: WarpSpec) -> None:
    """Warp this process's clocks (see the module doc).  Call before importing the services."""
    import asyncio
    import selectors

    s, w0, m0 = spec.scale, spec.wall_epoch, spec.mono_epoch
    real_time, real_mono, real_sleep = time.time, time.monotonic, time.sleep

    def warped_time() -> float:
        return w0 + (real_time() - w0) * s

    def warped_mono() -> float:
        return m0 + (real_mono() - m0) * s

    def warped_sleep(seconds: Any) -> None:
        real_sleep(max(0.0, float(seconds)) / s)

    time.time = warped_time
    time.time_ns = lambda: int(warped_time() * 1e9)
    time.monotonic = warped_mono
    time.monotonic_ns = lambda: int(warped_mono() * 1e9)
    time.perf_counter = warped_mono
    time.perf_counter_ns = lambda: int(warped_mono() * 1e9)
    time.sleep = warped_sleep

    class WarpSelector(selectors.DefaultSelector):
        def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
            if timeout is not None and timeout > 0:
                timeout = timeout / s
            return super().select(timeout)

    class WarpPolicy(asyncio.DefaultEventLoopPolicy):
        def new_event_loop(self) -> asyncio.AbstractEventLoop:
            return asyncio.SelectorEventLoop(WarpSelector())

    asyncio.set_event_loop_policy(WarpPolicy())


def main(argv: list[str]) -> int:
    """``python -m tools.demo.timewarp CIC-ARGS...``: the demo's launcher of every child.

    Installs the clock warp of ``CIC_TIME_WARP`` (if any), imports the subcommand's module (and the
    comma-separated modules of ``CIC_PREIMPORT``), and then waits for the start time: ``CIC_START_AT`` (a
    real wall-clock time), or the time written into the file ``CIC_START_FILE`` by :func:`release` (the
    launcher first creates ``<file>.ready-<host>-<pid>``, so the one releasing knows who waits).  So
    children launched together (the vehicle simulators) start together, whatever their import times.
    """
    real_time, real_sleep = time.time, time.sleep
    text = os.environ.get(ENV, "")
    if text:
        try:
            spec = parse_spec(text)
        except ValueError as exc:
            print(f"timewarp: {exc}", file=sys.stderr)
            return 2
        if spec.scale != 1.0:
            install(spec)
    import importlib

    from tools.cli import COMMANDS
    from tools.cli import main as cic_main

    if argv and argv[0] in COMMANDS:
        importlib.import_module(COMMANDS[argv[0]][0].split(":")[0])
    for name in filter(None, os.environ.get(PREIMPORT_ENV, "").split(",")):
        importlib.import_module(name)  # what the service imports lazily, before the start barrier
    start_at = os.environ.get(START_ENV, "")
    start_file = os.environ.get(START_FILE_ENV, "")
    if start_file:
        try:
            start_at = str(_wait_start_file(start_file, real_time, real_sleep))
        except OSError as exc:
            print(f"timewarp: {START_FILE_ENV}={start_file}: {exc}", file=sys.stderr)
            return 2
    if start_at:
        try:
            wait = float(start_at) - real_time()
        except ValueError:
            print(
                f"timewarp: the start time must be a wall-clock time in seconds, got {start_at!r}",
                file=sys.stderr,
            )
            return 2
        if wait > 0:
            real_sleep(wait)
        elif wait < -0.05:
            print(f"timewarp: {argv[:1]} started {-wait:.2f} s after the start time", file=sys.stderr)
    return cic_main(argv)


def _wait_start_file(path: str, real_time: Any, real_sleep: Any, timeout: float = START_FILE_TIMEOUT_S) -> float:
    """Announce readiness (``PATH.ready-<host>-<pid>``), then wait for PATH to hold the start time."""
    import socket

    ready = f"{path}.ready-{socket.gethostname()}-{os.getpid()}"
    with open(ready, "w", encoding="utf-8") as fh:
        fh.write(f"{real_time()!r}\n")
    t0 = real_time()
    while real_time() - t0 < timeout:
        try:
            with open(path, encoding="utf-8") as fh:
                return float(fh.read().strip())
        except (OSError, ValueError):
            real_sleep(0.02)
    print(f"timewarp: no start time in {path} after {timeout:.0f} s: starting now", file=sys.stderr)
    return float(real_time())


def release(path: str | os.PathLike[str], at: float) -> None:
    """Write the start time ``at`` (real wall clock) for every launcher waiting on ``path``."""
    tmp = f"{os.fspath(path)}.tmp-{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(f"{at!r}\n")
    os.replace(tmp, path)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
