"""The demo's children: stopped in order, killed when they ignore SIGTERM, never left behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tools.demo.procs import ProcessGroup

REPO = Path(__file__).resolve().parents[3]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _wait_gone(pid: int, timeout: float = 5.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if not _alive(pid):
            return True
        time.sleep(0.05)
    return False


def test_stop_all_terms_then_kills_stragglers_and_their_children(tmp_path: Path) -> None:
    g = ProcessGroup(tmp_path / "logs", launcher=["-c"])
    polite = g.start("polite", ["import time; time.sleep(60)"])
    stubborn = g.start(
        "stubborn",
        [
            "import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); "
            "print(p.pid, flush=True); time.sleep(60)"
        ],
    )
    t0 = time.monotonic()
    while not (tmp_path / "logs" / "stubborn.log").read_text().strip():
        assert time.monotonic() - t0 < 10
        time.sleep(0.05)
    grandchild = int((tmp_path / "logs" / "stubborn.log").read_text().split()[0])
    assert g.check() is None and len(g.alive()) == 2
    killed = g.stop_all(grace=1.0)
    assert killed == ["stubborn"]
    assert polite.poll() == -signal.SIGTERM
    assert stubborn.poll() == -signal.SIGKILL
    assert _wait_gone(grandchild), "the child's own child survived"


def test_a_child_that_exits_is_reported(tmp_path: Path) -> None:
    g = ProcessGroup(tmp_path / "logs", launcher=["-c"])
    g.start("short", ["import sys; print('bye'); sys.exit(3)"])
    t0 = time.monotonic()
    while g.check() is None:
        assert time.monotonic() - t0 < 10
        time.sleep(0.05)
    dead = g.check()
    assert dead is not None and dead.name == "short" and dead.poll() == 3
    assert "bye" in dead.tail()
    g.stop_all()


def test_children_die_with_a_killed_parent(tmp_path: Path) -> None:
    """A demo killed with SIGKILL cannot stop its children: PR_SET_PDEATHSIG does."""
    script = (
        "import sys, time; from pathlib import Path; from tools.demo.procs import ProcessGroup; "
        f"g = ProcessGroup(Path({str(tmp_path)!r}), launcher=['-c']); "
        "c = g.start('orphan', ['import time; time.sleep(60)']); print(c.pid, flush=True); time.sleep(60)"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO))
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=env)
    try:
        child = int(parent.stdout.readline())  # type: ignore[union-attr]
        assert _alive(child)
        parent.kill()
        parent.wait()
        assert _wait_gone(child), "the child outlived its killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
