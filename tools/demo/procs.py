"""Child processes of the demo: started in their own process groups, logged to files, never left behind.

Every child is a ``cic`` subcommand run by this interpreter (``python -m tools.cli ...``), in a new
process group (a Ctrl-C in the terminal reaches only the demo, which then stops the children in order),
with its stdout and stderr in ``LOGDIR/NAME.log``.  On Linux each child also gets ``PR_SET_PDEATHSIG``
(SIGTERM), so even a demo killed with SIGKILL leaves no child running.  :meth:`ProcessGroup.stop_all`
sends SIGTERM to every child's group, waits, then SIGKILLs the stragglers.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

__all__ = ["Child", "ProcessGroup"]

log = logging.getLogger(__name__)

PR_SET_PDEATHSIG = 1


def _child_setup() -> None:  # runs in the child between fork and exec
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen[bytes]
    log_path: Path
    started: float = field(default_factory=time.monotonic)
    _log: IO[bytes] | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self) -> int | None:
        return self.proc.poll()

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.rstrip().splitlines()[-lines:])


class ProcessGroup:
    """The demo's children.  ``start()`` them, ``check()`` for one that died, ``stop_all()`` at the end."""

    def __init__(
        self,
        log_dir: Path,
        *,
        env: Mapping[str, str] | None = None,
        launcher: Sequence[str] = ("-m", "tools.cli"),
        python: str | None = None,
    ) -> None:
        self.log_dir = log_dir
        self.env = dict(os.environ if env is None else env)
        self.launcher = list(launcher)
        self.python = python or sys.executable
        self.children: list[Child] = []

    def start(self, name: str, args: Sequence[str], *, env: Mapping[str, str] | None = None) -> Child:
        """Start ``cic ARGS`` (through the launcher: the cic dispatcher or the time warp) as ``name``."""
        return self.start_program(name, [self.python, *self.launcher, *args], env=env)

    def start_program(self, name: str, argv: Sequence[str], *, env: Mapping[str, str] | None = None) -> Child:
        """Start another program (``argv[0]``, for example a real OpenDLV microservice) as ``name``."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        fh = open(log_path, "wb")  # noqa: SIM115 - closed in stop_all
        argv = list(argv)
        try:
            proc = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=fh,
                stderr=subprocess.STDOUT,
                env={**self.env, **(env or {})},
                start_new_session=True,
                preexec_fn=_child_setup,  # noqa: PLW1509 - only prctl, no locks
                close_fds=True,
            )
        except OSError:
            fh.close()
            raise
        child = Child(name, argv, proc, log_path, _log=fh)
        self.children.append(child)
        log.debug("started %s (pid %d): %s", name, proc.pid, " ".join(argv))
        return child

    def check(self) -> Child | None:
        """The first child that has exited, if any."""
        for c in self.children:
            if c.poll() is not None:
                return c
        return None

    def alive(self) -> list[Child]:
        return [c for c in self.children if c.poll() is None]

    def stop_all(self, *, grace: float = 6.0) -> list[str]:
        """SIGTERM every child's process group, wait up to ``grace`` s, SIGKILL what is left.

        Returns the names of the children that had to be killed.
        """
        for c in reversed(self.children):  # the last started (consumers) first
            if c.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(c.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace
        killed = []
        for c in self.children:
            rest = deadline - time.monotonic()
            try:
                c.proc.wait(timeout=max(0.0, rest))
            except subprocess.TimeoutExpired:
                killed.append(c.name)
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(c.pid, signal.SIGKILL)
        for c in self.children:
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.proc.wait(timeout=2.0)
            # anything the child itself started is in its process group: make sure none of it survives
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(c.pid, signal.SIGKILL)
            if c._log is not None:
                c._log.close()
                c._log = None
        if killed:
            log.warning("killed after %.0f s: %s", grace, ", ".join(killed))
        return killed
